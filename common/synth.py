"""Synthetic DTU-like multi-view scenes with exact ground truth: ``python -m common.synth --out DIR``.

The embedded default dataset for demos and tests: every stage of the project runs on it with nothing
downloaded. Each scene is a textured ground plane and backdrop with 3-6 textured boxes, spheres and
cylinders on it, seen by one camera rig (shared by all scenes, as in DTU) under several lights.

Geometry and conventions
- World units are mm, z up; the ground is z = 0, the backdrop the plane y = BACKDROP_Y facing the cameras.
  Both are finite rectangles: rays that miss every surface have depth 0 (invalid) and a dark background.
- Cameras sit on a spherical cap of radius CAP_RADIUS around LOOK_AT, in rows of equal elevation ordered
  serpentine (consecutive ids are neighbours), image up = world up. Extrinsics are world -> camera;
  K has fx = fy = 1.8 * W and the principal point (W/2, H/2); pixel centres sit at integer coordinates
  (pixel (row i, column j) is u = j, v = i). Camera matrices are rounded to what cam.txt stores, so the
  files describe exactly the cameras that rendered the images.
- Depth is the camera-frame z of the first surface hit by the ray through the pixel centre, by analytic
  ray casting in float64 (vectorised numpy, no per-pixel Python), then stored as float32. Colour is
  rendered at 2x2 samples per pixel (offsets +-0.25 px) and area-averaged, so edges are anti-aliased
  while depth stays exact at pixel centres.
- Shading: Lambertian albedo * (ambient + strength * max(0, n . l)) per light, white balance and exposure,
  then gamma, contrast, Gaussian blur and Gaussian sensor noise (no shadows).
- Scenes differ in visual style on purpose (the distribution gap SDA-MVS is about): texture family
  (:mod:`common.textures`), palette, white balance, lights, contrast, noise, blur. All drawn from the seed
  and recorded in ``synth.json``. Every random choice comes from ``numpy.random.default_rng([seed, ...])``;
  the same config gives byte-identical files.

Layout ``generic`` (per-scene, the colmap2mvsnet-like layout)::

    DIR/synth.json                         config, version, rig, per-scene style and objects (written last)
    DIR/lists/{train,val,test}.txt         scene names
    DIR/SCENE/pair.txt                     10 best sources per view (the rig's pair: same in every scene)
    DIR/SCENE/cams/{id:08d}_cam.txt        K at the image size, "DEPTH_MIN DEPTH_INTERVAL 192 DEPTH_MAX"
    DIR/SCENE/images/{id:08d}_{light}.png  8-bit RGB
    DIR/SCENE/depths/{id:08d}.pfm          GT depth at pixel centres, 0 where invalid
    DIR/SCENE/masks/{id:08d}.png           255 where depth > 0, else 0
    DIR/SCENE/gt/points.ply                GT cloud on the visible surfaces (binary, with colour)
    DIR/SCENE/gt/obs_mask.npz              evaluation bounds (see below)

Layout ``dtu`` (the DTU training layout as MVSNet/CasMVSNet distribute it)::

    DIR/synth.json, DIR/lists/{train,val,test}.txt      ("scan{N}" names, N = 1, 2, ...)
    DIR/Cameras/pair.txt
    DIR/Cameras/train/{vid:08d}_cam.txt                 K for (W/4)x(H/4), depth line "DEPTH_MIN DEPTH_INTERVAL"
    DIR/Rectified/scan{N}_train/rect_{vid+1:03d}_{light}_r5000.png
    DIR/Depths/scan{N}_train/depth_map_{vid:04d}.pfm    (W/4)x(H/4): cv2 INTER_NEAREST resize of the WxH depth
    DIR/Depths/scan{N}_train/depth_visual_{vid:04d}.png
    DIR/Depths_raw/scan{N}/depth_map_{vid:04d}.pfm      2(W+160) x 2(H+88), K_raw = 2 * (K shifted by +80, +44)
    DIR/Depths_raw/scan{N}/depth_visual_{vid:04d}.png
    DIR/scan{N}_gt/points.ply, obs_mask.npz             GT as in the generic layout

``raw[::2, ::2][44:44+H, 80:80+W]`` (CasMVSNet's nearest halving and centre crop) is bit for bit the
generic depth map: the raw map is cast on its own grid and then the generic map is written into it.
Both layouts of one config hold the same data (images, cameras, depth range, pairs, GT).

Depth range (one for the rig, as in DTU): DEPTH_MIN = floor(d_min - margin), DEPTH_INTERVAL =
(d_max + margin - DEPTH_MIN) / (191 * 1.06) rounded up to 0.01 mm, DEPTH_MAX = DEPTH_MIN + 191 * 1.06 *
DEPTH_INTERVAL, with d_min, d_max over all visible depths of all views and scenes and margin 5% of
their span (the CasMVSNet recipe reads 192 hypotheses with interval_scale 1.06).

Pairs: score(i, j) = G(angle between the two cameras seen from LOOK_AT) * (mean over scenes of the
share of view i's valid pixels whose point is visible in view j: projects inside j where j's depth agrees
within 1%); G is colmap2mvsnet's Gaussian (peak at 5 degrees, sigma 1 below, 10 above). Top 10 (or V-1).

obs_mask.npz: ``origin`` (3,) mm, ``voxel_size`` () mm, ``mask`` (X, Y, Z) bool, ``plane`` (4,).
Voxel (i, j, k) covers ``origin + [i, i+1) * voxel_size`` (and likewise in y, z): index =
floor((p - origin) / voxel_size). ``mask`` marks voxels holding valid depth points of at least 2 views,
dilated by one voxel (analogous to DTU's ObsMask). ``plane`` = (0, 0, 1, -GROUND_MARGIN): a*x+b*y+c*z+d > 0
above the ground (DTU's Plane: completeness counts GT points above it). points.ply: the union of every
view's colour-sample hits (exact surface points, 2x the image resolution), thinned to one point per cube of
``gt_spacing`` mm; colour = the surface's albedo (the texture, unlit). Sizes follow the pixel footprint f at
CAP_RADIUS (0.56 mm at 640x512, 2.26 mm at 160x128): voxel_size = ceil(2 f) mm, gt_spacing = max(0.5, f/2) mm.

Reruns: ``synth.json`` is written last; the same config again is a no-op, another config is refused
(:class:`DataError`), a folder without ``synth.json`` (an interrupted run) is written over.
"""

