"""`trainer fuse` and `trainer evaluate` on the synthetic data, with the GT depth maps as a perfect
"prediction" (confidence 1) and a noisy copy of them: perfect depth metrics, small cloud errors, noise
scoring worse, the JSON and the tables, the input errors naming their file, and the GT cloud's source: the
dataset's shipped cloud first, else `trainer gt-cloud`'s output (--gt-clouds), else refused naming gt-cloud."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.io import read_mask, read_pfm, write_pfm, write_ply
from trainer.cli import app
from trainer.fusion import prediction_paths
from trainer.predict import write_view_outputs

SCENES = ("scene000", "scene002")
NOISE_MM = 3.0  # about 1.2 depth intervals (2.43 mm)


def _write_prediction(data: Path, out: Path, noise: float, seed: int = 0) -> Path:
    """The dataset's GT depth (+ Gaussian noise of ``noise`` mm on valid pixels) in the predict layout."""
    dataset = MVSDataset(data, list_name=None, num_views=2, lights=0, load_depth=True)
    rng = np.random.default_rng(seed)
    for index, (scene, ref, _, _) in enumerate(dataset.keys):
        if scene not in SCENES:
            continue
        sample = dataset[index]
        depth = sample["depth"]["stage3"].numpy()
        depth = np.where(depth > 0, depth + rng.normal(0.0, noise, depth.shape), 0.0).astype(np.float32)
        image = sample["imgs"][0].permute(1, 2, 0).numpy()
        camera = dataset.camera(scene, ref)
        write_view_outputs(out, scene, ref, depth, np.ones_like(depth), camera, image, (400.0, 1000.0))
    for scene in SCENES:
        shutil.copyfile(data / scene / "pair.txt", out / scene / "pair.txt")
    return out


def _fuse(pred: Path, clouds: Path, data: Path, *extra: str):
    args = ["fuse", "--depths", str(pred), "--out", str(clouds), "--data", str(data), "--min-views", "2"]
    return CliRunner().invoke(app, [*args, *extra])


def _evaluate(pred: Path, data: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, ["evaluate", "--pred", str(pred), "--data", str(data), "--out", str(out), *extra])


