"""bench.decoder_capacity: its first VGG block against the encoder's own pass, and the page it writes."""

from __future__ import annotations

import torch

from bench.decoder_capacity import first_block, page
from stylegen.vgg import random_encoder
from stylegen.wavelet import haar_unpool
from tests.base import EXACT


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


def test_page_lists_every_map_per_encoder_and_group() -> None:
    figures = {"relu1_1": 37.891, "relu1_2": 24.93, "ll": 0.0304, "closed": 21.14, "upsample": 21.17, "wavelet": None}
    text = page({"a.pth": {"photos": figures}}, 8)
    assert "| map | a.pth, held-out photos |" in text
    assert "| relu2_1 -> LL of relu1_2, linear + ReLU: relative error | 0.030 |" in text
    assert "| relu1_1 -> RGB, linear (the level-1 decoder's output conv) | 37.89 |" in text
    assert "| shipped universal wavelet decoder, level 2 | n/a |" in text
