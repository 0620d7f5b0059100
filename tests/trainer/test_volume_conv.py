"""3D convolutions of cost volumes (trainer.volume_conv): the halves a small batch-1 volume is split into
give the plain convolution and its gradients, along every spatial axis; the dispatch rule; the layout rule."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from trainer.volume_conv import (
    conv3d_by_halves,
    conv3d_volume,
    conv_transpose3d_by_halves,
    halving_dim,
    takes_native_conv3d,
    volumes_depth_last,
)


@pytest.mark.parametrize("dim", [2, 3, 4])
@pytest.mark.parametrize(("stride", "rows"), [(1, 2), (1, 6), (2, 4), (2, 8), ("transposed", 2), ("transposed", 6)])
def test_convolution_by_halves_equals_the_plain_one_with_its_gradients(stride, rows, dim):
    gen = torch.Generator().manual_seed(7)
    shape = [1, 3, 5, 6, 7]
    shape[dim] = rows
    x = torch.randn(shape, generator=gen, dtype=torch.float64, requires_grad=True)
    if stride == "transposed":
        weight = torch.randn(3, 4, 3, 3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        ours = conv_transpose3d_by_halves(x, weight, dim=dim)
        plain = F.conv_transpose3d(x, weight, stride=2, padding=1, output_padding=1)
    else:
        weight = torch.randn(4, 3, 3, 3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        ours, plain = conv3d_by_halves(x, weight, stride, dim=dim), F.conv3d(x, weight, stride=stride, padding=1)
    torch.testing.assert_close(ours, plain)
    upstream = torch.randn(plain.shape, generator=gen, dtype=torch.float64)
    grads = [torch.autograd.grad((y * upstream).sum(), (x, weight)) for y in (ours, plain)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)


def test_small_batch_one_volumes_avoid_the_native_cpu_kernel():
    assert takes_native_conv3d(torch.zeros(1, 8, 32, 40, 48))  # 8 * 32 * 40 = 10240 <= 20480
    assert not takes_native_conv3d(torch.zeros(1, 8, 128, 160, 8))
    assert not takes_native_conv3d(torch.zeros(2, 8, 32, 40, 48))  # batches > 1 take oneDNN anyway


def test_only_cpu_inference_keeps_the_official_order() -> None:
    volume = torch.zeros(1, 8, 4, 6, 8)
    assert volumes_depth_last(volume)  # autograd on
    with torch.no_grad():
        assert volumes_depth_last(volume)  # a no-grad pass inside training keeps depth-last
    with torch.inference_mode():
        assert not volumes_depth_last(volume)


def test_halves_split_along_h_then_w() -> None:
    """Depth-last volumes (B, C, H, W, D) split along H first (dim 2); official-order ones (B, C, D, H, W)
    along H (dim 3), then W, then D; a dim qualifies when its size is a multiple of 2 * stride."""
    assert halving_dim(torch.zeros(1, 8, 6, 5, 2), 1) == 2
    assert halving_dim(torch.zeros(1, 8, 3, 5, 2), 1) == 4
    assert halving_dim(torch.zeros(1, 8, 3, 5, 3), 1) is None
    with torch.inference_mode():
        assert halving_dim(torch.zeros(1, 8, 2, 6, 8), 1) == 3
        assert halving_dim(torch.zeros(1, 8, 2, 3, 8), 2) == 4
        assert halving_dim(torch.zeros(1, 8, 4, 3, 5), 2) == 2


def test_a_small_official_order_volume_convolves_as_the_plain_conv3d() -> None:
    """In inference a small batch-1 volume (the native kernel's case) goes through the halves and equals the
    plain convolution with the official kernel."""
    gen = torch.Generator().manual_seed(8)
    volume = torch.randn(1, 16, 2, 6, 8, generator=gen).contiguous(memory_format=torch.channels_last_3d)
    weight, bias = torch.randn(8, 16, 3, 3, 3, generator=gen), torch.randn(8, generator=gen)
    assert takes_native_conv3d(volume)
    with torch.inference_mode():
        ours = conv3d_volume(volume, weight, 1, bias)
    torch.testing.assert_close(ours, F.conv3d(volume, weight, bias, padding=1), rtol=1e-4, atol=1e-4)
