"""stylegen.sparse on a synthetic scene: a plane (world z = 0) printed with Gaussian blobs at known places,
seen by 4 known pinhole cameras at 256x192. Each image is rendered exactly by ``cv2.warpPerspective`` of the
texture through the plane -> image homography K [r1 r2 t], and OpenCV, like our K, puts pixel centres at
integer coordinates. SIFT finds the blob centres, so a triangulated point must sit on a blob centre: that pins
the 0.5 px COLMAP convention shift (measured: mean offset 0.004 texture px when right, 0.52 px when both the
K shift and the keypoint shift are left out, a slip that the reprojection check alone cannot see).
"""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.data.io import Camera, PairEntry, write_cam, write_image
from common.errors import DataError
from stylegen.sparse import (
    SparseOptions,
    SparseScene,
    _check_intrinsic,
    _fingerprint,
    _scene_from_tracks,
    load_or_build,
    triangulate_scene,
)
from tests.base import REPO

W, H = 256, 192
K = np.array([[220.0, 0.0, 130.2], [0.0, 221.0, 93.7], [0.0, 0.0, 1.0]])
TEX = 320  # texture pixels across the plane's square [-HALF, HALF]^2
HALF = 2.0
TEX_PX = 2 * HALF / (TEX - 1)  # world units per texture pixel; texture pixel (j, i) is (-HALF + j*TEX_PX, ...)
CENTRES = [(0.0, 0.0, -3.0), (0.5, 0.1, -2.9), (-0.4, 0.4, -3.0), (0.2, -0.5, -3.1)]


