"""The probe of issue 28, through the real CLIs on the tiny synthetic dataset: wrong geometry (cams that are
no camera, hand-edited splits, GT that cannot teach) and settings that make a run a no-op are refused before
any work, each naming its culprit (the file and line, the split file, the option or the config file's key);
exit 1, no traceback, nothing written under the output name. Each case breaks a private copy of the probe's
inputs (cli_runs.Probe); skip-bad and the warnings (GT that cannot teach, a principal point just outside the
image) are checked after the refusals.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.data.io import read_pfm, write_image, write_pfm
from tests.bad_input.cli_runs import SCENE, Probe, copy_data, fit_args, run, split_args

# The synthetic cams' layout: extrinsic rows on lines 2-5, intrinsic rows on 8-10, the depth line on 12.
E_ROW_1, E_ROW_2, K_ROW_1, K_ROW_3, DEPTH_LINE = 2, 3, 8, 10, 12


def edit_cam(data: Path, view: int, line: int, edit: Callable[[str], str]) -> Path:
    """Replace 1-based line ``line`` of view ``view``'s cam file by ``edit(line)``; returns the file."""
    path = data / SCENE / "cams" / f"{view:08d}_cam.txt"
    lines = path.read_text().splitlines()
    lines[line - 1] = edit(lines[line - 1])
    path.write_text("\n".join(lines) + "\n")
    return path


def negate(line: str, columns: slice) -> str:
    values = line.split()
    values[columns] = [str(-float(v)) for v in values[columns]]
    return " ".join(values)


def cam_edit(
    view: int, line: int, edit: Callable[[str], str], named: int | None = None
) -> Callable[[Path], tuple[Path, str]]:
    """A breakage of one cam line; the message must name the file and that line (or line ``named``)."""

    def make(data: Path) -> tuple[Path, str]:
        return edit_cam(data, view, line, edit), f":{named or line}:"

    return make


def text_after_depth(data: Path) -> tuple[Path, str]:
    path = data / SCENE / "cams" / "00000002_cam.txt"
    path.write_text(path.read_text() + "\n192 0.5 extra\n")
    return path, f":{DEPTH_LINE + 2}:"


CAMS: dict[str, tuple[Callable[[Path], tuple[Path, str]], str]] = {
    # a flipped axis, as a buggy converter writes it: the second row of R negated, det -1 (named: the block)
    "reflection": (cam_edit(1, E_ROW_2, lambda ln: negate(ln, slice(0, 3)), named=E_ROW_1), "a reflection"),
    "negative-focal": (cam_edit(2, K_ROW_1, lambda ln: negate(ln, slice(0, 1))), "focal length fx"),
    "k-last-row": (cam_edit(3, K_ROW_3, lambda ln: "0.001 0 1"), "intrinsic last row must be 0 0 1"),
    "text-after-depth": (text_after_depth, "text after the depth line"),
    "principal-point-far-outside": (
        cam_edit(1, K_ROW_1, lambda ln: " ".join([*ln.split()[:2], "500"])),
        "principal point cx = 500 lies",
    ),
}


@dataclass(frozen=True)
class Case:
    """``make(probe, tmp)`` breaks something and returns (cli, args, the culprit the message must name, the
    output that must not appear); the message must also say ``says``; the exit status ``code`` (1: refused
    by the command, 2: an option's value refused while the command line is read)."""

    make: Callable[[Probe, Path], tuple[str, list[object], str, Path]]
    says: str
    code: int = 1


def bad_cam(command: str, breakage: Callable[[Path], tuple[Path, str]]) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        data = copy_data(probe, tmp)
        cam, line = breakage(data)
        args = split_args(data, tmp / "out" / "split.json") if command == "split" else fit_args(data, tmp / "out")
        return "trainer", args, f"{cam}{line}", tmp / "out"

    return make


def edited_split(unit: Callable[[str], str]) -> Callable[[Probe, Path], tuple]:
    """The probe's split with its first labeled unit renamed by ``unit``, kept valid JSON and sorted."""

    def make(probe: Probe, tmp: Path) -> tuple:
        record = json.loads(probe.split.read_text())
        record["labeled"] = sorted([unit(record["labeled"][0]), *record["labeled"][1:]])
        path = tmp / "edited.json"
        path.write_text(json.dumps(record, indent=2))
        args = fit_args(probe.data, tmp / "out", "--split", path)
        args[args.index("--labels") + 1] = "split"
        return "trainer", args, str(path), tmp / "out"

    return make


