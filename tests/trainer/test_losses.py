"""trainer.losses: each SDA-MVS term against an independent computation (official formula written inline,
per-pixel loops in numpy, torch's kl_div), exact synthetic geometry, gradients, and the fixture's loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.geometry import BORDER_TOLERANCE_PX
from trainer.losses import (
    LossWeights,
    Terms,
    consistency_loss,
    edge_aware_smoothness,
    erode3x3,
    parse_terms,
    photometric_loss,
    pi_model_loss,
    split_cameras,
    ssim_distance,
    style_loss,
    supervised_loss,
    total_loss,
)
from trainer.model import STAGES, CascadeMVSNet

SIZES = {"stage1": (4, 5), "stage2": (8, 10), "stage3": (16, 20)}


def depth_maps(gen: torch.Generator, batch: int = 2, requires_grad: bool = False) -> dict:
    """Predicted depth, GT (est + noise of a few mm, so both smooth-L1 branches occur) and a ~60% mask."""
    est, gt, mask = {}, {}, {}
    for stage, (h, w) in SIZES.items():
        est[stage] = (600 + 50 * torch.rand(batch, h, w, generator=gen)).requires_grad_(requires_grad)
        gt[stage] = est[stage].detach() + 2 * torch.randn(batch, h, w, generator=gen)
        mask[stage] = (torch.rand(batch, h, w, generator=gen) < 0.6).float()
    return {stage: {"depth": est[stage]} for stage in STAGES}, gt, mask


# ------------------------------------------------------------------------------------------ supervised


def test_supervised_smooth_l1_is_the_official_casmvsnet_loss():
    outputs, gt, mask = depth_maps(torch.Generator().manual_seed(0))
    total, per_stage = supervised_loss(outputs, gt, mask)
    expected = {
        stage: F.smooth_l1_loss(outputs[stage]["depth"][mask[stage] > 0.5], gt[stage][mask[stage] > 0.5])
        for stage in STAGES
    }
    for stage in STAGES:
        torch.testing.assert_close(per_stage[stage], expected[stage])
    torch.testing.assert_close(total, 0.5 * expected["stage1"] + expected["stage2"] + 2 * expected["stage3"])


def test_supervised_l2_is_eq2_per_pixel():
    outputs, gt, mask = depth_maps(torch.Generator().manual_seed(1))
    total, per_stage = supervised_loss(outputs, gt, mask, weights=(0.0, 0.0, 1.0), kind="l2")
    for stage in STAGES:
        est, ref, valid = (t.double().numpy() for t in (outputs[stage]["depth"].detach(), gt[stage], mask[stage]))
        squared, count = 0.0, 0
        for index in np.ndindex(est.shape):
            if valid[index] > 0.5:
                squared += (est[index] - ref[index]) ** 2
                count += 1
        assert per_stage[stage].item() == pytest.approx(squared / count, rel=1e-5)
    assert total.item() == pytest.approx(per_stage["stage3"].item(), rel=1e-6)


def test_empty_mask_contributes_zero_and_keeps_the_graph():
    outputs, gt, mask = depth_maps(torch.Generator().manual_seed(2), requires_grad=True)
    gt["stage1"] = torch.full_like(gt["stage1"], float("inf"))  # unusable GT where the mask is 0
    mask["stage1"] = torch.zeros_like(mask["stage1"])
    for kind in ("smooth_l1", "l2"):
        total, per_stage = supervised_loss(outputs, gt, mask, kind=kind)
        assert per_stage["stage1"].item() == 0.0 and torch.isfinite(total)
        grads = torch.autograd.grad(total, [outputs[s]["depth"] for s in STAGES])
        assert torch.equal(grads[0], torch.zeros_like(grads[0]))
        assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads[1:])
    empty = {stage: torch.zeros_like(m) for stage, m in mask.items()}
    total, _ = supervised_loss(outputs, gt, empty)
    assert total.item() == 0.0 and total.requires_grad
    total.backward()
    assert all(outputs[s]["depth"].grad.abs().sum() == 0 for s in STAGES)


def test_supervised_loss_refuses_bad_arguments():
    outputs, gt, mask = depth_maps(torch.Generator().manual_seed(3))
    with pytest.raises(ValueError, match="stage weights"):
        supervised_loss(outputs, gt, mask, weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="unknown depth loss kind"):
        supervised_loss(outputs, gt, mask, kind="l1")
    gt["stage2"] = gt["stage2"][:, :4]
    with pytest.raises(ValueError, match="differ"):
        supervised_loss(outputs, gt, mask)


def test_style_loss_is_eq12_per_pixel():
    """L_style (Eq. 12) against a per-pixel loop: per stage, the mean over the valid pixels of the batch of
    smooth-L1 (0.5 d^2 where |d| < 1, else |d| - 0.5) or d^2 between the style outputs' depth and the labeled
    sample's GT, weighted per stage and summed."""
    outputs, gt, mask = depth_maps(torch.Generator().manual_seed(4))
    penalties = {"smooth_l1": lambda d: 0.5 * d * d if abs(d) < 1 else abs(d) - 0.5, "l2": lambda d: d * d}
    for kind, penalty in penalties.items():
        total, parts = style_loss(outputs, gt, mask, weights=(1.0, 2.0, 3.0), kind=kind)
        expected_total = 0.0
        for stage, weight in zip(STAGES, (1.0, 2.0, 3.0), strict=True):
            est, ref, valid = (t.double().numpy() for t in (outputs[stage]["depth"], gt[stage], mask[stage]))
            errors = [penalty(est[i] - ref[i]) for i in np.ndindex(est.shape) if valid[i] > 0.5]
            assert parts[stage].item() == pytest.approx(sum(errors) / len(errors), rel=1e-5), (kind, stage)
            expected_total += weight * sum(errors) / len(errors)
        assert total.item() == pytest.approx(expected_total, rel=1e-5), kind


