"""What the stylegen commands (fit-ae, sparse, fit-spn, render) share: their options as read and checked (STM
levels, the scene list, settings over a profile's table), the dataset as they open it (one root or several as one, and the views a
scene's pairs name), seeds per purpose, and the JSON-lines log beside an output file.

Reproducibility and reuse: every random choice is seeded by the run's seed and its purpose (a ``PURPOSE_*`` name)
through :mod:`common.runtime.seeding`, so a CPU run is repeated exactly. AE.pt and SPN.pt record every option
(``config``) and what the result depends on; when the file exists and that matches the request
(:func:`common.runtime.json_values.same_json`) the stage is skipped (``force`` retrains).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from torch.utils.data import Dataset

from common.data.datasets import MVSDataset
from common.errors import DataError, OutputError
from common.options import dataset_list_name
from stylegen.vgg import CHANNELS, RGB_LEVEL

S = TypeVar("S")
# The keys (after the run's seed) of stylegen's random draws (common.runtime.seeding.derive_seed).
PURPOSE_HELD_OUT, PURPOSE_POOL, PURPOSE_CROPS, PURPOSE_EVAL = "held-out", "pool", "crops", "eval"
PURPOSE_SAMPLES, PURPOSE_INIT = "samples", "init"


# ---------------------------------------------------------------------------------------------- options


def parse_levels(text: str) -> tuple[int, ...]:
    """Levels from text such as "5,4,3,2,1" or "rgb,1", deepest first (the STM's coarse-to-fine order, whatever
    the order given). "rgb" or 0 is WCT on raw RGB, which needs no decoder. ValueError for anything else."""
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    levels = [RGB_LEVEL if t == "rgb" else int(t) if t.isdigit() else -1 for t in names]
    bad = [t for t, k in zip(names, levels, strict=True) if k not in CHANNELS]
    if not names or bad:
        raise ValueError(f"levels are a comma-separated list of rgb (or 0) and 1..5, got {text!r}")
    if len(set(levels)) != len(levels):
        raise ValueError(f"levels repeat one: {text!r}")
    return tuple(sorted(levels, reverse=True))


def check_levels(levels: tuple[int, ...]) -> None:
    """ValueError unless ``levels`` (as :func:`parse_levels` returns them) holds at least one level and none
    twice: the ``check`` of the settings that take an STM level set."""
    if not levels or len(set(levels)) != len(levels):
        raise ValueError(f"must be distinct, at least one, got {levels}")


def stm_levels(
    ae_path: Path, ae_levels: Sequence[int], asked: Sequence[int] | None, user: str = "fit-spn"
) -> tuple[int, ...]:
    """The STM levels a stage (``user``, for the message) runs, deepest first: ``asked``, else the AE's;
    DataError naming AE.pt when there are none or it lacks a decoder for one (level 0, RGB WCT, needs none)."""
    levels = tuple(sorted(ae_levels if asked is None else asked, reverse=True))
    missing = [k for k in levels if k != RGB_LEVEL and k not in ae_levels]
    if missing or not levels:
        raise DataError(ae_path, f"has decoders for levels {sorted(ae_levels)}, {user} asks for {list(levels)}")
    return levels


# ---------------------------------------------------------------------------------------------- dataset


def open_dataset(data: Path, list_name: str, layout: str = "auto", **options: Any) -> MVSDataset:
    """The dataset without GT (no stage here reads it); DataError for bad data, before any work."""
    return MVSDataset(data, list_name=dataset_list_name(list_name), layout=layout, load_depth=False, **options)


class DatasetUnion(Dataset):
    """Several dataset roots as one sample list (fit-ae and fit-spn train on a labeled source and an unlabeled
    target together): samples root by root in the given order, each root's as :class:`MVSDataset` gives them.
    Scenes are named by their own names, which must differ between the roots; queries by scene go to its root."""

    def __init__(self, datasets: Sequence[MVSDataset]) -> None:
        if not datasets:
            raise ValueError("a dataset union needs at least one root")
        self.datasets = list(datasets)
        self._by_scene: dict[str, MVSDataset] = {}
        for dataset in self.datasets:
            for scene in dataset.scenes:
                if (other := self._by_scene.setdefault(scene, dataset)) is not dataset:
                    raise DataError(dataset.root, f"has a scene {scene!r}, as {other.root} does; rename one")
        self.keys = [key for dataset in self.datasets for key in dataset.keys]
        self._starts = np.cumsum([0] + [len(d) for d in self.datasets])

    @property
    def scenes(self) -> list[str]:
        """Every root's scenes, root by root."""
        return list(self._by_scene)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.keys):
            raise IndexError(f"sample {index} of {len(self.keys)}")
        root = int(np.searchsorted(self._starts, index, side="right")) - 1
        return self.datasets[root][index - int(self._starts[root])]

    def fingerprint(self) -> str:
        """:func:`roots_fingerprint` of the roots."""
        return roots_fingerprint(self.datasets)

    def pairs(self, scene: str) -> dict[int, tuple[int, ...]]:
        return self._by_scene[scene].pairs(scene)

    def input_size(self, scene: str) -> tuple[int, int]:
        return self._by_scene[scene].input_size(scene)

    def image_path(self, scene: str, view: int, light: int) -> Path:
        return self._by_scene[scene].image_path(scene, view, light)


def roots_fingerprint(datasets: Sequence[MVSDataset]) -> str:
    """One root: its :meth:`MVSDataset.fingerprint` (so a one-root result stays reusable); several: sha256
    over theirs in order."""
    prints = [d.fingerprint() for d in datasets]
    return prints[0] if len(prints) == 1 else hashlib.sha256(json.dumps(prints).encode()).hexdigest()


def open_datasets(roots: Sequence[Path], list_name: str, layout: str = "auto", **options: Any) -> DatasetUnion:
    """:func:`open_dataset` of every root (each with its own list ``list_name``, layout and options) as one."""
    return DatasetUnion([open_dataset(root, list_name, layout, **options) for root in roots])


def scene_views(pairs: Mapping[int, Sequence[int]]) -> list[int]:
    """Every view a scene's pair lists name, sorted."""
    return sorted(set(pairs) | {s for sources in pairs.values() for s in sources})


# ------------------------------------------------------------------------------------- seeds, records, logs


@dataclass(frozen=True)
class FitOutcome:
    """What fit-ae or fit-spn did: the file, whether it was already complete (nothing trained), its metrics."""

    path: Path
    skipped: bool
    metrics: dict[str, Any]


LogWriter = Callable[[Mapping[str, Any]], None]


@contextlib.contextmanager
def jsonl_log(path: Path, append: bool = False) -> Iterator[LogWriter]:
    """A fresh JSON-lines log at ``path`` (``append``: continued, for a resumed run); yields ``write(record)``
    (one line, flushed). A failed write (a full disk) is an OutputError naming the log."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, "a" if append else "w")  # noqa: SIM115 (closed below, whatever the block raises)
    except OSError as e:
        raise OutputError.from_os_error(path, e) from None

    def write(record: Mapping[str, Any]) -> None:
        try:
            f.write(json.dumps(record) + "\n")
            f.flush()
        except OSError as e:
            raise OutputError.from_os_error(path, e) from None

    try:
        yield write
    finally:
        with contextlib.suppress(OSError):  # a failed flush was reported by write()
            f.close()


def default_log(out: Path) -> Path:
    """The log beside an output file: ``AE.pt`` -> ``AE.pt.log.jsonl``."""
    return out.with_name(out.name + ".log.jsonl")
