"""Scene primitives and their exact ray intersections: finite rectangles, yawed boxes, spheres, cylinders.

All arithmetic on ray arrays is elementwise (:func:`dot`, :func:`matvec`): a ray's result never depends on
the array it is part of, so depth at a pixel centre is the same whichever grid casts it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

# Every primitive: intersect(o (3,), d (3, h, w)) -> (t (h, w) with inf where missed, face (h, w) int8),
# with t the ray parameter of o + t*d; corners() -> (8, 3) bounding box for screen-space culling;
# surface(p (3, M), face (M,)) -> (normal (3, M), uv (2, M) surface coordinates in mm).


class Primitive(Protocol):
    texture: int  # index into the scene's textures
    uv_offset: tuple[float, float]  # mm, where this surface starts in its texture

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def corners(self) -> np.ndarray: ...
    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def dot(v, d: np.ndarray) -> np.ndarray:
    """v . d for a constant 3-vector v and (3, ...) arrays d, skipping zero components (axis-aligned
    surfaces cost one multiply). Elementwise ufuncs only (no BLAS, whose kernels may round differently
    with alignment or threads): a sample's result never depends on the array it is part of."""
    terms = [c * d[i] for i, c in enumerate(v) if c != 0.0]
    return functools.reduce(np.add, terms) if terms else np.zeros(d.shape[1:])