@pytest.fixture(scope="module")
def runs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Perfect and noisy predictions, fused and evaluated (DTU protocol and T&T at tau = 2 mm)."""
    base = tmp_path_factory.mktemp("eval")
    found = {}
    for name, noise in (("perfect", 0.0), ("noisy", NOISE_MM)):
        pred = _write_prediction(synth_root, base / name, noise)
        fused = _fuse(pred, base / f"{name}_clouds", synth_root)
        assert fused.exit_code == 0, fused.output
        metrics = base / f"{name}.json"
        result = _evaluate(pred, synth_root, metrics, "--clouds", str(base / f"{name}_clouds"), "--tau", "2")
        assert result.exit_code == 0, result.output
        found[name] = {"pred": pred, "clouds": base / f"{name}_clouds", "stdout": result.stdout}
        found[name]["report"] = json.loads(metrics.read_text())
    return found


def _cloud(report: dict, protocol: str, scene: str) -> dict:
    return next(r for r in report["clouds"]["scenes"] if r["protocol"] == protocol and r["scene"] == scene)


def test_perfect_depth_maps_score_perfectly(runs):
    depth = runs["perfect"]["report"]["depth"]
    assert [s["scene"] for s in depth["scenes"]] == list(SCENES)
    for result in [*depth["scenes"], depth["overall"]]:
        assert result["mae"] == 0.0 and result["within"] == [1.0, 1.0, 1.0] and result["n_valid"] > 0
    assert [v["view"] for v in depth["scenes"][0]["views"]] == [0, 1, 2, 3, 4]
    assert depth["scenes"][0]["thresholds"] == pytest.approx([0.8 * 2.43, 1.6 * 2.43, 3.2 * 2.43])
    assert "nearest" in depth["note"]


def test_fused_perfect_depth_lies_on_the_gt_surface(runs):
    report = runs["perfect"]["report"]
    interval = 2.43  # mm, the synthetic cams' DEPTH_INTERVAL
    for scene in SCENES:
        dtu = _cloud(report, "dtu", scene)
        # measured 1.30 / 2.93 mm (scene000): accuracy is bounded by the GT cloud's own 2.8 mm spacing,
        # completeness by the 64x64 maps' 5.6 mm pixel footprint
        assert dtu["accuracy"] < 0.6 * interval and dtu["completeness"] < 1.5 * interval
        assert dtu["n_in_mask"] > 0.9 * dtu["n_thinned"]
        assert _cloud(report, "tnt", scene)["precision"] > 80.0
    assert set(report["clouds"]["mean"]) == {"dtu", "tnt"}


def test_noise_scores_worse(runs, synth_root):
    perfect, noisy = runs["perfect"]["report"], runs["noisy"]["report"]
    # the pooled MAE against a direct computation over the files
    errors = []
    for scene in SCENES:
        for view in range(5):
            pred = read_pfm(prediction_paths(runs["noisy"]["pred"], scene, view).depth)
            gt = read_pfm(synth_root / scene / "depths" / f"{view:08d}.pfm")
            valid = read_mask(synth_root / scene / "masks" / f"{view:08d}.png", 127) & (gt > 0)
            errors.append(np.abs(pred[valid].astype(np.float64) - gt[valid]))
    errors = np.concatenate(errors)
    overall = noisy["depth"]["overall"]
    assert overall["mae"] == pytest.approx(errors.mean(), rel=1e-9)
    assert overall["within"][0] == pytest.approx(np.mean(errors <= 0.8 * 2.43), rel=1e-9)
    assert overall["mae"] > 0.5 * NOISE_MM and overall["within"][0] < 0.7
    for scene in SCENES:
        for key in ("accuracy", "completeness", "overall"):
            assert _cloud(noisy, "dtu", scene)[key] > _cloud(perfect, "dtu", scene)[key]


def test_tables_on_stdout_and_json_file(runs):
    stdout = runs["perfect"]["stdout"]
    assert "| scene | valid px | MAE |" in stdout and "| overall (pooled) |" in stdout
    assert "| scene | acc. | comp. | overall |" in stdout and "| F-score % |" in stdout
    assert "nearest neighbour" in stdout
    report = runs["perfect"]["report"]
    assert report["settings"]["tau"] == 2.0 and report["settings"]["spacing"] == 0.2


def test_fuse_skips_existing_clouds(runs, synth_root):
    clouds = runs["perfect"]["clouds"]
    before = {p: p.stat().st_mtime_ns for p in clouds.iterdir()}
    result = _fuse(runs["perfect"]["pred"], clouds, synth_root)
    assert result.exit_code == 0 and result.stdout.count("exists, skipped") == len(SCENES)
    assert {p: p.stat().st_mtime_ns for p in clouds.iterdir()} == before


def test_without_clouds_only_depth_is_evaluated(runs, synth_root, tmp_path):
    result = _evaluate(runs["perfect"]["pred"], synth_root, tmp_path / "m.json")
    assert result.exit_code == 0 and "no fused cloud" in result.stderr
    report = json.loads((tmp_path / "m.json").read_text())
    assert report["clouds"]["scenes"] == [] and report["depth"]["overall"]["mae"] == 0.0


def _copy_scene(runs, tmp_path: Path, scene: str = "scene000", as_name: str | None = None) -> Path:
    pred = tmp_path / "pred"
    shutil.copytree(runs["perfect"]["pred"] / scene, pred / (as_name or scene))
    return pred


def test_a_missing_depth_file_is_named(runs, synth_root, tmp_path):
    pred = _copy_scene(runs, tmp_path)
    missing = prediction_paths(pred, "scene000", 3).depth
    missing.unlink()
    result = _evaluate(pred, synth_root, tmp_path / "m.json")
    assert result.exit_code == 1 and str(missing) in result.stderr and "views [3]" in result.stderr
    assert not (tmp_path / "m.json").exists()
    fused = _fuse(pred, tmp_path / "clouds", synth_root)
    assert fused.exit_code == 1 and str(missing) in fused.stderr


def test_an_empty_cloud_is_named_and_its_cloud_metrics_skipped(runs, synth_root, tmp_path):
    """A fused cloud without points is a result (fusion kept no pixel: an untrained model), not bad input: the
    depth metrics are reported and the cloud is named in a note; a missing --clouds file is refused."""
    pred = _copy_scene(runs, tmp_path)
    empty = tmp_path / "clouds" / "scene000.ply"
    write_ply(empty, np.zeros((0, 3)))
    result = _evaluate(pred, synth_root, tmp_path / "m.json", "--clouds", str(tmp_path / "clouds"))
    assert result.exit_code == 0 and f"{empty}: the fused cloud has no points" in result.stderr
    report = json.loads((tmp_path / "m.json").read_text())
    assert report["clouds"]["scenes"] == [] and report["depth"]["overall"]["mae"] == 0.0
    missing = _evaluate(pred, synth_root, tmp_path / "m.json", "--clouds", str(tmp_path / "nowhere"))
    assert missing.exit_code == 1 and "scene000.ply" in missing.stderr


def test_a_scene_absent_from_the_ground_truth(runs, synth_root, tmp_path):
    pred = _copy_scene(runs, tmp_path, as_name="scene999")
    result = _evaluate(pred, synth_root, tmp_path / "m.json")
    assert result.exit_code == 1 and "scene999" in result.stderr and "not in this dataset" in result.stderr


def test_depth_in_other_units_is_detected(runs, synth_root, tmp_path):
    pred = _copy_scene(runs, tmp_path)
    for view in range(5):
        path = prediction_paths(pred, "scene000", view).depth
        write_pfm(path, read_pfm(path) / 1000.0)  # metres instead of mm
    result = _evaluate(pred, synth_root, tmp_path / "m.json")
    assert result.exit_code == 1 and "different units" in result.stderr


def _gt_cloud(data: Path, out: Path):
    args = ["gt-cloud", "--data", str(data), "--out", str(out), "--list", "all", "--min-views", "2", "--device", "cpu"]
    return CliRunner().invoke(app, [*args, "--scenes", ",".join(SCENES)])


def test_without_a_shipped_cloud_the_gt_cloud_output_is_used(runs, synth_root, tmp_path):
    """A copy of the data without gt/: refused naming gt-cloud, then measured against its output. The perfect
    prediction's cloud is the GT depth fused by the same filter as gt-cloud's, so the two clouds are the same:
    precision and recall 100 exactly."""
    data = tmp_path / "data"
    for scene in SCENES:
        shutil.copytree(synth_root / scene, data / scene, ignore=shutil.ignore_patterns("gt"))
    pred, metrics, gt = runs["perfect"]["pred"], tmp_path / "m.json", tmp_path / "gt_clouds"
    args = ("--clouds", str(runs["perfect"]["clouds"]), "--tau", "2")
    refused = _evaluate(pred, data, metrics, *args)
    assert refused.exit_code == 1 and "trainer gt-cloud" in refused.stderr and "--gt-clouds" in refused.stderr
    assert str(data / "scene000" / "gt" / "points.ply") in refused.stderr
    missing = _evaluate(pred, data, metrics, *args, "--gt-clouds", str(gt))
    assert missing.exit_code == 1 and str(gt / "scene000.ply") in missing.stderr and "gt-cloud" in missing.stderr
    assert not metrics.exists()
    assert _gt_cloud(data, gt).exit_code == 0
    result = _evaluate(pred, data, metrics, *args, "--gt-clouds", str(gt))
    assert result.exit_code == 0, result.output
    report = json.loads(metrics.read_text())
    assert {r["protocol"] for r in report["clouds"]["scenes"]} == {"tnt"}  # no observation mask: no DTU protocol
    for scene in SCENES:
        tnt = _cloud(report, "tnt", scene)
        assert tnt["gt"] == str(gt / f"{scene}.ply") and tnt["precision"] == tnt["recall"] == 100.0
    assert report["settings"]["gt_clouds"] == str(gt)


def test_a_shipped_cloud_is_used_before_the_gt_cloud_output(runs, synth_root, tmp_path):
    gt = tmp_path / "gt_clouds"
    assert _gt_cloud(synth_root, gt).exit_code == 0
    metrics = tmp_path / "m.json"
    args = ("--clouds", str(runs["perfect"]["clouds"]), "--gt-clouds", str(gt))
    result = _evaluate(runs["perfect"]["pred"], synth_root, metrics, *args)
    assert result.exit_code == 0 and f"{gt / 'scene000.ply'}: not used" in result.stderr
    report = json.loads(metrics.read_text())
    assert _cloud(report, "dtu", "scene000")["gt"] == str(synth_root / "scene000" / "gt" / "points.ply")
    assert _cloud(report, "dtu", "scene000") == _cloud(runs["perfect"]["report"], "dtu", "scene000")
