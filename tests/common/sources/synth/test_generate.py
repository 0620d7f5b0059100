"""Tests of the synthetic dataset generator (common.sources.synth) and its textures (common.sources.synth.textures).

Outputs are generated into tmp folders and read back with common.data.io; geometry is checked against
independent computations (implicit surface equations of the objects recorded in synth.json, ray marching,
common.geometry's torch back-projection), not against the generator's own ray caster.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.data.datasets import MVSDataset
from common.data.io import Camera, read_cam, read_image, read_mask, read_pair, read_pfm, read_ply
from common.errors import DataError
from common.geometry import backproject, project
from common.sources.synth.config import (
    BACKDROP_TOP,
    BACKDROP_Y,
    GROUND_HALF,
    LOOK_AT,
    PROFILES,
    SynthConfig,
    config_for,
)
from common.sources.synth.generate import VERSION, generate
from common.sources.synth.gt import GROUND_MARGIN, VoxelThinner
from common.sources.synth.render import render_view
from common.sources.synth.rig import make_rig
from common.sources.synth.scene import make_scene
from common.sources.synth.textures import FAMILIES, fractal_noise, make_texture, worley
from tests.base import REPO

TEST = PROFILES["test"]
FINE = SynthConfig(scenes=3, views=3, lights=1, width=320, height=256, seed=1)
TINY = SynthConfig(scenes=3, views=3, lights=1, width=64, height=32, seed=7)


@pytest.fixture(scope="module")
def generic(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "generic"
    generate(out, TEST, progress=False)
    return out


@pytest.fixture(scope="module")
def dtu(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "dtu"
    generate(out, dataclasses.replace(TEST, layout="dtu"), progress=False)
    return out


@pytest.fixture(scope="module")
def fine(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "fine"
    generate(out, FINE, progress=False)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _objects(root: Path, scene: int) -> list[dict]:
    return json.loads((root / "synth.json").read_text())["scenes"][scene]["objects"]


# ------------------------------------------------------------------ independent geometry (for the checks)


def _box_local(o: dict, p: np.ndarray) -> np.ndarray:
    c, s = math.cos(o["yaw"]), math.sin(o["yaw"])
    rel = p - np.array(o["centre"])
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)


def surface_residual(objects: list[dict], p: np.ndarray) -> np.ndarray:
    """(N,) distance-like residual of points (N, 3) to the nearest surface of the scene (0 on a surface)."""
    gx, gy = GROUND_HALF
    x, y, z = p.T
    eps = 1e-3
    out = [np.where((np.abs(x) <= gx + eps) & (y >= -gy - eps) & (y <= BACKDROP_Y + eps), np.abs(z), np.inf)]
    out.append(np.where((np.abs(x) <= gx + eps) & (z >= -eps) & (z <= BACKDROP_TOP + eps),
                        np.abs(y - BACKDROP_Y), np.inf))  # fmt: skip
    for o in objects:
        if o["kind"] == "sphere":
            out.append(np.abs(np.linalg.norm(p - np.array(o["centre"]), axis=1) - o["radius"]))
        elif o["kind"] == "box":
            out.append(np.abs((np.abs(_box_local(o, p)) - np.array(o["half"])).max(axis=1)))
        else:
            bx, by, bz = o["base"]
            radial = np.hypot(x - bx, y - by)
            on_side = (z >= bz - eps) & (z <= bz + o["height"] + eps)
            out.append(np.where(on_side, np.abs(radial - o["radius"]), np.inf))
            out.append(np.where(radial <= o["radius"] + eps, np.abs(z - bz - o["height"]), np.inf))
    return np.min(out, axis=0)


def inside_any(objects: list[dict], p: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """(N,) True where a point is inside a solid or behind the ground/backdrop within their extents."""
    gx, gy = GROUND_HALF
    x, y, z = p.T
    inside = (np.abs(x) < gx) & (y > -gy) & (y < BACKDROP_Y) & (z < -eps)
    inside |= (np.abs(x) < gx) & (z > 0) & (z < BACKDROP_TOP) & (y > BACKDROP_Y + eps)
    for o in objects:
        if o["kind"] == "sphere":
            inside |= np.linalg.norm(p - np.array(o["centre"]), axis=1) < o["radius"] - eps
        elif o["kind"] == "box":
            inside |= (np.abs(_box_local(o, p)) < np.array(o["half"]) - eps).all(axis=1)
        else:
            bx, by, bz = o["base"]
            inside |= (np.hypot(x - bx, y - by) < o["radius"] - eps) & (z > bz + eps) & (z < bz + o["height"] - eps)
    return inside


def world_points(depth: np.ndarray, cam) -> np.ndarray:
    """Back-project every pixel with common.geometry (torch, float64): (H*W, 3)."""
    d = torch.from_numpy(depth.astype(np.float64))[None]
    pts = backproject(d, torch.from_numpy(cam.intrinsic)[None], torch.from_numpy(cam.extrinsic)[None])
    return pts[0].reshape(3, -1).T.numpy()


# ----------------------------------------------------------------------------------------- the layouts


SCENE_NAMES = [f"scene{i:03d}" for i in range(TEST.scenes)]


def test_generic_layout_writes_exactly_the_expected_files(generic: Path) -> None:
    expected = {"synth.json"} | {f"lists/{s}.txt" for s in ("train", "val", "test")}
    for s in SCENE_NAMES:
        expected |= {f"{s}/pair.txt", f"{s}/gt/points.ply", f"{s}/gt/obs_mask.npz"}
        for i in range(TEST.views):
            expected |= {f"{s}/cams/{i:08d}_cam.txt", f"{s}/depths/{i:08d}.pfm", f"{s}/masks/{i:08d}.png"}
            expected |= {f"{s}/images/{i:08d}_{k}.png" for k in range(TEST.lights)}
    assert set(_files(generic)) == expected


def test_generic_lists_hold_every_scene_once(generic: Path) -> None:
    lists = {k: (generic / "lists" / f"{k}.txt").read_text().split() for k in ("train", "val", "test")}
    assert all(lists.values()) and sorted(sum(lists.values(), [])) == SCENE_NAMES


def test_synth_record_holds_the_config_version_and_distinct_styles(generic: Path) -> None:
    record = json.loads((generic / "synth.json").read_text())
    assert record["config"] == {k: v for k, v in dataclasses.asdict(TEST).items() if k != "domain"}  # mixed: unnamed
    assert record["version"] == VERSION
    assert len({s["style"]["family"] for s in record["scenes"]}) == TEST.scenes  # styles differ on purpose


def test_generic_pairs_and_cameras_are_the_rig_with_the_recorded_depth_range(generic: Path) -> None:
    v, w, h = TEST.views, TEST.width, TEST.height
    rig, rng_depth = make_rig(TEST), json.loads((generic / "synth.json").read_text())["rig"]
    for s in SCENE_NAMES:
        pairs = read_pair(generic / s / "pair.txt", num_views=v)
        assert [p.ref for p in pairs] == list(range(v))
        for view in range(v):
            cam = read_cam(generic / s / "cams" / f"{view:08d}_cam.txt")
            np.testing.assert_array_equal(cam.extrinsic, rig.extrinsics[view])
            np.testing.assert_array_equal(cam.intrinsic, [[1.8 * w, 0, w / 2], [0, 1.8 * w, h / 2], [0, 0, 1]])
            assert (cam.depth_min, cam.depth_interval, cam.depth_num) == (
                rng_depth["depth_min"], rng_depth["depth_interval"], 192
            )  # fmt: skip
            assert cam.depth_max == pytest.approx(cam.depth_end(192, 1.06), abs=1e-6)


def test_generic_depths_fill_the_masks_within_the_depth_range(generic: Path) -> None:
    for s in SCENE_NAMES:
        for view in range(TEST.views):
            cam = read_cam(generic / s / "cams" / f"{view:08d}_cam.txt")
            depth = read_pfm(generic / s / "depths" / f"{view:08d}.pfm", expected_shape=(TEST.height, TEST.width))
            valid = depth > 0
            assert valid.mean() > 0.5
            np.testing.assert_array_equal(read_mask(generic / s / "masks" / f"{view:08d}.png"), valid)
            assert depth[valid].min() >= cam.depth_min and depth.max() <= cam.depth_max


def test_generic_images_are_rgb_at_the_size_and_lights_differ(generic: Path) -> None:
    for s in SCENE_NAMES:
        for view in range(TEST.views):
            images = [read_image(generic / s / "images" / f"{view:08d}_{k}.png") for k in range(TEST.lights)]
            assert all(im.shape == (TEST.height, TEST.width, 3) for im in images)
            assert np.abs(images[0] - images[1]).mean() > 0.01  # the lights differ


def test_recorded_depth_range_brackets_the_visible_depths(generic: Path) -> None:
    rng_depth = json.loads((generic / "synth.json").read_text())["rig"]
    lo, hi = rng_depth["visible_depth_mm"]
    assert rng_depth["depth_min"] == math.floor(rng_depth["depth_min"]) and rng_depth["depth_min"] < lo
    assert hi < rng_depth["depth_max"] < hi + 0.1 * (hi - lo) + 2.5


def test_pairs_rank_neighbours_first(generic: Path) -> None:
    cams = [read_cam(generic / "scene000" / "cams" / f"{i:08d}_cam.txt") for i in range(TEST.views)]
    dirs = np.array([c.center - np.array(LOOK_AT) for c in cams])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1, 1)))
    for entry in read_pair(generic / "scene000" / "pair.txt"):
        assert len(entry.sources) == TEST.views - 1 and entry.ref not in entry.sources
        assert list(entry.scores) == sorted(entry.scores, reverse=True) and entry.scores[0] > 0
        nearest = [j for j in np.argsort(angle[entry.ref]) if j != entry.ref][:2]
        assert entry.sources[0] in nearest


def test_depth_is_the_first_surface_hit(generic: Path) -> None:
    """Every sampled pixel's depth lies on a recorded surface and nothing lies between it and the camera."""
    rng = np.random.default_rng(0)
    for scene in range(2):
        objects = _objects(generic, scene)
        for view in (0, TEST.views - 1):
            cam = read_cam(generic / f"scene{scene:03d}" / "cams" / f"{view:08d}_cam.txt")
            depth = read_pfm(generic / f"scene{scene:03d}" / "depths" / f"{view:08d}.pfm")
            d = depth.ravel()
            valid = d > 0
            assert surface_residual(objects, world_points(depth, cam)[valid]).max() < 2e-3  # mm
            rays = world_points(np.ones_like(depth), cam) - cam.center  # camera z = 1
            for k in rng.choice(len(d), 60, replace=False):  # plain per-pixel loop: march the ray
                reach = d[k] * (1 - 1e-4) if valid[k] else 3000.0  # invalid: nothing up to 3 m
                steps = cam.center + np.linspace(0, reach, 800)[1:, None] * rays[k]
                assert not inside_any(objects, steps).any(), f"pixel {k} of view {view} is occluded"


