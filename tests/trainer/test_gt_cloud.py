"""`trainer gt-cloud` on the synthetic data: the GT-depth cloud lies on the shipped GT surface cloud, its
points are back-projections of GT pixels (checked by hand from the cam.txt and PFM files), its filter keeps
exactly the pixels `trainer fuse` keeps on the same depth maps with confidence 1, reruns skip and --force
rewrites, bad input is refused naming the file before anything is written, and the DTU-train and BlendedMVS
layouts fuse too (the DTU one to the generic scenes' very cloud)."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.io import read_mask, read_pair, read_ply
from common.sources.synth.config import config_for
from common.sources.synth.generate import generate
from tests.base import cam_by_hand, pfm_by_hand
from trainer.cli import app
from trainer.fusion import FusionConfig, ViewFusion, fuse_scene
from trainer.gt_cloud import GtCloudSettings, build_gt_clouds, fuse_gt_scene, gt_cloud_path
from trainer.predict import write_view_outputs

SCENES = ("scene000", "scene002")
CONFIG = FusionConfig(min_consistent_views=2)  # 4 sources per view in the synthetic scenes: 5 cannot be met
ALL = GtCloudSettings(list_name=None, scenes=SCENES)


def _gt_cloud(data: Path, out: Path, *extra: str):
    args = ["gt-cloud", "--data", str(data), "--out", str(out), "--list", "all", "--min-views", "2", "--device", "cpu"]
    return CliRunner().invoke(app, [*args, "--scenes", ",".join(SCENES), *extra])


@pytest.fixture(scope="module")
def clouds(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """gt-cloud's output for SCENES, by the command line."""
    out = tmp_path_factory.mktemp("gt_clouds")
    result = _gt_cloud(synth_root, out)
    assert result.exit_code == 0, result.output
    return out


def _interval(root: Path, scene: str) -> float:
    return cam_by_hand(root / scene / "cams" / "00000000_cam.txt")[2][1]  # DEPTH_INTERVAL, mm


def test_the_gt_depth_cloud_lies_on_the_shipped_gt_surface(clouds, synth_root):
    """Against an independent computation: the shipped gt/points.ply are exact surface hits of the renderer
    (2x the image resolution), thinned to one point per 2.8 mm cube at these 64x64 sizes."""
    for scene in SCENES:
        fused = read_ply(gt_cloud_path(clouds, scene)).xyz.astype(np.float64)
        shipped = read_ply(synth_root / scene / "gt" / "points.ply").xyz.astype(np.float64)
        distance = cKDTree(shipped).query(fused)[0]
        interval = _interval(synth_root, scene)  # 2.43 mm
        # measured scene000: median 1.26 mm (0.52 interval), 95th percentile 2.36 mm (0.97): the GT cloud's own
        # 2.8 mm spacing bounds them (a surface point is within a cube diagonal of a sample)
        assert np.median(distance) < 0.6 * interval and np.percentile(distance, 95) < 1.15 * interval
        assert len(fused) > 0.5 * sum(  # most valid GT pixels are kept (measured 18127 of 20480 pixels)
            (read_mask(synth_root / scene / "masks" / f"{v:08d}.png", 127)).sum() for v in range(5)
        )