def test_supervised_loss_reproduces_the_fixture_training_loss(casmvsnet_fixture):
    fixture = casmvsnet_fixture
    model = CascadeMVSNet()
    model.load_state_dict(fixture["model"], strict=True)
    model.train()
    out = model(fixture["imgs"], fixture["proj_matrices"], fixture["depth_values"])
    train = fixture["train"]
    total, _ = supervised_loss(out, train["depth_gt"], train["mask"], weights=tuple(train["dlossw"]))
    torch.testing.assert_close(total, train["loss"], rtol=1e-5, atol=0.0)


# ----------------------------------------------------------------------------------------- photometric


def random_cameras(batch: int, views: int, height: int, width: int, rng: np.random.Generator) -> tuple:
    """K (B, V, 3, 3) and world->camera E (B, V, 4, 4): views a few degrees and ~0.5 units apart, looking
    at depths around 5 units."""
    ks = np.zeros((batch, views, 3, 3))
    es = np.zeros((batch, views, 4, 4))
    for n in range(batch):
        for v in range(views):
            f = width * rng.uniform(0.9, 1.1)
            ks[n, v] = [[f, 0, (width - 1) / 2 + rng.uniform(-0.5, 0.5)], [0, f, (height - 1) / 2], [0, 0, 1]]
            angles = rng.uniform(-0.08, 0.08, 3) if v else np.zeros(3)
            cx, cy, cz = np.cos(angles)
            sx, sy, sz = np.sin(angles)
            rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
            ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
            es[n, v] = np.eye(4)
            es[n, v, :3, :3] = rz @ ry @ rx
            es[n, v, :3, 3] = rng.uniform(-0.5, 0.5, 3) if v else 0.0
    return ks, es


def bilinear(image: np.ndarray, u: float, v: float) -> np.ndarray:
    """image (C, H, W) at (u, v) inside the image, pixel centres at integers."""
    _, h, w = image.shape
    u0, v0 = min(int(math.floor(u)), w - 2), min(int(math.floor(v)), h - 2)
    fu, fv = u - u0, v - v0
    return (
        image[:, v0, u0] * (1 - fu) * (1 - fv)
        + image[:, v0, u0 + 1] * fu * (1 - fv)
        + image[:, v0 + 1, u0] * (1 - fu) * fv
        + image[:, v0 + 1, u0 + 1] * fu * fv
    )


