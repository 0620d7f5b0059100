"""trainer.augment: range, determinism through an explicit generator, per-view parameters, identity at zero
magnitudes, geometry kept (a bright pixel stays put, blur is centred), each operation against a hand formula."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests.base import EXACT
from trainer.augment import (
    AugmentConfig,
    ViewParams,
    adjust_contrast,
    adjust_saturation,
    augment_views,
    draw_params,
    gaussian_blur,
    rotate_hue,
)

IDENTITY = AugmentConfig(
    brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, gamma=(1.0, 1.0), blur_prob=0.0, noise_std=0.0
)


def images(seed: int = 0, batch: int = 2, views: int = 3, height: int = 12, width: int = 16) -> torch.Tensor:
    return torch.rand(batch, views, 3, height, width, generator=torch.Generator().manual_seed(seed))


def test_shape_dtype_and_range():
    x = images()
    for config in (AugmentConfig(), AugmentConfig(brightness=0.9, contrast=0.9, noise_std=0.2, blur_prob=1.0)):
        out = augment_views(x, config, torch.Generator().manual_seed(1))
        assert out.shape == x.shape and out.dtype == x.dtype
        assert out.min() >= 0 and out.max() <= 1 and not torch.equal(out, x)
    double = augment_views(x.double(), AugmentConfig(), torch.Generator().manual_seed(1))
    assert double.dtype == torch.float64


def test_deterministic_for_a_seed_and_independent_of_the_global_rng():
    x = images()
    config = AugmentConfig(noise_std=0.05)
    global_state = torch.get_rng_state()
    first = augment_views(x, config, torch.Generator().manual_seed(7))
    torch.manual_seed(123)  # the global RNG must not matter
    second = augment_views(x, config, torch.Generator().manual_seed(7))
    assert torch.equal(first, second)
    assert not torch.equal(first, augment_views(x, config, torch.Generator().manual_seed(8)))
    torch.set_rng_state(global_state)
    generator = torch.Generator().manual_seed(7)
    augment_views(x, config, generator)
    resumed = torch.Generator()
    resumed.set_state(generator.get_state())  # a checkpointed state continues the same stream
    assert torch.equal(augment_views(x, config, generator), augment_views(x, config, resumed))
    assert torch.equal(torch.get_rng_state(), global_state)


def test_each_view_gets_its_own_augmentation():
    x = images(views=1).expand(2, 4, 3, 12, 16).contiguous()  # the same image in every view
    out = augment_views(x, AugmentConfig(), torch.Generator().manual_seed(2))
    flat = out.reshape(8, -1)
    for a in range(8):
        for b in range(a + 1, 8):
            assert (flat[a] - flat[b]).abs().max() > 1e-3


def test_zero_magnitudes_are_the_identity():
    x = images(3)
    torch.testing.assert_close(augment_views(x, IDENTITY, torch.Generator().manual_seed(3)), x, rtol=0, atol=1e-6)
    no_sigma = AugmentConfig(**{**vars(IDENTITY), "blur_prob": 1.0, "blur_sigma": (0.0, 0.0)})
    torch.testing.assert_close(augment_views(x, no_sigma, torch.Generator().manual_seed(3)), x, rtol=0, atol=1e-6)


def bright_pixel(height: int = 11, width: int = 13, row: int = 5, col: int = 6) -> torch.Tensor:
    x = torch.full((1, 3, 3, height, width), 0.1)
    x[..., row, col] = torch.tensor([0.9, 0.8, 0.7])  # (B, V, C) at the pixel
    return x


def test_geometry_is_unchanged_a_bright_pixel_stays_put():
    x = bright_pixel()
    jitter_gamma = AugmentConfig(blur_prob=0.0)
    blur_only = AugmentConfig(**{**vars(IDENTITY), "blur_prob": 1.0, "blur_sigma": (1.0, 1.0)})
    for config in (jitter_gamma, AugmentConfig(blur_prob=1.0), blur_only):
        out = augment_views(x, config, torch.Generator().manual_seed(4))
        luma = out.mean(2).reshape(3, -1)
        assert (luma.argmax(1) == 5 * 13 + 6).all()
    # the blur is centred: the blurred image is point-symmetric about the pixel
    window = out[..., 5 - 4 : 5 + 5, 6 - 4 : 6 + 5]
    torch.testing.assert_close(window, window.flip(-1).flip(-2), rtol=0, atol=1e-7)


def test_gaussian_blur_is_the_2d_kernel_per_pixel():
    gen = torch.Generator().manual_seed(5)
    x = torch.rand(1, 2, 3, 6, 7, generator=gen, dtype=torch.float64)
    sigma = torch.tensor([[0.7, 0.0]], dtype=torch.float64)
    radius = 3
    out = gaussian_blur(x, sigma, radius)
    torch.testing.assert_close(out[0, 1], x[0, 1])  # sigma 0: untouched
    offsets = np.arange(-radius, radius + 1)
    weights = np.exp(-(offsets[:, None] ** 2 + offsets[None, :] ** 2) / (2 * 0.7**2))
    weights /= weights.sum()
    for c in range(3):
        for i in range(6):
            for j in range(7):
                expected = sum(
                    weights[di + radius, dj + radius]
                    * x[0, 0, c, min(max(i + di, 0), 5), min(max(j + dj, 0), 6)].item()
                    for di in offsets
                    for dj in offsets
                )
                assert out[0, 0, c, i, j].item() == pytest.approx(expected, abs=1e-12)


def test_hue_rotation_turns_the_colour_wheel_about_grey():
    pixel = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).reshape(1, 1, 3, 1, 1)
    third = rotate_hue(pixel, torch.tensor([[2 * math.pi / 3]], dtype=torch.float64))
    torch.testing.assert_close(third.flatten(), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))  # red -> green
    x = images(6).double()
    angle = torch.rand(2, 3, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    out = rotate_hue(x, angle)
    torch.testing.assert_close(out.mean(2), x.mean(2))  # the grey component is kept
    torch.testing.assert_close((out - out.mean(2, keepdim=True)).norm(dim=2), (x - x.mean(2, keepdim=True)).norm(dim=2))
    torch.testing.assert_close(rotate_hue(x, torch.zeros(2, 3, dtype=torch.float64)), x, **EXACT)


def test_contrast_and_saturation_formulas():
    x = images(7).double()
    factor = torch.tensor([[0.0, 0.5, 1.5]] * 2, dtype=torch.float64)
    luma = 0.299 * x[:, :, 0] + 0.587 * x[:, :, 1] + 0.114 * x[:, :, 2]  # (B, V, H, W)
    contrast = adjust_contrast(x, factor)
    saturation = adjust_saturation(x, factor)
    for n in range(2):
        for v in range(3):
            mean = luma[n, v].mean()
            f = factor[n, v]
            torch.testing.assert_close(contrast[n, v], mean + f * (x[n, v] - mean))
            torch.testing.assert_close(saturation[n, v], luma[n, v] + f * (x[n, v] - luma[n, v]))


DRAW_CONFIG = AugmentConfig(brightness=0.3, hue=0.1, gamma=(0.7, 1.4), blur_prob=0.25, blur_sigma=(0.2, 1.5))


def drawn() -> ViewParams:
    """Parameters of 40 x 50 images under :data:`DRAW_CONFIG`, seed 8."""
    return draw_params(40, 50, DRAW_CONFIG, torch.Generator().manual_seed(8))


def test_drawn_colour_jitter_stays_in_its_ranges():
    params = drawn()
    assert params.brightness.shape == (40, 50)
    assert params.brightness.min() >= 0.7 and params.brightness.max() <= 1.3
    assert params.contrast.min() >= 0.8 and params.contrast.max() <= 1.2
    assert params.hue.abs().max() <= 2 * math.pi * 0.1


def test_drawn_gamma_is_log_uniform_in_its_range():
    params = drawn()
    assert params.gamma.min() >= 0.7 and params.gamma.max() <= 1.4
    assert abs(params.gamma.log().mean() - 0.5 * math.log(0.98)) < 0.015  # log-uniform: centred on sqrt(0.7 * 1.4)


def test_drawn_blur_has_its_probability_and_sigma_range():
    params = drawn()
    blurred = params.blur_sigma > 0
    assert 0.2 < blurred.double().mean() < 0.3
    assert params.blur_sigma[blurred].min() >= 0.2 and params.blur_sigma.max() <= 1.5


def test_no_noise_is_drawn_when_the_config_has_none():
    assert (drawn().noise_std == 0).all()


@pytest.mark.parametrize(
    "bad",
    [
        {"brightness": 1.0},
        {"hue": 0.6},
        {"gamma": (0.0, 1.0)},
        {"gamma": (1.2, 1.1)},
        {"blur_prob": 1.5},
        {"blur_sigma": (1.0, 0.5)},
        {"noise_std": -0.1},
    ],
)
def test_config_refuses_bad_magnitudes(bad):
    (name,) = bad
    with pytest.raises(ValueError, match=f"^{name} must "):
        AugmentConfig(**bad)
