"""`python -m evidence`: the aggregation (mean/std, paired differences, results.md) against hand computations,
the results page (docs/results/evidence.md: tables, plots, per-seed differences, provenance) written to real
files, the skip-when-complete ledger with real subprocesses and files, the empty-cloud handling and the CLI's
refusals."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.data.io import write_ply
from common.errors import DataError
from evidence.__main__ import default_threads, main, run_jobs
from evidence.protocol import ROWS_BY_NAME, Scale
from evidence.provenance import collect, commit_text, provenance_lines
from evidence.runs import Evidence, Settings, read_metrics, read_report, set_aside_empty_clouds
from evidence.tables import paired, results_markdown, spread, table_lines
from pipeline.ledger import StepFailed


def result(row: str, seed: int, mae: float | None, within: float, overall: float | None, split_seed=None) -> dict:
    """A run's result as evidence.runs writes it (only what the tables read)."""
    metrics = {"mae": mae, "within_1.6": within, "overall": overall}
    return {"row": row, "seed": seed, "split_seed": split_seed, "metrics": metrics, "wall_s": {"total": 60.0}}


# Pi-like and SDA-MVS over three seeds; by hand: SDA - Pi MAE = -0.5, +0.2, -0.5 (mean -0.8/3 = -0.2667,
# deviations -0.2333, +0.4667, -0.2333, squares sum 0.32667, /2 -> std 0.40415), lower in 2 of 3 seeds.
RUNS = [
    result("pi_like", 0, 1.5, 0.50, 4.0),
    result("pi_like", 1, 1.8, 0.60, 3.0),
    result("pi_like", 2, 4.0, 0.40, None),
    result("sda_uda", 0, 1.0, 0.55, 3.5),
    result("sda_uda", 1, 2.0, 0.60, 3.5),
    result("sda_uda", 2, 3.5, 0.45, 2.0),
]


def test_spread_is_the_mean_and_sample_std_of_the_values_present():
    s = spread([1.0, None, 2.0, 4.0])
    # mean 7/3; deviations -4/3, -1/3, 5/3; squares 42/9; / (3 - 1) = 7/3
    assert (s.mean, s.n) == (pytest.approx(7 / 3), 3)
    assert s.std == pytest.approx(math.sqrt(7 / 3))
    assert spread([5.0]).std is None and spread([5.0]).mean == 5.0
    assert spread([None, None]) is None


def test_paired_differences_match_seeds_and_count_the_better_ones():
    mae = paired(RUNS, "sda_uda", "pi_like", "mae")
    assert mae.difference.mean == pytest.approx(-0.8 / 3)
    assert mae.difference.std == pytest.approx(0.40415, abs=1e-5)
    assert (mae.difference.n, mae.better) == (3, 2)
    # a share: higher is better; differences +0.05, 0, +0.05 -> better in 2 (a tie is not better)
    within = paired(RUNS, "sda_uda", "pi_like", "within_1.6")
    assert within.difference.mean == pytest.approx(0.1 / 3)
    assert within.better == 2
    # seed 2's Pi-like has no cloud metric: only seeds 0 and 1 pair (-0.5, +0.5)
    overall = paired(RUNS, "sda_uda", "pi_like", "overall")
    assert (overall.difference.n, overall.better, overall.difference.mean) == (2, 1, pytest.approx(0.0))
    # a seed only one row has is not paired
    extra = [*RUNS, result("sda_uda", 3, 0.1, 0.9, 0.1)]
    assert paired(extra, "sda_uda", "pi_like", "mae").difference.n == 3


def test_table_lines_hold_the_hand_computed_cells():
    lines = table_lines("uda", RUNS)
    text = "\n".join(lines)
    # Pi-like MAE: mean 7.3/3 = 2.4333, std: deviations -0.9333, -0.6333, 1.5667 -> squares 3.7267 / 2 -> 1.3650
    assert "| Pi-like | 3 | 2.43 +- 1.37 | 50.0 +- 10.0 | 3.500 +- 0.707 |" in text
    assert "| SDA-MVS | 3 | 2.17 +- 1.26 | 53.3 +- 7.6 | 3.000 +- 0.866 |" in text
    assert "| sda_uda - pi_like | -0.27 +- 0.40 (2/3) | +3.3 +- 2.9 (2/3) | +0.000 +- 0.707 (1/2) |" in text
    assert "Source only" not in text  # rows without runs are left out
    assert table_lines("ssl", RUNS) == []


