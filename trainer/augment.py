"""Random photometric augmentation of an unlabeled sample, the perturbed copy of L_consis (paper Eq. 6).

Each view of each sample gets its own random colour jitter (brightness, contrast, saturation, a hue rotation),
gamma, Gaussian blur and optional Gaussian noise, applied in that fixed order. Every operation is
photometric and centred (pointwise, a per-image mean, or a symmetric blur kernel), so geometry, cameras and
targets stay those of the clean sample. Images are float (B, V, 3, H, W) in [0, 1], RGB; the output has the
same shape, dtype and device, clamped to [0, 1].

Randomness comes only from the ``torch.Generator`` passed in (never the global RNG): parameters (a few
scalars per view) and the noise field are drawn on the generator's device and moved to the images' device.
A CPU generator therefore gives the same augmentation on every device and its state
(``generator.get_state()``) can be checkpointed; a CUDA generator on the images' device avoids moving a
noise field from the host. Draws per call: one (B, V, 8) uniform block, then (B, V, 3, H, W) normals if
``noise_std > 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

GREY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma, as torchvision's rgb_to_grayscale


@dataclass(frozen=True)
class AugmentConfig:
    """Magnitudes of the random augmentation; all zero (and gamma (1, 1)) is the identity.

    brightness, contrast, saturation: a factor drawn uniformly from [1 - m, 1 + m] (m in [0, 1)).
    hue: a rotation of the colour about the grey axis by a uniform angle in [-hue, hue] turns (hue <= 0.5).
    gamma: exponent range (low, high), drawn log-uniformly (0.8-1.25 is symmetric about 1).
    blur_prob, blur_sigma: with probability blur_prob, a Gaussian blur of sigma drawn uniformly from
    blur_sigma (px, low, high), kernel radius ceil(3 * high), replicate-padded.
    noise_std: additive Gaussian noise of a std drawn uniformly from [0, noise_std] (0 = off, the default).
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    gamma: tuple[float, float] = (0.8, 1.25)
    blur_prob: float = 0.5
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must lie in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"hue must lie in [0, 0.5] turns, got {self.hue}")
        if not 0.0 < self.gamma[0] <= self.gamma[1]:
            raise ValueError(f"gamma must be a range 0 < low <= high, got {self.gamma}")
        if not 0.0 <= self.blur_prob <= 1.0:
            raise ValueError(f"blur_prob must lie in [0, 1], got {self.blur_prob}")
        if not 0.0 <= self.blur_sigma[0] <= self.blur_sigma[1]:
            raise ValueError(f"blur_sigma must be a range 0 <= low <= high, got {self.blur_sigma}")
        if self.noise_std < 0.0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")


@dataclass(frozen=True)
class ViewParams:
    """Per-view parameters, each (B, V): multiplicative factors, hue angle (radians), gamma exponent, blur
    sigma (px, 0 = no blur) and noise std."""

    brightness: torch.Tensor
    contrast: torch.Tensor
    saturation: torch.Tensor
    hue: torch.Tensor
    gamma: torch.Tensor
    blur_sigma: torch.Tensor
    noise_std: torch.Tensor

    def to(self, device: torch.device) -> ViewParams:
        """The same parameters on ``device``."""
        return ViewParams(**{name: value.to(device) for name, value in vars(self).items()})


def draw_params(batch: int, views: int, config: AugmentConfig, generator: torch.Generator) -> ViewParams:
    """Draw the parameters of every view from ``generator`` (one (B, V, 8) uniform block on its device)."""
    u = torch.rand((batch, views, 8), generator=generator, device=generator.device, dtype=torch.float64)

    def symmetric(column: int, magnitude: float) -> torch.Tensor:
        return 1.0 + magnitude * (2.0 * u[..., column] - 1.0)

    log_low, log_high = math.log(config.gamma[0]), math.log(config.gamma[1])
    sigma_low, sigma_high = config.blur_sigma
    blurred = u[..., 5] < config.blur_prob
    return ViewParams(
        brightness=symmetric(0, config.brightness),
        contrast=symmetric(1, config.contrast),
        saturation=symmetric(2, config.saturation),
        hue=2.0 * math.pi * config.hue * (2.0 * u[..., 3] - 1.0),
        gamma=torch.exp(log_low + (log_high - log_low) * u[..., 4]),
        blur_sigma=torch.where(blurred, sigma_low + (sigma_high - sigma_low) * u[..., 6], torch.zeros_like(u[..., 6])),
        noise_std=config.noise_std * u[..., 7],
    )


