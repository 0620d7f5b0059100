"""The style-shard format: style-augmented samples written by `stylegen render`, read by `trainer fit`.

Format version 1 ("trading time with space": STM and GPM run once, offline; the trainer only reads).

A shard directory holds::

    manifest.json          written last, atomically (see below)
    shard-00000.h5         HDF5 files, each written to a temp name and renamed when complete
    shard-00001.h5 ...

Each shard file has root attributes ``format = "sda-mvs-shard"``, ``version = 1``, ``index`` (int), and one
group per style-augmented sample, named by :func:`sample_name` (``"{scene}|{ref:08d}|{light}|{variant}"``),
holding

- dataset ``images``: uint8 (V, H, W, 3) RGB, view 0 the reference then the sources, chunked per view;
- attributes: ``scene`` (str), ``ref_view`` (int), ``view_ids`` (int64 (V,)), ``light`` (int) naming the
  labeled sample whose cameras and GT depth the images keep; ``style_scene`` (str), ``style_view`` (int),
  ``style_light`` (int) naming the style sample whose reference image gave the style; ``variant`` (int,
  0..K-1).

``manifest.json``::

    {"format": "sda-mvs-shards", "version": 1,
     "split_fingerprint": str | null, "dataset_fingerprint": str,
     "image_size": [W, H], "num_views": V, "variants": K,
     "config": {... the stylegen render configuration, seeds included ...},
     "figures": {... measurements the renderer made of itself ...},
     "shards": [{"name": "shard-00000.h5", "sha256": str, "samples": [sample names ...]}, ...]}

Files written with h5py are byte-identical for identical content (no time stamps are tracked), so a
resumed render can be compared with an uninterrupted one by the manifest's hashes.

A shard is built in memory (HDF5's core driver; the file image is byte-identical to one written to disk) and
written with one plain write: HDF5 crashes the process (a segfault) when a write or flush of its own fails
with ENOSPC, so it never writes to disk here; a full disk is an OutputError and leaves no temporary file.

Integrity: :func:`verify_shards` checks each shard's sha256 against the manifest. Hashes that matched are
remembered by (size, mtime_ns) in ``.verified-shards.json`` beside the manifest (best effort: a read-only
shard folder just hashes again next time) and in memory per process, so a resumed or repeated run does not
rehash unchanged shards. A change that keeps both size and mtime_ns (a deliberate ``touch -d``) goes unseen.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from common.data.io import write_bytes_atomic, write_text_atomic
from common.errors import DataError, OutputError
from common.runtime.hashing import file_sha256

FORMAT_VERSION = 1
SHARD_FORMAT = "sda-mvs-shard"
MANIFEST_FORMAT = "sda-mvs-shards"
MANIFEST_NAME = "manifest.json"
VERIFIED_NAME = ".verified-shards.json"


def shard_name(index: int) -> str:
    """File name of shard ``index``."""
    return f"shard-{index:05d}.h5"


def sample_name(scene: str, ref_view: int, light: int, variant: int) -> str:
    """Group name of one style-augmented sample inside a shard."""
    return f"{scene}|{ref_view:08d}|{light}|{variant}"


@dataclass(frozen=True)
class StyleSample:
    """One style-augmented copy of a labeled sample: uint8 images (V, H, W, 3) and where they came from."""

    images: np.ndarray
    scene: str
    ref_view: int
    view_ids: tuple[int, ...]
    light: int
    style_scene: str
    style_view: int
    style_light: int
    variant: int

    @property
    def name(self) -> str:
        return sample_name(self.scene, self.ref_view, self.light, self.variant)


class ShardWriter:
    """Write one shard: ``with ShardWriter(path, index) as w: w.add(sample)``.

    The file is built in memory and appears under its final name only when the block ends without error
    (one write to a temp name + rename); a failed write raises OutputError and leaves nothing behind.
    """

    def __init__(self, path: str | Path, index: int, compression: str | None = "gzip") -> None:
        self.path = Path(path)
        self.index = index
        self.compression = compression
        self.names: list[str] = []
        self._file: h5py.File | None = None

    def __enter__(self) -> ShardWriter:
        # the name only labels the in-memory file: backing_store=False never touches the disk
        self._file = h5py.File(
            f"{self.path}#{id(self)}", "w", driver="core", backing_store=False, block_size=1 << 20,
            libver=("earliest", "v110"), track_order=True,
        )  # fmt: skip
        self._file.attrs["format"] = SHARD_FORMAT
        self._file.attrs["version"] = FORMAT_VERSION
        self._file.attrs["index"] = self.index
        return self

    def add(self, sample: StyleSample) -> None:
        images = np.asarray(sample.images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"style images must be uint8 (V, H, W, 3), got {images.dtype} {images.shape}")
        if len(sample.view_ids) != images.shape[0]:
            raise ValueError(f"{len(sample.view_ids)} view ids for {images.shape[0]} images")
        assert self._file is not None, "use ShardWriter as a context manager"
        group = self._file.create_group(sample.name)
        opts = {"compression_opts": 1} if self.compression == "gzip" else {}
        group.create_dataset("images", data=images, chunks=(1, *images.shape[1:]), compression=self.compression, **opts)
        for key in ("scene", "ref_view", "light", "style_scene", "style_view", "style_light", "variant"):
            group.attrs[key] = getattr(sample, key)
        group.attrs["view_ids"] = np.asarray(sample.view_ids, dtype=np.int64)
        self.names.append(sample.name)

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self._file is not None
        try:
            if exc_type is None:
                self._file.flush()
                image = self._file.id.get_file_image()
        finally:
            self._file.close()
            self._file = None
        if exc_type is None:
            write_bytes_atomic(self.path, image)


@dataclass
class Manifest:
    """The shard directory's table of contents (see the module docstring)."""

    split_fingerprint: str | None  # None: every sample of the dataset was rendered (`stylegen render --labels all`)
    dataset_fingerprint: str
    image_size: tuple[int, int]
    num_views: int
    variants: int
    config: dict[str, Any]
    shards: list[dict[str, Any]] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        body = {"format": MANIFEST_FORMAT, "version": FORMAT_VERSION, **self.__dict__}
        body["image_size"] = list(self.image_size)
        return json.dumps(body, indent=1, sort_keys=True)

    @property
    def digest(self) -> str:
        """sha256 of the manifest's JSON: identifies the shard set (recorded in trainer checkpoints)."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()


def write_manifest(directory: str | Path, manifest: Manifest) -> Path:
    """Write ``manifest.json`` atomically; returns its path."""
    path = Path(directory) / MANIFEST_NAME
    write_text_atomic(path, manifest.to_json() + "\n")
    return path


def read_manifest(directory: str | Path) -> Manifest:
    """Read and validate ``manifest.json`` of a shard directory."""
    path = Path(directory) / MANIFEST_NAME
    try:
        body = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(path, "no shard manifest: is this a `stylegen render` output directory (complete)?") from None
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(path, f"unreadable shard manifest: {e}") from None
    if body.get("format") != MANIFEST_FORMAT or body.get("version") != FORMAT_VERSION:
        found = f"{body.get('format')!r} version {body.get('version')!r}"
        raise DataError(path, f"expected format {MANIFEST_FORMAT!r} version {FORMAT_VERSION}, found {found}")
    keys = ("split_fingerprint", "dataset_fingerprint", "image_size", "num_views", "variants", "config", "shards")
    missing = [k for k in keys if k not in body]
    if missing:
        raise DataError(path, f"shard manifest lacks {missing}")
    return Manifest(
        split_fingerprint=body["split_fingerprint"],
        dataset_fingerprint=body["dataset_fingerprint"],
        image_size=tuple(body["image_size"]),
        num_views=int(body["num_views"]),
        variants=int(body["variants"]),
        config=body["config"],
        shards=body["shards"],
        figures=body.get("figures", {}),
    )


_VERIFIED: dict[tuple[str, int, int], str] = {}  # this process's (resolved path, size, mtime_ns) -> sha256


def _stat_key(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_size, st.st_mtime_ns


def _read_verified(directory: Path) -> dict[str, list]:
    """The cache file's name -> [size, mtime_ns, sha256]; empty when absent or unreadable (it is only a cache)."""
    try:
        body = json.loads((directory / VERIFIED_NAME).read_text())
        return {k: v for k, v in body["shards"].items() if isinstance(v, list) and len(v) == 3}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def shard_problems(directory: str | Path, manifest: Manifest | None = None) -> dict[str, str]:
    """Every manifest shard that is missing or whose sha256 differs from the manifest's: name -> reason.

    Hashes only shards not already verified at their current (size, mtime_ns) (see the module docstring);
    records the newly verified ones in memory and, when the folder is writable, in ``.verified-shards.json``.
    """
    directory = Path(directory)
    manifest = read_manifest(directory) if manifest is None else manifest
    cached = _read_verified(directory)
    problems: dict[str, str] = {}
    changed = False
    for entry in manifest.shards:
        name, want = entry["name"], entry["sha256"]
        path = directory / name
        key = _stat_key(path)
        if key is None or not path.is_file():
            problems[name] = "shard listed in the manifest is missing"
            continue
        memory_key = (str(path.resolve()), *key)
        if _VERIFIED.get(memory_key) == want or cached.get(name) == [*key, want]:
            _VERIFIED[memory_key] = want
            continue
        if file_sha256(path) != want:
            problems[name] = "shard content does not match the manifest's sha256 (truncated, modified or corrupt)"
            continue
        _VERIFIED[memory_key] = want
        cached[name] = [*key, want]
        changed = True
    if changed:
        with contextlib.suppress(OutputError):  # a read-only shard folder: hash again next time
            write_text_atomic(directory / VERIFIED_NAME, json.dumps({"shards": cached}, sort_keys=True) + "\n")
    return problems