def test_the_pi_model_row_sits_beside_pi_like_and_pairs_with_sda_mvs():
    # by hand, SDA-MVS - Pi-model per seed: MAE -0.5, -0.5, +0.5 (mean -0.1667, std sqrt(0.6667 / 2) = 0.577,
    # lower in 2 of 3); within +5, +10, -5 % (mean +3.3, std 7.6); overall -0.5, +0.5, 0 (1 better, a tie not)
    pi_model = [
        result("pi_model", seed, mae, 0.50, overall)
        for seed, mae, overall in ((0, 1.5, 4.0), (1, 2.5, 3.0), (2, 3.0, 2.0))
    ]
    lines = table_lines("uda", [*RUNS, *pi_model])
    rows = [line.split(" | ")[0] for line in lines if line.startswith("| ")]
    assert rows[1:4] == ["| Pi-like", "| Pi-model", "| SDA-MVS"]
    assert "| Pi-model | 3 | 2.33 +- 0.76 | 50.0 +- 0.0 | 3.000 +- 1.000 |" in lines
    assert "| sda_uda - pi_model | -0.17 +- 0.58 (2/3) | +3.3 +- 7.6 (2/3) | +0.000 +- 0.500 (1/3) |" in lines
    assert "Paired, SDA-MVS minus its row without L_style (Pi-like) and minus the Pi-model (same seed" in "\n".join(
        lines
    )
    row = ROWS_BY_NAME["pi_model"]
    assert (row.data, row.test, row.labels, row.terms, row.unlabeled, row.shards) == (
        "source", "target", "all", "sup,pi", "target", None
    )  # fmt: skip


def test_results_markdown_names_the_scale_and_every_table_with_runs():
    document = {
        "settings": {"profile": "demo", "size": "96x64", "steps": 200, "accumulate": 1},
        "runs": RUNS,
        "prepared": {"synth-source": {"wall_s": 30.0}, "fit-ae-source": {"wall_s": 90.0}},
    }
    text = results_markdown(document)
    assert "size 96x64, 200 steps per run" in text
    assert "runs 6.0 min, shared artefacts 2.0 min" in text
    assert "### UDA" in text and "### SSL" not in text
    assert "Last invocation" not in text  # no wall time recorded
    timed = {**document["settings"], "wall_min": 12.5, "jobs": 2, "threads": 1, "prepare_threads": None}
    text = results_markdown({**document, "settings": timed})
    assert "Last invocation: 12.5 min, 2 run(s) at once, 1 thread(s) each;" in text
    assert "shared artefacts made with torch's choice of thread(s)." in text
    timed["prepare_threads"] = 1
    assert "shared artefacts made with 1 thread(s)." in results_markdown({**document, "settings": timed})
    timed["style_seed"] = None
    assert "style artefacts (STM, GPM, renders) of each run's training seed." in results_markdown(
        {**document, "settings": timed}
    )
    timed["style_seed"] = 0
    assert "renders) of seed 0 for every run." in results_markdown({**document, "settings": timed})


def option_value(argv: list[str], option: str) -> str:
    return argv[argv.index(option) + 1]


@pytest.mark.parametrize("row_name", ["sda_uda", "sda_uda_rgb", "sda_10v", "sda_10s"])
def test_style_artefacts_follow_the_training_seed_unless_one_is_fixed(row_name: str, tmp_path: Path):
    """The steps behind a style row's shards (fit-ae, sparse, fit-spn, render): by default a run of seed S
    gets style artefacts of seed S (every seeded step gets --seed S and folders of its own; COLMAP's
    sparse points are the data's, shared); --style-seed fixes one set for every run."""
    row = ROWS_BY_NAME[row_name]
    data = {"source": tmp_path / "s", "target": tmp_path / "t", "ssl": tmp_path / "m"}
    evidence = Evidence(Settings(tmp_path / "e", "demo", Scale((32, 32), 1), data))
    evidence.split = lambda spec, split_seed: tmp_path / f"{spec.name}_seed{split_seed}.json"  # no split run
    plans = {}
    for seed in (0, 1):
        steps, shards = evidence.shard_steps(row, 0, evidence.style_seed(seed))
        plans[seed] = steps, shards
        names = [step.name.split("-")[0] for step in steps]
        assert names == ["fit", "sparse", "fit", "render"]
        for step in steps:
            if step.name.startswith("sparse"):
                assert "--seed" not in step.argv
            else:
                assert option_value(step.argv, "--seed") == str(seed), step.name
        assert shards == steps[-1].product.parent
        ae, spn = steps[0].product, steps[2].product
        assert option_value(steps[2].argv, "--ae") == str(ae) and option_value(steps[3].argv, "--spn") == str(spn)
    (steps0, shards0), (steps1, shards1) = plans[0], plans[1]
    assert shards0 != shards1 and len({s.product for s in steps0 + steps1}) == 7  # the sparse step is shared
    assert len({s.name for s in steps0 + steps1}) == 7
    fixed = Evidence(Settings(tmp_path / "f", "demo", Scale((32, 32), 1), data, style_seed=0))
    assert fixed.style_seed(0) == fixed.style_seed(1) == 0
    assert main(["run", "--style-seed", "-1", "--out", str(tmp_path / "x")]) == 1