def matvec(m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """m @ d for a constant (3, 3) matrix and (3, ...) arrays, elementwise like :func:`dot`."""
    return np.stack([dot(row, d) for row in m])


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


@dataclass(frozen=True)
class Rect:
    """A finite plane: centre + s*axis_u + t*axis_v with |s| <= half_u, |t| <= half_v."""

    centre: tuple[float, float, float]
    normal: tuple[float, float, float]
    axis_u: tuple[float, float, float]
    axis_v: tuple[float, float, float]
    half_u: float
    half_v: float
    texture: int
    uv_offset: tuple[float, float]

    def intersect(self, o, d):
        rel = o - np.array(self.centre)
        t = -(np.array(self.normal) @ rel) / dot(self.normal, d)
        su = np.array(self.axis_u) @ rel + t * dot(self.axis_u, d)
        sv = np.array(self.axis_v) @ rel + t * dot(self.axis_v, d)
        hit = (t > 0) & (np.abs(su) <= self.half_u) & (np.abs(sv) <= self.half_v)
        return np.where(hit, t, np.inf), np.zeros(t.shape, np.int8)

    def corners(self):
        c, u, v = np.array(self.centre), np.array(self.axis_u), np.array(self.axis_v)
        return np.array([c + a * self.half_u * u + b * self.half_v * v for a in (-1, 1) for b in (-1, 1)] * 2)

    def surface(self, p, face):
        rel = p - np.array(self.centre)[:, None]
        uv = np.stack([dot(self.axis_u, rel) + self.half_u, dot(self.axis_v, rel) + self.half_v])
        return np.broadcast_to(np.array(self.normal)[:, None], p.shape), uv


@dataclass(frozen=True)
class Box:
    """A box resting anywhere, rotated by ``yaw`` (radians) about the vertical through its centre."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    texture: int
    uv_offset: tuple[float, float]

    def _rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # box -> world

    def intersect(self, o, d):
        rot = self._rotation()
        ol = rot.T @ (o - np.array(self.centre))
        t_near = np.full(d.shape[1:], -np.inf)
        t_far = np.full(d.shape[1:], np.inf)
        face = np.zeros(d.shape[1:], np.int8)
        for k in range(3):
            dk = rot[0, k] * d[0] + rot[1, k] * d[1] + rot[2, k] * d[2]
            t1 = (-self.half[k] - ol[k]) / dk
            t2 = (self.half[k] - ol[k]) / dk
            lo = np.minimum(t1, t2)
            nearer = lo > t_near
            face = np.where(nearer, np.int8(2 * k) + (dk < 0), face)
            t_near = np.where(nearer, lo, t_near)
            t_far = np.minimum(t_far, np.maximum(t1, t2))
        hit = (t_near <= t_far) & (t_near > 0)
        return np.where(hit, t_near, np.inf), face.astype(np.int8)

    def corners(self):
        h = np.array(self.half)
        local = _box_corners(-h, h)
        return local @ self._rotation().T + np.array(self.centre)

    def surface(self, p, face):
        rot = self._rotation()
        local = matvec(rot.T, p - np.array(self.centre)[:, None])
        axis = face // 2
        sign = np.where(face % 2 == 1, 1.0, -1.0)  # face 2k + 1: the +k side (entered with d_k < 0)
        normal_local = np.zeros_like(local)
        normal_local[axis, np.arange(p.shape[1])] = sign
        # in-face coordinates: the two other axes, shifted per face so faces show different texture
        a1, a2 = (axis + 1) % 3, (axis + 2) % 3
        idx = np.arange(p.shape[1])
        half = np.array(self.half)
        uv = np.stack([local[a1, idx] + half[a1] + 97.0 * face, local[a2, idx] + half[a2] + 53.0 * face])
        return matvec(rot, normal_local), uv


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float]
    radius: float
    texture: int
    uv_offset: tuple[float, float]

    def intersect(self, o, d):
        oc = o - np.array(self.centre)
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        b = oc[0] * d[0] + oc[1] * d[1] + oc[2] * d[2]
        disc = b * b - a * (oc @ oc - self.radius**2)
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        return np.where((disc >= 0) & (t > 0), t, np.inf), np.zeros(t.shape, np.int8)

    def corners(self):
        c = np.array(self.centre)
        return _box_corners(c - self.radius, c + self.radius)

    def surface(self, p, face):
        rel = p - np.array(self.centre)[:, None]
        normal = rel / self.radius
        lon = np.arctan2(rel[1], rel[0])
        lat = np.arccos(np.clip(normal[2], -1.0, 1.0))
        return normal, np.stack([self.radius * (lon + np.pi), self.radius * lat])


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on z = base[2], with a top cap (face 1; the side is face 0)."""

    base: tuple[float, float, float]
    radius: float
    height: float
    texture: int
    uv_offset: tuple[float, float]

    def intersect(self, o, d):
        bx, by, bz = self.base
        ox, oy = o[0] - bx, o[1] - by
        a = d[0] * d[0] + d[1] * d[1]
        b = ox * d[0] + oy * d[1]
        disc = b * b - a * (ox * ox + oy * oy - self.radius**2)
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        z_side = o[2] + t_side * d[2]
        side = (disc >= 0) & (t_side > 0) & (z_side >= bz) & (z_side <= bz + self.height)
        t_top = (bz + self.height - o[2]) / d[2]
        top_x, top_y = ox + t_top * d[0], oy + t_top * d[1]
        top = (t_top > 0) & (top_x * top_x + top_y * top_y <= self.radius**2)
        t_side = np.where(side, t_side, np.inf)
        t_top = np.where(top, t_top, np.inf)
        use_top = t_top < t_side
        return np.where(use_top, t_top, t_side), use_top.astype(np.int8)

    def corners(self):
        b = np.array(self.base)
        r = np.array([self.radius, self.radius, 0.0])
        return _box_corners(b - r, b + r + np.array([0, 0, self.height]))

    def surface(self, p, face):
        rel = p - np.array(self.base)[:, None]
        radial = np.stack([rel[0], rel[1], np.zeros_like(rel[0])]) / self.radius
        top = face == 1
        normal = np.where(top, np.array([0.0, 0.0, 1.0])[:, None], radial)
        angle = self.radius * (np.arctan2(rel[1], rel[0]) + np.pi)
        uv = np.where(top, np.stack([rel[0] + 300.0, rel[1] + 300.0]), np.stack([angle, rel[2]]))
        return normal, uv
