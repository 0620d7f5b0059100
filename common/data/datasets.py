"""The MVS dataset: one torch ``Dataset`` (:class:`MVSDataset`) over three on-disk layouts, and its samples.

Layouts: :mod:`common.data.layouts` (``dtu_train``, ``generic``, ``blendedmvs``; ``layout="auto"`` detects
one). Open-time checks and ``skip_bad``: :mod:`common.data.scene_checks`. Unit ids: :mod:`common.data.units`.

A sample is (scene, reference view, light): the reference plus the first ``num_views - 1`` sources of its
pair.txt entry. An entry with fewer sources is padded by repeating its best (first) source, as CasMVSNet's
loaders do, and one warning per process names the scenes padded for a ``num_views`` (a pair.txt entry with
no source is refused, :mod:`common.data.scene_checks`). Samples come scene by scene (the list's order), then in
pair.txt order, then by light.
``MVSDataset.keys`` lists them as :class:`SampleKey` (scene, ref, sources, light); :meth:`MVSDataset.pairs`
lists each sampled reference's usable sources in full (not cut to ``num_views - 1``, not padded).

Sample dict (arrays are torch tensors; torch's default collate adds the batch dimension)
- ``imgs`` float32 (V, 3, H, W) in [0, 1], view 0 the reference.
- ``proj_matrices`` {"stage1", "stage2", "stage3"}: float32 (V, 2, 4, 4); ``[:, 0]`` the world->camera
  extrinsic, ``[:, 1]`` the identity with ``[:3, :3]`` = K at 1/4, 1/2 and 1 of (W, H) (the CasMVSNet input).
- ``depth_values`` float32 (num_depths,): ``depth_min + depth_interval * interval_scale * k`` (k = 0..D-1) for
  interval cams, ``linspace(depth_min, depth_max, D)`` for ``depth_format="min_max"`` cams.
- ``depth``, ``mask`` {"stage1", ...}: float32 (H_s, W_s), GT depth in scene units and its 0/1 validity, by
  nearest resize to (W/4, H/4), (W/2, H/2), (W, H); present when :attr:`MVSDataset.has_depth`.
- ``scene`` str, ``ref_view`` int, ``src_views`` int64 (V-1,), ``light`` int, ``unit_id`` ``"scene/%08d"``
  (:func:`common.data.units.unit_id`).

Conventions and choices
- Pixel centres sit at integer coordinates; resizing an image by (sx, sy) scales K's rows 0 and 1 by sx and sy
  (the MVSNet convention, :meth:`common.data.io.Camera.scaled`). Images are resized with cv2.INTER_AREA when
  shrinking and INTER_LINEAR when enlarging (``resize_filter="area"``, the default); ``"linear"`` always uses
  INTER_LINEAR as CasMVSNet's test loader does. Depth and mask maps are resized by nearest neighbour.
- The input size (W, H) must be a multiple of 32 in both dimensions (CasMVSNet's three stages and U-Nets);
  ``size=None`` uses each scene's own image size, which must then be one.
- GT: ``dtu_train`` and ``blendedmvs`` always have it; a ``generic`` dataset has it when any listed scene has
  a ``depths/`` folder, and then every scene must (``load_depth=False`` reads such a mix without GT).
- A pixel's mask is 1 where the mask file says valid (DTU ``depth_visual > 10``, generic masks ``> 127``)
  and the depth is finite and > 0; without a mask file, where the depth is finite and > 0.
- ``interval_scale=None`` takes the layout's default: 1.06 for ``dtu_train`` and ``generic`` (CasMVSNet's
  value for DTU training and testing; our synthetic data writes cams for it), 1.0 (the cam's own interval,
  which BlendedMVS computes for its own hypothesis count) for ``blendedmvs``.
- DTU GT (``depth_source``): ``"raw"`` reads ``Depths_raw`` (1600x1200), keeps every second pixel (what
  cv2.resize INTER_NEAREST at fx=fy=0.5 picks) and centre-crops to the image (offsets (80, 44) for 640x512),
  as CasMVSNet trains; ``"quarter"`` reads the 160x128 ``Depths`` maps: stage 1 GT directly, stages 2 and 3
  by nearest upsampling, a blockier target than ``"raw"``; ``"auto"`` uses ``Depths_raw`` when it exists.
- ``rescale_depth_min`` (default None, units unchanged): rescale each scene so the smallest reference
  ``depth_min`` equals this value (BlendedMVS loaders use 100); extrinsic translations, depth ranges and GT
  depths are multiplied by the same factor, so geometry stays consistent. Off by default so predictions and
  fused clouds stay in the dataset's own units.

Bad data is reported when the dataset is opened (:func:`common.data.scene_checks.check_scenes`): bad cams (their
depth range included), pair.txt content, file headers and sizes. ``size`` is refused when one sample's
image buffers alone cannot fit in the available memory (:func:`common.runtime.resources.check_memory`). A GT map
without one valid pixel (BlendedMVS has empty renders) can only be seen when read: that sample is returned
with an all-zero mask and a warning. :meth:`MVSDataset.check_labels` reads every reference's GT once, for
a trainer to refuse labels with no usable pixel at all, and warn about the units without one, before training.
"""