def test_recorded_command_lines_are_those_earlier_evidence_folders_hold(tmp_path: Path):
    """Every step's command line, written out here as the ledgers of existing work/evidence* folders record them
    (a changed one would be refused there): the shared steps of a UDA and an SSL style row, and a run's fit,
    predict, fuse and evaluate at the demo scale and at paper scale (no size, --accumulate 8)."""
    e, m, s, t = tmp_path / "e", "/m", "/s", "/t"
    sg, tr = ["py", "-m", "stylegen.cli"], ["py", "-m", "trainer.cli"]
    data = {"source": Path(s), "target": Path(t), "ssl": Path(m)}
    evidence = Evidence(Settings(e, "demo", Scale((96, 64), 150), data, python="py", dtu_gt=Path("/g")))
    made = []
    evidence._prepare = made.append  # record the shared steps instead of running them
    run = f"{e}/runs/sda_10v/seed1_split0"
    split, shards = f"{e}/splits/views10_seed0.json", f"{e}/shards/views10_seed0/style1"
    ae, spn, sparse = f"{e}/stm/ssl/style1/ae.pt", f"{e}/stm/ssl/style1/spn.pt", f"{e}/stm/ssl/sparse"
    assert [step.argv for step in evidence.run_steps(ROWS_BY_NAME["sda_10v"], 1, 0)] == [
        [*tr, "fit", "--data", m, "--out", f"{run}/run", "--profile", "demo", "--layout", "auto", "--seed", "1",
         "--labels", "split", "--terms", "sup,photo,consis,style", "--split", split, "--shards", shards, "--size",
         "96x64", "--resume", "--no-tensorboard", "--max-steps", "150"],
        [*tr, "predict", "--data", m, "--checkpoint", f"{run}/run", "--out", f"{run}/pred", "--profile", "demo",
         "--list", "test", "--size", "96x64"],
        [*tr, "fuse", "--data", m, "--depths", f"{run}/pred", "--out", f"{run}/pred", "--profile", "demo"],
        [*tr, "evaluate", "--pred", f"{run}/pred", "--data", m, "--out", f"{run}/metrics.json", "--dtu-gt", "/g"],
    ]  # fmt: skip
    assert {step.name: (step.argv, str(step.product)) for step in made} == {  # the split is asked for twice
        "split-views10_seed0": ([*tr, "split", "--data", m, "--out", split, "--ratio", "0.1", "--mode", "views",
                                 "--seed", "0"], split),
        "fit-ae-ssl-style1": ([*sg, "fit-ae", "--data", m, "--out", ae, "--profile", "demo", "--seed", "1",
                               "--no-progress"], ae),
        "sparse-ssl": ([*sg, "sparse", "--data", m, "--out", sparse], sparse),
        "fit-spn-ssl-style1": ([*sg, "fit-spn", "--data", m, "--ae", ae, "--sparse", sparse, "--out", spn, "--profile",
                                "demo", "--seed", "1", "--no-progress"], spn),
        "render-views10_seed0-style1": ([*sg, "render", "--data", m, "--split", split, "--ae", ae, "--spn", spn,
                                         "--out", shards, "--profile", "demo", "--size", "96x64", "--seed", "1",
                                         "--no-progress"], f"{shards}/manifest.json"),
    }  # fmt: skip
    (fit_ae, _, _, render), _ = evidence.shard_steps(ROWS_BY_NAME["sda_uda_rgb"], 0, 2)
    uda = f"{e}/stm/source+target/style2"
    assert fit_ae.argv == [*sg, "fit-ae", "--data", s, "--data", t, "--out", f"{uda}/ae.pt", "--profile", "demo",
                           "--seed", "2", "--no-progress"]  # fmt: skip
    assert render.argv == [*sg, "render", "--data", s, "--labels", "all", "--style-data", t, "--levels", "rgb", "--ae",
                           f"{uda}/ae.pt", "--spn", f"{uda}/spn.pt", "--out", f"{e}/shards/uda_rgb/style2", "--profile",
                           "demo", "--size", "96x64", "--seed", "2", "--no-progress"]  # fmt: skip
    generated = Evidence(Settings(e, "demo", Scale((96, 64), 150), {}, python="py"))
    generated._prepare = made.append
    generated.dataset("target")
    assert made[-1] == (
        "synth-target",
        ["py", "-m", "common.sources.synth", "--profile", "demo", "--domain", "dusk", "--seed", "102", "--out",
         f"{e}/data/target", "--quiet"],
        e / "data" / "target" / "synth.json",
        None,
        (),
    )  # fmt: skip
    paper = Evidence(Settings(e, "dtu", Scale(None, None, 8), data, python="py"))
    fit, predict, _, _ = paper.run_steps(ROWS_BY_NAME["source_only"], 0, 0)
    assert fit.argv == [*tr, "fit", "--data", s, "--out", f"{e}/runs/source_only/seed0/run", "--profile", "dtu",
                        "--layout", "auto", "--seed", "0", "--labels", "all", "--terms", "sup", "--resume",
                        "--no-tensorboard", "--accumulate", "8"]  # fmt: skip
    assert predict.argv[-2:] == ["--list", "test"]