from __future__ import annotations

import dataclasses
import functools
import io as _io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal, Protocol

import cv2
import numpy as np
import typer
from scipy import ndimage
from tqdm import tqdm

from common.errors import DataError, refuse_bad_input
from common.io import (
    Camera,
    PairEntry,
    atomic_path,
    to_uint8,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
    write_ply,
    write_text_atomic,
)
from common.options import parse_size
from common.textures import FAMILIES, make_texture

VERSION = 1
NUM_DEPTHS = 192
INTERVAL_SCALE = 1.06
CAP_RADIUS = 650.0  # mm, camera distance to LOOK_AT
LOOK_AT = (0.0, 0.0, 60.0)  # mm
GROUND_HALF = (340.0, 360.0)  # ground rectangle: |x| <= 340, -360 <= y <= BACKDROP_Y
BACKDROP_Y = 230.0
BACKDROP_TOP = 400.0
GROUND_MARGIN = 1.0  # mm; GT points with z > this count for completeness
TEXTURE_PERIOD = 576.0  # mm; textures repeat at least this far apart
SUPERSAMPLE = 2  # colour samples per pixel along each axis
RAW_PAD = (80, 44)  # DTU's raw depth crop offsets (columns, rows) after halving
BACKGROUND = 0.015  # linear colour where no surface is hit
MAX_SOURCES = 10

Layout = Literal["generic", "dtu"]


# --------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. Sizes in pixels (multiples of 32); everything else follows from ``seed``."""

    scenes: int = 8
    views: int = 16
    lights: int = 3
    width: int = 160
    height: int = 128
    seed: int = 0
    layout: Layout = "generic"

    def __post_init__(self) -> None:
        if self.scenes < 3:
            raise ValueError(f"scenes must be >= 3 (train, val and test lists need one each), got {self.scenes}")
        if not 2 <= self.views <= 49:
            raise ValueError(f"views must be in 2..49, got {self.views}")
        if not 1 <= self.lights <= 16:
            raise ValueError(f"lights must be in 1..16, got {self.lights}")
        if self.width < 32 or self.height < 32 or self.width % 32 or self.height % 32:
            raise ValueError(f"image size must be multiples of 32, got {self.width}x{self.height}")
        if self.layout not in ("generic", "dtu"):
            raise ValueError(f"layout must be 'generic' or 'dtu', got {self.layout!r}")

    @property
    def focal(self) -> float:
        """fx = fy in pixels."""
        return 1.8 * self.width

    @property
    def texel_mm(self) -> float:
        """Texture sample spacing: one pixel's footprint at the cap radius (mm)."""
        return CAP_RADIUS / self.focal

    @property
    def texture_size(self) -> int:
        """Texels per texture side: the power of two reaching TEXTURE_PERIOD."""
        return 1 << math.ceil(math.log2(TEXTURE_PERIOD / self.texel_mm))

    @property
    def voxel_size(self) -> float:
        """obs_mask voxel edge (mm): two pixel footprints, rounded up to whole mm."""
        return float(math.ceil(2 * self.texel_mm))

    @property
    def gt_spacing(self) -> float:
        """GT point thinning cube edge (mm): half a pixel footprint, at least 0.5 mm."""
        return max(0.5, self.texel_mm / 2)