from __future__ import annotations

import copy
import hashlib
import json
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from common.data.io import Camera, DepthFormat, read_image, read_mask, read_pfm
from common.data.layouts import LAYOUTS, DepthSource, detect_layout
from common.data.scene_checks import (
    CheckedScene,
    CheckSettings,
    check_scenes,
    check_size,
    depth_size_problem,
    skip_bad_from_env,
)
from common.data.units import parse_unit, unit_id
from common.errors import DataError
from common.runtime.resources import check_memory, image_buffer_bytes

ResizeFilter = Literal["area", "linear"]

STAGE_FRACTIONS = {"stage1": 0.25, "stage2": 0.5, "stage3": 1.0}  # stage size / input size
_PADDING_REPORTED: set[tuple[Path, int, str]] = set()  # (root, num_views, scene) already warned about


class SourcePaddingWarning(UserWarning):
    """Some reference views have fewer sources than ``num_views - 1``; their best source is repeated."""


class UnusableLabelWarning(UserWarning):
    """Some labeled units have GT with no usable pixel (:meth:`MVSDataset.check_labels`); they teach nothing."""


class SampleKey(NamedTuple):
    """One sample: the reference view of a scene, its chosen sources (pair.txt order, padded) and the light."""

    scene: str
    ref: int
    sources: tuple[int, ...]
    light: int


def depth_hypotheses(cam: Camera, num_depths: int, interval_scale: float) -> np.ndarray:
    """float32 (num_depths,): ``min + interval*interval_scale*k`` (interval cams) or linspace(min, max) (min/max)."""
    if cam.depth_interval is None:
        return np.linspace(cam.depth_min, cam.depth_max, num_depths).astype(np.float32)
    return (cam.depth_min + cam.depth_interval * interval_scale * np.arange(num_depths)).astype(np.float32)


def cascade_proj_matrices(cams: Sequence[Camera]) -> dict[str, torch.Tensor]:
    """CasMVSNet ``proj_matrices``: per stage (V, 2, 4, 4) float32, [:, 0] extrinsic, [:, 1] = K in an identity,
    K scaled by the stage's factor (1/4, 1/2, 1) of the input size the cams are at."""
    out = {}
    for stage, s in STAGE_FRACTIONS.items():
        mats = np.zeros((len(cams), 2, 4, 4))
        for i, cam in enumerate(cams):
            mats[i, 0] = cam.extrinsic
            mats[i, 1] = np.eye(4)
            mats[i, 1, :3, :3] = cam.scaled(s, s).intrinsic
        out[stage] = torch.from_numpy(mats.astype(np.float32))
    return out


def pick_sources(sources: Sequence[int], count: int) -> tuple[int, ...]:
    """The first ``count`` sources, padded by repeating the best (first) one when there are fewer."""
    chosen = list(sources[:count])
    return tuple(chosen + [chosen[0]] * (count - len(chosen)))


def _resize_image(image: np.ndarray, size: tuple[int, int], resize_filter: ResizeFilter) -> np.ndarray:
    h, w = image.shape[:2]
    if (w, h) == size:
        return image
    shrinking = size[0] < w or size[1] < h
    interp = cv2.INTER_AREA if resize_filter == "area" and shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, size, interpolation=interp)


