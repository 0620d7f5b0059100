"""The camera rig shared by every scene (as in DTU) and the depth range its cams record.

Cameras sit on a spherical cap of radius CAP_RADIUS around LOOK_AT, serpentine rows of equal elevation;
extrinsics are world -> camera (x right, y down, z forward), K has fx = fy = 1.8 * W and the principal
point (W/2, H/2), pixel centres at integer coordinates. Matrices are rounded to what cam.txt stores.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from common.data.view_selection import INTERVAL_SCALE, NUM_DEPTHS
from common.sources.synth.config import CAP_RADIUS, LOOK_AT, SynthConfig


def _as_written(m: np.ndarray) -> np.ndarray:
    """The matrix as cam.txt stores it (10 significant digits), so files and renders agree exactly."""
    return np.vectorize(lambda v: float(f"{v:.10g}"))(np.asarray(m, dtype=np.float64))


@dataclass(frozen=True)
class Rig:
    """The cameras shared by all scenes. intrinsic (3, 3) at the image size; extrinsics (V, 4, 4)
    world -> camera; centres (V, 3) and rotation inverses (V, 3, 3) derived from them."""

    intrinsic: np.ndarray
    extrinsics: np.ndarray
    width: int
    height: int

    @functools.cached_property
    def centres(self) -> np.ndarray:
        return np.stack([-np.linalg.solve(e[:3, :3], e[:3, 3]) for e in self.extrinsics])

    @functools.cached_property
    def rotation_inverses(self) -> np.ndarray:
        return np.linalg.inv(self.extrinsics[:, :3, :3])

    def __len__(self) -> int:
        return len(self.extrinsics)


def cap_positions(views: int) -> np.ndarray:
    """Camera centres (V, 3) on the spherical cap around LOOK_AT, on its -y side (facing the backdrop):
    rows of equal elevation (lowest first, 38 degrees in the middle), neighbouring cameras at most 12
    degrees apart in azimuth and elevation, serpentine order (consecutive ids are neighbours)."""
    rows = max(1, round(math.sqrt(views / 2.2)))
    counts = [views // rows + (r < views % rows) for r in range(rows)]
    el_step = min(12.0, 30.0 / (rows - 1)) if rows > 1 else 0.0
    look = np.array(LOOK_AT)
    positions = []
    for r, n in enumerate(counts):
        el = math.radians(38.0 + (r - (rows - 1) / 2) * el_step)
        az_step = min(12.0, 70.0 / (n - 1)) if n > 1 else 0.0
        order = range(n) if r % 2 == 0 else reversed(range(n))
        for k in order:
            az = math.radians((k - (n - 1) / 2) * az_step)
            offset = (math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el))
            positions.append(look + CAP_RADIUS * np.array(offset))
    return np.array(positions)


def look_at_extrinsic(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World -> camera (4, 4) for a camera at ``centre`` looking at ``target``; x right, y down (image
    rows), z forward, with world z up appearing as image up."""
    z = target - centre
    z /= np.linalg.norm(z)
    down = np.array([0.0, 0.0, -1.0])
    y = down - (down @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    e = np.eye(4)
    e[:3, :3] = np.stack([x, y, z])
    e[:3, 3] = -e[:3, :3] @ centre
    return e


def make_rig(config: SynthConfig) -> Rig:
    """The dataset's one rig (independent of the seed: DTU's robot visits the same poses in every scan)."""
    k = np.array([[config.focal, 0, config.width / 2], [0, config.focal, config.height / 2], [0, 0, 1]])
    extrinsics = [look_at_extrinsic(c, np.array(LOOK_AT)) for c in cap_positions(config.views)]
    return Rig(_as_written(k), _as_written(np.stack(extrinsics)), config.width, config.height)


@dataclass(frozen=True)
class DepthRange:
    """The rig's depth hypotheses: DEPTH_MIN, DEPTH_INTERVAL (before interval_scale), DEPTH_MAX (mm)."""

    minimum: float
    interval: float
    maximum: float

    @classmethod
    def covering(cls, d_min: float, d_max: float) -> DepthRange:
        margin = 0.05 * (d_max - d_min)
        lo = math.floor(d_min - margin)
        steps = (NUM_DEPTHS - 1) * INTERVAL_SCALE
        interval = math.ceil((d_max + margin - lo) / steps * 100) / 100
        return cls(float(lo), interval, float(f"{lo + steps * interval:.10g}"))
