"""common.geometry: every function against an independent per-pixel computation in numpy (float64)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from common.geometry import (
    BORDER_TOLERANCE_PX,
    backproject,
    homography_warp,
    intrinsic_projection,
    normalize_pixels,
    pixel_grid,
    project,
    sampling_layout,
    warp_by_depth,
)
from tests.base import EXACT


def intrinsic(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    f = width * rng.uniform(0.9, 1.2)
    return np.array([[f, 0.0, (width - 1) / 2 + rng.uniform(-0.7, 0.7)], [0.0, f * 1.05, (height - 1) / 2], [0, 0, 1]])


def extrinsic(rng: np.random.Generator, angle: float, shift: float) -> np.ndarray:
    """World -> camera with a random rotation of up to ``angle`` rad per axis and translation up to ``shift``."""
    e = np.eye(4)
    e[:3, :3] = Rotation.from_euler("xyz", rng.uniform(-angle, angle, 3)).as_matrix()
    e[:3, 3] = rng.uniform(-shift, shift, 3)
    return e


def cameras(batch: int, width: int, height: int, seed: int) -> tuple[np.ndarray, ...]:
    """(K_ref, E_ref, K_src, E_src), each (B, ...): nearby views looking at depths around 5 units."""
    rng = np.random.default_rng(seed)
    k_ref = np.stack([intrinsic(width, height, rng) for _ in range(batch)])
    k_src = np.stack([intrinsic(width, height, rng) for _ in range(batch)])
    e_ref = np.stack([extrinsic(rng, 0.3, 2.0) for _ in range(batch)])
    e_src = np.stack([e @ extrinsic(rng, 0.08, 0.6) for e in e_ref])
    return k_ref, e_ref, k_src, e_src


def t64(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))


def projection(k: np.ndarray, e: np.ndarray) -> np.ndarray:
    p = e.copy()
    p[..., :3, :4] = k @ e[..., :3, :4]
    return p


def bilinear_zero_padded(image: np.ndarray, u: float, v: float) -> np.ndarray:
    """image (C, H, W) at pixel (u, v), pixel centres at integers, zero outside: the hand-written reference."""
    _, h, w = image.shape
    u0, v0 = math.floor(u), math.floor(v)
    out = np.zeros(image.shape[0])
    for du in (0, 1):
        for dv in (0, 1):
            x, y = u0 + du, v0 + dv
            weight = (1 - abs(u - x)) * (1 - abs(v - y))
            if 0 <= x < w and 0 <= y < h:
                out += weight * image[:, y, x]
    return out


def ref_pixel_to_world(k: np.ndarray, e: np.ndarray, i: int, j: int, depth: float) -> np.ndarray:
    """World point of reference pixel (row i, column j) at camera-frame depth ``depth``."""
    cam = depth * np.linalg.solve(k, [j, i, 1.0])
    return np.linalg.solve(e, np.append(cam, 1.0))[:3]


def world_to_pixel(k: np.ndarray, e: np.ndarray, world: np.ndarray) -> tuple[float, float, float]:
    x, y, z = e[:3, :3] @ world + e[:3, 3]
    return k[0, 0] * x / z + k[0, 1] * y / z + k[0, 2], k[1, 1] * y / z + k[1, 2], z


# --------------------------------------------------------------------------------- grid conventions


def test_pixel_grid_is_row_major_u_v_1() -> None:
    grid = pixel_grid(3, 4, dtype=torch.float64)
    assert grid.shape == (3, 12) and grid.dtype == torch.float64
    for i in range(3):
        for j in range(4):
            assert grid[:, i * 4 + j].tolist() == [j, i, 1]


def test_align_corners_true_samples_pixel_centres_exactly() -> None:
    h, w = 5, 7
    image = torch.rand(1, 2, h, w, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    uv = pixel_grid(h, w, dtype=torch.float64)[:2].T.reshape(1, h, w, 2)
    grid = normalize_pixels(uv, h, w)
    assert grid[0, 0, 0].tolist() == [-1, -1] and grid[0, -1, -1].tolist() == [1, 1]
    sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    torch.testing.assert_close(sampled, image, rtol=0, atol=1e-12)
    # The same grid under align_corners=False reads between pixels (and outside at the borders): the
    # convention is a fact of the model, not a detail.
    other = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    assert (other - image).abs().max() > 0.05


def test_normalize_pixels_formula() -> None:
    uv = torch.tensor([[0.0, 0.0], [6.0, 4.0], [3.0, 2.0], [1.5, -1.0]])
    expected = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [1.5 / 3 - 1, -1.5]])
    torch.testing.assert_close(normalize_pixels(uv, 5, 7), expected)


def test_intrinsic_projection() -> None:
    k_ref, e_ref, _, _ = cameras(2, 8, 6, seed=1)
    got = intrinsic_projection(t64(k_ref), t64(e_ref))
    for b in range(2):
        k4 = np.eye(4)
        k4[:3, :3] = k_ref[b]
        np.testing.assert_allclose(got[b].numpy(), k4 @ e_ref[b], rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------- backproject / project


def test_backproject_against_per_pixel_loop_and_round_trip() -> None:
    b, h, w = 2, 4, 5
    k, e, _, _ = cameras(b, w, h, seed=2)
    e[1, :3, :3] *= 1.001  # a rotation orthonormal only to print precision must still invert exactly
    depth = np.random.default_rng(3).uniform(2.0, 8.0, (b, h, w))
    world = backproject(t64(depth), t64(k), t64(e)).numpy()
    assert world.shape == (b, 3, h, w)
    for n in range(b):
        for i in range(h):
            for j in range(w):
                np.testing.assert_allclose(world[n, :, i, j], ref_pixel_to_world(k[n], e[n], i, j, depth[n, i, j]))
    uv, z = project(t64(world.reshape(b, 3, -1)), t64(k), t64(e))
    np.testing.assert_allclose(z.numpy(), depth.reshape(b, -1), rtol=1e-12)
    grid = pixel_grid(h, w, dtype=torch.float64)[:2].expand(b, 2, h * w)
    np.testing.assert_allclose(uv.numpy(), grid.numpy(), atol=1e-9)


def test_project_against_per_point_loop() -> None:
    _, _, k, e = cameras(2, 8, 6, seed=4)
    points = np.random.default_rng(5).uniform(-3, 3, (2, 3, 10)) + np.array([0, 0, 6.0])[:, None]
    uv, z = project(t64(points), t64(k), t64(e))
    assert uv.shape == (2, 2, 10) and z.shape == (2, 10)
    for n in range(2):
        for m in range(10):
            u, v, depth = world_to_pixel(k[n], e[n], points[n, :, m])
            np.testing.assert_allclose([uv[n, 0, m], uv[n, 1, m], z[n, m]], [u, v, depth], rtol=1e-12)


# --------------------------------------------------------------------------------- homography warp


def homography_reference(feature, k_ref, e_ref, k_src, e_src, depths) -> np.ndarray:
    """Per pixel and depth: lift the reference pixel, project into the source, bilinear sample by hand.

    depths (B, D, H, W). Returns (B, C, D, H, W)."""
    b, c, h, w = feature.shape
    d = depths.shape[1]
    out = np.zeros((b, c, d, h, w))
    for n in range(b):
        for k in range(d):
            for i in range(h):
                for j in range(w):
                    world = ref_pixel_to_world(k_ref[n], e_ref[n], i, j, depths[n, k, i, j])
                    u, v, _ = world_to_pixel(k_src[n], e_src[n], world)
                    out[n, :, k, i, j] = bilinear_zero_padded(feature[n], u, v)
    return out


@pytest.mark.parametrize("per_pixel", [False, True], ids=["fronto-parallel (B, D)", "per-pixel (B, D, H, W)"])
def test_homography_warp_against_per_pixel_loop(per_pixel: bool) -> None:
    b, c, d, h, w = 2, 3, 4, 5, 6
    k_ref, e_ref, k_src, e_src = cameras(b, w, h, seed=6)
    rng = np.random.default_rng(7)
    feature = rng.normal(size=(b, c, h, w))
    if per_pixel:
        depth_values = rng.uniform(2.0, 9.0, (b, d, h, w))
        depths = depth_values
    else:
        depth_values = np.sort(rng.uniform(2.0, 9.0, (b, d)), axis=1)
        depths = np.broadcast_to(depth_values[:, :, None, None], (b, d, h, w))
    expected = homography_reference(feature, k_ref, e_ref, k_src, e_src, depths)
    assert (expected == 0).any() and (expected != 0).mean() > 0.5  # some samples fall outside, most inside
    p_src, p_ref = t64(projection(k_src, e_src)), t64(projection(k_ref, e_ref))
    warped = homography_warp(t64(feature), p_src, p_ref, t64(depth_values))
    assert warped.shape == (b, c, d, h, w) and warped.dtype == torch.float64
    np.testing.assert_allclose(warped.numpy(), expected, atol=1e-9)
    # The float32 path (the model's) agrees to float32 precision.
    warped32 = homography_warp(t64(feature).float(), p_src.float(), p_ref.float(), t64(depth_values).float())
    assert warped32.dtype == torch.float32
    np.testing.assert_allclose(warped32.numpy(), expected, atol=2e-3)


def test_homography_warp_gradient_flows_to_features_only() -> None:
    b, c, h, w = 1, 2, 4, 5
    k_ref, e_ref, k_src, e_src = cameras(b, w, h, seed=8)
    p_src, p_ref = t64(projection(k_src, e_src)), t64(projection(k_ref, e_ref))
    feature = torch.randn(b, c, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    depth_values = torch.tensor([[3.0, 5.0, 7.0]], dtype=torch.float64, requires_grad=True)
    feature.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: homography_warp(f, p_src, p_ref, depth_values), (feature,))
    homography_warp(feature, p_src, p_ref, depth_values).sum().backward()
    assert feature.grad is not None and feature.grad.abs().sum() > 0
    assert depth_values.grad is None  # the sampling grid carries no gradient, as in CasMVSNet


def test_sampling_layout_changes_no_bit_of_grid_sample_or_its_gradients() -> None:
    gen = torch.Generator().manual_seed(10)
    feature = torch.randn(2, 5, 7, 9, generator=gen)
    grid = torch.rand(2, 12, 9, 2, generator=gen) * 2.4 - 1.2  # some taps outside the map
    upstream = torch.randn(2, 5, 12, 9, generator=gen)
    fast = sampling_layout(feature)
    assert fast.is_contiguous(memory_format=torch.channels_last) and torch.equal(fast, feature)
    assert sampling_layout(fast) is fast  # no copy when it already is
    results = []
    for layout in (feature, fast):
        leaf, taps = layout.detach().clone().requires_grad_(True), grid.clone().requires_grad_(True)
        if layout is fast:
            assert leaf.is_contiguous(memory_format=torch.channels_last)
        out = F.grid_sample(leaf, taps, mode="bilinear", padding_mode="zeros", align_corners=True)
        (out * upstream).sum().backward()
        results.append((out.detach(), leaf.grad, taps.grad))
    for plain, channels_last in zip(*results, strict=True):
        assert torch.equal(plain, channels_last)


# ----------------------------------------------------------------------------------- warp by depth


def warp_reference(image, depth, k_ref, e_ref, k_src, e_src) -> tuple[np.ndarray, np.ndarray]:
    """Per reference pixel: lift with its depth, project into the source, validity, bilinear sample."""
    b, c, hs, ws = image.shape
    _, h, w = depth.shape
    out, valid = np.zeros((b, c, h, w)), np.zeros((b, h, w), dtype=bool)
    tol = BORDER_TOLERANCE_PX
    for n in range(b):
        for i in range(h):
            for j in range(w):
                u, v, z = world_to_pixel(
                    k_src[n], e_src[n], ref_pixel_to_world(k_ref[n], e_ref[n], i, j, depth[n, i, j])
                )
                if z > 1e-6 and -tol <= u <= ws - 1 + tol and -tol <= v <= hs - 1 + tol:
                    valid[n, i, j] = True
                    out[n, :, i, j] = bilinear_zero_padded(image[n], min(max(u, 0), ws - 1), min(max(v, 0), hs - 1))
    return out, valid


def test_warp_by_depth_against_per_pixel_loop() -> None:
    b, c, h, w, hs, ws = 2, 3, 5, 6, 7, 9  # the source image has its own size (and its own K)
    k_ref, e_ref, _, e_src = cameras(b, w, h, seed=10)
    rng = np.random.default_rng(11)
    k_src = np.stack([intrinsic(ws, hs, rng) for _ in range(b)])
    image = rng.uniform(size=(b, c, hs, ws))
    depth = rng.uniform(2.0, 9.0, (b, h, w))
    depth[0, 0, :3] = [-4.0, 0.0, -0.5]  # behind the reference camera, hence behind the nearby source
    expected, expected_valid = warp_reference(image, depth, k_ref, e_ref, k_src, e_src)
    assert 0.3 < expected_valid.mean() < 1.0  # both cases present
    warped, valid = warp_by_depth(t64(image), t64(depth), t64(k_ref), t64(e_ref), t64(k_src), t64(e_src))
    assert warped.shape == (b, c, h, w) and valid.shape == (b, h, w) and valid.dtype == torch.bool
    np.testing.assert_array_equal(valid.numpy(), expected_valid)
    np.testing.assert_allclose(warped.numpy(), expected, atol=1e-9)
    np.testing.assert_array_equal(warped.numpy().transpose(0, 2, 3, 1)[~expected_valid], 0.0)


def test_warp_by_depth_mask_needs_the_point_in_front_of_the_source() -> None:
    """With one camera, a negative depth projects to the very pixel it came from: inside the image, but
    behind the camera, so invalid and zero."""
    k, e, _, _ = cameras(1, 6, 4, seed=12)
    image = torch.rand(1, 1, 4, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(13)) + 0.5
    depth = torch.full((1, 4, 6), 5.0, dtype=torch.float64)
    depth[0, 1, 2] = -5.0
    warped, valid = warp_by_depth(image, depth, t64(k), t64(e), t64(k), t64(e))
    assert not valid[0, 1, 2] and valid.sum() == 23
    assert warped[0, 0, 1, 2] == 0


def test_warp_by_depth_identity_returns_the_image() -> None:
    """Same camera both sides (float32, the training dtype): every pixel valid, border pixels included."""
    k, e, _, _ = cameras(2, 16, 12, seed=14)
    image = torch.rand(2, 3, 12, 16, generator=torch.Generator().manual_seed(15))
    depth = torch.rand(2, 12, 16, generator=torch.Generator().manual_seed(16)) * 5 + 2
    kt, et = t64(k).float(), t64(e).float()
    warped, valid = warp_by_depth(image, depth, kt, et, kt, et)
    assert valid.all()
    torch.testing.assert_close(warped, image, rtol=0, atol=1e-4)


def test_warp_by_depth_gradcheck_in_depth_and_image() -> None:
    """Gradient through the sampling position: gradcheck where every projection stays off the pixel grid's
    kinks (bilinear interpolation is not differentiable at integer coordinates)."""
    b, h, w = 1, 3, 4
    k, e, _, _ = cameras(b, w, h, seed=17)
    k_src = k.copy()
    k_src[:, :2, 2] += 1.0  # a source image one pixel larger on every side keeps every sample inside
    e_src = e.copy()
    e_src[:, :3, 3] += [0.35, -0.25, 0.1]  # a shift: the flow depends on the depth
    depth = 4.0 + np.random.default_rng(18).uniform(0.0, 1.0, (b, h, w))
    _, valid = warp_reference(np.zeros((b, 1, h + 2, w + 2)), depth, k, e, k_src, e_src)
    uv = [
        world_to_pixel(k_src[0], e_src[0], ref_pixel_to_world(k[0], e[0], i, j, depth[0, i, j]))[:2]
        for i in range(h)
        for j in range(w)
    ]
    frac = np.array(uv) % 1.0
    assert valid.all() and ((frac > 0.05) & (frac < 0.95)).all(), "precondition: off the kinks, inside"
    image = torch.rand(b, 2, h + 2, w + 2, dtype=torch.float64, generator=torch.Generator().manual_seed(19))
    depth_t = t64(depth).requires_grad_(True)
    image.requires_grad_(True)

    def warped(d: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
        return warp_by_depth(img, d, t64(k), t64(e), t64(k_src), t64(e_src))[0]

    assert torch.autograd.gradcheck(warped, (depth_t, image))
    warped(depth_t, image).sum().backward()
    assert depth_t.grad.abs().min() > 0  # every pixel's depth moves its sample


def test_the_warps_keep_float32_geometry_under_bfloat16_autocast() -> None:
    """Under torch.autocast the projections and warps give the float32 results bit for bit: their matrix
    products do not drop to bf16 (which put pixel coordinates of a 288x216 map several pixels off)."""
    b, c, d, h, w = 1, 4, 6, 216, 288
    k_ref, e_ref, k_src, e_src = cameras(b, w, h, seed=12)
    rng = np.random.default_rng(13)
    feature = t64(rng.normal(size=(b, c, h, w))).float()
    depth = t64(rng.uniform(4.0, 6.0, (b, h, w))).float()
    planes = t64(np.sort(rng.uniform(4.0, 6.0, (b, d)), axis=1)).float()
    kr, er, ks, es = (t64(a).float() for a in (k_ref, e_ref, k_src, e_src))

    def warps() -> tuple[torch.Tensor, ...]:
        p_src, p_ref = intrinsic_projection(ks, es), intrinsic_projection(kr, er)
        return (p_src, homography_warp(feature, p_src, p_ref, planes), *warp_by_depth(feature, depth, kr, er, ks, es))

    expected = warps()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = warps()
    assert (expected[1] != 0).float().mean() > 0.5
    for ours, reference in zip(low, expected, strict=True):
        assert ours.dtype == reference.dtype
        torch.testing.assert_close(ours, reference, **EXACT)
