"""Evaluation metrics against independent computations: brute-force distances, hand examples, the DTU mask
and plane semantics (MATLAB's 1-based rounding), Open3D-style voxel downsampling, depth-map metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from common.data.io import write_pfm, write_ply
from common.errors import DataError
from trainer.fusion import prediction_paths
from trainer.metrics import (
    GroundTruth,
    ObservationMask,
    depth_counts,
    evaluate_depth_scene,
    evaluate_dtu,
    evaluate_tnt,
    format_table,
    load_dtu_ground_truth,
    load_synthetic_ground_truth,
    merge_depth_results,
    read_dtu_obs_mask,
    read_obs_mask_npz,
    read_points,
    reduce_points,
    thin_points,
    voxel_downsample,
)

# ------------------------------------------------------------------------------------- point clouds


def _full_mask(lo: float, hi: float, voxel: float, plane=(0.0, 0.0, 1.0, 1e9)) -> ObservationMask:
    n = int(math.ceil((hi - lo) / voxel))
    return ObservationMask(np.full(3, lo), voxel, np.ones((n, n, n), dtype=bool), np.array(plane))


def test_dtu_hand_example():
    gt = GroundTruth(np.array([[0.0, 0, 0], [10, 0, 0]]), _full_mask(-60, 60, 1.0))
    pred = np.array([[0.0, 0, 1], [10, 0, 3], [50, 0, 0]])  # distances 1, 3 and 40 (> the 20 mm cap)
    r = evaluate_dtu(pred, gt, "hand")
    assert r["accuracy"] == pytest.approx(2.0) and r["n_accuracy"] == 2  # the outlier is ignored
    assert r["completeness"] == pytest.approx(2.0) and r["n_completeness"] == 2  # 1 and 3
    assert r["overall"] == pytest.approx(2.0)
    assert r["n_thinned"] == 3 and r["n_in_mask"] == 3
    assert evaluate_dtu(pred, gt, "hand", thinning="grid")["accuracy"] == pytest.approx(2.0)


def test_outlier_cap_is_strict_and_all_outliers_give_none():
    gt = GroundTruth(np.array([[0.0, 0, 0]]), _full_mask(-60, 60, 1.0))
    r = evaluate_dtu(np.array([[0.0, 0, 20.0], [0, 0, 5]]), gt, outlier_cap=20.0)
    assert r["accuracy"] == pytest.approx(5.0) and r["n_accuracy"] == 1  # exactly 20 is an outlier
    far = evaluate_dtu(np.array([[0.0, 0, 25.0]]), gt)
    assert far["accuracy"] is None and far["completeness"] is None and far["overall"] is None
    json.dumps(far, allow_nan=False)


def test_dtu_against_brute_force_with_mask_and_plane():
    rng = np.random.default_rng(3)
    gt_xyz = rng.uniform(0, 40, (300, 3))
    pred = gt_xyz[:200] + rng.normal(0, 12, (200, 3))  # distances from ~0 to beyond the cap
    mask = rng.random((8, 8, 8)) < 0.6
    obs = ObservationMask(np.array([-2.0, -2.0, -2.0]), 5.5, mask, np.array([0.2, -0.1, 1.0, -15.0]))
    r = evaluate_dtu(pred, GroundTruth(gt_xyz, obs), spacing=1e-6, outlier_cap=10.0)  # no thinning at 1e-6

    def voxel_observed(p):
        idx = [math.floor((p[a] - obs.origin[a]) / obs.voxel_size) for a in range(3)]
        return all(0 <= i < 8 for i in idx) and bool(mask[tuple(idx)])

    dist = np.linalg.norm(pred[:, None] - gt_xyz[None], axis=2)  # all pairs, (200, 300)
    in_mask = np.array([voxel_observed(p) for p in pred])
    acc = dist.min(axis=1)[in_mask]
    above = gt_xyz @ obs.plane[:3] + obs.plane[3] > 0
    comp = dist.min(axis=0)[above]
    assert 0 < in_mask.sum() < 200 and 0 < above.sum() < 300 and (acc >= 10).any() and (comp >= 10).any()
    assert r["accuracy"] == pytest.approx(acc[acc < 10].mean(), rel=1e-12)
    assert r["completeness"] == pytest.approx(comp[comp < 10].mean(), rel=1e-12)
    assert r["n_in_mask"] == in_mask.sum() and r["n_gt_above_plane"] == above.sum()


def test_thinning_against_a_loop():
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-1, 1, (2000, 3))
    kept, seen = [], set()
    for p in xyz:
        cell = tuple(math.floor(c / 0.3) for c in p)
        if cell not in seen:
            seen.add(cell)
            kept.append(p)
    np.testing.assert_array_equal(thin_points(xyz, 0.3), np.array(kept))


def test_random_greedy_reduction_matches_the_official_loop():
    rng = np.random.default_rng(9)
    xyz = rng.uniform(0, 2, (2000, 3))  # dense: most points have neighbours closer than 0.2
    dist = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    alive = np.ones(len(xyz), dtype=bool)
    for i in np.random.default_rng(5).permutation(len(xyz)):  # reducePts_haa, point by point
        if alive[i]:
            alive[dist[i] <= 0.2] = False
            alive[i] = True
    reduced = reduce_points(xyz, 0.2, seed=5)
    np.testing.assert_array_equal(reduced, xyz[alive])
    assert 100 < len(reduced) < 1500
    assert not np.array_equal(reduce_points(xyz, 0.2, seed=6), reduced)  # the order matters, the seed fixes it


def test_voxel_downsample_against_a_loop():
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-3, 2, (1500, 3))
    origin = xyz.min(axis=0) - 0.25
    groups: dict[tuple, list] = {}
    for p in xyz:
        groups.setdefault(tuple(np.floor((p - origin) / 0.5).astype(int)), []).append(p)
    expected = np.array([np.mean(g, axis=0) for g in groups.values()])  # dicts keep first-appearance order
    np.testing.assert_allclose(voxel_downsample(xyz, 0.5), expected, rtol=0, atol=1e-12)


def test_precision_recall_fscore_by_hand():
    gt = np.array([[0.0, 0, 0], [5, 0, 0], [10, 0, 0], [15, 0, 0], [20, 0, 0]])
    pred = np.array([[0.3, 0, 0], [0, 0.4, 0], [5, 0.9, 0], [30, 0, 0]])  # 3 of 4 within tau = 1 of the GT
    r = evaluate_tnt(pred, gt, tau=1.0, scene="hand")
    assert r["n_points_down"] == 4 and r["n_gt_down"] == 5  # every point in its own 0.5 voxel
    assert r["precision"] == pytest.approx(75.0)
    assert r["recall"] == pytest.approx(40.0)  # GT at 0 and 5 are covered
    assert r["fscore"] == pytest.approx(2 * 75 * 40 / 115)


def test_tnt_against_brute_force():
    rng = np.random.default_rng(6)
    gt = rng.uniform(0, 10, (400, 3))
    pred = gt[:300] + rng.normal(0, 0.4, (300, 3))
    tau = 0.05  # voxels of 0.025: nothing merges at this density
    r = evaluate_tnt(pred, gt, tau)
    dist = np.linalg.norm(pred[:, None] - gt[None], axis=2)
    assert r["precision"] == pytest.approx(100 * np.mean(dist.min(axis=1) < tau))
    assert r["recall"] == pytest.approx(100 * np.mean(dist.min(axis=0) < tau))


def _matlab_voxel(p: np.ndarray, bb0: np.ndarray, res: float) -> tuple[int, ...]:
    """The official code's 1-based voxel: round((p - BB(1,:)) / Res + 1), MATLAB rounding half away from 0."""
    q = (p - bb0) / res + 1
    return tuple(int(math.copysign(math.floor(abs(v) + 0.5), v)) for v in q)


