"""WCT (stylegen.wct): statistics matching, regulariser relation, blending, cut-off, shapes, multi-level STM in
both shapes (cascade, progressive)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from stylegen.decoder import Decoder, new_decoder
from stylegen.vgg import Encoder, random_encoder
from stylegen.wavelet import haar_pool
from stylegen.wct import StyleStatistics, progressive_style, style_statistics, style_taps, stylize, transfer, wct
from tests.base import EXACT, FLOAT32


def _features(rng: np.random.Generator, c: int, n: int, rank: int | None = None, scale: float = 1.0) -> np.ndarray:
    """(c, n) correlated features with a non-zero mean: mixing of ``rank`` (default c) sources."""
    rank = c if rank is None else rank
    mix = rng.normal(size=(c, rank)) * scale
    return (mix @ rng.normal(size=(rank, n)) + rng.normal(size=(c, 1)) * 3).astype(np.float32)


def _mean_cov(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = f.astype(np.float64)
    return f.mean(axis=1), np.cov(f)


def _sqrtm(cov: np.ndarray, power: float, eps: float = 1e-5) -> np.ndarray:
    d, e = np.linalg.eigh(cov)
    s = np.where(d >= eps, np.clip(d, eps, None) ** power, 0.0)
    return (e * s) @ e.T


def test_unregularised_wct_matches_style_mean_and_covariance() -> None:
    rng = np.random.default_rng(0)
    fc, fs = _features(rng, 6, 900), _features(rng, 6, 1300, scale=2.0)
    out = wct(torch.from_numpy(fc), torch.from_numpy(fs), content_reg=0.0).numpy()
    assert out.shape == fc.shape
    mo, co = _mean_cov(out)
    ms, cs = _mean_cov(fs)
    np.testing.assert_allclose(mo, ms, atol=1e-4)
    np.testing.assert_allclose(co, cs, rtol=1e-4, atol=1e-4 * np.abs(cs).max())


def test_regularised_wct_follows_the_documented_relation() -> None:
    """Cout = Ks Ec diag(d / (d + r)) Ec^T Ks with Ks = Cs^1/2, (d, Ec) the content covariance's eigen pairs."""
    rng = np.random.default_rng(1)
    fc, fs = _features(rng, 5, 800, scale=0.7), _features(rng, 5, 600)
    r = 1.0
    out = wct(torch.from_numpy(fc), torch.from_numpy(fs), content_reg=r).numpy()
    mo, co = _mean_cov(out)
    ms, cs = _mean_cov(fs)
    d, ec = np.linalg.eigh(np.cov(fc.astype(np.float64)))
    ks = _sqrtm(cs, 0.5)
    expected = ks @ (ec * (d / (d + r))) @ ec.T @ ks
    np.testing.assert_allclose(mo, ms, atol=1e-4)
    np.testing.assert_allclose(co, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())
    assert not np.allclose(co, cs, rtol=1e-2)  # the regulariser really changes the result here


def test_alpha_blends_with_the_content() -> None:
    rng = np.random.default_rng(2)
    fc, fs = torch.from_numpy(_features(rng, 4, 300)), torch.from_numpy(_features(rng, 4, 200))
    torch.testing.assert_close(wct(fc, fs, alpha=0.0), fc, atol=1e-6, rtol=0)
    full = wct(fc, fs, alpha=1.0)
    torch.testing.assert_close(wct(fc, fs, alpha=0.3), 0.3 * full + 0.7 * fc, atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match=re.escape("alpha must be in [0, 1], got 1.5")):
        wct(fc, fs, alpha=1.5)


