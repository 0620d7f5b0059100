"""Pictures for people: colour-mapped maps, point clouds rendered from a camera, per-point error clouds.

Conventions
- Images are (H, W, 3) uint8 RGB; sizes are (W, H). Cameras are :class:`common.data.io.Camera` (world -> camera
  extrinsic, K in pixels with pixel centres at integer coordinates: a point projecting to (u, v) lands in
  the pixel of column ``round(u)``, row ``round(v)``), K at the size rendered.
- Colour maps are OpenCV's (``cv2.applyColorMap``); values map linearly from ``low`` to the map's first
  colour and ``high`` to its last, clipped.
- Error colours use the middle of INFERNO (lookup entries 25..230), whose brightness (Rec. 601 luma) rises
  strictly with the error, from dark purple (no error) to yellow (``max_error`` and beyond): readable on a
  white and on a black background.
- Rendering is point splatting with a z-buffer: every point covers a square of ``2 * point_radius + 1``
  pixels around its pixel; per pixel the point nearest to the camera (smallest camera z) wins, ties going to
  the earlier point. No lighting, no GUI.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from common.data.io import Camera, read_ply, write_image, write_ply
from common.errors import DataError
from trainer.choices import Background

BACKGROUNDS: dict[str, tuple[int, int, int]] = {"white": (255, 255, 255), "black": (0, 0, 0)}
DEPTH_COLORMAP = cv2.COLORMAP_TURBO
CONFIDENCE_COLORMAP = cv2.COLORMAP_VIRIDIS
ERROR_COLORMAP = cv2.COLORMAP_INFERNO
ERROR_LUT_RANGE = (25, 230)  # the part of INFERNO used for errors (see the module doc)
GREY = (160, 160, 160)  # colour of points when a cloud has none


# ------------------------------------------------------------------------------------------ colour maps


def _lookup(index: np.ndarray, colormap: int) -> np.ndarray:
    """uint8 indices (...) -> (..., 3) RGB colours of an OpenCV colour map."""
    flat = np.ascontiguousarray(index.reshape(-1, 1), dtype=np.uint8)
    bgr = cv2.applyColorMap(flat, colormap)  # (N, 1, 3)
    return bgr[:, 0, ::-1].reshape(*index.shape, 3).copy()


def colorize(
    values: np.ndarray, low: float, high: float, colormap: int = DEPTH_COLORMAP, valid: np.ndarray | None = None
) -> np.ndarray:
    """Values of any shape (...) -> (..., 3) uint8 RGB: ``low`` .. ``high`` linearly onto the colour map
    (clipped); non-finite values and those where ``valid`` is False are black."""
    if not high > low:
        raise ValueError(f"colour range needs high > low, got {low} .. {high}")
    values = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(values) if valid is None else np.isfinite(values) & np.asarray(valid, dtype=bool)
    scaled = np.clip((np.where(ok, values, low) - low) / (high - low), 0.0, 1.0)
    rgb = _lookup(np.rint(scaled * 255).astype(np.uint8), colormap)
    rgb[~ok] = 0
    return rgb


def error_colours(errors: np.ndarray, max_error: float) -> np.ndarray:
    """Per-point errors (N,) (distances, >= 0) -> (N, 3) uint8 RGB, brighter for larger errors up to
    ``max_error`` (and the same colour beyond it; see the module doc)."""
    if not max_error > 0:
        raise ValueError(f"max_error must be positive, got {max_error}")
    first, last = ERROR_LUT_RANGE
    share = np.clip(np.asarray(errors, dtype=np.float64) / max_error, 0.0, 1.0)
    return _lookup(np.rint(first + share * (last - first)).astype(np.uint8), ERROR_COLORMAP)


def legend_bar(width: int, max_error: float, unit: str = "", height: int = 28) -> np.ndarray:
    """A (height, width, 3) legend for :func:`error_colours`: the colour ramp from 0 to ``max_error`` over
    the top half, "0" and the maximum written below it (black on white)."""
    bar = np.full((height, width, 3), 255, dtype=np.uint8)
    ramp = error_colours(np.linspace(0.0, max_error, width), max_error)
    bar[: height // 2] = ramp[None]
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.35
    label = f">= {max_error:.3g}{unit}"
    (label_w, _), _ = cv2.getTextSize(label, font, scale, 1)
    baseline = height - 3
    cv2.putText(bar, "0", (1, baseline), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, label, (max(0, width - label_w - 1), baseline), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


# ------------------------------------------------------------------------------------------ rendering


def project_points(xyz: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (N, 3) -> (u, v, z), each (N,) float64: pixel coordinates (pixel centres at integers)
    and the camera-frame depth z (points behind the camera have z <= 0 and meaningless u, v)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    cam = xyz @ camera.extrinsic[:3, :3].T + camera.extrinsic[:3, 3]
    pix = cam @ camera.intrinsic.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return pix[:, 0] / pix[:, 2], pix[:, 1] / pix[:, 2], cam[:, 2]


def _nearest_per_pixel(pixel: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Indices into ``pixel``/``depth`` of the nearest candidate of every distinct pixel (ties: the first)."""
    order = np.argsort(depth, kind="stable")
    _, first = np.unique(pixel[order], return_index=True)
    return order[first]