def test_points_are_back_projections_of_gt_pixels(synth_root):
    """Three kept pixels per view, by hand: the fused point projects onto its pixel, at the PFM's depth within
    the relative threshold (the point's depth is the mean of the GT depth and the consistent sources')."""
    dataset = MVSDataset(synth_root, list_name=None, num_views=2)
    results: list[ViewFusion] = []
    cloud = fuse_gt_scene(dataset, "scene000", CONFIG, on_view=results.append)
    assert len(cloud) == sum(int(r.mask.sum()) for r in results)
    start = 0
    for r in results:
        depth, _ = pfm_by_hand(synth_root / "scene000" / "depths" / f"{r.view:08d}.pfm")
        ext, k, _ = cam_by_hand(synth_root / "scene000" / "cams" / f"{r.view:08d}_cam.txt")
        rows, cols = np.nonzero(r.mask)  # row-major, the order of the view's points
        for i in (0, len(rows) // 2, len(rows) - 1):
            cam = ext[:3, :3] @ cloud.xyz[start + i] + ext[:3, 3]
            u, v, w = k @ cam
            assert abs(u / w - cols[i]) < 1e-3 and abs(v / w - rows[i]) < 1e-3
            d = depth[rows[i], cols[i]]
            assert abs(cam[2] - d) < CONFIG.relative_depth_threshold * d
        start += len(rows)


@pytest.mark.parametrize("config", [CONFIG, FusionConfig(method="dynamic")], ids=["normal_min2", "dynamic_defaults"])
def test_the_filter_keeps_exactly_what_fuse_keeps_with_confidence_1(synth_root, tmp_path, config):
    """The same GT maps written as a prediction (confidence 1), fused by trainer fuse's filter (fuse_scene,
    which test_fusion checks pixel by pixel against a plain reference): the same pixels, the same points."""
    dataset = MVSDataset(synth_root, list_name=None, num_views=2, lights=0)
    images = {}
    for index, (scene, ref, _, _) in enumerate(dataset.keys):
        if scene == "scene000":
            sample = dataset[index]
            depth = sample["depth"]["stage3"].numpy()
            images[ref] = sample["imgs"][0].permute(1, 2, 0).numpy()
            camera = dataset.camera(scene, ref)
            write_view_outputs(tmp_path, scene, ref, depth, np.ones_like(depth), camera, images[ref], (400, 1000))
    fused: list[ViewFusion] = []
    pair = read_pair(synth_root / "scene000" / "pair.txt")
    reference = fuse_scene(tmp_path, "scene000", pair, images.__getitem__, config, on_view=fused.append)
    gt: list[ViewFusion] = []
    cloud = fuse_gt_scene(dataset, "scene000", config, on_view=gt.append)
    assert [r.view for r in gt] == [r.view for r in fused] == [e.ref for e in pair]
    for ours, theirs in zip(gt, fused, strict=True):
        depth, _ = pfm_by_hand(synth_root / "scene000" / "depths" / f"{ours.view:08d}.pfm")
        valid = read_mask(synth_root / "scene000" / "masks" / f"{ours.view:08d}.png", 127) & (depth > 0)
        np.testing.assert_array_equal(ours.photo_mask, valid)  # the GT validity mask in place of confidence
        np.testing.assert_array_equal(ours.photo_mask, theirs.photo_mask)
        np.testing.assert_array_equal(ours.mask, theirs.mask)
    assert 0 < len(cloud) < sum(r.photo_mask.sum() for r in gt), "the filter should reject some valid pixels"
    np.testing.assert_array_equal(cloud.xyz, reference.xyz)


def test_rerun_skips_and_force_rewrites(clouds, synth_root):
    before = {p: p.stat().st_mtime_ns for p in clouds.iterdir()}
    again = _gt_cloud(synth_root, clouds)
    assert again.exit_code == 0 and again.stdout.count("exists, skipped") == len(SCENES)
    assert {p: p.stat().st_mtime_ns for p in clouds.iterdir()} == before
    shipped = synth_root / "scene000" / "gt" / "points.ply"
    assert f"the dataset ships {shipped}" in again.stdout
    shipped_before = shipped.stat().st_mtime_ns
    data = read_ply(gt_cloud_path(clouds, "scene000")).xyz
    forced = _gt_cloud(synth_root, clouds, "--force")
    assert forced.exit_code == 0 and forced.stdout.count(" points") == len(SCENES)
    assert all(p.stat().st_mtime_ns != before[p] for p in clouds.iterdir())
    np.testing.assert_array_equal(read_ply(gt_cloud_path(clouds, "scene000")).xyz, data)
    assert shipped.stat().st_mtime_ns == shipped_before and sorted(clouds.iterdir()) == sorted(before)


def test_a_resumed_run_builds_only_the_missing_scene(synth_root, tmp_path):
    out = tmp_path / "clouds"
    first = build_gt_clouds(synth_root, out, CONFIG, ALL, progress=False)
    assert list(first) == list(SCENES) and min(first.values()) > 0
    gt_cloud_path(out, "scene002").unlink()
    resumed = build_gt_clouds(synth_root, out, CONFIG, ALL, progress=False)
    assert resumed == {"scene000": None, "scene002": first["scene002"]}


def test_bad_input_is_refused_naming_the_file_before_work(synth_root, tmp_path):
    data = tmp_path / "data"
    for scene in SCENES:
        shutil.copytree(synth_root / scene, data / scene, ignore=shutil.ignore_patterns("gt"))
    broken = data / "scene002" / "depths" / "00000003.pfm"
    broken.write_bytes(broken.read_bytes()[:-8])  # truncated
    result = _gt_cloud(data, tmp_path / "out")
    assert result.exit_code == 1 and str(broken) in result.stderr
    assert not (tmp_path / "out").exists()
    too_strict = _gt_cloud(synth_root, tmp_path / "out", "--min-views", "5")
    assert too_strict.exit_code == 1 and "--min-views" in too_strict.stderr and "at most 4" in too_strict.stderr
    assert not (tmp_path / "out").exists()
    no_depth = tmp_path / "nodepth"
    shutil.copytree(synth_root / "scene000", no_depth / "scene000", ignore=shutil.ignore_patterns("depths"))
    result = _gt_cloud(no_depth, tmp_path / "out", "--scenes", "scene000")
    assert result.exit_code == 1 and "no GT depth" in result.stderr and str(no_depth) in result.stderr


@pytest.mark.parametrize("layout", ["dtu", "blendedmvs"])
def test_other_layouts(synth_root, tmp_path, layout):
    """The generator's DTU-train layout (GT from Depths_raw, halved and cropped) holds the generic scenes'
    geometry: the same cloud. BlendedMVS's (one light, its own file names) fuses too."""
    config = config_for("test")
    root = tmp_path / layout
    generate(root, replace(config, layout=layout, lights=config.lights if layout == "dtu" else 1), progress=False)
    counts = build_gt_clouds(root, tmp_path / "out", CONFIG, GtCloudSettings(list_name=None), progress=False)
    assert len(counts) == 4 and min(counts.values()) > 0.5 * 5 * 64 * 64
    if layout == "dtu":
        generic = build_gt_clouds(synth_root, tmp_path / "generic", CONFIG, ALL, progress=False)
        ours, theirs = gt_cloud_path(tmp_path / "out", "scan1"), gt_cloud_path(tmp_path / "generic", "scene000")
        assert counts["scan1"] == generic["scene000"]
        np.testing.assert_allclose(read_ply(ours).xyz, read_ply(theirs).xyz, rtol=0, atol=1e-3)


def test_pixels_without_valid_gt_never_enter_the_cloud(synth_root, tmp_path):
    """The synthetic GT is valid everywhere, so a copy has the left half of view 0's mask blanked: those pixels
    are out of view 0's entry mask (the GT validity, read by hand from the mask PNG and the PFM), and no point
    of the cloud is back-projected from them (each point of view 0 lies at its pixel's GT depth)."""
    data = tmp_path / "data"
    shutil.copytree(synth_root / "scene000", data / "scene000")
    mask_path = data / "scene000" / "masks" / "00000000.png"
    mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
    mask[:, : mask.shape[1] // 2] = 0
    cv2.imwrite(str(mask_path), mask)
    dataset = MVSDataset(data, list_name=None, num_views=2, lights=0)
    views: list[ViewFusion] = []
    fuse_gt_scene(dataset, "scene000", CONFIG, on_view=views.append)
    first = next(v for v in views if v.view == 0)
    depth, _ = pfm_by_hand(data / "scene000" / "depths" / "00000000.pfm")
    valid = (cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127) & (depth > 0)
    assert not valid[:, : mask.shape[1] // 2].any() and valid.any()
    np.testing.assert_array_equal(first.photo_mask, valid)
    assert not (first.mask & ~valid).any()
