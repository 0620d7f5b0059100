"""CasMVSNet backbone (trainer.model): official layout and outputs (the fixture), checkpoints, parts checked
against independent computations (stacked variance, per-pixel loops, plain conv3d), determinism, autocast."""

from __future__ import annotations

import ast

import pytest
import torch
import torch.nn.functional as F

from common.errors import DataError
from common.geometry import homography_warp
from tests.base import EXACT, FLOAT32, NETWORK
from trainer import model as model_module
from trainer.model import (
    STAGES,
    CascadeMVSNet,
    ConvBnReLU3d,
    CostRegularization,
    DeconvBnReLU3d,
    FeaturePyramid,
    SampleBatchNorm,
    VarianceVolume,
    count_parameters,
    full_range_hypotheses,
    load_checkpoint,
    local_hypotheses,
    per_sample_batch_norm,
    photometric_confidence,
    variance_volume,
    warp_source_views,
)

LOSS_WEIGHTS = (0.5, 1.0, 2.0)


def depth_last(volume: torch.Tensor) -> torch.Tensor:
    """(B, C, D, H, W) -> (B, C, H, W, D), a view."""
    return volume.permute(0, 1, 3, 4, 2)


def official_model(casmvsnet_fixture: dict, train: bool, cost_volume: str = "auto") -> CascadeMVSNet:
    """A fresh model with the fixture's weights (train-mode BatchNorm updates its statistics)."""
    model = CascadeMVSNet(cost_volume=cost_volume)
    model.load_state_dict(casmvsnet_fixture["model"], strict=True)
    return model.train(train)


def cropped_inputs(casmvsnet_fixture: dict, height: int = 32, width: int = 64) -> tuple:
    """The casmvsnet_fixture's inputs cropped to the top-left corner (K stays valid: the pixel origin is unchanged)."""
    return (
        casmvsnet_fixture["imgs"][..., :height, :width],
        casmvsnet_fixture["proj_matrices"],
        casmvsnet_fixture["depth_values"],
    )


def official_loss(outputs: dict, depth_gt: dict, mask: dict) -> torch.Tensor:
    """cas_mvsnet_loss of the official code, written out."""
    total = torch.tensor(0.0)
    for stage, weight in zip(STAGES, LOSS_WEIGHTS, strict=True):
        valid = mask[stage] > 0.5
        total = total + weight * F.smooth_l1_loss(
            outputs[stage]["depth"][valid], depth_gt[stage][valid], reduction="mean"
        )
    return total


# ------------------------------------------------------------------------------------ official layout


def test_state_dict_names_shapes_and_order_equal_the_official_ones(reference_dir):
    rows = []
    for line in (reference_dir / "casmvsnet-state-dict.tsv").read_text().splitlines():
        if line.startswith("#") or line.startswith("key\t") or not line.strip():
            continue
        key, shape = line.split("\t")
        rows.append((key, tuple(ast.literal_eval(shape))))
    model = CascadeMVSNet()
    assert [(k, tuple(v.shape)) for k, v in model.state_dict().items()] == rows
    buffers = ("running_mean", "running_var", "num_batches_tracked")
    tsv_parameters = sum(torch.Size(shape).numel() for key, shape in rows if not key.endswith(buffers))
    assert count_parameters(model) == tsv_parameters == 934_304


@pytest.mark.parametrize("mode", [torch.no_grad, torch.inference_mode], ids=["no_grad", "inference_mode (predict)"])
def test_eval_outputs_reproduce_the_official_model(casmvsnet_fixture, mode):
    model = official_model(casmvsnet_fixture, train=False)
    with mode():
        out = model(casmvsnet_fixture["imgs"], casmvsnet_fixture["proj_matrices"], casmvsnet_fixture["depth_values"])
    for stage, size in zip(STAGES, ((32, 40), (64, 80), (128, 160)), strict=True):
        expected = casmvsnet_fixture["eval"][stage]
        # measured: depth max abs error 4.9e-4 mm (7e-7 relative), confidence 7.2e-7
        torch.testing.assert_close(out[stage]["depth"], expected["depth"], rtol=1e-5, atol=0.0)
        torch.testing.assert_close(out[stage]["photometric_confidence"], expected["photometric_confidence"], **NETWORK)
        prob = out[stage]["prob_volume"]
        assert prob.shape == out[stage]["depth_values"].shape == (1, prob.shape[1], *size)
        torch.testing.assert_close(prob.sum(1), torch.ones(1, *size))
        torch.testing.assert_close(out[stage]["log_prob_volume"].exp(), prob)
    assert [out[s]["prob_volume"].shape[1] for s in STAGES] == [48, 32, 8]
    assert out["depth"] is out["stage3"]["depth"]
    assert out["photometric_confidence"] is out["stage3"]["photometric_confidence"]


