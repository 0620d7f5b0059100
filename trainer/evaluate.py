"""``trainer evaluate``: depth-map and point-cloud metrics of a prediction folder (:mod:`trainer.predict`'s
layout, clouds from ``trainer fuse``) against the dataset's ground truth, every input checked first.

Depth maps against the dataset's GT depth, which the dataset resizes to the prediction's size
by nearest neighbour; thresholds 0.8 / 1.6 / 3.2 depth intervals (2 / 4 / 8 mm on DTU, whose interval is
2.5 mm), a scene's interval being the median of its reference cams' DEPTH_INTERVAL. Clouds ``CLOUDS/{scene}.ply``
against the scene's GT cloud, the first of: the official DTU data (``dtu_gt``, scan number from the scene
name ``scan{N}``); the cloud the dataset ships, the synthetic data's ``SCENE/gt/`` (``{scene}_gt/`` in its
DTU layout); ``GT_CLOUDS/{scene}.ply`` (``gt_clouds``, written by ``trainer gt-cloud`` from the GT depth
maps, :mod:`trainer.gt_cloud`). The DTU protocol where an observation mask exists, the Tanks and Temples
protocol at ``tau``. Each cloud result names its GT (``"gt"``: the cloud file, or the ``dtu_gt`` folder).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from common.data.datasets import MVSDataset
from common.data.io import read_pfm_header, read_ply
from common.errors import DataError
from trainer.fusion import prediction_paths
from trainer.gt_cloud import gt_cloud_path
from trainer.metrics import (
    GroundTruth,
    evaluate_depth_scene,
    evaluate_dtu,
    evaluate_tnt,
    load_dtu_ground_truth,
    load_synthetic_ground_truth,
    merge_depth_results,
    read_points,
)
from trainer.predict import chosen_scenes, prediction_scenes
from trainer.settings import EvalSettings

DEPTH_NOTE = "GT depth resized to the prediction's size by nearest neighbour (as CasMVSNet's per-stage GT)"


def evaluate_predictions(
    pred: str | Path, data: str | Path, settings: EvalSettings = EvalSettings(), log: Callable[[str], None] = print
) -> dict:
    """Depth-map and point-cloud metrics of a prediction folder. Every input is checked before metrics are
    computed. Returns ``{"depth": {"note", "scenes", "overall"} or None, "clouds": {"scenes", "mean"},
    "settings": ...}``; ``log`` gets notes (skipped parts)."""
    pred = Path(pred)
    scenes = chosen_scenes(prediction_scenes(pred), settings.scenes, pred, "scene folders with depth_est/")
    depth_plan = _plan_depth(pred, Path(data), scenes, log)
    cloud_plan = _plan_clouds(pred, Path(data), scenes, settings, log)
    depth = None
    if depth_plan:
        depth_results = [evaluate_depth_scene(pred, *args) for args in depth_plan]
        depth = {"note": DEPTH_NOTE, "scenes": depth_results, "overall": merge_depth_results(depth_results)}
    cloud_results = [r for job in cloud_plan for r in job()]
    return {
        "depth": depth,
        "clouds": {"scenes": cloud_results, "mean": _cloud_means(cloud_results)},
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(settings).items()},
    }


def _depth_size(pred: Path, scene: str) -> tuple[int, int]:
    first = min((pred / scene / "depth_est").glob("*.pfm"), default=None)
    if first is None:
        raise DataError(pred / scene / "depth_est", "holds no depth map (.pfm)")
    height, width, _ = read_pfm_header(first)
    return width, height


def _plan_depth(pred: Path, data: Path, scenes: Sequence[str], log: Callable[[str], None]) -> list[tuple]:
    """Arguments of ``evaluate_depth_scene`` per scene (after the prediction's files are checked), with
    the dataset opened at the prediction's size; empty when the dataset has no GT depth."""
    by_size: dict[tuple[int, int], list[str]] = {}
    for scene in scenes:
        by_size.setdefault(_depth_size(pred, scene), []).append(scene)
    plan = []
    for size, group in by_size.items():
        dataset = MVSDataset(data, list_name=None, num_views=2, size=size, load_depth=True)
        if not dataset.has_depth:
            log(f"{data}: no GT depth maps in this dataset; depth-map metrics skipped")
            return []
        absent = [s for s in group if s not in dataset.scenes]
        if absent:
            raise DataError(data, f"scene(s) {absent} of the prediction are not in this dataset (no GT depth)")
        for scene in group:
            first = {}
            for i, key in enumerate(dataset.keys):
                if key[0] == scene:
                    first.setdefault(key[1], i)
            views = sorted(first)
            missing = [v for v in views if not prediction_paths(pred, scene, v).depth.is_file()]
            if missing:
                what = f"{len(missing)} of scene {scene}'s {len(views)} views have no depth map (views {missing[:10]})"
                raise DataError(prediction_paths(pred, scene, missing[0]).depth, f"missing: {what}")
            interval = float(np.median([dataset.camera(scene, v).depth_interval for v in views]))
            plan.append((scene, views, _ground_truth_reader(dataset, first), interval))
    return plan


def _ground_truth_reader(dataset: MVSDataset, index_of: dict[int, int]) -> Callable:
    def ground_truth(view: int) -> tuple[np.ndarray, np.ndarray]:
        sample = dataset[index_of[view]]
        return sample["depth"]["stage3"].numpy(), sample["mask"]["stage3"].numpy() > 0

    return ground_truth


def synthetic_gt_dir(data: Path, scene: str) -> Path | None:
    """The synthetic data's GT folder of ``scene``: ``SCENE/gt`` (generic) or ``SCENE_gt`` (DTU layout)."""
    for folder in (data / scene / "gt", data / f"{scene}_gt"):
        if (folder / "points.ply").is_file():
            return folder
    return None


def _ground_truth_cloud(data: Path, scene: str, settings: EvalSettings) -> tuple[Path, bool]:
    """The GT cloud file of ``scene`` by the module doc's precedence and whether it is the synthetic data's
    (with its ``obs_mask.npz`` beside it); DataError naming the file to make when there is none."""
    if settings.dtu_gt is not None:
        return settings.dtu_gt, False
    folder = synthetic_gt_dir(data, scene)
    if folder is not None:
        return folder / "points.ply", True
    build = "build it from the GT depth maps with `trainer gt-cloud --data DATA --out DIR`"
    if settings.gt_clouds is None:
        why = f"scene {scene!r} has no GT cloud: the dataset ships none (gt/points.ply); {build}, pass --gt-clouds DIR"
        raise DataError(data / scene / "gt" / "points.ply", f"missing: {why}")
    path = gt_cloud_path(settings.gt_clouds, scene)
    if not path.is_file():
        raise DataError(path, f"missing: the GT cloud of scene {scene!r} (the dataset ships none); {build}")
    return path, False


def _load_ground_truth(data: Path, scene: str, settings: EvalSettings) -> GroundTruth:
    """The scene's GT cloud (``_ground_truth_cloud``) and observation mask when there is one."""
    path, synthetic = _ground_truth_cloud(data, scene, settings)
    if settings.dtu_gt is not None:
        m = re.fullmatch(r"scan(\d+)", scene)
        if not m:
            raise DataError(path, f"scene {scene!r} is not named scan{{N}}: no DTU scan to compare it with")
        return load_dtu_ground_truth(path, int(m[1]))
    if synthetic and (path.parent / "obs_mask.npz").is_file():
        return load_synthetic_ground_truth(path.parent)
    return GroundTruth(read_points(path), None)


def _plan_clouds(
    pred: Path, data: Path, scenes: Sequence[str], settings: EvalSettings, log: Callable[[str], None]
) -> list[Callable[[], list[dict]]]:
    """One job per scene with a cloud. Every PLY (it has points) and GT is read once up front to check it,
    and again by its job, so that only one scene's clouds are in memory at a time."""
    clouds = settings.clouds or pred
    if settings.protocol == "tnt" and settings.tau is None:
        raise ValueError("the tnt protocol needs --tau")
    jobs = []
    for scene in scenes:
        ply = clouds / f"{scene}.ply"
        if not ply.is_file():
            if settings.clouds is not None:
                raise DataError(ply, f"missing: the fused cloud of scene {scene!r}")
            log(f"{ply}: no fused cloud (run trainer fuse); point-cloud metrics of {scene} skipped")
            continue
        if not len(read_ply(ply).xyz):  # read again by the job: one cloud in memory at a time
            log(f"{ply}: the fused cloud has no points (fusion kept no pixel); point-cloud metrics of {scene} skipped")
            continue
        gt = _load_ground_truth(data, scene, settings)
        built = None if settings.gt_clouds is None else gt_cloud_path(settings.gt_clouds, scene)
        if built is not None and built.is_file() and _ground_truth_cloud(data, scene, settings)[0] != built:
            log(f"{built}: not used; scene {scene} is measured against the GT the dataset ships (or --dtu-gt)")
        dtu = settings.protocol == "dtu" or (settings.protocol == "auto" and gt.obs is not None)
        tnt = settings.protocol == "tnt" or (settings.protocol == "auto" and settings.tau is not None)
        if dtu and gt.obs is None:
            raise DataError(data / scene, f"scene {scene!r}: the DTU protocol needs an observation mask (obs_mask.npz)")
        if not (dtu or tnt):
            raise ValueError(f"scene {scene!r}: its GT has no observation mask (DTU protocol); pass --tau for T&T")
        jobs.append(_cloud_job(ply, data, scene, dtu, tnt, settings))
    return jobs


def _cloud_job(
    ply: Path, data: Path, scene: str, dtu: bool, tnt: bool, settings: EvalSettings
) -> Callable[[], list[dict]]:
    def job() -> list[dict]:
        points, gt = read_points(ply), _load_ground_truth(data, scene, settings)
        results = []
        if dtu:
            results.append(evaluate_dtu(points, gt, scene, spacing=settings.spacing, outlier_cap=settings.cap))
        if tnt:
            results.append(evaluate_tnt(points, gt.points, settings.tau, scene))
        source = str(_ground_truth_cloud(data, scene, settings)[0])
        return [{**result, "gt": source} for result in results]

    return job


CLOUD_KEYS = {"dtu": ("accuracy", "completeness", "overall"), "tnt": ("precision", "recall", "fscore")}


def _cloud_means(results: Sequence[dict]) -> dict[str, dict]:
    """Per protocol, the mean over scenes of each metric (None when a scene's value is None)."""
    means = {}
    for protocol, keys in CLOUD_KEYS.items():
        rows = [r for r in results if r["protocol"] == protocol]
        if rows:
            means[protocol] = {
                k: None if any(r[k] is None for r in rows) else float(np.mean([r[k] for r in rows])) for k in keys
            }
    return means


def table_rows(report: dict) -> list[dict]:
    """The result dicts of an evaluation report in :func:`trainer.metrics.format_table` order."""
    depth = report["depth"]["scenes"] if report["depth"] else []
    return [*depth, *report["clouds"]["scenes"]]