def test_dtu_mat_files_follow_the_matlab_indexing(tmp_path):
    bb = np.array([[-10.0, -20.0, 5.0], [10.0, 20.0, 25.0]])
    res = 4.0
    rng = np.random.default_rng(8)
    obs = rng.random((6, 11, 6)) < 0.5
    scipy.io.savemat(tmp_path / "ObsMask1_10.mat", {"BB": bb, "Res": np.array([[res]]), "ObsMask": obs})
    scipy.io.savemat(tmp_path / "Plane1.mat", {"P": np.array([[0.0], [0.0], [1.0], [-15.0]])})
    mask = read_dtu_obs_mask(tmp_path / "ObsMask1_10.mat", tmp_path / "Plane1.mat")
    points = np.concatenate([rng.uniform(bb[0] - 6, bb[1] + 6, (3000, 3)), bb[0] + res * np.array([[1.49, 2.51, 0.5]])])
    expected = []
    for p in points:
        i = _matlab_voxel(p, bb[0], res)
        inside = all(1 <= i[a] <= obs.shape[a] for a in range(3))
        expected.append(inside and bool(obs[i[0] - 1, i[1] - 1, i[2] - 1]))
    np.testing.assert_array_equal(mask.contains(points), expected)
    np.testing.assert_array_equal(
        mask.above_plane(np.array([[0, 0, 15.5], [0, 0, 15.0], [0, 0, 3]])), [True, False, False]
    )