def eq5_per_pixel(ref: np.ndarray, srcs: np.ndarray, depth: np.ndarray, ks: np.ndarray, es: np.ndarray) -> float:
    """Eq. 5 by hand: per source, lift each reference pixel, project, check inside (with the geometry's
    border tolerance, sample clamped onto the border), sum over channels of the squared difference, mean
    over valid pixels of the batch; summed over sources."""
    b, _, h, w = ref.shape
    total = 0.0
    for v in range(srcs.shape[1]):
        squared, count = 0.0, 0
        for n in range(b):
            for i in range(h):
                for j in range(w):
                    cam = depth[n, i, j] * np.linalg.solve(ks[n, 0], [j, i, 1.0])
                    world = np.linalg.solve(es[n, 0], np.append(cam, 1.0))
                    x, y, z = (es[n, v + 1] @ world)[:3]
                    u, vv = (ks[n, v + 1] @ [x / z, y / z, 1.0])[:2]
                    tol = BORDER_TOLERANCE_PX
                    if z > 1e-6 and -tol <= u <= w - 1 + tol and -tol <= vv <= h - 1 + tol:
                        sample = bilinear(srcs[n, v], min(max(u, 0.0), w - 1), min(max(vv, 0.0), h - 1))
                        squared += ((sample - ref[n, :, i, j]) ** 2).sum()
                        count += 1
        total += squared / max(count, 1)
    return total


def test_photometric_l2_is_eq5_per_pixel():
    b, views, h, w = 2, 3, 5, 6
    rng = np.random.default_rng(5)
    ks, es = random_cameras(b, views, h, w, rng)
    ref = rng.uniform(size=(b, 3, h, w))
    srcs = rng.uniform(size=(b, views - 1, 3, h, w))
    depth = rng.uniform(3.0, 8.0, (b, h, w))
    t = torch.from_numpy
    total, parts = photometric_loss(t(ref), t(srcs), t(depth), t(ks[:, 0]), t(es[:, 0]), t(ks[:, 1:]), t(es[:, 1:]))
    assert set(parts) == {"l2"} and torch.equal(total, parts["l2"])
    # about 70-80% of the pixels land inside each source here (measured), so the mask matters
    assert total.item() == pytest.approx(eq5_per_pixel(ref, srcs, depth, ks, es), rel=1e-9)


def translated_views(height: int = 8, width: int = 12, shift: int = 2, dtype=torch.float64) -> tuple:
    """Exact geometry: a fronto-parallel plane at depth 5 seen by a reference camera and two sources
    translated by 1 unit along x and y (f = 10): correspondences are integer shifts of ``shift`` = f / 5 px,
    so the sources are the reference's texture shifted and the true depth warps them exactly."""
    f = 5.0 * shift
    texture = torch.rand(3, height + shift, width + shift, generator=torch.Generator().manual_seed(6), dtype=dtype)
    ref = texture[:, :height, :width]
    srcs = torch.stack((texture[:, :height, shift : width + shift], texture[:, shift : height + shift, :width]))
    intrinsic = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=dtype)
    proj = torch.zeros(1, 3, 2, 4, 4, dtype=dtype)
    proj[:, :, 0] = proj[:, :, 1] = torch.eye(4, dtype=dtype)
    proj[:, :, 1, :3, :3] = intrinsic
    proj[0, 1, 0, 0, 3] = -1.0  # camera centre (1, 0, 0): world->camera translation -C
    proj[0, 2, 0, 1, 3] = -1.0
    return ref[None], srcs[None], torch.full((1, height, width), 5.0, dtype=dtype), proj


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_photometric_loss_vanishes_at_the_true_depth_only(dtype):
    ref, srcs, depth, proj = translated_views(dtype=dtype)
    cams = split_cameras(proj)
    weights = {"ssim_weight": 0.5, "smooth_weight": 0.1}
    _, true_parts = photometric_loss(ref, srcs, depth, *cams, **weights)
    _, wrong_parts = photometric_loss(ref, srcs, 1.25 * depth, *cams, **weights)
    assert true_parts["l2"] < 1e-10 and true_parts["ssim"] < 1e-6 and true_parts["smooth"] == 0
    assert wrong_parts["l2"] > 0.1 and wrong_parts["ssim"] > 0.05


