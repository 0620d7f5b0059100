"""`trainer predict` on the synthetic data with random-weight checkpoints in both layouts: every file at the
right size, cams with K at the predicted size, re-runs skip complete scenes, foreign checkpoints and
settings are refused before any work, profiles and sizes resolve as documented."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.data.io import (
    PairEntry,
    read_cam,
    read_image,
    read_pair,
    read_pfm,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
)
from common.errors import DataError
from common.profiles import profile_names, read_profile
from common.runtime.outputs import LOCK_NAME
from common.settings import resolve
from tests.base import cam_by_hand, image_by_hand, pfm_by_hand
from trainer.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
from trainer.cli import app
from trainer.model import CascadeMVSNet
from trainer.predict import (
    PredictSettings,
    predict_dataset,
    resolve_checkpoint,
    view_outputs,
)

SCENE = "scene002"  # the synthetic data's test list
VIEWS = (0,)  # the reference views left in the copy's pair.txt: one forward per run keeps the tests fast


@pytest.fixture(scope="module")
def data(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the synthetic data whose test scene keeps sources for the VIEWS only (the other entries have
    none: bad data, dropped under SDA_MVS_SKIP_BAD=1, which :func:`skip_bad` sets for this module)."""
    root = tmp_path_factory.mktemp("predict") / "data"
    shutil.copytree(synth_root, root, ignore=shutil.ignore_patterns("gt"))
    pair = read_pair(root / SCENE / "pair.txt")
    write_pair(root / SCENE / "pair.txt", [e if e.ref in VIEWS else PairEntry(e.ref, (), ()) for e in pair])
    return root


