"""Shard integrity: every shard is checked against the manifest's sha256 before use, by name; an intact
shard is hashed once per (size, mtime_ns), across processes, through the cache file beside the manifest."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.data.shards import (
    VERIFIED_NAME,
    Manifest,
    ShardReader,
    ShardWriter,
    StyleSample,
    shard_name,
    shard_problems,
    verify_shards,
    write_manifest,
)
from common.errors import DataError
from common.runtime.hashing import file_sha256
from tests.base import REPO


def _shard_dir(directory: Path, shards: int = 3) -> Manifest:
    rng = np.random.default_rng(0)
    entries = []
    for index in range(shards):
        path = directory / shard_name(index)
        with ShardWriter(path, index) as writer:
            images = rng.integers(0, 256, size=(2, 8, 12, 3), dtype=np.uint8)
            writer.add(StyleSample(images, "scan1", index, (index, index + 1), 0, "scan2", 0, 0, 0))
        entries.append({"name": path.name, "sha256": file_sha256(path), "samples": writer.names})
    manifest = Manifest("split", "data", (12, 8), 2, 1, {"seed": 0}, entries)
    write_manifest(directory, manifest)
    return manifest


def _flip_a_byte_keeping_size_and_mtime(path: Path) -> None:
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def _verify_in_a_new_process(directory: Path) -> subprocess.CompletedProcess:
    code = f"from common.data.shards import verify_shards; verify_shards({str(directory)!r})"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)


def test_truncated_shard_is_refused_by_name(tmp_path: Path) -> None:
    _shard_dir(tmp_path)
    path = tmp_path / shard_name(1)
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(DataError) as info:
        ShardReader(tmp_path)
    assert info.value.path == path and "does not match the manifest's sha256" in str(info.value)
    assert "re-render" in str(info.value)
    assert shard_problems(tmp_path).keys() == {shard_name(1)}


def test_bit_flipped_shard_is_refused_by_name(tmp_path: Path) -> None:
    _shard_dir(tmp_path)
    path = tmp_path / shard_name(2)
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match=rf"{shard_name(2)}: shard content does not match"):
        verify_shards(tmp_path)


def test_missing_and_corrupt_shards_are_all_listed(tmp_path: Path) -> None:
    """What render resume re-renders: every shard that is missing or does not match."""
    _shard_dir(tmp_path)
    (tmp_path / shard_name(0)).unlink()
    (tmp_path / shard_name(2)).write_bytes(b"junk")
    problems = shard_problems(tmp_path)
    assert sorted(problems) == [shard_name(0), shard_name(2)]
    assert "missing" in problems[shard_name(0)] and "sha256" in problems[shard_name(2)]
    with pytest.raises(DataError, match=r"\(1 more shards too\)"):
        verify_shards(tmp_path)


def test_an_intact_shard_is_hashed_once(tmp_path: Path) -> None:
    """Proof by a change the cache cannot see: a byte flipped with size and mtime kept passes once the
    shard is verified (no rehash, in this process and in a new one), and is caught when the cache is gone."""
    _shard_dir(tmp_path)
    verify_shards(tmp_path)
    cache = json.loads((tmp_path / VERIFIED_NAME).read_text())["shards"]
    assert sorted(cache) == [shard_name(i) for i in range(3)]
    _flip_a_byte_keeping_size_and_mtime(tmp_path / shard_name(0))
    verify_shards(tmp_path)  # from this process's memory
    done = _verify_in_a_new_process(tmp_path)
    assert done.returncode == 0, done.stderr  # from the cache file
    (tmp_path / VERIFIED_NAME).unlink()
    done = _verify_in_a_new_process(tmp_path)
    assert done.returncode != 0 and f"{shard_name(0)}: shard content does not match" in done.stderr


def test_a_rewritten_shard_is_hashed_again(tmp_path: Path) -> None:
    _shard_dir(tmp_path)
    verify_shards(tmp_path)
    path = tmp_path / shard_name(1)
    data = bytearray(path.read_bytes())
    data[100] ^= 1
    path.write_bytes(bytes(data))
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 1_000_000))  # a later write
    with pytest.raises(DataError, match=shard_name(1)):
        verify_shards(tmp_path)


def test_read_only_shard_folder_still_verifies(mount_tmpfs) -> None:
    """A trainer may read shards it cannot write next to: no cache file then, and no error."""
    disk = mount_tmpfs("1m")
    _shard_dir(disk)
    subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
    verify_shards(disk)
    assert not (disk / VERIFIED_NAME).exists()
    assert len(ShardReader(disk)) == 3


def test_cache_file_that_is_garbage_is_ignored(tmp_path: Path) -> None:
    _shard_dir(tmp_path)
    (tmp_path / VERIFIED_NAME).write_text("{not json")
    verify_shards(tmp_path)
    assert len(json.loads((tmp_path / VERIFIED_NAME).read_text())["shards"]) == 3
