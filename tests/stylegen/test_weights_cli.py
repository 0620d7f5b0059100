"""`stylegen fetch-weights` and `stylegen convert-weights`: clear errors, no traceback, nothing left behind."""

from __future__ import annotations

import time
from pathlib import Path

import torch
from typer.testing import CliRunner

from stylegen.cli import app


def _run(*args: str | Path):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_fetch_weights_offline_fails_at_once_with_a_clear_error(tmp_path: Path) -> None:
    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))
    try:
        start = time.perf_counter()
        # a port nothing listens on: refused at once, as offline (no network is used)
        result = _run("fetch-weights", "--url", "http://127.0.0.1:9/vgg19-dcbb9e9d.pth")
        assert time.perf_counter() - start < 5
        assert result.exit_code == 1
        assert "error: cannot reach 127.0.0.1:9" in result.stderr and "make weights" in result.stderr
        assert "Traceback" not in result.stdout + result.stderr and isinstance(result.exception, SystemExit)
        assert not (tmp_path / "hub" / "checkpoints" / "vgg19-dcbb9e9d.pth").exists()
        bad = _run("fetch-weights", "--url", "http://127.0.0.1:9/weights.bin")
        assert bad.exit_code == 1 and "vgg19-<sha256 prefix>.pth" in bad.stderr
        (tmp_path / "hub" / "checkpoints").mkdir(parents=True)
        (tmp_path / "hub" / "checkpoints" / "vgg19-dcbb9e9d.pth").write_bytes(b"x")
        again = _run("fetch-weights", "--url", "http://127.0.0.1:9/vgg19-dcbb9e9d.pth")
        assert again.exit_code == 0 and "already in the torch hub cache" in again.stdout
    finally:
        torch.hub.set_dir(before)


def test_convert_weights_refuses_a_wrong_file_naming_it(tmp_path: Path) -> None:
    wrong = tmp_path / "other.weights.h5"
    wrong.write_bytes(b"\x89HDF\r\n\x1a\n not HED")
    result = _run("convert-weights", "--hed", wrong, "--out", tmp_path / "vgg16-hed.pth")
    assert result.exit_code == 1 and "other.weights.h5" in result.stderr and "sha256" in result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    assert not (tmp_path / "vgg16-hed.pth").exists()


def test_convert_weights_refuses_hed_scale_without_the_imagenet_vgg16(tmp_path: Path) -> None:
    hed = tmp_path / "hed.weights.h5"
    hed.write_bytes(b"anything")
    result = _run("convert-weights", "--hed", hed, "--hed-scale", "--out", tmp_path / "x.pth")
    assert result.exit_code == 1 and "--hed-scale rescales the ImageNet VGG16 of --onnx" in result.stderr
    assert not (tmp_path / "x.pth").exists()
