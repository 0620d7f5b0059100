from __future__ import annotations

import pytest
import torch

from common.options import parse_size, select_device


def test_parse_size_reads_width_by_height() -> None:
    assert parse_size("1152x864") == (1152, 864)
    assert parse_size(" 64 X 32 ") == (64, 32)
    for bad in ("1152", "axb", "1152*864", "1x2x3", ""):
        with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
            parse_size(bad)


def test_select_device_names_and_refusals() -> None:
    assert select_device("cpu") == torch.device("cpu")
    assert select_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cudax", "cuda:"):
        with pytest.raises(ValueError, match="device must be"):
            select_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            select_device("cuda:1")
