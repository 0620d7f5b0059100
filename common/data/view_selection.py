"""colmap2mvsnet's per-view depth range and view-selection score, for scenes made from sparse points
(``trainer prepare``) or from GT depth (:mod:`common.sources.gta_sfm`).

- Depth range of a view from the camera-frame depths z of the points it sees, sorted:
  DEPTH_MIN = 0.75 z[floor(0.01 n)], DEPTH_MAX = 1.25 z[floor(0.99 n)]; the cam file spreads 192 hypotheses
  over it at the generic layout's interval scale 1.06 (DEPTH_INTERVAL = span / (191 * 1.06)).
- Score of source j for reference i: over the points both see, the sum of G(theta), theta the angle
  (degrees) at the point between the rays to the two camera centres (:func:`angle_weight`: peak at 5 degrees,
  sigma 1 below and 10 above). pair.txt lists the 10 best sources with a positive score.
"""

from __future__ import annotations

import numpy as np

from common.data.io import Camera, PairEntry

NUM_DEPTHS = 192
INTERVAL_SCALE = 1.06  # the generic layout's default (common.data.layouts)
MAX_SOURCES = 10


def depth_range(depths: np.ndarray) -> tuple[float, float]:
    """(DEPTH_MIN, DEPTH_MAX) from the depths (> 0) of the points a view sees."""
    z = np.sort(np.asarray(depths, dtype=np.float64).ravel())
    if len(z) == 0:
        raise ValueError("a depth range needs at least one point")
    return 0.75 * float(z[int(len(z) * 0.01)]), 1.25 * float(z[int(len(z) * 0.99)])


def range_camera(extrinsic: np.ndarray, intrinsic: np.ndarray, depths: np.ndarray) -> Camera:
    """The view's camera with the depth range of ``depths``: ``DEPTH_MIN DEPTH_INTERVAL 192 DEPTH_MAX``."""
    lo, hi = depth_range(depths)
    return Camera(extrinsic, intrinsic, lo, (hi - lo) / ((NUM_DEPTHS - 1) * INTERVAL_SCALE), NUM_DEPTHS, hi)


def angle_weight(theta_deg: np.ndarray) -> np.ndarray:
    """colmap2mvsnet's view-selection Gaussian: peak at 5 degrees, sigma 1 below and 10 above."""
    sigma = np.where(theta_deg <= 5.0, 1.0, 10.0)
    return np.exp(-((theta_deg - 5.0) ** 2) / (2 * sigma**2))


def angle_score(points: np.ndarray, centre_i: np.ndarray, centre_j: np.ndarray) -> float:
    """Sum of G(angle at each point (N, 3) between the rays to the two camera centres)."""
    ri, rj = centre_i - points, centre_j - points
    cos = np.einsum("nk,nk->n", ri, rj) / (np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1))
    return float(angle_weight(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))).sum())


def best_sources(score: np.ndarray) -> list[PairEntry]:
    """pair.txt entries from (V, V) scores (row: reference): the best ``MAX_SOURCES`` sources with a positive
    score, best first (ties by id); the diagonal is ignored."""
    entries = []
    for i in range(len(score)):
        order = [j for j in np.argsort(-score[i], kind="stable") if j != i and score[i, j] > 0][:MAX_SOURCES]
        entries.append(PairEntry(i, tuple(int(j) for j in order), tuple(float(score[i, j]) for j in order)))
    return entries
