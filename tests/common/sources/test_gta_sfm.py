"""GTA-SfM: a synthetic scene written in the published release's form (one HDF5 per sequence, camera->world
poses, principal point at (W/2, H/2) in pixel-corner terms) converts to a generic scene that MVSDataset
opens with the generator's exact cameras, images and depths."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from common.data.datasets import MVSDataset
from common.data.io import read_pair
from common.errors import DataError
from common.sources.gta_sfm import convert_gta_sfm, read_sequence
from common.sources.synth.config import config_for
from common.sources.synth.render import render_view
from common.sources.synth.rig import make_rig
from common.sources.synth.scene import make_scene

VIEWS = 5


def write_release_sequence(path: Path, scene_index: int, drop: str | None = None) -> tuple:
    """A common.sources.synth scene as a GTA-SfM sequence file; returns (rig, images (V, H, W, 3) RGB, depths)."""
    config = config_for("test", views=VIEWS, lights=1)
    rig, scene = make_rig(config), make_scene(config, scene_index)
    images, depths = [], []
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as h5:
        for v in range(VIEWS):
            render = render_view(scene, rig, v, np.random.default_rng([scene_index, v]))
            ok, png = cv2.imencode(".png", cv2.cvtColor(render.images[0], cv2.COLOR_RGB2BGR))
            assert ok
            k = rig.intrinsic.copy()
            k[:2, 2] += 0.5  # the release's principal point: pixel centres at +0.5
            data = {"image": png.ravel(), "depth": render.depth, "K": k, "pose": np.linalg.inv(rig.extrinsics[v])}
            for key, value in data.items():
                if f"{key}_{v}" != drop:
                    h5[f"{key}_{v}"] = value
            images.append(render.images[0])
            depths.append(render.depth)
    return rig, np.stack(images), depths


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory):
    src = tmp_path_factory.mktemp("gta_release")
    truth = {
        "20190124_203632": write_release_sequence(src / "train" / "20190124_203632.hdf5", 0),
        "20190127_154841": write_release_sequence(src / "test" / "20190127_154841.hdf5", 1),
    }
    return src, truth


def test_converted_release_opens_with_the_generator_cameras_and_depths(release, tmp_path: Path) -> None:
    src, truth = release
    names = convert_gta_sfm(src, tmp_path, progress=False)
    assert names == {"train": ["20190124_203632"], "test": ["20190127_154841"]}
    for list_name, scene in (("train", "20190124_203632"), ("test", "20190127_154841")):
        rig, images, depths = truth[scene]
        dataset = MVSDataset(tmp_path, list_name, layout="generic", num_views=3)
        assert dataset.has_depth and dataset.scenes == [scene]
        for v in range(VIEWS):
            cam = dataset.camera(scene, v)
            np.testing.assert_allclose(cam.extrinsic, rig.extrinsics[v], atol=1e-9)  # pose inverted
            np.testing.assert_allclose(cam.intrinsic, rig.intrinsic, atol=1e-12)  # principal point - 0.5
            valid = depths[v][depths[v] > 0]
            assert cam.depth_min <= valid.min() and valid.max() <= cam.depth_max
        for index, key in enumerate(dataset.keys):
            sample = dataset[index]
            np.testing.assert_array_equal(sample["depth"]["stage3"].numpy(), depths[key.ref])
            np.testing.assert_array_equal(
                np.rint(sample["imgs"][0].numpy().transpose(1, 2, 0) * 255).astype(np.uint8), images[key.ref]
            )
        entries = read_pair(tmp_path / scene / "pair.txt")
        assert all(e.sources for e in entries)


def test_rerun_skips_converted_sequences(release, tmp_path: Path) -> None:
    src, _ = release
    convert_gta_sfm(src, tmp_path, progress=False)
    cam = tmp_path / "20190124_203632" / "cams" / "00000000_cam.txt"
    before = cam.stat().st_mtime_ns
    convert_gta_sfm(src, tmp_path, progress=False)
    assert cam.stat().st_mtime_ns == before


def test_bad_sequence_names_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "train" / "broken.hdf5"
    write_release_sequence(path, 0, drop="pose_3")
    with pytest.raises(DataError, match=r"broken\.hdf5.*missing pose_3"):
        read_sequence(path)
    with pytest.raises(DataError, match="not the GTA-SfM release"):
        convert_gta_sfm(tmp_path / "train", tmp_path / "out", progress=False)