def test_photometric_gradient_reaches_the_depth():
    ref, srcs, depth, proj = translated_views()
    wrong = (1.1 * depth).requires_grad_(True)
    total, _ = photometric_loss(ref, srcs, wrong, *split_cameras(proj))
    total.backward()
    grad = wrong.grad[0]
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    # pixels that land outside both sources get none: u < 2 (first source) and v < 2 (second) with the
    # shift 10 / 5.5 px of the wrong depth
    assert torch.equal(grad[:1, :1], torch.zeros(1, 1, dtype=grad.dtype))


def test_photometric_parts_compose_the_total():
    ref, srcs, depth, proj = translated_views()
    depth = depth + torch.rand(depth.shape, generator=torch.Generator().manual_seed(7), dtype=depth.dtype)
    cams = split_cameras(proj)
    total, parts = photometric_loss(ref, srcs, depth, *cams, ssim_weight=0.85, smooth_weight=0.3)
    plain, plain_parts = photometric_loss(ref, srcs, depth, *cams)
    torch.testing.assert_close(parts["l2"], plain_parts["l2"])
    torch.testing.assert_close(parts["smooth"], edge_aware_smoothness(depth, ref))
    torch.testing.assert_close(total, plain + 0.85 * parts["ssim"] + 0.3 * parts["smooth"])
    with pytest.raises(ValueError, match="does not match"):
        photometric_loss(ref, srcs, depth[:, :4], *cams)


def test_split_cameras_takes_the_dataset_layout_apart():
    proj = torch.randn(2, 3, 2, 4, 4, generator=torch.Generator().manual_seed(8))
    cams = split_cameras(proj)
    assert torch.equal(cams.ref_intrinsic, proj[:, 0, 1, :3, :3]) and torch.equal(cams.ref_extrinsic, proj[:, 0, 0])
    for v in (1, 2):
        assert torch.equal(cams.src_intrinsics[:, v - 1], proj[:, v, 1, :3, :3])
        assert torch.equal(cams.src_extrinsics[:, v - 1], proj[:, v, 0])
    with pytest.raises(ValueError, match="proj_matrices"):
        split_cameras(proj[:, :1])


def reflect(index: int, size: int) -> int:
    return -index if index < 0 else 2 * (size - 1) - index if index >= size else index


def test_ssim_distance_is_the_3x3_window_formula():
    gen = torch.Generator().manual_seed(9)
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64)
    y = (x + 0.2 * torch.rand(x.shape, generator=gen, dtype=torch.float64)).clamp(0, 1)
    ours = ssim_distance(x, y)
    assert ours.shape == (1, 4, 5)
    c1, c2 = 0.01**2, 0.03**2
    for i in range(4):
        for j in range(5):
            values = []
            for c in range(2):
                rows = [reflect(i + di, 4) for di in (-1, 0, 1)]
                cols = [reflect(j + dj, 5) for dj in (-1, 0, 1)]
                a = np.array([[x[0, c, r, q].item() for q in cols] for r in rows]).ravel()
                bb = np.array([[y[0, c, r, q].item() for q in cols] for r in rows]).ravel()
                ma, mb = a.mean(), bb.mean()
                va, vb, cov = a.var(), bb.var(), ((a - ma) * (bb - mb)).mean()
                ssim = (2 * ma * mb + c1) * (2 * cov + c2) / ((ma**2 + mb**2 + c1) * (va + vb + c2))
                values.append(min(max((1 - ssim) / 2, 0.0), 1.0))
            assert ours[0, i, j].item() == pytest.approx(np.mean(values), abs=1e-10)
    assert ssim_distance(x, x).abs().max() < 1e-12


