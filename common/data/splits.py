"""Label splits: which sample units keep their GT depth ("labeled") and which do not ("unlabeled").

A sample unit is a (scene, reference view) pair named ``"scene/%08d"`` (:mod:`common.data.units`); every light of
a unit shares its label. Two modes, as in the paper: ``"scenes"`` (10%-S) labels whole scenes, so labeled
and unlabeled units never share a scene; ``"views"`` (10%-V) labels units drawn across all scenes. The number
labeled is ``round(ratio * count)`` rounded half up (count = scenes or units), drawn with
``numpy.random.default_rng(seed)`` from the sorted groups, so a split depends only on the set of units, the
ratio, the mode and the seed.

The split file (JSON, sorted keys, one id per line) records every parameter and the dataset fingerprint;
the trainer and stylegen refuse a split made for another dataset (:func:`check_split`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from common.data.io import write_text_atomic
from common.data.units import parse_unit
from common.errors import DataError

SplitMode = Literal["scenes", "views"]
SPLIT_MODES: tuple[str, ...] = ("scenes", "views")
SPLIT_VERSION = 1


@dataclass(frozen=True)
class Split:
    """A labeled/unlabeled partition of a dataset's sample units (both sorted, disjoint, non-empty).

    ratio: the requested labeled share mu; mode: "scenes" or "views"; seed: the draw's seed;
    fingerprint: the dataset's fingerprint (``MVSDataset.fingerprint()``); dataset: informational, e.g.
    the root path; version: the split file format version.
    """

    labeled: tuple[str, ...]
    unlabeled: tuple[str, ...]
    ratio: float
    mode: SplitMode
    seed: int
    fingerprint: str
    dataset: str = ""
    version: int = SPLIT_VERSION


def labeled_count(ratio: float, count: int) -> int:
    """``round(ratio * count)`` rounded half up (10% of 5 scenes labels one, not Python's round-half-even 0)."""
    return math.floor(ratio * count + 0.5)


def make_split(
    units: Sequence[str],
    fingerprint: str,
    ratio: float = 0.1,
    mode: SplitMode = "scenes",
    seed: int = 0,
    dataset: str = "",
) -> Split:
    """Draw a label split of ``units`` (unit ids ``"scene/%08d"``, any order, no duplicates).

    ``ratio`` (0 < ratio < 1) is the labeled share of scenes (mode "scenes") or of units (mode "views").
    ValueError for a bad ratio, mode or seed, malformed or duplicate ids, and for a draw that would leave
    either side empty (too few scenes/units for this ratio).
    """
    _check_parameters(ratio, mode, seed, fingerprint, dataset)
    scene_of = {u: parse_unit(u)[0] for u in units}
    duplicates = sorted(u for u, n in Counter(units).items() if n > 1)
    if duplicates:
        raise ValueError(f"duplicate unit ids, e.g. {duplicates[0]!r} ({len(duplicates)} in all)")
    ordered = sorted(scene_of)
    group_of = scene_of if mode == "scenes" else {u: u for u in ordered}
    groups = sorted(set(group_of.values()))
    what = "scenes" if mode == "scenes" else "units"
    num_labeled = labeled_count(ratio, len(groups))
    if not 0 < num_labeled < len(groups):
        raise ValueError(
            f"ratio {ratio} of {len(groups)} {what} labels {num_labeled}: a split needs at least one labeled "
            f"and one unlabeled {what[:-1]}; change the ratio or the mode"
        )
    order = np.random.default_rng(seed).permutation(len(groups))
    chosen = {groups[k] for k in order[:num_labeled]}
    labeled = tuple(u for u in ordered if group_of[u] in chosen)
    unlabeled = tuple(u for u in ordered if group_of[u] not in chosen)
    return Split(labeled, unlabeled, float(ratio), mode, int(seed), fingerprint, dataset)


def write_split(path: str | Path, split: Split) -> None:
    """Write ``split`` as JSON (atomically): sorted keys, indented, one unit id per line."""
    record = asdict(split)
    record["labeled"], record["unlabeled"] = sorted(split.labeled), sorted(split.unlabeled)
    write_text_atomic(path, json.dumps(record, indent=2, sort_keys=True) + "\n")


def read_split(path: str | Path) -> Split:
    """Read and validate a split file written by :func:`write_split`.

    DataError naming the file for unreadable JSON, missing or unknown keys, wrong types, bad parameters,
    malformed or duplicate unit ids, an empty side, labeled/unlabeled overlap, or (mode "scenes") a scene
    on both sides.
    """
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read split file: {e}") from None
    except json.JSONDecodeError as e:
        raise DataError(path, f"not valid JSON ({e.msg}, column {e.colno})", e.lineno) from None
    if not isinstance(record, dict):
        raise DataError(path, f"expected a JSON object, found {type(record).__name__}")
    _check_keys(path, record)
    try:
        _check_parameters(record["ratio"], record["mode"], record["seed"], record["fingerprint"], record["dataset"])
    except ValueError as e:
        raise DataError(path, str(e)) from None
    if record["version"] != SPLIT_VERSION:
        raise DataError(path, f"split file version {record['version']}, this code reads version {SPLIT_VERSION}")
    labeled = _unit_list(path, record, "labeled")
    unlabeled = _unit_list(path, record, "unlabeled")
    overlap = sorted(set(labeled) & set(unlabeled))
    if overlap:
        raise DataError(path, f"{len(overlap)} units are both labeled and unlabeled, e.g. {overlap[0]!r}")
    if record["mode"] == "scenes":
        shared = sorted({parse_unit(u)[0] for u in labeled} & {parse_unit(u)[0] for u in unlabeled})
        if shared:
            raise DataError(path, f"mode 'scenes' but scene {shared[0]!r} has labeled and unlabeled units")
    return Split(
        labeled,
        unlabeled,
        float(record["ratio"]),
        record["mode"],
        record["seed"],
        record["fingerprint"],
        record["dataset"],
        record["version"],
    )


def check_split(split: Split, fingerprint: str, path: str | Path, units: Iterable[str] | None = None) -> None:
    """DataError (naming the split file ``path``) unless ``split`` was made for the dataset ``fingerprint`` and,
    when the dataset's ``units`` are given, names only units it has (a hand-edited file keeps its fingerprint:
    an unknown scene or view is refused here, naming the split file and the units, not the dataset)."""
    if split.fingerprint != fingerprint:
        made_for = f"{split.fingerprint} ({split.dataset})" if split.dataset else split.fingerprint
        raise DataError(
            path,
            f"split was made for dataset {made_for}, this dataset is {fingerprint}; "
            "make a new split for it ('trainer split')",
        )
    if units is None:
        return
    known = set(units)
    for key, listed in (("labeled", split.labeled), ("unlabeled", split.unlabeled)):
        unknown = [u for u in listed if u not in known]
        if unknown:
            scenes = {parse_unit(u)[0] for u in known}
            what = ", ".join(
                f"{u} ({'unknown view' if parse_unit(u)[0] in scenes else 'unknown scene'})" for u in unknown[:5]
            )
            raise DataError(
                path,
                f"{key!r} names {len(unknown)} unit(s) the dataset does not have: {what}"
                f"{' ...' if len(unknown) > 5 else ''}; was the file edited? make a new split ('trainer split')",
            )


_FIELD_TYPES: dict[str, tuple[type, ...]] = {
    "labeled": (list,),
    "unlabeled": (list,),
    "ratio": (int, float),
    "mode": (str,),
    "seed": (int,),
    "fingerprint": (str,),
    "dataset": (str,),
    "version": (int,),
}


def _check_keys(path: Path, record: dict) -> None:
    missing = sorted(set(_FIELD_TYPES) - set(record))
    unknown = sorted(set(record) - set(_FIELD_TYPES))
    if missing or unknown:
        raise DataError(path, f"split file keys: missing {missing}, unknown {unknown}; expected {sorted(_FIELD_TYPES)}")
    for key, types in _FIELD_TYPES.items():
        value = record[key]
        if isinstance(value, bool) or not isinstance(value, types):
            want = " or ".join(t.__name__ for t in types)
            raise DataError(path, f"{key!r} must be {want}, found {type(value).__name__} {value!r:.60}")


def _unit_list(path: Path, record: dict, key: str) -> tuple[str, ...]:
    units = record[key]
    if not units:
        raise DataError(path, f"{key!r} is empty: a split needs labeled and unlabeled units")
    for u in units:
        try:
            parse_unit(u)
        except ValueError as e:
            raise DataError(path, f"{key!r}: {e}") from None
    duplicates = sorted(u for u, n in Counter(units).items() if n > 1)
    if duplicates:
        raise DataError(path, f"{key!r} lists {duplicates[0]!r} more than once")
    return tuple(sorted(units))


def _check_parameters(ratio: float, mode: str, seed: int, fingerprint: str, dataset: str) -> None:
    """ValueError unless 0 < ratio < 1, mode is known, seed is a non-negative int and the strings are strings."""
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio < 1:
        raise ValueError(f"ratio must be a number with 0 < ratio < 1, got {ratio!r}")
    if mode not in SPLIT_MODES:
        raise ValueError(f"unknown split mode {mode!r}; expected one of {list(SPLIT_MODES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(fingerprint, str) or not fingerprint:
        raise ValueError(f"fingerprint must be a non-empty string, got {fingerprint!r}")
    if not isinstance(dataset, str):
        raise ValueError(f"dataset must be a string, got {dataset!r}")


def split_fingerprint(split: Split) -> str:
    """sha256 hex of a split's content (units, ratio, mode, seed, dataset fingerprint, version; not the
    informational ``dataset`` path): what a shard manifest records as ``split_fingerprint``."""
    record = asdict(split)
    record.pop("dataset")
    record["labeled"], record["unlabeled"] = sorted(split.labeled), sorted(split.unlabeled)
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()
