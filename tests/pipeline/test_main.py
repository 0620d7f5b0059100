"""`python -m pipeline`: the CLI's options become the chain's inputs, each target runs its chain (every step a real
subprocess of a stand-in interpreter that only records its command line and makes the named outputs), a
second call skips every step, a changed option is refused naming the ledger, a failing stage stops the chain
with its own message, and bad options are refused before any step runs."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import pipeline.__main__ as cli
from pipeline.chain import Inputs, ablation, gpm_forms, level_sets, ordinary, stm_shapes
from tests.base import REPO

FAIL = "--fail-here"
FAKE = '''#!{python}
"""`FAKE -m MODULE ARGS`: appends ARGS to {log}; exits 1 with an error where they hold {fail}; fitting_size
prints 64x32; else makes what --out names (a file where the name has a suffix, else a folder holding the
done-marker of every stage) and evaluate prints a table."""
import json, sys
from pathlib import Path
args = sys.argv[1:]
with open({log!r}, "a") as f:
    f.write(json.dumps(args) + "\\n")
if {fail!r} in args:
    sys.exit("error: scene7/cams/00000000_cam.txt: no intrinsics")
if args[1] == "common.sources.fitting_size":
    sys.exit(print("64x32"))
out = Path(args[args.index("--out") + 1])
if out.suffix:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("made")
else:
    out.mkdir(parents=True, exist_ok=True)
    for marker in ("manifest.json", "last.ckpt", "synth.json"):
        (out / marker).write_text("made")
if args[2] == "evaluate":
    print("| scene | MAE |")
'''


@pytest.fixture
def fake(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The stand-in interpreter every step of the CLI runs under; returns the file its calls are logged in."""
    log, script = tmp_path / "calls.jsonl", tmp_path / "fake-python"
    script.write_text(FAKE.format(python=sys.executable, log=str(log), fail=FAIL))
    script.chmod(0o755)
    monkeypatch.setattr(cli, "Inputs", functools.partial(Inputs, launcher=(str(script),)))
    return log


def calls(log: Path) -> list[list[str]]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []


def invoke(*args: str | Path):
    return CliRunner().invoke(cli.app, [str(a) for a in args])


def test_all_runs_the_chain_once_then_skips_it_and_refuses_other_options(fake: Path, tmp_path: Path):
    data, work = tmp_path / "data", tmp_path / "w"
    data.mkdir()
    done = invoke("all", "--data", data, "--work", work, "--fit-args", "--max-steps 3", "--eval-args=--tau 0.5")
    assert done.exit_code == 0, done.output
    expected = ordinary(Inputs(data, work, fit_args=("--max-steps", "3"), eval_args=("--tau", "0.5")))
    assert calls(fake) == [step.argv[1:] for step in expected]  # the same command lines, under the stand-in
    lines = done.output.splitlines()
    assert lines[0] == f"{work} [1/9] split: running (log {work}/logs/split.log)"
    assert lines[-2:] == ["| scene | MAE |", f"== done: {work} (metrics {work}/metrics.json; clouds {work}/pred/*.ply)"]
    again = invoke("all", "--data", data, "--work", work, "--fit-args", "--max-steps 3", "--eval-args=--tau 0.5")
    assert again.exit_code == 0 and len(calls(fake)) == 9
    assert [line.split("] ")[1] for line in again.output.splitlines()[:9]] == [
        f"{step.name}: complete, skipped" for step in expected
    ]
    other = invoke("all", "--data", data, "--work", work, "--fit-args", "--max-steps 4", "--eval-args=--tau 0.5")
    assert other.exit_code == 1 and len(calls(fake)) == 9
    assert f"error: {work}/steps.json: step 'fit' was made with another command line" in other.output


def test_a_failing_stage_stops_the_chain_with_its_own_message(fake: Path, tmp_path: Path):
    data, work = tmp_path / "data", tmp_path / "w"
    data.mkdir()
    failed = invoke("all", "--data", data, "--work", work, "--fuse-args", FAIL)
    assert failed.exit_code == 1
    assert (
        f"error: fuse failed (exit 1); log {work}/logs/fuse.log:\nerror: scene7/cams/00000000_cam.txt" in failed.output
    )
    assert [c[2] for c in calls(fake)] == ["split", "fit-ae", "sparse", "fit-spn", "render", "fit", "predict", "fuse"]
    assert "fuse" not in json.loads((work / "steps.json").read_text()) and not (work / "metrics.json").exists()