@pytest.fixture(scope="module", autouse=True)
def skip_bad() -> Iterator[None]:
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SDA_MVS_SKIP_BAD", "1")
        yield


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One random-weight CascadeMVSNet saved as ours ({"model", "epoch", "optimizer"}) and as a bare state dict."""
    folder = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    state = CascadeMVSNet().state_dict()
    paths = {"ours": folder / "model_000003.ckpt", "bare": folder / "bare.pth"}
    torch.save({"model": state, "epoch": 3, "optimizer": {"state": {}, "param_groups": []}}, paths["ours"])
    torch.save(state, paths["bare"])
    return paths


def _predict_cli(data: Path, checkpoint: Path, out: Path, *extra: str):
    args = ["predict", "--data", str(data), "--checkpoint", str(checkpoint), "--out", str(out), "--views", "3"]
    return CliRunner().invoke(app, [*args, *extra])


@pytest.fixture(scope="module")
def predicted(data: Path, checkpoints: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pred") / "ours"
    result = _predict_cli(data, checkpoints["ours"], out)
    assert result.exit_code == 0, result.output
    return out


def test_depth_and_confidence_are_at_the_input_size_and_in_range(predicted: Path):
    for view in VIEWS:
        paths = view_outputs(predicted, SCENE, view)
        depth, confidence = read_pfm(paths.depth), read_pfm(paths.confidence)
        assert depth.shape == confidence.shape == (64, 64)
        assert np.isfinite(depth).all() and (depth > 0).all()
        assert ((confidence >= 0) & (confidence <= 1 + 1e-6)).all()


def test_written_cams_are_the_sources_at_the_native_size(predicted: Path, data: Path):
    for view in VIEWS:
        cam = read_cam(view_outputs(predicted, SCENE, view).cam)
        source = read_cam(data / SCENE / "cams" / f"{view:08d}_cam.txt")
        np.testing.assert_allclose(cam.intrinsic, source.intrinsic, rtol=1e-9)  # native size: K unchanged
        np.testing.assert_allclose(cam.extrinsic, source.extrinsic, rtol=1e-9)
        assert (cam.depth_min, cam.depth_interval) == (source.depth_min, source.depth_interval)


def test_reference_images_and_pictures_are_written_at_the_input_size(predicted: Path, data: Path):
    for view in VIEWS:
        paths = view_outputs(predicted, SCENE, view)
        # the reference image of light 0 (the lowest light), unresized
        np.testing.assert_array_equal(
            read_image(paths.image), read_image(data / SCENE / "images" / f"{view:08d}_0.png")
        )
        for png in (paths.depth_png, paths.confidence_png):
            assert read_image(png).shape == (64, 64, 3)


def test_prediction_folder_holds_the_test_list_samples_and_pair_file(predicted: Path, data: Path):
    assert not view_outputs(predicted, SCENE, 2).depth.exists()  # no sources left: not a sample
    assert (predicted / SCENE / "pair.txt").read_bytes() == (data / SCENE / "pair.txt").read_bytes()
    # the test list only, and the settings predict ran with
    assert sorted(p.name for p in predicted.iterdir()) == [LOCK_NAME, "predict.settings.json", SCENE]


def test_both_checkpoint_layouts_predict_the_same(predicted: Path, data: Path, checkpoints, tmp_path: Path):
    results = predict_dataset(data, checkpoints["bare"], tmp_path, PredictSettings(num_views=3), progress=False)
    assert [(r.scene, r.views, r.skipped) for r in results] == [(SCENE, VIEWS, False)]
    for view in VIEWS:
        for name in ("depth", "confidence"):
            ours = read_pfm(getattr(view_outputs(predicted, SCENE, view), name))
            bare = read_pfm(getattr(view_outputs(tmp_path, SCENE, view), name))
            np.testing.assert_array_equal(ours, bare)


def test_rerun_skips_a_complete_scene(predicted: Path, data: Path, checkpoints):
    files = sorted(p for p in predicted.rglob("*") if p.is_file() and p.name != LOCK_NAME)
    before = {p: p.stat().st_mtime_ns for p in files}
    result = _predict_cli(data, checkpoints["ours"], predicted)
    assert result.exit_code == 0 and "complete, skipped" in result.stdout
    assert {p: p.stat().st_mtime_ns for p in files} == before
    assert sorted(p for p in predicted.rglob("*") if p.is_file() and p.name != LOCK_NAME) == files  # no temp file


def test_other_settings_are_refused(predicted: Path, data: Path, checkpoints):
    result = _predict_cli(data, checkpoints["ours"], predicted, "--views", "2")
    assert result.exit_code == 1
    assert "predict.json" in result.stderr and "num_views" in result.stderr and "--force" in result.stderr


def test_bf16_predicts_on_the_cpu_near_float32_and_fp16_is_refused(
    predicted: Path, data: Path, checkpoints, tmp_path: Path
):
    """--amp bf16 runs the convolutions in bfloat16 under the CPU's autocast: other depths (so autocast is in
    effect) within a fraction of a depth interval's worth of float32's; fp16 is refused before any file."""
    result = _predict_cli(data, checkpoints["ours"], tmp_path / "bf16", "--amp", "bf16", "--device", "cpu")
    assert result.exit_code == 0, result.output
    for view in VIEWS:
        exact = read_pfm(view_outputs(predicted, SCENE, view).depth)
        low = read_pfm(view_outputs(tmp_path / "bf16", SCENE, view).depth)
        assert not np.array_equal(low, exact)
        assert np.median(np.abs(low - exact) / exact) < 0.01
    result = _predict_cli(data, checkpoints["ours"], tmp_path / "fp16", "--amp", "fp16", "--device", "cpu")
    assert result.exit_code == 1 and "amp fp16 runs on CUDA only" in result.stderr
    assert not (tmp_path / "fp16").exists()


def _resized_copy(data: Path, root: Path, size: tuple[int, int], scale_cams: bool) -> Path:
    """A copy of ``data`` with the test scene's images resized to ``size`` (and K scaled to match)."""
    shutil.copytree(data, root)
    for path in (root / SCENE / "images").iterdir():
        write_image(path, cv2.resize(read_image(path), size, interpolation=cv2.INTER_LINEAR))
    if scale_cams:
        for path in (root / SCENE / "cams").iterdir():
            write_cam(path, read_cam(path).scaled(size[0] / 64, size[1] / 64))
    return root


