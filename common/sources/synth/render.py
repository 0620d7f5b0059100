"""Shading one view: surface samples, texture lookup, Lambertian lights, tone curve and sensor noise.

Colour is rendered at SUPERSAMPLE x SUPERSAMPLE samples per pixel (offsets +-0.25 px) and area-averaged;
Lambertian albedo * (ambient + strength * max(0, n . l)) per light, plus the scene's fill lights in every
image (no shadows), then white balance, exposure, gamma, contrast, blur and noise. Depth stays exact at
pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.data.io import to_uint8
from common.sources.synth.primitives import dot
from common.sources.synth.raycast import Hits, cast, depth_map
from common.sources.synth.rig import Rig
from common.sources.synth.scene import Scene, Style

SUPERSAMPLE = 2  # colour samples per pixel along each axis
BACKGROUND = 0.015  # linear colour where no surface is hit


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
    directions = np.array([light.direction for light in (*style.lights, *scene.fill)], np.float32)
    lambert = np.maximum(np.stack([dot(ld, normals) for ld in directions]), np.float32(0)).reshape(-1, *samples, 1)

    size = (rig.width, rig.height)
    unlit = cv2.resize(albedo, size, interpolation=cv2.INTER_AREA)
    background = np.where(hits.prim >= 0, np.float32(0), np.float32(BACKGROUND))
    background = cv2.resize(background, size, interpolation=cv2.INTER_AREA)[..., None]
    lit = np.empty_like(albedo)
    shaded = []  # (H, W, 3) albedo * strength * lambert per light, key lights then fill lights
    for light, lam in zip((*style.lights, *scene.fill), lambert, strict=True):
        np.multiply(albedo, lam, out=lit)
        linear = cv2.resize(lit, size, interpolation=cv2.INTER_AREA)
        linear *= np.float32(light.strength)
        shaded.append(linear)
    fill = sum(shaded[len(style.lights) :], start=background)
    images = []
    for light, linear in zip(style.lights, shaded[: len(style.lights)], strict=True):
        linear += np.float32(light.ambient) * unlit + fill
        images.append(_tone(linear, style, noise_rng))
    depth = depth_map(scene, rig, view).astype(np.float32)
    return ViewRender(np.stack(images), depth, surf.points.T, to_uint8(surf.albedo))
