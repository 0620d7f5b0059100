"""``trainer gt-cloud``: a GT point cloud per scene, fused from the dataset's GT depth maps, for the scenes
whose dataset ships no cloud (BlendedMVS, GTA-SfM); ``trainer evaluate --gt-clouds OUT`` reads them.

Output contract: ``OUT/{scene}.ply``, binary little-endian PLY (x, y, z float32 in the cams' world units;
red, green, blue uchar), the format ``trainer fuse`` writes, each written atomically (temp file + rename).
A scene whose PLY exists is skipped unless ``force``, so an interrupted run resumes where it stopped. Nothing
is written into the dataset, so a cloud it ships (the synthetic data's ``gt/points.ply``, DTU's official
Points) is never touched; ``trainer evaluate`` prefers a shipped cloud to ``OUT/{scene}.ply``.

The rule is ``trainer fuse``'s, run by :func:`trainer.fusion.fuse_views` with the same
:class:`~trainer.fusion.FusionConfig`:

- Views: every reference view of the scene's pair.txt that the dataset samples (each has a GT depth map;
  :class:`common.data.datasets.MVSDataset` checks them all when it opens, before any work). A reference's sources
  are its pair.txt sources that are such views too, best first, the first ``num_src`` of them: a view
  without GT cannot vouch for a point.
- Depth and cams: the dataset's GT (``sample["depth"]["stage3"]``: scene units, 0 where invalid, nearest
  resized) and camera (K at that size) at the dataset's input size: each scene's own image size, or
  ``size``. On DTU's 160x128 ``Depths`` (no ``Depths_raw``) pass ``size=(160, 128)``: at the images' size
  that GT would be a 4x nearest upsampling, and each copy of a GT pixel would become its own point.
- Photometric confidence does not exist for GT: the GT validity mask takes its place. Every pixel gets
  confidence 1, so fusion's step 1 keeps the pixels with a depth > 0, which are exactly the valid GT pixels
  (finite, > 0 and inside the dataset's mask file, :mod:`common.data.datasets`). The geometric-consistency filter
  then keeps a pixel when enough sources' GT agrees with it (``min_consistent_views`` within
  ``pixel_threshold`` px and ``relative_depth_threshold``): it drops surface seen by fewer views, and GT that
  other views contradict (occlusion edges, render errors of a mesh). The point is the mean of the reference
  depth and the consistent sources' reprojected depths, back-projected at the reference pixel.
- Colours: the reference image of the scene's lowest light at the depth map's size (for viewing only).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.data.datasets import MVSDataset
from common.data.io import PointCloud, read_image, write_ply
from common.errors import DataError
from trainer.fusion import DepthView, FusionConfig, ViewFusion, fuse_views
from trainer.predict import chosen_scenes
from trainer.settings import GtCloudSettings


def gt_cloud_path(folder: str | Path, scene: str) -> Path:
    """Where ``trainer gt-cloud --out FOLDER`` writes, and ``trainer evaluate --gt-clouds FOLDER`` reads,
    the GT cloud of ``scene``: ``FOLDER/{scene}.ply``."""
    return Path(folder) / f"{scene}.ply"


@dataclass(frozen=True)
class _ScenePlan:
    """One scene's fusion: reference -> sources with GT (pair.txt order), the dataset index of each view's
    sample (its lowest light) and that light."""

    pairs: dict[int, tuple[int, ...]]
    index_of: dict[int, int]
    light_of: dict[int, int]


def _plan_scene(dataset: MVSDataset, scene: str, config: FusionConfig) -> _ScenePlan:
    """The views to fuse; DataError (naming the scene's folder) when no pixel could pass the filter."""
    index_of: dict[int, int] = {}
    light_of: dict[int, int] = {}
    for i, key in enumerate(dataset.keys):
        if key.scene == scene and key.ref not in index_of:  # keys come by light, lowest first
            index_of[key.ref], light_of[key.ref] = i, key.light
    pairs = {
        ref: tuple(s for s in sources if s in index_of)[: config.num_src]
        for ref, sources in dataset.pairs(scene).items()
    }
    most = max(len(s) for s in pairs.values())
    where = dataset.root / scene
    if most == 0:
        raise DataError(where, f"scene {scene!r}: no reference view has a source view with GT depth; nothing to fuse")
    need = config.min_consistent_views if config.method == "normal" else config.dynamic_min_level
    if most < need:
        option = "--min-views (min_consistent_views)" if config.method == "normal" else "dynamic_min_level"
        raise DataError(
            where,
            f"scene {scene!r}: its reference views have at most {most} source views with GT depth, but {option} "
            f"asks for {need} consistent ones: no pixel could be kept",
        )
    return _ScenePlan(pairs, index_of, light_of)


def fuse_gt_scene(
    dataset: MVSDataset,
    scene: str,
    config: FusionConfig = FusionConfig(),
    device: str | torch.device = "cpu",
    on_view: Callable[[ViewFusion], None] | None = None,
) -> PointCloud:
    """The GT cloud of one scene of ``dataset`` (opened with ``load_depth=True``), by the module doc's rule;
    world units of the cams, points reference by reference, row-major. ``on_view`` gets each reference's
    :class:`~trainer.fusion.ViewFusion` (its ``photo_mask`` is the GT validity mask). float32 and one torch
    thread, as trainer fuse (:func:`trainer.fusion.fuse_scene` says why one)."""
    plan = _plan_scene(dataset, scene, config)

    def load(view: int) -> DepthView:
        sample = dataset[plan.index_of[view]]
        return DepthView(sample["depth"]["stage3"].numpy(), dataset.camera(scene, view))

    def confidence(_: int, shape: tuple[int, int]) -> np.ndarray:
        return np.ones(shape, dtype=np.float32)

    def image(view: int) -> np.ndarray:
        return read_image(dataset.image_path(scene, view, plan.light_of[view]))

    return fuse_views(plan.pairs, load, confidence, image, config, device, on_view=on_view)


def open_gt_dataset(data: str | Path, settings: GtCloudSettings) -> MVSDataset:
    """The dataset as gt-cloud reads it (every input checked now); DataError when it has no GT depth."""
    dataset = MVSDataset(
        data, list_name=settings.list_name, layout=settings.layout, num_views=2, size=settings.size, load_depth=True
    )
    if not dataset.has_depth:
        raise DataError(dataset.root, "holds no GT depth maps (generic layout: SCENE/depths/); nothing to fuse")
    return dataset


def build_gt_clouds(
    data: str | Path,
    out: str | Path,
    config: FusionConfig = FusionConfig(),
    settings: GtCloudSettings = GtCloudSettings(),
    force: bool = False,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> dict[str, int | None]:
    """Write ``gt_cloud_path(out, scene)`` for each chosen scene of the dataset at ``data``; returns the point
    count per scene (None: its PLY existed and ``force`` is off, skipped). Every scene's inputs are checked,
    and every scene planned (:func:`_plan_scene`), before the first is fused. A tqdm bar per scene counts its
    reference views. A scene that keeps no point is written empty with a warning (evaluate refuses it)."""
    dataset = open_gt_dataset(data, settings)
    scenes = chosen_scenes(dataset.scenes, settings.scenes, dataset.root, f"scenes of list {settings.list_name!r}")
    counts: dict[str, int | None] = dict.fromkeys(scenes)
    todo = [s for s in scenes if force or not gt_cloud_path(out, s).is_file()]
    references = {s: sum(1 for sources in _plan_scene(dataset, s, config).pairs.values() if sources) for s in todo}
    for scene in todo:
        ply = gt_cloud_path(out, scene)
        with tqdm(total=references[scene], desc=scene, unit="view", disable=not progress) as bar:

            def step(_: ViewFusion, bar: tqdm = bar) -> None:
                bar.update()

            cloud = fuse_gt_scene(dataset, scene, config, device, on_view=step)
        write_ply(ply, cloud.xyz, cloud.rgb)
        counts[scene] = len(cloud)
        if not len(cloud):
            warnings.warn(f"{ply}: the filter kept no GT point (thresholds too strict for this scene?)", stacklevel=2)
    return counts
