"""CasMVSNet (Gu et al., CVPR 2020), the SDA-MVS backbone, as published in alibaba/cascade-stereo:
``CascadeMVSNet(ndepths=[48, 32, 8], depth_interals_ratio=[4, 2, 1], cr_base_chs=[8, 8, 8], arch_mode="fpn")``
without refinement; ours is ``CascadeMVSNet(num_depths=(48, 32, 8), interval_ratios=(4, 2, 1),
base_channels=(8, 8, 8), cost_volume="auto")``, those defaults. Parameter names, shapes and order equal the
official ones, so its checkpoints load with ``strict=True`` and ours load into the official code.

Input convention (fixed, the official one)
- ``imgs`` (B, V, 3, H, W) float in [0, 1] (8-bit images divided by 255); view 0 is the reference. H and W
  must be multiples of 32 (the 3D U-Net halves the 1/4-size volume three times).
- ``proj_matrices`` {"stage1", "stage2", "stage3"}: (B, V, 2, 4, 4); ``[:, :, 0]`` the world->camera
  extrinsic, ``[:, :, 1, :3, :3]`` K at that stage's size (1/4, 1/2, 1 of H, W), pixel centres at integer
  coordinates. Sampling is bilinear with ``align_corners=True`` (see :mod:`common.geometry`).
- ``depth_values`` (B, D_total): the dataset's hypotheses (DTU: 192 from 425 mm in steps of 2.65 mm); only
  the first and last value and D_total are used. Base interval ``(last - first) / D_total`` (official code).
- Hypotheses per stage (``num_depths`` n, ``interval_ratios`` r; defaults 48 / 32 / 8 and 4 / 2 / 1):
  stage 1 spreads n planes evenly from first to last (its ratio is unused, as in the official code); stages
  2 and 3 centre n per-pixel hypotheses on the previous stage's depth (detached, bilinearly upsampled to
  H x W with ``align_corners=False``), from ``d - n/2 * r * interval`` to ``d + n/2 * r * interval`` in n
  steps, no clamping, then trilinearly resized to the stage size (``align_corners=False``), as the official
  code does. One deviation: the base interval is taken per sample (official: sample 0's for the batch).

Outputs: ``{"stage1": {"depth", "photometric_confidence", "depth_values", "prob_volume", "log_prob_volume"},
"stage2": ..., "stage3": ..., "depth", "photometric_confidence"}`` (top level = stage 3); depth (B, H_s, W_s)
in scene units, confidence in [0, 1], depth_values (B, D_s, H_s, W_s); prob_volume (B, D_s, H_s, W_s) the
softmax over D_s of the logits (as the official code) and log_prob_volume their log-softmax (for the
consistency KL), both left out with ``keep_prob_volumes=False``.

Batches: BatchNorm pools a batch's statistics (the official behaviour); within
:func:`per_sample_batch_norm` each sample is normalised as it would be alone at batch 1 (the paper's 8 GPUs
with batch 1 each), with the running statistics of sequential batch-1 passes.

Precision: under ``torch.autocast`` (bf16 / fp16) the convolutions run in low precision while the warping,
the variance cost volume, softmax, soft-argmin and confidence are computed in float32.

Modes: the same arithmetic as the official model in every mode, in other memory layouts and orders of
summation, so the outputs agree with it to float round-off, and each mode's bits are reproducible. What
selects a mode, and nothing else does:
- ``cost_volume`` (the constructor's, an attribute): which code computes the variance cost volume.
  ``cpu-kernel``: the compiled kernel of :mod:`trainer.cpu_kernels` (warp and variance in one pass, forward
  and backward, no warped volume stored); ``eager``: one autograd Function with a fused backward
  (:class:`VarianceVolume`), computed in the warped volumes' own (contiguous) layout and converted to
  depth-last once (:func:`to_depth_last`), the source views warped by one grid_sample call from
  channels_last feature maps (:func:`common.geometry.sampling_layout`), by depth chunks without autograd;
  ``auto`` (default): the kernel for CPU volumes where it builds (and ``SDA_MVS_CPU_KERNELS`` is not 0),
  else eager (CUDA, float16).
- Inference, that is eval mode with autograd off (``torch.no_grad`` or ``torch.inference_mode``): every
  BatchNorm is folded into its convolution's kernel and bias (:func:`folded_batch_norm`); on the CPU the
  feature pyramid runs channels_last. Training mode or autograd on: the official layout and BatchNorm.
- ``torch.inference_mode`` on the CPU (as ``trainer predict`` runs): the 3D U-Nets read volumes in the
  official order (B, C, D, H, W); otherwise (training, a no-grad pass inside training, other devices)
  depth-last (B, C, H, W, D). Both stored channels-last, through oneDNN on the CPU
  (:mod:`trainer.volume_conv`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function

from common.errors import DataError
from common.geometry import homography_warp, intrinsic_projection, sampling_layout
from common.runtime.checkpoints import load_torch_safely
from trainer import cpu_kernels
from trainer.choices import CostVolume
from trainer.volume_conv import conv3d_volume, conv_transpose3d_volume, volumes_depth_last

STAGES = ("stage1", "stage2", "stage3")
STAGE_DEPTHS = (48, 32, 8)  # the official ndepths: depth hypotheses per stage
INTERVAL_RATIOS = (4.0, 2.0, 1.0)  # the official depth_interals_ratio
BASE_CHANNELS = (8, 8, 8)  # the official cr_base_chs
STAGE_SCALES = (4, 2, 1)  # image size / stage size


# ----------------------------------------------------------------------------------------------- blocks


class SampleBatchNorm:
    """BatchNorm that can normalise each sample of a batch by its own statistics (a mixin for
    nn.BatchNorm2d / 3d; parameter and buffer names unchanged).

    With ``per_sample`` set (see :func:`per_sample_batch_norm`) and in training mode, a batch of B samples is
    normalised one sample at a time, each with the batch statistics it would get alone at batch 1 (the
    paper's setting, 8 GPUs with batch 1 each), and the running statistics take the B updates in sample order,
    exactly as B sequential batch-1 passes would leave them. Off (the default) or in eval mode it is the plain
    BatchNorm."""

    per_sample: bool = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.per_sample and self.training and x.shape[0] > 1):
            return super().forward(x)
        return torch.cat([super(SampleBatchNorm, self).forward(x[i : i + 1]) for i in range(x.shape[0])])


class BatchNorm2d(SampleBatchNorm, nn.BatchNorm2d):
    """nn.BatchNorm2d with the per-sample mode of :class:`SampleBatchNorm`."""


class BatchNorm3d(SampleBatchNorm, nn.BatchNorm3d):
    """nn.BatchNorm3d with the per-sample mode of :class:`SampleBatchNorm`."""


def uses_per_sample_batch_norm(module: nn.Module) -> bool:
    """Whether the BatchNorm layers of ``module`` are in per-sample mode (see :func:`per_sample_batch_norm`)."""
    return any(layer.per_sample for layer in module.modules() if isinstance(layer, SampleBatchNorm))


@contextlib.contextmanager
def per_sample_batch_norm(model: nn.Module) -> Iterator[None]:
    """Within the block, every :class:`SampleBatchNorm` of ``model`` in training mode normalises each sample of
    a batch by its own statistics, so a training forward (and backward) of B samples gives the same outputs,
    gradients and running statistics as B batch-1 passes in turn (float round-off apart: batched
    convolutions may sum in another order). The feature pyramid then runs once on all B x V images, sample by
    sample, so that its running statistics take their updates in the sequential order too. Restores the
    previous mode afterwards."""
    layers = [module for module in model.modules() if isinstance(module, SampleBatchNorm)]
    previous = [layer.per_sample for layer in layers]
    for layer in layers:
        layer.per_sample = True
    try:
        yield
    finally:
        for layer, mode in zip(layers, previous, strict=True):
            layer.per_sample = mode


def folded_batch_norm(
    weight: torch.Tensor, bn: nn.BatchNorm2d | nn.BatchNorm3d, out_dim: int = 0
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """In eval mode without autograd (inference): BatchNorm folded into the preceding bias-free convolution,
    the kernel ``weight`` scaled per output channel (``out_dim``: 0 for Conv, 1 for ConvTranspose) by
    weight / sqrt(var + eps) and the bias bn.bias - mean * that scale, so that the convolution's own bias
    applies the normalisation (no pass over its output; the same values, float round-off apart). None
    otherwise (training, autograd or no running statistics): then BatchNorm runs as it is."""
    if bn.training or torch.is_grad_enabled() or bn.running_var is None:
        return None
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    return weight * scale.to(weight.dtype).view(shape), bn.bias - bn.running_mean * scale


Convolution = Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]  # (x, weight, bias)


def conv_bn_relu(
    conv: Convolution, x: torch.Tensor, weight: torch.Tensor, bn: nn.BatchNorm2d | nn.BatchNorm3d, out_dim: int = 0
) -> torch.Tensor:
    """ReLU(bn(conv(x, weight))) for a bias-free convolution: BatchNorm folded into the kernel and bias in
    inference (:func:`folded_batch_norm`), else BatchNorm as it is, then an in-place ReLU."""
    folded = folded_batch_norm(weight, bn, out_dim)
    if folded is None:
        return F.relu(bn(conv(x, weight, None)), inplace=True)
    return conv(x, *folded).relu_()


class ConvBnReLU2d(nn.Module):
    """Conv2d (no bias) + BatchNorm2d + ReLU; the official ``Conv2d`` block (attributes ``conv``, ``bn``)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2, bias=False)
        self.bn = BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv = self.conv
        return conv_bn_relu(lambda v, w, b: F.conv2d(v, w, b, conv.stride, conv.padding), x, conv.weight, self.bn)