def fit_with(*extra: object, culprit: str) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        return "trainer", fit_args(probe.data, tmp / "out", *extra), culprit, tmp / "out"

    return make


def stylegen_lr(command: str, value: str) -> Callable[[Probe, Path], tuple]:
    """``stylegen fit-ae`` / ``fit-spn`` with ``--lr value``; the option must be named."""

    def make(probe: Probe, tmp: Path) -> tuple:
        out = tmp / "out.pt"
        models = ["--ae", probe.ae, "--sparse", tmp / "sparse"] if command == "fit-spn" else ["--encoder", "random"]
        args = [command, "--data", probe.data, "--out", out, *models, "--lr", value]
        return "stylegen", [str(a) for a in args], "--lr", out

    return make


def config_file(text: str) -> Callable[[Probe, Path], tuple]:
    """fit with ``--config`` a file holding ``text``; the file must be named."""

    def make(probe: Probe, tmp: Path) -> tuple:
        path = tmp / "run.toml"
        path.write_text(text)
        return "trainer", fit_args(probe.data, tmp / "out", "--config", path), str(path), tmp / "out"

    return make


def negative_gt(probe: Probe, tmp: Path) -> tuple:
    """Every GT depth map of every scene negated: no labeled unit has a usable pixel."""
    data = copy_data(probe, tmp)
    for pfm in sorted(data.glob("*/depths/*.pfm")):
        write_pfm(pfm, -read_pfm(pfm))
    return "trainer", fit_args(data, tmp / "out"), str(data / SCENE / "depths" / "00000000.pfm"), tmp / "out"