def blob_texture(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(TEX, TEX, 3) float32 grey texture of bright and dark Gaussian blobs on a jittered 9 px grid, and the
    blob centres (N, 2) in world plane coordinates (X, Y)."""
    rng = np.random.default_rng(seed)
    grid = np.arange(6, TEX - 6, 9.0)
    gy, gx = np.meshgrid(grid, grid, indexing="ij")
    centres = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-2, 2, (gx.size, 2))
    sigmas = rng.uniform(1.2, 2.5, len(centres))
    amplitudes = rng.choice([-1.0, 1.0], len(centres)) * rng.uniform(0.2, 0.5, len(centres))
    tex = np.full((TEX, TEX), 0.5, np.float32)
    yy, xx = np.mgrid[0:TEX, 0:TEX].astype(np.float32)
    for (x, y), s, a in zip(centres, sigmas, amplitudes, strict=True):
        win = np.s_[int(y - 4 * s) : int(y + 4 * s) + 2, int(x - 4 * s) : int(x + 4 * s) + 2]
        tex[win] += a * np.exp(-((xx[win] - x) ** 2 + (yy[win] - y) ** 2) / (2 * s * s))
    return np.repeat(np.clip(tex, 0, 1)[..., None], 3, axis=2), centres * TEX_PX - HALF


def look_at_origin(centre: tuple[float, float, float]) -> np.ndarray:
    """World -> camera extrinsic (4, 4) of a camera at ``centre`` looking at the world origin."""
    c = np.asarray(centre)
    z = -c / np.linalg.norm(c)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    r = np.stack([x, np.cross(z, x), z])
    e = np.eye(4)
    e[:3, :3], e[:3, 3] = r, -r @ c
    return e


def plane_homography(extrinsic: np.ndarray) -> np.ndarray:
    """World plane (X, Y, 1) on z = 0 -> image pixels."""
    return K @ np.stack([extrinsic[:3, 0], extrinsic[:3, 1], extrinsic[:3, 3]], axis=1)


def render_scene(folder: Path, texture: np.ndarray) -> tuple[dict[int, Path], dict[int, Camera]]:
    folder.mkdir(parents=True, exist_ok=True)
    tex_to_plane = np.array([[TEX_PX, 0, -HALF], [0, TEX_PX, -HALF], [0, 0, 1]])
    images, cameras = {}, {}
    for v, centre in enumerate(CENTRES):
        e = look_at_origin(centre)
        img = cv2.warpPerspective(texture, plane_homography(e) @ tex_to_plane, (W, H), flags=cv2.INTER_LINEAR)
        images[v] = folder / f"view_{v}.png"
        write_image(images[v], img)
        cameras[v] = Camera(e, K.copy(), 2.0, 0.01)
    return images, cameras


def same_scene(a: SparseScene, b: SparseScene) -> bool:
    names = ("xyz", "error", "obs_point", "obs_view", "obs_uv")
    return a.image_size == b.image_size and all(np.array_equal(getattr(a, n), getattr(b, n)) for n in names)


def file_identity(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_ino, st.st_mtime_ns


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    """The blob plane, triangulated once through the cache."""
    root = tmp_path_factory.mktemp("plane")
    texture, blobs = blob_texture(seed=1)
    images, cameras = render_scene(root / "images", texture)
    cache = root / "cache" / "plane.npz"
    scene = load_or_build(cache, images, cameras, root / "work", scene="plane")
    return {"root": root, "images": images, "cameras": cameras, "blobs": blobs, "cache": cache, "scene": scene}


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    """The same cameras looking at a uniform grey plane: nothing for SIFT."""
    root = tmp_path_factory.mktemp("flat")
    images, cameras = render_scene(root / "images", np.full((TEX, TEX, 3), 0.5, np.float32))
    return {"root": root, "images": images, "cameras": cameras}


# ------------------------------------------------------------------------------------------- geometry


def test_points_sit_on_the_blob_centres_of_the_plane(plane):
    scene = plane["scene"]
    assert scene.num_points > 800  # measured 1,520
    assert scene.image_size == (W, H)
    assert np.median(np.abs(scene.xyz[:, 2])) < 0.01  # world units; the cameras are 3 away (measured 0.002)
    dist = np.linalg.norm(scene.xyz[:, None, :2] - plane["blobs"][None], axis=2)
    nearest = dist.argmin(axis=1)
    offset = (scene.xyz[:, :2] - plane["blobs"][nearest]) / TEX_PX  # texture px (about 0.9 image px)
    near = np.linalg.norm(offset, axis=1) < 2
    assert near.sum() > 500  # the rest are saddles between blobs
    assert np.median(np.linalg.norm(offset[near], axis=1)) < 0.3
    assert np.all(np.abs(offset[near].mean(axis=0)) < 0.15)  # a 0.5 px convention slip shows as ~0.5


def test_observations_reproject_within_a_pixel_one_per_view(plane):
    scene, cameras = plane["scene"], plane["cameras"]
    assert scene.xyz.dtype == np.float64 and scene.obs_uv.dtype == np.float32
    assert scene.obs_point.dtype == np.int32 and scene.obs_view.dtype == np.int32
    residuals, seen = [], set()
    for point, view, uv in zip(scene.obs_point, scene.obs_view, scene.obs_uv, strict=True):
        assert (point, view) not in seen
        seen.add((point, view))
        e = cameras[int(view)].extrinsic
        pix = K @ (e[:3, :3] @ scene.xyz[point] + e[:3, 3])
        residuals.append(np.hypot(pix[0] / pix[2] - uv[0], pix[1] / pix[2] - uv[1]))
    residuals = np.array(residuals)
    assert np.median(residuals) < 0.2 and np.percentile(residuals, 99) < 1.0
    assert set(scene.obs_point.tolist()) == set(range(scene.num_points))  # every point observed
    keys = scene.obs_point.astype(np.int64) * 100 + scene.obs_view
    assert np.all(np.diff(keys) > 0)  # sorted by (point, view)
    assert scene.error.shape == (scene.num_points,) and 0 < scene.error.mean() < 0.5


def test_pairs_match_a_plain_loop(plane):
    scene = plane["scene"]
    by_point: dict[int, dict[int, np.ndarray]] = {}
    for point, view, uv in zip(scene.obs_point, scene.obs_view, scene.obs_uv, strict=True):
        by_point.setdefault(int(point), {})[int(view)] = uv
    for ref, src in [(0, 1), (3, 2)]:
        common = sorted(p for p, views in by_point.items() if ref in views and src in views)
        uv_ref, uv_src = scene.pairs(ref, src)
        assert len(common) > 300
        np.testing.assert_array_equal(uv_ref, [by_point[p][ref] for p in common])
        np.testing.assert_array_equal(uv_src, [by_point[p][src] for p in common])
    uv_ref, uv_src = scene.pairs(0, 99)
    assert uv_ref.shape == (0, 2) and uv_src.shape == (0, 2)


def test_rerun_reproduces_the_scene_exactly(plane, tmp_path):
    again = triangulate_scene(plane["images"], plane["cameras"], tmp_path, scene="plane")
    assert same_scene(again, plane["scene"])
    assert list(tmp_path.iterdir()) == []  # the per-scene temporary directory is gone


def test_pair_guided_matching_matches_only_the_listed_pairs(plane, tmp_path):
    pairs = [PairEntry(0, (1, 2), (1.0, 0.5)), PairEntry(1, (0,), (1.0,))]
    scene = triangulate_scene(
        plane["images"], plane["cameras"], tmp_path, pairs, SparseOptions(pair_guided=True), scene="plane"
    )
    assert scene.num_points > 500
    assert set(np.unique(scene.obs_view).tolist()) == {0, 1, 2}  # view 3 is in no listed pair


# ---------------------------------------------------------------------------------------------- cache


def test_cache_is_reused_while_inputs_match_and_rebuilt_when_they_change(plane):
    cache, images, cameras = plane["cache"], plane["images"], plane["cameras"]
    before = file_identity(cache)
    again = load_or_build(cache, images, cameras, plane["root"] / "work", scene="plane")
    assert file_identity(cache) == before and same_scene(again, plane["scene"])
    assert same_scene(SparseScene.load(cache), plane["scene"])

    images[0].write_bytes(images[0].read_bytes())  # same content, new mtime: still the same inputs
    load_or_build(cache, images, cameras, plane["root"] / "work", scene="plane")
    assert file_identity(cache) == before

    stricter = SparseOptions(min_angle_deg=10.0)  # views 10-20 degrees apart (at the origin): fewer points
    rebuilt = load_or_build(cache, images, cameras, plane["root"] / "work", options=stricter, scene="plane")
    assert file_identity(cache) != before
    assert 0 < rebuilt.num_points < plane["scene"].num_points
    after = file_identity(cache)
    load_or_build(cache, images, cameras, plane["root"] / "work", options=stricter, scene="plane")
    assert file_identity(cache) == after


def test_fingerprint_follows_image_content_and_cameras(tmp_path):
    images, cameras = render_scene(tmp_path, blob_texture(seed=2)[0])
    base = _fingerprint(images, cameras, None, SparseOptions())
    os.utime(images[1], ns=(1, 1))
    assert _fingerprint(images, cameras, None, SparseOptions()) == base
    k = K.copy()
    k[0, 2] += 1e-9
    moved = {**cameras, 2: Camera(cameras[2].extrinsic, k, 2.0, 0.01)}
    assert _fingerprint(images, moved, None, SparseOptions()) != base
    write_image(images[3], np.zeros((H, W, 3), np.float32))
    assert _fingerprint(images, cameras, None, SparseOptions()) != base
    # pairs count only when matching is pair-guided
    pairs = [PairEntry(0, (1,), (1.0,))]
    assert _fingerprint(images, cameras, pairs, SparseOptions()) == _fingerprint(images, cameras, None, SparseOptions())


def test_textureless_scene_warns_and_gives_an_empty_scene(flat):
    cache = flat["root"] / "flat.npz"
    with pytest.warns(UserWarning, match="scene flat: nothing triangulated"):
        scene = load_or_build(cache, flat["images"], flat["cameras"], flat["root"] / "work", scene="flat")
    assert scene.num_points == 0 and scene.image_size == (W, H)
    assert scene.xyz.shape == (0, 3) and scene.error.shape == (0,) and scene.obs_uv.shape == (0, 2)
    assert scene.pairs(0, 1)[0].shape == (0, 2)
    assert same_scene(SparseScene.load(cache), scene)


def test_unreadable_cache_is_rebuilt(flat):
    cache = flat["root"] / "broken.npz"
    cache.write_bytes(b"not an npz")
    with pytest.warns(UserWarning) as record:
        load_or_build(cache, flat["images"], flat["cameras"], flat["root"] / "work", scene="flat")
    messages = [str(w.message) for w in record]
    assert any("not a readable sparse-scene cache" in m and str(cache) in m for m in messages)
    assert SparseScene.load(cache).num_points == 0


# ------------------------------------------------------------------------------------------ bad input


def test_bad_input_raises_before_colmap_starts(plane, tmp_path):
    images, cameras = plane["images"], plane["cameras"]
    work = tmp_path / "work"
    skewed = K.copy()
    skewed[0, 1] = 0.5
    other_size = tmp_path / "small.png"
    write_image(other_size, np.zeros((H // 2, W // 2, 3), np.float32))
    cases = [
        ({**images, 4: images[0]}, cameras, None, "no camera: \\[4\\]"),
        ({**images, 1: tmp_path / "missing.png"}, cameras, None, "missing.png: cannot read the image"),
        ({**images, 2: other_size}, cameras, None, "small.png: is 128x96"),
        (images, {**cameras, 3: Camera(cameras[3].extrinsic, skewed, 2.0, 0.01)}, None, "skew-free"),
        (images, {**cameras, 0: cameras[0].scaled(3, 3)}, None, "outside the 256x192 image"),
        (images, cameras, [PairEntry(0, (7,), (1.0,))], "names view 7, which has no image"),
    ]
    for imgs, cams, pairs, message in cases:
        with pytest.raises(DataError, match=message):
            triangulate_scene(imgs, cams, work, pairs, SparseOptions(pair_guided=pairs is not None))
    with pytest.raises(ValueError, match="pair_guided"):
        triangulate_scene(images, cameras, work, None, SparseOptions(pair_guided=True))
    assert not work.exists()


def test_quarter_size_intrinsics_are_warned_about(tmp_path):
    quarter = Camera(np.eye(4), K.copy(), 2.0, 0.01).scaled(0.25, 0.25).intrinsic
    with pytest.warns(UserWarning, match="far from the centre of the 256x192 image"):
        _check_intrinsic(tmp_path / "view.png", quarter, (W, H))


def test_duplicate_observations_keep_the_best_reprojection():
    e = look_at_origin(CENTRES[1])
    cameras = {3: Camera(look_at_origin(CENTRES[0]), K, 2.0, 0.01), 7: Camera(e, K, 2.0, 0.01)}
    xyz = np.array([[0.1, -0.2, 0.0], [0.3, 0.4, 0.05]])
    track_point, track_image, track_xy = [], [], []
    for p, (i, shift) in [(1, (1, 0.0)), (0, (0, 0.3)), (0, (0, 0.0)), (0, (1, 0.0)), (1, (1, -0.8)), (1, (0, 0))]:
        v = (3, 7)[i]
        ex = cameras[v].extrinsic
        pix = K @ (ex[:3, :3] @ xyz[p] + ex[:3, 3])
        track_point.append(p)
        track_image.append(i)
        track_xy.append(pix[:2] / pix[2] + 0.5 + shift)  # COLMAP convention
    raw = {
        "xyz": xyz,
        "error": np.array([0.1, 0.2]),
        "track_point": np.array(track_point),
        "track_image": np.array(track_image),
        "track_xy": np.array(track_xy),
    }
    scene = _scene_from_tracks(raw, [3, 7], cameras, (W, H))
    np.testing.assert_array_equal(scene.obs_point, [0, 0, 1, 1])
    np.testing.assert_array_equal(scene.obs_view, [3, 7, 3, 7])
    expected = [track_xy[2], track_xy[3], track_xy[5], track_xy[0]]  # the unshifted ones
    np.testing.assert_allclose(scene.obs_uv, np.array(expected) - 0.5, atol=1e-4)


# -------------------------------------------------------------------------------- pycolmap import order


def test_colmap_never_loads_into_the_calling_process(plane, tmp_path):
    """Regression for docs/pycolmap.md#import-order-crash: after importing stylegen.sparse and triangulating a
    scene, the process still writes PNGs and gzip data (pycolmap, which breaks both, ran in a child process)."""
    for v in (0, 1):
        write_cam(tmp_path / f"{v}_cam.txt", plane["cameras"][v])
    script = f"""
import stylegen.sparse
import cv2, gzip, sys, numpy
from pathlib import Path
from common.data.io import read_cam
assert cv2.imwrite({str(tmp_path / "before.png")!r}, numpy.zeros((8, 8, 3), numpy.uint8))
images = {{0: Path({str(plane["images"][0])!r}), 1: Path({str(plane["images"][1])!r})}}
cams = {{v: read_cam(Path({str(tmp_path)!r}) / f"{{v}}_cam.txt") for v in (0, 1)}}
scene = stylegen.sparse.triangulate_scene(images, cams, Path({str(tmp_path / "work")!r}), scene="two")
assert "pycolmap" not in sys.modules
assert cv2.imwrite({str(tmp_path / "after.png")!r}, numpy.zeros((8, 8, 3), numpy.uint8))
gzip.compress(b"x" * 10000)
print("points", scene.num_points)
"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert int(proc.stdout.split()[-1]) > 300


def test_importing_pycolmap_first_breaks_png_writing(tmp_path):
    """Why COLMAP runs in a child process: with pycolmap 4.1.x and 4.2.x (the builds docs/pycolmap.md names),
    ``import pycolmap`` before cv2 aborts the first PNG write ("free(): invalid pointer" in deflateEnd) or hangs
    in the abort handler. Fails when such a build writes the PNG after all (the note is then wrong); skipped
    for other builds."""
    version = importlib.metadata.version("pycolmap")
    if not version.startswith(("4.1.", "4.2.")):
        pytest.skip(f"pycolmap {version}: docs/pycolmap.md records the crash for 4.1.x and 4.2.x only")
    script = (
        f"import pycolmap, cv2, numpy; cv2.imwrite({str(tmp_path / 'x.png')!r}, numpy.zeros((8, 8, 3), numpy.uint8))"
    )
    try:
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return  # hung in the abort handler: crashed all the same
    assert proc.returncode != 0, f"pycolmap {version} wrote a PNG after its import: {proc.stdout}{proc.stderr}"