def test_train_forward_loss_and_gradients_reproduce_the_official_model(casmvsnet_fixture):
    train = casmvsnet_fixture["train"]
    model = official_model(casmvsnet_fixture, train=True)
    out = model(casmvsnet_fixture["imgs"], casmvsnet_fixture["proj_matrices"], casmvsnet_fixture["depth_values"])
    loss = official_loss(out, train["depth_gt"], train["mask"])
    loss.backward()
    grad_norm = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in model.parameters() if p.grad is not None))
    # Train-mode BatchNorm makes these weights ill-conditioned: a 1e-7 relative change of the input images (float
    # round-off) moves the stage-3 depth by up to 0.55 mm (median 0.0025 mm), the loss by 2e-6 and the gradient
    # norm by up to 8e-4 relative. Measured against the casmvsnet_fixture: loss 2e-7, depth max 0.06 mm / median
    # 0.0012 mm, gradient norm 5e-4. The bounds below sit above that round-off noise.
    torch.testing.assert_close(loss, train["loss"], rtol=1e-5, atol=0.0)
    depth_error = (out["stage3"]["depth"] - train["stage3_depth"]).abs()
    assert depth_error.median() < 0.01 and depth_error.max() < 1.5
    assert abs(grad_norm.item() / train["grad_norm"].item() - 1) < 2e-3


# ---------------------------------------------------------------------------------- hyper-parameters


def test_the_defaults_are_the_official_hyper_parameters():
    """ndepths=[48, 32, 8], depth_interals_ratio=[4, 2, 1], cr_base_chs=[8, 8, 8] (alibaba/cascade-stereo)."""
    model = CascadeMVSNet()
    assert (model.num_depths, model.interval_ratios, model.base_channels) == ((48, 32, 8), (4.0, 2.0, 1.0), (8, 8, 8))
    assert model.cost_volume == "auto"
    assert "num_depths=(48, 32, 8)" in repr(model)


def test_num_depths_and_interval_ratios_set_each_stages_hypotheses_and_base_channels_the_u_nets(casmvsnet_fixture):
    imgs, proj, depth_values = cropped_inputs(casmvsnet_fixture)  # 32x64
    torch.manual_seed(0)
    model = CascadeMVSNet(num_depths=(16, 8, 8), interval_ratios=(4, 3, 0.5), base_channels=(4, 8, 16)).eval()
    shapes = {key: tuple(value.shape) for key, value in model.state_dict().items()}
    default = {key: tuple(value.shape) for key, value in CascadeMVSNet().state_dict().items()}
    assert shapes.keys() == default.keys()
    changed = {key for key in shapes if shapes[key] != default[key]}
    assert changed and all(key.startswith(("cost_regularization.0.", "cost_regularization.2.")) for key in changed)
    assert shapes["cost_regularization.0.conv0.conv.weight"] == (4, 32, 3, 3, 3)
    assert shapes["cost_regularization.2.prob.weight"] == (1, 16, 3, 3, 3)
    with torch.no_grad():
        out = model(imgs, proj, depth_values)
    assert [out[stage]["depth_values"].shape[1] for stage in STAGES] == [16, 8, 8]
    first, last = depth_values[:, 0], depth_values[:, -1]
    stage1 = out["stage1"]["depth_values"]  # the whole range, whatever its ratio
    torch.testing.assert_close(stage1[:, 0, 0, 0], first)
    torch.testing.assert_close(stage1[:, -1, 0, 0], last)
    # stage 3 (the image size: no resize): n hypotheses from d - n/2 r I to d + n/2 r I, spacing n r I / (n - 1)
    interval = (last - first) / depth_values.shape[1]
    spacing = out["stage3"]["depth_values"].diff(dim=1)
    torch.testing.assert_close(
        spacing, (8 * 0.5 * interval / 7).view(-1, 1, 1, 1).expand_as(spacing), rtol=1e-3, atol=0
    )


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        ({"num_depths": (48, 32)}, "num_depths needs one value per stage"),
        ({"num_depths": (48, 30, 8)}, "multiples of 8"),
        ({"interval_ratios": (4, 0, 1)}, "interval_ratios must be positive"),
        ({"base_channels": (8, 8, 0)}, "base_channels must be positive integers"),
        ({"cost_volume": "fast"}, "cost_volume must be one of auto, eager, cpu-kernel, got 'fast'"),
    ],
)
def test_hyper_parameters_outside_their_limits_are_refused(arguments, message):
    with pytest.raises(ValueError, match=message):
        CascadeMVSNet(**arguments)


