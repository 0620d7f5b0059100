"""Tests for stylegen.spn: the propagation against a per-pixel loop, gradients, the SPN, the loss, checkpoints."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from common.errors import DataError
from stylegen.spn import (
    DIRECTIONS,
    SPN,
    SparseCorrespondences,
    bounded_gates,
    colour_map,
    load_spn,
    match_colour,
    propagate,
    propagate_directions,
    sample_pixels,
    save_spn,
    sparse_consistency,
    spn_loss,
)
from tests.base import EXACT

# For each direction: (scan over rows?, step order reversed?). The previous line is one step back along the
# scan; g1 / g3 link to the neighbour at -1 / +1 across the scan (row above / column to the left for g1).
_SCANS = {"LR": (False, False), "RL": (False, True), "TB": (True, False), "BT": (True, True)}


def _loop_propagation(x: torch.Tensor, gates: torch.Tensor, direction: str) -> torch.Tensor:
    """Plain per-pixel implementation of one direction in the image frame, (B, C, H, W) float64."""
    b, c, h, w = x.shape
    d = DIRECTIONS.index(direction)
    g = [gates[:, (3 * d + k) * c : (3 * d + k + 1) * c] for k in range(3)]
    by_rows, reverse = _SCANS[direction]
    steps, across = (h, w) if by_rows else (w, h)
    order = range(steps - 1, -1, -1) if reverse else range(steps)
    back = 1 if reverse else -1
    out = torch.zeros_like(x)
    for n in range(b):
        for ch in range(c):
            for s in order:
                for a in range(across):
                    i, j = (s, a) if by_rows else (a, s)
                    prev = s + back
                    gs, hs = [], []
                    for k, offset in enumerate((-1, 0, 1)):
                        a2 = a + offset
                        if 0 <= prev < steps and 0 <= a2 < across:
                            pi, pj = (prev, a2) if by_rows else (a2, prev)
                            gs.append(float(g[k][n, ch, i, j]))
                            hs.append(float(out[n, ch, pi, pj]))
                    total = sum(abs(v) for v in gs)
                    if total >= 1:
                        gs = [v / total for v in gs]
                    value = (1 - sum(gs)) * float(x[n, ch, i, j]) + sum(gv * hv for gv, hv in zip(gs, hs, strict=True))
                    out[n, ch, i, j] = value
    return out


@pytest.mark.parametrize("size", [(4, 6), (5, 5), (6, 3)])
def test_propagation_matches_per_pixel_loop(size):
    h, w = size
    gen = torch.Generator().manual_seed(h * 10 + w)
    x = torch.rand(2, 2, h, w, generator=gen, dtype=torch.float64)
    gates = torch.rand(2, 24, h, w, generator=gen, dtype=torch.float64) * 1.4 - 0.7  # some sums >= 1, some not
    per_dir = propagate_directions(x, gates)
    expected = torch.stack([_loop_propagation(x, gates, d) for d in DIRECTIONS])
    torch.testing.assert_close(per_dir, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(propagate(x, gates), expected.mean(dim=0), rtol=1e-12, atol=1e-12)


def test_zero_gates_are_identity_and_first_line_is_x():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 5, 7, generator=gen)
    assert torch.equal(propagate(x, torch.zeros(1, 36, 5, 7)), x)
    out = propagate_directions(x, torch.rand(1, 36, 5, 7, generator=gen))
    assert torch.equal(out[0, ..., 0], x[..., 0])  # LR: column 0
    assert torch.equal(out[1, ..., -1], x[..., -1])  # RL: last column
    assert torch.equal(out[2, ..., 0, :], x[..., 0, :])  # TB: row 0
    assert torch.equal(out[3, ..., -1, :], x[..., -1, :])  # BT: last row


def test_gradcheck_through_masking_normalisation_and_merge():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    # gate magnitudes straddle the normalisation threshold: sums of |g| from about 0.3 to 2.4
    raw = torch.rand(1, 24, 4, 5, generator=gen, dtype=torch.float64) * 1.6 - 0.8
    gates = (raw + 0.05 * torch.sign(raw)).requires_grad_(True)  # keep clear of |g| = 0
    assert torch.autograd.gradcheck(propagate, (x, gates), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradcheck(lambda a, g: propagate_directions(a, g).sum(0), (x, gates), eps=1e-6, atol=1e-7)


def test_gradcheck_unnormalised_scan_values():
    # small gates: the plain recurrence, no normalisation active, per direction
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(1, 1, 5, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    gates = (torch.rand(1, 12, 5, 3, generator=gen, dtype=torch.float64) * 0.6 - 0.3).requires_grad_(True)
    assert torch.autograd.gradcheck(propagate_directions, (x, gates), eps=1e-6, atol=1e-7)


def test_bounded_gates_keep_the_input_weight_for_any_head_output():
    m = 0.1
    raw = torch.randn(2, 12 * 3, 5, 7, dtype=torch.float64) * 50.0
    gates = bounded_gates(raw, m).reshape(2, 4, 3, 3, 5, 7)
    a = raw.reshape(2, 4, 3, 3, 5, 7)
    for d in range(4):
        for k in range(3):
            expected = (1 - m) * a[:, d, k] / (1 + a[:, d].abs().sum(dim=1))  # by hand, one gate at a time
            torch.testing.assert_close(gates[:, d, k], expected)
    assert (gates.abs().sum(dim=2) < 1 - m).all()
    assert (bounded_gates(torch.zeros(1, 12, 2, 2), m) == 0).all()


@pytest.mark.parametrize("form", ["detail", "paper"])
def test_untrained_spn_is_identity_for_any_size(form):
    spn = SPN(width=4, form=form)
    gen = torch.Generator().manual_seed(3)
    for h, w in [(13, 7), (1, 9), (16, 16)]:
        x, guide = torch.rand(2, 3, h, w, generator=gen), torch.rand(2, 3, h, w, generator=gen)
        torch.testing.assert_close(spn(x, guide), x, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="form"):
        SPN(form="maximum")
    with pytest.raises(ValueError, match="guide"):
        spn(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 9))
    with pytest.raises(ValueError, match="x must be"):
        spn(torch.rand(1, 4, 8, 8), torch.rand(1, 4, 8, 8))
    with pytest.raises(ValueError, match="detail_gain"):
        SPN(detail_gain=0.0)


def _covariance_by_hand(image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (3,) and covariance (3, 3) over pixels (divided by N) of one (3, H, W) image, float64, by a loop."""
    pixels = [image[:, i, j].double() for i in range(image.shape[1]) for j in range(image.shape[2])]
    mean = sum(pixels) / len(pixels)
    cov = sum(torch.outer(p - mean, p - mean) for p in pixels) / len(pixels)
    return mean, cov