def per_view(values: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
    """(B, V) parameters -> (B, V, 1, 1, 1) in the images' dtype, for broadcasting over (B, V, 3, H, W)."""
    return values.to(images.dtype)[..., None, None, None]


def grey(images: torch.Tensor) -> torch.Tensor:
    """Luma (B, V, 1, H, W) of RGB images (B, V, 3, H, W), BT.601 weights."""
    weights = torch.tensor(GREY_WEIGHTS, dtype=images.dtype, device=images.device)
    return torch.einsum("bvchw,c->bvhw", images, weights).unsqueeze(2)


def adjust_brightness(images: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Multiply each view by its factor (B, V)."""
    return images * per_view(factor, images)


def adjust_contrast(images: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Scale each view's deviation from its mean luma (one scalar per view) by its factor (B, V)."""
    mean = grey(images).mean(dim=(2, 3, 4), keepdim=True)
    return mean + per_view(factor, images) * (images - mean)


def adjust_saturation(images: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Scale each pixel's deviation from its own luma by the view's factor (B, V) (0 = greyscale)."""
    luma = grey(images)
    return luma + per_view(factor, images) * (images - luma)


def rotate_hue(images: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate each pixel's RGB vector about the grey axis (1, 1, 1) by the view's angle (B, V) in radians
    (Rodrigues), a cheap hue shift that keeps the channel mean; angle 0 is the identity matrix."""
    axis = torch.full((3,), 1.0 / math.sqrt(3.0), dtype=torch.float64, device=angle.device)
    cross = torch.tensor([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]], dtype=torch.float64)
    cross = cross.to(angle.device) / math.sqrt(3.0)
    cos, sin = torch.cos(angle)[..., None, None], torch.sin(angle)[..., None, None]
    eye = torch.eye(3, dtype=torch.float64, device=angle.device)
    rotation = cos * eye + sin * cross + (1 - cos) * torch.outer(axis, axis)  # (B, V, 3, 3)
    return torch.einsum("bvij,bvjhw->bvihw", rotation.to(images.dtype), images)


def adjust_gamma(images: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """``images ** gamma`` per view (B, V); images must already lie in [0, 1]."""
    return images.pow(per_view(gamma, images))


def gaussian_kernels(sigma: torch.Tensor, radius: int) -> torch.Tensor:
    """Normalised 1-D Gaussian kernels (N, 2 * radius + 1) for sigmas (N,) in px; sigma 0 gives the delta."""
    offsets = torch.arange(-radius, radius + 1, dtype=sigma.dtype, device=sigma.device)
    safe = sigma.clamp(min=1e-6)[:, None]  # a tiny sigma puts all weight on the centre tap
    weights = torch.exp(-0.5 * (offsets / safe) ** 2)
    return weights / weights.sum(dim=1, keepdim=True)


def gaussian_blur(images: torch.Tensor, sigma: torch.Tensor, radius: int) -> torch.Tensor:
    """Separable Gaussian blur of each view with its own sigma (B, V) in px (0 = unchanged), kernel radius
    ``radius`` px, replicate padding; the kernel is symmetric, so the image does not move."""
    b, v, c, h, w = images.shape
    kernels = gaussian_kernels(sigma.reshape(-1).to(images.dtype), radius).repeat_interleave(c, dim=0)
    x = images.reshape(1, b * v * c, h, w)
    x = F.conv2d(F.pad(x, (radius, radius, 0, 0), mode="replicate"), kernels[:, None, None, :], groups=b * v * c)
    x = F.conv2d(F.pad(x, (0, 0, radius, radius), mode="replicate"), kernels[:, None, :, None], groups=b * v * c)
    return x.reshape(b, v, c, h, w)


def augment_views(images: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """Randomly augment every view of images (B, V, 3, H, W) in [0, 1] (see module doc): jitter, clamp,
    gamma, blur, noise, clamp. Returns a new tensor of the same shape, dtype and device, in [0, 1]."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"expected images (B, V, 3, H, W), got {tuple(images.shape)}")
    b, v = images.shape[:2]
    params = draw_params(b, v, config, generator).to(images.device)
    x = adjust_brightness(images, params.brightness)
    x = adjust_contrast(x, params.contrast)
    x = adjust_saturation(x, params.saturation)
    x = rotate_hue(x, params.hue).clamp(0.0, 1.0)
    x = adjust_gamma(x, params.gamma)
    radius = math.ceil(3.0 * config.blur_sigma[1])
    if config.blur_prob > 0 and radius > 0:
        x = gaussian_blur(x, params.blur_sigma, radius)
    if config.noise_std > 0:
        noise = torch.randn(images.shape, generator=generator, device=generator.device, dtype=images.dtype)
        x = x + per_view(params.noise_std, x) * noise.to(images.device)
    return x.clamp(0.0, 1.0)