PROFILES: dict[str, SynthConfig] = {
    "demo": SynthConfig(scenes=8, views=16, lights=3, width=160, height=128),
    "test": SynthConfig(scenes=4, views=5, lights=2, width=64, height=64),
    "dtu": SynthConfig(scenes=8, views=49, lights=7, width=640, height=512),
}


# ------------------------------------------------------------------------------------------------ rig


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


# ----------------------------------------------------------------------------------------- primitives

# Every primitive: intersect(o (3,), d (3, h, w)) -> (t (h, w) with inf where missed, face (h, w) int8),
# with t the ray parameter of o + t*d; corners() -> (8, 3) bounding box for screen-space culling;
# surface(p (3, M), face (M,)) -> (normal (3, M), uv (2, M) surface coordinates in mm).


class Primitive(Protocol):
    texture: int  # index into the scene's textures
    uv_offset: tuple[float, float]  # mm, where this surface starts in its texture

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def corners(self) -> np.ndarray: ...
    def surface(self, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def _dot(v, d: np.ndarray) -> np.ndarray:
    """v . d for a constant 3-vector v and (3, ...) arrays d, skipping zero components (axis-aligned
    surfaces cost one multiply). Elementwise ufuncs only (no BLAS, whose kernels may round differently
    with alignment or threads): a sample's result never depends on the array it is part of."""
    terms = [c * d[i] for i, c in enumerate(v) if c != 0.0]
    return functools.reduce(np.add, terms) if terms else np.zeros(d.shape[1:])


def _apply(m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """m @ d for a constant (3, 3) matrix and (3, ...) arrays, elementwise like :func:`_dot`."""
    return np.stack([_dot(row, d) for row in m])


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
        t = -(np.array(self.normal) @ rel) / _dot(self.normal, d)
        su = np.array(self.axis_u) @ rel + t * _dot(self.axis_u, d)
        sv = np.array(self.axis_v) @ rel + t * _dot(self.axis_v, d)
        hit = (t > 0) & (np.abs(su) <= self.half_u) & (np.abs(sv) <= self.half_v)
        return np.where(hit, t, np.inf), np.zeros(t.shape, np.int8)

    def corners(self):
        c, u, v = np.array(self.centre), np.array(self.axis_u), np.array(self.axis_v)
        return np.array([c + a * self.half_u * u + b * self.half_v * v for a in (-1, 1) for b in (-1, 1)] * 2)

    def surface(self, p, face):
        rel = p - np.array(self.centre)[:, None]
        uv = np.stack([_dot(self.axis_u, rel) + self.half_u, _dot(self.axis_v, rel) + self.half_v])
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
        local = _apply(rot.T, p - np.array(self.centre)[:, None])
        axis = face // 2
        sign = np.where(face % 2 == 1, 1.0, -1.0)  # face 2k + 1: the +k side (entered with d_k < 0)
        normal_local = np.zeros_like(local)
        normal_local[axis, np.arange(p.shape[1])] = sign
        # in-face coordinates: the two other axes, shifted per face so faces show different texture
        a1, a2 = (axis + 1) % 3, (axis + 2) % 3
        idx = np.arange(p.shape[1])
        half = np.array(self.half)
        uv = np.stack([local[a1, idx] + half[a1] + 97.0 * face, local[a2, idx] + half[a2] + 53.0 * face])
        return _apply(rot, normal_local), uv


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


# --------------------------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Light:
    """A directional light: ``direction`` unit vector towards the light (world), Lambert ``strength``,
    ``ambient`` term."""

    direction: tuple[float, float, float]
    strength: float
    ambient: float


@dataclass(frozen=True)
class Style:
    """A scene's look. palette: linear RGB albedos; white_balance: per-channel gains (mean 1);
    exposure: linear gain; gamma, contrast: tone curve ``0.5 + contrast * (x**gamma - 0.5)``; noise_sigma:
    sensor noise std in [0, 1] units; blur_sigma: Gaussian blur in pixels (0 = none)."""

    family: str
    palette: tuple[tuple[float, float, float], ...]
    white_balance: tuple[float, float, float]
    exposure: float
    gamma: float
    contrast: float
    noise_sigma: float
    blur_sigma: float
    lights: tuple[Light, ...]


@dataclass(frozen=True)
class Scene:
    """One scene: primitives (ground, backdrop, then the objects), textures (for the ground, the backdrop
    and all objects, in that order), style; texel_mm is the textures' sample spacing."""

    index: int
    primitives: tuple[Primitive, ...]
    textures: tuple[np.ndarray, ...]
    texel_mm: float
    style: Style

    def describe(self) -> dict:
        """JSON-able record of the scene's random draws (objects and style)."""
        return {
            "style": dataclasses.asdict(self.style),
            "objects": [{"kind": type(p).__name__.lower(), **dataclasses.asdict(p)} for p in self.primitives[2:]],
        }


def _tuple(v) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


def _draw_style(rng: np.random.Generator, family: str, lights: int) -> Style:
    photo = family == "photo"
    count = int(rng.integers(3, 6))
    hue0 = rng.uniform(0, 1)
    hues = (hue0 + rng.uniform(-0.5, 0.5, count) * rng.uniform(0.1, 1.0)) % 1.0
    sat = rng.uniform(0.1, 0.5, count) if photo else rng.uniform(0.3, 0.95, count)
    val = rng.uniform(0.25, 0.95, count)
    hsv = np.stack([hues * 179, sat * 255, val * 255], axis=1).astype(np.uint8)[None]
    palette = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.float64) / 255.0
    palette = np.clip(palette, 0.04, 0.95)
    wb = rng.uniform(0.75, 1.25, 3)
    wb /= wb.mean()
    base_az, base_el = rng.uniform(-60, 60), rng.uniform(30, 70)
    strength = rng.uniform(0.6, 0.9)
    light_list = []
    for _ in range(lights):
        az = math.radians(base_az + rng.uniform(-45, 45))
        el = math.radians(float(np.clip(base_el + rng.uniform(-20, 20), 15, 85)))
        direction = (math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el))
        light_list.append(
            Light(_tuple(direction), float(strength * rng.uniform(0.6, 1.0)), float(rng.uniform(0.12, 0.35)))
        )
    # auto exposure: mean linear radiance about 0.45 (textures average ~0.85 of the palette, lambert ~0.5)
    level = 0.85 * float(np.mean(palette @ np.array([0.299, 0.587, 0.114])))
    level *= float(np.mean([lt.ambient + 0.5 * lt.strength for lt in light_list]))
    return Style(
        family=family,
        palette=tuple(_tuple(c) for c in palette),
        white_balance=_tuple(wb),
        exposure=float(rng.uniform(0.8, 1.2) * 0.45 / level),
        gamma=float(rng.uniform(0.8, 1.25)),
        contrast=float(rng.uniform(0.75, 1.25)),
        noise_sigma=float(rng.uniform(0.002, 0.015)),
        blur_sigma=float(rng.choice([0.0, rng.uniform(0.3, 0.9)])),
        lights=tuple(light_list),
    )


