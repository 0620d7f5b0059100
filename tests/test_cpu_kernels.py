"""The compiled CPU variance kernel (trainer.cpu_kernels): against a float64 warp and torch.var, against the
float32 eager path, its edge cases, its use by the model, and the fall-back when it cannot be built."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from common.geometry import homography_warp, intrinsic_projection
from trainer import cpu_kernels
from trainer.model import CascadeMVSNet, variance_volume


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


def kernel_volume(ref, sources, ref_proj, src_projs, hypotheses) -> torch.Tensor:
    """The kernel's volume (B, C, D, h, w)."""
    return cpu_kernels.variance_volume(ref, torch.stack(sources, 1), torch.stack(src_projs, 1), ref_proj, hypotheses)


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


def test_kernel_equals_the_float32_eager_volume_and_layout() -> None:
    """Against trainer.model.variance_volume's autograd path (warp + running sums in float32, depth-last):
    float round-off apart the same volume, here (B, C, D, h, w) stored channels-last."""
    ref, sources, ref_proj, src_projs, hypotheses = stage_inputs(1, 4, 16, 8, 16, 24, False, seed=3)
    with torch.inference_mode():
        ours = variance_volume(ref, sources, ref_proj, src_projs, hypotheses)
    eager = variance_volume(ref, sources, ref_proj, src_projs, hypotheses).detach()  # autograd: the eager code
    assert ours.shape == (1, 16, 8, 16, 24) and ours.is_contiguous(memory_format=torch.channels_last_3d)
    ours = ours.permute(0, 1, 3, 4, 2)  # depth-last, as the eager volume
    assert ours.shape == eager.shape
    torch.testing.assert_close(ours, eager, rtol=1e-5, atol=1e-5)
    assert (ours == eager).float().mean() > 0.3  # mostly the same bits


def test_points_on_the_source_camera_plane_read_zeros() -> None:
    """A sample whose source depth is exactly 0 has non-finite coordinates; the kernel reads zeros there
    (grid_sample's CPU kernel would give NaN), so the variance is that of the reference and zeros."""
    ref, sources, ref_proj, _, _ = stage_inputs(1, 1, 8, 2, 6, 8, True, seed=4)
    hypotheses = torch.zeros(1, 2, 6, 8)  # depth 0 with the source at the reference's centre: z = 0
    volume = kernel_volume(ref, sources, ref_proj, [ref_proj.clone()], hypotheses)
    expected = (ref / 2).square().unsqueeze(2).expand_as(volume)  # var(r, 0) = r^2 / 4
    assert torch.isfinite(volume).all()
    torch.testing.assert_close(volume, expected, rtol=1e-6, atol=0)


def test_the_model_uses_the_kernel_in_inference_only(casmvsnet_fixture, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every stage's volume comes from the kernel in inference mode (trainer predict), none with autograd
    or in a no-grad pass (training's detached targets keep the eager code and its round-off). The eval
    outputs' agreement with the official model is test_model's."""
    calls = []
    original = cpu_kernels.variance_volume
    monkeypatch.setattr(cpu_kernels, "variance_volume", lambda *a: calls.append(a) or original(*a))
    torch.manual_seed(0)
    model = CascadeMVSNet().eval()
    inputs = (casmvsnet_fixture["imgs"], casmvsnet_fixture["proj_matrices"], casmvsnet_fixture["depth_values"])
    model(*inputs)
    with torch.no_grad():
        model.train()(*inputs)
    assert not calls
    with torch.inference_mode():
        model(*inputs)
    assert len(calls) == 3


def test_without_a_compiler_inference_warns_and_runs_the_eager_code(tmp_path) -> None:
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
    )
    env = {**os.environ, "CXX": str(tmp_path / "no-such-c++"), "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext")}
    env.pop(cpu_kernels.ENV_SWITCH, None)
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    first, messages = result.stdout.splitlines()[-2:]
    loaded, shape, largest = first.split(" ", 1)[0], first.split(" ", 1)[1].rsplit(" ", 1)[0], first.rsplit(" ")[-1]
    assert (loaded, shape) == ("False", "(1, 8, 4, 8, 8)") and float(largest) < 1e-6  # identical views: 0
    assert "variance_volume.cpp" in messages and "eager code" in messages