def test_erode3x3_keeps_pixels_with_an_all_valid_window():
    valid = torch.rand(1, 5, 6, generator=torch.Generator().manual_seed(10)) < 0.8
    ours = erode3x3(valid)
    for i in range(5):
        for j in range(6):
            window = valid[0, max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2]
            assert ours[0, i, j].item() == bool(window.all())


def test_edge_aware_smoothness_per_pixel_and_scale_free():
    gen = torch.Generator().manual_seed(11)
    depth = 5 + torch.rand(2, 4, 5, generator=gen, dtype=torch.float64)
    image = torch.rand(2, 3, 4, 5, generator=gen, dtype=torch.float64)
    terms_x, terms_y = [], []
    for n in range(2):
        d = depth[n] / depth[n].mean()
        for i in range(4):
            for j in range(5):
                if j < 4:
                    weight = math.exp(-(image[n, :, i, j + 1] - image[n, :, i, j]).abs().mean().item())
                    terms_x.append(abs(d[i, j + 1] - d[i, j]).item() * weight)
                if i < 3:
                    weight = math.exp(-(image[n, :, i + 1, j] - image[n, :, i, j]).abs().mean().item())
                    terms_y.append(abs(d[i + 1, j] - d[i, j]).item() * weight)
    ours = edge_aware_smoothness(depth, image)
    assert ours.item() == pytest.approx(np.mean(terms_x) + np.mean(terms_y), rel=1e-10)
    torch.testing.assert_close(edge_aware_smoothness(1000 * depth, image), ours)


# ----------------------------------------------------------------------------------------- consistency


def stage1(logits: torch.Tensor) -> dict:
    return {"stage1": {"log_prob_volume": F.log_softmax(logits, dim=1), "prob_volume": F.softmax(logits, dim=1)}}


def test_consistency_is_the_mean_pixel_kl_divergence():
    gen = torch.Generator().manual_seed(12)
    clean = torch.randn(2, 6, 3, 4, generator=gen)
    augmented = clean + 0.5 * torch.randn(clean.shape, generator=gen)
    assert consistency_loss(stage1(clean), stage1(clean)).abs() < 1e-6
    ours = consistency_loss(stage1(clean), stage1(augmented))
    log_q = F.log_softmax(augmented, 1).permute(0, 2, 3, 1).reshape(-1, 6)
    p = F.softmax(clean, 1).permute(0, 2, 3, 1).reshape(-1, 6)
    expected = F.kl_div(log_q, p, reduction="batchmean")  # sum over D, mean over the 2 * 3 * 4 pixels
    assert ours > 0
    torch.testing.assert_close(ours, expected)


def test_consistency_is_finite_for_one_hot_volumes():
    gen = torch.Generator().manual_seed(13)
    clean = (1e4 * torch.randn(1, 8, 3, 3, generator=gen)).requires_grad_(True)
    augmented = (1e4 * torch.randn(1, 8, 3, 3, generator=gen)).requires_grad_(True)
    for detach in (True, False):
        loss = consistency_loss(stage1(clean), stage1(augmented), detach_clean=detach)
        grads = torch.autograd.grad(loss, (augmented, clean), allow_unused=True)
        assert torch.isfinite(loss) and loss > 1e3  # nats: the argmax bins disagree by ~1e4 logits
        assert all(g is None or torch.isfinite(g).all() for g in grads)


def test_consistency_gradient_reaches_the_clean_side_only_when_asked():
    gen = torch.Generator().manual_seed(14)
    clean = torch.randn(1, 6, 2, 3, generator=gen, requires_grad=True)
    augmented = torch.randn(1, 6, 2, 3, generator=gen, requires_grad=True)
    consistency_loss(stage1(clean), stage1(augmented)).backward()
    assert clean.grad is None and augmented.grad.abs().sum() > 0
    consistency_loss(stage1(clean), stage1(augmented), detach_clean=False).backward()
    assert clean.grad.abs().sum() > 0