def test_reprojection_agrees_between_views(fine: Path, capsys) -> None:
    """View i's GT depth, back-projected and projected into view j, agrees with view j's GT depth.

    Lookup: bilinear in inverse depth (exact on planes) on j's map. Co-visible: the projection lands
    inside j with all 4 neighbouring depths valid and within 1% of the point's depth (not occluded, not
    across a depth edge). Then >= 99% of co-visible pixels must agree within 0.1%.
    """
    covisible = agree = 0
    w, h = FINE.width, FINE.height
    for scene in range(FINE.scenes):
        root = fine / f"scene{scene:03d}"
        cams = [read_cam(root / "cams" / f"{i:08d}_cam.txt") for i in range(FINE.views)]
        depths = [read_pfm(root / "depths" / f"{i:08d}.pfm") for i in range(FINE.views)]
        for i in range(FINE.views):
            pts = world_points(depths[i], cams[i])[depths[i].ravel() > 0]
            for j in range(FINE.views):
                if i == j:
                    continue
                k_j = torch.from_numpy(cams[j].intrinsic)[None]
                uv, z = project(torch.from_numpy(pts.T)[None], k_j, torch.from_numpy(cams[j].extrinsic)[None])
                u, v, z = uv[0, 0].numpy(), uv[0, 1].numpy(), z[0].numpy()
                inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
                u, v, z = u[inside], v[inside], z[inside]
                u0, v0 = np.minimum(np.floor(u).astype(int), w - 2), np.minimum(np.floor(v).astype(int), h - 2)
                fu, fv = u - u0, v - v0
                q = np.stack(
                    [depths[j][v0, u0], depths[j][v0, u0 + 1], depths[j][v0 + 1, u0], depths[j][v0 + 1, u0 + 1]]
                )
                seen = (np.abs(q - z) <= 0.01 * z).all(axis=0)
                inv = 1.0 / np.where(q > 0, q, 1.0)
                dj = 1.0 / (
                    inv[0] * (1 - fu) * (1 - fv) + inv[1] * fu * (1 - fv) + inv[2] * (1 - fu) * fv + inv[3] * fu * fv
                )
                covisible += int(seen.sum())
                agree += int((seen & (np.abs(dj - z) <= 1e-3 * z)).sum())
    with capsys.disabled():
        print(f"\nsynth reprojection agreement at {w}x{h}: {agree / covisible:.4%} of {covisible} co-visible pixels")
    assert covisible > 0.5 * FINE.scenes * FINE.views * (FINE.views - 1) * w * h / 4
    assert agree >= 0.99 * covisible


