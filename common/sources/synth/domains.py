"""Visual domains: how a scene is imaged (lights, colour cast, exposure, tone, noise, blur, texture palette).

A :class:`Domain` holds the ranges a scene's :class:`common.sources.synth.scene.Style` is drawn from; the geometry
(objects, cameras, depth, pairs, GT points) does not depend on it. ``mixed`` is the generator's original
per-scene variety; the named domains are narrow looks a user would recognise. ``a-b`` is a uniform draw.

==================  ===============  ===============  ===============  ===============
parameter           mixed            studio           dusk             overcast
==================  ===============  ===============  ===============  ===============
hue centre          0-1 (any)        0.5-0.7 (cyan-   0-0.1 (red-or.)  0.45-0.7 (cyan-
                                     blue-violet)                      blue)
hue spread          0.1-1            0.15-0.35        0.1-0.3          0.2-0.8
saturation          0.3-0.95         0.5-0.8          0.5-0.9          0.1-0.35
 (photo family)     0.1-0.5          0.3-0.5          0.3-0.6          0.05-0.25
value               0.25-0.95        0.6-0.9          0.3-0.9          0.35-0.85
cast (R, G, B)      1, 1, 1          1, 1, 1          1.5, 1, 0.55     0.85, 1, 1.2
cast jitter         +-25%            +-3%             +-5%             +-4%
key azimuth (deg)   -60-60 +-45      -30-30 +-25      55-75 +-10       -20-20 +-10
key elevation       30-70 +-20       50-70 +-10       20-30 +-5        70-80 +-5
key strength        0.6-0.9          0.45-0.6         0.85-1           0.1-0.2
ambient             0.12-0.35        0.25-0.35        0.07-0.1         0.55-0.7
fill lights         none             2: az +-70,      none             none
                                     el 35, 0.25
exposure x auto     0.8-1.2          1.05-1.2         0.5-0.65         0.85-1
gamma               0.8-1.25         0.95-1.05        1.1-1.2          0.9-1
contrast            0.75-1.25        1-1.1            1.15-1.3         0.6-0.75
noise std           0.002-0.015      0.001-0.003      0.025-0.04       0.004-0.008
blur sigma (px)     0 or 0.3-0.9     0                0                0.6 or 0.6-1
==================  ===============  ===============  ===============  ===============

Meaning of each: palette colour k has hue ``centre + uniform(-0.5, 0.5) * spread`` (fraction of the hue
circle: 0 red, 1/3 green, 2/3 blue), saturation and value as drawn (HSV, then linear RGB). White balance:
``cast`` times ``uniform(1 - jitter, 1 + jitter)`` per channel, scaled to mean 1. Key light, one per
lighting condition: a scene-wide azimuth and elevation (degrees; azimuth 0 is the cameras' side, elevation
above the ground), each condition jittered by the +- amount, elevation clipped to 15-85; Lambert strength
(times uniform(0.6, 1) per condition) plus the ambient term. Fill lights: fixed sources lit in every
condition. Exposure: the factor times the auto exposure (mean linear radiance about 0.45). Tone: gamma,
contrast about 0.5, Gaussian blur (the sharp value or a uniform draw, even odds), Gaussian sensor noise
(std in [0, 1] units). Fields of :class:`Domain` carry these names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

Range = tuple[float, float]


@dataclass(frozen=True)
class FillLight:
    """A fixed directional source: azimuth, elevation in degrees (as the key light), Lambert strength."""

    azimuth: float
    elevation: float
    strength: float


@dataclass(frozen=True)
class Domain:
    """The ranges a scene's look is drawn from (see the module docstring for each one's meaning)."""

    name: str
    summary: str
    hue: Range
    hue_spread: Range
    saturation: Range
    photo_saturation: Range
    value: Range
    cast: tuple[float, float, float]
    cast_jitter: float
    azimuth: Range
    azimuth_jitter: float
    elevation: Range
    elevation_jitter: float
    strength: Range
    ambient: Range
    fill: tuple[FillLight, ...]
    exposure: Range
    gamma: Range
    contrast: Range
    noise: Range
    blur: tuple[float, float, float]  # (sharp, low, high)

    def describe(self) -> dict:
        """JSON-able record of the domain (synth.json)."""
        return dataclasses.asdict(self)


DOMAINS: dict[str, Domain] = {
    domain.name: domain
    for domain in (
        Domain(
            "mixed", "every scene its own look: any palette, cast, light, tone, noise and blur (the default)",
            hue=(0.0, 1.0), hue_spread=(0.1, 1.0), saturation=(0.3, 0.95), photo_saturation=(0.1, 0.5),
            value=(0.25, 0.95), cast=(1.0, 1.0, 1.0), cast_jitter=0.25,
            azimuth=(-60.0, 60.0), azimuth_jitter=45.0, elevation=(30.0, 70.0), elevation_jitter=20.0,
            strength=(0.6, 0.9), ambient=(0.12, 0.35), fill=(),
            exposure=(0.8, 1.2), gamma=(0.8, 1.25), contrast=(0.75, 1.25), noise=(0.002, 0.015),
            blur=(0.0, 0.3, 0.9),
        ),
        Domain(
            "studio", "bright and neutral: high key light, two soft fills, vivid cool palette, sharp, low noise",
            hue=(0.5, 0.7), hue_spread=(0.15, 0.35), saturation=(0.5, 0.8), photo_saturation=(0.3, 0.5),
            value=(0.6, 0.9), cast=(1.0, 1.0, 1.0), cast_jitter=0.03,
            azimuth=(-30.0, 30.0), azimuth_jitter=25.0, elevation=(50.0, 70.0), elevation_jitter=10.0,
            strength=(0.45, 0.6), ambient=(0.25, 0.35),
            fill=(FillLight(-70.0, 35.0, 0.25), FillLight(70.0, 35.0, 0.25)),
            exposure=(1.05, 1.2), gamma=(0.95, 1.05), contrast=(1.0, 1.1), noise=(0.001, 0.003),
            blur=(0.0, 0.0, 0.0),
        ),
        Domain(
            "dusk", "one low warm side light, dark, strong orange cast, warm palette, hard contrast, noisy",
            hue=(0.0, 0.1), hue_spread=(0.1, 0.3), saturation=(0.5, 0.9), photo_saturation=(0.3, 0.6),
            value=(0.3, 0.9), cast=(1.5, 1.0, 0.55), cast_jitter=0.05,
            azimuth=(55.0, 75.0), azimuth_jitter=10.0, elevation=(20.0, 30.0), elevation_jitter=5.0,
            strength=(0.85, 1.0), ambient=(0.07, 0.1), fill=(),
            exposure=(0.5, 0.65), gamma=(1.1, 1.2), contrast=(1.15, 1.3), noise=(0.025, 0.04),
            blur=(0.0, 0.0, 0.0),
        ),
        Domain(
            "overcast", "flat sky light from above, cool cast, muted palette, low contrast, slightly blurred",
            hue=(0.45, 0.7), hue_spread=(0.2, 0.8), saturation=(0.1, 0.35), photo_saturation=(0.05, 0.25),
            value=(0.35, 0.85), cast=(0.85, 1.0, 1.2), cast_jitter=0.04,
            azimuth=(-20.0, 20.0), azimuth_jitter=10.0, elevation=(70.0, 80.0), elevation_jitter=5.0,
            strength=(0.1, 0.2), ambient=(0.55, 0.7), fill=(),
            exposure=(0.85, 1.0), gamma=(0.9, 1.0), contrast=(0.6, 0.75), noise=(0.004, 0.008),
            blur=(0.6, 0.6, 1.0),
        ),
    )
}  # fmt: skip
