"""Mixed precision: the one table from an ``amp`` setting to the dtype ``torch.autocast`` runs under."""

from __future__ import annotations

from typing import Literal

import torch

Amp = Literal["none", "bf16", "fp16"]
AMP_DTYPES: dict[str, torch.dtype | None] = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}
"""``amp`` setting -> autocast dtype; None: no autocast (float32)."""


def amp_dtype(amp: str) -> torch.dtype | None:
    """The autocast dtype of ``amp`` (None for "none"); ValueError naming the choices for anything else."""
    if amp not in AMP_DTYPES:
        raise ValueError(f"amp must be one of {', '.join(AMP_DTYPES)}, got {amp!r}")
    return AMP_DTYPES[amp]