def test_zero_labels_run_at_the_photos_size_and_draw_the_clouds_without_gt(fake: Path, tmp_path: Path):
    photos, work = tmp_path / "photos", tmp_path / "w"
    (photos / "yard").mkdir(parents=True)
    (photos / "yard" / "pair.txt").write_text("0\n")
    done = invoke("all", "--data", photos, "--work", work, "--labeled", "synthetic", "--synth-args", "--scenes 2")
    assert done.exit_code == 0, done.output
    assert (work / "size.txt").read_text() == "64x32\n"
    made = calls(fake)
    assert made[1] == ["-m", "common.sources.synth", "--scenes", "2", "--size", "64x32", "--seed", "0", "--out",
                       str(work / "synthetic"), "--quiet"]  # fmt: skip
    assert [c[2] for c in made[-3:]] == ["predict", "fuse", "render-cloud"]  # no GT depth: no evaluate
    assert done.output.splitlines()[-2:] == [
        f"(no GT depth in {photos}: not evaluated)",
        f"== done: {work} (clouds {work}/pred/*.ply, drawn as {work}/pred/*.png)",
    ]


def test_ablation_runs_the_chain_then_the_chosen_rows(fake: Path, tmp_path: Path):
    data, work = tmp_path / "data", tmp_path / "w"
    data.mkdir()
    done = invoke("ablation", "--data", data, "--work", work, "--rows", "photo0")
    assert done.exit_code == 0, done.output
    inputs = Inputs(data, work)
    assert calls(fake) == [step.argv[1:] for step in [*ordinary(inputs), *ablation(inputs, ["photo0"])]]
    assert done.output.splitlines()[-2:] == ["== photo0", "| scene | MAE |"]


def test_gpm_forms_level_sets_and_stm_shapes_run_their_chains(fake: Path, tmp_path: Path):
    data = tmp_path / "data"
    data.mkdir()
    done = invoke("gpm-forms", "--data", data, "--work", tmp_path / "g", "--spn-seeds", "0,3")
    assert done.exit_code == 0, done.output
    made = calls(fake)
    assert made == [step.argv[1:] for step in gpm_forms(Inputs(data, tmp_path / "g"), [0, 3])]
    done = invoke("level-sets", "--data", data, "--work", tmp_path / "l", "--level-sets", "3,2,1; 2,1")
    assert done.exit_code == 0, done.output
    assert calls(fake)[len(made) :] == [
        step.argv[1:] for step in level_sets(Inputs(data, tmp_path / "l"), ["3,2,1", "2,1"], [0])
    ]
    made = calls(fake)
    done = invoke("stm-shapes", "--data", data, "--work", tmp_path / "s", "--kinds", "wavelet", "--spn-seeds", "1")
    assert done.exit_code == 0, done.output
    assert calls(fake)[len(made) :] == [
        step.argv[1:] for step in stm_shapes(Inputs(data, tmp_path / "s"), ["wavelet"], [1])
    ]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["all", "--labeled", "real"], "Invalid value for '--labeled'"),
        (["ablation", "--labeled", "synthetic"], "ablation runs on labeled data"),
        (["ablation", "--rows", "photo0,sup50"], "some of photo0, consis10, sup100"),
        (["alpha-sweep", "--alphas", "0.2 strong"], "'strong' is not a number"),
        (["gpm-forms", "--spn-seeds", "0 one"], "expected seeds (integers >= 0)"),
        (["level-sets", "--level-sets", " ; "], "expected one or more level sets"),
        (["stm-shapes", "--kinds", "upsample,bicubic"], "some of upsample, unpool, wavelet"),
        (["all", "--profile", "nope"], "Invalid value for --profile: must be one of"),
    ],
)
def test_bad_options_are_refused_before_any_step(fake: Path, tmp_path: Path, args: list[str], message: str):
    refused = invoke(*args, "--data", tmp_path, "--work", tmp_path / "w")
    assert refused.exit_code == 2 and message in " ".join(refused.output.split()), refused.output
    assert calls(fake) == [] and not (tmp_path / "w").exists()


def test_python_m_pipeline_is_the_cli(tmp_path: Path):
    """The entry point the Makefile runs, as a real process from the repository root: a value the option does
    not take is refused (exit 2) before any step, naming the option."""
    argv = [sys.executable, "-m", "pipeline", "all", "--data", str(tmp_path), "--work", str(tmp_path / "w")]
    done = subprocess.run([*argv, "--labeled", "real"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Invalid value for '--labeled'" in done.stderr
    assert not (tmp_path / "w").exists()
