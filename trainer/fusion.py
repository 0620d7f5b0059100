"""Depth-map fusion into one point cloud per scene: the geometric-consistency filter of MVSNet/CasMVSNet
("normal") and the dynamic variant used for Tanks and Temples (D2HC-RMVSNet's, as re-used by the GBi-Net,
UniMVSNet and MVSTER fusion scripts, "dypcd").

Input: the MVSNet inference layout ``DEPTH_DIR/SCENE/{depth_est,confidence}/{id:08d}.pfm`` and
``DEPTH_DIR/SCENE/cams/{id:08d}_cam.txt`` (K at the depth map's size), the scene's pair.txt entries and a
callable giving each view's reference image. :func:`fuse_views` runs the same rule on views from any source
(:mod:`trainer.gt_cloud` fuses a dataset's GT depth maps with it).

Per reference view (all of it vectorised in torch, batched over the source views):

1. Photometric mask: confidence > ``confidence_threshold`` and a finite depth > 0.
2. For each of the first ``num_src`` sources in pair.txt: lift the reference pixel (u, v) with its depth d,
   project it into the source (pixel centres at integer coordinates, as everywhere in this project), sample
   the source depth there bilinearly (``grid_sample(align_corners=True)``, zero outside the image: exactly
   OpenCV's ``remap(INTER_LINEAR, BORDER_CONSTANT=0)`` of the official code, minus its 1/32 px fixed-point
   rounding), lift that source pixel with the sampled depth and project it back into the reference, giving
   (u', v') and its reference-camera depth d'. Reprojection error ``|(u', v') - (u, v)|`` in px, relative depth
   error ``|d' - d| / d``. A source counts only if the point lies in front of it and the sampled depth is > 0
   (the official code has no such test; there such pixels fail the thresholds in practice anyway).
3. ``normal``: a source is consistent when error < ``pixel_threshold`` and relative error <
   ``relative_depth_threshold``; keep the pixel when at least ``min_consistent_views`` sources are.
   ``dynamic``: level n (``dynamic_min_level`` .. ``dynamic_max_level``, 2..10) has thresholds
   ``n * dynamic_pixel_step`` px (n/4) and ``n * dynamic_depth_step`` (n/1300); keep the pixel when, for some
   level n <= the number of sources, at least n sources pass level n. The consistent sources of the depth
   average are those passing the top level (10: 2.5 px, 1/130). (The public scripts also test
   ``count >= num_sources + 1``, which can never hold, and index past their 9 levels beyond 10 sources.)
4. Fused depth = mean of d and the consistent sources' d' (what the official code does: it averages the
   reprojected *depths*, not 3D points); the point is that mean depth back-projected at the integer reference
   pixel (u, v); the colour is the reference image's pixel (resized to the depth map's size if needed),
   rounded to uint8 (the official code truncates).

A sample within a pixel of a source's border blends with the zero outside (as the official code's remap),
so it comes out low; the relative threshold bounds what that can add to an average (1% with the defaults).

Views whose pair entry lists no source are skipped (as in the official code). Memory: only the current
reference's maps and the depth maps of its sources are held; pixels are processed in cache-sized chunks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from common.data.headers import check_pfm_file
from common.data.io import Camera, PairEntry, PointCloud, read_cam, read_pfm, to_uint8, write_ply
from common.errors import DataError
from common.runtime.threads import intra_op_threads
from trainer.choices import FusionMethod

ImageSource = Callable[[int], np.ndarray]

_CHUNK_ELEMENTS = 1 << 18  # source-pixel pairs per chunk: (S, n) float32 tensors of 1 MB, cache-sized


@dataclass(frozen=True)
class FusionConfig:
    """Fusion thresholds; the defaults are the official CasMVSNet ones (``--conf 0.9 --thres_view 5``).

    MVSNet used ``confidence_threshold=0.8, min_consistent_views=3``. ``pixel_threshold`` is in pixels of the
    depth map, ``relative_depth_threshold`` a fraction of the reference depth. The ``dynamic_*`` fields only
    apply to ``method="dynamic"``; ``pixel_threshold``, ``relative_depth_threshold`` and
    ``min_consistent_views`` only to ``method="normal"``.
    """

    method: FusionMethod = "normal"
    confidence_threshold: float = 0.9
    num_src: int = 10
    pixel_threshold: float = 1.0
    relative_depth_threshold: float = 0.01
    min_consistent_views: int = 5
    dynamic_min_level: int = 2
    dynamic_max_level: int = 10
    dynamic_pixel_step: float = 0.25
    dynamic_depth_step: float = 1.0 / 1300.0

    def __post_init__(self) -> None:
        if self.method not in ("normal", "dynamic"):
            raise ValueError(f"fusion method must be 'normal' or 'dynamic', got {self.method!r}")
        if not 1 <= self.num_src <= 255 or self.min_consistent_views < 1:
            raise ValueError("num_src must be in 1..255 and min_consistent_views at least 1")
        if not 1 <= self.dynamic_min_level <= self.dynamic_max_level:
            raise ValueError("dynamic levels need 1 <= dynamic_min_level <= dynamic_max_level")
        steps = (self.pixel_threshold, self.relative_depth_threshold, self.dynamic_pixel_step, self.dynamic_depth_step)
        if min(steps) <= 0:
            raise ValueError("fusion thresholds must be positive")


PRESETS: dict[str, FusionConfig] = {
    "casmvsnet": FusionConfig(),
    "mvsnet": FusionConfig(confidence_threshold=0.8, min_consistent_views=3),
    "dynamic": FusionConfig(method="dynamic"),
}


@dataclass(frozen=True)
class PredictionPaths:
    """Where the inference stage writes one view's outputs (the MVSNet/CasMVSNet layout)."""

    depth: Path
    confidence: Path
    cam: Path