def render_points(
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    camera: Camera,
    size: tuple[int, int],
    point_radius: int = 1,
    background: Background = "white",
) -> np.ndarray:
    """Splat coloured points (N, 3) with colours (N, 3) uint8 (None: grey) into a (H, W, 3) uint8 image of
    ``size`` (W, H) seen by ``camera`` (K at that size); z-buffered, see the module doc."""
    width, height = size
    if point_radius < 0:
        raise ValueError(f"point_radius must be >= 0, got {point_radius}")
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    colours = np.broadcast_to(np.array(GREY, dtype=np.uint8), xyz.shape) if rgb is None else np.asarray(rgb)
    if colours.shape != xyz.shape:
        raise ValueError(f"{len(xyz)} points but colours of shape {colours.shape}")
    u, v, z = project_points(xyz, camera)
    front = np.flatnonzero((z > 0) & np.isfinite(u) & np.isfinite(v) & (np.abs(u) < 1e9) & (np.abs(v) < 1e9))
    col, row, z = np.rint(u[front]).astype(np.int64), np.rint(v[front]).astype(np.int64), z[front]
    zbuf = np.full(width * height, np.inf)
    owner = np.full(width * height, -1, dtype=np.int64)  # index into ``front``
    offsets = range(-point_radius, point_radius + 1)
    for dy in offsets:
        for dx in offsets:
            c, r = col + dx, row + dy
            inside = np.flatnonzero((c >= 0) & (c < width) & (r >= 0) & (r < height))
            pixel = r[inside] * width + c[inside]
            best = _nearest_per_pixel(pixel, z[inside])
            pixel, point = pixel[best], inside[best]
            nearer = z[point] < zbuf[pixel]
            zbuf[pixel[nearer]] = z[point[nearer]]
            owner[pixel[nearer]] = point[nearer]
    image = np.empty((width * height, 3), dtype=np.uint8)
    image[:] = BACKGROUNDS[background]
    hit = owner >= 0
    image[hit] = colours[front[owner[hit]]]
    return image.reshape(height, width, 3)


def side_by_side(panels: Sequence[np.ndarray], gap: int = 4, background: Background = "white") -> np.ndarray:
    """Panels (H_i, W_i, 3) uint8 left to right, top-aligned, ``gap`` background pixels between them."""
    if not panels:
        raise ValueError("side_by_side needs at least one panel")
    height = max(p.shape[0] for p in panels)
    fill = np.array(BACKGROUNDS[background], dtype=np.uint8)
    columns = []
    for i, panel in enumerate(panels):
        padded = np.empty((height, panel.shape[1], 3), dtype=np.uint8)
        padded[:] = fill
        padded[: panel.shape[0]] = panel
        columns.append(padded)
        if i < len(panels) - 1:
            spacer = np.empty((height, gap, 3), dtype=np.uint8)
            spacer[:] = fill
            columns.append(spacer)
    return np.concatenate(columns, axis=1)


# ------------------------------------------------------------------------------------- error clouds


def point_errors(xyz: np.ndarray, gt_xyz: np.ndarray) -> np.ndarray:
    """Distance (N,) float64 from every point to the nearest ground-truth point (cKDTree, all cores)."""
    if not len(gt_xyz):
        raise ValueError("the ground-truth cloud has no points")
    tree = cKDTree(np.asarray(gt_xyz, dtype=np.float64))
    distances, _ = tree.query(np.asarray(xyz, dtype=np.float64), k=1, workers=-1)
    return distances


@dataclass(frozen=True)
class RenderedCloud:
    """What :func:`render_cloud_files` wrote. ``error_*`` are None without a ground truth; ``max_error`` is
    the error that gets the brightest colour (world units), ``median_error`` the median point error."""

    render: Path
    error_ply: Path | None = None
    error_render: Path | None = None
    comparison: Path | None = None
    max_error: float | None = None
    median_error: float | None = None


def _nonempty_cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    cloud = read_ply(path)
    if not len(cloud):
        raise DataError(path, "the point cloud has no points")
    return cloud.xyz, cloud.rgb


def render_cloud_files(
    ply: str | Path,
    camera: Camera,
    size: tuple[int, int],
    out_png: str | Path,
    gt_ply: str | Path | None = None,
    max_error: float | None = None,
    point_radius: int = 1,
    background: Background = "white",
    unit: str = "",
) -> RenderedCloud:
    """Render the cloud ``ply`` from ``camera`` at ``size`` (W, H) into ``out_png``.

    With ``gt_ply``: also ``{stem}_error.ply`` (the cloud coloured by each point's distance to the nearest GT
    point, :func:`error_colours` up to ``max_error``; None = the 95th percentile of the errors),
    ``{stem}_error.png`` (its render) and ``{stem}_compare.png`` (GT render | prediction | error with a
    legend), all beside ``out_png`` and written atomically. ``unit`` labels the legend ("mm")."""
    out_png = Path(out_png)
    xyz, rgb = _nonempty_cloud(Path(ply))
    prediction = render_points(xyz, rgb, camera, size, point_radius, background)
    write_image(out_png, prediction)
    if gt_ply is None:
        return RenderedCloud(out_png)
    gt_xyz, gt_rgb = _nonempty_cloud(Path(gt_ply))
    errors = point_errors(xyz, gt_xyz)
    top = float(np.percentile(errors, 95)) if max_error is None else float(max_error)
    top = top if top > 0 else 1e-6  # a perfect cloud: every point gets the darkest colour
    colours = error_colours(errors, top)
    stem = out_png.with_suffix("")
    error_ply, error_png, compare_png = (Path(f"{stem}{s}") for s in ("_error.ply", "_error.png", "_compare.png"))
    write_ply(error_ply, xyz, colours)
    error_image = render_points(xyz, colours, camera, size, point_radius, background)
    write_image(error_png, error_image)
    gt_image = render_points(gt_xyz, gt_rgb, camera, size, point_radius, background)
    with_legend = np.concatenate([error_image, legend_bar(size[0], top, unit)], axis=0)
    write_image(compare_png, side_by_side([gt_image, prediction, with_legend], background=background))
    return RenderedCloud(out_png, error_ply, error_png, compare_png, top, float(np.median(errors)))
