"""Disk full: every writer of common ends with "no space left on device while writing X", removes its
temporary file and leaves nothing under the final name; after freeing space the same call succeeds.
On a real 64 KiB tmpfs the test mounts (skipped where mounting is not permitted)."""

from __future__ import annotations

import errno
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from common.data.io import read_image, read_pfm, read_ply, write_image, write_pfm, write_ply, write_text_atomic
from common.data.shards import ShardWriter, StyleSample
from common.errors import OutputError
from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from tests.base import fill

RNG = np.random.default_rng(0)
NOISE = RNG.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)  # incompressible: ~9 KiB as PNG or JPEG


def _sample(variant: int) -> StyleSample:
    images = RNG.integers(0, 256, size=(3, 32, 40, 3), dtype=np.uint8)
    return StyleSample(images, "scan1", 0, (0, 1, 2), 3, "scan2", 4, 0, variant)


def _shard(path: Path) -> None:
    with ShardWriter(path, 0, compression=None) as writer:
        for v in range(2):
            writer.add(_sample(v))


WRITERS: dict[str, tuple[str, Callable[[Path], None], Callable[[Path], object]]] = {
    "text": ("out.json", lambda p: write_text_atomic(p, "x" * 5000), lambda p: p.read_text()),
    "pfm": ("depth.pfm", lambda p: write_pfm(p, np.ones((40, 50), np.float32)), read_pfm),
    "ply": ("cloud.ply", lambda p: write_ply(p, np.ones((400, 3)), np.zeros((400, 3))), lambda p: len(read_ply(p))),
    "png": ("images/00000001.png", lambda p: write_image(p, NOISE), read_image),
    "jpg": ("images/00000001.jpg", lambda p: write_image(p, NOISE), read_image),
    "torch": ("last.ckpt", lambda p: save_torch_atomic({"w": torch.ones(3000)}, p), load_torch_safely),
    "shard": ("shard-00000.h5", _shard, lambda p: sorted(h5py.File(p, "r"))),
}


@pytest.mark.parametrize("kind", list(WRITERS))
def test_full_disk_leaves_nothing_and_a_rerun_succeeds(mount_tmpfs, kind: str) -> None:
    name, write, read_back = WRITERS[kind]
    disk = mount_tmpfs("64k")
    (disk / name).parent.mkdir(parents=True, exist_ok=True)
    ballast = fill(disk)
    target = disk / name
    with pytest.raises(OutputError) as info:
        write(target)
    assert str(info.value) == f"no space left on device while writing {target}"
    assert info.value.errno == errno.ENOSPC and info.value.path == target
    assert sorted(p.name for p in disk.rglob("*") if p.is_file()) == ["ballast"]  # no temp, no final file
    ballast.unlink()
    write(target)
    assert read_back(target) is not None
    assert sorted(p.name for p in disk.rglob("*") if p.is_file()) == [target.name]


def test_full_disk_keeps_the_old_file(mount_tmpfs) -> None:
    disk = mount_tmpfs("64k")
    write_image(disk / "a.png", NOISE[:8, :8])
    fill(disk)
    with pytest.raises(OutputError, match="no space left on device while writing"):
        write_image(disk / "a.png", NOISE)
    np.testing.assert_array_equal(read_image(disk / "a.png"), NOISE[:8, :8].astype(np.float32) / 255.0)


def test_jpeg_larger_than_the_disk_is_refused_not_truncated(mount_tmpfs) -> None:
    """cv2.imwrite returns True for a JPEG cut short by a full disk; ours must raise."""
    disk = mount_tmpfs("64k")
    big = np.random.default_rng(1).integers(0, 256, size=(300, 300, 3), dtype=np.uint8)  # ~150 KiB as JPEG
    with pytest.raises(OutputError, match="no space left on device"):
        write_image(disk / "big.jpg", big)
    assert not any(disk.iterdir())


def test_shard_bigger_than_the_disk_does_not_crash(mount_tmpfs) -> None:
    """HDF5 segfaults when its own write fails with ENOSPC; the in-memory shard must fail cleanly."""
    disk = mount_tmpfs("64k")
    writer = ShardWriter(disk / "shard-00000.h5", 0, compression=None)
    with pytest.raises(OutputError, match="no space left on device while writing"), writer:
        for v in range(8):
            writer.add(_sample(v))
    assert not any(disk.iterdir())