@pytest.mark.parametrize("grad", [True, False], ids=["autograd (depth-last volumes)", "inference mode"])
def test_the_eager_and_cpu_kernel_cost_volumes_give_the_same_model_outputs(casmvsnet_fixture, grad):
    """Eval mode (running BatchNorm statistics: well conditioned), with autograd and its gradients, and in
    inference mode (as predict runs): the two backends agree to float round-off."""
    inputs = cropped_inputs(casmvsnet_fixture, 64, 64)
    results = {}
    for backend in ("eager", "cpu-kernel"):
        model = official_model(casmvsnet_fixture, train=False, cost_volume=backend)
        with torch.inference_mode(not grad):
            out = model(*inputs)
        if grad:
            out["depth"].mean().backward()
        gradients = [p.grad.clone() for p in model.parameters() if p.grad is not None] if grad else []
        results[backend] = [out[stage]["depth"].detach() for stage in STAGES] + gradients
    assert len(results["eager"]) == len(results["cpu-kernel"]) > (len(STAGES) if grad else 0)
    for eager, kernel in zip(results["eager"], results["cpu-kernel"], strict=True):
        torch.testing.assert_close(kernel, eager, **NETWORK)


# ---------------------------------------------------------------------------------------- checkpoints


@pytest.mark.parametrize("layout", ["wrapped", "bare", "ddp"])
def test_load_checkpoint_accepts_official_bare_and_ddp_files(casmvsnet_fixture, tmp_path, layout):
    state = casmvsnet_fixture["model"]
    content = {
        "wrapped": {"epoch": 3, "model": state, "optimizer": {}},
        "bare": state,
        "ddp": {"model": {f"module.{k}": v for k, v in state.items()}},
    }[layout]
    path = tmp_path / "model_000003.ckpt"
    torch.save(content, path)
    loaded = load_checkpoint(path, map_location="cpu")
    assert list(loaded) == list(state)
    model = CascadeMVSNet()
    model.load_state_dict(loaded, strict=True)
    torch.testing.assert_close(model.state_dict(), state, **EXACT)


def test_load_checkpoint_names_what_does_not_fit(casmvsnet_fixture, tmp_path):
    state = dict(casmvsnet_fixture["model"])
    del state["feature.out1.weight"]
    state["refine_network.conv1.weight"] = torch.zeros(3)
    state["cost_regularization.0.conv0.conv.weight"] = torch.zeros(8, 16, 3, 3, 3)
    path = tmp_path / "other.ckpt"
    torch.save({"model": state}, path)
    with pytest.raises(DataError, match="missing keys: feature.out1.weight") as error:
        load_checkpoint(path)
    message = str(error.value)
    assert str(path) in message
    assert "missing keys: feature.out1.weight" in message
    assert "unexpected keys: refine_network.conv1.weight" in message
    assert "cost_regularization.0.conv0.conv.weight (8, 16, 3, 3, 3) (expected (8, 32, 3, 3, 3))" in message


def test_load_checkpoint_rejects_files_that_are_no_checkpoint(tmp_path):
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint")
    numbers = tmp_path / "numbers.ckpt"
    torch.save({"model": {"epoch": 1}}, numbers)
    for path, reason in (
        (tmp_path / "absent.ckpt", "not found"),
        (text, "not a checkpoint of ours"),
        (numbers, "expected"),
    ):
        with pytest.raises(DataError, match=reason):
            load_checkpoint(path)


# -------------------------------------------------------------------------------------- cost volume