def verify_shards(directory: str | Path, manifest: Manifest | None = None) -> None:
    """DataError naming the first shard that is missing or does not match the manifest's sha256 (and how
    many more do); see :func:`shard_problems` for the caching."""
    directory = Path(directory)
    problems = shard_problems(directory, manifest)
    if problems:
        name, reason = next(iter(problems.items()))
        more = f" ({len(problems) - 1} more shards too)" if len(problems) > 1 else ""
        raise DataError(
            directory / name, f"{reason}{more}; run `stylegen render` again with the same --out to re-render it"
        )


class ShardReader:
    """Random access to the style samples of a shard directory, keyed by (scene, ref_view, light).

    Opens HDF5 files lazily (safe to construct before DataLoader workers fork). ``verify=True`` (the
    default) checks every shard's sha256 against the manifest with :func:`verify_shards` (cached: unchanged
    shards are hashed once); existence is always checked.
    """

    def __init__(self, directory: str | Path, verify: bool = True) -> None:
        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        self._where: dict[tuple[str, int, int], list[tuple[str, str]]] = {}
        if verify:
            verify_shards(self.directory, self.manifest)
        for entry in self.manifest.shards:
            path = self.directory / entry["name"]
            if not path.is_file():
                raise DataError(path, "shard listed in the manifest is missing")
            for name in entry["samples"]:
                scene, ref, light, _ = name.split("|")
                self._where.setdefault((scene, int(ref), int(light)), []).append((entry["name"], name))
        self._files: dict[str, h5py.File] = {}

    def __len__(self) -> int:
        return sum(len(v) for v in self._where.values())

    def keys(self) -> list[tuple[str, int, int]]:
        """The labeled samples (scene, ref_view, light) that have style variants."""
        return sorted(self._where)

    def variants(self, scene: str, ref_view: int, light: int) -> int:
        return len(self._where.get((scene, ref_view, light), []))

    def missing(self, keys: Sequence[tuple[str, int, int]]) -> list[tuple[str, int, int]]:
        """Which of ``keys`` have no style variant here."""
        return [k for k in keys if k not in self._where]

    def get(self, scene: str, ref_view: int, light: int, variant: int) -> StyleSample:
        """Style variant ``variant`` (index into the available ones) of a labeled sample."""
        options = self._where.get((scene, ref_view, light))
        if not options:
            raise KeyError(f"no style sample for {scene} view {ref_view} light {light} in {self.directory}")
        shard, name = options[variant % len(options)]
        if shard not in self._files:
            self._files[shard] = h5py.File(self.directory / shard, "r")
        group = self._files[shard][name]
        a = group.attrs
        return StyleSample(
            images=group["images"][()],
            scene=str(a["scene"]),
            ref_view=int(a["ref_view"]),
            view_ids=tuple(int(v) for v in a["view_ids"]),
            light=int(a["light"]),
            style_scene=str(a["style_scene"]),
            style_view=int(a["style_view"]),
            style_light=int(a["style_light"]),
            variant=int(a["variant"]),
        )

    def __iter__(self) -> Iterator[StyleSample]:
        for key in self.keys():
            for i in range(self.variants(*key)):
                yield self.get(*key, i)

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __getstate__(self) -> dict[str, Any]:  # open HDF5 handles do not survive pickling to workers
        state = self.__dict__.copy()
        state["_files"] = {}
        return state
