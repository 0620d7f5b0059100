"""Command-line values every stage reads the same way: image sizes, torch devices, dataset layouts, scene lists,
and the one check of enum-like settings (:func:`check_choice`, for any ``Literal`` of strings)."""

from __future__ import annotations

import re
import typing
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import torch

# Layouts of a dataset root: auto (detected, :func:`common.data.layouts.detect_layout`) or one of
# common.data.layouts.LAYOUTS.
Layout = Literal["auto", "dtu_train", "generic", "blendedmvs"]
DEVICE_NAMES = "auto, cpu, cuda or cuda:N"


def check_choice(name: str, value: Any, choices: Any) -> Any:
    """``value`` when it is one of the ``Literal`` ``choices``; ValueError naming ``name`` and listing them."""
    allowed = typing.get_args(choices)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(str, allowed))}, got {value!r}")
    return value


def parse_size(text: str) -> tuple[int, int]:
    """An image size ``"WxH"`` (pixels, e.g. ``"640x512"``) -> (W, H); ValueError for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"expected a size WIDTHxHEIGHT such as 640x512, got {text!r}")
    return int(m[1]), int(m[2])


def dataset_list_name(name: str) -> str | None:
    """The ``--list`` value for MVSDataset: "all" means every scene (None)."""
    return None if name == "all" else name


def check_device_name(name: str) -> str:
    """``name`` when it names a device: auto, cpu, cuda or cuda:N; ValueError otherwise (CUDA not looked for)."""
    if name not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", name):
        raise ValueError(f"device must be {DEVICE_NAMES}, got {name!r}")
    return name


def select_device(name: str) -> torch.device:
    """The device named: ``auto`` (CUDA when available, else the CPU), ``cpu`` or ``cuda[:i]``; ValueError for
    another name or for CUDA when torch sees none."""
    import torch  # imported late: torch is slow to import and --help is not

    if check_device_name(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name} asked for, but torch sees no CUDA device")
    return torch.device(name)