def small_views(gen: torch.Generator, dtype=torch.float32) -> tuple:
    """Features of 3 views (B=2, C=8 (a channel count the compiled kernel takes), 6x10), their projections
    (small rotations) and hypotheses (B, 4, 6, 10)."""
    b, c, h, w = 2, 8, 6, 10
    feats = [torch.randn(b, c, h, w, generator=gen, dtype=dtype) for _ in range(3)]
    intrinsic = torch.tensor([[8.0, 0, 4.5], [0, 8.0, 2.5], [0, 0, 1]], dtype=dtype)
    projs = []
    for angle in (0.0, 0.05, -0.08):
        extrinsic = torch.eye(4, dtype=dtype)
        cos, sin = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
        extrinsic[:3, :3] = torch.tensor([[cos, 0, -sin], [0, 1, 0], [sin, 0, cos]], dtype=dtype)
        extrinsic[0, 3] = 3 * angle
        proj = extrinsic.clone()
        proj[:3, :4] = intrinsic @ extrinsic[:3, :4]
        projs.append(proj.expand(b, 4, 4).clone())
    hypotheses = 5 + 5 * torch.rand(b, 4, h, w, generator=gen, dtype=dtype)
    return feats, projs, hypotheses


def stacked_variance(feats, projs, hypotheses) -> torch.Tensor:
    """All views warped and stacked, population variance over the view axis, (B, C, D, H, W)."""
    d = hypotheses.shape[1]
    volumes = [feats[0].unsqueeze(2).expand(-1, -1, d, -1, -1)]
    volumes += [homography_warp(f, p, projs[0], hypotheses) for f, p in zip(feats[1:], projs[1:], strict=True)]
    return torch.stack(volumes).var(dim=0, unbiased=False)


def test_inference_features_are_channels_last_and_equal_the_official_layout():
    torch.manual_seed(5)
    pyramid = FeaturePyramid().eval()
    for module in pyramid.modules():
        if isinstance(module, torch.nn.BatchNorm2d):  # running statistics other than 0 / 1
            module.running_mean.uniform_(-0.2, 0.2)
            module.running_var.uniform_(0.5, 2.0)
    image = torch.rand(2, 3, 32, 64)
    official = pyramid(image)  # autograd on: the official layout and BatchNorm
    with torch.no_grad():
        fast = pyramid(image)
    for ours, reference in zip(fast, official, strict=True):
        assert ours.is_contiguous(memory_format=torch.channels_last) and reference.is_contiguous()
        torch.testing.assert_close(ours, reference.detach(), rtol=1e-5, atol=1e-6)


@pytest.fixture(params=["cpu-kernel", "eager"])
def backend(request) -> str:
    """Runs a test with the compiled kernel, then with the eager code (CUDA's)."""
    return request.param


def test_variance_volume_equals_the_stacked_variance_with_its_gradients(backend):
    gen = torch.Generator().manual_seed(3)
    feats, projs, hypotheses = small_views(gen)
    with torch.inference_mode():  # CPU inference: the official order (B, C, D, H, W), stored channels-last
        lean = variance_volume(feats[0], feats[1:], projs[0], projs[1:], hypotheses, backend)
    assert lean.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(lean, stacked_variance(feats, projs, hypotheses), **FLOAT32)

    upstream = torch.randn(depth_last(lean).shape, generator=gen)
    grads = []
    for fn in (variance_volume, None):
        leaves = [f.clone().requires_grad_(True) for f in feats]
        if fn is None:
            volume = depth_last(stacked_variance(leaves, projs, hypotheses))
        else:  # autograd: depth-last
            volume = fn(leaves[0], leaves[1:], projs[0], projs[1:], hypotheses, backend)
            assert volume.is_contiguous(memory_format=torch.channels_last_3d)
        torch.testing.assert_close(volume.detach(), depth_last(lean), **FLOAT32)
        (volume * upstream).sum().backward()
        grads.append([leaf.grad for leaf in leaves])
    for ours, reference in zip(*grads, strict=True):
        torch.testing.assert_close(ours, reference, **NETWORK)


def test_inference_variance_by_depth_chunks_equals_the_whole_volume(monkeypatch):
    gen = torch.Generator().manual_seed(4)
    feats, projs, hypotheses = small_views(gen)
    with torch.no_grad():  # the eager code (the kernel needs no chunks)
        whole = variance_volume(feats[0], feats[1:], projs[0], projs[1:], hypotheses, "eager")
        b, c, h, w = feats[0].shape
        elements = 3 * b * (len(feats) - 1) * c * h * w
        monkeypatch.setattr(model_module, "INFERENCE_CHUNK_ELEMENTS", elements)  # chunks of 3 depths
        chunked = variance_volume(feats[0], feats[1:], projs[0], projs[1:], hypotheses, "eager")
    assert hypotheses.shape[1] % 3 != 0  # a last, shorter chunk too
    assert chunked.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(chunked, whole, **EXACT)