def test_match_colour_gives_the_reference_mean_and_covariance():
    gen = torch.Generator().manual_seed(11)
    image = torch.rand(2, 3, 9, 7, generator=gen, dtype=torch.float64)
    mix = torch.tensor([[0.5, 0.2, 0.0], [0.1, 0.3, 0.1], [0.0, 0.4, 0.2]], dtype=torch.float64)
    reference = torch.einsum("ck,bkhw->bchw", mix, torch.rand(2, 3, 5, 6, generator=gen, dtype=torch.float64)) + 0.2
    out = match_colour(image, reference)
    for b in range(2):
        mean, cov = _covariance_by_hand(out[b])
        ref_mean, ref_cov = _covariance_by_hand(reference[b])
        torch.testing.assert_close(mean, ref_mean)
        torch.testing.assert_close(cov, ref_cov)
    # an affine map of the pixels: a constant image stays constant, and the map is the same for every pixel
    a, offset = colour_map(image, reference)
    by_hand = torch.einsum("bck,bkhw->bchw", a, image) + offset.view(2, 3, 1, 1)
    torch.testing.assert_close(out, by_hand)
    torch.testing.assert_close(match_colour(reference, reference), reference)


def test_spn_adds_the_propagated_grey_detail_then_matches_colour():
    torch.manual_seed(4)
    spn = SPN(width=4, detail_gain=1.5)
    torch.nn.init.normal_(spn.guidance.head.weight, std=0.1)
    gen = torch.Generator().manual_seed(5)
    x, guide = torch.rand(2, 3, 9, 11, generator=gen), torch.rand(2, 3, 9, 11, generator=gen)
    with torch.inference_mode():
        out = spn(x, guide)
        gates = spn.guidance(guide)
    grey = 0.299 * guide[:, :1] + 0.587 * guide[:, 1:2] + 0.114 * guide[:, 2:]
    base = torch.stack([_loop_propagation(grey.double(), gates.double(), d) for d in DIRECTIONS]).mean(dim=0)
    detail = (grey.double() - base).float()
    torch.testing.assert_close(spn.detail(guide), detail, rtol=0, atol=1e-5)
    torch.testing.assert_close(out, match_colour(x + 1.5 * detail, x), rtol=0, atol=1e-5)
    assert not torch.allclose(out, x, atol=1e-3)
    for b in range(2):  # the stylised image's colour statistics stay
        torch.testing.assert_close(_covariance_by_hand(out[b])[1], _covariance_by_hand(x[b])[1], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(out, spn(x, guide).detach())


# ----------------------------------------------------------------------------------------------- loss


def test_paper_form_propagates_the_distorted_image_per_channel():
    """form="paper": y = mean over directions of each colour channel's own scan of x, gates from the guide."""
    torch.manual_seed(6)
    spn = SPN(width=4, form="paper")
    torch.nn.init.normal_(spn.guidance.head.weight, std=0.1)
    gen = torch.Generator().manual_seed(7)
    x, guide = torch.rand(2, 3, 8, 10, generator=gen), torch.rand(2, 3, 8, 10, generator=gen)
    with torch.inference_mode():
        out = spn(x, guide)
        gates = spn.guidance(guide)
    assert gates.shape == (2, 36, 8, 10)
    expected = torch.stack([_loop_propagation(x.double(), gates.double(), d) for d in DIRECTIONS]).mean(dim=0)
    torch.testing.assert_close(out, expected.float(), rtol=0, atol=1e-5)
    assert not torch.allclose(out, x, atol=1e-3)
    # a propagation only mixes x's own values: a constant image stays constant, whatever the gates
    flat = torch.full_like(x, 0.3)
    torch.testing.assert_close(spn(flat, guide).detach(), flat, rtol=0, atol=1e-5)


def _bilinear_by_hand(img: torch.Tensor, u: float, v: float) -> torch.Tensor:
    """Bilinear value of (C, H, W) at pixel (u, v), pixel centres at integers."""
    j0, i0 = int(u // 1), int(v // 1)
    a, b = u - j0, v - i0
    j1, i1 = min(j0 + 1, img.shape[2] - 1), min(i0 + 1, img.shape[1] - 1)
    return (
        (1 - a) * (1 - b) * img[:, i0, j0]
        + a * (1 - b) * img[:, i0, j1]
        + (1 - a) * b * img[:, i1, j0]
        + a * b * img[:, i1, j1]
    )


def test_sample_pixels_matches_hand_bilinear():
    img = torch.arange(3 * 4 * 5, dtype=torch.float32).reshape(3, 4, 5) ** 1.5
    points = [(1.25, 0.5), (0.0, 0.0), (4.0, 3.0), (3.9, 2.1), (2.0, 1.0)]
    got = sample_pixels(img, torch.tensor(points))
    for k, (u, v) in enumerate(points):
        torch.testing.assert_close(got[k], _bilinear_by_hand(img, u, v))


def test_sparse_term_against_hand_sum_and_off_image_points_dropped():
    gen = torch.Generator().manual_seed(5)
    images = torch.rand(3, 3, 6, 8, generator=gen)
    filtered = torch.rand(3, 3, 6, 8, generator=gen)
    ref = [torch.tensor([[1.5, 2.25], [0.0, 5.0]]), torch.tensor([[3.0, 1.0], [9.0, 1.0]])]  # (9, 1): off view 0
    src = [torch.tensor([[6.5, 0.75], [7.0, 4.5]]), torch.tensor([[2.2, 3.3], [1.0, 1.0]])]
    value, count = sparse_consistency(filtered, images, SparseCorrespondences(tuple(ref), tuple(src)))
    used = [(0, 0), (0, 1), (1, 0)]  # (source index, point index)
    expected = sum(
        (_bilinear_by_hand(images[0], *ref[k][p].tolist()) - _bilinear_by_hand(filtered[k + 1], *src[k][p].tolist()))
        .square()
        .sum()
        for k, p in used
    ) / len(used)
    assert count == 3
    torch.testing.assert_close(value, expected)


def test_sparse_points_count_within_half_a_pixel_of_the_outer_centres():
    """On a 6 x 8 image (centres u 0..7, v 0..5) a point is on the image up to half a pixel beyond the outer
    centres, 7.5 / 5.5 and -0.5 included, and off it a quarter pixel further; on it, it takes the border value."""
    gen = torch.Generator().manual_seed(8)
    images, filtered = torch.rand(2, 3, 6, 8, generator=gen), torch.rand(2, 3, 6, 8, generator=gen)
    on = [(7.5, 2.0), (-0.5, 3.0), (3.0, 5.5), (4.0, -0.5)]
    off = [(7.75, 2.0), (-0.75, 3.0), (3.0, 5.75), (4.0, -0.75), (7.9, 5.9)]
    src = torch.tensor(on + off)
    ref = torch.full_like(src, 2.5)
    value, count = sparse_consistency(filtered, images, SparseCorrespondences((ref,), (src,)))
    assert count == len(on)
    target = _bilinear_by_hand(images[0], 2.5, 2.5)
    expected = sum(
        (target - _bilinear_by_hand(filtered[1], min(max(u, 0), 7), min(max(v, 0), 5))).square().sum() for u, v in on
    ) / len(on)
    torch.testing.assert_close(value, expected)


def _linear_views(height: int, width: int, shift: tuple[float, float]) -> torch.Tensor:
    """Two views of a linear colour ramp, the second translated by ``shift`` (du, dv) pixels."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32), indexing="ij"
    )
    coef = torch.tensor([[0.02, 0.01, 0.1], [-0.01, 0.03, 0.4], [0.005, -0.02, 0.7]])

    def ramp(uu, vv):
        return coef[:, 0, None, None] * uu + coef[:, 1, None, None] * vv + coef[:, 2, None, None]

    return torch.stack((ramp(u, v), ramp(u + shift[0], v + shift[1])))


def test_sparse_term_zero_when_views_consistent():
    du, dv = 1.3, -0.6
    images = _linear_views(10, 12, (du, dv))  # view 1 at (u, v) shows view 0 at (u + du, v + dv)
    src = torch.tensor([[2.2, 3.7], [5.0, 5.0], [8.4, 7.1]])
    ref = src + torch.tensor([du, dv])
    matches = SparseCorrespondences((ref,), (src,))
    value, count = sparse_consistency(images, images, matches)
    assert count == 3
    assert float(value) < 1e-10
    loss, parts = spn_loss(SPN(width=4), images, images, matches)  # untrained SPN: filtered = distorted = images
    assert parts.has_sparse and parts.num_points == 3 and float(loss.detach()) < 1e-10


def test_loss_without_points_is_dense_term_and_flagged():
    gen = torch.Generator().manual_seed(6)
    spn = SPN(width=4)
    images, distorted = torch.rand(2, 3, 8, 8, generator=gen), torch.rand(2, 3, 8, 8, generator=gen)
    matches = SparseCorrespondences((torch.tensor([[20.0, 1.0]]),), (torch.tensor([[1.0, 1.0]]),))  # off-image
    loss, parts = spn_loss(spn, distorted, images, matches)
    assert not parts.has_sparse and parts.num_points == 0 and parts.sparse == 0.0
    torch.testing.assert_close(loss, (distorted - images).square().sum(1).mean())  # identity SPN
    assert parts.dense == pytest.approx(float(loss.detach()))
    with pytest.raises(ValueError, match="source views"):
        spn_loss(spn, distorted, images, SparseCorrespondences((), ()))
    with pytest.raises(ValueError, match=r"\(P, 2\)"):
        SparseCorrespondences((torch.zeros(3, 2),), (torch.zeros(4, 2),))


def test_loss_decreases_on_blurred_views():
    gen = torch.Generator().manual_seed(7)
    cells = torch.rand(1, 3, 6, 6, generator=gen)
    cells = 0.8 * cells.mean(dim=1, keepdim=True) + 0.2 * cells  # mostly grey: the SPN restores grey structure
    base = F.interpolate(cells, size=(26, 26), mode="nearest")  # piecewise flat
    images = torch.cat((base[..., 2:26, 0:24], base[..., 0:24, 2:26]))  # view 1 at (u, v) = view 0 at (u+2, v-2)
    blur = torch.full((3, 1, 5, 5), 1 / 25)
    distorted = F.conv2d(F.pad(images, (2, 2, 2, 2), mode="replicate"), blur, groups=3)  # the structure lost
    src = torch.tensor([[float(j), float(i)] for i in range(2, 22, 3) for j in range(0, 20, 3)])
    matches = SparseCorrespondences((src + torch.tensor([2.0, -2.0]),), (src,))
    torch.manual_seed(7)
    spn = SPN(width=8)
    opt = torch.optim.Adam(spn.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        loss, parts = spn_loss(spn, distorted, images, matches)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert parts.has_sparse and parts.num_points == len(src)
    assert losses[-1] < 0.7 * losses[0]  # 0.048 -> 0.025 here (the identity SPN's loss is the first)


# ----------------------------------------------------------------------------------------- checkpoint


def _trained_like_spn(form: str = "detail") -> SPN:
    torch.manual_seed(8)
    spn = SPN(width=4, form=form)
    torch.nn.init.normal_(spn.guidance.head.weight, std=0.2)
    return spn


@pytest.mark.parametrize("form", ["detail", "paper"])
def test_checkpoint_round_trip(tmp_path, form):
    spn = _trained_like_spn(form)
    path = tmp_path / "spn" / "spn.pt"
    config = {"crop": [64, 64], "lr": 1e-3, "note": None}
    save_spn(path, spn, "ae-1234", config, {"psnr_db": 31.5, "steps": 100})
    assert sorted(p.name for p in path.parent.iterdir()) == ["spn.pt"]
    ckpt = load_spn(path, "cpu", expected_ae_id="ae-1234")
    assert ckpt.ae_id == "ae-1234" and ckpt.config == config and ckpt.metrics == {"psnr_db": 31.5, "steps": 100}
    assert not ckpt.spn.training and ckpt.spn.form == form
    x, guide = torch.rand(1, 3, 9, 10), torch.rand(1, 3, 9, 10)
    with torch.no_grad():
        torch.testing.assert_close(ckpt.spn(x, guide), spn(x, guide), **EXACT)


def test_checkpoint_refusals(tmp_path):
    spn = _trained_like_spn()
    path = tmp_path / "spn.pt"
    save_spn(path, spn, "ae-A", {}, {})
    with pytest.raises(DataError, match="ae-A") as err:
        load_spn(path, "cpu", expected_ae_id="ae-B")
    assert "ae-B" in str(err.value) and err.value.path == path
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="is not a SPN checkpoint of ours"):
        load_spn(bad, "cpu")
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": spn.state_dict()}, foreign)
    with pytest.raises(DataError, match="not an SPN checkpoint"):
        load_spn(foreign, "cpu")
    with pytest.raises(ValueError, match="plain"):
        save_spn(tmp_path / "x.pt", spn, "ae-A", {"path": tmp_path}, {})
    assert not (tmp_path / "x.pt").exists()
