"""Depth fusion: the vectorised filter against a plain per-pixel reference written here, for both variants,
on real files; geometric sanity on exact depth maps of a plane; input errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.data.io import Camera, PairEntry, read_cam, read_pfm, read_ply, write_cam, write_pfm
from common.errors import DataError
from trainer.fusion import FusionConfig, ViewFusion, fuse_scene, fuse_scene_to_ply, prediction_paths

SCENE = "scan1"
PLANE = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0]), -5.0  # unit normal n, offset: n.p + d = 0
CENTRES = [(-90.0, -60.0, 600.0), (90.0, -50.0, 610.0), (80.0, 70.0, 590.0), (-70.0, 60.0, 605.0)]
SIZES = [(24, 32), (24, 32), (24, 32), (20, 28)]  # (H, W); view 3 is smaller, with its own K


def _look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World -> camera extrinsic of a camera at ``centre`` looking at ``target``; ``up`` appears up in the image."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    rot = np.stack((x, np.cross(z, x), z))
    ext = np.eye(4)
    ext[:3, :3], ext[:3, 3] = rot, -rot @ centre
    return ext


def _cameras() -> list[Camera]:
    cams = []
    for centre, (h, w) in zip(CENTRES, SIZES, strict=True):
        k = np.array([[1.15 * w, 0, (w - 1) / 2 + 0.3], [0, 1.15 * w, (h - 1) / 2 - 0.2], [0, 0, 1]])
        cams.append(Camera(_look_at(np.array(centre), np.zeros(3), np.array([0.0, 1.0, 0.0])), k, 425.0, 2.5))
    return cams


def _plane_depth(cam: Camera, h: int, w: int) -> np.ndarray:
    """Exact camera-z depth of the plane at every pixel centre (ray through (u, v) in camera coordinates)."""
    normal, offset = PLANE
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.inv(cam.intrinsic) @ np.stack((u.ravel(), v.ravel(), np.ones(h * w)))  # z = 1
    rays_world = cam.extrinsic[:3, :3].T @ rays
    return (-(normal @ cam.center + offset) / (normal @ rays_world)).reshape(h, w)


def _write_scene(root: Path, depths: list[np.ndarray], confidences: list[np.ndarray]) -> list[PairEntry]:
    for view, (cam, depth, conf) in enumerate(zip(_cameras(), depths, confidences, strict=True)):
        paths = prediction_paths(root, SCENE, view)
        write_pfm(paths.depth, depth)
        write_pfm(paths.confidence, conf)
        write_cam(paths.cam, cam)
    views = range(len(depths))
    return [PairEntry(r, tuple(s for s in views if s != r), tuple(1.0 for s in views if s != r)) for r in views]


def _images(view: int) -> np.ndarray:
    h, w = SIZES[view]
    rng = np.random.default_rng(100 + view)
    return rng.random((h, w, 3)).astype(np.float32)


def _noisy_scene(root: Path) -> list[PairEntry]:
    rng = np.random.default_rng(7)
    depths, confs = [], []
    for cam, (h, w) in zip(_cameras(), SIZES, strict=True):
        depth = _plane_depth(cam, h, w) * (1 + rng.normal(0, 0.004, (h, w)))
        outliers = rng.random((h, w)) < 0.05
        depth[outliers] *= 1.1
        depth[0, :3] = 0.0  # no depth: never kept
        depths.append(depth.astype(np.float32))
        confs.append(rng.uniform(0.5, 1.0, (h, w)).astype(np.float32))
    return _write_scene(root, depths, confs)


# ------------------------------------------------------------------------------- per-pixel reference


def _bilinear_zero_border(img: np.ndarray, x: float, y: float) -> float:
    """Bilinear sample at (x, y) (pixel centres at integers), neighbours outside the image count as 0."""
    x0, y0 = math.floor(x), math.floor(y)
    total = 0.0
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < img.shape[0] and 0 <= xx < img.shape[1]:
                total += wx * wy * float(img[yy, xx])
    return total


def _passing(checks: list[tuple[float, float, float]], level: int, config: FusionConfig) -> list:
    px, rd = level * config.dynamic_pixel_step, level * config.dynamic_depth_step
    return [c for c in checks if c[0] < px and c[1] < rd]


def _reference_fusion(root: Path, pair: list[PairEntry], config: FusionConfig):
    """Straightforward loops over reference pixels and sources; returns ({view: mask}, xyz, rgb)."""
    maps = {}
    for view in range(len(SIZES)):
        paths = prediction_paths(root, SCENE, view)
        cam = read_cam(paths.cam)
        maps[view] = (read_pfm(paths.depth).astype(np.float64), read_pfm(paths.confidence), cam)
    masks, points, colours = {}, [], []
    for entry in pair:
        srcs = entry.sources[: config.num_src]
        depth, conf, cam = maps[entry.ref]
        k_inv, ext_inv = np.linalg.inv(cam.intrinsic), np.linalg.inv(cam.extrinsic)
        mask = np.zeros(depth.shape, dtype=bool)
        image = _images(entry.ref)
        for i in range(depth.shape[0]):
            for j in range(depth.shape[1]):
                d = depth[i, j]
                if not (conf[i, j] > config.confidence_threshold and d > 0):
                    continue
                ref_cam = k_inv @ np.array([j, i, 1.0]) * d
                checks = []  # (error px, relative error, reprojected depth) per usable source
                for s in srcs:
                    s_depth, _, s_cam = maps[s]
                    to_src = s_cam.extrinsic @ ext_inv
                    p = to_src[:3, :3] @ ref_cam + to_src[:3, 3]
                    if p[2] <= 0:
                        continue
                    pix = s_cam.intrinsic @ p
                    x, y = pix[0] / pix[2], pix[1] / pix[2]
                    ds = _bilinear_zero_border(s_depth, x, y)
                    if ds <= 0:
                        continue
                    back = cam.extrinsic @ np.linalg.inv(s_cam.extrinsic)
                    q = back[:3, :3] @ (np.linalg.inv(s_cam.intrinsic) @ np.array([x, y, 1.0]) * ds) + back[:3, 3]
                    r = cam.intrinsic @ q
                    err = math.hypot(r[0] / r[2] - j, r[1] / r[2] - i)
                    checks.append((err, abs(q[2] - d) / d, q[2]))
                if config.method == "normal":
                    good = [
                        c for c in checks if c[0] < config.pixel_threshold and c[1] < config.relative_depth_threshold
                    ]
                    keep = len(good) >= config.min_consistent_views
                else:
                    top = min(config.dynamic_max_level, len(srcs))
                    levels = range(config.dynamic_min_level, top + 1)
                    keep = any(len(_passing(checks, n, config)) >= n for n in levels)
                    good = _passing(checks, config.dynamic_max_level, config)
                if not keep:
                    continue
                mask[i, j] = True
                fused = (d + sum(c[2] for c in good)) / (1 + len(good))
                world = ext_inv @ np.append(k_inv @ np.array([j, i, 1.0]) * fused, 1.0)
                points.append(world[:3])
                colours.append(np.clip(np.rint(image[i, j] * 255), 0, 255))
        masks[entry.ref] = mask
    return masks, np.array(points).reshape(-1, 3), np.array(colours, dtype=np.uint8).reshape(-1, 3)


CONFIGS = {
    "normal_tight": FusionConfig(
        confidence_threshold=0.6, pixel_threshold=0.05, relative_depth_threshold=0.008, min_consistent_views=2
    ),
    "normal_casmvsnet_defaults_but_3_sources": FusionConfig(min_consistent_views=2),
    "dynamic": FusionConfig(
        method="dynamic", confidence_threshold=0.6, dynamic_pixel_step=0.02, dynamic_depth_step=0.002
    ),
    "dynamic_two_sources": FusionConfig(
        method="dynamic", confidence_threshold=0.6, num_src=2, dynamic_pixel_step=0.02, dynamic_depth_step=0.003
    ),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_matches_per_pixel_reference(tmp_path, name):
    config = CONFIGS[name]
    pair = _noisy_scene(tmp_path)
    results: dict[int, ViewFusion] = {}
    cloud = fuse_scene(
        tmp_path, SCENE, pair, _images, config, dtype=torch.float64, on_view=lambda r: results.update({r.view: r})
    )
    masks, xyz, rgb = _reference_fusion(tmp_path, pair, config)
    kept = sum(m.sum() for m in masks.values())
    total = sum(h * w for h, w in SIZES)
    assert 0.05 * total < kept < 0.95 * total, "the scene should keep some pixels and reject others"
    for view, mask in masks.items():
        np.testing.assert_array_equal(results[view].mask, mask)
    np.testing.assert_allclose(cloud.xyz, xyz, rtol=0, atol=1e-4)  # float32 storage of ~600 mm coordinates
    np.testing.assert_array_equal(cloud.rgb, rgb)


def test_float32_agrees_with_float64(tmp_path):
    pair = _noisy_scene(tmp_path)
    config = CONFIGS["dynamic"]
    masks = {}
    for dtype in (torch.float32, torch.float64):
        results: list[ViewFusion] = []
        fuse_scene(tmp_path, SCENE, pair, _images, config, dtype=dtype, on_view=results.append)
        masks[dtype] = [r.mask for r in results]
    same = np.mean([np.mean(a == b) for a, b in zip(masks[torch.float32], masks[torch.float64], strict=True)])
    assert same > 0.995


def _exact_scene(root: Path) -> tuple[list[PairEntry], list[np.ndarray]]:
    depths = [_plane_depth(cam, h, w).astype(np.float32) for cam, (h, w) in zip(_cameras(), SIZES, strict=True)]
    return _write_scene(root, depths, [np.ones_like(d) for d in depths]), depths


def _plane_distance(xyz: np.ndarray) -> np.ndarray:
    normal, offset = PLANE
    return np.abs(xyz.astype(np.float64) @ normal + offset)


# Exact plane depth maps are still sampled bilinearly, and 1/depth (not depth) is affine across a plane's
# image: at this tiny size that costs about 0.005 mm; and a sample at the image border blends with the zero
# outside (as OpenCV's remap in the official code), which the 1% default threshold lets through. A tight
# relative threshold keeps exactly the clean samples.
EXACT = FusionConfig(min_consistent_views=2, relative_depth_threshold=1e-4)


def test_exact_plane_fuses_onto_the_plane_and_rejects_a_corrupted_region(tmp_path):
    pair, depths = _exact_scene(tmp_path)
    cloud = fuse_scene(tmp_path, SCENE, pair, _images, EXACT)
    assert len(cloud) > 0.6 * sum(d.size for d in depths)
    assert np.median(_plane_distance(cloud.xyz)) < 0.01 and _plane_distance(cloud.xyz).max() < 0.05  # mm

    corrupted = depths[0].copy()
    corrupted[5:15, 8:20] *= 1.03
    write_pfm(prediction_paths(tmp_path, SCENE, 0).depth, corrupted)
    results: dict[int, ViewFusion] = {}
    cloud = fuse_scene(tmp_path, SCENE, pair, _images, EXACT, on_view=lambda r: results.update({r.view: r}))
    assert not results[0].mask[5:15, 8:20].any()
    assert results[0].mask.sum() > 0.6 * corrupted.size - 120
    assert _plane_distance(cloud.xyz).max() < 0.05  # the corrupted source never enters another view's average


def test_default_threshold_bounds_the_error(tmp_path):
    pair, _ = _exact_scene(tmp_path)
    for config in (FusionConfig(min_consistent_views=2), FusionConfig(method="dynamic")):
        distance = _plane_distance(fuse_scene(tmp_path, SCENE, pair, _images, config).xyz)
        assert len(distance) > 0 and np.quantile(distance, 0.95) < 0.02
        assert distance.max() < 0.01 * 620  # each average member is within 1% (1/130 dynamic) of the depth


def test_ply_output_and_colour_resizing(tmp_path):
    pair, _ = _exact_scene(tmp_path)

    def big_flat_images(view: int) -> np.ndarray:  # twice the depth size, one colour per view
        h, w = SIZES[view]
        return np.full((2 * h, 2 * w, 3), [view * 60, 100, 200], dtype=np.uint8)

    results: list[ViewFusion] = []
    out = tmp_path / "fused" / f"{SCENE}.ply"
    cloud = fuse_scene_to_ply(
        tmp_path, SCENE, pair, big_flat_images, out, FusionConfig(min_consistent_views=2), on_view=results.append
    )
    back = read_ply(out)
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.rgb, cloud.rgb)
    expected = np.concatenate([np.tile([r.view * 60, 100, 200], (int(r.mask.sum()), 1)) for r in results])
    np.testing.assert_array_equal(cloud.rgb, expected)


def test_views_without_sources_are_skipped(tmp_path):
    pair, _ = _exact_scene(tmp_path)
    pair[1] = PairEntry(1, (), ())
    seen: list[int] = []
    fuse_scene(
        tmp_path, SCENE, pair, _images, FusionConfig(min_consistent_views=2), on_view=lambda r: seen.append(r.view)
    )
    assert seen == [0, 2, 3]


def test_missing_source_depth_is_named(tmp_path):
    pair, _ = _exact_scene(tmp_path)
    missing = prediction_paths(tmp_path, SCENE, 2).depth
    missing.unlink()
    with pytest.raises(DataError, match=r"00000002\.pfm.*missing.*view 2") as info:
        fuse_scene(tmp_path, SCENE, pair, _images)
    assert info.value.path == missing


def test_confidence_size_mismatch_is_named(tmp_path):
    pair, _ = _exact_scene(tmp_path)
    conf = prediction_paths(tmp_path, SCENE, 1).confidence
    write_pfm(conf, np.ones((12, 16), dtype=np.float32))
    with pytest.raises(DataError, match=r"is 12x16 \(HxW\) but its depth map .* is 24x32") as info:
        fuse_scene(tmp_path, SCENE, pair, _images)
    assert info.value.path == conf


def test_config_validation():
    with pytest.raises(ValueError, match="method"):
        FusionConfig(method="gipuma")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="positive"):
        FusionConfig(pixel_threshold=0)
