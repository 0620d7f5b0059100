"""The compiled CPU variance kernel (trainer.cpu_kernels): against a float64 warp and torch.var, its gradients
by gradcheck and against the float32 eager path (values too), determinism, its edge cases, its use by the
model under each cost_volume setting (and that setting's checks and record), the fall-back when it cannot be
built, and a build killed midway."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from common.geometry import homography_warp, intrinsic_projection
from tests.base import EXACT, FLOAT32
from trainer import cpu_kernels
from trainer.config import RESUMABLE_CHANGES, FitConfig, build_config, changed_settings, flag_of, to_record
from trainer.model import CascadeMVSNet, VarianceVolume, variance_volume, warp_source_views


def stage_inputs(batch: int, views: int, channels: int, depths: int, h: int, w: int, planes: bool, seed: int):
    """Features (reference, sources) and projections of nearby cameras looking at depths 4-6, hypotheses
    (B, D, h, w): planes broadcast from (B, D) (stage 1) or per pixel (stages 2, 3)."""
    gen = torch.Generator().manual_seed(seed)
    ref = torch.randn(batch, channels, h, w, generator=gen)
    sources = [torch.randn(batch, channels, h, w, generator=gen) for _ in range(views)]
    k = torch.tensor([[1.1 * w, 0.0, (w - 1) / 2], [0.0, 1.1 * w, (h - 1) / 2], [0.0, 0.0, 1.0]]).expand(batch, 3, 3)

    def camera(index: int) -> torch.Tensor:
        extrinsic = torch.eye(4).repeat(batch, 1, 1)
        angle = 0.2 * index * (torch.rand(batch, generator=gen) - 0.5)
        extrinsic[:, 0, 0], extrinsic[:, 0, 2] = torch.cos(angle), torch.sin(angle)
        extrinsic[:, 2, 0], extrinsic[:, 2, 2] = -torch.sin(angle), torch.cos(angle)
        extrinsic[:, :3, 3] = 1.5 * index * (torch.rand(batch, 3, generator=gen) - 0.5)
        return intrinsic_projection(k, extrinsic)

    ref_proj, src_projs = camera(0), [camera(i + 1) for i in range(views)]
    if planes:
        values = torch.linspace(4.0, 6.0, depths).expand(batch, depths)
        hypotheses = values[:, :, None, None].expand(batch, depths, h, w)
    else:
        hypotheses = 4.0 + 2.0 * torch.rand(batch, depths, h, w, generator=gen)
    return ref, sources, ref_proj, src_projs, hypotheses


def float64_variance(ref, sources, ref_proj, src_projs, hypotheses) -> torch.Tensor:
    """torch.var over views of the float64 warps (common.geometry.homography_warp, checked against a
    per-pixel loop in test_geometry): (B, C, D, h, w)."""
    depth = hypotheses.shape[1]
    planes = hypotheses.double()
    warped = [
        homography_warp(s.double(), p.double(), ref_proj.double(), planes)
        for s, p in zip(sources, src_projs, strict=True)
    ]
    stacked = torch.stack([ref.double().unsqueeze(2).expand(-1, -1, depth, -1, -1), *warped])
    return stacked.var(0, unbiased=False)


def kernel_volume(ref, sources, ref_proj, src_projs, hypotheses, depth_last: bool = False) -> torch.Tensor:
    """The kernel's volume (B, C, D, h, w), or depth-last (B, C, h, w, D)."""
    stacked, projections = torch.stack(sources, 1), torch.stack(src_projs, 1)
    return cpu_kernels.variance_volume(ref, stacked, projections, ref_proj, hypotheses, depth_last)


def test_the_kernel_is_built_on_this_machine() -> None:
    """CI has a compiler and ninja: the kernel must build here (not silently fall back)."""
    assert cpu_kernels.kernel_loaded()


