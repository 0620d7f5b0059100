"""The compiled CPU kernel of inference: CasMVSNet's variance cost volume in one pass (kernels/variance_volume.cpp).

In inference on the CPU, :func:`trainer.model.variance_volume` spent most of an inference in
grid_sample and in the arithmetic over the warped volumes it writes and reads again. The kernel samples
each source view at every reference pixel and depth (the same homography and bilinear taps as
:func:`common.geometry.homography_warp`, zeros outside, ``align_corners=True``) and writes the variance
over views straight into the channels-last volume (B, C, D, h, w) the 3D U-Net reads: no warped volume is
stored. Float32 only, 8 / 16 / 32 channels (CasMVSNet's), float round-off apart the eager values.

Built on first use with torch.utils.cpp_extension (needs a C++ compiler and ninja; about 10 s), optimised
for the CPU it runs on (``-march=native``; the build folder is named after the CPU's identity and the torch
version, so a shared home on mixed machines keeps one build per kind), threads from torch's pool
(``torch.set_num_threads``), ``-ffp-contract=off`` so that the coordinates are rounded as in PyTorch.
Where the build fails the eager code runs, with one warning naming the cause. ``SDA_MVS_CPU_KERNELS=0``
turns the kernel off (for comparisons).
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import warnings
from pathlib import Path

import torch

from common.geometry import full_precision

SOURCE = Path(__file__).with_name("kernels") / "variance_volume.cpp"
ENV_SWITCH = "SDA_MVS_CPU_KERNELS"
CHANNELS = (8, 16, 32)


def cpu_identity() -> str:
    """A short hash of what a ``-march=native`` build depends on: the machine, the CPU's model and feature
    flags (Linux: /proc/cpuinfo), the torch version."""
    parts = [platform.machine(), platform.processor(), torch.__version__]
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        lines = cpuinfo.read_text(errors="replace").splitlines()
        parts += sorted({line for line in lines if line.split(":")[0].strip() in ("model name", "flags", "Features")})
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:12]


@functools.cache
def kernel_loaded() -> bool:
    """Whether ``torch.ops.sda_mvs.variance_volume`` is usable in this process: builds (or finds the build
    of) the kernel once; False when ``SDA_MVS_CPU_KERNELS=0`` or the build fails (with a warning)."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return False
    try:
        from torch.utils.cpp_extension import load

        load(
            name=f"sda_mvs_cpu_kernels_{cpu_identity()}",
            sources=[str(SOURCE)],
            extra_cflags=["-O3", "-march=native", "-ffp-contract=off", "-fopenmp"],
            extra_ldflags=["-fopenmp"],
            is_python_module=False,
            verbose=False,
        )
    except Exception as error:  # no compiler, no ninja, an unknown -march: the eager code still works
        warnings.warn(
            f"the compiled CPU variance kernel ({SOURCE.name}) is not available, so inference runs the slower"
            f" eager code: {type(error).__name__}: {str(error).strip().splitlines()[-1] if str(error) else ''}",
            stacklevel=2,
        )
        return False
    return True


def kernel_applies(ref_feature: torch.Tensor, dtype: torch.dtype) -> bool:
    """Whether :func:`variance_volume` computes this volume: CPU inference (``torch.inference_mode``, as
    ``trainer predict`` runs; a no-grad pass inside training keeps the eager code and its round-off), float32
    volume, 8 / 16 / 32 channels, and the kernel built."""
    return (
        ref_feature.device.type == "cpu"
        and torch.is_inference_mode_enabled()
        and dtype == torch.float32
        and ref_feature.shape[1] in CHANNELS
        and kernel_loaded()
    )


def variance_volume(
    ref_feature: torch.Tensor, src_features: torch.Tensor, src_projs: torch.Tensor, ref_proj: torch.Tensor,
    hypotheses: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """The variance over all views of the features warped onto the hypotheses, by the compiled kernel.

    ref_feature (B, C, h, w), src_features (B, N, C, h, w) float32 (any memory layout); src_projs (B, N, 4, 4),
    ref_proj (B, 4, 4) projections at (h, w) (``[K 0; 0 1] @ E``, world->camera); hypotheses (B, D, h, w)
    float32 (a broadcast view is fine). Returns the volume (B, C, D, h, w) stored channels-last, as
    (B, D, h, w, C). RuntimeError when the kernel is not available (see :func:`kernel_applies`).
    """
    if not kernel_loaded():
        raise RuntimeError(f"the compiled CPU variance kernel is not available ({ENV_SWITCH}=0 or its build failed)")
    with full_precision(ref_feature):  # the geometry in float32, as homography_warp's
        relative = torch.matmul(src_projs.float(), torch.inverse(ref_proj.float()).unsqueeze(1))  # (B, N, 4, 4)
    rot = relative[..., :3, :3].contiguous()
    trans = relative[..., :3, 3].contiguous()
    ref = ref_feature.float().permute(0, 2, 3, 1).contiguous()  # (B, h, w, C)
    src = src_features.float().permute(0, 1, 3, 4, 2).contiguous()  # (B, N, h, w, C)
    volume = torch.ops.sda_mvs.variance_volume(ref, src, rot, trans, hypotheses.float())  # (B, D, h, w, C)
    return volume.permute(0, 4, 1, 2, 3)
