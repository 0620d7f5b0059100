"""The whitening and colouring transform (WCT, Li et al. 2017; SDA-MVS Eq. 7) and the multi-level STM.

For content features fc (C x Nc) and style features fs (C x Ns), per batch element:

1. subtract the channel means mc, ms; covariances Cc = fc fc^T / (Nc - 1), Cs = fs fs^T / (Ns - 1);
2. Cc += content_reg * I. The reference implementations add the identity: it is a ridge that keeps the
   whitening bounded where the content has (almost) no variance, so whitening cannot blow noise up. In the
   content's eigenbasis (Cc = Ec Dc Ec^T) the whitened features then have variance d / (d + content_reg)
   instead of 1, so the output covariance is Cs^1/2 Ec diag(d / (d + r)) Ec^T Cs^1/2 rather than Cs exactly
   (Cs itself when content_reg = 0). Its size is absolute: the reference's features were on a 0-255 input
   scale, ours are on the ImageNet-normalised one (about 58x smaller, covariances ~3400x smaller), so the same
   identity regularises much more here (r ~ 3e-4 would match the reference's relative strength; the output
   covariance then ends far from the style's with r = 1: docs/method.md, "WCT"). The default stays the reference's 1;
3. symmetric eigendecompositions of the C x C matrices in float64 (``torch.linalg.eigh``); eigenvalues below
   ``eps`` are cut off: those directions are dropped (their whitening and colouring factors are 0), which
   handles rank-deficient covariances (a flat image, fewer pixels than channels);
4. whitening Wc = Ec Dc^-1/2 Ec^T, colouring Ks = Es Ds^1/2 Es^T, f_cs = Ks Wc (fc - mc) + ms;
5. blend alpha * f_cs + (1 - alpha) * fc.

The C x C algebra is float64; the C x N products (covariances and the one application of the combined
matrix ``alpha Ks Wc + (1 - alpha) I``) are float32, which is what makes the transform cheap.

:func:`stylize` runs the STM: coarse to fine over the levels (5, 4, 3, 2, 1 by default), each level encoding
the previous level's output, WCT against the style's statistics at that level, decoding. The style's
statistics come from one encoder pass (:func:`style_taps`) and serve every view of a sample. Level 0 (RGB)
is WCT on the raw pixels (3 x 3 colour covariance), no encoder/decoder.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import torch

from common.runtime.threads import intra_op_threads
from stylegen.decoder import Decoder, content_skips
from stylegen.vgg import RGB_LEVEL, Encoder

DEFAULT_EPS = 1e-5
# Ridge added to the content covariance per level (see the module docstring): the reference's identity for
# the VGG levels; none for raw RGB, whose covariance entries (~1e-2) the identity would swamp.
DEFAULT_CONTENT_REG = {0: 0.0, 1: 1.0, 2: 1.0, 3: 1.0, 4: 1.0, 5: 1.0}
DEFAULT_LEVELS = (5, 4, 3, 2, 1)


@dataclass(frozen=True)
class StyleStatistics:
    """A style's per-channel mean (B, C, 1) float32 and colouring matrix Es Ds^1/2 Es^T (B, C, C) float64.

    B is 1 for one style image (broadcast over any number of content images) or the content batch size.
    """

    mean: torch.Tensor
    colouring: torch.Tensor


def _flatten(features: torch.Tensor) -> torch.Tensor:
    """(C, N) or (B, C, H, W) -> (B, C, N), a view where the memory layout allows (channels_last does)."""
    if features.dim() == 2:
        return features.unsqueeze(0)
    if features.dim() == 4:
        return features.flatten(2)
    raise ValueError(f"WCT features are (C, N) or (B, C, H, W), got shape {tuple(features.shape)}")


def _mean_covariance(f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel means (B, C, 1) float32 and covariances (B, C, C) float64 of (B, C, N) features."""
    n = f.shape[-1]
    if n < 2:
        raise ValueError(f"WCT needs at least 2 feature positions, got {n}")
    f = f.float()
    mean = f.mean(dim=2, keepdim=True)
    centred = f - mean
    cov = torch.bmm(centred, centred.mT).double() / (n - 1)
    return mean, cov


@contextlib.contextmanager
def _one_cpu_thread(device: torch.device) -> Iterator[None]:
    """Run the block with one intra-op thread on CPU. LAPACK's threaded eigh on these small matrices is
    pathological: threads spin on matrices this small (orders of magnitude slower than one thread)."""
    with intra_op_threads(1 if device.type == "cpu" else None):
        yield


def _symmetric_power(cov: torch.Tensor, power: float, eps: float) -> torch.Tensor:
    """E diag(d^power) E^T of symmetric (B, C, C) float64 ``cov``, eigenvalues d < eps dropped (factor 0)."""
    with _one_cpu_thread(cov.device):
        d, e = torch.linalg.eigh(cov)
    keep = d >= eps
    scale = torch.where(keep, d.clamp_min(eps).pow(power), torch.zeros_like(d))
    return (e * scale.unsqueeze(-2)) @ e.mT


