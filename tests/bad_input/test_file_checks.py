"""Open-time checks of files (image and PFM headers), the safe checkpoint loader, the memory estimate."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.data.headers import check_image_header, check_pfm_file, read_image_header
from common.data.io import read_pfm, write_image, write_pfm
from common.errors import DataError
from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from common.runtime.resources import available_memory_bytes, check_memory, image_buffer_bytes

IMAGE = np.random.default_rng(0).integers(0, 256, size=(30, 40, 3), dtype=np.uint8)


@pytest.mark.parametrize("suffix, fmt", [(".png", "png"), (".jpg", "jpeg")])
def test_image_header_gives_the_size(tmp_path: Path, suffix: str, fmt: str) -> None:
    write_image(tmp_path / f"a{suffix}", IMAGE)
    write_image(tmp_path / f"g{suffix}", IMAGE[..., 0])
    assert read_image_header(tmp_path / f"a{suffix}") == (h := read_image_header(tmp_path / f"a{suffix}"))
    assert (h.width, h.height, h.channels, h.format) == (40, 30, 3, fmt)
    assert read_image_header(tmp_path / f"g{suffix}").channels == 1
    assert check_image_header(tmp_path / f"a{suffix}", (40, 30)) == h
    with pytest.raises(DataError, match=rf"a{suffix}: is 40x30 \(WxH\), expected 64x48"):
        check_image_header(tmp_path / f"a{suffix}", (64, 48))


def test_progressive_jpeg_header(tmp_path: Path) -> None:
    ok, data = cv2.imencode(".jpg", IMAGE, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    (tmp_path / "p.jpg").write_bytes(data.tobytes())
    assert (read_image_header(tmp_path / "p.jpg").width, read_image_header(tmp_path / "p.jpg").height) == (40, 30)


@pytest.mark.parametrize(
    "suffix, damage, expected",
    [
        (".png", lambda b: b[: len(b) // 2], "truncated PNG"),
        (".png", lambda b: b[:20], "broken PNG: no IHDR"),
        (".png", lambda b: b[:12] + b"IHDX" + b[16:], "broken PNG: no IHDR"),
        (".jpg", lambda b: b[: len(b) // 2], "truncated JPEG"),
        (".jpg", lambda b: b[:2] + b"\x00" + b[3:], "broken JPEG: expected a marker"),
        (".jpg", lambda b: b[:2] + b"\xff\xd9", "broken JPEG: no frame header"),
        (".png", lambda b: b"", "empty image file"),
        (".png", lambda b: b"not an image at all", "cannot read image"),
    ],
    ids=["png-half", "png-short", "png-no-ihdr", "jpg-half", "jpg-garbage", "jpg-no-sof", "empty", "text"],
)
def test_broken_images_are_refused_by_name(tmp_path: Path, suffix: str, damage, expected: str) -> None:
    path = tmp_path / f"view{suffix}"
    write_image(path, IMAGE)
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(DataError, match=expected) as info:
        read_image_header(path)
    assert info.value.path == path
    with pytest.raises(DataError, match="cannot read image"):
        read_image_header(tmp_path / "missing.png")


def test_pfm_file_check(tmp_path: Path) -> None:
    write_pfm(tmp_path / "d.pfm", np.ones((6, 8), np.float32))
    write_pfm(tmp_path / "c.pfm", np.ones((6, 8, 3), np.float32))
    assert check_pfm_file(tmp_path / "d.pfm", (6, 8), channels=1) == (6, 8, 1)
    with pytest.raises(DataError, match=r"d\.pfm: is 6x8 \(HxW\), expected 4x8"):
        check_pfm_file(tmp_path / "d.pfm", (4, 8))
    with pytest.raises(DataError, match=r"c\.pfm:1: has 3 channels; expected 1"):
        check_pfm_file(tmp_path / "c.pfm", channels=1)
    raw = (tmp_path / "d.pfm").read_bytes()
    for name, data, expected in [
        ("short.pfm", raw[:-4], "truncated: 8x6x1 float32 needs 192 bytes, found 188"),
        ("long.pfm", raw + b"\0", "too long"),
        ("scale.pfm", raw.replace(b"\n-1\n", b"\nx\n", 1), "expected a scale"),
        ("zero.pfm", raw.replace(b"8 6", b"0 6", 1), "positive integers"),
        ("head.pfm", b"P6\n8 6\n-1\n", "expected 'PF' or 'Pf'"),
    ]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(DataError, match=expected) as info:
            check_pfm_file(tmp_path / name)
        assert info.value.path == tmp_path / name


def test_read_pfm_names_the_pfm_for_channels_and_size(tmp_path: Path) -> None:
    """The message for a wrong-size or 3-channel depth map names the PFM (not the mask beside it)."""
    write_pfm(tmp_path / "depth.pfm", np.ones((6, 8, 3), np.float32))
    with pytest.raises(DataError, match=r"depth\.pfm:1: has 3 channels \(PF\); expected 1") as info:
        read_pfm(tmp_path / "depth.pfm", channels=1)
    assert info.value.path == tmp_path / "depth.pfm"
    with pytest.raises(DataError, match=r"depth\.pfm: is 6x8 \(HxW\) but its image is 6x9"):
        read_pfm(tmp_path / "depth.pfm", (6, 9))
    assert read_pfm(tmp_path / "depth.pfm", (6, 8), channels=3).shape == (6, 8, 3)


# ------------------------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    state = {"model": {"w": torch.arange(6.0)}, "step": 3}
    save_torch_atomic(state, tmp_path / "run" / "last.ckpt")
    back = load_torch_safely(tmp_path / "run" / "last.ckpt", required_keys=("model", "step"))
    assert back["step"] == 3 and torch.equal(back["model"]["w"], torch.arange(6.0))
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["last.ckpt"]
    with pytest.raises(DataError, match=r"last\.ckpt: is not a checkpoint of ours \(no 'optimizer' entry\)"):
        load_torch_safely(tmp_path / "run" / "last.ckpt", required_keys=("optimizer",))


@pytest.mark.parametrize(
    "content, reason",
    [
        (os.urandom(4096), "not a file written by torch.save"),
        (b"", "empty file"),
        (b"PK\x03\x04" + os.urandom(400), "damaged torch.save archive"),
    ],
    ids=["random", "empty", "zip-magic-then-junk"],
)
def test_not_a_checkpoint(tmp_path: Path, content: bytes, reason: str) -> None:
    path = tmp_path / "model.pt"
    path.write_bytes(content)
    with pytest.raises(DataError) as info:
        load_torch_safely(path)
    assert str(info.value).startswith(f"{path}: is not a checkpoint of ours ({reason}")
    assert "weights_only=False" not in str(info.value) and "weights_only` set to `False" not in str(info.value)


def test_truncated_checkpoint_and_foreign_objects(tmp_path: Path) -> None:
    save_torch_atomic({"w": torch.ones(1000)}, tmp_path / "full.pt")
    (tmp_path / "cut.pt").write_bytes((tmp_path / "full.pt").read_bytes()[:3000])
    with pytest.raises(DataError, match=r"cut\.pt: is not a checkpoint of ours \(damaged torch.save archive"):
        load_torch_safely(tmp_path / "cut.pt")
    torch.save({"f": Path("x")}, tmp_path / "pickle.pt")  # a Path is no tensor or plain type
    with pytest.raises(DataError, match=r"pickle\.pt: is not a checkpoint of ours \(it holds more than tensors"):
        load_torch_safely(tmp_path / "pickle.pt")
    with pytest.raises(DataError, match=r"missing\.pt: cannot read checkpoint: No such file"):
        load_torch_safely(tmp_path / "missing.pt")
    with pytest.raises(DataError, match="cannot read checkpoint"):
        load_torch_safely(tmp_path)


# ------------------------------------------------------------------------------------------------ memory


def test_image_buffer_bytes() -> None:
    assert image_buffer_bytes(96, 64, views=3) == 96 * 64 * 3 * 3 * 4
    assert image_buffer_bytes(96, 64, channels=1, dtype=np.uint8, copies=2) == 96 * 64 * 2
    with pytest.raises(ValueError, match="sizes must be positive"):
        image_buffer_bytes(0, 64)


def test_check_memory_refuses_absurd_sizes() -> None:
    available = available_memory_bytes()
    assert 0 < available <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    check_memory(image_buffer_bytes(96, 64, views=3), "--size 96x64 with 3 views")
    needed = image_buffer_bytes(320000, 320000, views=3)
    with pytest.raises(ValueError, match=r"^--size 320000x320000 with 3 views needs about 3433\.2 GiB of memory"):
        check_memory(needed, "--size 320000x320000 with 3 views")
    with pytest.raises(ValueError, match=r"needs about 90\.0 MiB of memory, but only 100\.0 MiB is available"):
        check_memory(90 * 2**20, "x", available=100 * 2**20)
    check_memory(70 * 2**20, "x", available=100 * 2**20)