def _draw_objects(rng: np.random.Generator, period: float) -> list[Primitive]:
    """3-6 non-overlapping boxes, spheres and cylinders standing within 150 mm of the centre, clear of
    the backdrop (rejection sampling; gives up after 1000 draws, so crowded draws keep fewer objects)."""
    objects: list[Primitive] = []
    footprints: list[tuple[float, float, float]] = []
    target = int(rng.integers(3, 7))
    for _ in range(1000):
        if len(objects) == target:
            break
        kind = rng.choice(["box", "sphere", "cylinder"])
        size = rng.uniform(25.0, 60.0)
        reach = size * (1.5 if kind == "box" else 1.0)  # footprint radius (a box's half diagonal is < 1.42 size)
        r, phi = 150.0 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        x, y = r * math.cos(phi), r * math.sin(phi)
        offset = _tuple(rng.uniform(0, period, 2))
        crowded = any(math.hypot(x - fx, y - fy) < reach + fr + 5.0 for fx, fy, fr in footprints)
        if crowded or y + reach > BACKDROP_Y - 10.0:
            continue
        if kind == "box":
            half = (size, size * rng.uniform(0.5, 1.0), rng.uniform(20.0, 75.0))
            obj: Primitive = Box((x, y, half[2]), _tuple(half), float(rng.uniform(0, math.pi / 2)), 2, offset)
        elif kind == "sphere":
            obj = Sphere((x, y, size * rng.uniform(0.6, 1.0)), float(size), 2, offset)
        else:
            obj = Cylinder((x, y, 0.0), float(size), float(rng.uniform(40.0, 160.0)), 2, offset)
        objects.append(obj)
        footprints.append((x, y, reach))
    return objects


def _draw_family(config: SynthConfig, index: int) -> str:
    """Scene families: a seeded permutation cycled over the scenes, so any 6 consecutive scenes differ."""
    order = np.random.default_rng([config.seed, 0, 1]).permutation(len(FAMILIES))
    return FAMILIES[int(order[index % len(FAMILIES)])]


