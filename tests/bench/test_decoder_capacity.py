"""bench.decoder_capacity: its first VGG block against the encoder's own pass, the trained tail and the decoder of the
parts against the chain written out, and the page it writes."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from bench.decoder_capacity import first_block, page, train_tail, wavelet_decoder
from stylegen.vgg import random_encoder
from stylegen.wavelet import haar_unpool
from tests.base import EXACT


def _conv(cin: int, cout: int, seed: int) -> nn.Conv2d:
    torch.manual_seed(seed)
    return nn.Conv2d(cin, cout, 3, padding=1)


def test_first_block_is_the_encoders_pass_split_at_its_first_pool() -> None:
    """relu2_1 equals the encoder's tap (Haar pooling), and LL with the bands inverts to relu1_2 exactly, which
    is what the closed-form wavelet decoder reads out."""
    for family in ("vgg16", "vgg19"):
        encoder = random_encoder(2, family)
        encoder.pooling = "haar"
        image = torch.rand(2, 3, 20, 24, generator=torch.Generator().manual_seed(3))
        with torch.no_grad():
            f = first_block(encoder, image)
            taps, skips = encoder.taps_and_skips(image, (1, 2))
        torch.testing.assert_close(f["relu1_1"], taps[1], **EXACT)
        torch.testing.assert_close(f["relu2_1"], taps[2], **EXACT)
        torch.testing.assert_close(f["bands"], skips[2], **EXACT)
        torch.testing.assert_close(haar_unpool(f["ll"], f["bands"], (20, 24)), f["relu1_2"], atol=1e-4, rtol=1e-5)


def test_the_wavelet_decoder_of_the_parts_is_the_chain_written_out() -> None:
    """Stage 2's first conv, ReLU, the inverse Haar with the content's bands, the tail: the Decoder built from the
    parts decodes what the chain of the same convolutions gives, so its row measures those parts."""
    encoder = random_encoder(4, "vgg16")
    encoder.pooling = "haar"
    image = torch.rand(2, 3, 16, 20, generator=torch.Generator().manual_seed(5))
    to_ll = _conv(128, 64, 1)
    tail = nn.Sequential(_conv(64, 64, 2), nn.ReLU(), _conv(64, 3, 3))
    with torch.no_grad():
        f = first_block(encoder, image)
        by_hand = tail(haar_unpool(F.relu(to_ll(f["relu2_1"])), f["bands"], (16, 20)))
        taps, skips = encoder.taps_and_skips(image, (2,))
        decoded = wavelet_decoder("vgg16", to_ll, tail)(taps[2], (16, 20), skips)
    torch.testing.assert_close(decoded, by_hand, atol=1e-5, rtol=1e-5)


def test_the_trained_tail_starts_from_its_fits_and_lowers_the_pixel_error() -> None:
    """0 steps: the tail is the two starting convolutions (copies: the starts stay as they were); 40 Adam steps on
    one batch lower its pixel MSE on that batch."""
    encoder = random_encoder(6, "vgg16")
    image = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(7))
    mid, out = _conv(64, 64, 8), _conv(64, 3, 9)
    before = out.weight.clone()
    with torch.no_grad():
        relu12 = first_block(encoder, image)["relu1_2"]
        expected = out(F.relu(mid(relu12)))
    start = train_tail(encoder, lambda: image, out, mid, 0)
    trained = train_tail(encoder, lambda: image, out, mid, 40, lr=1e-3)
    torch.testing.assert_close(out.weight, before, **EXACT)
    with torch.no_grad():
        torch.testing.assert_close(start(relu12), expected, **EXACT)
        assert F.mse_loss(trained(relu12), image) < 0.8 * F.mse_loss(expected, image)


def test_page_lists_every_map_per_encoder_and_group() -> None:
    figures = {"relu1_1": 37.891, "relu1_2": 24.93, "ll": 0.0304, "closed": 21.14, "tail": 31.07,
               "tail_closed": 21.2, "upsample": 21.17, "wavelet": None}  # fmt: skip
    text = page({"a.pth": {"photos": figures}}, 8, 2000)
    assert "| map | a.pth, held-out photos |" in text
    assert "| relu2_1 -> LL of relu1_2, linear + ReLU: relative error | 0.030 |" in text
    assert "| relu1_1 -> RGB, linear (the level-1 decoder's output conv) | 37.89 |" in text
    assert "| shipped universal wavelet decoder, level 2 | n/a |" in text
    assert (
        "| relu1_2 -> RGB, the mirror tail (conv1_2's mirror, ReLU, output conv) trained 2000 steps | 31.07 |" in text
    )
    assert "| wavelet level 2: LL estimate + content bands -> that trained tail | 21.20 |" in text