def test_empty_clouds_are_set_aside_and_leave_the_cloud_metrics_out(tmp_path: Path):
    write_ply(tmp_path / "scan1.ply", np.zeros((0, 3)))
    write_ply(tmp_path / "scan2.ply", np.ones((4, 3)))
    assert set_aside_empty_clouds(tmp_path) == ["scan1"]
    assert set_aside_empty_clouds(tmp_path) == ["scan1"]  # again: still reported, nothing else renamed
    assert sorted(p.name for p in tmp_path.glob("*.ply")) == ["scan1.empty.ply", "scan2.ply"]
    report = {
        "depth": {"overall": {"mae": 2.5, "threshold_intervals": [0.8, 1.6], "within": [0.25, 0.5]}},
        "clouds": {"mean": {"dtu": {"accuracy": 1.0, "completeness": 2.0, "overall": 1.5}}},
    }
    (tmp_path / "metrics.json").write_text(json.dumps(report))
    full = read_metrics(read_report(tmp_path / "metrics.json"), [])
    assert full == {
        "mae": 2.5,
        "within_0.8": 0.25,
        "within_1.6": 0.5,
        "accuracy": 1.0,
        "completeness": 2.0,
        "overall": 1.5,
    }
    assert read_metrics(read_report(tmp_path / "metrics.json"), ["scan1"])["overall"] is None


def test_report_rewrites_results_from_the_finished_runs(tmp_path: Path):
    for run in RUNS:
        folder = tmp_path / "runs" / run["row"] / f"seed{run['seed']}"
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps({**run, "label": run["row"]}))
    settings = {"profile": "demo", "size": "96x64", "steps": 200, "accumulate": 1}
    (tmp_path / "results.json").write_text(json.dumps({"settings": settings, "runs": [], "prepared": {}}))
    assert main(["report", "--out", str(tmp_path), "--no-results-doc"]) == 0
    document = json.loads((tmp_path / "results.json").read_text())
    assert len(document["runs"]) == 6
    assert "| sda_uda - pi_like | -0.27 +- 0.40 (2/3)" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "uda.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "ssl.png").exists()


def finished_runs(out: Path, runs: list[dict], settings: dict, provenance: dict | None = None) -> None:
    """An evidence folder as `python -m evidence run` leaves it: runs/ROW/seedS[_splitK]/result.json and
    results.json (settings, and the run invocation's provenance when given)."""
    for run in runs:
        split = "" if run["split_seed"] is None else f"_split{run['split_seed']}"
        folder = out / "runs" / run["row"] / f"seed{run['seed']}{split}"
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps({**run, "label": run["row"]}))
    document = {"settings": settings, "runs": [], "prepared": {}}
    if provenance is not None:
        document["provenance"] = provenance
    (out / "results.json").write_text(json.dumps(document))