def test_batched_shapes_and_per_sample_styles() -> None:
    gen = torch.Generator().manual_seed(3)
    content = torch.rand(3, 8, 7, 9, generator=gen) * torch.rand(1, 8, 1, 1, generator=gen)
    style_one = torch.rand(1, 8, 5, 6, generator=gen)
    style_each = torch.rand(3, 8, 6, 4, generator=gen) + 0.5
    shared = wct(content, style_one)
    each = wct(content, style_each)
    assert shared.shape == each.shape == content.shape
    for b in range(3):
        alone = wct(content[b].reshape(8, -1), style_each[b].reshape(8, -1)).reshape(8, 7, 9)
        torch.testing.assert_close(each[b], alone, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(shared[b], wct(content[b : b + 1], style_one)[0], **FLOAT32)
    # channels_last in, channels_last out, same values
    cl = wct(content.contiguous(memory_format=torch.channels_last), style_one)
    assert cl.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(cl, shared, **FLOAT32)
    # precomputed statistics give the same as the one-call form
    torch.testing.assert_close(transfer(content, style_statistics(style_one)), shared)
    with pytest.raises(ValueError, match="do not fit content of shape"):
        wct(content, torch.rand(1, 5, 4, 4))


def test_rank_deficient_style_and_content_use_the_cut_off() -> None:
    rng = np.random.default_rng(4)
    fs = _features(rng, 6, 500, rank=2)  # covariance of rank 2: four eigenvalues ~0, below eps
    fc = _features(rng, 6, 700)
    fc[3] = 0.25  # a flat content channel: zero variance, cut off when unregularised
    out = wct(torch.from_numpy(fc), torch.from_numpy(fs), content_reg=0.0).numpy()
    assert np.isfinite(out).all()
    mo, co = _mean_cov(out)
    ms, cs = _mean_cov(fs)
    np.testing.assert_allclose(mo, ms, atol=1e-4)
    # Whitening keeps the content's 5 non-zero directions: Cout = Ks P Ks, P the projector onto them.
    d, ec = np.linalg.eigh(np.cov(fc.astype(np.float64)))
    kept = ec[:, d >= 1e-5]
    assert kept.shape[1] == 5
    ks = _sqrtm(cs, 0.5)
    expected = ks @ kept @ kept.T @ ks
    np.testing.assert_allclose(co, expected, rtol=1e-3, atol=1e-4 * np.abs(cs).max())
    assert np.linalg.matrix_rank(co, tol=1e-3 * np.abs(co).max()) == 2


def test_float64_decomposition_on_an_ill_conditioned_content() -> None:
    """Content variances spanning 1e-2 .. 1e2: the C x C algebra is float64 and the result stays exact."""
    rng = np.random.default_rng(5)
    scales = np.logspace(-1, 1, 6)[:, None]
    rot, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    fc = (rot @ (scales * rng.normal(size=(6, 4000)))).astype(np.float32)
    fs = _features(rng, 6, 3000)
    stats = style_statistics(torch.from_numpy(fs))
    assert stats.colouring.dtype == torch.float64
    np.testing.assert_allclose(stats.colouring[0].numpy(), _sqrtm(np.cov(fs.astype(np.float64)), 0.5), **FLOAT32)
    out = transfer(torch.from_numpy(fc), stats, content_reg=0.0).numpy()
    _, co = _mean_cov(out)
    _, cs = _mean_cov(fs)
    np.testing.assert_allclose(co, cs, rtol=1e-4, atol=1e-4 * np.abs(cs).max())


def test_rgb_level_needs_no_decoder() -> None:
    gen = torch.Generator().manual_seed(6)
    content = torch.rand(2, 3, 16, 20, generator=gen) * 0.5
    style = torch.rand(1, 3, 12, 12, generator=gen) * 0.3 + 0.6
    out = stylize(random_encoder(0), {}, content, style, levels=(0,))
    expected = wct(content, style, content_reg=0.0).clamp(0, 1)
    torch.testing.assert_close(out, expected)


def test_stylize_composes_encode_transfer_decode_coarse_to_fine() -> None:
    encoder = random_encoder(7)
    decoders = {k: new_decoder(k, 7).eval().requires_grad_(False) for k in (1, 2, 3)}
    gen = torch.Generator().manual_seed(7)
    content = torch.rand(2, 3, 29, 35, generator=gen)  # odd size: pooling floors, decoders restore it
    style = torch.rand(1, 3, 24, 32, generator=gen)
    taps = style_taps(encoder, style, (3, 2, 1))
    out = stylize(encoder, decoders, content, taps, levels=(3, 2, 1), alpha=0.8)
    assert out.shape == content.shape and float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    with torch.no_grad():
        x = content
        for k in (3, 2, 1):
            feats = encoder.encode(x, k)
            stats = style_statistics(encoder.encode(style, k))
            x = decoders[k](transfer(feats, stats, alpha=0.8), (29, 35))
    torch.testing.assert_close(out, x.clamp(0, 1), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(stylize(encoder, decoders, content, style, levels=(3, 2, 1), alpha=0.8), out)
    with pytest.raises(ValueError, match="no decoder"):
        stylize(encoder, decoders, content, taps, levels=(4, 1))
    assert isinstance(taps[1], StyleStatistics)


# ------------------------------------------------------------------------------------ progressive shape


def _wavelet_stm() -> tuple[Encoder, dict[int, Decoder]]:
    """A random VGG16 with Haar pooling and random wavelet decoders of levels 1, 2."""
    encoder = random_encoder(3, "vgg16")
    encoder.pooling = "haar"
    decoders = {k: new_decoder(k, 3, "vgg16", "wavelet").eval().requires_grad_(False) for k in (1, 2)}
    return encoder, decoders


def test_the_encoder_run_block_by_block_is_its_whole_pass() -> None:
    encoder, _ = _wavelet_stm()
    image = torch.rand(2, 3, 30, 34, generator=torch.Generator().manual_seed(1))
    taps, skips = encoder.taps_and_skips(image, (1, 2, 3))
    x, mine = image, {}
    for k in (1, 2, 3):
        x = encoder.block(x, k, mine)
        torch.testing.assert_close(x, taps[k], **EXACT)
    assert sorted(mine) == sorted(skips) == [2, 3]
    for j in skips:
        torch.testing.assert_close(mine[j], skips[j], **EXACT)
    with pytest.raises(ValueError, match="blocks are 1..5"):
        encoder.block(x, 6)


def test_progressive_transfers_in_the_encoder_on_the_bands_and_in_the_decoder() -> None:
    """Levels 2,1 with wavelet decoders, against the pass written out layer by layer (VGG16: conv1_2 = features[2],
    conv2_1 = features[5]) with :func:`wct` computing every statistic itself: WCT at relu1_1, then conv1_2, the
    Haar pool, conv2_1, WCT at relu2_1, WCT of each band against the style's, decoder stage 2, WCT of its
    output against the style's own decoded relu1_1-like features, the output conv."""
    encoder, decoders = _wavelet_stm()
    gen = torch.Generator().manual_seed(2)
    content, style = torch.rand(2, 3, 24, 28, generator=gen), torch.rand(1, 3, 20, 24, generator=gen)
    out = stylize(encoder, decoders, content, style, (2, 1), alpha=0.7, shape="progressive")
    relu = torch.nn.functional.relu
    conv12, conv21, decoder = encoder.features[2], encoder.features[5], decoders[2]

    def second_block(relu11: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ll, bands = haar_pool(relu(conv12(relu11)))
        return relu(conv21(ll)), bands

    with torch.no_grad():
        s1 = encoder.encode(style, 1)
        s2, s_bands = second_block(s1)
        s_decoded = decoder.stages["2"](s2, (20, 24), s_bands)
        c1 = wct(encoder.encode(content, 1), s1, alpha=0.7)
        c2, c_bands = second_block(c1)
        c2 = wct(c2, s2, alpha=0.7)
        c_bands = torch.stack([wct(c_bands[i], s_bands[i], alpha=0.7) for i in range(3)])
        y = wct(decoder.stages["2"](c2, (24, 28), c_bands), s_decoded, alpha=0.7)
        expected = decoder.output_conv(y).clamp(0, 1)
    torch.testing.assert_close(out, expected, atol=1e-4, rtol=1e-4)
    assert (out - stylize(encoder, decoders, content, style, (2, 1), alpha=0.7)).abs().mean() > 1e-3  # not the cascade


def test_progressive_at_alpha_0_is_one_pass_of_the_deepest_decoder_and_level_1_alone_is_the_cascade() -> None:
    encoder, decoders = _wavelet_stm()
    gen = torch.Generator().manual_seed(4)
    content, style = torch.rand(2, 3, 22, 26, generator=gen), torch.rand(1, 3, 16, 16, generator=gen)
    with torch.no_grad():
        taps, skips = encoder.taps_and_skips(content, (2,))
        one_pass = decoders[2](taps[2], (22, 26), skips).clamp(0, 1)
    torch.testing.assert_close(stylize(encoder, decoders, content, style, (2, 1), 0.0, shape="progressive"), one_pass)
    torch.testing.assert_close(
        stylize(encoder, decoders, content, style, (1,), shape="progressive"),
        stylize(encoder, decoders, content, style, (1,)),
    )
    with pytest.raises(ValueError, match="VGG levels 1..5"):
        stylize(encoder, decoders, content, style, (2, 1, 0), shape="progressive")
    with pytest.raises(ValueError, match="STM shape must be one of"):
        stylize(encoder, decoders, content, style, (2, 1), shape="spiral")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="needs a style image or style_taps"):
        stylize(encoder, decoders, content, progressive_style(encoder, decoders, style, (2, 1)), (2, 1))


def test_progressive_style_statistics_per_place() -> None:
    """Upsample decoders have no bands to transfer (max-pool indices are positions); wavelet ones have one set per
    pooled level of the set; the decoder's statistics exist below the deepest level only."""
    encoder = random_encoder(5, "vgg16")
    upsample = {k: new_decoder(k, 5, "vgg16").eval() for k in (1, 2, 3)}
    style = torch.rand(1, 3, 24, 24, generator=torch.Generator().manual_seed(5))
    stats = progressive_style(encoder, upsample, style, (3, 2, 1))
    assert (sorted(stats.encoder), sorted(stats.decoder), stats.bands) == ([1, 2, 3], [1, 2], {})
    stats = progressive_style(encoder, upsample, style, (3, 1))
    assert (sorted(stats.encoder), sorted(stats.decoder)) == ([1, 3], [1])
    wavelet_encoder, wavelet = _wavelet_stm()
    assert sorted(progressive_style(wavelet_encoder, wavelet, style, (2, 1)).bands) == [2]