@pytest.mark.parametrize("channels", cpu_kernels.CHANNELS)
@pytest.mark.parametrize(("views", "planes"), [(1, True), (3, False)], ids=["1 source, planes", "3 sources, per pixel"])
def test_kernel_equals_the_variance_of_float64_warps(channels: int, views: int, planes: bool) -> None:
    inputs = stage_inputs(2, views, channels, 5, 12, 20, planes, seed=channels + views)
    expected = float64_variance(*inputs)
    ours = kernel_volume(*inputs)
    ref_proj, hypotheses = inputs[2], inputs[4]
    warped = torch.stack(
        [homography_warp(f, p, ref_proj, hypotheses) for f, p in zip(inputs[1], inputs[3], strict=True)]
    )
    assert 0.02 < (warped == 0).float().mean() < 0.5  # some samples fall outside the source images
    assert ours.dtype == torch.float32 and ours.shape == expected.shape
    torch.testing.assert_close(ours.double(), expected, rtol=1e-4, atol=2e-3)


@pytest.mark.parametrize("depth_last", [False, True], ids=["official order", "depth-last"])
def test_kernel_gradients_pass_gradcheck(depth_last: bool) -> None:
    ref, sources, ref_proj, src_projs, hypotheses = stage_inputs(1, 2, 8, 3, 4, 5, False, seed=6)
    ref = ref.double().requires_grad_(True)
    src = torch.stack(sources, 1).double().requires_grad_(True)
    projections, planes = torch.stack(src_projs, 1).double(), hypotheses.double()

    def volume(r: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return cpu_kernels.variance_volume(r, s, projections, ref_proj.double(), planes, depth_last)

    assert torch.autograd.gradcheck(volume, (ref, src))


def test_kernel_equals_the_float32_eager_volume_and_gradients() -> None:
    """Against the eager composition (one grid_sample warp of the sources, trainer.model.VarianceVolume), in
    float32: float round-off apart the same volume, layout and gradients; and the same bits twice."""
    ref, sources, ref_proj, src_projs, hypotheses = stage_inputs(2, 3, 16, 8, 16, 24, False, seed=3)
    upstream = torch.randn(2, 16, 16, 24, 8, generator=torch.Generator().manual_seed(0))
    results = []
    for use_kernel in (True, True, False):
        leaves = [f.clone().requires_grad_(True) for f in (ref, *sources)]
        if use_kernel:
            volume = variance_volume(leaves[0], leaves[1:], ref_proj, src_projs, hypotheses)  # autograd: depth-last
        else:
            stacked, projections = torch.stack(leaves[1:], 1), torch.stack(src_projs, 1)
            volume = VarianceVolume.apply(leaves[0], warp_source_views(stacked, projections, ref_proj, hypotheses))
        assert volume.shape == upstream.shape and volume.is_contiguous(memory_format=torch.channels_last_3d)
        (volume * upstream).sum().backward()
        results.append([volume.detach(), *(leaf.grad for leaf in leaves)])
    for ours, again, eager in zip(*results, strict=True):
        torch.testing.assert_close(ours, again, **EXACT)
        torch.testing.assert_close(ours, eager, **FLOAT32)
    with torch.inference_mode():  # CPU inference: the official order, the same values
        inference = variance_volume(ref, sources, ref_proj, src_projs, hypotheses)
    assert inference.shape == (2, 16, 8, 16, 24) and inference.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(inference.permute(0, 1, 3, 4, 2), results[0][0], **EXACT)


def test_points_on_the_source_camera_plane_read_zeros() -> None:
    """A sample whose source depth is exactly 0 has non-finite coordinates; the kernel reads zeros there
    (grid_sample's CPU kernel would give NaN), so the variance is that of the reference and zeros."""
    ref, sources, ref_proj, _, _ = stage_inputs(1, 1, 8, 2, 6, 8, True, seed=4)
    hypotheses = torch.zeros(1, 2, 6, 8)  # depth 0 with the source at the reference's centre: z = 0
    volume = kernel_volume(ref, sources, ref_proj, [ref_proj.clone()], hypotheses)
    expected = (ref / 2).square().unsqueeze(2).expand_as(volume)  # var(r, 0) = r^2 / 4
    assert torch.isfinite(volume).all()
    torch.testing.assert_close(volume, expected, rtol=1e-6, atol=0)


def test_the_model_uses_the_kernel_on_the_cpu(casmvsnet_fixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every stage's volume comes from the kernel, in training (depth-last) and in inference (the official
    order), with cost_volume auto and cpu-kernel; never with eager, nor with auto under SDA_MVS_CPU_KERNELS=0.
    The outputs' agreement with the official model is test_model's, the backends' with each other too."""
    calls = []
    original = cpu_kernels.variance_volume
    monkeypatch.setattr(cpu_kernels, "variance_volume", lambda *a: calls.append(a[-1]) or original(*a))
    inputs = (casmvsnet_fixture["imgs"][..., :64, :64], casmvsnet_fixture["proj_matrices"])
    inputs += (casmvsnet_fixture["depth_values"],)

    def kernel_calls(cost_volume: str) -> list[bool]:
        calls.clear()
        torch.manual_seed(0)
        model = CascadeMVSNet(cost_volume=cost_volume)
        model(*inputs)
        with torch.inference_mode():
            model.eval()(*inputs)
        return list(calls)

    assert kernel_calls("auto") == kernel_calls("cpu-kernel") == [True] * 3 + [False] * 3  # depth_last
    assert kernel_calls("eager") == []
    monkeypatch.setenv(cpu_kernels.ENV_SWITCH, "0")
    assert kernel_calls("auto") == []


def test_cpu_kernel_is_refused_where_it_cannot_run_and_auto_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """``cpu-kernel`` raises ValueError saying why (device, channels, SDA_MVS_CPU_KERNELS=0; a failed build:
    the no-compiler test below) where ``auto`` takes the eager code and ``eager`` never the kernel."""
    monkeypatch.delenv(cpu_kernels.ENV_SWITCH, raising=False)
    elsewhere = torch.empty(1, 8, 4, 4, device="meta")
    with pytest.raises(ValueError, match="cpu-kernel cannot compute this volume: it runs on the CPU only, not meta"):
        cpu_kernels.kernel_applies(elsewhere, torch.float32, "cpu-kernel")
    with pytest.raises(ValueError, match="it takes 8, 16, 32 channels, not 3"):
        cpu_kernels.kernel_applies(torch.zeros(1, 3, 4, 4), torch.float32, "cpu-kernel")
    assert not cpu_kernels.kernel_applies(elsewhere, torch.float32, "auto")
    assert not cpu_kernels.kernel_applies(torch.zeros(1, 8, 4, 4), torch.float32, "eager")
    assert cpu_kernels.kernel_applies(torch.zeros(1, 8, 4, 4), torch.float32, "cpu-kernel")
    with pytest.raises(ValueError, match="cost_volume cpu-kernel cannot be used: it runs on the CPU only, not cuda"):
        cpu_kernels.check_backend("cpu-kernel", "cuda")
    assert [cpu_kernels.backend_used(b, "cpu") for b in ("auto", "eager", "cpu-kernel")] == [
        "cpu-kernel",
        "eager",
        "cpu-kernel",
    ]
    assert cpu_kernels.backend_used("auto", "cuda") == "eager"
    monkeypatch.setenv(cpu_kernels.ENV_SWITCH, "0")
    assert cpu_kernels.backend_used("auto", "cpu") == "eager"
    with pytest.raises(ValueError, match="cpu-kernel cannot be used: SDA_MVS_CPU_KERNELS=0 turns it off"):
        cpu_kernels.check_backend("cpu-kernel", "cpu")
    monkeypatch.setenv(cpu_kernels.ENV_SWITCH, "yes")
    with pytest.raises(ValueError, match="SDA_MVS_CPU_KERNELS must be 0 or 1, got 'yes'"):
        cpu_kernels.backend_used("auto", "cpu")
    with pytest.raises(ValueError, match="cost_volume must be one of auto, eager, cpu-kernel, got 'fast'"):
        cpu_kernels.check_backend("fast")


def test_the_cost_volume_is_a_fit_setting_recorded_with_the_run() -> None:
    """One FitConfig setting (its --cost-volume flag, config-file key and record), checked as a choice; a
    resumed run may change it (the same values to round-off), and a checkpoint without it counts as auto."""
    assert to_record(FitConfig())["cost_volume"] == "auto"
    assert flag_of("cost_volume") == "--cost-volume"
    config = build_config(cli={"data": "d", "out": "o", "cost_volume": "eager"})
    assert config.cost_volume == "eager" and to_record(config)["cost_volume"] == "eager"
    with pytest.raises(ValueError, match="--cost-volume must be one of auto, eager, cpu-kernel, got 'fast'"):
        build_config(cli={"data": "d", "out": "o", "cost_volume": "fast"})
    assert "cost_volume" in RESUMABLE_CHANGES
    older = {key: value for key, value in to_record(FitConfig()).items() if key != "cost_volume"}
    assert changed_settings(older, FitConfig()) == []


def test_without_a_compiler_the_volume_comes_from_the_eager_code_after_a_warning(tmp_path) -> None:
    """A machine where the build fails (here: no such C++ compiler) gets one warning naming the kernel,
    and the variance volume from the eager code."""
    script = (
        "import warnings, torch\n"
        "from trainer import cpu_kernels\n"
        "from trainer.model import variance_volume\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    ref = torch.rand(1, 8, 8, 8)\n"
        "    proj = torch.eye(4).unsqueeze(0)\n"
        "    with torch.inference_mode():\n"
        "        volume = variance_volume(ref, [ref.clone()], proj, [proj], torch.ones(1, 4, 8, 8))\n"
        "print(cpu_kernels.kernel_loaded(), tuple(volume.shape), float(volume.abs().max()))\n"
        "print([str(w.message) for w in caught])\n"
        "try:\n"
        "    cpu_kernels.check_backend('cpu-kernel', 'cpu')\n"
        "except ValueError as error:\n"
        "    print(error)\n"
    )
    env = {**os.environ, "CXX": str(tmp_path / "no-such-c++"), "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext")}
    env.pop(cpu_kernels.ENV_SWITCH, None)
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    first, messages, refusal = result.stdout.splitlines()[-3:]
    loaded, shape, largest = first.split(" ", 1)[0], first.split(" ", 1)[1].rsplit(" ", 1)[0], first.rsplit(" ")[-1]
    assert (loaded, shape) == ("False", "(1, 8, 4, 8, 8)") and float(largest) < 1e-6  # identical views: 0
    assert "variance_volume.cpp" in messages and "eager code" in messages
    assert refusal.startswith("cost_volume cpu-kernel cannot be used: its build (variance_volume.cpp) failed: ")