def test_cams_hold_k_at_the_predicted_size_and_incomplete_scenes_are_redone(data: Path, checkpoints, tmp_path):
    # images of 128x128 predicted at 64x64 (the shape the other tests use: no new-shape warm-up of oneDNN)
    large = _resized_copy(data, tmp_path / "large", (128, 128), scale_cams=True)
    out, settings = tmp_path / "out", PredictSettings(num_views=3, size=(64, 64))
    predict_dataset(large, checkpoints["ours"], out, settings, progress=False)
    for view in VIEWS:
        paths = view_outputs(out, SCENE, view)
        assert read_pfm(paths.depth).shape == (64, 64) and read_image(paths.image).shape == (64, 64, 3)
        k = read_cam(large / SCENE / "cams" / f"{view:08d}_cam.txt").intrinsic  # K of the 128x128 images
        expected = np.array([[k[0, 0] / 2, 0, k[0, 2] / 2], [0, k[1, 1] / 2, k[1, 2] / 2], [0, 0, 1]])
        np.testing.assert_allclose(read_cam(paths.cam).intrinsic, expected, rtol=1e-9)
    missing = view_outputs(out, SCENE, VIEWS[-1]).confidence_png
    missing.unlink()
    results = predict_dataset(large, checkpoints["ours"], out, settings, progress=False)
    assert not results[0].skipped and missing.is_file()


def test_a_foreign_checkpoint_is_refused_before_any_work(data: Path, tmp_path: Path):
    foreign = tmp_path / "resnet.ckpt"
    torch.save({"model": torch.nn.Conv2d(3, 8, 3).state_dict(), "epoch": 1}, foreign)
    out = tmp_path / "out"
    result = _predict_cli(data, foreign, out)
    assert result.exit_code == 1 and str(foreign) in result.stderr and "not a CasMVSNet" in result.stderr
    assert not out.exists()


def test_native_size_must_be_a_multiple_of_32(
    synth_root: Path, data: Path, checkpoints, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    root = _resized_copy(data, tmp_path / "odd", (48, 40), scale_cams=False)
    shutil.copyfile(synth_root / SCENE / "pair.txt", root / SCENE / "pair.txt")  # no entry to drop
    monkeypatch.delenv("SDA_MVS_SKIP_BAD")
    result = _predict_cli(root, checkpoints["ours"], tmp_path / "out")
    assert result.exit_code == 1 and "48x40" in result.stderr and "--size" in result.stderr


def views_and_size(profile: str | None, **given: object) -> tuple[int, tuple[int, int] | None]:
    chosen = resolve(PredictSettings, "predict", profile, given=given).settings
    return chosen.num_views, chosen.size


def test_profiles_and_their_overrides():
    assert views_and_size("dtu") == (5, (1152, 864))
    assert views_and_size("blendedmvs") == (5, (768, 576))
    assert views_and_size("tnt") == (7, (1920, 1056))
    assert views_and_size("tnt", num_views=3, size="64x32") == (3, (64, 32))  # explicit options override
    assert views_and_size(None) == (5, None)  # native size
    assert {n for n in profile_names() if "predict" in read_profile(n)} == {"demo", "dtu", "blendedmvs", "gta", "tnt"}
    with pytest.raises(ValueError, match="no profile 'eth3d'; packaged: blendedmvs, demo, dtu, gta, tnt"):
        views_and_size("eth3d")
    with pytest.raises(ValueError, match=r"--views must be >= 2, got 1"):
        views_and_size(None, num_views=1)


def test_a_run_directory_resolves_to_its_newest_checkpoint(tmp_path):
    empty = tmp_path / "run"
    empty.mkdir()
    with pytest.raises(DataError, match="holds no checkpoint"):
        resolve_checkpoint(empty)
    for step, name in ((3, "model_000000.ckpt"), (5, "last.ckpt")):
        torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "global_step": step}, empty / name)
    assert resolve_checkpoint(empty) == empty / "last.ckpt"
    assert resolve_checkpoint(empty / "model_000000.ckpt") == empty / "model_000000.ckpt"