# SSL runs for the page's comparisons: photo0 has no split (split seed None) and pairs with sda_10v's split 0 of
# the same seed. By hand, sda_10v - photo0: MAE -0.5 (seed 0), +0.5 (seed 1): mean 0, std sqrt(0.5) = 0.707,
# lower in 1 of 2; within_1.6 +0.05, -0.05.
SSL_RUNS = [
    result("photo0", 0, 2.0, 0.50, 3.0),
    result("photo0", 1, 3.0, 0.60, 3.0),
    result("sda_10v", 0, 1.5, 0.55, 2.5, split_seed=0),
    result("sda_10v", 1, 3.5, 0.55, 2.5, split_seed=0),
]
SETTINGS = {"profile": "demo", "size": "96x64", "steps": 200, "accumulate": 1, "seeds": [0, 1, 2]}
SETTINGS |= {"split_seeds": [0], "tables": ["uda", "ssl"]}


def test_the_results_page_holds_the_tables_plots_per_seed_differences_and_provenance(tmp_path: Path):
    out, doc = tmp_path / "evidence", tmp_path / "docs" / "results" / "evidence.md"
    finished_runs(out, RUNS + SSL_RUNS, SETTINGS)
    assert main(["report", "--out", str(out), "--results-doc", str(doc)]) == 0
    text = doc.read_text()
    # the tables of results.md, the same cells
    assert "| Pi-like | 3 | 2.43 +- 1.37 | 50.0 +- 10.0 | 3.500 +- 0.707 |" in text
    assert "| sda_uda - pi_like | -0.27 +- 0.40 (2/3) | +3.3 +- 2.9 (2/3) | +0.000 +- 0.707 (1/2) |" in text
    # the plots, copied beside the page and linked relative to it (sda_10v is the sweep's 10% point)
    for table in ("uda", "ssl", "sweep"):
        assert f"]({doc.stem}-{table}.png)" in text
        assert (doc.parent / f"evidence-{table}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the per-seed differences (by hand above), '-' where a run has no cloud metric
    assert "| sda_uda - pi_like | seed 0 | -0.50 | +5.0 | -0.500 |" in text
    assert "| sda_uda - pi_like | seed 1 | +0.20 | +0.0 | +0.500 |" in text
    assert "| sda_uda - pi_like | seed 2 | -0.50 | +5.0 | - |" in text
    # a comparison across a split and a split-less row pairs by seed
    assert "| sda_10v - photo0 | +0.00 +- 0.71 (1/2) | +0.0 +- 7.1 (1/2) | -0.500 +- 0.000 (2/2) |" in text
    assert "| sda_10v - photo0 | seed 0, split 0 | -0.50 | +5.0 | -0.500 |" in text
    assert "sda_10v - sup100" not in text  # no 100% supervised run yet
    # where the figures come from: not recorded by this results.json, so the page's own writer
    assert "The runs' machine and commit were not recorded" in text
    assert f"- command: `python -m evidence report --out {out} --results-doc {doc}`" in text
    assert "- seeds: 0, 1, 2" in text and "- split seeds: 0" in text
    assert re.search(r"- code: commit ([0-9a-f]{40}|unknown) \(", text)
    assert re.search(r"- machine: .+, \d+ cores, .+, Python 3\.\d+\.\d+, torch ", text)
    assert "Profile demo, size 96x64, 200 steps per run" in text


def test_the_results_page_keeps_the_runs_provenance_when_report_rewrites_it(tmp_path: Path):
    out, doc = tmp_path / "evidence", tmp_path / "page.md"
    recorded = collect("python -m evidence run --tables uda --seeds 0,1,2")
    finished_runs(out, RUNS, SETTINGS, recorded)
    stale = tmp_path / "page-ssl.png"  # the plot of an earlier page whose table has no run now
    stale.write_bytes(b"old")
    assert main(["report", "--out", str(out), "--results-doc", str(doc)]) == 0
    text = doc.read_text()
    assert "The last `python -m evidence run` over these runs:" in text
    assert "- command: `python -m evidence run --tables uda --seeds 0,1,2`" in text
    assert f"- date: {recorded['date']}" in text
    assert "- page rewritten from the finished runs by `python -m evidence report" in text
    assert json.loads((out / "results.json").read_text())["provenance"] == recorded
    assert "### SSL" not in text and "](page-uda.png)" in text and "page-ssl.png" not in text
    assert (tmp_path / "page-uda.png").is_file() and not stale.exists()


def test_a_failed_run_writes_its_results_but_leaves_the_results_page(tmp_path: Path):
    """The first shared step (a real `stylegen fit-ae`) refuses the empty datasets: results.json is written,
    with the invocation's provenance, and the page is not (a half-finished run does not replace it)."""
    empty, out, doc = tmp_path / "empty", tmp_path / "out", tmp_path / "page.md"
    empty.mkdir()
    args = ["--tables", "uda", "--seeds", "0", "--steps", "1", "--size", "32x32", "--out", str(out)]
    args += ["--data", str(empty), "--target-data", str(empty), "--results-doc", str(doc)]
    assert main(["run", *args]) == 1
    recorded = json.loads((out / "results.json").read_text())
    assert recorded["provenance"]["command"] == "python -m evidence run " + " ".join(args)
    assert recorded["settings"]["seeds"] == [0] and not doc.exists()


def test_provenance_names_the_commit_and_whether_the_tree_differs(tmp_path: Path):
    record = collect("cmd", repo=tmp_path)  # not a git checkout
    assert (record["commit"], record["dirty"], commit_text(record)) == ("unknown", None, "unknown")
    assert commit_text({"commit": "0123456789abcdef", "dirty": True}) == "0123456-dirty"
    assert commit_text({"commit": "0123456789abcdef", "dirty": False}) == "0123456"
    lines = provenance_lines({**record, "dirty": False}, {"seeds": "0, 1"})
    assert lines[1].endswith("(clean)") and lines[3] == "- command: `cmd`" and lines[-1] == "- seeds: 0, 1"
    assert record["cores"] == os.cpu_count() and record["torch"]


def test_runs_are_tested_on_a_held_out_test_set_or_on_the_users_test_list(tmp_path: Path):
    """Demo scale without user data: each test role gets its own generated dataset (the domain of the role's
    training dataset, another seed), tested on every scene; a dataset the user gives is tested on --test-list."""
    evidence = Evidence(Settings(tmp_path / "e", "demo", Scale((32, 32), 1), {}, test_list="val"))
    made = []
    evidence._prepare = made.append  # record the synth steps instead of generating 8 scenes
    for role, domain in (("target", "dusk"), ("ssl", "mixed")):
        root, scenes = evidence.test_set(role)
        assert (root, scenes) == (tmp_path / "e" / "data" / f"test-{role}", "all")
        test_step = made[-1]
        assert test_step.name == f"synth-test-{role}" and option_value(test_step.argv, "--domain") == domain
        evidence.dataset(role)
        train_step = made[-1]
        assert train_step.name == f"synth-{role}" and option_value(train_step.argv, "--domain") == domain
        assert option_value(test_step.argv, "--seed") != option_value(train_step.argv, "--seed")
    given = Evidence(Settings(tmp_path / "g", "demo", Scale((32, 32), 1), {"target": tmp_path / "t"}, test_list="val"))
    assert given.test_set("target") == (tmp_path / "t", "val")
    lines = table_lines("uda", [{**run, "test": {"data": "T", "list": "all", "scenes": 8}} for run in RUNS])
    assert "Tested on T (list all, 8 scenes)." in lines


def test_paper_scale_needs_the_datasets(tmp_path: Path):
    done = subprocess.run(
        [sys.executable, "-m", "evidence", "run", "--profile", "dtu", "--out", str(tmp_path / "e")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 1
    assert "give the source, ssl, target dataset(s)" in done.stderr
    missing = tmp_path / "nowhere"
    assert main(["run", "--data", str(missing), "--out", str(tmp_path / "e")]) == 1
    assert main(["report", "--out", str(missing)]) == 1


def test_one_row_end_to_end_then_skipped_when_complete(synth_root: Path, tmp_path: Path):
    """The real chain for one row (trainer fit 1 step at 32x32, predict, fuse, evaluate as subprocesses) on
    the tiny synthetic dataset; a second call runs nothing and returns the same result."""
    settings = Settings(tmp_path, "demo", Scale((32, 32), 1), {"source": synth_root, "target": synth_root}, threads=1)
    row = ROWS_BY_NAME["source_only"]
    first = Evidence(settings).run(row, seed=0, split_seed=0)
    assert first["metrics"]["mae"] > 0 and 0 <= first["metrics"]["within_3.2"] <= 1
    assert first["flags"] == ["--labels", "all", "--terms", "sup"]
    scored = json.loads((tmp_path / "runs/source_only/seed0/metrics.json").read_text())["depth"]["scenes"]
    assert first["test"] == {"data": str(synth_root), "list": "test", "scenes": len(scored)} and scored
    stages = json.loads((tmp_path / "runs/source_only/seed0/stages.json").read_text())
    assert list(stages) == ["fit", "predict", "fuse", "evaluate"]
    assert "--max-steps" in stages["fit"]["argv"] and "32x32" in stages["fit"]["argv"]
    logs = sorted((tmp_path / "runs/source_only/seed0/logs").iterdir())
    mtimes = [p.stat().st_mtime_ns for p in logs]
    second = Evidence(settings).run(row, seed=0, split_seed=0)
    assert second == first
    assert [p.stat().st_mtime_ns for p in logs] == mtimes  # no step ran again
    with pytest.raises(DataError, match="another command line"):
        Evidence(Settings(tmp_path, "demo", Scale((32, 32), 2), settings.data, threads=1)).run(row, 0, 0)


def test_the_pi_model_row_plans_and_runs_end_to_end(synth_root: Path, tmp_path: Path):
    """The Pi-model row's real chain at the tests' scale (1 step at 32x32): trained with L_sup on the source
    and L_pi on the target as its unlabeled stream, then tested on the target."""
    target = tmp_path / "target"
    shutil.copytree(synth_root, target)
    settings = Settings(tmp_path / "e", "demo", Scale((32, 32), 1), {"source": synth_root, "target": target}, threads=1)
    done = Evidence(settings).run(ROWS_BY_NAME["pi_model"], seed=0, split_seed=0)
    assert done["flags"] == ["--labels", "all", "--terms", "sup,pi", "--unlabeled-data", str(target)]
    assert done["test"]["data"] == str(target) and done["metrics"]["mae"] > 0
    (record,) = [
        json.loads(line) for line in (tmp_path / "e/runs/pi_model/seed0/run/log.jsonl").read_text().splitlines()
    ]
    assert set(record) >= {"sup", "pi"} and "photo" not in record and record["pi"] > 0


def test_runs_in_parallel_overlap_and_give_the_results_of_runs_alone(synth_root: Path, tmp_path: Path):
    """Two seeds trained at once (--jobs 2, one thread each) overlap in time and give, seed for seed, the
    figures of a run made alone in another folder: the runs share nothing but the prepared artefacts."""
    data = {"source": synth_root, "target": synth_root}
    row = ROWS_BY_NAME["target_oracle"]
    alone = Evidence(Settings(tmp_path / "alone", "demo", Scale((32, 32), 1), data, threads=1)).run(row, 1, 0)
    together = tmp_path / "together"
    run_jobs(Evidence(Settings(together, "demo", Scale((32, 32), 1), data, threads=1)), [(row, 0, 0), (row, 1, 0)], 2)
    fits = [json.loads((together / f"runs/target_oracle/seed{s}/stages.json").read_text())["fit"] for s in (0, 1)]
    assert fits[0]["started"] < fits[1]["started"] + fits[1]["wall_s"]
    assert fits[1]["started"] < fits[0]["started"] + fits[0]["wall_s"]
    second = json.loads((together / "runs/target_oracle/seed1/result.json").read_text())
    assert second["metrics"] == alone["metrics"]
    assert default_threads(1, None) is None and default_threads(4, 3) == 3
    assert default_threads(2, None) == max(1, (os.cpu_count() or 1) // 2)


def test_a_failing_run_is_raised_with_its_log_and_leaves_no_result(synth_root: Path, tmp_path: Path):
    """Runs whose steps exit non-zero (the interpreter is `false`): StepFailed names the fit's log, no run
    writes a result and no run starts after the first failure."""
    false = shutil.which("false")
    data = {"source": synth_root, "target": synth_root}
    settings = Settings(tmp_path, "demo", Scale((32, 32), 1), data, threads=1, python=false)
    jobs = [(ROWS_BY_NAME["source_only"], seed, 0) for seed in range(4)]
    with pytest.raises(StepFailed, match=r"fit failed \(exit 1\); log .*fit\.log"):
        run_jobs(Evidence(settings), jobs, 2)
    assert not list(tmp_path.glob("runs/*/*/result.json"))
    assert len(list(tmp_path.glob("runs/source_only/*/logs/fit.log"))) <= 2  # the two started at once