def test_a_build_killed_midway_blocks_no_later_process(tmp_path) -> None:
    """A process SIGKILLed while it builds the kernel leaves torch's lock file in its build folder (which made
    every later process wait for ever on it, CI included); the next process builds, loads and publishes the
    kernel all the same, and the one after loads the published library without building."""
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext")}
    env.pop(cpu_kernels.ENV_SWITCH, None)
    command = [sys.executable, "-c", "from trainer import cpu_kernels as k; print(k.kernel_loaded(), k.library_path())"]
    folder = tmp_path / "ext" / f"py{sys.version_info.major}{sys.version_info.minor}_cpu" / "sda_mvs_cpu_kernels"
    first = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(folder.glob(".build-*/lock")):  # torch holds its lock: the compiler runs
        assert first.poll() is None and time.monotonic() < deadline, "the first build ended before it was killed"
        time.sleep(0.02)
    first.kill()
    first.wait()
    assert list(folder.glob(".build-*/lock")) and not list(folder.glob("*.so"))  # what the killed build left

    second = subprocess.run(command, env=env, capture_output=True, text=True, check=True, timeout=300)
    loaded, library = second.stdout.split()
    assert loaded == "True" and Path(library).parent == folder and Path(library).is_file()
    inode = Path(library).stat().st_ino
    third = subprocess.run(command, env=env, capture_output=True, text=True, check=True, timeout=60)
    assert third.stdout.split() == ["True", library] and Path(library).stat().st_ino == inode  # not rebuilt
