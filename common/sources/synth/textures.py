"""Procedural colour textures for the synthetic scenes of :mod:`common.sources.synth`.

A texture is a square float32 RGB image (N, N, 3) of linear albedo in [0, 1]; texel (row i, column j) is the
sample at surface coordinates ``(u, v) = (j, i) * texel_mm`` (mm), lookups interpolate bilinearly between
texel centres and wrap around (a period of N texels). Every family layers fine multi-octave 1/f noise over
its pattern, so all of them carry the high-frequency, non-repetitive detail that SIFT needs (a bare
checkerboard would match everywhere and nowhere).

Families (the per-scene "visual style" of the dataset, chosen on purpose to differ):
- ``photo``: photographic-like; a palette blended by smooth noise, pebble-like cells with jittered
  brightness, fabric-like oriented grain.
- ``checker``: a noise-warped grid whose cells take random palette colours (not alternating).
- ``stripes``: bands of random width and colour along a random direction, warped by noise.
- ``voronoi``: random cells with random colours and dark borders.
- ``dots``: discs of random size and colour on a noisy background.
- ``wood``: noise-warped rings with grain.

Every random choice comes from the ``numpy.random.Generator`` passed in, so a texture is a function of
(family, size, texel_mm, palette, generator state).
"""

from __future__ import annotations

import numpy as np

FAMILIES: tuple[str, ...] = ("photo", "checker", "stripes", "voronoi", "dots", "wood")