@pytest.fixture(scope="module")
def sharp(checkpoints: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The random checkpoint with its probability heads x 300: a peaked cost volume whose depth varies over
    the image (the plain random model predicts a near-constant depth, blind to a flipped or shifted map)."""
    record = torch.load(checkpoints["ours"], weights_only=True)
    for stage in range(3):
        record["model"][f"cost_regularization.{stage}.prob.weight"] *= 300.0
    path = tmp_path_factory.mktemp("sharp") / "model_000003.ckpt"
    torch.save(record, path)
    return path


def test_written_depth_and_confidence_equal_the_model_on_the_files(data: Path, sharp: Path, tmp_path: Path):
    """The PFMs, read by the format's definition (rows bottom to top, little-endian for a negative scale),
    equal CasMVSNet of the same checkpoint run here on a sample built by hand from the files (the reference
    and its first two pair.txt sources, the PNGs /255, K scaled per stage, 192 hypotheses from the cam's
    depth line at the generic layout's interval scale 1.06), pixel for pixel, in the same orientation."""
    assert _predict_cli(data, sharp, tmp_path).exit_code == 0
    model = CascadeMVSNet()
    model.load_state_dict(torch.load(sharp, weights_only=True)["model"])
    model.eval()
    lines = (data / SCENE / "pair.txt").read_text().split("\n")
    for view in VIEWS:
        sources = [int(x) for x in lines[2 + 2 * lines[1::2].index(str(view))].split()[1::2]]
        views = [view, *sources[:2]]
        imgs = np.stack([image_by_hand(data / SCENE / "images" / f"{v:08d}_0.png") for v in views])
        cams = [cam_by_hand(data / SCENE / "cams" / f"{v:08d}_cam.txt") for v in views]
        proj = {}
        for stage, scale in (("stage1", 0.25), ("stage2", 0.5), ("stage3", 1.0)):
            matrices = np.zeros((1, len(views), 2, 4, 4), dtype=np.float32)
            for i, (extrinsic, intrinsic, _) in enumerate(cams):
                matrices[0, i, 0], matrices[0, i, 1] = extrinsic, np.eye(4)
                matrices[0, i, 1, :3, :3] = np.diag([scale, scale, 1]) @ intrinsic
            proj[stage] = torch.from_numpy(matrices)
        depth_min, interval = cams[0][2][:2]
        hypotheses = torch.from_numpy((depth_min + interval * 1.06 * np.arange(192)).astype(np.float32))[None]
        with torch.no_grad():
            outputs = model(torch.from_numpy(imgs).permute(0, 3, 1, 2)[None], proj, hypotheses)
        paths = view_outputs(tmp_path, SCENE, view)
        for path, expected in ((paths.depth, outputs["depth"]), (paths.confidence, outputs["photometric_confidence"])):
            expected = expected[0].numpy()
            written, scale = pfm_by_hand(path)
            assert scale == -1.0 and written.shape == (64, 64)
            tolerance = 1e-3 * interval if path == paths.depth else 1e-5  # round-off: measured 3e-4 and 3e-7
            np.testing.assert_allclose(written, expected, rtol=0, atol=tolerance)
            for moved in (expected[:, ::-1], expected[::-1], np.roll(expected, 1, axis=1)):  # the test sees these
                assert np.abs(moved - expected).max() > 20 * tolerance


def test_a_rerun_predicts_exactly_the_incomplete_scenes_again_to_the_same_bits(data: Path, checkpoints, tmp_path: Path):
    """A complete scene is skipped as it stands (a depth map changed on purpose stays changed: nothing is
    predicted twice); once one of its files is missing, the scene is predicted again, to the first run's bits."""
    settings = PredictSettings(num_views=3)
    predict_dataset(data, checkpoints["ours"], tmp_path, settings, progress=False)
    paths = view_outputs(tmp_path, SCENE, VIEWS[0])
    first = paths.depth.read_bytes()
    write_pfm(paths.depth, read_pfm(paths.depth) + 1.0)
    changed = paths.depth.read_bytes()
    results = predict_dataset(data, checkpoints["ours"], tmp_path, settings, progress=False)
    assert [r.skipped for r in results] == [True] and paths.depth.read_bytes() == changed
    paths.confidence.unlink()
    results = predict_dataset(data, checkpoints["ours"], tmp_path, settings, progress=False)
    assert [r.skipped for r in results] == [False] and paths.depth.read_bytes() == first
