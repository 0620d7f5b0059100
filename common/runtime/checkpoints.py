"""torch.save / torch.load for our checkpoint files: atomic writes that survive a full disk, and safe reads
that say "not a checkpoint of ours" instead of torch's advice to load untrusted pickles.

Writes serialise into memory first and write the bytes with one plain write (see :mod:`common.data.io`): on a
full disk torch.save itself fails with ``enforce fail at inline_container.cc``, which names neither the
file nor the cause. Reads are always ``torch.load(weights_only=True)``: tensors and plain types only.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from common.data.io import write_bytes_atomic
from common.errors import DataError

_ZIP_MAGIC = b"PK\x03\x04"  # torch.save has written zip archives since torch 1.6


def save_torch_atomic(obj: Any, path: str | Path) -> None:
    """``torch.save(obj)`` to ``path`` through memory, a temporary file and a rename.

    Raises OutputError ("no space left on device while writing PATH", ...) when the write fails; the
    temporary file is removed and ``path`` keeps its old content (or stays absent)."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    write_bytes_atomic(path, buffer.getbuffer())


def load_torch_safely(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    required_keys: Sequence[str] = (),
    what: str = "checkpoint",
) -> Any:
    """``torch.load(path, weights_only=True)``, with every failure a DataError naming ``path``.

    A file that is not a torch.save archive, a damaged one, one holding other objects than tensors and plain
    types, or (``required_keys``) a dict lacking one of those keys: "PATH is not a <what> of ours (why)".
    A missing or unreadable file: "PATH: cannot read <what>: <reason>".
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise DataError(path, f"cannot read {what}: {e.strerror or e}") from None
    if magic != _ZIP_MAGIC:
        why = "empty file" if not magic else "not a file written by torch.save"
        raise DataError(path, f"is not a {what} of ours ({why})")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        detail = next((ln.strip() for ln in str(e).splitlines() if "WeightsUnpickler error" in ln), "")
        raise DataError(
            path, f"is not a {what} of ours (it holds more than tensors and plain types; {detail})"
        ) from None
    except (RuntimeError, EOFError, KeyError, ValueError, OSError) as e:
        first = str(e).split(". ")[0].strip() or type(e).__name__
        raise DataError(path, f"is not a {what} of ours (damaged torch.save archive: {first})") from None
    missing = [k for k in required_keys if not isinstance(obj, dict) or k not in obj]
    if missing:
        raise DataError(path, f"is not a {what} of ours (no {missing[0]!r} entry)")
    return obj
