"""The evaluation GT of a scene: the thinned point cloud and the observation mask (DTU's ObsMask analogue).

Both live on grids over :func:`scene_bounds` (world mm). Voxel (i, j, k) covers ``origin + [i, i+1) * size``;
points are thinned to the first in each cube of ``gt_spacing`` mm; the mask marks voxels seen by >= 2 views,
dilated by one voxel. GROUND_MARGIN is the plane offset completeness counts above.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from common.sources.synth.config import BACKDROP_TOP, BACKDROP_Y, GROUND_HALF

GROUND_MARGIN = 1.0  # mm; GT points with z > this count for completeness


def scene_bounds() -> tuple[np.ndarray, np.ndarray]:
    """World box (lo, hi) holding every surface of every scene (the ground and backdrop rectangles)."""
    gx, gy = GROUND_HALF
    return np.array([-gx, -gy, 0.0]), np.array([gx, BACKDROP_Y, BACKDROP_TOP])


class VoxelThinner:
    """Union of point sets thinned to the first point in each cube of ``spacing`` mm (stable order)."""

    def __init__(self, spacing: float) -> None:
        lo, hi = scene_bounds()
        self.origin = lo - spacing
        self.spacing = spacing
        self.dims = np.ceil((hi - lo) / spacing).astype(np.int64) + 3
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending = 0

    def _keys(self, xyz: np.ndarray) -> np.ndarray:
        idx = np.clip(np.floor((xyz - self.origin) / self.spacing).astype(np.int64), 0, self.dims - 1)
        return np.ravel_multi_index(idx.T, self.dims)

    @staticmethod
    def _first(keys: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        _, first = np.unique(keys, return_index=True)
        first.sort()
        return (keys[first], *(a[first] for a in arrays))

    def _merge(self) -> None:
        keys, xyz, rgb = (np.concatenate(a) for a in zip(*self._parts, strict=True))
        self._parts = [self._first(keys, xyz, rgb)]
        self._pending = 0

    def add(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        """Add points (M, 3) float64 with colours (M, 3) uint8."""
        part = self._first(self._keys(xyz), xyz.astype(np.float32), rgb)
        self._parts.append(part)
        self._pending += len(part[0])
        if self._pending > 4 * max(len(self._parts[0][0]), 1 << 20):
            self._merge()

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """Thinned points (N, 3) float32 and colours (N, 3) uint8."""
        if not self._parts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        self._merge()
        return self._parts[0][1], self._parts[0][2]


class ObservationCounter:
    """Counts, per voxel of the scene box, the views whose valid depth points fall in it."""

    def __init__(self, voxel_size: float) -> None:
        lo, hi = scene_bounds()
        self.origin = lo - voxel_size
        self.voxel_size = voxel_size
        self.counts = np.zeros(tuple(np.ceil((hi - lo) / voxel_size).astype(int) + 3), np.uint8)

    def add(self, points: np.ndarray) -> None:
        idx = np.floor((points - self.origin) / self.voxel_size).astype(np.int64)
        idx = np.clip(idx, 0, np.array(self.counts.shape) - 1)
        flat = np.unique(np.ravel_multi_index(idx.T, self.counts.shape))
        self.counts.reshape(-1)[flat] = np.minimum(self.counts.reshape(-1)[flat], 254) + 1

    def mask(self) -> np.ndarray:
        """Voxels seen by >= 2 views, dilated by one voxel (26-neighbourhood)."""
        return ndimage.binary_dilation(self.counts >= 2, structure=np.ones((3, 3, 3), bool))
