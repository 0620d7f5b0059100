"""What a synthetic dataset is made of: the world every scene shares, and what varies (:class:`SynthConfig`).

World units are mm, z up (see :mod:`common.sources.synth` for the full specification). The profiles are named
configs; :func:`config_for` applies explicit overrides to one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from common.sources.synth.domains import DOMAINS

CAP_RADIUS = 650.0  # mm, camera distance to LOOK_AT
LOOK_AT = (0.0, 0.0, 60.0)  # mm
GROUND_HALF = (340.0, 360.0)  # ground rectangle: |x| <= 340, -360 <= y <= BACKDROP_Y
BACKDROP_Y = 230.0
BACKDROP_TOP = 400.0
TEXTURE_PERIOD = 576.0  # mm; textures repeat at least this far apart

# The on-disk layouts the generator writes (common.sources.synth.writers).
SynthLayout = Literal["generic", "dtu", "blendedmvs"]


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. Sizes in pixels (multiples of 32); everything else follows from ``seed``."""

    scenes: int = 8
    views: int = 16
    lights: int = 3
    width: int = 160
    height: int = 128
    seed: int = 0
    layout: SynthLayout = "generic"
    domain: str = "mixed"  # how scenes are imaged (common.sources.synth.domains); never changes the geometry

    def __post_init__(self) -> None:
        if self.scenes < 3:
            raise ValueError(f"scenes must be >= 3 (train, val and test lists need one each), got {self.scenes}")
        if not 2 <= self.views <= 49:
            raise ValueError(f"views must be in 2..49, got {self.views}")
        if not 1 <= self.lights <= 16:
            raise ValueError(f"lights must be in 1..16, got {self.lights}")
        if self.width < 32 or self.height < 32 or self.width % 32 or self.height % 32:
            raise ValueError(f"image size must be multiples of 32, got {self.width}x{self.height}")
        if self.layout not in ("generic", "dtu", "blendedmvs"):
            raise ValueError(f"layout must be 'generic', 'dtu' or 'blendedmvs', got {self.layout!r}")
        if self.layout == "blendedmvs" and self.lights != 1:
            raise ValueError(f"the blendedmvs layout has one image per view: lights must be 1, got {self.lights}")
        if self.domain not in DOMAINS:
            raise ValueError(f"unknown domain {self.domain!r}; expected one of {', '.join(DOMAINS)}")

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


def config_for(profile: str, **overrides) -> SynthConfig:
    """The profile's config with the given (non-None) fields replaced."""
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; expected one of {', '.join(PROFILES)}")
    return dataclasses.replace(PROFILES[profile], **{k: v for k, v in overrides.items() if v is not None})
