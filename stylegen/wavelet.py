"""The 2x2 Haar transform of WCT2's wavelet pooling (Yoo et al. 2019), in mean units.

For each 2x2 window (a b / c d) of a (B, C, H, W) map (H, W floored to even, as max pooling floors):
LL = (a + b + c + d) / 4, LH = (a + b - c - d) / 4, HL = (a - b + c - d) / 4, HH = (a - b - c + d) / 4.
LL is the window mean, so a VGG trained with max pooling sees inputs of its usual scale (the orthonormal
Haar LL, twice the mean, would double the activations at every pool). The inverse is exact:
a = LL + LH + HL + HH, b = LL + LH - HL - HH, c = LL - LH + HL - HH, d = LL - LH - HL + HH.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def haar_pool(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(LL (B, C, H // 2, W // 2), the high-frequency bands (3, B, C, H // 2, W // 2): LH, HL, HH) of ``x``."""
    h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2
    a, b = x[..., 0:h:2, 0:w:2], x[..., 0:h:2, 1:w:2]
    c, d = x[..., 1:h:2, 0:w:2], x[..., 1:h:2, 1:w:2]
    ll = (a + b + c + d) / 4
    bands = torch.stack([(a + b - c - d) / 4, (a - b + c - d) / 4, (a - b - c + d) / 4])
    return ll, bands


def haar_unpool(ll: torch.Tensor, bands: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The inverse of :func:`haar_pool`: the (B, C, ``size``) map from LL and the bands; a row / column
    that pooling dropped (odd ``size``) comes back as 0. channels_last."""
    lh, hl, hh = bands
    a, b = ll + lh + hl + hh, ll + lh - hl - hh
    c, d = ll - lh + hl - hh, ll - lh - hl + hh
    top = torch.stack([a, b], dim=-1).flatten(-2)  # (B, C, h, 2w): a b a b ...
    bottom = torch.stack([c, d], dim=-1).flatten(-2)
    x = torch.stack([top, bottom], dim=-2).flatten(-3, -2)  # (B, C, 2h, 2w)
    x = F.pad(x, (0, size[1] - x.shape[-1], 0, size[0] - x.shape[-2]))
    return x.contiguous(memory_format=torch.channels_last)
