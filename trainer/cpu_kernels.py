"""The compiled CPU kernel of CasMVSNet's variance cost volume, forward and backward
(kernels/variance_volume.cpp).

:func:`trainer.model.variance_volume` in eager PyTorch warps every source view onto every hypothesis with
grid_sample, stores the warped volumes (for the backward too) and reads them again for the running sums. The
kernel samples each source view at every reference pixel and depth (the same homography and bilinear taps as
:func:`common.geometry.homography_warp`, zeros outside, ``align_corners=True``) and writes the variance over
views straight into the channels-last volume the 3D U-Net reads; its backward samples again and sends each
view's gradient to its four taps. No warped volume is stored. Float32 (and float64, for gradcheck), 8 / 16 /
32 channels (CasMVSNet's); float round-off apart the eager values and gradients.

Built on first use with torch.utils.cpp_extension (needs a C++ compiler and ninja; about 15 s), optimised
for the CPU it runs on (``-march=native``; the library is named after the source, the CPU's identity and the
torch version, so a shared home on mixed machines keeps one build per kind), threads from torch's pool
(``torch.set_num_threads``), ``-ffp-contract=off`` so that the coordinates are rounded as in PyTorch. Each
build runs in a fresh folder of its own and publishes the library by an atomic rename, so a process killed
while it builds (a SIGKILL leaves torch's ``lock`` file behind, on which every later ``load`` of that folder
would wait for ever) blocks nobody: the next process builds again (the killed build's folder, about 0.5 MB,
stays). The backward's source gradients go to one buffer per thread, summed in thread order: deterministic
for a thread count.

Which code computes a cost volume is one explicit setting, the model's ``cost_volume``
(:data:`trainer.choices.CostVolume`; ``trainer fit --cost-volume``, ``trainer predict --cost-volume``):

- ``auto`` (the default): the kernel where it applies (a CPU volume, float32 or float64, 8 / 16 / 32
  channels), the kernel builds and ``SDA_MVS_CPU_KERNELS`` is not 0 (:mod:`common.runtime.environment`); else the
  eager code, after one warning naming the cause when the build failed;
- ``eager``: never the kernel (the code CUDA runs);
- ``cpu-kernel``: always the kernel; a volume it cannot compute (another device, ``SDA_MVS_CPU_KERNELS=0``, a
  failed build) is refused with a ValueError saying why (:func:`check_backend` says it before any work).
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import sys
import tempfile
import warnings
from pathlib import Path

import torch

from common.geometry import full_precision
from common.options import check_choice
from common.runtime import environment
from trainer.choices import CostVolume

SOURCE = Path(__file__).with_name("kernels") / "variance_volume.cpp"
ENV_SWITCH = environment.CPU_KERNELS_ENV
CHANNELS = (8, 16, 32)
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fopenmp")


def build_identity() -> str:
    """A short hash of what a build depends on: the kernel's source, its flags, the torch version and, for
    ``-march=native``, the machine and the CPU's model and feature flags (Linux: /proc/cpuinfo). Builds of
    other sources (another checkout) or CPUs keep folders of their own."""
    parts = [SOURCE.read_text(), *CFLAGS, platform.machine(), platform.processor(), torch.__version__]
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        lines = cpuinfo.read_text(errors="replace").splitlines()
        parts += sorted({line for line in lines if line.split(":")[0].strip() in ("model name", "flags", "Features")})
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:12]


def library_path() -> Path:
    """Where the built kernel is published: ``$TORCH_EXTENSIONS_DIR`` (by default torch's
    ``~/.cache/torch_extensions``) / ``py<major><minor>_cpu/sda_mvs_cpu_kernels/<name>.so``."""
    from torch.utils.cpp_extension import get_default_build_root

    root = environment.torch_extensions_dir() or Path(get_default_build_root())
    version = f"py{sys.version_info.major}{sys.version_info.minor}_cpu"
    return root / version / "sda_mvs_cpu_kernels" / f"sda_mvs_cpu_kernels_{build_identity()}.so"


def build_and_load(library: Path) -> None:
    """Compiles the kernel in a fresh folder beside ``library``, loads it and publishes it there by an atomic
    rename (processes building at once each build their own; the last rename wins, with the same file)."""
    from torch.utils.cpp_extension import load

    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".build-", dir=library.parent) as build_dir:
        load(
            name=library.stem,
            sources=[str(SOURCE)],
            extra_cflags=list(CFLAGS),
            extra_ldflags=["-fopenmp"],
            build_directory=build_dir,
            is_python_module=False,
            verbose=False,
        )
        os.replace(Path(build_dir) / library.name, library)  # loaded already; the mapping outlives the rename


@functools.cache
def build_problem() -> str | None:
    """None when ``torch.ops.sda_mvs.variance_volume`` is usable in this process: loads the published build of
    the kernel, or builds it first (once per process); else why not (no compiler, no ninja, an unknown
    -march: the build's last error line), said once in a warning too (``auto`` then runs the eager code)."""
    try:
        library = library_path()
        if library.is_file():
            torch.ops.load_library(str(library))
        else:
            build_and_load(library)
    except Exception as error:  # the eager code still works
        problem = f"{type(error).__name__}: {(str(error).strip().splitlines() or [''])[-1]}"
        warnings.warn(
            f"the compiled CPU variance kernel ({SOURCE.name}) is not available, so cost_volume auto computes the"
            f" cost volumes with the slower eager code: {problem}",
            stacklevel=2,
        )
        return problem
    return None


def kernel_loaded() -> bool:
    """Whether ``auto`` may use the kernel in this process: ``SDA_MVS_CPU_KERNELS`` is not 0 and the kernel
    is built (:func:`build_problem`)."""
    return environment.cpu_kernels_allowed() and build_problem() is None


def device_problem(device: torch.device | str) -> str | None:
    """Why the kernel cannot compute cost volumes on ``device`` in this process (not the CPU,
    ``SDA_MVS_CPU_KERNELS=0``, a failed build: built here first), or None."""
    if torch.device(device).type != "cpu":
        return f"it runs on the CPU only, not {device}"
    if not environment.cpu_kernels_allowed():
        return f"{ENV_SWITCH}=0 turns it off"
    problem = build_problem()
    return None if problem is None else f"its build ({SOURCE.name}) failed: {problem}"


def kernel_problem(ref_feature: torch.Tensor, dtype: torch.dtype) -> str | None:
    """Why the kernel cannot compute the volume of ``ref_feature`` (B, C, h, w) in ``dtype``, or None: it
    takes float32 and float64 volumes of 8, 16 or 32 channels on the CPU (:func:`device_problem`)."""
    if dtype not in (torch.float32, torch.float64):
        return f"it computes float32 and float64 volumes only, not {dtype}"
    if ref_feature.shape[1] not in CHANNELS:
        return f"it takes {', '.join(map(str, CHANNELS))} channels, not {ref_feature.shape[1]}"
    return device_problem(ref_feature.device)


def check_backend(backend: str, device: torch.device | str | None = None) -> CostVolume:
    """``backend`` when it is a :data:`trainer.choices.CostVolume` and, for ``cpu-kernel`` with ``device``
    given, the kernel can run there (:func:`device_problem`, which builds it first); ValueError saying why
    otherwise."""
    check_choice("cost_volume", backend, CostVolume)
    problem = None if backend != "cpu-kernel" or device is None else device_problem(device)
    if problem is not None:
        raise ValueError(f"cost_volume cpu-kernel cannot be used: {problem} (auto or eager can)")
    return backend


def backend_used(backend: str, device: torch.device | str) -> str:
    """The code that ``backend`` computes CasMVSNet's float32 cost volumes on ``device`` with, ``cpu-kernel``
    or ``eager`` (for records); ValueError as :func:`check_backend`."""
    check_backend(backend, device)
    return "eager" if backend == "eager" or device_problem(device) is not None else "cpu-kernel"


def kernel_applies(ref_feature: torch.Tensor, dtype: torch.dtype, backend: str = "auto") -> bool:
    """Whether :func:`variance_volume` computes this volume under ``backend`` (see the module doc): never for
    ``eager``; where :func:`kernel_problem` finds none for ``auto``; always for ``cpu-kernel``, which raises
    ValueError saying why where it cannot."""
    check_choice("cost_volume", backend, CostVolume)
    if backend == "eager":
        return False
    problem = kernel_problem(ref_feature, dtype)
    if problem is not None and backend == "cpu-kernel":
        raise ValueError(f"cost_volume cpu-kernel cannot compute this volume: {problem}")
    return problem is None


class KernelVariance(torch.autograd.Function):
    """The kernel's volume as stored ((B, D, h, w, C), or (B, h, w, D, C) depth-last) from channels-last
    features ref (B, h, w, C) and src (B, N, h, w, C); its backward is the kernel's too (it samples again:
    nothing but the inputs is saved). No gradient for the geometry (as in CasMVSNet)."""

    @staticmethod
    def forward(ctx, ref, src, rot, trans, hypotheses, depth_last: bool) -> torch.Tensor:
        ctx.save_for_backward(ref, src, rot, trans, hypotheses)
        ctx.depth_last = depth_last
        return torch.ops.sda_mvs.variance_volume(ref, src, rot, trans, hypotheses, depth_last)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        ref, src, rot, trans, hypotheses = ctx.saved_tensors
        need_ref, need_src = ctx.needs_input_grad[:2]
        grad_ref, grad_src = torch.ops.sda_mvs.variance_volume_backward(
            grad.contiguous(), ref, src, rot, trans, hypotheses, ctx.depth_last, need_ref, need_src
        )
        return (grad_ref if need_ref else None), (grad_src if need_src else None), None, None, None, None


def variance_volume(
    ref_feature: torch.Tensor,
    src_features: torch.Tensor,
    src_projs: torch.Tensor,
    ref_proj: torch.Tensor,
    hypotheses: torch.Tensor,
    depth_last: bool,
) -> torch.Tensor:
    """The variance over all views of the features warped onto the hypotheses, by the compiled kernel,
    differentiable in the features.

    ref_feature (B, C, h, w), src_features (B, N, C, h, w) float32 or float64 (any memory layout); src_projs
    (B, N, 4, 4), ref_proj (B, 4, 4) projections at (h, w) (``[K 0; 0 1] @ E``, world->camera); hypotheses
    (B, D, h, w) (a broadcast view is fine). Returns the volume stored channels-last: (B, C, D, h, w), or
    depth-last (B, C, h, w, D) with ``depth_last``. RuntimeError when the kernel does not build (callers
    choose it by :func:`kernel_applies`).
    """
    problem = build_problem()
    if problem is not None:
        raise RuntimeError(f"the compiled CPU variance kernel is not available: its build failed: {problem}")
    dtype = ref_feature.dtype
    with full_precision(ref_feature):  # the geometry in the features' precision, as homography_warp's
        relative = torch.matmul(src_projs.to(dtype), torch.inverse(ref_proj.to(dtype)).unsqueeze(1))  # (B, N, 4, 4)
    rot = relative[..., :3, :3].contiguous()
    trans = relative[..., :3, 3].contiguous()
    ref = ref_feature.permute(0, 2, 3, 1).contiguous()  # (B, h, w, C)
    src = src_features.to(dtype).permute(0, 1, 3, 4, 2).contiguous()  # (B, N, h, w, C)
    volume = KernelVariance.apply(ref, src, rot, trans, hypotheses.detach().to(dtype), depth_last)
    return volume.permute(0, 4, 1, 2, 3)  # (B, C, D, h, w) or (B, C, h, w, D), as stored
