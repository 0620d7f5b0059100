"""`trainer prepare` against known geometry: synthetic views (common.sources.synth) given as bare images, the
recovered cameras compared with the generator's after a similarity (Umeyama) alignment of camera centres."""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from common.data.datasets import MVSDataset
from common.data.io import read_cam, read_pair, write_image
from common.errors import DataError
from common.sources.synth.config import config_for
from common.sources.synth.render import render_view
from common.sources.synth.rig import Rig, make_rig
from common.sources.synth.scene import make_scene
from trainer.prepare import prepare_scene

VIEWS, WIDTH, HEIGHT = 10, 320, 256  # 10 views at 320x256: about 11 s of SfM on the 2-core machine


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum |s R source_i + t - target_i|^2 (Umeyama 1991); (N, 3) points."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    u, d, vt = np.linalg.svd(xt.T @ xs / len(source))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ flip @ vt
    scale = float(np.trace(np.diag(d) @ flip) / (xs**2).sum(1).mean())
    return scale, rotation, mu_t - scale * rotation @ mu_s


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Rig, list[np.ndarray]]:
    """One synthetic scene's images (light 0) under arbitrary names, plus one unrelated noise image."""
    config = config_for("test", views=VIEWS, lights=1, width=WIDTH, height=HEIGHT)
    rig, scene = make_rig(config), make_scene(config, 0)
    folder = tmp_path_factory.mktemp("photos") / "statue"
    depths = []
    for view in range(VIEWS):
        render = render_view(scene, rig, view, np.random.default_rng([0, view]))
        write_image(folder / f"IMG_{view:02d}.png", render.images[0])
        depths.append(render.depth)
    noise = np.random.default_rng(1).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    write_image(folder / "zz_noise.png", noise)
    return folder, rig, depths


@pytest.fixture(scope="module")
def prepared(rendered, tmp_path_factory: pytest.TempPathFactory):
    folder, _, _ = rendered
    out = tmp_path_factory.mktemp("prepared")
    start = time.perf_counter()
    with pytest.warns(UserWarning, match=r"1 of 11 images did not register.*zz_noise\.png"):
        report = prepare_scene(folder, out, progress=False)
    return out, report, time.perf_counter() - start


def test_recovers_the_generator_cameras(rendered, prepared) -> None:
    _, rig, depths = rendered
    out, report, seconds = prepared
    assert report.views == VIEWS and report.left_out == ("zz_noise.png",)
    scene = out / "statue"
    cams = [read_cam(scene / "cams" / f"{v:08d}_cam.txt", check_depth=True) for v in range(VIEWS)]
    # ids follow the source names, so view v is IMG_{v:02d}.png
    assert (scene / "prepare.json").read_text().count("IMG_") == VIEWS
    centres = np.stack([c.center for c in cams])
    s, r, t = umeyama(centres, rig.centres)
    rig_size = np.linalg.norm(rig.centres[:, None] - rig.centres[None], axis=2).max()
    centre_error = np.linalg.norm((s * (r @ centres.T)).T + t - rig.centres, axis=1) / rig_size
    rotation_error = []
    for v, cam in enumerate(cams):
        relative = cam.extrinsic[:3, :3] @ r.T @ rig.extrinsics[v][:3, :3].T
        rotation_error.append(np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))))
    print(f"prepare {seconds:.1f} s; rotation error max {max(rotation_error):.3f} deg, centre error max "
          f"{100 * centre_error.max():.3f}% of the rig")  # fmt: skip
    assert max(rotation_error) < 1.0
    assert centre_error.max() < 0.01
    for v, cam in enumerate(cams):
        gt = depths[v][depths[v] > 0] / s  # GT depth in the reconstruction's units
        low, high = np.percentile(gt, [1, 99])
        assert cam.depth_min <= low and high <= cam.depth_max, (v, cam.depth_min, low, high, cam.depth_max)
        assert cam.intrinsic[0, 0] == pytest.approx(1.8 * WIDTH, rel=0.01)  # the generator's focal length


def test_scene_opens_as_a_generic_dataset(prepared) -> None:
    out, report, _ = prepared
    dataset = MVSDataset(out, "train", layout="generic", num_views=3, load_depth=False)
    assert dataset.scenes == ["statue"] and len(dataset) == VIEWS
    assert dataset.input_size("statue") == report.size and all(n % 32 == 0 for n in report.size)
    sample = dataset[0]
    assert sample["imgs"].shape == (3, 3, report.size[1], report.size[0])
    entries = read_pair(out / "statue" / "pair.txt", require_sources=True)
    assert all(e.scores == tuple(sorted(e.scores, reverse=True)) for e in entries)
    assert {p.name for p in (out / "statue" / "sparse").iterdir()} >= {"cameras.bin", "images.bin", "points3D.bin"}
    for name in ("train", "val", "test"):
        assert (out / "lists" / f"{name}.txt").read_text() == "statue\n"


def test_rerun_redoes_nothing_and_a_model_is_reused(rendered, prepared, tmp_path: Path) -> None:
    folder, _, _ = rendered
    out, report, _ = prepared
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = prepare_scene(folder, out, progress=False)
        assert again.steps_run == ()
        from_model = prepare_scene(folder, tmp_path, "from_model", colmap_model=out / ".prepare" / "statue" / "mapping" / "model", progress=False)  # fmt: skip
    assert from_model.steps_run == ("undistort", "scene")
    assert "pycolmap" not in sys.modules  # the crash guard: COLMAP runs in child processes only
    assert (tmp_path / "from_model" / "cams" / "00000003_cam.txt").read_text() == (
        out / "statue" / "cams" / "00000003_cam.txt"
    ).read_text()


def test_too_few_registered_is_a_clear_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    for i in range(3):
        write_image(tmp_path / "noise" / f"n{i}.png", rng.integers(0, 256, (96, 128, 3), dtype=np.uint8))
    with pytest.raises(DataError, match=r"registered none of the 3 images|only \d of 3 images registered"):
        prepare_scene(tmp_path / "noise", tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "noise").exists()