def _resize_nearest(array: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if array.shape[1::-1] == size:
        return array
    return cv2.resize(array, size, interpolation=cv2.INTER_NEAREST)


def halve_and_crop(array: np.ndarray, width: int, height: int) -> np.ndarray:
    """DTU raw GT onto the image grid: every second pixel (cv2.resize INTER_NEAREST at fx=fy=0.5 picks
    exactly these), then a centre crop of (width, height) at offsets ((W/2 - width)//2, (H/2 - height)//2)."""
    half = array[::2, ::2]
    top, left = (half.shape[0] - height) // 2, (half.shape[1] - width) // 2
    return half[top : top + height, left : left + width]


def _lights_option(lights: str | int | Sequence[int]) -> str | tuple[int, ...]:
    """``"all"`` or a tuple of light ids."""
    if isinstance(lights, str):
        if lights != "all":
            raise ValueError(f"lights must be 'all', an int or a list of ints, not {lights!r}")
        return lights
    return (int(lights),) if np.ndim(lights) == 0 else tuple(int(light) for light in lights)


@dataclass(frozen=True)
class _Options:
    num_views: int
    size: tuple[int, int] | None
    num_depths: int
    interval_scale: float
    lights: str | tuple[int, ...]
    load_depth: bool
    depth_format: DepthFormat
    resize_filter: ResizeFilter
    rescale_depth_min: float | None
    depth_source: DepthSource


class MVSDataset(Dataset):
    """Multi-view samples (reference + sources) from a DTU-train, generic or BlendedMVS folder.

    root: the dataset folder. list_name: "train" | "val" | "test" | None (every scene). layout: "auto" or a
    name in :data:`common.data.layouts.LAYOUTS`. num_views: reference + sources per sample (>= 2). size: input
    (W, H), multiples of 32, or None for each scene's own image size. num_depths: hypotheses in
    ``depth_values``. interval_scale: None = the layout's default (1.06 DTU train, 1.0 elsewhere). lights:
    "all", one light or a list. load_depth: read GT when the layout has it. skip_bad: drop bad scenes/views
    with a warning instead of raising (None: :func:`common.data.scene_checks.skip_bad_from_env`). depth_format:
    "interval" | "min_max" (second cam depth field, see :func:`common.data.io.read_cam`).
    units: restrict to these unit ids (:func:`common.data.units.unit_id`). depth_source: DTU train GT, "auto" |
    "raw" | "quarter". resize_filter: "area" | "linear". rescale_depth_min: None, or per-scene rescaling
    (module doc).
    Per-scene metadata (cams, pair) is read when the dataset is opened; images and GT in ``__getitem__``.
    """

    def __init__(
        self,
        root: str | Path,
        list_name: str | None = "train",
        layout: str = "auto",
        num_views: int = 3,
        size: tuple[int, int] | None = None,
        num_depths: int = 192,
        interval_scale: float | None = None,
        lights: str | int | Sequence[int] = "all",
        load_depth: bool = True,
        skip_bad: bool | None = None,
        depth_format: DepthFormat = "interval",
        units: Iterable[str] | None = None,
        depth_source: DepthSource = "auto",
        resize_filter: ResizeFilter = "area",
        rescale_depth_min: float | None = None,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(self.root, "dataset root is not a folder")
        name = detect_layout(self.root) if layout == "auto" else layout
        if name not in LAYOUTS:
            raise ValueError(f"unknown layout {name!r}; known: {list(LAYOUTS)}")
        if num_views < 2 or num_depths < 2:
            raise ValueError(f"need num_views >= 2 and num_depths >= 2, got {num_views} and {num_depths}")
        if depth_source != "auto" and name != "dtu_train":
            raise ValueError(f"depth_source={depth_source!r} applies to the dtu_train layout only, not {name}")
        if size is not None:
            width, height = check_size(size)
            what = f"input size {width}x{height} with {num_views} views"
            check_memory(image_buffer_bytes(width, height, views=num_views, copies=2), what)
        self._layout = LAYOUTS[name]
        self._opts = _Options(
            num_views=num_views,
            size=None if size is None else check_size(size),
            num_depths=num_depths,
            interval_scale=self._layout.interval_scale if interval_scale is None else float(interval_scale),
            lights=_lights_option(lights),
            load_depth=load_depth,
            depth_format=depth_format,
            resize_filter=resize_filter,
            rescale_depth_min=rescale_depth_min,
            depth_source=depth_source,
        )
        wanted = None if units is None else sorted(set(units))
        scenes = self._layout.list_scenes(self.root, list_name)
        if wanted is not None:
            named = {parse_unit(u)[0] for u in wanted}
            if named - set(scenes):
                raise ValueError(f"units name scenes not in this dataset's list: {sorted(named - set(scenes))[:10]}")
            scenes = [s for s in scenes if s in named]
        skip_bad = skip_bad_from_env() if skip_bad is None else skip_bad
        self._scenes, self.has_depth = self._open_scenes(scenes, skip_bad)
        self.keys: list[SampleKey] = [
            SampleKey(scene.name, ref, pick_sources(sources, num_views - 1), light)
            for scene in self._scenes.values()
            for ref, sources in scene.pairs.items()
            for light in scene.lights
        ]
        if wanted is not None:
            self.keys = self._restricted(wanted, dropped_ok=skip_bad)
        if not self.keys:
            raise DataError(self.root, f"no samples (layout {name}, list {list_name!r})")
        self._report_padding()

    def _report_padding(self) -> None:
        """One warning per process naming the scenes (not yet named for this root and ``num_views``) whose
        sampled references have fewer than ``num_views - 1`` sources, so their best source is repeated."""
        wanted = self._opts.num_views - 1
        short: dict[str, int] = {}
        for scene, ref, _, _ in self.keys:
            have = len(self._scenes[scene].pairs[ref])
            if have < wanted and (self.root, wanted + 1, scene) not in _PADDING_REPORTED:
                short[scene] = min(have, short.get(scene, have))
        if short:
            _PADDING_REPORTED.update((self.root, wanted + 1, scene) for scene in short)
            named = ", ".join(f"{scene} ({have})" for scene, have in list(short.items())[:10])
            more = f" and {len(short) - 10} more" if len(short) > 10 else ""
            warnings.warn(
                f"{self.root}: {wanted + 1} views per sample need {wanted} source views, but some reference views "
                f"of {len(short)} scene(s) have fewer (fewest in brackets): {named}{more}; their best source is "
                "repeated to fill the sample, as CasMVSNet does",
                SourcePaddingWarning,
                stacklevel=3,
            )

    def _open_scenes(self, scenes: list[str], skip_bad: bool) -> tuple[dict[str, CheckedScene], bool]:
        """Index and check every scene; returns the usable ones and whether their samples carry GT."""
        files = {scene: self._layout.index_scene(self.root, scene, self._opts.depth_source) for scene in scenes}
        expects_depth = self._opts.load_depth and (
            self._layout.ships_depth or any(f.depth_dir.is_dir() for f in files.values())
        )
        opts = self._opts
        settings = CheckSettings(opts.lights, opts.size, opts.depth_format, opts.rescale_depth_min, expects_depth)
        return check_scenes(self.root, self._layout, files, settings, skip_bad), expects_depth

    def _restricted(self, unit_ids: Iterable[str], dropped_ok: bool = False) -> list[SampleKey]:
        """The keys of these units. A unit with no sample here is a ValueError, or (``dropped_ok``, for
        units dropped as bad with ``skip_bad``) a warning."""
        wanted = {parse_unit(u) for u in unit_ids}
        unknown = sorted(unit_id(s, r) for s, r in wanted - {(k[0], k[1]) for k in self.keys})
        if unknown and not dropped_ok:
            raise ValueError(f"{len(unknown)} unit id(s) name no sample of {self.root}: {unknown[:10]}")
        if unknown:
            warnings.warn(f"{self.root}: {len(unknown)} requested unit(s) have no sample: {unknown[:10]}", stacklevel=3)
        return [k for k in self.keys if (k[0], k[1]) in wanted]

    # ------------------------------------------------------------------------------------------ queries

    @property
    def layout(self) -> str:
        """The layout's name."""
        return self._layout.name

    @property
    def scenes(self) -> list[str]:
        """Scenes with at least one sample, in list order."""
        return list(dict.fromkeys(k[0] for k in self.keys))

    def __len__(self) -> int:
        return len(self.keys)

    def units(self) -> list[str]:
        """Sorted unique unit ids ``"scene/%08d"`` (one per (scene, reference view), all lights)."""
        return sorted({unit_id(key.scene, key.ref) for key in self.keys})

    def subset(self, unit_ids: Iterable[str]) -> MVSDataset:
        """The same dataset (same config, shared metadata) restricted to these unit ids."""
        out = copy.copy(self)
        out.keys = self._restricted(unit_ids)
        return out

    def fingerprint(self) -> str:
        """sha256 hex over the layout name and, per scene, the sorted (ref, pair.txt sources) of its samples
        and its light ids: identifies the sample set, whatever the size or number of views."""
        refs: dict[str, set[int]] = {}
        for scene, ref, _, _ in self.keys:
            refs.setdefault(scene, set()).add(ref)
        content = [
            [scene, list(self._scenes[scene].lights), [[r, list(self._scenes[scene].pairs[r])] for r in sorted(rs)]]
            for scene, rs in sorted(refs.items())
        ]
        return hashlib.sha256(json.dumps([self.layout, content]).encode()).hexdigest()

    def imaging_fingerprint(self) -> str:
        """sha256 hex over :meth:`fingerprint` and the bytes of the first sample's reference image (first light)
        of each scene: tells apart sample sets of the same structure imaged differently (two domains of one
        geometry, as the synthetic generator makes), at the cost of reading one file per scene."""
        digest = hashlib.sha256(self.fingerprint().encode())
        firsts = {scene: (ref, light) for scene, ref, _, light in reversed(self.keys)}
        for scene in sorted(firsts):
            digest.update(scene.encode())
            digest.update(hashlib.sha256(self.image_path(scene, *firsts[scene]).read_bytes()).digest())
        return digest.hexdigest()

    def pairs(self, scene: str) -> dict[int, tuple[int, ...]]:
        """Reference view -> all its usable sources, for each reference view of ``scene`` with a sample here.

        Sources are in pair.txt order without the views dropped as bad, neither cut to ``num_views - 1`` nor
        padded (unlike a sample's ``src_views``); references in pair.txt order, only those this dataset samples
        (after ``units`` or :meth:`subset`). KeyError for a scene without samples here."""
        refs = {key.ref for key in self.keys if key.scene == scene}
        if not refs:
            raise KeyError(f"scene {scene!r} has no sample in {self.root}; its scenes: {self.scenes[:10]}")
        return {ref: sources for ref, sources in self._scenes[scene].pairs.items() if ref in refs}

    def native_size(self, scene: str) -> tuple[int, int]:
        """The (W, H) of the scene's own images, as read when the dataset was opened."""
        return self._scenes[scene].native_size

    def input_size(self, scene: str) -> tuple[int, int]:
        """The (W, H) the scene's samples come at: ``size``, or the scene's own image size."""
        return self._opts.size or self.native_size(scene)

    def camera(self, scene: str, view: int) -> Camera:
        """The view's camera at the input size (K scaled from the image's own size; rescaled units)."""
        meta = self._scenes[scene]
        (w, h), (w0, h0) = self.input_size(scene), meta.native_size
        return meta.cams[view].scaled(w / w0, h / h0)

    def image_path(self, scene: str, view: int, light: int) -> Path:
        """The image file of (scene, view, light)."""
        return self._scenes[scene].files.images[(view, light)]

    # ------------------------------------------------------------------------------------------ samples

    def __getitem__(self, index: int) -> dict:
        scene, ref, sources, light = self.keys[index]
        views = (ref, *sources)
        size = self.input_size(scene)
        imgs = np.stack([self._image(scene, v, light, size) for v in views]).transpose(0, 3, 1, 2)
        cams = [self.camera(scene, v) for v in views]
        sample = {
            "imgs": torch.from_numpy(np.ascontiguousarray(imgs)),
            "proj_matrices": cascade_proj_matrices(cams),
            "depth_values": torch.from_numpy(
                depth_hypotheses(cams[0], self._opts.num_depths, self._opts.interval_scale)
            ),
            "scene": scene,
            "ref_view": ref,
            "src_views": torch.tensor(sources, dtype=torch.int64),
            "light": light,
            "unit_id": unit_id(scene, ref),
        }
        if self.has_depth:
            sample["depth"], sample["mask"] = self._ground_truth(scene, ref, size)
        return sample

    def _image(self, scene: str, view: int, light: int, size: tuple[int, int]) -> np.ndarray:
        """(H, W, 3) float32 in [0, 1] at the input size."""
        meta = self._scenes[scene]
        path = meta.files.images[(view, light)]
        image = read_image(path)
        if image.shape[1::-1] != meta.native_size:
            w, h = meta.native_size
            raise DataError(path, f"is {image.shape[1]}x{image.shape[0]} but scene {scene}'s images are {w}x{h}")
        return _resize_image(image, size, self._opts.resize_filter)

    def _ground_truth(
        self, scene: str, ref: int, size: tuple[int, int]
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Per-stage GT depth (scene units, rescaled) and 0/1 mask, nearest-resized to the stage sizes."""
        path, depth, valid = self._native_ground_truth(scene, ref)
        if not valid.any():
            warnings.warn(
                f"{path}: no valid GT depth pixel; sample {unit_id(scene, ref)} gets an all-zero mask", stacklevel=2
            )
        depths, masks = {}, {}
        for stage, s in STAGE_FRACTIONS.items():
            stage_size = (int(size[0] * s), int(size[1] * s))
            depths[stage] = torch.from_numpy(np.ascontiguousarray(_resize_nearest(depth, stage_size)))
            masks[stage] = torch.from_numpy(_resize_nearest(valid.astype(np.float32), stage_size))
        return depths, masks

    def _native_ground_truth(self, scene: str, ref: int) -> tuple[Path, np.ndarray, np.ndarray]:
        """The GT file, its depth (rescaled units, 0 where invalid) and validity on the native image grid."""
        meta = self._scenes[scene]
        files = meta.files
        path = files.depths[ref]
        depth = read_pfm(path, channels=1)
        why = depth_size_problem(files.depth_grid, depth.shape[::-1], meta.native_size)
        if why is not None:
            raise DataError(path, why)
        valid = np.isfinite(depth) & (depth > 0)
        if ref in files.masks:
            mask = read_mask(files.masks[ref], files.mask_threshold)
            if mask.shape != depth.shape:
                raise DataError(
                    files.masks[ref], f"is {mask.shape[::-1]} (WxH) but its depth map is {depth.shape[::-1]}"
                )
            valid &= mask
        depth = np.where(valid, depth * meta.depth_factor, 0.0).astype(np.float32)
        if files.depth_grid == "halve_crop":
            depth, valid = (halve_and_crop(a, *meta.native_size) for a in (depth, valid))
        return path, depth, valid

    def check_labels(self) -> None:
        """Refuse or warn about GT that cannot teach, before any training (reads every sampled reference's GT
        once, whatever its lights). A unit teaches where its GT has a usable pixel: valid (the module doc's
        mask) and inside its reference cam's hypothesis range (``depth_values``' first to last). One
        :class:`UnusableLabelWarning` names the units with none (GT file, cam file, why) and counts them;
        a DataError naming the root when no unit has one. ValueError without GT (``has_depth`` False)."""
        if not self.has_depth:
            raise ValueError(f"{self.root}: check_labels needs GT depth (opened with load_depth=False or none)")
        refs = sorted({(key.scene, key.ref) for key in self.keys})
        unusable = []
        for scene, ref in refs:
            path, depth, valid = self._native_ground_truth(scene, ref)
            hypotheses = depth_hypotheses(self.camera(scene, ref), self._opts.num_depths, self._opts.interval_scale)
            low, high = float(hypotheses[0]), float(hypotheses[-1])
            if not valid.any():
                why = "no valid pixel"
            elif not (valid & (depth >= low) & (depth <= high)).any():
                found = depth[valid]
                why = f"valid depths {found.min():g}..{found.max():g}, all outside the cam's range {low:g}..{high:g}"
            else:
                continue
            unusable.append(f"{path} ({self._scenes[scene].files.cams[ref]}): {why}")
        if not unusable:
            return
        shown = "\n".join(f"  {line}" for line in unusable[:10]) + ("\n  ..." if len(unusable) > 10 else "")
        if len(unusable) == len(refs):
            raise DataError(self.root, f"none of the {len(refs)} labeled unit(s) has a usable GT pixel:\n{shown}")
        warnings.warn(
            f"{self.root}: {len(unusable)} of {len(refs)} labeled unit(s) have GT that cannot teach (L_sup is 0 on "
            f"them):\n{shown}",
            UnusableLabelWarning,
            stacklevel=2,
        )