class ConvBnReLU3d(nn.Module):
    """3x3x3 Conv3d (no bias, padding 1) + BatchNorm3d + ReLU on cost volumes (see :func:`conv3d_volume`)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, 3, stride, padding=1, bias=False)
        self.bn = BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        stride = self.conv.stride[0]
        return conv_bn_relu(lambda v, w, b: conv3d_volume(v, w, stride, b), x, self.conv.weight, self.bn)


class DeconvBnReLU3d(nn.Module):
    """3x3x3 ConvTranspose3d (stride 2, padding 1, output padding 1: doubles each size) + BN + ReLU on cost
    volumes (see :func:`conv3d_volume`)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose3d(in_channels, out_channels, 3, 2, padding=1, output_padding=1, bias=False)
        self.bn = BatchNorm3d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return conv_bn_relu(conv_transpose3d_volume, x, self.conv.weight, self.bn, out_dim=1)


# ------------------------------------------------------------------------------------------ feature net


class FeaturePyramid(nn.Module):
    """The official ``FeatureNet`` in "fpn" mode, base 8 channels: an image (B, 3, H, W) -> features
    (32 ch at H/4, 16 ch at H/2, 8 ch at H), one per stage, coarse to fine."""

    out_channels = (32, 16, 8)

    def __init__(self, base: int = 8) -> None:
        super().__init__()
        self.conv0 = nn.Sequential(ConvBnReLU2d(3, base, 3), ConvBnReLU2d(base, base, 3))
        self.conv1 = nn.Sequential(
            ConvBnReLU2d(base, 2 * base, 5, stride=2),
            ConvBnReLU2d(2 * base, 2 * base, 3),
            ConvBnReLU2d(2 * base, 2 * base, 3),
        )
        self.conv2 = nn.Sequential(
            ConvBnReLU2d(2 * base, 4 * base, 5, stride=2),
            ConvBnReLU2d(4 * base, 4 * base, 3),
            ConvBnReLU2d(4 * base, 4 * base, 3),
        )
        self.out1 = nn.Conv2d(4 * base, 4 * base, 1, bias=False)
        self.inner1 = nn.Conv2d(2 * base, 4 * base, 1, bias=True)
        self.inner2 = nn.Conv2d(base, 4 * base, 1, bias=True)
        self.out2 = nn.Conv2d(4 * base, 2 * base, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(4 * base, base, 3, padding=1, bias=False)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """image (B, 3, H, W) -> features (coarse, middle, fine). Without autograd on the CPU (inference) the
        maps are channels_last, which oneDNN convolves and upsamples about twice as fast (the same values,
        float round-off apart); in training they keep the official layout, so its round-off."""
        if image.device.type == "cpu" and not torch.is_grad_enabled():
            image = image.contiguous(memory_format=torch.channels_last)
        conv0 = self.conv0(image)
        conv1 = self.conv1(conv0)
        conv2 = self.conv2(conv1)
        coarse = self.out1(conv2)
        top = F.interpolate(conv2, scale_factor=2.0, mode="nearest") + self.inner1(conv1)
        middle = self.out2(top)
        top = F.interpolate(top, scale_factor=2.0, mode="nearest") + self.inner2(conv0)
        fine = self.out3(top)
        return coarse, middle, fine


# --------------------------------------------------------------------------------------- regularisation


def add_skip(skip: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """skip + x, written into ``x`` without autograd (inference: no third volume); a new tensor otherwise
    (``x`` is a ReLU output its backward needs)."""
    return skip + x if torch.is_grad_enabled() else x.add_(skip)


class CostRegularization(nn.Module):
    """The official ``CostRegNet``: a 3D U-Net (base, 2, 4, 8 x base channels, additive skips), cost volume
    (depth-last (B, C, H, W, D), or (B, C, D, H, W) in CPU inference: :func:`volumes_depth_last`) ->
    probability logits (B, D, H, W). D, H, W must be multiples of 8."""

    def __init__(self, in_channels: int, base: int = 8) -> None:
        super().__init__()
        self.conv0 = ConvBnReLU3d(in_channels, base)
        self.conv1 = ConvBnReLU3d(base, 2 * base, stride=2)
        self.conv2 = ConvBnReLU3d(2 * base, 2 * base)
        self.conv3 = ConvBnReLU3d(2 * base, 4 * base, stride=2)
        self.conv4 = ConvBnReLU3d(4 * base, 4 * base)
        self.conv5 = ConvBnReLU3d(4 * base, 8 * base, stride=2)
        self.conv6 = ConvBnReLU3d(8 * base, 8 * base)
        self.conv7 = DeconvBnReLU3d(8 * base, 4 * base)
        self.conv9 = DeconvBnReLU3d(4 * base, 2 * base)
        self.conv11 = DeconvBnReLU3d(2 * base, base)
        self.prob = nn.Conv3d(base, 1, 3, stride=1, padding=1, bias=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        return self.from_first_layer(self.conv0(volume))

    def from_first_layer(self, conv0: torch.Tensor) -> torch.Tensor:
        """The network after its first layer, from that layer's output (so that a caller can release the
        cost volume first: :class:`CascadeMVSNet` does)."""
        conv2 = self.conv2(self.conv1(conv0))
        conv4 = self.conv4(self.conv3(conv2))
        x = self.conv6(self.conv5(conv4))
        x = add_skip(conv4, self.conv7(x))
        x = add_skip(conv2, self.conv9(x))
        x = add_skip(conv0, self.conv11(x))
        logits = conv3d_volume(x, self.prob.weight).squeeze(1)  # (B, H, W, D) or (B, D, H, W)
        return (logits.permute(0, 3, 1, 2) if volumes_depth_last(x) else logits).contiguous()


# ------------------------------------------------------------------------------------------ cost volume


def to_depth_last(volume: torch.Tensor) -> torch.Tensor:
    """A contiguous volume (B, C, D, H, W) -> the depth-last volume (B, C, H, W, D) in channels_last_3d
    memory, i.e. stored as (B, H, W, D, C), the layout oneDNN's 3D convolutions run fastest on. Two simple
    transposes (C last, then D after W) cost less than one general permutation copy. The input is released
    after the first copy (when the caller holds no other reference), so two volumes are alive at most."""
    channels_last = volume.permute(0, 2, 3, 4, 1).contiguous()  # (B, D, H, W, C)
    del volume
    return channels_last.permute(0, 2, 3, 1, 4).contiguous().permute(0, 4, 1, 2, 3)


def from_depth_last(volume: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_depth_last` (any depth-last input): a new contiguous (B, C, D, H, W) tensor."""
    channels_last = volume.permute(0, 4, 2, 3, 1).contiguous()  # (B, D, H, W, C)
    return channels_last.permute(0, 4, 1, 2, 3).clone(memory_format=torch.contiguous_format)


def volume_dtype(feature_dtype: torch.dtype) -> torch.dtype:
    """Cost volumes are float32 at least (float64 stays float64), also under autocast."""
    return torch.promote_types(feature_dtype, torch.float32)


def accumulate_variance(ref_feature: torch.Tensor, warped_volumes: Iterable[torch.Tensor]) -> torch.Tensor:
    """Variance over views of the reference feature (B, C, h, w), broadcast over D, and the warped source
    volumes (B, C, D, h, w): (sum of squares - sum^2 / N) / N from a running sum and squared sum, as
    CasMVSNet computes it. Returns a new contiguous (B, C, D, h, w) volume, float32 at least. The volumes are
    not modified; no autograd."""
    ref = ref_feature.to(volume_dtype(ref_feature.dtype)).unsqueeze(2)  # (B, C, 1, h, w)
    vol_sum = vol_sq_sum = None
    num_views = 1
    for warped in warped_volumes:
        if vol_sum is None:
            vol_sum, vol_sq_sum = ref + warped, torch.addcmul(ref * ref, warped, warped)
        else:
            vol_sum.add_(warped)
            vol_sq_sum.addcmul_(warped, warped)
        num_views += 1
        del warped
    if vol_sum is None:
        raise ValueError("the variance cost volume needs at least one source view")
    return vol_sq_sum.addcmul_(vol_sum, vol_sum, value=-1.0 / num_views).div_(num_views)


class VarianceVolume(torch.autograd.Function):
    """``to_depth_last(accumulate_variance(ref_feature, warped.unbind(1)))`` for the warped source volumes
    stacked (B, N, C, D, h, w), with a fused backward: with mean m of the N + 1 views, d var / d x_i =
    2 (x_i - m) / (N + 1). Saves its inputs only (no intermediate volumes)."""

    @staticmethod
    def forward(ctx, ref_feature: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(ref_feature, warped)
        return to_depth_last(accumulate_variance(ref_feature, warped.unbind(1)))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        ref_feature, warped = ctx.saved_tensors
        num_views = 1 + warped.shape[1]
        scaled_grad = from_depth_last(grad).mul_(2.0 / num_views)
        ref = ref_feature.to(scaled_grad.dtype).unsqueeze(2)
        mean = ref + warped[:, 0]
        for view in range(1, warped.shape[1]):
            mean.add_(warped[:, view])
        mean.div_(num_views)
        grad_warped = (warped - mean.unsqueeze(1)).mul_(scaled_grad.unsqueeze(1)) if ctx.needs_input_grad[1] else None
        grad_ref = mean.sub_(ref).mul_(scaled_grad).sum(2).neg_() if ctx.needs_input_grad[0] else None
        return (None if grad_ref is None else grad_ref.to(ref_feature.dtype), grad_warped)


def warp_source_views(
    src_features: torch.Tensor, src_projs: torch.Tensor, ref_proj: torch.Tensor, hypotheses: torch.Tensor
) -> torch.Tensor:
    """The N source views, features (B, N, C, h, w) and projections (B, N, 4, 4), warped onto the
    hypotheses by one :func:`common.geometry.homography_warp` call with the views as batch entries:
    (B, N, C, D, h, w). One call because PyTorch's CPU grid_sample (forward and backward) runs its batch
    entries in parallel and a single entry on one thread; every entry is computed as it would be alone."""
    b, n = src_features.shape[:2]
    references = ref_proj.unsqueeze(1).expand(b, n, 4, 4).flatten(0, 1)
    planes = hypotheses.unsqueeze(1).expand(b, n, *hypotheses.shape[1:]).flatten(0, 1)
    warped = homography_warp(src_features.flatten(0, 1), src_projs.flatten(0, 1), references, planes)
    return warped.unflatten(0, (b, n))


INFERENCE_CHUNK_ELEMENTS = 2**24  # elements of one depth chunk's warped views without autograd (64 MiB in float32)


def variance_volume(
    ref_feature: torch.Tensor,
    src_features: list[torch.Tensor],
    ref_proj: torch.Tensor,
    src_projs: list[torch.Tensor],
    hypotheses: torch.Tensor,
    backend: CostVolume = "auto",
) -> torch.Tensor:
    """Variance over all views (reference included) of the features warped onto the hypotheses.

    ref_feature, src_features[i] (B, C, h, w); ref_proj, src_projs[i] (B, 4, 4) projections at (h, w);
    hypotheses (B, D, h, w). Returns the cost volume, float32 at least, stored channels-last: depth-last
    (B, C, h, w, D) (see :func:`to_depth_last`), or (B, C, D, h, w) in CPU inference (see
    :func:`volumes_depth_last`); accumulated view by view with a running sum and squared sum. ``backend``
    (:func:`trainer.cpu_kernels.kernel_applies`) chooses the code: the compiled kernel of
    :mod:`trainer.cpu_kernels` computes it in one pass, differentiably (float round-off apart, the same
    values); the eager code by :class:`VarianceVolume` with autograd, and without it a chunk of depths at a
    time (about ``INFERENCE_CHUNK_ELEMENTS`` in a chunk's warped source views), each chunk's variance written
    into the output, so the working memory beside the output is about two chunks (the same values: every
    element is computed alone). ValueError for ``cpu-kernel`` where the kernel cannot run.
    """
    dtype = volume_dtype(ref_feature.dtype)
    projections = torch.stack(src_projs, 1)
    features = torch.stack([f.to(dtype) for f in src_features], 1)  # (B, N, C, h, w)
    if cpu_kernels.kernel_applies(ref_feature, dtype, backend):
        depth_last = volumes_depth_last(ref_feature)
        return cpu_kernels.variance_volume(
            ref_feature.to(dtype), features, projections, ref_proj, hypotheses, depth_last
        )
    ref_feature = ref_feature.contiguous()  # the layout of the warped volumes it is combined with
    # in grid_sample's layout (common.geometry.sampling_layout), made once for every chunk
    features = sampling_layout(features.flatten(0, 1)).unflatten(0, features.shape[:2])
    if torch.is_grad_enabled():
        return VarianceVolume.apply(ref_feature, warp_source_views(features, projections, ref_proj, hypotheses))
    b, c, h, w = ref_feature.shape
    num_depth = hypotheses.shape[1]
    chunk = max(1, INFERENCE_CHUNK_ELEMENTS // (b * len(src_features) * c * h * w))
    depth_last = volumes_depth_last(ref_feature)
    stored = (b, h, w, num_depth, c) if depth_last else (b, num_depth, h, w, c)
    volume = torch.empty(stored, dtype=dtype, device=ref_feature.device).permute(0, 4, 1, 2, 3)
    for first in range(0, num_depth, chunk):
        planes = hypotheses[:, first : first + chunk]
        warped = warp_source_views(features, projections, ref_proj, planes)
        variance = accumulate_variance(ref_feature, warped.unbind(1))  # (B, C, d, h, w)
        del warped
        if depth_last:
            volume[..., first : first + chunk] = variance.permute(0, 1, 3, 4, 2)
        else:
            volume[:, :, first : first + chunk] = variance
        del variance
    return volume


def depth_regression(prob_volume: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Soft-argmin: sum over D of prob (B, D, H, W) x values ((B, D) or (B, D, H, W)) -> (B, H, W)."""
    if values.dim() == 2:
        values = values[:, :, None, None]
    return torch.sum(prob_volume * values, dim=1)


def photometric_confidence(prob_volume: torch.Tensor) -> torch.Tensor:
    """Probability mass of bins i-1 .. i+2 around the expected bin index i (truncated to an integer and
    clamped, as in the official code), (B, D, H, W) -> (B, H, W). The official code sums every window of
    four bins (avg_pool3d) and picks one; here the four bins of each pixel are gathered and summed (the same
    values, float round-off apart, without a pass over the volume)."""
    num_depth = prob_volume.shape[1]
    bins = torch.arange(num_depth, device=prob_volume.device, dtype=prob_volume.dtype)
    index = depth_regression(prob_volume, bins.unsqueeze(0)).long().clamp(0, num_depth - 1)  # (B, H, W)
    window = index.unsqueeze(1) + torch.arange(-1, 3, device=index.device).view(1, 4, 1, 1)  # (B, 4, H, W)
    inside = (window >= 0) & (window < num_depth)
    mass = torch.gather(prob_volume, 1, window.clamp(0, num_depth - 1))
    return mass.masked_fill_(~inside, 0.0).sum(1)


# ----------------------------------------------------------------------------------------- hypotheses


def base_interval(depth_values: torch.Tensor) -> torch.Tensor:
    """Per-sample base interval (last - first) / D_total of depth_values (B, D_total), float64 (B,) as the
    official code's Python floats."""
    first, last = depth_values[:, 0].double(), depth_values[:, -1].double()
    return (last - first) / depth_values.shape[1]


def full_range_hypotheses(depth_values: torch.Tensor, num_depth: int, size: tuple[int, int]) -> torch.Tensor:
    """Stage-1 hypotheses: ``num_depth`` planes evenly from first to last of depth_values (B, D_total),
    expanded to (B, num_depth, h, w) (a broadcast view)."""
    first, last = depth_values[:, :1], depth_values[:, -1:]
    step = (last - first) / (num_depth - 1)
    steps = torch.arange(num_depth, device=depth_values.device, dtype=depth_values.dtype).unsqueeze(0)
    planes = first + steps * step  # (B, D)
    return planes[:, :, None, None].expand(*planes.shape, *size)


def local_hypotheses(
    prev_depth: torch.Tensor,
    interval: torch.Tensor,
    num_depth: int,
    image_size: tuple[int, int],
    size: tuple[int, int],
) -> torch.Tensor:
    """Stages 2/3: ``num_depth`` per-pixel hypotheses centred on the previous stage's depth (B, h', w').

    interval (B,) float64 is the stage's spacing ratio times the base interval. Computed as the official
    code does: previous depth (detached) bilinearly upsampled to the image size, range
    ``d +- num_depth/2 * interval`` split into ``num_depth - 1`` steps, trilinearly resized to ``size``
    (align_corners=False both times). Returns (B, num_depth, h, w).
    """
    depth = F.interpolate(prev_depth.detach().unsqueeze(1), image_size, mode="bilinear", align_corners=False)
    half_range = (num_depth / 2 * interval).to(depth.dtype)[:, None, None, None]
    low, high = depth - half_range, depth + half_range  # (B, 1, H, W)
    step = (high - low) / (num_depth - 1)
    steps = torch.arange(num_depth, device=depth.device, dtype=depth.dtype)[None, :, None, None]
    samples = low + steps * step  # (B, D, H, W)
    if tuple(size) == tuple(image_size):
        return samples  # the official trilinear resize to the same size is the identity
    resized = F.interpolate(samples.unsqueeze(1), (num_depth, *size), mode="trilinear", align_corners=False)
    return resized.squeeze(1)


# ------------------------------------------------------------------------------------------------ model


def view_projections(proj: torch.Tensor) -> list[torch.Tensor]:
    """(B, V, 2, 4, 4) extrinsic + K of one stage -> per view the (B, 4, 4) projection ``[K 0; 0 1] @ E``."""
    return [intrinsic_projection(proj[:, v, 1, :3, :3], proj[:, v, 0]) for v in range(proj.shape[1])]


class CascadeMVSNet(nn.Module):
    """CasMVSNet with its hyper-parameters, the official ones by default (see the module doc).

    - ``num_depths``: depth hypotheses per stage (official ``ndepths``), multiples of 8 (the 3D U-Net halves
      the depth axis three times).
    - ``interval_ratios``: each stage's hypothesis spacing in base intervals (official
      ``depth_interals_ratio``), > 0; stage 1's is unused (its hypotheses span the whole range).
    - ``base_channels``: base channels of each stage's 3D U-Net (official ``cr_base_chs``); other values
      change parameter shapes, so the official checkpoints and :func:`load_checkpoint` need the default.
    - ``cost_volume``: the variance cost volume's code, ``auto`` | ``eager`` | ``cpu-kernel``
      (:mod:`trainer.cpu_kernels`; the same values, float round-off apart); ``cpu-kernel`` raises ValueError
      in a forward on a device where the kernel cannot run.

    Three stages at 1/4, 1/2 and 1 of the image size; the official model's other options are fixed to the
    paper's: ``arch_mode="fpn"`` (feature base 8 channels), ``refine=False``, ``share_cr=False``,
    ``grad_method="detach"``. ValueError for hyper-parameters outside these limits.
    """

    def __init__(
        self,
        num_depths: tuple[int, ...] = STAGE_DEPTHS,
        interval_ratios: tuple[float, ...] = INTERVAL_RATIOS,
        base_channels: tuple[int, ...] = BASE_CHANNELS,
        cost_volume: CostVolume = "auto",
    ) -> None:
        super().__init__()
        given = {"num_depths": num_depths, "interval_ratios": interval_ratios, "base_channels": base_channels}
        for name, values in given.items():
            if len(values) != len(STAGES):
                raise ValueError(f"{name} needs one value per stage ({len(STAGES)}), got {tuple(values)}")
        if not all(isinstance(n, int) and n > 0 and n % 8 == 0 for n in num_depths):
            raise ValueError(f"num_depths must be positive multiples of 8, got {tuple(num_depths)}")
        if not all(0 < r < float("inf") for r in interval_ratios):
            raise ValueError(f"interval_ratios must be positive and finite, got {tuple(interval_ratios)}")
        if not all(isinstance(c, int) and c > 0 for c in base_channels):
            raise ValueError(f"base_channels must be positive integers, got {tuple(base_channels)}")
        self.num_depths = tuple(num_depths)
        self.interval_ratios = tuple(float(r) for r in interval_ratios)
        self.base_channels = tuple(base_channels)
        self.cost_volume = cpu_kernels.check_backend(cost_volume)
        self.feature = FeaturePyramid(base=8)
        self.cost_regularization = nn.ModuleList(
            CostRegularization(channels, base=base)
            for channels, base in zip(FeaturePyramid.out_channels, self.base_channels, strict=True)
        )

    def extra_repr(self) -> str:
        return (
            f"num_depths={self.num_depths}, interval_ratios={self.interval_ratios}, "
            f"base_channels={self.base_channels}, cost_volume={self.cost_volume!r}"
        )

    def forward(
        self,
        imgs: torch.Tensor,
        proj_matrices: dict[str, torch.Tensor],
        depth_values: torch.Tensor,
        keep_prob_volumes: bool = True,
        num_stages: int = len(STAGES),
    ) -> dict:
        """imgs (B, V, 3, H, W) in [0, 1]; proj_matrices {stage: (B, V, 2, 4, 4)}; depth_values (B, D_total).
        ``keep_prob_volumes=False`` leaves the probability volumes out of the outputs (saves memory);
        ``num_stages`` < 3 stops after that many stages (outputs["depth"] is then the last one's)."""
        if not 1 <= num_stages <= len(STAGES):
            raise ValueError(f"num_stages must be 1..{len(STAGES)}, got {num_stages}")
        num_views, height, width = imgs.shape[1], imgs.shape[3], imgs.shape[4]
        if height % 32 or width % 32:
            raise ValueError(f"image size {width}x{height} is not a multiple of 32")
        with record_function("feature"):
            if uses_per_sample_batch_norm(self.feature):
                # every image alone, in the order of sequential batch-1 passes (sample by sample, view by view)
                levels = [level.unflatten(0, imgs.shape[:2]) for level in self.feature(imgs.flatten(0, 1))]
                per_view = [tuple(level[:, v] for level in levels) for v in range(num_views)]
            else:
                per_view = [self.feature(imgs[:, v]) for v in range(num_views)]
        interval = base_interval(depth_values)
        outputs: dict = {}
        depth = None
        for index, stage in enumerate(STAGES[:num_stages]):
            scale, num_depth = STAGE_SCALES[index], self.num_depths[index]
            size = (height // scale, width // scale)
            with record_function(f"{stage}.hypotheses"):
                if depth is None:
                    hypotheses = full_range_hypotheses(depth_values, num_depth, size)
                else:
                    stage_interval = self.interval_ratios[index] * interval
                    hypotheses = local_hypotheses(depth, stage_interval, num_depth, (height, width), size)
            features = [view[index] for view in per_view]
            projections = view_projections(proj_matrices[stage])
            with record_function(f"{stage}.variance"):
                volume = variance_volume(
                    features[0], features[1:], projections[0], projections[1:], hypotheses, self.cost_volume
                )
            with record_function(f"{stage}.regularization"):
                regularization = self.cost_regularization[index]
                first_layer = regularization.conv0(volume)
                del volume  # the largest tensor of the stage; without autograd nothing else holds it
                logits = regularization.from_first_layer(first_layer)
                del first_layer
            with record_function(f"{stage}.regression"):
                logits = logits.float()
                prob_volume = F.softmax(logits, dim=1)
                depth = depth_regression(prob_volume, hypotheses)
                with torch.no_grad():
                    confidence = photometric_confidence(prob_volume)
            outputs[stage] = {"depth": depth, "photometric_confidence": confidence, "depth_values": hypotheses}
            if keep_prob_volumes:
                outputs[stage]["prob_volume"] = prob_volume
                outputs[stage]["log_prob_volume"] = F.log_softmax(logits, dim=1)
        outputs["depth"] = outputs[stage]["depth"]
        outputs["photometric_confidence"] = outputs[stage]["photometric_confidence"]
        return outputs


def count_parameters(model: nn.Module) -> int:
    """Number of learnable parameters (934,304 for :class:`CascadeMVSNet` with its default base channels)."""
    return sum(p.numel() for p in model.parameters())


# ------------------------------------------------------------------------------------------ checkpoints


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Read a CasMVSNet checkpoint, ``{"model": state_dict, ...}`` (official and ours) or a bare state_dict,
    ``module.`` prefixes (DDP) removed. Returns the state_dict, checked against :class:`CascadeMVSNet` with
    its default base channels (keys and shapes) so that ``load_state_dict(..., strict=True)`` succeeds.
    Raises DataError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "checkpoint file not found")
    checkpoint = load_torch_safely(path, map_location)
    state = checkpoint.get("model", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DataError(path, "expected a state_dict or a dict with a 'model' state_dict")
    state = {key.removeprefix("module."): value for key, value in state.items()}
    check_state_dict(path, state)
    return state


def check_state_dict(path: str | Path, state: dict[str, torch.Tensor]) -> None:
    """Raise DataError listing missing / unexpected keys and shape mismatches against CascadeMVSNet."""
    with torch.device("meta"):
        expected = {key: tuple(value.shape) for key, value in CascadeMVSNet().state_dict().items()}
    missing = [key for key in expected if key not in state]
    unexpected = [key for key in state if key not in expected]
    mismatched = [
        f"{key} {tuple(state[key].shape)} (expected {shape})"
        for key, shape in expected.items()
        if key in state and tuple(state[key].shape) != shape
    ]
    problems = [
        f"{what}: {', '.join(items)}"
        for what, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatch", mismatched))
        if items
    ]
    if problems:
        raise DataError(path, "not a CasMVSNet (fpn, 48/32/8) checkpoint; " + "; ".join(problems))
