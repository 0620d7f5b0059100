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


def check_amp_device(amp: str, device: torch.device) -> None:
    """ValueError unless ``amp`` runs on ``device``: bf16 and none everywhere, fp16 on CUDA only (the CPU's
    float16 autocast is slow and without a gradient scaler's help there)."""
    if amp_dtype(amp) is torch.float16 and device.type != "cuda":
        raise ValueError(f"amp fp16 runs on CUDA only (device: {device.type}); use --amp bf16 or none")