def test_dtu_and_synthetic_ground_truth_loading(tmp_path):
    root = tmp_path / "MVS Data"
    with pytest.raises(DataError, match="stl001_total.ply.*missing: scan 1 is not in the DTU ground truth"):
        load_dtu_ground_truth(root, 1)
    write_ply(root / "Points" / "stl" / "stl001_total.ply", np.array([[0.0, 0, 0], [1, 1, 1]]))
    (root / "ObsMask").mkdir()
    scipy.io.savemat(
        root / "ObsMask" / "ObsMask1_10.mat",
        {"BB": np.array([[-1.0, -1, -1], [2, 2, 2]]), "Res": np.array([[1.0]]), "ObsMask": np.ones((4, 4, 4), bool)},
    )
    with pytest.raises(DataError, match="Plane1.mat"):
        load_dtu_ground_truth(root, 1)
    scipy.io.savemat(root / "ObsMask" / "Plane1.mat", {"P": np.array([[0.0], [0], [1], [1]])})
    gt = load_dtu_ground_truth(root, 1)
    assert gt.points.shape == (2, 3) and gt.obs is not None and gt.obs.voxel_size == 1.0

    gt_dir = tmp_path / "scene000" / "gt"
    write_ply(gt_dir / "points.ply", np.array([[0.0, 0, 0]]), np.zeros((1, 3), np.uint8))
    with pytest.raises(DataError, match="obs_mask.npz"):
        load_synthetic_ground_truth(gt_dir)
    np.savez(gt_dir / "obs_mask.npz", origin=np.zeros(3), voxel_size=np.float64(2.0), mask=np.ones((2, 2, 2), bool))
    with pytest.raises(DataError, match="has no 'plane' entry"):
        read_obs_mask_npz(gt_dir / "obs_mask.npz")
    np.savez(
        gt_dir / "obs_mask.npz",
        origin=np.zeros(3),
        voxel_size=np.float64(2.0),
        mask=np.ones((2, 2, 2), bool),
        plane=np.zeros(4),
    )
    assert load_synthetic_ground_truth(gt_dir).obs.mask.shape == (2, 2, 2)


def test_empty_cloud_and_cloud_outside_the_mask(tmp_path):
    empty = tmp_path / "scan1.ply"
    write_ply(empty, np.zeros((0, 3)))
    with pytest.raises(DataError, match="scan1.ply.*no points"):
        read_points(empty)
    gt = GroundTruth(np.array([[0.0, 0, 0]]), _full_mask(-1, 1, 1.0))
    with pytest.raises(DataError, match="inside the observation mask"):
        evaluate_dtu(np.array([[500.0, 0, 0]]), gt, "scan1")


# ---------------------------------------------------------------------------------------- depth maps


def _gt_and_pred():
    gt = np.array([[500.0, 500, 0], [500, 500, 500]], dtype=np.float32)  # (0, 2): no GT
    pred = gt + np.array([[1.0, -3, 99], [5, -10, 100]], dtype=np.float32)
    mask = np.array([[1, 1, 1], [1, 1, 0]], dtype=bool)  # (1, 2): masked out
    return pred, gt, mask


def test_depth_counts_by_hand():
    pred, gt, mask = _gt_and_pred()
    c = depth_counts(pred, gt, mask, [2.0, 4.0, 8.0]).as_dict()
    assert c["n_valid"] == 4 and c["mae"] == pytest.approx(19 / 4)  # errors 1, 3, 5, 10
    assert c["within"] == pytest.approx([0.25, 0.5, 0.75])


