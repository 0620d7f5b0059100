"""Rays through pixels, the nearest hit per ray, exact depth maps and the back-projection of depth.

Rays are scaled so their camera-frame z is 1: the ray parameter of a hit is its depth. Depth is float64,
0 where no surface is hit; the DTU raw map is cast on its own grid (offsets RAW_PAD after halving).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.sources.synth.rig import Rig
from common.sources.synth.scene import Scene

RAW_PAD = (80, 44)  # DTU's raw depth crop offsets (columns, rows) after halving


@dataclass(frozen=True)
class Hits:
    """First hits of one camera's rays through pixel positions us (columns) x vs (rows), image pixel units.

    t: (h, w) float64 depth (camera z; inf where nothing is hit); prim: (h, w) int16 primitive index (-1
    none); face: (h, w) int8; origin (3,) camera centre; rays (3, h, w) directions with camera z = 1.
    """

    t: np.ndarray
    prim: np.ndarray
    face: np.ndarray
    origin: np.ndarray
    rays: np.ndarray


def pixel_rays(rig: Rig, view: int, us: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and world ray directions (3, len(vs), len(us)) through pixel positions (u, v),
    scaled so their camera-frame z is 1 (the ray parameter is then the depth). Elementwise arithmetic
    only, so a pixel's ray does not depend on which grid it is part of."""
    k = rig.intrinsic
    a = (np.asarray(us, np.float64) - k[0, 2]) / k[0, 0]
    b = (np.asarray(vs, np.float64) - k[1, 2]) / k[1, 1]
    r = rig.rotation_inverses[view]
    rays = r[:, 0, None, None] * a[None, None, :] + r[:, 1, None, None] * b[None, :, None] + r[:, 2, None, None]
    return rig.centres[view], rays


def _screen_slice(rig: Rig, view: int, corners: np.ndarray, us: np.ndarray, vs: np.ndarray):
    """Rows and columns of the (vs, us) grid that can see a primitive with these bounding corners."""
    e = rig.extrinsics[view]
    cam = corners @ e[:3, :3].T + e[:3, 3]
    if cam[:, 2].min() <= 1.0:
        return slice(None), slice(None)
    k = rig.intrinsic
    u = k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2]
    v = k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]
    cols = slice(np.searchsorted(us, u.min() - 1), np.searchsorted(us, u.max() + 1, side="right"))
    rows = slice(np.searchsorted(vs, v.min() - 1), np.searchsorted(vs, v.max() + 1, side="right"))
    return rows, cols


def cast(scene: Scene, rig: Rig, view: int, us: np.ndarray, vs: np.ndarray) -> Hits:
    """Ray-cast the scene through pixel positions us x vs of camera ``view`` (nearest hit per ray)."""
    origin, rays = pixel_rays(rig, view, us, vs)
    shape = rays.shape[1:]
    t = np.full(shape, np.inf)
    prim = np.full(shape, -1, np.int16)
    face = np.zeros(shape, np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        for index, p in enumerate(scene.primitives):
            rows, cols = _screen_slice(rig, view, p.corners(), us, vs)
            sub = rays[:, rows, cols]
            if sub.size == 0:
                continue
            tp, fp = p.intersect(origin, sub)
            closer = tp < t[rows, cols]
            np.copyto(t[rows, cols], tp, where=closer)
            np.copyto(prim[rows, cols], np.int16(index), where=closer)
            np.copyto(face[rows, cols], fp, where=closer)
    return Hits(t, prim, face, origin, rays)


def depth_map(scene: Scene, rig: Rig, view: int, us: np.ndarray | None = None, vs: np.ndarray | None = None):
    """Exact depth (float64, 0 where no surface) at pixel positions us x vs (default: every pixel centre)."""
    us = np.arange(rig.width, dtype=np.float64) if us is None else us
    vs = np.arange(rig.height, dtype=np.float64) if vs is None else vs
    t = cast(scene, rig, view, us, vs).t
    return np.where(np.isfinite(t), t, 0.0)


def raw_depth_map(scene: Scene, rig: Rig, view: int, depth: np.ndarray) -> np.ndarray:
    """DTU's ``Depths_raw`` map, 2(W+160) x 2(H+88): raw pixel (r, c) is image position (c/2 - 80, r/2 - 44).
    ``depth`` (the image-grid map) is written into the even rows/columns of the crop, so
    ``raw[::2, ::2][44:44+H, 80:80+W]`` equals it bit for bit by construction."""
    px, py = RAW_PAD
    us = np.arange(2 * (rig.width + 2 * px)) / 2 - px
    vs = np.arange(2 * (rig.height + 2 * py)) / 2 - py
    raw = depth_map(scene, rig, view, us, vs)
    raw[2 * py : 2 * (py + rig.height) : 2, 2 * px : 2 * (px + rig.width) : 2] = depth
    return raw


def backproject_depth(rig: Rig, view: int, depth: np.ndarray, stride: int = 1) -> np.ndarray:
    """World points (M, 3) of the valid pixels (depth > 0) on every ``stride``-th row and column."""
    rows = np.arange(0, rig.height, stride)
    cols = np.arange(0, rig.width, stride)
    origin, rays = pixel_rays(rig, view, cols.astype(np.float64), rows.astype(np.float64))
    d = depth[np.ix_(rows, cols)].astype(np.float64)
    valid = d > 0
    return (origin[:, None] + d[valid] * rays[:, valid]).T