def test_consistency_refuses_missing_or_mismatched_volumes():
    logits = torch.randn(1, 6, 2, 3, generator=torch.Generator().manual_seed(15))
    with pytest.raises(KeyError, match="log_prob_volume"):
        consistency_loss({"stage1": {"prob_volume": F.softmax(logits, 1)}}, stage1(logits))
    with pytest.raises(ValueError, match="differ"):
        consistency_loss(stage1(logits), stage1(logits[:, :4]))


# --------------------------------------------------------------------------------------------- Pi-model


def test_pi_model_loss_is_eq1_per_pixel_on_the_final_depths():
    """Eq. 1 by a loop: the squared difference of the two passes' stage-3 depths, pixel by pixel, averaged
    over the batch's pixels; the earlier stages are not read."""
    gen = torch.Generator().manual_seed(16)
    first, _, _ = depth_maps(gen)
    second, _, _ = depth_maps(gen)
    est_a, est_b = first["stage3"]["depth"].numpy(), second["stage3"]["depth"].numpy()
    total, count = 0.0, 0
    for b in range(est_a.shape[0]):
        for i in range(est_a.shape[1]):
            for j in range(est_a.shape[2]):
                total += (float(est_a[b, i, j]) - float(est_b[b, i, j])) ** 2
                count += 1
    assert pi_model_loss(first, second).item() == pytest.approx(total / count, rel=1e-6)
    second["stage1"]["depth"] = second["stage1"]["depth"] + 100.0
    assert pi_model_loss(first, second).item() == pytest.approx(total / count, rel=1e-6)
    assert pi_model_loss(first, first).item() == 0.0


def test_pi_model_gradient_flows_through_both_passes():
    gen = torch.Generator().manual_seed(17)
    first, _, _ = depth_maps(gen, requires_grad=True)
    second, _, _ = depth_maps(gen, requires_grad=True)
    pi_model_loss(first, second).backward()
    a, b = first["stage3"]["depth"], second["stage3"]["depth"]
    torch.testing.assert_close(a.grad, 2 * (a - b).detach() / a.numel())
    torch.testing.assert_close(b.grad, -a.grad)
    with pytest.raises(ValueError, match="differ in shape"):
        pi_model_loss(first, {"stage3": {"depth": a[:, :4]}})


# --------------------------------------------------------------------------------------------- overall


def test_total_loss_is_eq13_over_the_present_terms():
    values = {
        "sup": torch.tensor(1.0),
        "photo": torch.tensor(2.0),
        "consis": torch.tensor(3.0),
        "style": torch.tensor(4.0),
    }
    assert total_loss(values, LossWeights()).item() == pytest.approx(1.0 + 2.0 + 0.1 * 3.0 + 1.0 * 4.0)
    assert total_loss({"photo": values["photo"]}).item() == pytest.approx(2.0)
    custom = LossWeights(sup=0.5, photo=0.0, consis=1.0, style=2.0)
    assert total_loss(values, custom).item() == pytest.approx(0.5 + 3.0 + 8.0)
    pi_model = {"sup": values["sup"], "pi": torch.tensor(5.0)}  # the Pi-model baseline: L_sup + pi L_pi
    assert total_loss(pi_model).item() == pytest.approx(6.0)
    assert total_loss(pi_model, LossWeights(pi=0.2)).item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="unknown loss term"):
        total_loss({"smooth": values["sup"]})
    with pytest.raises(ValueError, match="at least one"):
        total_loss({})


def test_parse_terms_gives_each_ablation_row():
    assert parse_terms("sup,photo,consis,style") == Terms(sup=True, photo=True, consis=True, style=True)
    assert parse_terms(" photo ") == Terms(photo=True)
    assert parse_terms("sup,pi") == Terms(sup=True, pi=True) and str(parse_terms("pi,sup")) == "sup,pi"
    assert parse_terms("sup , consis,photo").names() == ("sup", "photo", "consis")
    for text in ("photo", "sup", "sup,photo,consis", "sup,photo,consis,style"):
        assert str(parse_terms(text)) == text
    with pytest.raises(ValueError, match="unknown loss term.*smooth"):
        parse_terms("sup,smooth")
    with pytest.raises(ValueError, match="no loss term"):
        parse_terms(" , ")
