"""View selection: each view's best sources by baseline angle and shared visibility (pair.txt).

score(i, j) = G(angle between cameras i and j seen from LOOK_AT) * (mean over scenes of the share of view
i's valid pixels visible in view j); G is colmap2mvsnet's Gaussian. Top MAX_SOURCES (or V-1).
"""

from __future__ import annotations

import math

import numpy as np

from common.data.io import PairEntry
from common.data.view_selection import MAX_SOURCES, angle_weight
from common.sources.synth.config import LOOK_AT
from common.sources.synth.primitives import matvec
from common.sources.synth.raycast import backproject_depth
from common.sources.synth.rig import Rig


def visible_fractions(rig: Rig, depths: list[np.ndarray]) -> np.ndarray:
    """(V, V): share of view i's valid pixels (a grid of about 4096) whose point lands inside view j
    where j's depth (nearest pixel) agrees within 1% of the point's depth in j. Diagonal 0."""
    v = len(depths)
    stride = max(1, round(math.sqrt(rig.width * rig.height / 4096)))
    k = rig.intrinsic
    out = np.zeros((v, v))
    for i in range(v):
        pts = backproject_depth(rig, i, depths[i], stride)
        if len(pts) == 0:
            continue
        for j in range(v):
            if j == i:
                continue
            e = rig.extrinsics[j]
            cam = matvec(e[:3, :3], pts.T) + e[:3, 3:4]
            z = cam[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                col = np.rint(k[0, 0] * cam[0] / z + k[0, 2])
                row = np.rint(k[1, 1] * cam[1] / z + k[1, 2])
            inside = (z > 0) & (col >= 0) & (col < rig.width) & (row >= 0) & (row < rig.height)
            dj = depths[j][row[inside].astype(int), col[inside].astype(int)]
            out[i, j] = np.count_nonzero(np.abs(dj - z[inside]) <= 0.01 * z[inside]) / len(pts)
    return out


def select_pairs(rig: Rig, fractions: np.ndarray) -> list[PairEntry]:
    """Each view's best min(10, V-1) sources by angle_weight(baseline angle at LOOK_AT) * visible share."""
    rel = rig.centres - np.array(LOOK_AT)
    rel /= np.linalg.norm(rel, axis=1, keepdims=True)
    theta = np.degrees(np.arccos(np.clip(rel @ rel.T, -1.0, 1.0)))
    score = angle_weight(theta) * fractions
    count = min(MAX_SOURCES, len(rig) - 1)
    entries = []
    for i in range(len(rig)):
        order = [j for j in np.argsort(-score[i], kind="stable") if j != i][:count]
        entries.append(PairEntry(i, tuple(int(j) for j in order), tuple(float(score[i, j]) for j in order)))
    return entries