def test_variance_backward_passes_gradcheck():
    gen = torch.Generator().manual_seed(4)
    ref = torch.randn(1, 2, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    warped = torch.randn(1, 2, 2, 4, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)  # 2 views
    assert torch.autograd.gradcheck(VarianceVolume.apply, (ref, warped))


def test_source_views_warped_in_one_call_equal_each_warped_alone():
    gen = torch.Generator().manual_seed(6)
    feats, projs, hypotheses = small_views(gen)  # batch 2, per-pixel hypotheses
    together = warp_source_views(torch.stack(feats[1:], 1), torch.stack(projs[1:], 1), projs[0], hypotheses)
    assert together.shape[:2] == (2, len(feats) - 1)
    for view, (feature, proj) in enumerate(zip(feats[1:], projs[1:], strict=True)):
        torch.testing.assert_close(together[:, view], homography_warp(feature, proj, projs[0], hypotheses), **EXACT)


# ---------------------------------------------------------------------------------------- 3D U-Net


@pytest.mark.parametrize("stride", [1, 2])
def test_depth_last_conv_block_is_the_plain_conv3d(stride):
    gen = torch.Generator().manual_seed(5)
    block = ConvBnReLU3d(3, 4, stride=stride).double()
    x = torch.randn(2, 3, 4, 8, 12, generator=gen, dtype=torch.float64, requires_grad=True)
    ours = block(depth_last(x))
    conv = F.conv3d(x, block.conv.weight, stride=stride, padding=1)
    plain = F.relu(F.batch_norm(conv, None, None, block.bn.weight, block.bn.bias, training=True))
    torch.testing.assert_close(ours, depth_last(plain))
    upstream = torch.randn(ours.shape, generator=gen, dtype=torch.float64)
    grads = [torch.autograd.grad((y * upstream).sum(), (x, block.conv.weight)) for y in (ours, depth_last(plain))]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)


def test_depth_last_deconv_block_is_the_plain_conv_transpose3d():
    gen = torch.Generator().manual_seed(6)
    block = DeconvBnReLU3d(4, 3).double()
    x = torch.randn(1, 4, 2, 3, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    ours = block(depth_last(x))
    conv = F.conv_transpose3d(x, block.conv.weight, stride=2, padding=1, output_padding=1)
    plain = F.relu(F.batch_norm(conv, None, None, block.bn.weight, block.bn.bias, training=True))
    assert ours.shape == (1, 3, 6, 10, 4)
    torch.testing.assert_close(ours, depth_last(plain))
    grad_ours, grad_plain = (torch.autograd.grad(y.square().sum(), block.conv.weight)[0] for y in (ours, plain))
    torch.testing.assert_close(grad_ours, grad_plain)


def test_inference_regularisation_in_the_official_order_equals_the_depth_last_one():
    """CPU inference runs the 3D U-Net on (B, C, D, H, W) volumes (official kernels, BatchNorm folded, the
    small deep volumes split along H or W); training on depth-last ones: the same logits."""
    torch.manual_seed(9)
    net = CostRegularization(8).eval()
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm3d):  # running statistics other than 0 / 1
            module.running_mean.uniform_(-0.2, 0.2)
            module.running_var.uniform_(0.5, 2.0)
    volume = torch.rand(1, 8, 8, 16, 24)  # (B, C, D, H, W); the deepest level is 1 x 2 x 3
    official = net(depth_last(volume).contiguous(memory_format=torch.channels_last_3d))  # autograd: depth-last
    with torch.inference_mode():
        fast = net(volume.contiguous(memory_format=torch.channels_last_3d))
    assert fast.shape == official.shape == (1, 8, 16, 24)
    torch.testing.assert_close(fast, official.detach(), **NETWORK)


# ---------------------------------------------------------------------------------- hypotheses, heads