def make_scene(config: SynthConfig, index: int) -> Scene:
    """Draw scene ``index`` of the dataset (geometry, style, textures) from the config's seed."""
    rng = np.random.default_rng([config.seed, 1, index])
    style = _draw_style(rng, _draw_family(config, index), config.lights)
    period = config.texture_size * config.texel_mm
    gx, gy = GROUND_HALF
    ground = Rect(
        (0.0, (BACKDROP_Y - gy) / 2, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
        gx, (BACKDROP_Y + gy) / 2, 0, (0.0, 0.0),
    )  # fmt: skip
    backdrop = Rect(
        (0.0, BACKDROP_Y, BACKDROP_TOP / 2), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0),
        gx, BACKDROP_TOP / 2, 1, (0.0, 0.0),
    )  # fmt: skip
    primitives = (ground, backdrop, *_draw_objects(rng, period))
    palette = np.array(style.palette)
    textures = tuple(
        make_texture(style.family, config.texture_size, config.texel_mm, palette * scale,
                     np.random.default_rng([config.seed, 2, index, k]))
        for k, scale in enumerate((0.75, 0.85, 1.0))
    )  # fmt: skip
    return Scene(index, primitives, textures, config.texel_mm, style)


# ---------------------------------------------------------------------------------------- ray casting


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


# ------------------------------------------------------------------------------------------ rendering


@dataclass(frozen=True)
class SurfaceSamples:
    """The rays of a :class:`Hits` grid that hit a surface, in raster order.

    flat (M,): indices into the flattened (h, w) grid; points (3, M) float64 world mm; normals (3, M) float32
    unit outward normals; albedo (M, 3) float32 linear RGB from the textures.
    """

    flat: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray


def lookup_texture(texture: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of an (N, N, 3) texture at texel coordinates x (columns), y (rows), texel
    centres at integers; returns (M, 3) float32. (cv2.remap: weights quantised to 1/32 texel.)"""
    m, width = len(x), 1024  # remap wants maps under 32767 a side: lay the M samples out in rows
    rows = -(-m // width)
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:m], my[:m] = x, y
    out = cv2.remap(texture, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)  # fmt: skip
    return out.reshape(-1, 3)[:m]


def surface_samples(scene: Scene, hits: Hits) -> SurfaceSamples:
    """Points, normals and albedo of every hit in ``hits``, in raster order."""
    prim = hits.prim.ravel()
    flat = np.flatnonzero(prim >= 0)
    prim = prim[flat]
    points = hits.origin[:, None] + hits.t.ravel()[flat] * np.take(hits.rays.reshape(3, -1), flat, axis=1)
    face = hits.face.ravel()[flat]
    normals = np.empty(points.shape, np.float32)
    texel = np.empty((2, len(flat)))  # texture coordinates in texels
    texture_of = np.empty(len(flat), np.int8)
    for index, p in enumerate(scene.primitives):
        part = np.flatnonzero(prim == index)
        if len(part) == 0:
            continue
        normals[:, part], uv = p.surface(np.take(points, part, axis=1), face[part])
        size = scene.textures[p.texture].shape[0]
        texel[:, part] = np.mod((uv + np.array(p.uv_offset)[:, None]) / scene.texel_mm, size)
        texture_of[part] = p.texture
    albedo = np.empty((len(flat), 3), np.float32)
    for k, tex in enumerate(scene.textures):
        part = np.flatnonzero(texture_of == k)
        if len(part):
            albedo[part] = lookup_texture(tex, texel[0, part], texel[1, part])
    return SurfaceSamples(flat, points, normals, albedo)


@dataclass(frozen=True)
class ViewRender:
    """One view of one scene: images (L, H, W, 3) uint8 per light; depth (H, W) float32 (0 invalid); the
    colour samples' surface points (M, 3) float64 world mm and albedo (M, 3) uint8 (the GT's raw material)."""

    images: np.ndarray
    depth: np.ndarray
    samples: np.ndarray
    sample_colours: np.ndarray


def _tone(linear: np.ndarray, style: Style, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H, W, 3) float32 -> 8-bit image: gamma, contrast, blur, sensor noise (in place)."""
    np.clip(linear, 0.0, 1.0, out=linear)
    img = cv2.pow(linear, style.gamma)
    img *= np.float32(style.contrast)
    img += np.float32(0.5 * (1.0 - style.contrast))
    if style.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), style.blur_sigma)
    img += np.float32(style.noise_sigma) * rng.standard_normal(img.shape, dtype=np.float32)
    return to_uint8(img)