def test_ground_truth_cloud_lies_on_the_surfaces_one_point_per_cube(generic: Path) -> None:
    for scene in range(TEST.scenes):
        cloud = read_ply(generic / f"scene{scene:03d}" / "gt" / "points.ply")
        assert len(cloud) > 1000 and cloud.rgb is not None and len(np.unique(cloud.rgb, axis=0)) > 100
        assert surface_residual(_objects(generic, scene), cloud.xyz.astype(np.float64)).max() < 1e-3
        grid = VoxelThinner(TEST.gt_spacing)
        cube = np.floor((cloud.xyz - grid.origin) / grid.spacing).astype(np.int64)
        assert len(np.unique(cube, axis=0)) >= 0.995 * len(cube)  # one point per cube (float32 rounding aside)


def read_obs_mask(gt: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """origin, voxel_size, mask, plane of ``gt/obs_mask.npz``, which holds exactly these."""
    with np.load(gt / "obs_mask.npz") as data:
        assert sorted(data.files) == ["mask", "origin", "plane", "voxel_size"]
        return data["origin"], data["voxel_size"], data["mask"], data["plane"]


def test_observation_mask_covers_the_ground_truth_cloud(generic: Path) -> None:
    for scene in range(TEST.scenes):
        gt = generic / f"scene{scene:03d}" / "gt"
        cloud = read_ply(gt / "points.ply")
        origin, voxel, mask, _ = read_obs_mask(gt)
        assert origin.shape == (3,) and voxel.shape == () and mask.dtype == bool and mask.ndim == 3
        assert voxel == TEST.voxel_size and 0.01 < mask.mean() < 0.5
        idx = np.floor((cloud.xyz - origin) / voxel).astype(int)
        assert ((idx >= 0) & (idx < mask.shape)).all()
        assert mask[tuple(idx.T)].mean() > 0.95


def test_observation_plane_separates_the_ground_from_the_objects(generic: Path) -> None:
    for scene in range(TEST.scenes):
        gt = generic / f"scene{scene:03d}" / "gt"
        cloud = read_ply(gt / "points.ply")
        plane = read_obs_mask(gt)[3]
        above = cloud.xyz @ plane[:3] + plane[3] > 0
        assert 0.2 < above.mean() < 0.95  # objects and backdrop above, the ground below
        assert cloud.xyz[~above, 2].max() <= GROUND_MARGIN and (above | (cloud.xyz[:, 2] > 1e-3)).any()
        assert not above[np.abs(cloud.xyz[:, 2]) < 1e-3].any()


def test_dtu_layout_holds_the_same_data(generic: Path, dtu: Path) -> None:
    w, h, v = TEST.width, TEST.height, TEST.views
    assert (dtu / "Cameras" / "pair.txt").read_bytes() == (generic / "scene000" / "pair.txt").read_bytes()
    for s in range(TEST.scenes):
        assert (dtu / "lists" / "train.txt").read_text().split().count(f"scan{s + 1}") == (
            (generic / "lists" / "train.txt").read_text().split().count(f"scene{s:03d}")
        )  # fmt: skip
        scene = generic / f"scene{s:03d}"
        for name in ("points.ply", "obs_mask.npz"):
            assert (dtu / f"scan{s + 1}_gt" / name).read_bytes() == (scene / "gt" / name).read_bytes()
    objects = _objects(generic, 0)
    for view in range(v):
        cam_g = read_cam(generic / "scene000" / "cams" / f"{view:08d}_cam.txt")
        cam_d = read_cam(dtu / "Cameras" / "train" / f"{view:08d}_cam.txt")
        k4 = cam_d.intrinsic.copy()
        k4[:2] *= 4  # what CasMVSNet's DTU reader does
        np.testing.assert_array_equal(k4, cam_g.intrinsic)
        np.testing.assert_array_equal(cam_d.extrinsic, cam_g.extrinsic)
        assert (cam_d.depth_min, cam_d.depth_interval, cam_d.depth_num) == (cam_g.depth_min, cam_g.depth_interval, None)
        for s in range(TEST.scenes):
            scene, scan = generic / f"scene{s:03d}", f"scan{s + 1}"
            for light in range(TEST.lights):
                rect = dtu / "Rectified" / f"{scan}_train" / f"rect_{view + 1:03d}_{light}_r5000.png"
                assert rect.read_bytes() == (scene / "images" / f"{view:08d}_{light}.png").read_bytes()
            depth = read_pfm(scene / "depths" / f"{view:08d}.pfm")
            raw = read_pfm(dtu / "Depths_raw" / scan / f"depth_map_{view:04d}.pfm", (2 * (h + 88), 2 * (w + 160)))
            halved = cv2.resize(raw, (w + 160, h + 88), interpolation=cv2.INTER_NEAREST)
            assert np.array_equal(halved[44 : 44 + h, 80 : 80 + w], depth)  # CasMVSNet's crop, bit for bit
            raw_mask = read_mask(dtu / "Depths_raw" / scan / f"depth_visual_{view:04d}.png")
            np.testing.assert_array_equal(raw_mask, raw > 0)
            quarter = read_pfm(dtu / "Depths" / f"{scan}_train" / f"depth_map_{view:04d}.pfm", (h // 4, w // 4))
            np.testing.assert_array_equal(quarter, depth[::4, ::4])
            assert read_mask(dtu / "Depths" / f"{scan}_train" / f"depth_visual_{view:04d}.png").shape == (
                h // 4,
                w // 4,
            )
        # every raw pixel (not only the crop's) is exact for K_raw = 2 * (K shifted by +80, +44)
        k_raw = cam_g.intrinsic.copy()
        k_raw[0, 2] += 80
        k_raw[1, 2] += 44
        k_raw[:2] *= 2
        raw = read_pfm(dtu / "Depths_raw" / "scan1" / f"depth_map_{view:04d}.pfm")
        pts = world_points(raw, Camera(cam_g.extrinsic, k_raw, 0.0, 1.0))[raw.ravel() > 0]
        assert surface_residual(objects, pts).max() < 2e-3


# --------------------------------------------------------------------------- determinism, reruns, CLI


def test_deterministic_and_rerun_is_a_noop(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    generate(a, TINY, progress=False)
    generate(b, TINY, progress=False)
    files = _files(a)
    assert files == _files(b)
    stamps = {p: p.stat().st_mtime_ns for p in a.rglob("*")}
    generate(a, TINY, progress=False)  # same config: nothing is touched
    assert {p: p.stat().st_mtime_ns for p in a.rglob("*")} == stamps
    with pytest.raises(DataError, match="seed: 7 there, 8 requested"):
        generate(a, dataclasses.replace(TINY, seed=8), progress=False)
    assert _files(a) == files
    c = tmp_path / "c"
    generate(c, dataclasses.replace(TINY, seed=8), progress=False)
    assert _files(c)["scene000/images/00000000_0.png"] != files["scene000/images/00000000_0.png"]
    (a / "synth.json").unlink()  # an interrupted run: generated again
    generate(a, TINY, progress=False)
    assert _files(a) == files


def test_config_validation() -> None:
    for bad, message in (
        ({"width": 100}, "image size must be multiples of 32"),
        ({"height": 16}, "image size must be multiples of 32"),
        ({"scenes": 2}, "scenes must be >= 3"),
        ({"views": 50}, re.escape("views must be in 2..49")),
        ({"lights": 0}, re.escape("lights must be in 1..16")),
        ({"layout": "x"}, "layout must be 'generic', 'dtu' or 'blendedmvs'"),
    ):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(TEST, **bad)
    with pytest.raises(ValueError, match="unknown profile"):
        config_for("huge")
    assert config_for("demo", views=9, width=None) == dataclasses.replace(PROFILES["demo"], views=9)


def test_cli(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    args = [sys.executable, "-m", "common.sources.synth", "--out", str(out), "--profile", "test", "--scenes", "3"]
    args += ["--views", "2", "--lights", "1", "--size", "64x32", "--seed", "5", "--layout", "dtu", "--quiet"]
    run = subprocess.run(args, capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stderr
    config = json.loads((out / "synth.json").read_text())["config"]
    assert config == {"scenes": 3, "views": 2, "lights": 1, "width": 64, "height": 32, "seed": 5, "layout": "dtu"}
    assert read_image(out / "Rectified" / "scan3_train" / "rect_002_0_r5000.png").shape == (32, 64, 3)
    bad_args = [sys.executable, "-m", "common.sources.synth", "--out", str(tmp_path / "bad"), "--size", "60x32"]
    bad = subprocess.run(bad_args, capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and "multiples of 32" in bad.stderr


# ------------------------------------------------------------------------------------------- textures


def test_textures_are_rich_and_deterministic() -> None:
    palette = np.array([[0.8, 0.3, 0.2], [0.2, 0.5, 0.7], [0.9, 0.85, 0.6]])
    seen = []
    for family in FAMILIES:
        tex = make_texture(family, 128, 2.0, palette, np.random.default_rng(3))
        np.testing.assert_array_equal(tex, make_texture(family, 128, 2.0, palette, np.random.default_rng(3)))
        assert tex.shape == (128, 128, 3) and tex.dtype == np.float32 and 0.02 <= tex.min() <= tex.max() <= 0.98
        high = tex - cv2.GaussianBlur(tex, (0, 0), 2.0)
        assert high.std() > 0.02, family  # fine detail everywhere
        seen.append(tex)
    assert all(np.abs(a - b).mean() > 0.05 for i, a in enumerate(seen) for b in seen[i + 1 :])
    with pytest.raises(ValueError, match="unknown texture family 'plaid'"):
        make_texture("plaid", 64, 1.0, palette, np.random.default_rng(0))
    noise = fractal_noise(64, np.random.default_rng(0), beta=2.0, channels=2)
    assert noise.shape == (2, 64, 64) and np.allclose(noise.mean(axis=(1, 2)), 0, atol=1e-5)
    d1, d2, site = worley(64, 8.0, np.random.default_rng(0))
    assert (d1 <= d2).all() and site.max() < 64


def test_every_family_gives_sift_matches() -> None:
    """Neighbouring demo-size views of a scene of each texture family share RANSAC-verified SIFT matches."""
    config = PROFILES["demo"]
    rig = make_rig(config)
    sift = cv2.SIFT_create()
    families = set()
    for index in range(len(FAMILIES)):
        scene = make_scene(config, index)
        families.add(scene.style.family)
        grey = [
            cv2.cvtColor(render_view(scene, rig, v, np.random.default_rng(v)).images[0], cv2.COLOR_RGB2GRAY)
            for v in (0, 1)
        ]
        (k0, d0), (k1, d1) = (sift.detectAndCompute(g, None) for g in grey)
        good = [a for a, b in cv2.BFMatcher().knnMatch(d0, d1, k=2) if a.distance < 0.8 * b.distance]
        p0 = np.float32([k0[m.queryIdx].pt for m in good])
        p1 = np.float32([k1[m.trainIdx].pt for m in good])
        _, inliers = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.0, 0.999)
        assert inliers is not None and inliers.sum() >= 30, scene.style.family
    assert families == set(FAMILIES)


def test_blendedmvs_layout_holds_the_same_data_and_reads_as_blendedmvs(tmp_path: Path) -> None:
    """The one-light generic data in the BlendedMVS low-res layout: same cams, pairs and depth bit for bit,
    the images as JPEG; training_list.txt holds the train scenes, validation_list.txt val and test; the
    dataset reader takes it as BlendedMVS."""
    config = dataclasses.replace(TEST, layout="blendedmvs", lights=1)
    generic, root = tmp_path / "generic", tmp_path / "bmvs"
    generate(generic, dataclasses.replace(config, layout="generic"), progress=False)
    generate(root, config, progress=False)
    lists = {name: (generic / "lists" / f"{name}.txt").read_text().split() for name in ("train", "val", "test")}
    pid = {f"scene{s:03d}": f"{0x5A0000000000000000000000 + s:024x}" for s in range(TEST.scenes)}
    assert (root / "training_list.txt").read_text().split() == [pid[s] for s in lists["train"]]
    assert (root / "validation_list.txt").read_text().split() == [pid[s] for s in lists["val"] + lists["test"]]
    for scene, name in pid.items():
        folder = root / name
        assert (folder / "cams" / "pair.txt").read_bytes() == (generic / scene / "pair.txt").read_bytes()
        for view in range(TEST.views):
            cam = f"{view:08d}_cam.txt"
            assert (folder / "cams" / cam).read_bytes() == (generic / scene / "cams" / cam).read_bytes()
            depth = read_pfm(folder / "rendered_depth_maps" / f"{view:08d}.pfm")
            np.testing.assert_array_equal(depth, read_pfm(generic / scene / "depths" / f"{view:08d}.pfm"))
            png = cv2.imread(str(generic / scene / "images" / f"{view:08d}_0.png"))
            jpeg = (folder / "blended_images" / f"{view:08d}.jpg").read_bytes()
            assert jpeg == cv2.imencode(".jpg", png)[1].tobytes()  # the same pixels, JPEG-coded (OpenCV's quality 95)
    dataset = MVSDataset(root, layout="auto", list_name="train", num_views=3)
    assert dataset.layout == "blendedmvs" and len(dataset) == len(lists["train"]) * TEST.views
    assert dataset[0]["depth"]["stage3"].shape == (TEST.height, TEST.width)
    with pytest.raises(ValueError, match="the blendedmvs layout has one image per view: lights must be 1, got 2"):
        dataclasses.replace(TEST, layout="blendedmvs", lights=2)
