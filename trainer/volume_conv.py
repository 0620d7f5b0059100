"""3D convolutions of cost volumes in the layouts PyTorch's CPU kernels run fastest, with official-layout
kernels (O, I, kD, kH, kW) (ConvTranspose: (I, O, kD, kH, kW)), 3x3x3, padding 1.

- Layouts (:func:`volumes_depth_last`): depth-last (B, C, H, W, D) in training and on other devices, the
  kernel permuted to match (:func:`depth_last_kernel`): the same operation, since kernels, strides and
  paddings are equal along all three axes; the official order (B, C, D, H, W) in CPU inference. Both are
  stored channels-last (C innermost), which spares oneDNN its reorders.
- Dispatch (:func:`takes_native_conv3d`): PyTorch sends a batch-1 conv3d on the CPU to its slow native kernel
  when B*C*size(2)*size(3) <= 20480; such volumes are convolved as one batch of their two halves along a
  spatial axis, with halo rows (:func:`conv3d_by_halves`), which takes oneDNN (the same result).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def depth_last_kernel(weight: torch.Tensor) -> torch.Tensor:
    """A 3D kernel (O, I, kD, kH, kW) as the kernel (O, I, kH, kW, kD) for depth-last volumes (a view)."""
    return weight.permute(0, 1, 3, 4, 2)


def volumes_depth_last(tensor: torch.Tensor) -> bool:
    """Whether the cost volumes of a forward on ``tensor``'s device are depth-last (B, C, H, W, D): always,
    except in CPU inference (``torch.inference_mode``, as ``trainer predict`` runs), where they keep the
    official order (B, C, D, H, W) (both stored channels-last); a no-grad pass inside training keeps depth-last
    and its round-off. The mode is ``torch.inference_mode`` itself (not an argument) because every layer of
    the network must agree on it; in CPU inference oneDNN convolves the official order two to five times
    faster."""
    return not (torch.is_inference_mode_enabled() and tensor.device.type == "cpu")


NATIVE_CONV3D_LIMIT = 20480  # PyTorch's CPU dispatch: batch 1 and N*C*size(2)*size(3) <= this -> native kernel


def takes_native_conv3d(volume: torch.Tensor) -> bool:
    """Whether PyTorch's CPU dispatch would send a 3x3x3 convolution of ``volume`` (B, C, S2, S3, S4) to its
    slow native kernel instead of oneDNN (forward and backward): CPU, batch 1 and B*C*S2*S3 at most 20480
    (the native kernel is an order of magnitude slower on such volumes)."""
    b, c, s2, s3 = volume.shape[:4]
    return volume.device.type == "cpu" and b == 1 and b * c * s2 * s3 <= NATIVE_CONV3D_LIMIT


def halving_dim(volume: torch.Tensor, stride: int) -> int | None:
    """The spatial dim :func:`conv3d_by_halves` splits ``volume`` along: the first of H, W, D (dims 2, 3, 4
    depth-last; 3, 4, 2 in the official order: the halo rows cost least along the longer axes) whose size
    is a multiple of 2 * stride; None when there is none."""
    order = (2, 3, 4) if volumes_depth_last(volume) else (3, 4, 2)
    return next((dim for dim in order if volume.shape[dim] % (2 * stride) == 0), None)


def conv3d_by_halves(
    volume: torch.Tensor, weight: torch.Tensor, stride: int, bias: torch.Tensor | None = None, dim: int = 2
) -> torch.Tensor:
    """``F.conv3d(volume, weight, stride=stride, padding=1)`` (3x3x3 kernel, stride 1 or 2) as one
    convolution of a batch twice as large: the two halves of ``volume`` along spatial dim ``dim``, each with
    the rows of its neighbour (or zero padding) it needs, so that PyTorch's CPU dispatch takes oneDNN. Same
    result; size(dim) must be a multiple of 2 * stride."""
    rows = volume.shape[dim]
    pad = [0] * 6
    pad[2 * (4 - dim)] = pad[2 * (4 - dim) + 1] = 1
    padded = F.pad(volume, pad)  # size(dim) + 2
    extra = 2 if stride == 1 else 1  # halo rows a half's outputs read beyond their own
    halves = torch.cat((padded.narrow(dim, 0, rows // 2 + extra), padded.narrow(dim, rows // 2, rows // 2 + extra)))
    padding = [1, 1, 1]
    padding[dim - 2] = 0
    out = F.conv3d(halves, weight, bias, stride=stride, padding=padding)
    return torch.cat(out.chunk(2), dim=dim)


def conv_transpose3d_by_halves(
    volume: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, dim: int = 2
) -> torch.Tensor:
    """``F.conv_transpose3d(volume, weight, stride=2, padding=1, output_padding=1)`` (3x3x3 kernel, even
    size(dim)) as one transposed convolution of a batch twice as large (see :func:`conv3d_by_halves`): output
    row o reads input rows (o + 1 - k) / 2, so each half needs one row past its end (the second half: zeros)."""
    rows = volume.shape[dim]
    pad = [0] * 6
    pad[2 * (4 - dim) + 1] = 1
    padded = F.pad(volume, pad)  # size(dim) + 1
    halves = torch.cat((padded.narrow(dim, 0, rows // 2 + 1), padded.narrow(dim, rows // 2, rows // 2 + 1)))
    padding, output_padding = [1, 1, 1], [1, 1, 1]
    padding[dim - 2] = output_padding[dim - 2] = 0
    out = F.conv_transpose3d(halves, weight, bias, stride=2, padding=padding, output_padding=output_padding)
    return torch.cat(out.narrow(dim, 1, rows).chunk(2), dim=dim)


def conv3d_volume(
    volume: torch.Tensor, weight: torch.Tensor, stride: int = 1, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """A 3x3x3 convolution (padding 1) of a cost volume with an official-layout kernel (O, I, kD, kH, kW):
    the volume depth-last (B, C, H, W, D) or in the official order (see :func:`volumes_depth_last`), through
    oneDNN on the CPU (see :func:`takes_native_conv3d`)."""
    kernel = depth_last_kernel(weight) if volumes_depth_last(volume) else weight
    dim = halving_dim(volume, stride)
    if takes_native_conv3d(volume) and dim is not None:
        return conv3d_by_halves(volume, kernel, stride, bias, dim)
    return F.conv3d(volume, kernel, bias, stride=stride, padding=1)


def conv_transpose3d_volume(
    volume: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """A 3x3x3 transposed convolution (stride 2, padding 1, output padding 1: doubles each size) of a cost
    volume (as :func:`conv3d_volume`) with an official-layout kernel (I, O, kD, kH, kW), through oneDNN on
    the CPU."""
    kernel = depth_last_kernel(weight) if volumes_depth_last(volume) else weight
    dim = halving_dim(volume, 1)
    if takes_native_conv3d(volume) and dim is not None:
        return conv_transpose3d_by_halves(volume, kernel, bias, dim)
    return F.conv_transpose3d(volume, kernel, bias, stride=2, padding=1, output_padding=1)