def render_view(scene: Scene, rig: Rig, view: int, noise_rng: np.random.Generator) -> ViewRender:
    """Render every light of one view (SUPERSAMPLE^2 colour samples per pixel, area-averaged), its exact
    depth at pixel centres and its colour samples' surface points."""
    s = SUPERSAMPLE
    offsets = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(rig.width)[:, None] + offsets[None, :]).ravel()
    vs = (np.arange(rig.height)[:, None] + offsets[None, :]).ravel()
    hits = cast(scene, rig, view, us, vs)
    surf = surface_samples(scene, hits)
    style = scene.style
    gain = np.float32(style.exposure) * np.array(style.white_balance, np.float32)
    samples = (len(vs), len(us))
    albedo = np.zeros((samples[0] * samples[1], 3), np.float32)
    albedo[surf.flat] = surf.albedo * gain
    albedo = albedo.reshape(*samples, 3)
    normals = np.zeros((3, samples[0] * samples[1]), np.float32)
    normals[:, surf.flat] = surf.normals
    directions = np.array([light.direction for light in style.lights], np.float32)
    lambert = np.maximum(np.stack([_dot(ld, normals) for ld in directions]), np.float32(0)).reshape(-1, *samples, 1)

    size = (rig.width, rig.height)
    unlit = cv2.resize(albedo, size, interpolation=cv2.INTER_AREA)
    background = np.where(hits.prim >= 0, np.float32(0), np.float32(BACKGROUND))
    background = cv2.resize(background, size, interpolation=cv2.INTER_AREA)[..., None]
    lit = np.empty_like(albedo)
    images = []
    for light, lam in zip(style.lights, lambert, strict=True):
        np.multiply(albedo, lam, out=lit)
        linear = cv2.resize(lit, size, interpolation=cv2.INTER_AREA)
        linear *= np.float32(light.strength)
        linear += np.float32(light.ambient) * unlit + background
        images.append(_tone(linear, style, noise_rng))
    depth = depth_map(scene, rig, view).astype(np.float32)
    return ViewRender(np.stack(images), depth, surf.points.T, to_uint8(surf.albedo))


# ------------------------------------------------------------------------------------ derived products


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


