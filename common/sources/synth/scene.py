"""One scene drawn from the seed: ground, backdrop and 3-6 objects, their textures and the scene's style.

Every random choice comes from ``numpy.random.default_rng([seed, 1, index])`` (geometry and style) and
``[seed, 2, index, k]`` (texture k); the texture family cycles over a seeded permutation. The geometry
stream starts with a ``mixed`` style draw in every domain, so the objects never depend on the domain; a
named domain then draws the style it uses from its own stream ``[seed, 4, index]``, with the mixed
draw's palette size (the textures keep their pattern and change colour).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from common.sources.synth.config import BACKDROP_TOP, BACKDROP_Y, GROUND_HALF, SynthConfig
from common.sources.synth.domains import DOMAINS, Domain
from common.sources.synth.primitives import Box, Cylinder, Primitive, Rect, Sphere
from common.sources.synth.textures import FAMILIES, make_texture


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
    and all objects, in that order), style; texel_mm is the textures' sample spacing; fill: the domain's
    fixed fill lights, lit in every lighting condition (recorded with the domain, not per scene)."""

    index: int
    primitives: tuple[Primitive, ...]
    textures: tuple[np.ndarray, ...]
    texel_mm: float
    style: Style
    fill: tuple[Light, ...]

    def describe(self) -> dict:
        """JSON-able record of the scene's random draws (objects and style)."""
        return {
            "style": dataclasses.asdict(self.style),
            "objects": [{"kind": type(p).__name__.lower(), **dataclasses.asdict(p)} for p in self.primitives[2:]],
        }


def _tuple(v) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


def _light_direction(azimuth_deg: float, elevation_deg: float) -> tuple[float, float, float]:
    """Unit vector towards a light at this azimuth (0: the cameras' side, -y) and elevation (degrees)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return (math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el))


def _fill_lights(domain: Domain) -> tuple[Light, ...]:
    """The domain's fixed fill sources as lights (no ambient term of their own)."""
    return tuple(Light(_light_direction(f.azimuth, f.elevation), f.strength, 0.0) for f in domain.fill)


def _draw_style(
    domain: Domain, rng: np.random.Generator, family: str, lights: int, colours: int | None = None
) -> Style:
    """A scene's look drawn from ``domain``'s ranges (see :mod:`common.sources.synth.domains`); ``colours``: the
    palette size (default: drawn, 3-5)."""
    photo = family == "photo"
    count = int(rng.integers(3, 6)) if colours is None else colours
    hue0 = rng.uniform(*domain.hue)
    hues = (hue0 + rng.uniform(-0.5, 0.5, count) * rng.uniform(*domain.hue_spread)) % 1.0
    sat = rng.uniform(*domain.photo_saturation, count) if photo else rng.uniform(*domain.saturation, count)
    val = rng.uniform(*domain.value, count)
    hsv = np.stack([hues * 179, sat * 255, val * 255], axis=1).astype(np.uint8)[None]
    palette = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.float64) / 255.0
    palette = np.clip(palette, 0.04, 0.95)
    wb = np.array(domain.cast) * rng.uniform(1.0 - domain.cast_jitter, 1.0 + domain.cast_jitter, 3)
    wb /= wb.mean()
    base_az, base_el = rng.uniform(*domain.azimuth), rng.uniform(*domain.elevation)
    strength = rng.uniform(*domain.strength)
    light_list = []
    for _ in range(lights):
        az = base_az + rng.uniform(-domain.azimuth_jitter, domain.azimuth_jitter)
        el = float(np.clip(base_el + rng.uniform(-domain.elevation_jitter, domain.elevation_jitter), 15, 85))
        light_list.append(
            Light(
                _light_direction(az, el), float(strength * rng.uniform(0.6, 1.0)), float(rng.uniform(*domain.ambient))
            )
        )
    # auto exposure: mean linear radiance about 0.45 (textures average ~0.85 of the palette, lambert ~0.5)
    level = 0.85 * float(np.mean(palette @ np.array([0.299, 0.587, 0.114])))
    fill = sum(0.5 * f.strength for f in domain.fill)
    level *= float(np.mean([lt.ambient + 0.5 * lt.strength + fill for lt in light_list]))
    sharp, blur_low, blur_high = domain.blur
    return Style(
        family=family,
        palette=tuple(_tuple(c) for c in palette),
        white_balance=_tuple(wb),
        exposure=float(rng.uniform(*domain.exposure) * 0.45 / level),
        gamma=float(rng.uniform(*domain.gamma)),
        contrast=float(rng.uniform(*domain.contrast)),
        noise_sigma=float(rng.uniform(*domain.noise)),
        blur_sigma=float(rng.choice([sharp, rng.uniform(blur_low, blur_high)])),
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
    family = _draw_family(config, index)
    style = _draw_style(DOMAINS["mixed"], rng, family, config.lights)
    domain = DOMAINS[config.domain]
    if domain.name != "mixed":
        own = np.random.default_rng([config.seed, 4, index])
        style = _draw_style(domain, own, family, config.lights, colours=len(style.palette))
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
    return Scene(index, primitives, textures, config.texel_mm, style, _fill_lights(domain))