def prediction_paths(depth_dir: str | Path, scene: str, view: int) -> PredictionPaths:
    """``DEPTH_DIR/SCENE/depth_est/{view:08d}.pfm``, ``.../confidence/{view:08d}.pfm``, ``.../cams/{view:08d}_cam.txt``."""
    root = Path(depth_dir) / scene
    return PredictionPaths(
        root / "depth_est" / f"{view:08d}.pfm",
        root / "confidence" / f"{view:08d}.pfm",
        root / "cams" / f"{view:08d}_cam.txt",
    )


@dataclass
class ViewFusion:
    """One reference view's result. photo_mask, mask: (H, W) bool (confidence test; final kept pixels);
    xyz (M, 3) float32 world points of the kept pixels in row-major order, rgb (M, 3) uint8."""

    view: int
    photo_mask: np.ndarray
    mask: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray


@dataclass(frozen=True)
class DepthView:
    """One view as fusion reads it: depth (H, W) float32 in the cam's units, 0 where unknown (never NaN);
    camera with K at the depth map's size and K's last row 0 0 1."""

    depth: np.ndarray
    camera: Camera


def _sources(entry: PairEntry, config: FusionConfig) -> tuple[int, ...]:
    return entry.sources[: config.num_src]


def check_inputs(depth_dir: str | Path, scene: str, pair: Sequence[PairEntry], config: FusionConfig) -> None:
    """Before any work: every depth map and cam file that fusion will read exists, each cam parses with a
    usable depth range, each depth map's header and file size agree (1 channel), and every reference view's
    confidence map exists, is whole and has its depth map's size. Raises DataError naming the file."""
    refs = {e.ref: e for e in pair if _sources(e, config)}
    if not refs:
        raise DataError(None, f"scene {scene!r}: no view of pair.txt has a source view; nothing to fuse")
    needed: dict[int, int] = {}
    for entry in refs.values():
        needed.setdefault(entry.ref, entry.ref)
        for src in _sources(entry, config):
            needed.setdefault(src, entry.ref)
    for view, ref in sorted(needed.items()):
        paths = prediction_paths(depth_dir, scene, view)
        role = "a reference view" if view in refs else f"a source of view {ref}"
        for path in (paths.depth, paths.cam) + ((paths.confidence,) if view in refs else ()):
            if not path.is_file():
                raise DataError(path, f"missing; view {view} is {role} in pair.txt")
        read_cam(paths.cam, check_depth=True)
        depth_shape = check_pfm_file(paths.depth, channels=1)[:2]
        if view in refs:
            conf_shape = check_pfm_file(paths.confidence, channels=1)[:2]
            if depth_shape != conf_shape:
                conf_size, depth_size = "x".join(map(str, conf_shape)), "x".join(map(str, depth_shape))
                raise DataError(
                    paths.confidence, f"is {conf_size} (HxW) but its depth map {paths.depth} is {depth_size}"
                )