def backproject_depth(rig: Rig, view: int, depth: np.ndarray, stride: int = 1) -> np.ndarray:
    """World points (M, 3) of the valid pixels (depth > 0) on every ``stride``-th row and column."""
    rows = np.arange(0, rig.height, stride)
    cols = np.arange(0, rig.width, stride)
    origin, rays = pixel_rays(rig, view, cols.astype(np.float64), rows.astype(np.float64))
    d = depth[np.ix_(rows, cols)].astype(np.float64)
    valid = d > 0
    return (origin[:, None] + d[valid] * rays[:, valid]).T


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
            cam = _apply(e[:3, :3], pts.T) + e[:3, 3:4]
            z = cam[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                col = np.rint(k[0, 0] * cam[0] / z + k[0, 2])
                row = np.rint(k[1, 1] * cam[1] / z + k[1, 2])
            inside = (z > 0) & (col >= 0) & (col < rig.width) & (row >= 0) & (row < rig.height)
            dj = depths[j][row[inside].astype(int), col[inside].astype(int)]
            out[i, j] = np.count_nonzero(np.abs(dj - z[inside]) <= 0.01 * z[inside]) / len(pts)
    return out


def angle_weight(theta_deg: np.ndarray) -> np.ndarray:
    """colmap2mvsnet's view-selection Gaussian: peak at 5 degrees, sigma 1 below and 10 above."""
    sigma = np.where(theta_deg <= 5.0, 1.0, 10.0)
    return np.exp(-((theta_deg - 5.0) ** 2) / (2 * sigma**2))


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


def split_scenes(config: SynthConfig) -> dict[str, list[int]]:
    """Scene indices per list: about 12.5% val and 12.5% test (>= 1 each), the rest train; seeded."""
    order = np.random.default_rng([config.seed, 0, 0]).permutation(config.scenes)
    held = max(1, round(0.125 * config.scenes))
    return {
        "test": sorted(int(i) for i in order[:held]),
        "val": sorted(int(i) for i in order[held : 2 * held]),
        "train": sorted(int(i) for i in order[2 * held :]),
    }


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Write arrays as an ``.npz`` (deflated members; np.load reads it) with fixed member timestamps, so
    reruns are byte-identical (np.savez stamps the current time)."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as zf:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            buf = _io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(array), allow_pickle=False)
            zf.writestr(info, buf.getvalue())


# ---------------------------------------------------------------------------------------------- layout


class _Writer(Protocol):
    needs_raw: bool

    def scene_name(self, index: int) -> str: ...
    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None: ...
    def gt_dir(self, index: int) -> Path: ...
    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None: ...


def _mask_png(depth: np.ndarray) -> np.ndarray:
    return np.where(depth > 0, 255, 0).astype(np.uint8)


def _camera(rig: Rig, view: int, depth_range: DepthRange, four_fields: bool) -> Camera:
    if four_fields:
        return Camera(rig.extrinsics[view], rig.intrinsic, depth_range.minimum, depth_range.interval, NUM_DEPTHS,
                      depth_range.maximum)  # fmt: skip
    return Camera(rig.extrinsics[view], rig.intrinsic, depth_range.minimum, depth_range.interval)


@dataclass(frozen=True)
class GenericWriter:
    """The per-scene layout (see the module docstring)."""

    out: Path
    needs_raw: ClassVar[bool] = False

    def scene_name(self, index: int) -> str:
        return f"scene{index:03d}"

    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None:
        root = self.out / self.scene_name(index)
        for light, image in enumerate(render.images):
            write_image(root / "images" / f"{view:08d}_{light}.png", image)
        write_pfm(root / "depths" / f"{view:08d}.pfm", render.depth)
        write_image(root / "masks" / f"{view:08d}.png", _mask_png(render.depth))

    def gt_dir(self, index: int) -> Path:
        return self.out / self.scene_name(index) / "gt"

    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None:
        for index in range(scenes):
            root = self.out / self.scene_name(index)
            write_pair(root / "pair.txt", pairs)
            for view in range(len(rig)):
                write_cam(root / "cams" / f"{view:08d}_cam.txt", _camera(rig, view, depth_range, True))


@dataclass(frozen=True)
class DtuWriter:
    """The DTU training layout (see the module docstring)."""

    out: Path
    needs_raw: ClassVar[bool] = True

    def scene_name(self, index: int) -> str:
        return f"scan{index + 1}"

    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None:
        assert raw is not None
        scan = self.scene_name(index)
        for light, image in enumerate(render.images):
            write_image(self.out / "Rectified" / f"{scan}_train" / f"rect_{view + 1:03d}_{light}_r5000.png", image)
        h, w = render.depth.shape
        quarter = cv2.resize(render.depth, (w // 4, h // 4), interpolation=cv2.INTER_NEAREST)
        for folder, depth in ((self.out / "Depths" / f"{scan}_train", quarter), (self.out / "Depths_raw" / scan, raw)):
            write_pfm(folder / f"depth_map_{view:04d}.pfm", depth.astype(np.float32))
            write_image(folder / f"depth_visual_{view:04d}.png", _mask_png(depth))

    def gt_dir(self, index: int) -> Path:
        return self.out / f"{self.scene_name(index)}_gt"

    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None:
        write_pair(self.out / "Cameras" / "pair.txt", pairs)
        for view in range(len(rig)):
            cam = _camera(rig, view, depth_range, False).scaled(0.25, 0.25)
            write_cam(self.out / "Cameras" / "train" / f"{view:08d}_cam.txt", cam)


def _writer(out: Path, layout: Layout) -> GenericWriter | DtuWriter:
    return GenericWriter(out) if layout == "generic" else DtuWriter(out)


# -------------------------------------------------------------------------------------------- generate


def _stamp(config: SynthConfig) -> dict:
    return {"generator": "common.synth", "version": VERSION, "config": dataclasses.asdict(config)}


def _up_to_date(stamp_path: Path, config: SynthConfig) -> bool:
    """True if ``stamp_path`` records ``config``; False if it does not exist; DataError if it records another."""
    if not stamp_path.exists():
        return False
    try:
        record = json.loads(stamp_path.read_text())
        found = {key: record[key] for key in ("generator", "version", "config")}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(stamp_path, f"unreadable synth.json ({e}); delete the folder to regenerate") from None
    wanted = _stamp(config)
    if found == wanted:
        return True
    diff = [
        f"{key}: {found['config'].get(key)!r} there, {value!r} requested"
        for key, value in wanted["config"].items()
        if not isinstance(found["config"], dict) or found["config"].get(key) != value
    ]
    if found["version"] != VERSION or found["generator"] != wanted["generator"]:
        diff.insert(0, f"generator {found['generator']} version {found['version']} there, version {VERSION} here")
    raise DataError(
        stamp_path,
        f"holds a different synthetic dataset ({', '.join(diff)}); choose another output folder or delete this one",
    )


@dataclass(frozen=True)
class _SceneSummary:
    """What the dataset-level outputs need from one generated scene."""

    d_min: float
    d_max: float
    fractions: np.ndarray  # (V, V), see visible_fractions
    record: dict  # name, style, objects for synth.json


def _generate_scene(config: SynthConfig, rig: Rig, writer: _Writer, index: int, bar: tqdm) -> _SceneSummary:
    """Render and write every view of scene ``index``, then its GT cloud and observation mask."""
    scene = make_scene(config, index)
    bar.set_postfix_str(f"{writer.scene_name(index)} ({scene.style.family})")
    thinner = VoxelThinner(config.gt_spacing)
    observed = ObservationCounter(config.voxel_size)
    depths = []
    for view in range(config.views):
        render = render_view(scene, rig, view, np.random.default_rng([config.seed, 3, index, view]))
        raw = raw_depth_map(scene, rig, view, render.depth) if writer.needs_raw else None
        writer.write_view(index, view, render, raw)
        thinner.add(render.samples, render.sample_colours)
        observed.add(backproject_depth(rig, view, render.depth))
        depths.append(render.depth)
        bar.update()
    valid = np.concatenate([d[d > 0] for d in depths])
    if len(valid) == 0:
        raise RuntimeError(f"scene {index} is empty in every view (a bug in the rig or the scene)")
    gt = writer.gt_dir(index)
    write_ply(gt / "points.ply", *thinner.result())
    plane = np.array([0.0, 0.0, 1.0, -GROUND_MARGIN])
    write_npz(gt / "obs_mask.npz", origin=observed.origin, voxel_size=np.float64(observed.voxel_size),
              mask=observed.mask(), plane=plane)  # fmt: skip
    record = {"name": writer.scene_name(index), **scene.describe()}
    return _SceneSummary(float(valid.min()), float(valid.max()), visible_fractions(rig, depths), record)


def generate(out: Path, config: SynthConfig, progress: bool = True) -> None:
    """Write the synthetic dataset ``config`` describes into ``out`` (see the module docstring).

    ``out/synth.json`` is written last: if it exists and records the same config this is a no-op; if it
    records another config a :class:`DataError` says so and nothing is touched. A folder without it (an
    interrupted run) is written over. ``progress``: a tqdm bar over the views (stderr).
    """
    out = Path(out)
    stamp_path = out / "synth.json"
    if _up_to_date(stamp_path, config):
        return
    rig = make_rig(config)
    writer = _writer(out, config.layout)
    with tqdm(total=config.scenes * config.views, unit="view", disable=not progress, desc="synth") as bar:
        summaries = [_generate_scene(config, rig, writer, index, bar) for index in range(config.scenes)]
    d_min, d_max = min(s.d_min for s in summaries), max(s.d_max for s in summaries)
    depth_range = DepthRange.covering(d_min, d_max)
    writer.write_rig(rig, depth_range, select_pairs(rig, np.mean([s.fractions for s in summaries], axis=0)),
                     config.scenes)  # fmt: skip
    splits = split_scenes(config)
    for name, indices in splits.items():
        write_text_atomic(out / "lists" / f"{name}.txt", "".join(f"{writer.scene_name(i)}\n" for i in indices))
    split_of = {i: name for name, indices in splits.items() for i in indices}
    record = {
        **_stamp(config),
        "rig": {
            "cap_radius_mm": CAP_RADIUS,
            "look_at_mm": list(LOOK_AT),
            "depth_min": depth_range.minimum,
            "depth_interval": depth_range.interval,
            "depth_max": depth_range.maximum,
            "visible_depth_mm": [d_min, d_max],
            "texel_mm": config.texel_mm,
            "gt_spacing_mm": config.gt_spacing,
            "voxel_size_mm": config.voxel_size,
        },
        "scenes": [{**s.record, "split": split_of[i]} for i, s in enumerate(summaries)],
    }
    write_text_atomic(stamp_path, json.dumps(record, indent=1, sort_keys=True) + "\n")


# ------------------------------------------------------------------------------------------------- CLI

app = typer.Typer(add_completion=False, help="Generate synthetic DTU-like multi-view scenes with exact GT.")


def config_for(profile: str, **overrides) -> SynthConfig:
    """The profile's config with the given (non-None) fields replaced."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; expected one of {', '.join(PROFILES)}")
    return dataclasses.replace(PROFILES[profile], **{k: v for k, v in overrides.items() if v is not None})


def _profile_help() -> str:
    return "; ".join(
        f"{name}: {c.scenes} scenes x {c.views} views x {c.lights} lights at {c.width}x{c.height}"
        for name, c in PROFILES.items()
    )


@app.command()
def main(
    out: Path = typer.Option(..., help="Output folder (created; re-running with the same config is a no-op)."),
    profile: str = typer.Option("demo", help=f"Preset sizes: {_profile_help()}."),
    scenes: int | None = typer.Option(None, help="Number of scenes, >= 3 (default: the profile's)."),
    views: int | None = typer.Option(None, help="Cameras of the rig, 2..49 (default: the profile's)."),
    lights: int | None = typer.Option(None, help="Lighting conditions per view (default: the profile's)."),
    size: str | None = typer.Option(None, help="Image size WxH, multiples of 32 (default: the profile's)."),
    seed: int | None = typer.Option(None, help="Seed of every random choice (default: 0)."),
    layout: str | None = typer.Option(
        None, help="'generic' (per-scene folders) or 'dtu' (DTU training layout) (default: generic)."
    ),  # fmt: skip
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Generate synthetic DTU-like scenes (textured ground, backdrop and objects; exact depth, masks, cams,
    pairs, GT points and observation masks). Explicit options override the profile."""
    try:
        width, height = parse_size(size) if size is not None else (None, None)
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--size") from None
    with refuse_bad_input(exit_code=2):
        config = config_for(profile, scenes=scenes, views=views, lights=lights, width=width, height=height,
                            seed=seed, layout=layout)  # fmt: skip
        generate(out, config, progress=not quiet)


if __name__ == "__main__":
    app()
