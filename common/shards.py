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
  ``style_light`` (int) naming the unlabeled sample whose reference image gave the style; ``variant`` (int,
  0..K-1).

``manifest.json``::

    {"format": "sda-mvs-shards", "version": 1,
     "split_fingerprint": str, "dataset_fingerprint": str,
     "image_size": [W, H], "num_views": V, "variants": K,
     "config": {... the stylegen render configuration, seeds included ...},
     "figures": {... measurements the renderer made of itself ...},
     "shards": [{"name": "shard-00000.h5", "sha256": str, "samples": [sample names ...]}, ...]}

Files written with h5py are byte-identical for identical content (no time stamps are tracked), so a
resumed render can be compared with an uninterrupted one by the manifest's hashes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from common.errors import DataError
from common.io import atomic_path, write_text_atomic

FORMAT_VERSION = 1
SHARD_FORMAT = "sda-mvs-shard"
MANIFEST_FORMAT = "sda-mvs-shards"
MANIFEST_NAME = "manifest.json"


def shard_name(index: int) -> str:
    """File name of shard ``index``."""
    return f"shard-{index:05d}.h5"


def sample_name(scene: str, ref_view: int, light: int, variant: int) -> str:
    """Group name of one style-augmented sample inside a shard."""
    return f"{scene}|{ref_view:08d}|{light}|{variant}"


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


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

    The file appears under its final name only when the block ends without error (temp name + rename).
    """

    def __init__(self, path: str | Path, index: int, compression: str | None = "gzip") -> None:
        self.path = Path(path)
        self.index = index
        self.compression = compression
        self.names: list[str] = []
        self._ctx = atomic_path(self.path)
        self._file: h5py.File | None = None

    def __enter__(self) -> ShardWriter:
        tmp = self._ctx.__enter__()
        self._file = h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=True)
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
        self._file.close()
        self._ctx.__exit__(exc_type, exc, tb)


@dataclass
class Manifest:
    """The shard directory's table of contents (see the module docstring)."""

    split_fingerprint: str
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


class ShardReader:
    """Random access to the style samples of a shard directory, keyed by (scene, ref_view, light).

    Opens HDF5 files lazily (safe to construct before DataLoader workers fork). ``verify=True`` checks
    every shard's sha256 against the manifest (reads everything once); existence is always checked.
    """

    def __init__(self, directory: str | Path, verify: bool = False) -> None:
        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        self._where: dict[tuple[str, int, int], list[tuple[str, str]]] = {}
        for entry in self.manifest.shards:
            path = self.directory / entry["name"]
            if not path.is_file():
                raise DataError(path, "shard listed in the manifest is missing")
            if verify and sha256_file(path) != entry["sha256"]:
                raise DataError(path, "shard content does not match the manifest's sha256 (modified or corrupt)")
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