def _load_view(depth_dir: str | Path, scene: str, view: int) -> DepthView:
    paths = prediction_paths(depth_dir, scene, view)
    depth = read_pfm(paths.depth)
    if depth.ndim != 2:
        raise DataError(paths.depth, f"a depth map must have 1 channel, found shape {depth.shape}")
    camera = read_cam(paths.cam)
    if not np.allclose(camera.intrinsic[2], [0, 0, 1]):
        raise DataError(paths.cam, f"intrinsic last row must be 0 0 1, found {camera.intrinsic[2].tolist()}")
    return DepthView(np.where(np.isfinite(depth), depth, 0).astype(np.float32), camera)


def _reference_colours(image: np.ndarray, view: int, shape: tuple[int, int]) -> np.ndarray:
    """The view's image as (H, W, 3) at the depth map's size: cv2 INTER_AREA when shrinking, LINEAR else."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"the image of view {view} must be (H, W, 3), got shape {image.shape}")
    h, w = shape
    if image.shape[:2] != (h, w):
        shrink = image.shape[0] > h or image.shape[1] > w
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return image


_INVALID_SCALE = 1e30  # see _reproject: 1 - min(z, ds) * this is >= 1 exactly when z <= 0 or ds <= 0


class _SourceStack:
    """The source views of one reference as torch tensors, with the transforms folded for speed.

    tall (1, 1, S * (Hp + 2), Wp + 2): the depth maps stacked vertically, each in a block of Hp + 2 rows and
    Wp + 2 columns with the map at rows/columns 1.. of its block and zeros around it (Hp, Wp: the largest
    source size). One batch item keeps grid_sample fast; a source pixel clamped to [-1, Wp] x [-1, Hp] stays
    inside its block, and the zero frame makes bilinear sampling there exactly zero padding.
    Transforms as (3, 3, S, 1) matrices and (3, S, 1) offsets, applied row by row with broadcasting
    multiply-adds (several times faster on CPU than a batched 3x3 matrix product over long rows):
    ``to_src`` maps X = d * (u, v, 1) of a reference pixel of depth d to (x z, y z, z), the source pixel (x, y)
    and its source camera depth z; ``back`` maps ds * (x, y, 1), that pixel lifted with the sampled depth ds,
    to (u' d', v' d', d'): its reprojection into the reference (pixel (u', v'), camera depth d'; this relies
    on K's last row being 0 0 1).
    """

    def __init__(self, ref: DepthView, sources: Sequence[DepthView], device: torch.device, dtype: torch.dtype) -> None:
        hp = max(s.depth.shape[0] for s in sources)
        wp = max(s.depth.shape[1] for s in sources)
        tall = np.zeros((len(sources), hp + 2, wp + 2), dtype=np.float32)
        for i, s in enumerate(sources):
            tall[i, 1 : s.depth.shape[0] + 1, 1 : s.depth.shape[1] + 1] = s.depth
        self.tall = torch.from_numpy(tall).to(device=device, dtype=dtype).reshape(1, 1, -1, wp + 2)
        rows = len(sources) * (hp + 2)
        self.size = (hp, wp)
        self.grid_scale = torch.tensor([2 / (wp + 1), 2 / (rows - 1)], device=device, dtype=dtype)
        block = np.arange(len(sources)) * (hp + 2)  # grid = (x + 1, y + 1 + block) * scale - 1
        offset = np.stack((np.full(len(sources), 1.0), block + 1.0), axis=1)[:, None]  # (S, 1, 2)
        self.grid_offset = torch.from_numpy(offset).to(device=device, dtype=dtype) * self.grid_scale - 1
        ref_k, ref_e = ref.camera.intrinsic, ref.camera.extrinsic
        to_src, back = [], []
        for s in sources:
            ref_to_src = s.camera.extrinsic @ np.linalg.inv(ref_e)  # reference camera -> source camera
            src_to_ref = ref_e @ np.linalg.inv(s.camera.extrinsic)
            k = s.camera.intrinsic
            to_src.append(np.hstack((k @ ref_to_src[:3, :3] @ np.linalg.inv(ref_k), k @ ref_to_src[:3, 3:])))
            back.append(np.hstack((ref_k @ src_to_ref[:3, :3] @ np.linalg.inv(k), ref_k @ src_to_ref[:3, 3:])))

        def tensor(mats: list[np.ndarray]) -> torch.Tensor:  # S x (3, 4) -> (3, 4, S, 1)
            return torch.from_numpy(np.stack(mats).transpose(1, 2, 0)[..., None].copy()).to(device=device, dtype=dtype)

        self.to_src, self.back = tensor(to_src), tensor(back)

    def sample(self, xy: torch.Tensor) -> torch.Tensor:
        """Bilinear depth at source pixels xy (S, n, 2) (consumed), zero outside each source; (S, n)."""
        hp, wp = self.size
        xy = xy.nan_to_num_(nan=-1.0, posinf=-1.0, neginf=-1.0).clamp_(-1.0, max(hp, wp))  # scalar bounds: fast
        xy[..., 1].clamp_(max=hp)
        grid = xy.mul_(self.grid_scale).add_(self.grid_offset).unsqueeze(0)  # (1, S, n, 2)
        out = F.grid_sample(self.tall, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out[0, 0]


def _affine(mat: torch.Tensor, x0: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor) -> list[torch.Tensor]:
    """Rows of ``mat[:, :3] @ (x0, x1, x2) + mat[:, 3]`` for per-source (3, 4, S, 1) ``mat``; each (S, n)."""
    return [(x0 * m[0]).add_(m[3]).addcmul_(m[1], x1).addcmul_(m[2], x2) for m in mat]  # in place: fast


def _reproject(
    u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor, src: _SourceStack
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forward-backward projection of reference pixels (u, v) (n,) with depths d (n,) through every source.

    Returns, each (S, n): the squared reprojection error |(u', v') - (u, v)|^2 px^2, |d' - d|, the reprojected
    depth d', and ``guard`` = 1 - min(z, ds) * 1e30, which is >= 1 (or NaN) exactly when the point is not in
    front of the source (z <= 0) or the sampled source depth ds is not > 0: as one more term of the float
    scores of ``_select`` it rejects those sources without slow boolean masking.
    """
    px, py, z = _affine(src.to_src, u * depth, v * depth, depth)
    xy = torch.empty((*z.shape, 2), device=z.device, dtype=z.dtype)  # grid_sample's layout
    torch.div(px, z, out=xy[..., 0])
    torch.div(py, z, out=xy[..., 1])
    src_depth = src.sample(xy)
    scale = src_depth / z
    bx, by, back_depth = _affine(src.back, px.mul_(scale), py.mul_(scale), src_depth)
    du = bx.addcmul_(u, back_depth, value=-1)  # (u' - u) d'
    dv = by.addcmul_(v, back_depth, value=-1)
    err2 = du.mul_(du).addcmul_(dv, dv).div_(back_depth * back_depth)
    guard = torch.minimum(z, src_depth).mul_(-_INVALID_SCALE).add_(1)
    return err2, (back_depth - depth).abs_(), back_depth, guard


def _count(mask: torch.Tensor) -> torch.Tensor:
    """Per-pixel number of sources (S, n) bool -> (n,) uint8 (a uint8 sum is many times faster than bool's)."""
    return mask.view(torch.uint8).sum(0, dtype=torch.uint8)


def _select(
    err2: torch.Tensor, diff: torch.Tensor, guard: torch.Tensor, depth: torch.Tensor, config: FusionConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(keep (n,) bool, consistent (S, n) bool: the sources that enter the depth average).

    Float scores, one comparison each: normal ``max(err / px_threshold, rel / rel_threshold, guard) < 1``;
    dynamic ``need = max(err / pixel_step, rel / depth_step, guard * (max_level + 1))`` passes level n when
    need < n (err < n * pixel_step and rel < n * depth_step). NaN never passes.
    """
    rel = diff.div_(depth)
    if config.method == "normal":
        score = torch.maximum(err2.mul_(1 / config.pixel_threshold**2), rel.mul_(1 / config.relative_depth_threshold))
        consistent = torch.maximum(score, guard, out=score) < 1
        return _count(consistent) >= config.min_consistent_views, consistent
    top = config.dynamic_max_level
    need = torch.maximum(err2.sqrt_().mul_(1 / config.dynamic_pixel_step), rel.mul_(1 / config.dynamic_depth_step))
    need = torch.maximum(need, guard.mul_(top + 1), out=need)
    keep = torch.zeros(need.shape[1], dtype=torch.bool, device=need.device)
    for level in range(config.dynamic_min_level, min(top, need.shape[0]) + 1):
        keep |= _count(need < level) >= level
    return keep, need < top


def _fuse_view(
    ref: DepthView,
    sources: Sequence[DepthView],
    colours: np.ndarray,
    view: int,
    confidence: np.ndarray,
    config: FusionConfig,
    device: torch.device,
    dtype: torch.dtype,
) -> ViewFusion:
    """Fuse one reference view against its loaded sources (see the module doc for the rule)."""
    h, w = ref.depth.shape
    photo_mask = (confidence > config.confidence_threshold) & (ref.depth > 0)
    index = np.flatnonzero(photo_mask)
    src = _SourceStack(ref, sources, device, dtype)
    ref_k_inv = torch.as_tensor(np.linalg.inv(ref.camera.intrinsic), device=device, dtype=dtype)
    depth_flat = torch.from_numpy(ref.depth.reshape(-1)).to(device=device, dtype=dtype)
    rot_t = torch.as_tensor(ref.camera.extrinsic[:3, :3].T, device=device, dtype=dtype)
    trans = torch.as_tensor(ref.camera.extrinsic[:3, 3:], device=device, dtype=dtype)
    chunk = max(1, _CHUNK_ELEMENTS // len(sources))
    kept, points = [], []
    for start in range(0, len(index), chunk):
        idx = torch.from_numpy(index[start : start + chunk]).to(device)
        u, v = (idx % w).to(dtype), (idx // w).to(dtype)
        depth = depth_flat[idx]
        err2, diff, back_depth, guard = _reproject(u, v, depth, src)
        keep, consistent = _select(err2, diff, guard, depth, config)
        consistent_depth = back_depth.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0).mul_(consistent)  # no NaN * 0
        fused = (depth + consistent_depth.sum(0)).div_(_count(consistent).to(dtype).add_(1))
        sel = keep.nonzero()[:, 0]
        u, v, fused = u[sel], v[sel], fused[sel]
        cam = torch.matmul(ref_k_inv, torch.stack((u * fused, v * fused, fused)))
        points.append(torch.matmul(rot_t, cam - trans).T.cpu().numpy().astype(np.float32))
        kept.append(idx[sel].cpu().numpy())
    kept_index = np.concatenate(kept) if kept else np.zeros(0, dtype=np.int64)
    mask = np.zeros(h * w, dtype=bool)
    mask[kept_index] = True
    xyz = np.concatenate(points) if points else np.zeros((0, 3), dtype=np.float32)
    rgb = to_uint8(colours.reshape(-1, 3)[kept_index])
    return ViewFusion(view, photo_mask, mask.reshape(h, w), xyz, rgb)


def fuse_views(
    pairs: Mapping[int, Sequence[int]],
    load: Callable[[int], DepthView],
    confidence: Callable[[int, tuple[int, int]], np.ndarray],
    images: ImageSource,
    config: FusionConfig = FusionConfig(),
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    on_view: Callable[[ViewFusion], None] | None = None,
    threads: int | None = 1,
) -> PointCloud:
    """Fuse views whatever their source. ``pairs``: reference view -> its sources best first (pair.txt's
    entries, references in its order; the first ``config.num_src`` sources are used, a reference without
    any is skipped). ``load(view)`` gives a view's :class:`DepthView`, ``confidence(view, (H, W))`` its
    (H, W) confidence map; ``images``, ``config`` .. ``threads`` as in :func:`fuse_scene`. Inputs are not
    checked here (the caller checks its files first). Only the current reference's views are held; a view is
    loaded again when a later reference needs it after a gap. An empty cloud when no reference has a source."""
    device = torch.device(device)
    cache: dict[int, DepthView] = {}
    xyz, rgb = [], []
    with intra_op_threads(threads):
        for ref_view, sources in pairs.items():
            srcs = tuple(sources[: config.num_src])
            if not srcs:
                continue
            cache = {k: cache[k] for k in (ref_view, *srcs) if k in cache}  # hold only this reference's views
            for view in (ref_view, *srcs):
                if view not in cache:
                    cache[view] = load(view)
            ref = cache[ref_view]
            conf = confidence(ref_view, ref.depth.shape)
            colours = _reference_colours(images(ref_view), ref_view, ref.depth.shape)
            result = _fuse_view(ref, [cache[s] for s in srcs], colours, ref_view, conf, config, device, dtype)
            if on_view is not None:
                on_view(result)
            xyz.append(result.xyz)
            rgb.append(result.rgb)
    if not xyz:
        return PointCloud(np.zeros((0, 3), dtype=np.float32), np.zeros((0, 3), dtype=np.uint8))
    return PointCloud(np.concatenate(xyz), np.concatenate(rgb))


def fuse_scene(
    depth_dir: str | Path,
    scene: str,
    pair: Sequence[PairEntry],
    images: ImageSource,
    config: FusionConfig = FusionConfig(),
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    on_view: Callable[[ViewFusion], None] | None = None,
    threads: int | None = 1,
) -> PointCloud:
    """Fuse a scene's predicted depth maps into one coloured point cloud (world units of the cams).

    depth_dir/scene: the inference output (see ``prediction_paths``); pair: the scene's pair.txt entries
    (``common.data.io.read_pair``), references in file order; images(view) -> (H, W, 3) float RGB in [0, 1] or
    uint8, at any size (resized to the depth map's). ``on_view`` is called with each reference view's result
    (for masks, progress or statistics). ``dtype`` float64 is for checks; float32 is the normal choice.
    ``threads``: torch intra-op threads while fusing (restored afterwards; None keeps the caller's). The work
    is many cache-sized element-wise steps: on a CPU shared with other jobs, 2 threads can be many times
    slower than 1 (each step waits for a descheduled thread), hence the default 1.
    Inputs are checked first (``check_inputs``); points come out reference by reference, row-major.
    """
    check_inputs(depth_dir, scene, pair, config)

    def confidence(view: int, shape: tuple[int, int]) -> np.ndarray:
        path = prediction_paths(depth_dir, scene, view).confidence
        conf = read_pfm(path, shape)
        if conf.ndim != 2:
            raise DataError(path, f"a confidence map must have 1 channel, found shape {conf.shape}")
        return conf

    def load(view: int) -> DepthView:
        return _load_view(depth_dir, scene, view)

    pairs = {entry.ref: entry.sources for entry in pair}
    return fuse_views(pairs, load, confidence, images, config, device, dtype, on_view, threads)


def fuse_scene_to_ply(
    depth_dir: str | Path,
    scene: str,
    pair: Sequence[PairEntry],
    images: ImageSource,
    out_path: str | Path,
    config: FusionConfig = FusionConfig(),
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    on_view: Callable[[ViewFusion], None] | None = None,
    threads: int | None = 1,
) -> PointCloud:
    """``fuse_scene`` and write the cloud as a binary PLY (x, y, z float; red, green, blue uchar), atomically."""
    cloud = fuse_scene(depth_dir, scene, pair, images, config, device, dtype, on_view, threads)
    write_ply(out_path, cloud.xyz, cloud.rgb)
    return cloud