def fractal_noise(size: int, rng: np.random.Generator, beta: float, channels: int = 1) -> np.ndarray:
    """Periodic noise with power spectrum 1/f**beta (beta 0: white, 2: "pink"/natural images, 3+: smooth).

    Returns (channels, size, size) float32, each channel with zero mean and unit standard deviation.
    """
    white = rng.standard_normal((channels, size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    freq = np.hypot(fx, fy)
    freq[0, 0] = np.inf  # no DC term
    noise = np.fft.irfft2(np.fft.rfft2(white) * freq ** (-beta / 2), s=(size, size))
    noise -= noise.mean(axis=(1, 2), keepdims=True)
    noise /= noise.std(axis=(1, 2), keepdims=True) + 1e-12
    return noise.astype(np.float32)


def worley(size: int, cell: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cellular (Worley) noise from one random site per grid cell, periodic over the texture.

    ``cell`` is the approximate site spacing in texels. Returns (d1, d2, site): distances in texels to the
    nearest and second-nearest site, and the nearest site's index in [0, m*m), each (size, size).
    """
    m = max(2, round(size / cell))
    step = size / m
    jitter = rng.random((m, m, 2))
    coords = np.arange(size) + 0.5
    cy, cx = np.meshgrid(
        np.floor(coords / step).astype(np.int64), np.floor(coords / step).astype(np.int64), indexing="ij"
    )
    py, px = np.meshgrid(coords, coords, indexing="ij")
    d1 = np.full((size, size), np.inf)
    d2 = np.full((size, size), np.inf)
    site = np.zeros((size, size), dtype=np.int64)
    for oy in (-1, 0, 1):
        for ox in (-1, 0, 1):
            gy, gx = cy + oy, cx + ox
            wy, wx = gy % m, gx % m
            sy = (gy + jitter[wy, wx, 0]) * step
            sx = (gx + jitter[wy, wx, 1]) * step
            d = np.hypot(py - sy, px - sx)
            nearer = d < d1
            d2 = np.where(nearer, d1, np.minimum(d2, d))
            d1 = np.where(nearer, d, d1)
            site = np.where(nearer, wy * m + wx, site)
    return d1, d2, site


def _blend_palette(weights: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """Softly mix palette colours (K, 3) with per-texel weights (K, N, N) (softmax over K) -> (N, N, 3)."""
    w = np.exp(weights - weights.max(axis=0, keepdims=True))
    w /= w.sum(axis=0, keepdims=True)
    return sum(w[k][..., None] * palette[k] for k in range(len(palette)))


def _cell_colours(count: int, palette: np.ndarray, rng: np.random.Generator, jitter: float) -> np.ndarray:
    """A random palette colour with a brightness jitter (+-jitter) for each of ``count`` cells, (count, 3)."""
    pick = palette[rng.integers(len(palette), size=count)]
    return pick * (1.0 + jitter * rng.uniform(-1.0, 1.0, size=(count, 1)))


def _photo(size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    base = _blend_palette(3.0 * fractal_noise(size, rng, beta=3.2, channels=len(palette)), palette)
    d1, d2, site = worley(size, rng.uniform(5.0, 16.0) / texel_mm, rng)
    pebbles = 1.0 + 0.18 * rng.uniform(-1.0, 1.0, size=site.max() + 1)[site]
    crease = 1.0 - 0.35 * np.exp(-(d2 - d1) / max(0.6 / texel_mm, 0.5))
    grain = fractal_noise(size, rng, beta=1.0)[0]
    grain = np.roll(grain, 1, axis=int(rng.integers(2))) + grain  # oriented, fabric-like
    shade = pebbles * crease * (1.0 + 0.12 * grain)
    return base * shade[..., None]


def _checker(size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    cell = rng.uniform(8.0, 24.0) / texel_mm
    warp = fractal_noise(size, rng, beta=3.0, channels=2) * (0.25 * cell)
    coords = np.arange(size, dtype=np.float32)
    y = coords[:, None] + warp[0]
    x = coords[None, :] + warp[1]
    m = max(2, round(size / cell))
    idx = (np.floor(y / cell).astype(np.int64) % m) * m + np.floor(x / cell).astype(np.int64) % m
    return _cell_colours(m * m, palette, rng, 0.25)[idx]


def _stripes(size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    angle = rng.uniform(0.0, np.pi)
    coords = np.arange(size, dtype=np.float32)
    s = coords[None, :] * np.cos(angle) + coords[:, None] * np.sin(angle)
    s = s + fractal_noise(size, rng, beta=3.0)[0] * (2.0 / texel_mm)
    s -= s.min()
    widths = rng.uniform(1.5, 12.0, size=int(s.max() * texel_mm / 1.5) + 2) / texel_mm
    idx = np.searchsorted(np.cumsum(widths), s)
    return _cell_colours(len(widths) + 1, palette, rng, 0.2)[idx]


def _voronoi(size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    d1, d2, site = worley(size, rng.uniform(8.0, 28.0) / texel_mm, rng)
    colour = _cell_colours(int(site.max()) + 1, palette, rng, 0.2)[site]
    border = np.clip((d2 - d1) / max(rng.uniform(0.5, 1.5) / texel_mm, 0.5), 0.0, 1.0)
    return colour * (0.35 + 0.65 * border)[..., None]


def _dots(size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    back = _blend_palette(2.0 * fractal_noise(size, rng, beta=3.0, channels=len(palette)), palette)
    d1, _, site = worley(size, rng.uniform(6.0, 20.0) / texel_mm, rng)
    count = int(site.max()) + 1
    cell = size / np.sqrt(count)
    radius = rng.uniform(0.12, 0.45, size=count)[site] * cell
    inside = np.clip(radius - d1 + 0.5, 0.0, 1.0)[..., None]  # one-texel soft edge
    return back * (1.0 - inside) + _cell_colours(count, palette, rng, 0.2)[site] * inside


def _wood(size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    coords = np.arange(size, dtype=np.float32) * texel_mm
    cy, cx = rng.uniform(-0.5, 1.5, size=2) * size * texel_mm
    aspect = rng.uniform(0.2, 0.6)
    r = np.hypot(coords[None, :] - cx, (coords[:, None] - cy) * aspect)
    r = r + fractal_noise(size, rng, beta=3.0)[0] * rng.uniform(3.0, 10.0)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * r / rng.uniform(6.0, 20.0))
    rings = rings ** rng.uniform(0.5, 3.0)
    light, dark = palette[0], 0.6 * palette[1]
    colour = light * (1.0 - rings[..., None]) + dark * rings[..., None]
    grain = fractal_noise(size, rng, beta=1.5)[0]
    grain = (grain + np.roll(grain, 1, axis=1) + np.roll(grain, 2, axis=1)) / 3.0
    return colour * (1.0 + 0.15 * grain)[..., None]


_PATTERNS = {
    "photo": _photo,
    "checker": _checker,
    "stripes": _stripes,
    "voronoi": _voronoi,
    "dots": _dots,
    "wood": _wood,
}


def make_texture(
    family: str, size: int, texel_mm: float, palette: np.ndarray, rng: np.random.Generator, detail: float = 0.25
) -> np.ndarray:
    """A (size, size, 3) float32 texture in [0.02, 0.98] of the given family.

    ``texel_mm`` sets the physical scale of the pattern (cell sizes and stripe widths are drawn in mm);
    ``palette`` is (K, 3) linear RGB in [0, 1], K >= 2; ``detail`` is the amplitude of the fine 1/f
    brightness noise laid over every family.
    """
    if family not in _PATTERNS:
        raise ValueError(f"unknown texture family {family!r}; expected one of {', '.join(FAMILIES)}")
    palette = np.asarray(palette, dtype=np.float64).reshape(-1, 3)
    if len(palette) < 2:
        raise ValueError("a palette needs at least 2 colours")
    colour = _PATTERNS[family](size, texel_mm, palette, rng)
    fine = fractal_noise(size, rng, beta=1.6)[0]
    colour = colour * (1.0 + detail * fine)[..., None]
    return np.clip(colour, 0.02, 0.98).astype(np.float32)