def bilinear_upsample(depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Per-pixel bilinear resize with align_corners=False (half-pixel centres, edge clamped), (h, w) -> (H, W)."""
    h, w = depth.shape
    out = torch.empty(height, width, dtype=depth.dtype)
    for row in range(height):
        for col in range(width):
            y = max((row + 0.5) * h / height - 0.5, 0.0)
            x = max((col + 0.5) * w / width - 0.5, 0.0)
            y0, x0 = min(int(y), h - 1), min(int(x), w - 1)
            y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
            fy, fx = y - y0, x - x0
            top = depth[y0, x0] * (1 - fx) + depth[y0, x1] * fx
            bottom = depth[y1, x0] * (1 - fx) + depth[y1, x1] * fx
            out[row, col] = top * (1 - fy) + bottom * fy
    return out


def test_local_hypotheses_follow_the_official_formula():
    gen = torch.Generator().manual_seed(7)
    prev = 600 + 50 * torch.rand(1, 4, 5, generator=gen, dtype=torch.float64)
    interval = torch.tensor([2.0 * 2.65], dtype=torch.float64)
    num = 8
    full = local_hypotheses(prev, interval, num, (16, 20), (16, 20))
    centre = bilinear_upsample(prev[0], 16, 20)
    for k in range(num):
        expected = centre - num / 2 * 5.3 + k * (num * 5.3 / (num - 1))
        torch.testing.assert_close(full[0, k], expected, rtol=1e-12, atol=1e-9)
    half = local_hypotheses(prev, interval, num, (16, 20), (8, 10))
    pooled = F.avg_pool2d(full, 2)  # trilinear halving with align_corners=False = mean of 2x2 blocks
    torch.testing.assert_close(half, pooled, rtol=1e-12, atol=1e-9)


def test_full_range_hypotheses_span_the_depth_values():
    depth_values = (425.0 + 2.65 * torch.arange(192)).unsqueeze(0).repeat(2, 1)
    planes = full_range_hypotheses(depth_values, 48, (3, 4))
    assert planes.shape == (2, 48, 3, 4)
    expected = torch.linspace(425.0, 425.0 + 2.65 * 191, 48)
    torch.testing.assert_close(planes[1, :, 2, 3], expected, rtol=1e-6, atol=1e-3)


def test_photometric_confidence_is_the_mass_around_the_expected_bin():
    gen = torch.Generator().manual_seed(8)
    prob = F.softmax(3 * torch.randn(2, 6, 3, 4, generator=gen), dim=1)
    prob[0, :, 0, 0] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # index at the last bin
    ours = photometric_confidence(prob)
    for b in range(2):
        for y in range(3):
            for x in range(4):
                p = prob[b, :, y, x].tolist()
                index = min(max(int(sum(k * v for k, v in enumerate(p))), 0), 5)
                expected = sum(p[j] for j in range(index - 1, index + 3) if 0 <= j < 6)
                assert ours[b, y, x].item() == pytest.approx(expected, abs=1e-6)


# --------------------------------------------------------------------------------- model behaviour


def test_training_is_deterministic(casmvsnet_fixture):
    imgs, proj, depth_values = cropped_inputs(casmvsnet_fixture)
    runs = []
    for _ in range(2):
        torch.manual_seed(11)
        model = CascadeMVSNet().train()
        out = model(imgs, proj, depth_values)
        sum(out[stage]["depth"].mean() for stage in STAGES).backward()
        runs.append((out["depth"].detach(), [p.grad.clone() for p in model.parameters()]))
    assert torch.equal(runs[0][0], runs[1][0])
    assert all(torch.equal(a, b) for a, b in zip(runs[0][1], runs[1][1], strict=True))


@pytest.mark.parametrize("batch", [2, 3])
def test_per_sample_batch_norm_equals_sequential_batch_one_passes(casmvsnet_fixture, batch):
    # float64: the fixture's sharpened probabilities turn float32 round-off of batched convolutions into
    # visible gradient differences (2-7 %); in float64 both agree to ~1e-14
    imgs, proj, depth_values = cropped_inputs(casmvsnet_fixture)
    imgs, depth_values = imgs.double(), depth_values.double()
    proj = {stage: value.double() for stage, value in proj.items()}
    gen = torch.Generator().manual_seed(12)
    samples = [(imgs + 0.1 * i * torch.rand(imgs.shape, generator=gen)).clamp(0, 1) for i in range(batch)]

    def per_sample_depth_means(out: dict) -> torch.Tensor:
        return sum(out[stage]["depth"].mean(dim=(1, 2)).sum() for stage in STAGES)

    sequential = official_model(casmvsnet_fixture, train=True).double()
    seq_depth = []
    for sample in samples:
        out = sequential(sample, proj, depth_values)
        per_sample_depth_means(out).backward()
        seq_depth.append(out["depth"].detach())
    batched = official_model(casmvsnet_fixture, train=True).double()
    batch_proj = {stage: value.expand(batch, *value.shape[1:]) for stage, value in proj.items()}
    with per_sample_batch_norm(batched):
        out = batched(torch.cat(samples), batch_proj, depth_values.expand(batch, -1))
        per_sample_depth_means(out).backward()
    assert not any(layer.per_sample for layer in batched.modules() if isinstance(layer, SampleBatchNorm))
    torch.testing.assert_close(out["depth"].detach(), torch.cat(seq_depth))
    for (name, a), b in zip(batched.named_parameters(), sequential.parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, msg=name)
    for (name, a), b in zip(batched.named_buffers(), sequential.buffers(), strict=True):
        torch.testing.assert_close(a, b, msg=name)  # running statistics; num_batches_tracked grew by batch


def test_batch_norm_pools_the_batch_without_per_sample_mode(casmvsnet_fixture):
    imgs, proj, depth_values = cropped_inputs(casmvsnet_fixture)
    model = official_model(casmvsnet_fixture, train=True)
    batch_proj = {stage: value.expand(2, *value.shape[1:]) for stage, value in proj.items()}
    pair = torch.cat((imgs, imgs.flip(-1)))
    pooled = model(pair, batch_proj, depth_values.expand(2, -1))["depth"]
    with per_sample_batch_norm(model):
        alone = model(pair, batch_proj, depth_values.expand(2, -1))["depth"]
    assert not torch.allclose(pooled, alone, atol=1e-3)


def test_autocast_bfloat16_keeps_the_heads_in_float32(casmvsnet_fixture):
    imgs, proj, depth_values = cropped_inputs(casmvsnet_fixture)
    model = official_model(casmvsnet_fixture, train=False)
    with torch.no_grad():
        full = model(imgs, proj, depth_values)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(imgs, proj, depth_values, keep_prob_volumes=False)
    assert "prob_volume" not in low["stage1"] and "log_prob_volume" not in low["stage1"]
    for stage in STAGES:
        for key in ("depth", "photometric_confidence", "depth_values"):
            assert low[stage][key].dtype == torch.float32 and torch.isfinite(low[stage][key]).all()
    assert (low["stage1"]["depth"] - full["stage1"]["depth"]).abs().median() < 5.0  # mm, bf16 convolutions


def test_first_stages_alone_equal_those_of_the_whole_cascade(casmvsnet_fixture):
    """num_stages=k stops after stage k with that stage's outputs unchanged; a train-mode pass leaves the
    BatchNorm running statistics of the stages it skips untouched."""
    model = official_model(casmvsnet_fixture, train=False)
    inputs = (casmvsnet_fixture["imgs"], casmvsnet_fixture["proj_matrices"], casmvsnet_fixture["depth_values"])
    with torch.no_grad():
        full = model(*inputs)
        for count in (1, 2):
            part = model(*inputs, num_stages=count)
            assert [s for s in STAGES if s in part] == list(STAGES[:count])
            for stage in STAGES[:count]:
                torch.testing.assert_close(part[stage]["depth"], full[stage]["depth"], **EXACT)
            assert part["depth"] is part[STAGES[count - 1]]["depth"]
    model.train()
    before = {name: b.clone() for name, b in model.named_buffers()}
    model(*inputs, num_stages=1)
    for name, buffer in model.named_buffers():
        skipped = name.startswith(("cost_regularization.1.", "cost_regularization.2."))
        assert torch.equal(buffer, before[name]) == skipped, name
    with pytest.raises(ValueError, match="num_stages"):
        model(*inputs, num_stages=0)


def test_image_size_must_be_a_multiple_of_32(casmvsnet_fixture):
    imgs, proj, depth_values = cropped_inputs(casmvsnet_fixture, 64, 80)
    with pytest.raises(ValueError, match="multiple of 32"):
        CascadeMVSNet()(imgs, proj, depth_values)
