"""The bad-input probe of issue 13, through the real CLIs (typer's CliRunner, in this process) on the tiny
synthetic dataset: each malformed input is built by a small function, each expectation is an exit code and
the file the message must name; nothing is left under the output name. A few cases also need a second real
process (the lock) or a small tmpfs (a read-only location, a full disk); those live in test_cli_faults.py.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.data.io import read_cam, write_cam, write_pfm
from common.data.shards import shard_name
from tests.bad_input.cli_runs import (
    SCENE,
    Probe,
    ae_args,
    copy_data,
    fit_args,
    predict_args,
    render_args,
    run,
    split_args,
    spn_args,
)


def cam_path(data: Path, view: int) -> Path:
    return data / SCENE / "cams" / f"{view:08d}_cam.txt"


def set_depth_line(data: Path, view: int, line: str) -> Path:
    """Replace the depth line (the last non-empty line) of a view's cam file."""
    path = cam_path(data, view)
    lines = path.read_text().rstrip("\n").splitlines()
    path.write_text("\n".join([*lines[:-1], line]) + "\n")
    return path


def edit_pair(data: Path, edit: Callable[[list[str]], None]) -> Path:
    path = data / SCENE / "pair.txt"
    lines = path.read_text().splitlines()
    edit(lines)
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------------------------------- the cases


@dataclass(frozen=True)
class Case:
    """``make(probe, tmp)`` breaks something and returns (cli, args, the file the message must name, the
    output that must not appear)."""

    make: Callable[[Probe, Path], tuple[str, list[object], Path, Path]]
    code: int = 1
    says: str = ""


def bad_depth_line(command: str, view: int, line: str) -> Callable[[Probe, Path], tuple]:
    """``command`` on the data with view ``view``'s cam depth line replaced by ``line``; the cam must be named."""

    def make(probe: Probe, tmp: Path) -> tuple:
        data = copy_data(probe, tmp)
        cam = set_depth_line(data, view, line)
        return "trainer", ARGS[command](probe, data, tmp / "out"), cam, tmp / "out"

    return make


ARGS: dict[str, Callable[[Probe, Path, Path], list[object]]] = {
    "split": lambda probe, data, out: split_args(data, out / "split.json"),
    "predict": lambda probe, data, out: predict_args(probe, data, out),
    "fit": lambda probe, data, out: fit_args(data, out),
}


def pair_case(edit: Callable[[list[str]], None]) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        data = copy_data(probe, tmp)
        return "trainer", split_args(data, tmp / "out" / "split.json"), edit_pair(data, edit), tmp / "out"

    return make


def duplicate_ref(lines: list[str]) -> None:
    lines[3] = lines[1]  # the second entry's reference id repeats the first's


def own_source(lines: list[str]) -> None:
    n, *rest = lines[2].split()
    rest[0] = lines[1].strip()
    lines[2] = " ".join([n, *rest])


def no_sources(lines: list[str]) -> None:
    lines[2] = "0"


