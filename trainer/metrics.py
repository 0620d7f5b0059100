"""Evaluation metrics: depth maps against GT depth, and fused point clouds against a GT cloud (the DTU
protocol, and the Tanks and Temples protocol used for BlendedMVS / GTA-SFM / T&T in the paper).

Every result is a JSON-serialisable dict with a ``"protocol"`` key (``"depth"``, ``"dtu"``, ``"tnt"``) and a
``"scene"`` key; undefined values are None. ``format_table`` renders a list of them as markdown.

Depth maps (``"depth"``): over valid pixels (GT finite and > 0, and the GT mask), the mean absolute error and
the share of pixels whose absolute error is <= a threshold. Thresholds are given in depth intervals: DTU's
interval is 2.5 mm (cam line ``425 2.5``), so the usual 2, 4 and 8 mm are 0.8, 1.6 and 3.2 intervals, and on
any other dataset the thresholds are 0.8, 1.6 and 3.2 times that scene's interval (the cam file's second
depth field, before any interval_scale). Both the multiples and the resulting values (scene units) are in
the JSON. Per scene and overall, pixels are pooled (pixel-weighted means). A median ratio prediction/GT
outside [0.2, 5] means the two are in different units: DataError.

DTU (``"dtu"``), mirroring the official MATLAB evaluation (``BaseEvalMain_web.m``, ``PointCompareMain.m``):
- the prediction is thinned to ``spacing`` (0.2 mm). ``thinning="random_greedy"`` (default) is the official
  ``reducePts_haa``: visit the points in a random order (seeded here) and keep a point unless a kept point
  lies within ``spacing``; computed exactly, in a few vectorised rounds over the pairs of points closer than
  ``spacing`` (time and memory grow with their count: docs/results/speed.md). ``thinning="grid"`` keeps
  the first point of every cubic cell of side ``spacing`` instead: faster, but not the same statistic (it
  keeps more points, and fewer of the isolated off-surface ones the greedy rule favours: on a noisy synthetic
  surface its accuracy came out about 9% lower), so only for quick looks.
- accuracy: the mean distance from the thinned predicted points inside the observation mask to the nearest
  GT point; completeness: the mean distance from the GT points above the ground plane to the nearest thinned
  predicted point; both over distances < ``outlier_cap`` (20 mm) only; overall = their mean.
- observation mask: DTU's ``ObsMask{N}_10.mat`` holds BB (2, 3), Res and ObsMask (X, Y, Z); the official code
  takes voxel ``round((p - BB(1,:)) / Res + 1)`` (1-based), i.e. BB(1,:) is the centre of voxel 0, so the
  grid corner is ``BB(1,:) - Res/2`` and voxel ``floor((p - corner) / Res)``. ``Plane{N}.mat`` holds P (4, 1);
  a GT point is above the plane when ``P' * [p; 1] > 0``. Our synthetic data's ``obs_mask.npz`` stores the
  corner directly (``origin``), ``voxel_size``, ``mask`` and ``plane``.
- The official code gives points outside its BB cell grid the distance 60 mm (so they drop out as outliers);
  here every distance is exact: a GT point outside BB would count (none are, in DTU).

Tanks and Temples (``"tnt"``): both clouds voxel-downsampled at tau/2 as Open3D's ``voxel_down_sample`` does
(the centroid of each voxel, voxels from the cloud's minimum bound minus half a voxel); precision = percentage
of predicted points within tau (distance < tau) of the GT, recall = percentage of GT points within tau of the
prediction, F = 2PR / (P + R). The official T&T script also aligns and crops the cloud first: not done here.

Nearest neighbours: scipy cKDTree, all cores (``workers=-1``), queries in the other tree's leaf order (cache
friendly) and with a small search radius first, then the full one for the misses (same exact result).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import scipy.io
from scipy.spatial import cKDTree

from common.data.io import read_pfm, read_ply
from common.errors import DataError
from trainer.fusion import prediction_paths

DEFAULT_THRESHOLD_INTERVALS = (0.8, 1.6, 3.2)
UNIT_RATIO_RANGE = (0.2, 5.0)  # median prediction/GT ratio outside this: different units
GroundTruthDepth = Callable[[int], tuple[np.ndarray, np.ndarray | None]]


# ------------------------------------------------------------------------------------------ depth maps


@dataclass(frozen=True)
class DepthCounts:
    """Sums over valid pixels that pool exactly across views and scenes."""

    n_valid: int
    abs_error_sum: float
    within: tuple[int, ...]  # pixel counts with |error| <= each threshold

    def __add__(self, other: DepthCounts) -> DepthCounts:
        within = tuple(a + b for a, b in zip(self.within, other.within, strict=True))
        return DepthCounts(self.n_valid + other.n_valid, self.abs_error_sum + other.abs_error_sum, within)

    def as_dict(self) -> dict:
        """n_valid, mae (scene units), within (shares in [0, 1], one per threshold) and the raw counts."""
        n = self.n_valid
        return {
            "n_valid": n,
            "mae": self.abs_error_sum / n if n else None,
            "within": [c / n if n else None for c in self.within],
            "abs_error_sum": self.abs_error_sum,
            "within_counts": list(self.within),
        }


def depth_counts(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray | None,
    thresholds: Sequence[float],
    path: str | Path | None = None,
) -> DepthCounts:
    """Counts for one view. pred, gt (H, W) in the same units; mask (H, W) bool or None; thresholds in those
    units. ``path`` (the prediction file) names errors: non-finite predictions on valid pixels, or a median
    ratio pred/GT (over valid pixels with a prediction > 0) outside ``UNIT_RATIO_RANGE``: a unit mismatch such
    as m against mm."""
    if pred.shape != gt.shape or (mask is not None and mask.shape != gt.shape):
        raise ValueError(f"prediction {pred.shape}, GT {gt.shape} and mask shapes differ")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid &= mask.astype(bool)
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    if not len(g):
        return DepthCounts(0, 0.0, tuple(0 for _ in thresholds))
    if not np.isfinite(p).all():
        raise DataError(path, f"non-finite predicted depth at {int((~np.isfinite(p)).sum())} pixels with valid GT")
    positive = p > 0  # a prediction of 0 (no depth) says nothing about units
    ratio = float(np.median(p[positive] / g[positive])) if positive.any() else 1.0
    if not UNIT_RATIO_RANGE[0] <= ratio <= UNIT_RATIO_RANGE[1]:
        raise DataError(
            path, f"the median ratio predicted/GT depth is {ratio:.3g} over {int(positive.sum())} valid pixels: "
            "prediction and ground truth look like different units (or the wrong depth maps)"
        )  # fmt: skip
    err = np.abs(p - g)
    return DepthCounts(len(g), float(err.sum()), tuple(int((err <= t).sum()) for t in thresholds))


def evaluate_depth_scene(
    depth_dir: str | Path,
    scene: str,
    views: Sequence[int],
    ground_truth: GroundTruthDepth,
    depth_interval: float,
    threshold_intervals: Sequence[float] = DEFAULT_THRESHOLD_INTERVALS,
) -> dict:
    """Depth metrics of one scene's predictions ``DEPTH_DIR/SCENE/depth_est/{view:08d}.pfm``.

    ground_truth(view) -> (depth (H, W), mask (H, W) bool or None); a GT of another size than the prediction
    is resized to it by nearest neighbour (cv2.INTER_NEAREST, like CasMVSNet's per-stage GT).
    depth_interval: the scene's depth interval (DTU 2.5 mm); thresholds = threshold_intervals * interval.
    Returns the scene dict with pooled figures and a "views" list of per-view dicts.
    """
    if depth_interval <= 0:
        raise ValueError(f"depth_interval must be positive, got {depth_interval}")
    thresholds = [k * depth_interval for k in threshold_intervals]
    total = DepthCounts(0, 0.0, tuple(0 for _ in thresholds))
    per_view = []
    for view in views:
        path = prediction_paths(depth_dir, scene, view).depth
        pred = read_pfm(path)
        gt, mask = ground_truth(view)
        if gt.shape != pred.shape:
            size = (pred.shape[1], pred.shape[0])
            gt = cv2.resize(gt.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
            if mask is not None:
                mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
        counts = depth_counts(pred, gt, mask, thresholds, path)
        total += counts
        per_view.append({"view": int(view), **counts.as_dict()})
    return {
        "protocol": "depth",
        "scene": scene,
        "depth_interval": float(depth_interval),
        "threshold_intervals": [float(k) for k in threshold_intervals],
        "thresholds": thresholds,
        **total.as_dict(),
        "views": per_view,
    }


def merge_depth_results(results: Sequence[dict], name: str = "overall") -> dict:
    """Pool scene results (pixel-weighted) into one; thresholds must agree in intervals. ``depth_interval``
    and ``thresholds`` are kept only when every scene has the same."""
    if not results:
        raise ValueError("no depth results to merge")
    intervals = results[0]["threshold_intervals"]
    if any(r["threshold_intervals"] != intervals for r in results):
        raise ValueError("depth results with different threshold intervals cannot be pooled")
    total = DepthCounts(0, 0.0, tuple(0 for _ in intervals))
    for r in results:
        total += DepthCounts(r["n_valid"], r["abs_error_sum"], tuple(r["within_counts"]))
    same = all(r["depth_interval"] == results[0]["depth_interval"] for r in results)
    return {
        "protocol": "depth",
        "scene": name,
        "depth_interval": results[0]["depth_interval"] if same else None,
        "threshold_intervals": intervals,
        "thresholds": results[0]["thresholds"] if same else None,
        **total.as_dict(),
    }


# ------------------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class ObservationMask:
    """Voxel grid of the observed volume and the ground plane (world units).

    origin (3,): corner of voxel (0, 0, 0); voxel (i, j, k) covers origin + [i, i+1) * voxel_size etc.
    mask (X, Y, Z) bool; plane (4,) (a, b, c, d): a point is above the ground when a*x + b*y + c*z + d > 0.
    """

    origin: np.ndarray
    voxel_size: float
    mask: np.ndarray
    plane: np.ndarray

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: the point's voxel lies in the grid and is observed."""
        idx = np.floor((np.asarray(xyz, dtype=np.float64) - self.origin) / self.voxel_size)
        inside = ((idx >= 0) & (idx < np.array(self.mask.shape))).all(axis=1)
        i, j, k = idx[inside].astype(np.int64).T
        out = np.zeros(len(idx), dtype=bool)
        out[inside] = self.mask[i, j, k]
        return out

    def above_plane(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: strictly above the ground plane."""
        return np.asarray(xyz, dtype=np.float64) @ self.plane[:3] + self.plane[3] > 0


def _checked_array(path: Path, data, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    if key not in data:
        raise DataError(path, f"has no {key!r} entry (found {sorted(k for k in data if not k.startswith('__'))})")
    arr = np.asarray(data[key])
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise DataError(path, f"{key!r} must have shape {want}, found {arr.shape}")
    return arr


def read_obs_mask_npz(path: str | Path) -> ObservationMask:
    """Our synthetic data's ``gt/obs_mask.npz`` (keys origin (3,), voxel_size (), mask (X, Y, Z), plane (4,))."""
    path = Path(path)
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as e:
        raise DataError(path, f"cannot read observation mask: {e}") from None
    origin = _checked_array(path, arrays, "origin", (3,)).astype(np.float64)
    voxel = float(_checked_array(path, arrays, "voxel_size", ()))
    mask = _checked_array(path, arrays, "mask", (None, None, None)).astype(bool)
    plane = _checked_array(path, arrays, "plane", (4,)).astype(np.float64)
    if not voxel > 0:
        raise DataError(path, f"voxel_size must be positive, found {voxel}")
    return ObservationMask(origin, voxel, mask, plane)


def _load_mat(path: Path) -> dict:
    try:
        return scipy.io.loadmat(path)
    except (OSError, ValueError, NotImplementedError) as e:
        raise DataError(path, f"cannot read MATLAB file: {e}") from None


def read_dtu_obs_mask(obs_mask_mat: str | Path, plane_mat: str | Path) -> ObservationMask:
    """DTU's ``ObsMask/ObsMask{N}_10.mat`` (BB (2, 3), Res (1, 1), ObsMask (X, Y, Z)) and
    ``ObsMask/Plane{N}.mat`` (P (4, 1)); the grid corner is BB(1,:) - Res/2 (see the module doc)."""
    obs_path, plane_path = Path(obs_mask_mat), Path(plane_mat)
    obs = _load_mat(obs_path)
    bb = _checked_array(obs_path, obs, "BB", (2, 3)).astype(np.float64)
    res = float(_checked_array(obs_path, obs, "Res", (1, 1))[0, 0])
    mask = _checked_array(obs_path, obs, "ObsMask", (None, None, None)).astype(bool)
    plane = _checked_array(plane_path, _load_mat(plane_path), "P", (4, 1)).astype(np.float64)[:, 0]
    if not res > 0:
        raise DataError(obs_path, f"Res must be positive, found {res}")
    return ObservationMask(bb[0] - res / 2, res, mask, plane)


@dataclass(frozen=True)
class GroundTruth:
    """A GT cloud (N, 3) and, for the DTU protocol, its observation mask and ground plane."""

    points: np.ndarray
    obs: ObservationMask | None


def read_points(path: str | Path) -> np.ndarray:
    """A PLY's points (N, 3) float64; DataError naming the file when it holds none."""
    xyz = read_ply(path).xyz
    if not len(xyz):
        raise DataError(path, "the point cloud has no points")
    return xyz.astype(np.float64)


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DataError(path, f"missing: {what}")
    return path


def load_dtu_ground_truth(dtu_root: str | Path, scan: int) -> GroundTruth:
    """Official DTU evaluation data under ``dtu_root`` (the "MVS Data" folder): ``Points/stl/stl{NNN}_total.ply``,
    ``ObsMask/ObsMask{N}_10.mat``, ``ObsMask/Plane{N}.mat``. DataError naming the first missing file."""
    root = Path(dtu_root)
    what = f"scan {scan} is not in the DTU ground truth at {root}"
    stl = _require(root / "Points" / "stl" / f"stl{scan:03d}_total.ply", what)
    obs = _require(root / "ObsMask" / f"ObsMask{scan}_10.mat", what)
    plane = _require(root / "ObsMask" / f"Plane{scan}.mat", what)
    return GroundTruth(read_points(stl), read_dtu_obs_mask(obs, plane))


def load_synthetic_ground_truth(gt_dir: str | Path) -> GroundTruth:
    """Our synthetic scenes' ``gt/points.ply`` and ``gt/obs_mask.npz`` (``gt_dir`` is that ``gt`` folder)."""
    gt_dir = Path(gt_dir)
    what = f"no ground truth for this scene in {gt_dir}"
    points = read_points(_require(gt_dir / "points.ply", what))
    return GroundTruth(points, read_obs_mask_npz(_require(gt_dir / "obs_mask.npz", what)))


# ---------------------------------------------------------------------------------- point clouds


def _cells(xyz: np.ndarray, size: float, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group points by cubic cell ``floor((p - origin) / size)``: (first index of each cell in input order,
    sorted; cell number of every point (N,), numbered by first appearance order)."""
    low = np.floor((xyz.min(axis=0) - origin) / size)
    extent = np.floor((xyz.max(axis=0) - origin) / size) - low + 1
    if float(np.prod(extent)) < 2**62:  # one int64 key per point, built axis by axis (no (N, 3) int copy)
        keys = np.zeros(len(xyz), dtype=np.int64)
        for a in range(3):
            keys *= int(extent[a])
            keys += (np.floor((xyz[:, a] - origin[a]) / size) - low[a]).astype(np.int64)
        _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    else:  # an extent too large for one int64 key: unique rows (slower)
        cell = np.floor((xyz - origin) / size).astype(np.int64)
        _, first, inverse = np.unique(cell, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # number cells by first appearance so the output keeps the input order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return first[order], rank[inverse.reshape(-1)]


def thin_points(xyz: np.ndarray, spacing: float) -> np.ndarray:
    """Keep the first point (input order) of every cubic cell of side ``spacing``, cells on multiples of
    ``spacing`` from the world origin; output in input order."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if not len(xyz):
        return xyz.reshape(0, 3)
    first, _ = _cells(xyz, spacing, np.zeros(3))
    return xyz[first]


def reduce_points(xyz: np.ndarray, spacing: float, seed: int = 0) -> np.ndarray:
    """The official DTU reduction (``reducePts_haa``), exactly: visiting the points in a random order (numpy
    Generator(seed) permutation), keep each point unless an already kept point lies within ``spacing``.
    Output in input order.

    Computed in rounds rather than point by point: a point is kept once every closer-than-spacing neighbour
    earlier in the order is removed, and removed once one of them is kept (a kept neighbour can only be an
    earlier one); a random order needs few rounds.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n < 2:
        return xyz.reshape(-1, 3)
    rank = np.empty(n, dtype=np.int64)
    rank[np.random.default_rng(seed).permutation(n)] = np.arange(n)
    tree = cKDTree(xyz, balanced_tree=False, compact_nodes=False)
    pairs = tree.query_pairs(spacing, output_type="ndarray").astype(np.int32 if n < 2**31 else np.int64)
    del tree
    earlier_first = rank[pairs[:, 0]] < rank[pairs[:, 1]]
    later = np.where(earlier_first, pairs[:, 1], pairs[:, 0])  # edge: point -> an earlier neighbour
    earlier = np.where(earlier_first, pairs[:, 0], pairs[:, 1])
    del pairs, earlier_first
    order = np.argsort(later, kind="stable")
    later, earlier = later[order], earlier[order]
    undecided, kept = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    isolated = np.ones(n, dtype=bool)
    isolated[later] = False
    kept[isolated], undecided[isolated] = True, False  # no earlier neighbour: kept
    while len(later):
        starts = np.flatnonzero(np.r_[True, later[1:] != later[:-1]])
        points = later[starts]
        any_kept = np.logical_or.reduceat(kept[earlier], starts)
        all_removed = np.logical_and.reduceat(~kept[earlier] & ~undecided[earlier], starts)
        kept[points[all_removed & ~any_kept]] = True
        undecided[points[any_kept | all_removed]] = False
        live = undecided[later]
        later, earlier = later[live], earlier[live]
    return xyz[kept]


def voxel_downsample(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """Open3D's ``voxel_down_sample``: the centroid of the points of every voxel, voxels of side ``voxel_size``
    from the cloud's minimum bound minus half a voxel (output ordered by first appearance)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if not len(xyz):
        return xyz.reshape(0, 3)
    first, label = _cells(xyz, voxel_size, xyz.min(axis=0) - voxel_size / 2)
    counts = np.bincount(label, minlength=len(first)).astype(np.float64)
    return (
        np.stack([np.bincount(label, weights=xyz[:, a], minlength=len(first)) for a in range(3)], 1) / counts[:, None]
    )


class _Cloud:
    """A cloud with its KD-tree; ``distances_from`` answers nearest-neighbour distances of another cloud."""

    def __init__(self, xyz: np.ndarray) -> None:
        self.xyz = xyz
        self.tree = cKDTree(xyz, balanced_tree=False, compact_nodes=False)

    def distances_from(self, other: _Cloud, select: np.ndarray | None, bound: float) -> np.ndarray:
        """Distances from ``other``'s points (all, or those where ``select``) to the nearest point here, in
        no particular order; inf beyond ``bound``. Queries go in ``other``'s tree order, first within
        bound/16, then within ``bound`` for the misses."""
        order = other.tree.indices if select is None else other.tree.indices[select[other.tree.indices]]
        query = other.xyz[order]
        dist, _ = self.tree.query(query, k=1, workers=-1, distance_upper_bound=bound / 16)
        miss = ~np.isfinite(dist)
        if miss.any():
            dist[miss], _ = self.tree.query(query[miss], k=1, workers=-1, distance_upper_bound=bound)
        return dist


def _capped_mean(dist: np.ndarray, cap: float) -> tuple[float | None, int]:
    used = dist[dist < cap]
    return (float(used.mean()) if len(used) else None), int(len(used))


def evaluate_dtu(
    pred_xyz: np.ndarray,
    gt: GroundTruth,
    scene: str = "",
    spacing: float = 0.2,
    outlier_cap: float = 20.0,
    thinning: Literal["random_greedy", "grid"] = "random_greedy",
    seed: int = 0,
) -> dict:
    """DTU accuracy / completeness / overall (world units, mm on DTU; lower is better). See the module doc.

    pred_xyz (N, 3); gt with an observation mask. DataError when no thinned predicted point lies inside the
    observation mask (a cloud in another frame or unit). Accuracy or completeness is None when no distance
    is under the cap.
    """
    if gt.obs is None:
        raise ValueError("the DTU protocol needs an observation mask and ground plane")
    if thinning not in ("random_greedy", "grid"):
        raise ValueError(f"thinning must be 'random_greedy' or 'grid', got {thinning!r}")
    thinned = reduce_points(pred_xyz, spacing, seed) if thinning == "random_greedy" else thin_points(pred_xyz, spacing)
    in_mask = gt.obs.contains(thinned)
    if not in_mask.any():
        raise DataError(
            None, f"scene {scene!r}: none of the {len(thinned)} predicted points lies inside the observation mask "
            "(is the cloud in the ground truth's coordinate frame and units?)"
        )  # fmt: skip
    above = gt.obs.above_plane(gt.points)
    pred_cloud, gt_cloud = _Cloud(thinned), _Cloud(gt.points)
    accuracy, n_acc = _capped_mean(gt_cloud.distances_from(pred_cloud, in_mask, outlier_cap), outlier_cap)
    completeness, n_comp = _capped_mean(pred_cloud.distances_from(gt_cloud, above, outlier_cap), outlier_cap)
    overall = None if accuracy is None or completeness is None else (accuracy + completeness) / 2
    return {
        "protocol": "dtu",
        "scene": scene,
        "accuracy": accuracy,
        "completeness": completeness,
        "overall": overall,
        "spacing": spacing,
        "outlier_cap": outlier_cap,
        "thinning": thinning,
        "seed": seed if thinning == "random_greedy" else None,
        "n_points": int(len(pred_xyz)),
        "n_thinned": int(len(thinned)),
        "n_in_mask": int(in_mask.sum()),
        "n_accuracy": n_acc,
        "n_gt": int(len(gt.points)),
        "n_gt_above_plane": int(above.sum()),
        "n_completeness": n_comp,
    }


def evaluate_tnt(pred_xyz: np.ndarray, gt_xyz: np.ndarray, tau: float, scene: str = "") -> dict:
    """Tanks and Temples precision / recall / F-score in percent at distance threshold ``tau`` (world units),
    both clouds voxel-downsampled at tau/2 first (see the module doc)."""
    if tau <= 0:
        raise ValueError(f"tau must be positive, got {tau}")
    pred_down, gt_down = voxel_downsample(pred_xyz, tau / 2), voxel_downsample(gt_xyz, tau / 2)
    if not len(pred_down) or not len(gt_down):
        raise ValueError("both clouds need points")
    pred_cloud, gt_cloud = _Cloud(pred_down), _Cloud(gt_down)
    precision = 100.0 * float(np.mean(gt_cloud.distances_from(pred_cloud, None, tau) < tau))
    recall = 100.0 * float(np.mean(pred_cloud.distances_from(gt_cloud, None, tau) < tau))
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "protocol": "tnt",
        "scene": scene,
        "tau": tau,
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
        "n_points": int(len(pred_xyz)),
        "n_gt": int(len(gt_xyz)),
        "n_points_down": int(len(pred_down)),
        "n_gt_down": int(len(gt_down)),
    }


# ----------------------------------------------------------------------------------------- tables


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _mean(values: Sequence[float | None]) -> float | None:
    return None if not values or any(v is None for v in values) else float(np.mean(values))


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _depth_table(results: Sequence[dict]) -> str:
    overall = merge_depth_results(results, "overall (pooled)")
    if overall["thresholds"] is not None:
        names = [
            f"<= {t:g} ({k:g} int.)" for t, k in zip(overall["thresholds"], overall["threshold_intervals"], strict=True)
        ]
    else:
        names = [f"<= {k:g} int." for k in overall["threshold_intervals"]]
    rows = [
        [
            r["scene"],
            str(r["n_valid"]),
            _fmt(r["mae"], 4),
            *(_fmt(None if w is None else 100 * w, 2) for w in r["within"]),
        ]
        for r in [*results, overall]
    ]
    return _table(["scene", "valid px", "MAE", *(f"{n} %" for n in names)], rows)


def _dtu_table(results: Sequence[dict]) -> str:
    keys = ("accuracy", "completeness", "overall")
    rows = [[r["scene"], *(_fmt(r[k], 4) for k in keys)] for r in results]
    rows.append(["mean", *(_fmt(_mean([r[k] for r in results]), 4) for k in keys)])
    return _table(["scene", "acc.", "comp.", "overall"], rows)


def _tnt_table(results: Sequence[dict]) -> str:
    keys = ("precision", "recall", "fscore")
    rows = [[r["scene"], f"{r['tau']:g}", *(_fmt(r[k], 2) for k in keys)] for r in results]
    rows.append(["mean", "", *(_fmt(_mean([r[k] for r in results]), 2) for k in keys)])
    return _table(["scene", "tau", "precision %", "recall %", "F-score %"], rows)


_TABLES = {"depth": _depth_table, "dtu": _dtu_table, "tnt": _tnt_table}


def format_table(results: Sequence[dict]) -> str:
    """Markdown tables of result dicts, one per protocol (in order of first appearance), each with a final
    summary row: pooled pixels for depth, the mean over scenes for DTU (as the official ComputeStat) and T&T."""
    protocols = list(dict.fromkeys(r["protocol"] for r in results))
    unknown = [p for p in protocols if p not in _TABLES]
    if unknown:
        raise ValueError(f"unknown result protocol(s) {unknown}; expected {sorted(_TABLES)}")
    return "\n\n".join(_TABLES[p]([r for r in results if r["protocol"] == p]) for p in protocols)
