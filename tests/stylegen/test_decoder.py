"""Decoder kinds (stylegen.decoder): the encoder's pooling skips (max-pooling indices, Haar bands), unpooling,
training, AE.pt's kind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.data.io import read_image
from common.errors import DataError
from stylegen.autoencoder import load_autoencoder, save_autoencoder
from stylegen.decoder import (
    CropSampler,
    Decoder,
    check_pairing,
    content_skips,
    least_squares_conv,
    max_unpool,
    new_decoder,
    reconstruction_psnr,
    train_decoders,
)
from stylegen.fit_spn import reconstruct
from stylegen.vgg import Encoder, EncoderInfo, choose_encoder, hed_vgg16_path, random_encoder, weights_sha256
from stylegen.wavelet import haar_pool, haar_unpool
from stylegen.wct import style_taps, stylize, transfer
from tests.base import EXACT


@pytest.fixture(scope="module")
def encoder() -> Encoder:
    return random_encoder(0, "vgg16")


def _pre_pool_maps(encoder: Encoder, image: torch.Tensor) -> dict[int, torch.Tensor]:
    """{block j: the map the pool entering block j takes}, by running the layers one by one."""
    maps, x, block = {}, encoder.normalisation.apply(image), 1
    for layer in encoder.features:
        if isinstance(layer, torch.nn.MaxPool2d):
            block += 1
            maps[block] = x.clone()
        x = layer(x)
    return maps


def _loop_pool_unpool(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent per-pixel 2x2 max pool (floor) and its unpooling: (pooled, the map with each window's
    maximum where it was and 0 elsewhere)."""
    b, c, h, w = m.shape
    pooled = np.zeros((b, c, h // 2, w // 2), m.dtype)
    back = np.zeros_like(m)
    for n in range(b):
        for k in range(c):
            for y in range(h // 2):
                for x in range(w // 2):
                    window = m[n, k, 2 * y : 2 * y + 2, 2 * x : 2 * x + 2]
                    dy, dx = divmod(int(np.argmax(window)), 2)
                    pooled[n, k, y, x] = window[dy, dx]
                    back[n, k, 2 * y + dy, 2 * x + dx] = window[dy, dx]
    return pooled, back


def test_pooling_indices_unpool_exactly_as_a_per_pixel_loop(encoder: Encoder) -> None:
    image = torch.rand(2, 3, 23, 34)  # odd sizes: the pools floor
    with torch.no_grad():
        plain = encoder.taps(image, (1, 2, 3))
        taps, indices = encoder.taps_and_skips(image, (1, 2, 3))
        maps = _pre_pool_maps(encoder, image)
    assert sorted(indices) == [2, 3]
    for level in (1, 2, 3):  # the indices pass changes no feature
        torch.testing.assert_close(taps[level], plain[level], **EXACT)
    for j in (2, 3):
        m = maps[j]
        pooled, back = _loop_pool_unpool(m.numpy())
        # the indices point at each window's maximum: unpooling the pooled values rebuilds the loop's map
        # (ties are all-zero windows after the ReLU, where any position gives the same map)
        unpooled = max_unpool(torch.from_numpy(pooled), indices[j], (m.shape[-2], m.shape[-1]))
        np.testing.assert_array_equal(unpooled.numpy(), back)
        assert unpooled.is_contiguous(memory_format=torch.channels_last)


def test_unpool_stage_puts_its_values_where_the_content_had_its_maxima(encoder: Encoder) -> None:
    """Stage 2 of an unpooling decoder with a constant first conv and an identity after the unpool: its
    output is that constant exactly at the argmax of each 2x2 window of the content's relu1_2, else 0."""
    image = torch.rand(1, 3, 16, 20)
    decoder = Decoder(2, "vgg16", "unpool")
    stage = decoder.stages["2"]
    with torch.no_grad():
        stage.first.weight.zero_()
        stage.first.bias.fill_(0.5)
        (conv,) = [m for m in stage.rest if isinstance(m, torch.nn.Conv2d)]
        conv.weight.zero_()
        conv.weight[:, :, 1, 1] = torch.eye(64)
        conv.bias.zero_()
        taps, indices = encoder.taps_and_skips(image, (2,))
        out = stage(taps[2], (16, 20), indices[2])
        m = _pre_pool_maps(encoder, image)[2].numpy()
    _, back = _loop_pool_unpool(m + np.random.default_rng(0).random(m.shape, dtype=np.float32) * 1e-6 * (m == 0))
    expected = np.where(back != 0, 0.5, 0.0).astype(np.float32)
    strict = m.reshape(1, 64, 8, 2, 10, 2).max(axis=(3, 5)) > 0  # windows with a positive, unique maximum
    mask = np.kron(strict, np.ones((2, 2), bool))
    np.testing.assert_array_equal(out.numpy()[mask], expected[mask])
    assert float(out.sum()) == pytest.approx(0.5 * 64 * 8 * 10)  # one value per window, never two


def test_unpooling_decoders_refuse_missing_indices_and_mixed_kinds(encoder: Encoder) -> None:
    image = torch.rand(1, 3, 16, 16)
    decoder = new_decoder(3, 0, "vgg16", "unpool")
    feats, indices = encoder.taps_and_skips(image, (3,))
    with pytest.raises(ValueError, match="pooling skips"):
        decoder(feats[3], (16, 16))
    with pytest.raises(ValueError, match=r"blocks 2\.\.3 \(got \[2\]\)"):
        decoder(feats[3], (16, 16), {2: indices[2]})
    assert decoder(feats[3], (16, 16), indices).shape == (1, 3, 16, 16)
    assert new_decoder(1, 0, "vgg16", "unpool")(encoder.encode(image, 1), (16, 16)).shape == (1, 3, 16, 16)
    with pytest.raises(ValueError, match="decoder kind"):
        Decoder(2, "vgg16", "bilinear")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="one kind"):
        save_autoencoder(
            Path("unused.pt"), EncoderInfo.of(encoder, "random", None, 0),
            {1: new_decoder(1, 0, "vgg16"), 2: new_decoder(2, 0, "vgg16", "unpool")}, {}, {},
        )  # fmt: skip


def test_unpool_training_is_deterministic_and_the_stm_uses_the_contents_indices(encoder: Encoder) -> None:
    rng = np.random.default_rng(1)
    images = [np.clip(np.kron(rng.random((4, 5, 3)), np.ones((8, 8, 1))), 0, 1).astype(np.float32) for _ in range(4)]

    def run() -> dict[int, Decoder]:
        return train_decoders(encoder, CropSampler(images, (32, 32), 4, seed=2), [1, 2, 3], 4, seed=3, kind="unpool")

    decoders, again = run(), run()
    assert {d.kind for d in decoders.values()} == {"unpool"}
    for level in (1, 2, 3):
        assert weights_sha256(again[level].state_dict()) == weights_sha256(decoders[level].state_dict())
    held = torch.from_numpy(np.stack(images[:2])).permute(0, 3, 1, 2)
    upsample = {k: new_decoder(k, 3, "vgg16") for k in (1, 2, 3)}
    assert (
        reconstruction_psnr(encoder, decoders, [held], "cpu")[3]
        > reconstruction_psnr(encoder, upsample, [held], "cpu")[3]
    )

    content, style = held[:1], torch.rand(1, 3, 24, 28)
    out = stylize(encoder, decoders, content, style, (3, 2, 1))
    with torch.inference_mode():  # the chain by hand: every level decodes with the content's indices
        stats, (_, indices) = style_taps(encoder, style, (3, 2, 1)), encoder.taps_and_skips(content, (3,))
        x = content
        for level in (3, 2, 1):
            x = decoders[level](transfer(encoder.encode(x, level), stats[level]), (32, 40), indices)
    torch.testing.assert_close(out, x.clamp(0, 1))
    assert sorted(content_skips(encoder, decoders, content)) == [2, 3]
    assert content_skips(encoder, upsample, content) is None
    chain = content
    with torch.no_grad():
        for level in (3, 2, 1):
            chain = decoders[level](encoder.encode(chain, level), (32, 40), indices)
    torch.testing.assert_close(reconstruct(encoder, decoders, content), chain.clamp(0, 1))


def test_autoencoder_records_the_decoder_kind(tmp_path: Path, encoder: Encoder) -> None:
    info = EncoderInfo.of(encoder, "random", None, 0)
    unpool = {k: new_decoder(k, 5, "vgg16", "unpool").eval() for k in (1, 2)}
    upsample = {k: new_decoder(k, 5, "vgg16").eval() for k in (1, 2)}
    path = tmp_path / "AE.pt"
    ae_id = save_autoencoder(path, info, unpool, {}, {})
    ae = load_autoencoder(path)
    assert ae.ae_id == ae_id and ae.decoder_kind == "unpool" and {d.kind for d in ae.decoders.values()} == {"unpool"}
    image, style = torch.rand(1, 3, 20, 24), torch.rand(1, 3, 20, 24)
    torch.testing.assert_close(stylize(ae.encoder, ae.decoders, image, style, (2, 1)),
                               stylize(encoder, unpool, image, style, (2, 1)))  # fmt: skip
    # same weights, other kind: another auto-encoder (an SPN trained on one is refused for the other)
    assert save_autoencoder(tmp_path / "up.pt", info, upsample, {}, {}) != ae_id

    record = torch.load(path, weights_only=True)
    record["decoder_kind"] = "upsample"  # an edited kind no longer matches the recorded ae_id
    torch.save(record, tmp_path / "edited.pt")
    with pytest.raises(DataError, match="edited.pt.*ae_id"):
        load_autoencoder(tmp_path / "edited.pt")
    record["decoder_kind"] = "bilinear"
    torch.save(record, tmp_path / "unknown.pt")
    with pytest.raises(DataError, match="unknown.pt.*decoder kind"):
        load_autoencoder(tmp_path / "unknown.pt")

    legacy = torch.load(tmp_path / "up.pt", weights_only=True)
    del legacy["decoder_kind"]  # written before decoders had kinds: read as upsample, same id
    torch.save(legacy, tmp_path / "legacy.pt")
    old = load_autoencoder(tmp_path / "legacy.pt")
    assert old.decoder_kind == "upsample" and old.ae_id == legacy["ae_id"]


def _loop_haar(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent per-window Haar bands in mean units: (LL, (3, ...) LH HL HH) of each 2x2 window (floor)."""
    b, c, h, w = m.shape
    ll, bands = np.zeros((b, c, h // 2, w // 2), np.float64), np.zeros((3, b, c, h // 2, w // 2), np.float64)
    for n, k, y, x in np.ndindex(b, c, h // 2, w // 2):
        (p, q), (r, s) = m[n, k, 2 * y : 2 * y + 2, 2 * x : 2 * x + 2].astype(np.float64)
        ll[n, k, y, x] = (p + q + r + s) / 4
        bands[:, n, k, y, x] = (p + q - r - s) / 4, (p - q + r - s) / 4, (p - q - r + s) / 4
    return ll, bands


def test_haar_pooling_matches_a_per_window_loop_and_inverts_exactly(encoder: Encoder) -> None:
    m = torch.rand(2, 3, 9, 12, generator=torch.Generator().manual_seed(4))
    ll, bands = haar_pool(m)
    want_ll, want_bands = _loop_haar(m.numpy())
    np.testing.assert_allclose(ll.numpy(), want_ll, atol=1e-6)
    np.testing.assert_allclose(bands.numpy(), want_bands, atol=1e-6)
    back = haar_unpool(ll, bands, (9, 12))
    np.testing.assert_allclose(back[..., :8, :].numpy(), m[..., :8, :].numpy(), atol=1e-6)
    assert float(back[..., 8, :].abs().max()) == 0.0  # the row the pool dropped

    # a Haar-pooling encoder: block j sees the LL band of the map before, and leaves its bands as skips
    haar = Encoder("vgg16", pooling="haar")
    haar.load_state_dict(encoder.state_dict())
    image = torch.rand(1, 3, 16, 20)
    with torch.no_grad():
        taps, skips = haar.taps_and_skips(image, (2,))
        relu1_2 = haar.features[:4](haar.normalisation.apply(image))
        want_ll, want_bands = _loop_haar(relu1_2.numpy())
        np.testing.assert_allclose(skips[2].numpy(), want_bands, rtol=1e-5, atol=1e-4)
        conv2_1 = haar.features[5:7](torch.from_numpy(want_ll).float())
        torch.testing.assert_close(taps[2], conv2_1, rtol=1e-4, atol=1e-3)
        torch.testing.assert_close(haar.taps(image, (2,))[2], taps[2], **EXACT)
    with pytest.raises(ValueError, match="pooling"):
        Encoder("vgg16", pooling="average")  # type: ignore[arg-type]


def test_wavelet_decoders_pair_with_haar_encoders_only(tmp_path: Path, encoder: Encoder) -> None:
    images = [np.random.default_rng(3).random((32, 32, 3), dtype=np.float32)]
    with pytest.raises(ValueError, match="wavelet decoders need an encoder with haar pooling"):
        train_decoders(encoder, CropSampler(images, (32, 32), 1, seed=0), [1, 2], 2, kind="wavelet")
    haar = Encoder("vgg16", pooling="haar")
    haar.load_state_dict(encoder.state_dict())
    with pytest.raises(ValueError, match="unpool decoders need an encoder with max pooling"):
        check_pairing(haar, "unpool")
    decoders = train_decoders(haar, CropSampler(images, (32, 32), 1, seed=0), [1, 2], 2, kind="wavelet")
    path = tmp_path / "AE.pt"
    save_autoencoder(path, EncoderInfo.of(haar, "random", None, 0), decoders, {}, {})
    ae = load_autoencoder(path)
    assert ae.decoder_kind == "wavelet" and ae.encoder.pooling == "haar"
    content, style = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
    torch.testing.assert_close(stylize(ae.encoder, ae.decoders, content, style, (2, 1)),
                               stylize(haar, decoders, content, style, (2, 1)))  # fmt: skip


def test_a_level_trained_without_the_one_below_starts_from_the_closed_form_output_conv(synth_root: Path) -> None:
    """HED's VGG16 (caffe-scaled features, relu2_1 RMS ~66) and a level-2 decoder with no level 1 to start
    from: the output conv is fit in closed form before the first step, so the first joint step's pixel MSE
    is that of the fit (images in [0, 1]: below their variance, < 0.1), not the thousands of a fresh
    decoder's outputs ~65x too large, which Adam at lr 1e-3 never brought back (13 dB after 480 steps)."""
    if not hed_vgg16_path().is_file():
        pytest.skip(f"converted HED weights absent ({hed_vgg16_path()}): run `make weights`")
    hed, _ = choose_encoder("vgg16", hed_vgg16_path(), 0)
    images = [read_image(p) for p in sorted(synth_root.glob("scene000/images/*.png"))]
    records: list[dict] = []
    train_decoders(hed, CropSampler(images, (32, 32), 2, seed=0), [2], 2, log=records.append)
    phases = [r["phase"] for r in records]
    assert phases == ["lsq-init", "joint", "joint", "lsq"]
    assert records[1]["pixel"] < min(0.1, 2 * records[0]["mse"] + 0.01)
    fresh = new_decoder(2, 0, hed.family)
    batch = CropSampler(images, (32, 32), 2, seed=0)()
    with torch.no_grad():
        taps = hed.taps(batch, {2: fresh})
        assert (fresh(taps[2], (32, 32)) - batch).square().mean() > 100  # what the fit saves it from


def test_least_squares_conv_recovers_a_convolution_from_its_outputs() -> None:
    """A 3x3 zero-padded convolution (8 -> 3 channels) is found again from its inputs and outputs, its residual 0."""
    gen = torch.Generator().manual_seed(8)
    truth = torch.nn.Conv2d(8, 3, 3, padding=1)
    inputs = [torch.rand(2, 8, 12, 10, generator=gen) for _ in range(3)]
    with torch.no_grad():
        truth.weight.copy_(torch.randn(truth.weight.shape, generator=gen))
        truth.bias.copy_(torch.randn(3, generator=gen))
        pairs = [(x, truth(x)) for x in inputs]
    fitted = torch.nn.Conv2d(8, 3, 3, padding=1)
    residual = least_squares_conv(fitted, pairs)
    mean_square = float(torch.cat([y.flatten() for _, y in pairs]).square().mean())
    assert residual < 1e-6 * mean_square  # float32 products, float64 solve
    torch.testing.assert_close(fitted.weight, truth.weight, atol=1e-4, rtol=1e-3)
    torch.testing.assert_close(fitted.bias, truth.bias, atol=1e-4, rtol=1e-3)
