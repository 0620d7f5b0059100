"""common.data.splits: deterministic label splits by scenes (10%-S) or units (10%-V), the split file, refusals."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from common.data.splits import (
    SPLIT_VERSION,
    Split,
    check_split,
    labeled_count,
    make_split,
    read_split,
    write_split,
)
from common.data.units import parse_unit, unit_id
from common.errors import DataError

FINGERPRINT = "3f2a" * 16
SCENES = [f"scan{n}" for n in (1, 2, 4, 9, 10, 11, 12, 13, 15, 23)]
UNITS = [f"{scene}/{ref:08d}" for scene in SCENES for ref in range(5)]  # 10 scenes x 5 views = 50 units


def shuffled(units: list[str], seed: int) -> list[str]:
    return [units[k] for k in np.random.default_rng(seed).permutation(len(units))]


def scenes_of(units: tuple[str, ...]) -> set[str]:
    return {u.rsplit("/", 1)[0] for u in units}


# ------------------------------------------------------------------------------------------ make_split


@pytest.mark.parametrize("mode", ["scenes", "views"])
def test_split_is_a_deterministic_partition(mode: str) -> None:
    split = make_split(shuffled(UNITS, 0), FINGERPRINT, ratio=0.2, mode=mode, seed=3, dataset="/data/dtu")
    assert split == make_split(UNITS, FINGERPRINT, ratio=0.2, mode=mode, seed=3, dataset="/data/dtu")
    assert split == make_split(shuffled(UNITS, 1), FINGERPRINT, ratio=0.2, mode=mode, seed=3, dataset="/data/dtu")
    assert sorted(split.labeled + split.unlabeled) == sorted(UNITS)
    assert not set(split.labeled) & set(split.unlabeled)
    assert list(split.labeled) == sorted(split.labeled) and list(split.unlabeled) == sorted(split.unlabeled)
    assert (split.ratio, split.mode, split.seed, split.fingerprint, split.dataset, split.version) == (
        0.2,
        mode,
        3,
        FINGERPRINT,
        "/data/dtu",
        SPLIT_VERSION,
    )


def test_different_seeds_differ() -> None:
    views = {make_split(UNITS, FINGERPRINT, mode="views", seed=s).labeled for s in range(5)}
    assert len(views) == 5
    scenes = {make_split(UNITS, FINGERPRINT, ratio=0.3, mode="scenes", seed=s).labeled for s in range(5)}
    assert len(scenes) > 1


def test_scenes_mode_labels_whole_scenes() -> None:
    for seed in range(5):
        split = make_split(UNITS, FINGERPRINT, ratio=0.3, mode="scenes", seed=seed)
        assert not scenes_of(split.labeled) & scenes_of(split.unlabeled)
        assert len(scenes_of(split.labeled)) == 3 and len(split.labeled) == 15
        for scene in scenes_of(split.labeled):  # every unit of a labeled scene is labeled
            assert {u for u in UNITS if u.startswith(scene + "/")} <= set(split.labeled)


def test_views_mode_spreads_over_scenes() -> None:
    split = make_split(UNITS, FINGERPRINT, ratio=0.2, mode="views", seed=0)
    assert len(split.labeled) == 10
    assert len(scenes_of(split.labeled)) > 1 and scenes_of(split.labeled) & scenes_of(split.unlabeled)


@pytest.mark.parametrize(
    "ratio, mode, expected",
    [
        (0.1, "scenes", 5),  # 1 of 10 scenes, 5 units each
        (0.25, "scenes", 15),  # 2.5 scenes rounds half up to 3
        (0.5, "scenes", 25),
        (0.1, "views", 5),
        (0.33, "views", 17),  # 16.5 units rounds half up to 17
        (0.9, "views", 45),
    ],
)
def test_number_labeled(ratio: float, mode: str, expected: int) -> None:
    assert len(make_split(UNITS, FINGERPRINT, ratio=ratio, mode=mode).labeled) == expected


def test_labeled_count_rounds_half_up() -> None:
    assert [labeled_count(0.1, n) for n in (5, 14, 15, 79)] == [1, 1, 2, 8]
    assert labeled_count(0.5, 5) == 3 and round(0.5 * 5) == 2  # not Python's round-half-even


def test_dtu_ten_percent_of_scenes() -> None:
    units = [f"scan{s}/{v:08d}" for s in range(1, 80) for v in range(49)]
    split = make_split(units, FINGERPRINT)  # defaults: ratio 0.1, mode "scenes", seed 0
    assert len(scenes_of(split.labeled)) == 8 and len(split.labeled) == 8 * 49


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        ({"ratio": 0.04}, "labels 0"),  # 0.4 of a scene
        ({"ratio": 0.96}, "labels 10"),  # no unlabeled scene left
        ({"ratio": 0.009, "mode": "views"}, "ratio 0.009 of 50 units labels 0"),
        ({"ratio": 0.0}, "0 < ratio < 1"),
        ({"ratio": 1.0}, "0 < ratio < 1"),
        ({"ratio": -0.1}, "0 < ratio < 1"),
        ({"ratio": float("nan")}, "0 < ratio < 1"),
        ({"ratio": "0.1"}, "0 < ratio < 1"),
        ({"mode": "rows"}, "unknown split mode 'rows'"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"seed": 1.5}, "seed must be a non-negative integer"),
    ],
)
def test_make_split_refusals(kwargs: dict, expected: str) -> None:
    with pytest.raises(ValueError, match=re.escape(expected)):
        make_split(UNITS, FINGERPRINT, **kwargs)


@pytest.mark.parametrize(
    "units, expected",
    [
        (UNITS + ["scan1/00000002"], "duplicate unit ids, e.g. 'scan1/00000002'"),
        (UNITS + ["scan1/12"], "not 'scene/%08d'"),
        (UNITS + ["scan1"], "not 'scene/%08d'"),
        (UNITS + ["/00000001"], "not 'scene/%08d'"),
        (UNITS + [7], "not 'scene/%08d'"),
        ([], "labels 0"),
    ],
)
def test_make_split_refuses_bad_units(units: list, expected: str) -> None:
    with pytest.raises(ValueError, match=expected):
        make_split(units, FINGERPRINT)


def test_make_split_refuses_empty_fingerprint() -> None:
    with pytest.raises(ValueError, match="fingerprint must be a non-empty string"):
        make_split(UNITS, "")


def test_unit_scene() -> None:
    assert parse_unit("scan1/00000048")[0] == "scan1"
    assert parse_unit("tanks/Family/00000003")[0] == "tanks/Family"  # the scene is what precedes the last "/"


@pytest.mark.parametrize("scene, ref", [("scan1", 0), ("scan1", 48), ("tanks/Family", 3), ("s", 123456789)])
def test_unit_id_and_parse_unit_round_trip(scene: str, ref: int) -> None:
    text = unit_id(scene, ref)
    assert parse_unit(text) == (scene, ref) and unit_id(*parse_unit(text)) == text
    assert text == f"{scene}/{ref:08d}"


@pytest.mark.parametrize(
    "text", ["scan1/12", "scan1", "/00000001", "scan1/", "scan1/0000000x", "scan1/000000001", "scan1/00000001\n", 7]
)
def test_parse_unit_refuses_a_malformed_id(text: object) -> None:
    with pytest.raises(ValueError, match=re.escape(f"unit id {text!r} is not 'scene/%08d'")):
        parse_unit(text)  # type: ignore[arg-type]


@pytest.mark.parametrize("scene, ref", [("", 1), ("scan1", -1)])
def test_unit_id_refuses_what_it_cannot_name(scene: str, ref: int) -> None:
    with pytest.raises(ValueError, match="a unit needs a scene name and a reference view >= 0"):
        unit_id(scene, ref)


# ------------------------------------------------------------------------------------------ split file


def test_split_file_round_trip_and_layout(tmp_path: Path) -> None:
    split = make_split(UNITS, FINGERPRINT, ratio=0.2, mode="views", seed=7, dataset="/data/dtu")
    path = tmp_path / "splits" / "split.json"
    write_split(path, split)
    assert read_split(path) == split
    assert [p.name for p in path.parent.iterdir()] == ["split.json"]  # atomic: no temp file left
    text = path.read_text()
    record = json.loads(text)
    assert list(record) == sorted(record)  # sorted keys
    assert {k: record[k] for k in ("dataset", "fingerprint", "mode", "ratio", "seed", "version")} == {
        "dataset": "/data/dtu",
        "fingerprint": FINGERPRINT,
        "mode": "views",
        "ratio": 0.2,
        "seed": 7,
        "version": SPLIT_VERSION,
    }
    assert record["labeled"] == sorted(split.labeled) and record["unlabeled"] == sorted(split.unlabeled)
    assert len(text.splitlines()) > len(UNITS)  # human-readable: one id per line
    assert f'    "{split.labeled[0]}",' in text.splitlines()


def split_record() -> dict:
    split = make_split(UNITS, FINGERPRINT, ratio=0.2, mode="scenes", seed=0)
    return {
        "labeled": list(split.labeled),
        "unlabeled": list(split.unlabeled),
        "ratio": 0.2,
        "mode": "scenes",
        "seed": 0,
        "fingerprint": FINGERPRINT,
        "dataset": "",
        "version": SPLIT_VERSION,
    }


def read_error(tmp_path: Path, content: str | dict) -> str:
    path = tmp_path / "split.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(DataError) as info:
        read_split(path)
    assert str(info.value).startswith(f"{path}")
    return str(info.value)


def edited(**changes) -> dict:
    record = split_record()
    for key, value in changes.items():
        if value is None:
            del record[key]
        else:
            record[key] = value
    return record


def test_read_split_accepts_the_reference_record(tmp_path: Path) -> None:
    (tmp_path / "split.json").write_text(json.dumps(split_record()))
    assert read_split(tmp_path / "split.json") == make_split(UNITS, FINGERPRINT, ratio=0.2, seed=0)


@pytest.mark.parametrize(
    "record, expected",
    [
        (edited(seed=None), "missing ['seed']"),
        (edited(labeled=None, fingerprint=None), "missing ['fingerprint', 'labeled']"),
        ({**split_record(), "comment": "x"}, "unknown ['comment']"),
        (edited(labeled="scan1/00000000"), "'labeled' must be list, found str"),
        (edited(ratio="0.2"), "'ratio' must be int or float, found str"),
        (edited(ratio=True), "'ratio' must be int or float, found bool"),
        (edited(seed=1.0), "'seed' must be int, found float"),
        (edited(version="1"), "'version' must be int, found str"),
        (edited(ratio=1.5), "0 < ratio < 1"),
        (edited(mode="rows"), "unknown split mode 'rows'"),
        (edited(fingerprint=""), "fingerprint must be a non-empty string"),
        (edited(version=SPLIT_VERSION + 1), f"split file version {SPLIT_VERSION + 1}"),
        (edited(labeled=[]), "'labeled' is empty"),
        (edited(unlabeled=[]), "'unlabeled' is empty"),
        (edited(labeled=["scan1/1"]), "'labeled': unit id 'scan1/1' is not 'scene/%08d'"),
        (edited(labeled=[3]), "'labeled': unit id 3 is not"),
        (edited(labeled=["scan1/00000000", "scan1/00000000"]), "lists 'scan1/00000000' more than once"),
    ],
)
def test_read_split_validates(tmp_path: Path, record: dict, expected: str) -> None:
    assert expected in read_error(tmp_path, record)


def test_read_split_refuses_overlap(tmp_path: Path) -> None:
    record = split_record()
    record["labeled"].append(record["unlabeled"][0])
    message = read_error(tmp_path, record)
    assert "1 units are both labeled and unlabeled" in message and record["unlabeled"][0] in message


def test_read_split_refuses_a_scene_on_both_sides_in_scenes_mode(tmp_path: Path) -> None:
    record = split_record()
    moved = record["unlabeled"].pop(0)
    record["labeled"].append(moved)
    message = read_error(tmp_path, record)
    assert f"scene {parse_unit(moved)[0]!r} has labeled and unlabeled units" in message
    record["mode"] = "views"  # the same partition is a valid views split
    (tmp_path / "views.json").write_text(json.dumps(record))
    assert read_split(tmp_path / "views.json").mode == "views"


def test_read_split_bad_json(tmp_path: Path) -> None:
    message = read_error(tmp_path, '{\n  "labeled": [\n    "scan1/00000000",\n  ]\n}')
    assert f"{tmp_path / 'split.json'}:4:" in message and "not valid JSON" in message
    assert "expected a JSON object, found list" in read_error(tmp_path, "[]")
    with pytest.raises(DataError, match="cannot read split file"):
        read_split(tmp_path / "missing.json")


# ---------------------------------------------------------------------------------------- fingerprint


def test_check_split_fingerprint(tmp_path: Path) -> None:
    split = make_split(UNITS, FINGERPRINT, dataset="/data/dtu")
    check_split(split, FINGERPRINT, tmp_path / "split.json")
    with pytest.raises(DataError) as info:
        check_split(split, "other-dataset", tmp_path / "split.json")
    message = str(info.value)
    assert message.startswith(f"{tmp_path / 'split.json'}: split was made for dataset {FINGERPRINT} (/data/dtu)")
    assert "this dataset is other-dataset" in message


def test_split_is_frozen() -> None:
    split = make_split(UNITS, FINGERPRINT)
    assert isinstance(split, Split)
    with pytest.raises(AttributeError):
        split.seed = 1  # type: ignore[misc]


def test_split_command_refuses_bad_input_with_one_line(synth_root: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from trainer.cli import app

    out = tmp_path / "split.json"
    missing = CliRunner().invoke(app, ["split", "--data", str(tmp_path / "nope"), "--out", str(out)])
    assert missing.exit_code == 1 and "dataset root is not a folder" in missing.output
    ratio = CliRunner().invoke(app, ["split", "--data", str(synth_root), "--out", str(out), "--ratio", "1.5"])
    assert ratio.exit_code == 2 and "Invalid value for '--ratio'" in ratio.output  # refused as the line is read
    assert not out.exists()
    made = CliRunner().invoke(app, ["split", "--data", str(synth_root), "--out", str(out), "--ratio", "0.5"])
    assert made.exit_code == 0 and out.exists(), made.output


def test_check_split_names_the_split_file_for_units_the_dataset_lacks(tmp_path: Path) -> None:
    """A hand-edited split keeps its fingerprint: an unknown scene or view is refused naming the split file."""
    split = make_split(UNITS, FINGERPRINT, dataset="/data/dtu")
    check_split(split, FINGERPRINT, tmp_path / "split.json", UNITS)
    scene = parse_unit(split.labeled[0])[0]
    for unit, what in ((unit_id("nosuchscene", 0), "unknown scene"), (unit_id(scene, 9999), "unknown view")):
        edited = dataclasses.replace(split, labeled=tuple(sorted({*split.labeled[1:], unit})))
        with pytest.raises(DataError) as info:
            check_split(edited, FINGERPRINT, tmp_path / "split.json", UNITS)
        message = str(info.value)
        assert message.startswith(f"{tmp_path / 'split.json'}: 'labeled' names 1 unit(s) the dataset does not have")
        assert f"{unit} ({what})" in message
