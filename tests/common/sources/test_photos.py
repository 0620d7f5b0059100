"""Zero-label training on photos: the Middlebury pair converter (common.sources.middlebury), the fitting size
(common.sources.fitting_size) and fit-ae and fit-spn on several roots (stylegen.options.DatasetUnion); the
`make all LABELED=synthetic` chain itself: tests/pipeline/test_chain.py."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from skimage.data import stereo_motorcycle
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.io import read_cam, read_image, read_pair, read_pfm, read_ply
from common.errors import DataError
from common.sources.fitting_size import fitting_size, nearest_multiple
from common.sources.middlebury import SCENE, convert_middlebury
from stylegen.autoencoder import load_autoencoder
from stylegen.cli import app
from stylegen.options import open_datasets

# The pair's calibration as the skimage docstring states it, for the 741x500 images.
F, CX, CY, DOFFS, B = 994.978, 311.193, 254.877, 31.086, 193.001


@pytest.fixture(scope="module")
def native_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("middlebury") / "native"
    convert_middlebury(root)
    return root


@pytest.fixture(scope="module")
def small_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("middlebury") / "small"
    convert_middlebury(root, (96, 64))
    return root


def test_depth_is_f_b_over_disparity_plus_doffs(native_root: Path) -> None:
    _, _, disparity = stereo_motorcycle()
    depth = read_pfm(native_root / SCENE / "depths" / "00000000.pfm")
    for v, u in [(100, 200), (250, 370), (400, 600), (30, 700)]:
        assert np.isfinite(disparity[v, u])
        assert depth[v, u] == pytest.approx(F * B / (disparity[v, u] + DOFFS), rel=1e-6)
    assert (depth[~np.isfinite(disparity)] == 0).all()


def test_cams_map_a_left_pixel_to_its_disparity_match(native_root: Path) -> None:
    """A left pixel at its GT depth, projected with the written cams, lands on x - d of the right image."""
    _, _, disparity = stereo_motorcycle()
    cams = [read_cam(native_root / SCENE / "cams" / f"{v:08d}_cam.txt") for v in (0, 1)]
    assert cams[0].intrinsic[0, 0] == pytest.approx(F) and cams[0].intrinsic[:2, 2] == pytest.approx([CX, CY])
    assert np.linalg.norm(cams[1].center - cams[0].center) == pytest.approx(B)
    depth = read_pfm(native_root / SCENE / "depths" / "00000000.pfm")
    for v, u in [(120, 250), (300, 420), (450, 150)]:
        world = np.linalg.inv(cams[0].projection) @ np.array([u * depth[v, u], v * depth[v, u], depth[v, u], 1.0])
        x, y, z, _ = cams[1].projection @ world
        assert (x / z, y / z) == pytest.approx((u - disparity[v, u], v), abs=1e-3)
    right = read_pfm(native_root / SCENE / "depths" / "00000001.pfm")
    v, u = 300, 420
    assert right[v, round(u - disparity[v, u])] == pytest.approx(depth[v, u], rel=0.02)
    entries = read_pair(native_root / SCENE / "pair.txt")
    assert [(e.ref, e.sources) for e in entries] == [(0, (1,)), (1, (0,))]


def test_small_scene_is_a_scaled_crop_that_the_dataset_reads(small_root: Path) -> None:
    cam = read_cam(small_root / SCENE / "cams" / "00000000_cam.txt")
    scale = max(96 / 741, 64 / 500)
    assert cam.intrinsic[0, 0] == pytest.approx(F * scale)
    assert read_image(small_root / SCENE / "images" / "00000001.png").shape == (64, 96, 3)
    sample = MVSDataset(small_root, list_name="train", num_views=2)[0]
    depth, mask = sample["depth"]["stage3"], sample["mask"]["stage3"]
    assert 0.8 < float(mask.mean()) < 1.0
    valid = depth[mask > 0]
    assert float(valid.min()) >= cam.depth_min and float(valid.max()) <= cam.depth_max
    cloud = read_ply(small_root / SCENE / "gt" / "points.ply")
    gt = read_pfm(small_root / SCENE / "depths" / "00000000.pfm")
    assert len(cloud.xyz) == int((gt > 0).sum())
    pix = cam.intrinsic @ cloud.xyz.T  # the GT cloud, seen from the left camera, lands on its own depth map
    u, v = np.rint(pix[0] / pix[2]).astype(int), np.rint(pix[1] / pix[2]).astype(int)
    assert np.allclose(gt[v, u], pix[2], rtol=1e-5)


def test_fitting_size_rounds_each_side_to_the_nearest_multiple_of_32(native_root: Path) -> None:
    assert [nearest_multiple(n) for n in (741, 500, 16, 48, 47, 96)] == [736, 512, 32, 64, 32, 96]
    assert fitting_size(native_root) == (736, 512)


def test_dataset_union_spans_roots_and_refuses_a_scene_twice(synth_root: Path, small_root: Path) -> None:
    union = open_datasets([synth_root, small_root], "train", num_views=2, size=(64, 64))
    single = open_datasets([synth_root], "train", num_views=2, size=(64, 64))
    assert union.scenes == [*single.scenes, SCENE]
    assert len(union) == len(single) + 2
    assert union[len(union) - 1]["scene"] == SCENE and union[0]["scene"] == single.scenes[0]
    assert single.fingerprint() == MVSDataset(synth_root, list_name="train", load_depth=False).fingerprint()
    assert union.fingerprint() != single.fingerprint()
    with pytest.raises(DataError, match="rename one"):
        open_datasets([synth_root, synth_root], "train")


def _ok(result) -> None:
    assert result.exit_code == 0, result.stdout + result.stderr


def test_fit_ae_and_fit_spn_train_on_two_roots(synth_root: Path, small_root: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    before = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "hub"))  # nothing pretrained: the seeded random encoder
    try:
        roots = ["--data", str(synth_root), "--data", str(small_root)]
        common = ["--device", "cpu", "--no-progress"]
        ae_args = ["--levels", "2,1", "--steps-per-level", "2", "--crop", "32", "--batch", "2", "--held-out", "2"]
        one = runner.invoke(app, ["fit-ae", "--data", str(synth_root), "--out", str(tmp_path / "one.pt"),
                                  *ae_args, "--encoder", "random", *common])  # fmt: skip
        _ok(one)
        _ok(
            runner.invoke(
                app, ["fit-ae", *roots, "--out", str(tmp_path / "AE.pt"), *ae_args, "--encoder", "random", *common]
            )
        )
        trained = {p: load_autoencoder(tmp_path / p, torch.device("cpu")).metrics["train_images"] for p in ("one.pt", "AE.pt")}  # fmt: skip
        assert trained["AE.pt"] == trained["one.pt"] + 2  # the photos' two views join the synthetic images
        twin = tmp_path / "twin"  # another root with the same scene names (a second domain generated alike)
        shutil.copytree(synth_root, twin)
        both = ["--data", str(synth_root), "--data", str(twin), "--out", str(tmp_path / "twins.pt")]
        _ok(runner.invoke(app, ["fit-ae", *both, *ae_args, "--encoder", "random", *common]))
        twins = load_autoencoder(tmp_path / "twins.pt", torch.device("cpu")).metrics["train_images"]
        assert twins == 2 * (trained["one.pt"] + 2) - 2  # every image of both roots, two held out
        sparse = tmp_path / "sparse"
        for root in (synth_root, small_root):
            _ok(runner.invoke(app, ["sparse", "--data", str(root), "--out", str(sparse)]))
        spn_args = ["--steps", "2", "--crop", "32", "--views", "2", "--held-out", "1", "--size", "64x64"]
        spn = runner.invoke(app, ["fit-spn", *roots, "--ae", str(tmp_path / "AE.pt"), "--sparse", str(sparse),
                                  "--out", str(tmp_path / "SPN.pt"), *spn_args, *common])  # fmt: skip
        _ok(spn)
        (sparse / f"{SCENE}.npz").unlink(missing_ok=True)
        missing = runner.invoke(app, ["fit-spn", *roots, "--ae", str(tmp_path / "AE.pt"), "--sparse", str(sparse),
                                      "--out", str(tmp_path / "SPN2.pt"), *spn_args, *common])  # fmt: skip
        assert missing.exit_code != 0 and SCENE in missing.stdout + missing.stderr
    finally:
        torch.hub.set_dir(before)