def test_an_error_exactly_at_a_threshold_is_within_it():
    """An error counts as within a threshold when |error| <= threshold: errors 2, 4 and 8 (exact in float) sit
    on the thresholds 2, 4 and 8."""
    gt = np.array([[100.0, 200.0], [300.0, 400.0]])
    pred = gt + np.array([[2.0, -4.0], [8.0, 8.5]])
    c = depth_counts(pred, gt, None, [2.0, 4.0, 8.0]).as_dict()
    assert c["within_counts"] == [1, 2, 3] and c["mae"] == pytest.approx(22.5 / 4)


def test_unit_mismatch_is_detected(tmp_path):
    pred, gt, mask = _gt_and_pred()
    path = tmp_path / "depth_est" / "00000000.pfm"
    with pytest.raises(
        DataError, match=r"00000000\.pfm.*median ratio predicted/GT depth is 0\.000998 over 4 valid pixels.*units"
    ):
        depth_counts(pred / 1000, gt, mask, [2.0], path)
    depth_counts(pred * 3, gt, mask, [2.0], path)  # a bad prediction, not a unit mismatch


def two_scene_results(root: Path) -> tuple[dict, dict]:
    """Scene "s" (view 0: 4 valid pixels; view 1: 5 pixels, error 2.5 each, GT at twice the size, resized
    by nearest neighbour; interval 2.5) and scene "t" (one view, error 2.5, interval 5) evaluated from files."""
    pred, gt, mask = _gt_and_pred()
    write_pfm(prediction_paths(root, "s", 0).depth, pred)
    write_pfm(prediction_paths(root, "s", 1).depth, gt + 2.5)
    big_gt = np.repeat(np.repeat(gt, 2, axis=0), 2, axis=1)

    def ground_truth(view):
        return (gt, mask) if view == 0 else (big_gt, None)

    s = evaluate_depth_scene(root, "s", [0, 1], ground_truth, depth_interval=2.5)
    write_pfm(prediction_paths(root, "t", 0).depth, gt + 2.5)
    t = evaluate_depth_scene(root, "t", [0], lambda v: (gt, None), depth_interval=5.0)
    return s, t


def test_depth_scene_pools_its_views_with_the_gt_resized(tmp_path):
    r, _ = two_scene_results(tmp_path)
    assert r["thresholds"] == pytest.approx([2.0, 4.0, 8.0]) and r["threshold_intervals"] == [0.8, 1.6, 3.2]
    assert [v["n_valid"] for v in r["views"]] == [4, 5]
    assert r["views"][1]["within"] == pytest.approx([0.0, 1.0, 1.0])
    assert r["n_valid"] == 9 and r["mae"] == pytest.approx((19 + 12.5) / 9)
    assert r["within"] == pytest.approx([1 / 9, 7 / 9, 8 / 9])


def test_merged_depth_results_pool_scenes_of_different_intervals(tmp_path):
    overall = merge_depth_results(list(two_scene_results(tmp_path)))
    assert overall["n_valid"] == 14 and overall["thresholds"] is None and overall["depth_interval"] is None
    assert overall["within"][0] == pytest.approx((1 + 5) / 14)  # 2.5 <= 0.8 * 5 in scene t


def test_depth_results_print_as_a_table_and_save_as_strict_json(tmp_path):
    r, other = two_scene_results(tmp_path)
    text = format_table([r, other])
    assert "overall (pooled)" in text and "<= 0.8 int." in text
    json.dumps([r, other, merge_depth_results([r, other])], allow_nan=False)


def test_format_table_for_clouds():
    gt = GroundTruth(np.array([[0.0, 0, 0], [10, 0, 0]]), _full_mask(-60, 60, 1.0))
    dtu = [
        evaluate_dtu(np.array([[0.0, 0, 1], [10, 0, 3]]), gt, "scan1"),
        evaluate_dtu(np.array([[0.0, 0, 4], [10, 0, 4]]), gt, "scan4"),
    ]
    tnt = evaluate_tnt(np.array([[0.0, 0, 0]]), np.array([[0.0, 0, 0.5]]), 1.0, "Barn")
    text = format_table([*dtu, tnt])
    lines = text.splitlines()
    assert lines[0] == "| scene | acc. | comp. | overall |"
    assert "| scan1 | 2.0000 | 2.0000 | 2.0000 |" in lines
    assert "| mean | 3.0000 | 3.0000 | 3.0000 |" in lines  # scan4: 4, 4, 4
    assert "| Barn | 1 | 100.00 | 100.00 | 100.00 |" in lines
    with pytest.raises(ValueError, match="unknown result protocol"):
        format_table([{"protocol": "x"}])
