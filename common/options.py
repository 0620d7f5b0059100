"""Command-line values every stage reads the same way: image sizes and torch devices."""

from __future__ import annotations

import re

import torch


def parse_size(text: str) -> tuple[int, int]:
    """An image size ``"WxH"`` (pixels, e.g. ``"640x512"``) -> (W, H); ValueError for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"expected a size WIDTHxHEIGHT such as 640x512, got {text!r}")
    return int(m[1]), int(m[2])


def select_device(name: str) -> torch.device:
    """The device named: ``auto`` (CUDA when available, else the CPU), ``cpu`` or ``cuda[:i]``; ValueError for
    another name or for CUDA when torch sees none."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name != "cpu" and not re.fullmatch(r"cuda(:\d+)?", name):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {name!r}")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name} asked for, but torch sees no CUDA device")
    return torch.device(name)