def broken_view_image(command: str) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        data = copy_data(probe, tmp)
        image = sorted((data / SCENE / "images").iterdir())[-1]  # the last view: found at open, not mid-run
        image.write_bytes(image.read_bytes()[: image.stat().st_size // 2])
        return "trainer", ARGS[command](probe, data, tmp / "out"), image, tmp / "out"

    return make


def depth_map(make_pfm: Callable[[Path], None]) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        data = copy_data(probe, tmp)
        pfm = data / SCENE / "depths" / "00000003.pfm"
        make_pfm(pfm)
        return "trainer", fit_args(data, tmp / "out"), pfm, tmp / "out"

    return make


def truncated_pfm(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-64])


def junk_checkpoint(cli: str, args: Callable[[Probe, Path], list[object]]) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        return cli, args(probe, tmp), probe.junk, tmp / "out"

    return make


def junk_resume(probe: Probe, tmp: Path) -> tuple:
    (tmp / "out").mkdir()
    shutil.copyfile(probe.junk, tmp / "out" / "last.ckpt")
    return (
        "trainer",
        fit_args(probe.data, tmp / "out", "--resume"),
        tmp / "out" / "last.ckpt",
        tmp / "out" / "config.json",
    )


def absurd_size(cli: str, args: Callable[[Probe, Path], list[object]], made: str) -> Callable[[Probe, Path], tuple]:
    def make(probe: Probe, tmp: Path) -> tuple:
        return cli, args(probe, tmp), Path("320000x320000"), tmp / made

    return make


def file_in_the_way(cli: str, args: Callable[[Probe, Path], list[object]]) -> Callable[[Probe, Path], tuple]:
    """An existing file where an output folder (or a folder where an output file) is wanted."""

    def make(probe: Probe, tmp: Path) -> tuple:
        listed = args(probe, tmp)
        out = Path(listed[listed.index("--out") + 1])
        if out.suffix:
            out.mkdir()
        else:
            out.write_text("not a folder")
        return cli, listed, out, out / "nothing"

    return make


def corrupt_shards(probe: Probe, tmp: Path) -> tuple:
    shards = Path(shutil.copytree(probe.shards, tmp / "shards"))
    data = bytearray((shards / shard_name(0)).read_bytes())
    data[len(data) // 2] ^= 0x10
    (shards / shard_name(0)).write_bytes(bytes(data))
    args = fit_args(probe.data, tmp / "out", "--split", probe.split, "--shards", shards, "--terms", "sup,style")
    args[args.index("--labels") + 1] = "split"
    return "trainer", args, shards / shard_name(0), tmp / "out"


def fuse_bad_cam(probe: Probe, tmp: Path) -> tuple:
    """A prediction folder whose cam has DEPTH_MAX below DEPTH_MIN: fuse reads cams too."""
    code, output = run("trainer", *predict_args(probe, probe.data, tmp / "pred"))
    assert code == 0, output
    path = tmp / "pred" / SCENE / "cams" / "00000002_cam.txt"
    cam = read_cam(path)
    write_cam(path, type(cam)(cam.extrinsic, cam.intrinsic, cam.depth_min, cam.depth_interval, 192, cam.depth_min / 2))
    return "trainer", ["fuse", "--depths", tmp / "pred", "--out", tmp / "out"], path, tmp / "out"


OUTPUT_COMMANDS: dict[str, tuple[str, Callable[[Probe, Path], list[object]]]] = {
    "split": ("trainer", lambda p, t: split_args(p.data, t / "split.json")),
    "fit": ("trainer", lambda p, t: fit_args(p.data, t / "run")),
    "predict": ("trainer", lambda p, t: predict_args(p, p.data, t / "pred")),
    "fuse": ("trainer", lambda p, t: ["fuse", "--depths", t, "--out", t / "clouds"]),
    "evaluate": ("trainer", lambda p, t: ["evaluate", "--pred", t, "--data", p.data, "--out", t / "metrics.json"]),
    "render-cloud": (
        "trainer",
        lambda p, t: [
            "render-cloud",
            "--ply",
            t / "a.ply",
            "--data",
            p.data,
            "--scene",
            SCENE,
            "--out",
            t / "render.png",
        ],
    ),  # fmt: skip
    "fit-ae": ("stylegen", lambda p, t: ae_args(p, t / "AE.pt")),
    "sparse": ("stylegen", lambda p, t: ["sparse", "--data", p.data, "--out", t / "sparse"]),
    "fit-spn": ("stylegen", lambda p, t: spn_args(p, p.ae, t / "SPN.pt")),
    "render": ("stylegen", lambda p, t: render_args(p, t / "shards")),
    "preview": (
        "stylegen",
        lambda p, t: [
            "preview",
            "--data",
            p.data,
            "--split",
            p.split,
            "--ae",
            p.ae,
            "--spn",
            p.spn,
            "--out",
            t / "sheets",
            "--size",
            "64x64",
        ],
    ),  # fmt: skip
}

CASES: dict[str, Case] = {
    **{
        f"cam-negative-interval-{c}": Case(
            bad_depth_line(c, 2, "2.0 -0.05 192"), says="DEPTH_INTERVAL must be positive"
        )
        for c in ARGS
    },
    **{
        f"cam-min-above-max-{c}": Case(
            bad_depth_line(c, 1, "948.9778 2.43 192 457"), says="DEPTH_MAX 457.0 must exceed DEPTH_MIN"
        )
        for c in ARGS
    },
    "cam-min-above-max-fuse": Case(fuse_bad_cam, says="must exceed DEPTH_MIN"),
    "pair-duplicate-ref": Case(pair_case(duplicate_ref), says="has a second entry (the first is at line 2)"),
    "pair-own-source": Case(pair_case(own_source), says="is listed among its own source views"),
    "pair-no-sources": Case(pair_case(no_sources), says="has no source views"),
    **{f"broken-last-image-{c}": Case(broken_view_image(c), says="truncated PNG") for c in ("predict", "fit")},
    "truncated-depth-pfm-fit": Case(depth_map(truncated_pfm), says="truncated"),
    "wrong-size-depth-pfm-fit": Case(
        depth_map(lambda p: write_pfm(p, np.ones((32, 32), np.float32))), says="is 32x32 but the images are 64x64"
    ),
    "3-channel-depth-pfm-fit": Case(
        depth_map(lambda p: write_pfm(p, np.ones((64, 64, 3), np.float32))), says="has 3 channels"
    ),
    "junk-checkpoint-predict": Case(
        junk_checkpoint("trainer", lambda p, t: predict_args(p, p.data, t / "out", checkpoint=p.junk)),
        says="is not a checkpoint of ours",
    ),
    "junk-init-fit": Case(
        junk_checkpoint("trainer", lambda p, t: fit_args(p.data, t / "out", "--init", p.junk)),
        says="is not a checkpoint of ours",
    ),
    "junk-last-ckpt-resume": Case(junk_resume, says="is not a checkpoint of ours"),
    "junk-ae-fit-spn": Case(
        junk_checkpoint("stylegen", lambda p, t: spn_args(p, p.junk, t / "out" / "SPN.pt")),
        says="is not a STM auto-encoder file of ours",
    ),
    "junk-spn-render": Case(
        junk_checkpoint("stylegen", lambda p, t: render_args(p, t / "out", spn=p.junk)),
        says="is not a SPN checkpoint of ours",
    ),
    "absurd-size-fit": Case(
        absurd_size("trainer", lambda p, t: fit_args(p.data, t / "run", "--size", "320000x320000"), "run"),
        says="needs about",
    ),
    "absurd-size-predict": Case(
        absurd_size("trainer", lambda p, t: predict_args(p, p.data, t / "out", "--size", "320000x320000"), "out"),
        says="needs about",
    ),
    "absurd-size-render": Case(
        absurd_size("stylegen", lambda p, t: render_args(p, t / "out", "--size", "320000x320000"), "out"),
        says="needs about",
    ),
    "corrupt-shard-fit": Case(corrupt_shards, says="shard content does not match the manifest's sha256"),
    **{f"output-in-the-way-{name}": Case(file_in_the_way(*spec)) for name, spec in OUTPUT_COMMANDS.items()},
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_refused_naming_the_file(probe: Probe, tmp_path: Path, name: str) -> None:
    case = CASES[name]
    cli, args, named, absent = case.make(probe, tmp_path)
    code, output = run(cli, *args)
    assert code == case.code, output
    assert output.startswith("error: ") or "\nerror: " in output, output
    assert str(named) in output and case.says in output, output
    assert "Traceback" not in output
    assert not absent.exists(), f"{absent} was written"


# ----------------------------------------------------------------------------- what skip-bad and padding do


@pytest.mark.parametrize(
    "break_it, dropped",
    [
        (lambda data: set_depth_line(data, 2, "2.0 -0.05 192"), "view 2 dropped"),
        (lambda data: edit_pair(data, duplicate_ref), "entry dropped"),
        (lambda data: edit_pair(data, no_sources), "entry dropped"),
    ],
    ids=["cam", "pair-duplicate", "pair-no-sources"],
)
def test_skip_bad_drops_the_view_or_entry_with_a_warning(
    probe: Probe, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, break_it, dropped: str
) -> None:
    data = copy_data(probe, tmp_path)
    named = break_it(data)
    monkeypatch.setenv("SDA_MVS_SKIP_BAD", "1")
    code, output = run("trainer", *split_args(data, tmp_path / "split.json"))
    assert code == 0, output
    assert any(str(named) in line and dropped in line for line in output.split("warning: ")), output
    assert (tmp_path / "split.json").is_file()


def test_more_views_than_sources_pad_and_say_so_once(probe: Probe, tmp_path: Path) -> None:
    code, output = run("trainer", *predict_args(probe, probe.data, tmp_path / "pred", "--views", "9"))
    assert code == 0, output
    padded = [part for part in output.split("warning: ") if "best source is repeated" in part]
    assert len(padded) == 1 and "9 views per sample need 8 source views" in padded[0] and SCENE in padded[0], output
    assert "--views" in run("trainer", "predict", "--help")[1] and "CasMVSNet" in run("trainer", "fit", "--help")[1]