CASES: dict[str, Case] = {
    **{
        f"cam-{name}-{command}": Case(bad_cam(command, breakage), says)
        for name, (breakage, says) in CAMS.items()
        for command in ("split", "fit")
    },
    "split-unknown-scene": Case(edited_split(lambda u: "nosuchscene/00000000"), "(unknown scene)"),
    "split-unknown-view": Case(edited_split(lambda u: u.split("/")[0] + "/00000099"), "(unknown view)"),
    # an option's value is refused while the command line is read (exit 2, typer's message naming the flag)
    "fit-lr-0": Case(fit_with("--lr", "0", culprit="--lr"), "must be > 0", code=2),
    "fit-lr-negative": Case(fit_with("--lr", "-0.001", culprit="--lr"), "must be > 0", code=2),
    "fit-lr-nan": Case(fit_with("--lr", "nan", culprit="--lr"), "must be a finite number", code=2),
    "fit-lr-inf": Case(fit_with("--lr", "inf", culprit="--lr"), "must be a finite number", code=2),
    **{
        f"{command}-lr-{value}": Case(stylegen_lr(command, value), says, code=2)
        for command in ("fit-ae", "fit-spn")
        for value, says in (("0", "must be > 0"), ("-0.001", "must be > 0"), ("nan", "must be a finite number"))
    },
    "fit-weights-all-zero": Case(fit_with("--sup-weight", "0", culprit="--sup-weight"), "weighted zero"),
    "fit-stage-weights-all-zero": Case(
        fit_with("--stage-weights", "0,0,0", culprit="--stage-weights"), "weighted zero"
    ),
    "config-augment-unknown-key": Case(
        config_file("[augment]\nbrightnes = 0.1\n"), "unknown key(s) ['brightnes'] in the [augment] table"
    ),
    "config-augment-out-of-range": Case(config_file("[augment]\nhue = 2.0\n"), "augment: hue must lie in"),
    "config-epochs-0": Case(config_file("epochs = 0\n"), "epochs must be >= 1"),
    "config-lr-0": Case(config_file("lr = 0.0\n"), "lr must be > 0"),
    "config-negative-weight": Case(config_file("consis_weight = -0.1\n"), "consis_weight must be >= 0"),
    "gt-all-negative": Case(negative_gt, "has a usable GT pixel"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_wrong_geometry_and_no_op_settings_are_refused_naming_the_culprit(
    probe: Probe, tmp_path: Path, name: str
) -> None:
    case = CASES[name]
    cli, args, culprit, absent = case.make(probe, tmp_path)
    code, output = run(cli, *args)
    assert code == case.code, output
    if code == 1:
        assert output.startswith("error: ") or "\nerror: " in output, output
    else:
        assert f"Invalid value for '{culprit}'" in output, output
    assert culprit in output and case.says in output, output
    assert "Traceback" not in output
    assert not absent.exists(), f"{absent} was written"


def test_prepare_that_cannot_register_says_its_work_is_kept(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    for i in range(3):
        write_image(tmp_path / "noise" / f"n{i}.png", rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    code, output = run("trainer", "prepare", "--images", tmp_path / "noise", "--out", tmp_path / "out", "--quiet")
    assert code == 1, output
    assert str(tmp_path / "noise") in output and "Traceback" not in output, output
    assert f"the work so far is kept in {tmp_path / 'out' / '.prepare' / 'noise'}" in output, output
    assert not (tmp_path / "out" / "noise").exists()


# ------------------------------------------------------------------------------- what is read, with a word


@pytest.mark.parametrize("name", ["reflection", "negative-focal", "text-after-depth"])
def test_skip_bad_drops_a_view_whose_cam_is_no_camera_and_counts_it(
    probe: Probe, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    data = copy_data(probe, tmp_path)
    cam, line = CAMS[name][0](data)
    monkeypatch.setenv("SDA_MVS_SKIP_BAD", "1")
    code, output = run("trainer", *split_args(data, tmp_path / "split.json"))
    assert code == 0, output
    warned = [part for part in output.split("warning: ") if f"{cam}{line}" in part]
    assert len(warned) == 1 and f"scene {SCENE}: 1 view(s) dropped:" in warned[0], output
    view = int(cam.name[:8])
    assert f"-> view {view} dropped" in warned[0] and (tmp_path / "split.json").is_file()


def test_gt_that_cannot_teach_is_warned_about_once_naming_the_files(probe: Probe, tmp_path: Path) -> None:
    data = copy_data(probe, tmp_path)
    empty, far = data / SCENE / "depths" / "00000001.pfm", data / SCENE / "depths" / "00000002.pfm"
    write_pfm(empty, np.zeros_like(read_pfm(empty)))
    write_pfm(far, read_pfm(far) * 100)  # every valid depth far behind the cam's range
    code, output = run("trainer", *fit_args(data, tmp_path / "out"))
    assert code == 0, output
    warned = [part for part in output.split("warning: ") if "cannot teach" in part]
    assert len(warned) == 1, output
    assert "2 of " in warned[0] and str(empty) in warned[0] and str(far) in warned[0], warned[0]
    assert "no valid pixel" in warned[0] and "all outside the cam's range" in warned[0]


def test_a_principal_point_just_outside_the_image_is_read_with_a_named_warning(probe: Probe, tmp_path: Path) -> None:
    """An off-axis crop: cx beyond the 64 px wide image, by less than its width."""
    data = copy_data(probe, tmp_path)
    cam = edit_cam(data, 1, K_ROW_1, lambda ln: " ".join([*ln.split()[:2], "80"]))
    code, output = run("trainer", *split_args(data, tmp_path / "split.json"))
    assert code == 0, output
    warned = [part for part in output.split("warning: ") if "principal point outside the image" in part]
    assert len(warned) == 1 and f"{cam}:{K_ROW_1}: principal point cx = 80 lies 16.5 px outside" in warned[0], output


@pytest.mark.parametrize(
    "table, says",
    [("lr = 0.0", "[fit] lr: lr must be > 0"), ("num_depths = 1", "[fit] num_depths: num_depths must be >= 2")],
)
def test_a_profile_value_out_of_range_names_the_profile_file_and_key(tmp_path: Path, table: str, says: str) -> None:
    """Profiles are packaged (common/profiles), so this one is read from a folder of its own."""
    from common.errors import DataError
    from common.settings import profile_settings
    from trainer.config import FitConfig

    (tmp_path / "mine.toml").write_text(f"[fit]\n{table}\n")
    with pytest.raises(DataError) as info:
        profile_settings(FitConfig, "fit", "mine", directory=tmp_path)
    assert str(info.value) == f"{tmp_path / 'mine.toml'}: {says}, got {table.split(' = ')[1]}"


@pytest.mark.parametrize(
    "table, says",
    [
        ("steps_per_level = 0", "[fit-ae] steps_per_level: steps_per_level must be >= 2, got 0"),
        ("lr = 0.0", "[fit-ae] lr: lr must be > 0, got 0.0"),
    ],
)
def test_a_stylegen_profile_value_out_of_range_names_the_profile_file_and_key(
    tmp_path: Path, table: str, says: str
) -> None:
    from common.errors import DataError
    from common.settings import profile_settings
    from stylegen.fit_ae import AESettings

    (tmp_path / "mine.toml").write_text(f"[fit-ae]\n{table}\n")
    with pytest.raises(DataError) as info:
        profile_settings(AESettings, "fit-ae", "mine", directory=tmp_path)
    assert str(info.value) == f"{tmp_path / 'mine.toml'}: {says}"
