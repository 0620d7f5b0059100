"""The style-shard format: real HDF5 files written and read back, atomicity, manifest validation."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from common.data.shards import (
    VERIFIED_NAME,
    Manifest,
    ShardReader,
    ShardWriter,
    StyleSample,
    read_manifest,
    shard_name,
    write_manifest,
)
from common.errors import DataError
from common.runtime.hashing import file_sha256


def _sample(rng: np.random.Generator, scene: str, ref: int, variant: int, views: int = 3) -> StyleSample:
    return StyleSample(
        images=rng.integers(0, 256, size=(views, 8, 12, 3), dtype=np.uint8),
        scene=scene,
        ref_view=ref,
        view_ids=tuple(range(ref, ref + views)),
        light=1,
        style_scene="other",
        style_view=4,
        style_light=0,
        variant=variant,
    )


def _write_dir(tmp_path, samples):
    with ShardWriter(tmp_path / shard_name(0), 0) as writer:
        for s in samples:
            writer.add(s)
    entry = {"name": shard_name(0), "sha256": file_sha256(tmp_path / shard_name(0)), "samples": writer.names}
    manifest = Manifest("splitfp", "datafp", (12, 8), 3, 2, {"seed": 0}, [entry])
    write_manifest(tmp_path, manifest)
    return manifest


def test_round_trip_keys_and_attributes(tmp_path):
    rng = np.random.default_rng(0)
    samples = [_sample(rng, "scan1", 3, 0), _sample(rng, "scan1", 3, 1), _sample(rng, "scan2", 0, 0)]
    _write_dir(tmp_path, samples)
    reader = ShardReader(tmp_path, verify=True)
    assert len(reader) == 3
    assert reader.keys() == [("scan1", 3, 1), ("scan2", 0, 1)]
    assert reader.variants("scan1", 3, 1) == 2
    assert reader.missing([("scan1", 3, 1), ("scan9", 0, 0)]) == [("scan9", 0, 0)]
    for original, back in zip(samples, reader, strict=True):
        np.testing.assert_array_equal(original.images, back.images)
        assert back == StyleSample(**{**original.__dict__, "images": back.images})
    with pytest.raises(KeyError, match="scan9"):
        reader.get("scan9", 0, 0, 0)
    reader.close()


def test_identical_content_gives_identical_bytes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    _write_dir(a, [_sample(np.random.default_rng(1), "s", 0, 0)])
    _write_dir(b, [_sample(np.random.default_rng(1), "s", 0, 0)])
    assert file_sha256(a / shard_name(0)) == file_sha256(b / shard_name(0))
    assert read_manifest(a).digest == read_manifest(b).digest


def test_failed_write_leaves_nothing(tmp_path):
    rng = np.random.default_rng(0)
    with pytest.raises(RuntimeError, match="killed"), ShardWriter(tmp_path / shard_name(0), 0) as writer:
        writer.add(_sample(rng, "s", 0, 0))
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_bad_images_refused(tmp_path):
    bad = StyleSample(np.zeros((3, 4, 4, 3), np.float32), "s", 0, (0, 1, 2), 0, "t", 0, 0, 0)
    with pytest.raises(ValueError, match="uint8"), ShardWriter(tmp_path / "x.h5", 0) as writer:
        writer.add(bad)


def test_manifest_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match="no shard manifest"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(DataError, match="manifest.json.*expected format"):
        read_manifest(tmp_path)
    manifest = _write_dir(tmp_path, [_sample(np.random.default_rng(0), "s", 0, 0)])
    (tmp_path / shard_name(0)).write_bytes(b"corrupt")
    with pytest.raises(DataError, match="sha256"):
        ShardReader(tmp_path, verify=True)
    (tmp_path / shard_name(0)).unlink()
    with pytest.raises(DataError, match="missing"):
        ShardReader(tmp_path)
    assert manifest.shards[0]["samples"] == ["s|00000000|1|0"]


def test_a_shard_changed_after_verification_is_hashed_again(tmp_path):
    """The verified-hash cache remembers a shard by (size, mtime_ns): a shard rewritten after a successful
    verification (same size, other bytes, a later mtime; or truncated) is hashed again and refused."""
    _write_dir(tmp_path, [_sample(np.random.default_rng(0), "s", 0, 0)])
    ShardReader(tmp_path, verify=True).close()
    assert (tmp_path / VERIFIED_NAME).is_file()
    path = tmp_path / shard_name(0)
    data = bytearray(path.read_bytes())
    stat = path.stat()
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    with pytest.raises(DataError, match="does not match the manifest's sha256"):
        ShardReader(tmp_path, verify=True)
    path.write_bytes(bytes(data[:-100]))
    with pytest.raises(DataError, match="does not match the manifest's sha256"):
        ShardReader(tmp_path, verify=True)