def style_statistics(style: torch.Tensor, eps: float = DEFAULT_EPS) -> StyleStatistics:
    """Mean and colouring matrix of style features (C, Ns) or (B, C, Hs, Ws)."""
    mean, cov = _mean_covariance(_flatten(style))
    return StyleStatistics(mean, _symmetric_power(cov, 0.5, eps))


def transfer(
    content: torch.Tensor,
    style: StyleStatistics,
    alpha: float = 1.0,
    eps: float = DEFAULT_EPS,
    content_reg: float = 1.0,
) -> torch.Tensor:
    """WCT of ``content`` (C, Nc) or (B, C, H, W) towards precomputed style statistics; same shape out.

    4-D results are channels_last in memory (what the decoders want), 2-D ones (C, Nc) transposed views.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if content_reg < 0:
        raise ValueError(f"content_reg must be >= 0, got {content_reg}")
    fc = _flatten(content)
    c = fc.shape[1]
    if style.colouring.shape[-1] != c or style.mean.shape[0] not in (1, fc.shape[0]):
        raise ValueError(
            f"style statistics of shape {tuple(style.colouring.shape)} do not fit content of shape {tuple(fc.shape)}"
        )
    mc, cov = _mean_covariance(fc)
    eye = torch.eye(c, dtype=torch.float64, device=cov.device)
    whitening = _symmetric_power(cov + content_reg * eye, -0.5, eps)
    t = style.colouring @ whitening
    matrix = (alpha * t + (1.0 - alpha) * eye).float()
    bias = alpha * (style.mean.double() - t @ mc.double())
    # (fc^T M^T + b^T)^T: the product is computed channel-minor, so a channels_last input is read in place
    # and the output comes out channels_last.
    out = torch.baddbmm(bias.float().mT, fc.float().mT, matrix.mT).mT
    return out.reshape(content.shape) if content.dim() == 2 else out.unflatten(2, content.shape[2:])


def wct(
    content: torch.Tensor,
    style: torch.Tensor,
    alpha: float = 1.0,
    eps: float = DEFAULT_EPS,
    content_reg: float = 1.0,
) -> torch.Tensor:
    """Whitening and colouring transform of ``content`` (C, Nc) or (B, C, H, W) towards ``style``
    (C, Ns) or (B', C, Hs, Ws), B' in {1, B}; returns the shape of ``content``. See the module docstring
    for the steps, ``eps`` (eigenvalue cut-off) and ``content_reg`` (ridge on the content covariance)."""
    return transfer(content, style_statistics(style, eps), alpha, eps, content_reg)


def style_taps(
    encoder: Encoder, style: torch.Tensor, levels: Iterable[int] = DEFAULT_LEVELS, eps: float = DEFAULT_EPS
) -> dict[int, StyleStatistics]:
    """Statistics of one style image (1, 3, Hs, Ws) in [0, 1] at ``levels``, from ONE encoder pass.

    Compute once per sample and pass to :func:`stylize` for every view.
    """
    with torch.inference_mode():
        feats = encoder.taps(style, levels)
        return {k: style_statistics(f, eps) for k, f in feats.items()}


def stylize(
    encoder: Encoder,
    decoders: Mapping[int, Decoder],
    content: torch.Tensor,
    style: torch.Tensor | Mapping[int, StyleStatistics],
    levels: Sequence[int] = DEFAULT_LEVELS,
    alpha: float = 1.0,
    eps: float = DEFAULT_EPS,
    content_reg: Mapping[int, float] | None = None,
) -> torch.Tensor:
    """Multi-level WCT style transfer of ``content`` (B, 3, H, W) in [0, 1]; returns (B, 3, H, W) in [0, 1].

    ``style``: an image (1, 3, Hs, Ws) or :func:`style_taps` of one (covering ``levels``). Levels run in
    the order given (coarse to fine, 5 first, by default); each encodes the previous level's output, applies
    :func:`transfer` and decodes with ``decoders[level]`` (level 0, raw RGB, needs no decoder); decoders
    that need pooling skips use the content's (:func:`stylegen.decoder.content_skips`). Intermediate
    results are not clamped (as in the reference), the final image is. ``content_reg`` per level defaults to
    ``DEFAULT_CONTENT_REG``. Runs under ``torch.inference_mode``.
    """
    regs = {**DEFAULT_CONTENT_REG, **(content_reg or {})}
    missing = [k for k in levels if k != RGB_LEVEL and k not in decoders]
    if missing:
        raise ValueError(f"no decoder for levels {missing} (have {sorted(decoders)})")
    with torch.inference_mode():
        stats = style_taps(encoder, style, levels, eps) if isinstance(style, torch.Tensor) else style
        size = (content.shape[-2], content.shape[-1])
        skips = content_skips(encoder, {k: decoders[k] for k in levels if k != RGB_LEVEL}, content)
        x = content
        for level in levels:
            if level not in stats:
                raise ValueError(f"style statistics lack level {level} (have {sorted(stats)})")
            feats = transfer(encoder.encode(x, level), stats[level], alpha, eps, regs[level])
            x = feats if level == RGB_LEVEL else decoders[level](feats, size, skips)
        return x.clamp(0.0, 1.0)
