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

:func:`stylize` runs the STM in one of two shapes (:data:`STM_SHAPES`):

- "cascade" (Li et al. 2017, this function's default): coarse to fine over the levels (5, 4, 3, 2, 1 by default), each level
  encoding the previous level's output, WCT against the style's statistics at that level, decoding with that
  level's decoder. The style's statistics come from one encoder pass (:func:`style_taps`);
- "progressive" (WCT2, Yoo et al. 2019; fit-spn's default, so render's): ONE encoder-decoder pass with the deepest level's decoder, WCT at every
  level of the set at the three places WCT2 transfers by default: in the encoder (relu{k}_1, before the next
  block runs on it), on the pooling skips (each Haar band of the pool entering block k, wavelet decoders only:
  max-pool indices are positions, not features) and in the decoder (the relu{k}_1-like output of stage k+1,
  against the style's own decoded features there, as WCT2 does). Its statistics: :func:`progressive_style`.

Either serves every view of a sample from one computation of the style's statistics. Level 0 (RGB) is WCT on
the raw pixels (3 x 3 colour covariance), no encoder/decoder (cascade only).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import torch

from common.runtime.threads import intra_op_threads
from stylegen.decoder import Decoder, content_skips
from stylegen.vgg import RGB_LEVEL, Encoder, PoolSkips

DEFAULT_EPS = 1e-5
# Ridge added to the content covariance per level (see the module docstring): the reference's identity for
# the VGG levels; none for raw RGB, whose covariance entries (~1e-2) the identity would swamp.
DEFAULT_CONTENT_REG = {0: 0.0, 1: 1.0, 2: 1.0, 3: 1.0, 4: 1.0, 5: 1.0}
DEFAULT_LEVELS = (5, 4, 3, 2, 1)
STMShape = Literal["cascade", "progressive"]
STM_SHAPES: tuple[STMShape, ...] = get_args(STMShape)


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


@dataclass(frozen=True)
class ProgressiveStyle:
    """What progressive stylisation needs of one style image, by level k of the set: the statistics of its
    encoder features relu{k}_1 (``encoder``), of its own decoded relu{k}_1-like features below the deepest level
    (``decoder``: the style through the deepest decoder, untransformed) and of the three Haar bands (LH, HL, HH)
    of the pool entering block k >= 2 (``bands``; empty unless the decoder is a wavelet one)."""

    encoder: dict[int, StyleStatistics]
    decoder: dict[int, StyleStatistics]
    bands: dict[int, tuple[StyleStatistics, StyleStatistics, StyleStatistics]]


def check_shape(shape: str) -> STMShape:
    """``shape`` if it is one of :data:`STM_SHAPES`, else ValueError naming them."""
    if shape not in STM_SHAPES:
        raise ValueError(f"the STM shape must be one of {STM_SHAPES}, not {shape!r}")
    return shape  # type: ignore[return-value]


def check_shape_levels(shape: STMShape, levels: Sequence[int]) -> None:
    """ValueError unless the STM can run ``levels`` in ``shape``: progressive runs on VGG levels 1..5 only (RGB
    WCT has no encoder block to transform within)."""
    if shape == "progressive" and (not levels or RGB_LEVEL in levels):
        raise ValueError(f"the progressive STM runs on VGG levels 1..5, not {list(levels)} (rgb: use the cascade)")


def _progressive_levels(decoders: Mapping[int, Decoder], levels: Sequence[int]) -> tuple[Decoder, set[int]]:
    """The deepest level's decoder and the level set of a progressive pass; ValueError for RGB or a missing one."""
    check_shape_levels("progressive", levels)
    deepest = max(levels)
    if deepest not in decoders:
        raise ValueError(f"no decoder for level {deepest} (have {sorted(decoders)})")
    return decoders[deepest], set(levels)


def progressive_style(
    encoder: Encoder,
    decoders: Mapping[int, Decoder],
    style: torch.Tensor,
    levels: Sequence[int] = DEFAULT_LEVELS,
    eps: float = DEFAULT_EPS,
) -> ProgressiveStyle:
    """:class:`ProgressiveStyle` of one style image (1, 3, Hs, Ws) in [0, 1] for the deepest of ``levels``'
    decoders, from one encoder and one decoder pass."""
    decoder, wanted = _progressive_levels(decoders, levels)
    size = (style.shape[-2], style.shape[-1])
    with torch.inference_mode():
        skips: PoolSkips | None = {} if decoder.needs_skips else None
        x, enc = style, {}
        for k in range(1, decoder.level + 1):
            x = encoder.block(x, k, skips)
            if k in wanted:
                enc[k] = style_statistics(x, eps)
        bands = {}
        if decoder.kind == "wavelet" and skips is not None:
            bands = {j: tuple(style_statistics(b, eps) for b in skips[j]) for j in skips if j in wanted}
        dec = {}
        for j in range(decoder.level, 1, -1):
            x = decoder.stage(x, j, size, skips)
            if j - 1 in wanted:
                dec[j - 1] = style_statistics(x, eps)
    return ProgressiveStyle(enc, dec, bands)  # type: ignore[arg-type]


def _stylize_progressive(
    encoder: Encoder,
    decoders: Mapping[int, Decoder],
    content: torch.Tensor,
    style: ProgressiveStyle,
    levels: Sequence[int],
    alpha: float,
    eps: float,
    regs: Mapping[int, float],
) -> torch.Tensor:
    """The "progressive" shape of :func:`stylize` (module docstring), unclamped."""
    decoder, wanted = _progressive_levels(decoders, levels)
    size = (content.shape[-2], content.shape[-1])
    skips: PoolSkips | None = {} if decoder.needs_skips else None
    x = content
    for k in range(1, decoder.level + 1):
        x = encoder.block(x, k, skips)
        if k in wanted:
            x = transfer(x, style.encoder[k], alpha, eps, regs[k])
    if skips is not None:
        for j, stats in style.bands.items():  # the bands live in level j-1's channel space
            skips[j] = torch.stack(
                [transfer(b, s, alpha, eps, regs[j - 1]) for b, s in zip(skips[j], stats, strict=True)]
            )
    for j in range(decoder.level, 1, -1):
        if j in style.decoder:
            x = transfer(x, style.decoder[j], alpha, eps, regs[j])
        x = decoder.stage(x, j, size, skips)
    if 1 in style.decoder:
        x = transfer(x, style.decoder[1], alpha, eps, regs[1])
    return decoder.output_conv(x)


def stylize(
    encoder: Encoder,
    decoders: Mapping[int, Decoder],
    content: torch.Tensor,
    style: torch.Tensor | Mapping[int, StyleStatistics] | ProgressiveStyle,
    levels: Sequence[int] = DEFAULT_LEVELS,
    alpha: float = 1.0,
    eps: float = DEFAULT_EPS,
    content_reg: Mapping[int, float] | None = None,
    shape: STMShape = "cascade",
) -> torch.Tensor:
    """Multi-level WCT style transfer of ``content`` (B, 3, H, W) in [0, 1]; returns (B, 3, H, W) in [0, 1].

    ``shape`` "cascade": ``style`` is an image (1, 3, Hs, Ws) or :func:`style_taps` of one (covering
    ``levels``). Levels run in the order given (coarse to fine, 5 first, by default); each encodes the previous
    level's output, applies :func:`transfer` and decodes with ``decoders[level]`` (level 0, raw RGB, needs no
    decoder); decoders that need pooling skips use the content's (:func:`stylegen.decoder.content_skips`).
    ``shape`` "progressive": ``style`` is an image or :func:`progressive_style` of one; one pass with the
    deepest level's decoder (module docstring). Intermediate results are not clamped (as in the reference),
    the final image is. ``content_reg`` per level defaults to ``DEFAULT_CONTENT_REG``. Runs under
    ``torch.inference_mode``.
    """
    regs = {**DEFAULT_CONTENT_REG, **(content_reg or {})}
    if check_shape(shape) == "progressive":
        with torch.inference_mode():
            if isinstance(style, torch.Tensor):
                style = progressive_style(encoder, decoders, style, levels, eps)
            if not isinstance(style, ProgressiveStyle):
                raise ValueError("progressive stylisation needs a style image or progressive_style() of one")
            return _stylize_progressive(encoder, decoders, content, style, levels, alpha, eps, regs).clamp(0.0, 1.0)
    missing = [k for k in levels if k != RGB_LEVEL and k not in decoders]
    if missing:
        raise ValueError(f"no decoder for levels {missing} (have {sorted(decoders)})")
    with torch.inference_mode():
        if isinstance(style, ProgressiveStyle):
            raise ValueError("cascade stylisation needs a style image or style_taps() of one")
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
