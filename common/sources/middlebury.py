"""The Middlebury 2014 "Motorcycle" stereo pair that scikit-image ships (``skimage.data.stereo_motorcycle``),
written as a two-view scene of the generic layout with GT depth: real photos to test the zero-label chain on.

Facts (the skimage docstring; Scharstein et al., GCPR 2014): the pair is rectified and downsampled by 4 to
741x500; for that size the focal length is 994.978 px, the left principal point (311.193, 254.877) px, the
right one ``DOFFS`` = 31.086 px further right, the baseline 193.001 mm. Disparity d (left image, NaN/inf:
no GT) pairs left pixel x with right pixel x - d on the same row, so depth Z = f * B / (d + doffs) (mm).

Conversion (:func:`convert_middlebury`) into ``OUT/motorcycle/`` (pixel centres at integers,
:mod:`common.data.datasets`): both photos resized by one factor s (cv2.INTER_AREA) so that they cover ``size`` and
centre-cropped to it (K: rows 0, 1 times s, principal point minus the crop, :meth:`common.data.io.Camera.scaled`);
view 0 the left camera at the world origin, view 1 the right one at (B, 0, 0) mm with the same orientation
(world->camera extrinsic ``[I | (-B, 0, 0)]``). GT depth: ``depths/00000000.pfm`` from the disparity at full size,
resized by nearest neighbour; ``depths/00000001.pfm`` the left GT points splatted into the right view (z-buffered,
nearest pixel; holes 0 = no GT); ``gt/points.ply`` the left view's GT points with their colours (the GT cloud
`trainer evaluate` compares fused clouds with, e.g. at ``--tau``). Depth ranges from each view's GT
(:func:`common.data.view_selection.range_camera`), pair.txt each view the other's source (score over the left GT
points), ``lists/{train,val,test}.txt`` the scene (as ``trainer prepare`` writes photos: one pool). The scene is
built beside its final name and renamed.

``python -m common.sources.middlebury --out ROOT [--size WxH]`` runs it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import typer

from common.data.io import (
    Camera,
    PairEntry,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
    write_ply,
    write_text_atomic,
)
from common.data.view_selection import angle_score, range_camera

SCENE = "motorcycle"
FOCAL_PX = 994.978
CX_LEFT, CY = 311.193, 254.877
DOFFS_PX = 31.086  # right principal point x minus the left one
BASELINE_MM = 193.001
NATIVE_SIZE = (741, 500)  # (W, H) of skimage's pair


def depth_from_disparity(disparity: np.ndarray) -> np.ndarray:
    """float32 depth (mm) at the native size, f * B / (d + doffs); 0 where d is not finite or d + doffs <= 0."""
    d = disparity.astype(np.float64) + DOFFS_PX
    valid = np.isfinite(d) & (d > 0)
    return np.where(valid, FOCAL_PX * BASELINE_MM / np.where(valid, d, 1.0), 0.0).astype(np.float32)


def native_intrinsics() -> tuple[np.ndarray, np.ndarray]:
    """(K_left, K_right) at the native 741x500."""
    k_left = np.array([[FOCAL_PX, 0.0, CX_LEFT], [0.0, FOCAL_PX, CY], [0.0, 0.0, 1.0]])
    k_right = k_left.copy()
    k_right[0, 2] += DOFFS_PX
    return k_left, k_right


def extrinsics() -> tuple[np.ndarray, np.ndarray]:
    """World->camera (left, right): the left camera is the world frame; the right sits B mm along +x."""
    right = np.eye(4)
    right[0, 3] = -BASELINE_MM
    return np.eye(4), right


def _fit(size: tuple[int, int]) -> tuple[float, int, int]:
    """(scale, crop_x, crop_y): the smallest scale whose image covers ``size``, then a centre crop."""
    w, h = size
    scale = max(w / NATIVE_SIZE[0], h / NATIVE_SIZE[1])
    sw, sh = round(NATIVE_SIZE[0] * scale), round(NATIVE_SIZE[1] * scale)
    return scale, (sw - w) // 2, (sh - h) // 2


def _resize(image: np.ndarray, scale: float, crop: tuple[int, int], size: tuple[int, int], nearest: bool) -> np.ndarray:
    sw, sh = round(NATIVE_SIZE[0] * scale), round(NATIVE_SIZE[1] * scale)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = image if (sw, sh) == NATIVE_SIZE else cv2.resize(image, (sw, sh), interpolation=interp)
    return resized[crop[1] : crop[1] + size[1], crop[0] : crop[0] + size[0]]


def splat_depth(depth: np.ndarray, k_from: np.ndarray, k_to: np.ndarray, to_from: np.ndarray) -> np.ndarray:
    """Depth (H, W) of view ``from`` seen by view ``to`` (``to_from``: 4x4 from-camera -> to-camera): each valid
    pixel back-projected, moved, projected to its nearest pixel; the nearest depth wins; 0 where none lands."""
    h, w = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    points = np.linalg.inv(k_from) @ np.stack([u * z, v * z, z])
    moved = to_from[:3, :3] @ points + to_from[:3, 3:]
    pix = k_to @ moved
    inside = moved[2] > 0
    x = np.round(pix[0, inside] / pix[2, inside]).astype(int)
    y = np.round(pix[1, inside] / pix[2, inside]).astype(int)
    zz = moved[2, inside]
    keep = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, y[keep] * w + x[keep], zz[keep])
    return np.where(np.isfinite(out), out, 0.0).reshape(h, w).astype(np.float32)


def left_points(depth: np.ndarray, k_left: np.ndarray) -> np.ndarray:
    """(N, 3) world points (mm; the left camera's frame) of the left view's valid GT pixels, row-major order."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    return (np.linalg.inv(k_left) @ np.stack([u * z, v * z, z])).T


def convert_middlebury(out: str | Path, size: tuple[int, int] = NATIVE_SIZE) -> Path:
    """Write the pair into ``out/motorcycle`` at ``size`` (W, H) (module docstring); returns the scene folder.
    A finished scene is rewritten (it is small); the lists name the scene."""
    from skimage.data import stereo_motorcycle

    w, h = size
    if not (0 < w <= NATIVE_SIZE[0] and 0 < h <= NATIVE_SIZE[1]):
        raise ValueError(f"size {w}x{h} must lie within the native {NATIVE_SIZE[0]}x{NATIVE_SIZE[1]}")
    left, right, disparity = stereo_motorcycle()
    scale, cx, cy = _fit(size)
    k_left, k_right = native_intrinsics()
    e_left, e_right = extrinsics()
    cam = {}
    for view, k, e in ((0, k_left, e_left), (1, k_right, e_right)):
        cam[view] = Camera(e, k, 1.0, 1.0).scaled(scale, scale, cx, cy)
    depth0 = _resize(depth_from_disparity(disparity), scale, (cx, cy), size, nearest=True)
    depth1 = splat_depth(depth0, cam[0].intrinsic, cam[1].intrinsic, e_right @ np.linalg.inv(e_left))
    out = Path(out)
    folder = out / SCENE
    staging = folder.with_name(f".{SCENE}.tmp")
    shutil.rmtree(staging, ignore_errors=True)
    for view, image, depth in ((0, left, depth0), (1, right, depth1)):
        write_image(staging / "images" / f"{view:08d}.png", _resize(image, scale, (cx, cy), size, nearest=False))
        write_pfm(staging / "depths" / f"{view:08d}.pfm", depth)
        c = cam[view]
        write_cam(staging / "cams" / f"{view:08d}_cam.txt", range_camera(c.extrinsic, c.intrinsic, depth[depth > 0]))
    points = left_points(depth0, cam[0].intrinsic)
    write_ply(staging / "gt" / "points.ply", points, _resize(left, scale, (cx, cy), size, nearest=False)[depth0 > 0])
    score = angle_score(points, cam[0].center, cam[1].center)
    write_pair(staging / "pair.txt", [PairEntry(0, (1,), (score,)), PairEntry(1, (0,), (score,))])
    shutil.rmtree(folder, ignore_errors=True)
    staging.rename(folder)
    for name in ("train", "val", "test"):
        write_text_atomic(out / "lists" / f"{name}.txt", f"{SCENE}\n")
    return folder


def main(
    out: Path = typer.Option(..., help="Dataset root to write the scene into (generic layout)."),
    size: str = typer.Option(
        f"{NATIVE_SIZE[0]}x{NATIVE_SIZE[1]}", help="Image size WxH (scaled to cover it, centre-cropped)."
    ),
) -> None:
    """Write scikit-image's Middlebury Motorcycle pair as a two-view scene with GT depth (mm)."""
    from common.options import parse_size

    folder = convert_middlebury(out, parse_size(size))
    typer.echo(f"{folder}: 2 views at {size}, GT depth in mm")


if __name__ == "__main__":
    typer.run(main)
