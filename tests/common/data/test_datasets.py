"""MVSDataset on tiny scenes written with common.data.io in each layout (dtu_train, generic, blendedmvs)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from common.data.datasets import MVSDataset, UnusableLabelWarning, detect_layout, halve_and_crop
from common.data.io import Camera, PairEntry, PrincipalPointWarning, write_cam, write_image, write_pair, write_pfm
from common.errors import DataError

RNG = np.random.default_rng(0)


def make_cam(view: int, width: int, height: int, depth: tuple[float, ...] = (425.0, 2.5)) -> Camera:
    """A camera at image size (width, height), rotated a little about y per view, world -> camera."""
    a = 0.05 * view
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    extrinsic[:3, 3] = [-10.0 * view, 2.0, 5.0]
    intrinsic = np.array([[0.9 * width, 0, width / 2 + 0.25], [0, 0.8 * width, height / 2 - 0.5], [0, 0, 1]])
    if len(depth) == 2 and depth[1] > depth[0]:  # DEPTH_MIN DEPTH_MAX
        return Camera(extrinsic, intrinsic, depth[0], None, None, depth[1])
    fields = list(depth) + [None] * (4 - len(depth))
    return Camera(extrinsic, intrinsic, fields[0], fields[1], None if fields[2] is None else int(fields[2]), fields[3])


def ring_pair(views: int, sources: int = 2) -> list[PairEntry]:
    """Each view's sources: the next ``sources`` views around the ring."""
    entries = []
    for v in range(views):
        srcs = tuple((v + k) % views for k in range(1, sources + 1))
        entries.append(PairEntry(v, srcs, tuple(1.0 / k for k in range(1, sources + 1))))
    return entries


def random_image(width: int, height: int) -> np.ndarray:
    return RNG.integers(0, 256, (height, width, 3), dtype=np.uint8)


def write_generic_scene(
    folder: Path,
    views: int = 4,
    size: tuple[int, int] = (96, 64),
    lights: tuple[int, ...] | None = None,
    depth: bool = True,
    pair: list[PairEntry] | None = None,
    cam_depth: tuple[float, ...] = (425.0, 2.5),
) -> None:
    """ROOT/SCENE/{pair.txt, cams/, images/, depths/}; ``lights=None`` writes {id:08d}.png (one light)."""
    w, h = size
    write_pair(folder / "pair.txt", pair if pair is not None else ring_pair(views))
    for v in range(views):
        write_cam(folder / "cams" / f"{v:08d}_cam.txt", make_cam(v, w, h, cam_depth))
        names = [f"{v:08d}.png"] if lights is None else [f"{v:08d}_{light}.png" for light in lights]
        for name in names:
            write_image(folder / "images" / name, random_image(w, h))
        if depth:
            write_pfm(folder / "depths" / f"{v:08d}.pfm", np.full((h, w), 500.0 + v, dtype=np.float32))


DTU = {"size": (64, 32), "offset": (8, 6)}  # image (W, H); crop offsets (x, y) of the halved raw GT
DTU_RAW = (2 * (64 + 2 * 8), 2 * (32 + 2 * 6))  # (160, 88)


def raw_depth() -> np.ndarray:
    """A raw DTU GT map whose value encodes its pixel: 1 + 1000*row + column (exact in float32)."""
    rows, cols = np.mgrid[0 : DTU_RAW[1], 0 : DTU_RAW[0]]
    return (1.0 + 1000.0 * rows + cols).astype(np.float32)


def write_dtu(root: Path, scans: tuple[int, ...] = (2,), views: int = 3, raw: bool = True) -> None:
    """The MVSNet DTU training layout: cams at a quarter of the 64x32 images, lights 0..6."""
    w, h = DTU["size"]
    write_pair(root / "Cameras" / "pair.txt", ring_pair(views))
    for v in range(views):
        write_cam(root / "Cameras" / "train" / f"{v:08d}_cam.txt", make_cam(v, w, h).scaled(0.25, 0.25))
    visual = np.full(raw_depth().shape, 255, dtype=np.uint8)
    visual[:, 120:] = 10  # raw columns >= 120: not above the threshold 10 -> invalid
    for scan in scans:
        for v in range(views):
            for light in range(7):
                write_image(
                    root / "Rectified" / f"scan{scan}_train" / f"rect_{v + 1:03d}_{light}_r5000.png", random_image(w, h)
                )
            quarter = root / "Depths" / f"scan{scan}_train"
            write_pfm(
                quarter / f"depth_map_{v:04d}.pfm", np.arange(w * h // 16, dtype=np.float32).reshape(h // 4, w // 4) + 1
            )
            if raw:
                write_pfm(root / "Depths_raw" / f"scan{scan}" / f"depth_map_{v:04d}.pfm", raw_depth())
                write_image(root / "Depths_raw" / f"scan{scan}" / f"depth_visual_{v:04d}.png", visual)


def write_blended(root: Path, scenes: tuple[str, ...] = ("5a0001", "5a0002"), views: int = 3) -> None:
    """BlendedMVS: blended_images (+ *_masked.jpg), cams/ with pair.txt and 4 depth fields, rendered depths."""
    w, h = 96, 64
    for scene in scenes:
        folder = root / scene
        write_pair(folder / "cams" / "pair.txt", ring_pair(views))
        for v in range(views):
            write_cam(folder / "cams" / f"{v:08d}_cam.txt", make_cam(v, w, h, (2.0, 0.05, 128, 8.35)))
            write_image(folder / "blended_images" / f"{v:08d}.jpg", random_image(w, h))
            write_image(folder / "blended_images" / f"{v:08d}_masked.jpg", random_image(w, h))
            write_pfm(folder / "rendered_depth_maps" / f"{v:08d}.pfm", np.full((h, w), 3.0 + v, dtype=np.float32))
    (root / "training_list.txt").write_text(f"{scenes[0]}\n")
    (root / "validation_list.txt").write_text("\n".join(scenes[1:]) + "\n")


# ----------------------------------------------------------------------------------------- detection


def test_detect_layout(tmp_path: Path) -> None:
    write_dtu(tmp_path / "dtu")
    write_generic_scene(tmp_path / "generic" / "scan1")
    write_blended(tmp_path / "blended")
    assert detect_layout(tmp_path / "dtu") == "dtu_train"
    assert detect_layout(tmp_path / "generic") == "generic"
    assert detect_layout(tmp_path / "blended") == "blendedmvs"
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no known MVS dataset layout") as e:
        detect_layout(tmp_path / "empty")
    assert all(name in str(e.value) for name in ("dtu_train", "generic", "blendedmvs", "pair.txt"))


# ------------------------------------------------------------------------------------------- samples


def four_view_generic(root: Path) -> MVSDataset:
    """A generic scene "sceneA" of 4 views at 96x64 (depth 501 everywhere), opened with 3 views per sample."""
    write_generic_scene(root / "sceneA", views=4)
    return MVSDataset(root, list_name=None, num_views=3)


def test_generic_dataset_lists_one_sample_per_view(tmp_path: Path) -> None:
    ds = four_view_generic(tmp_path)
    assert (ds.layout, ds.scenes, len(ds), ds.has_depth) == ("generic", ["sceneA"], 4, True)
    assert ds.keys[1] == ("sceneA", 1, (2, 3), 0)


def test_generic_sample_images_are_float_in_unit_range(tmp_path: Path) -> None:
    s = four_view_generic(tmp_path)[1]
    assert s["imgs"].shape == (3, 3, 64, 96) and s["imgs"].dtype == torch.float32
    assert s["imgs"].min() >= 0.0 and s["imgs"].max() <= 1.0


def test_generic_sample_stage_tensors_have_the_stage_sizes(tmp_path: Path) -> None:
    s = four_view_generic(tmp_path)[1]
    for stage, (h, w) in zip(("stage1", "stage2", "stage3"), ((16, 24), (32, 48), (64, 96)), strict=True):
        assert s["proj_matrices"][stage].shape == (3, 2, 4, 4) and s["proj_matrices"][stage].dtype == torch.float32
        assert s["depth"][stage].shape == (h, w) and s["mask"][stage].shape == (h, w)
        assert s["depth"][stage].dtype == torch.float32 and s["mask"][stage].dtype == torch.float32
    assert torch.all(s["depth"]["stage3"] == 501.0) and torch.all(s["mask"]["stage1"] == 1.0)
    assert s["depth_values"].shape == (192,) and s["depth_values"].dtype == torch.float32


def test_generic_sample_names_its_scene_views_light_and_unit(tmp_path: Path) -> None:
    s = four_view_generic(tmp_path)[1]
    assert (s["scene"], s["ref_view"], s["light"], s["unit_id"]) == ("sceneA", 1, 0, "sceneA/00000001")
    assert s["src_views"].tolist() == [2, 3] and s["src_views"].dtype == torch.int64


def test_generic_samples_collate_into_a_batch(tmp_path: Path) -> None:
    ds = four_view_generic(tmp_path)
    batch = default_collate([ds[0], ds[1]])
    assert batch["imgs"].shape == (2, 3, 3, 64, 96) and batch["proj_matrices"]["stage2"].shape == (2, 3, 2, 4, 4)
    assert batch["unit_id"] == ["sceneA/00000000", "sceneA/00000001"]


def test_stage_intrinsics_and_extrinsics_match_hand_computed(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "s", views=3)
    for size, (sx, sy) in ((None, (1.0, 1.0)), ((64, 32), (64 / 96, 32 / 64))):
        s = MVSDataset(tmp_path, list_name=None, size=size)[0]
        for v in range(3):
            cam = make_cam(v, 96, 64)
            for stage, f in (("stage1", 0.25), ("stage2", 0.5), ("stage3", 1.0)):
                mats = s["proj_matrices"][stage][v].double().numpy()
                k = cam.intrinsic * np.array([[sx * f], [sy * f], [1.0]])
                assert np.allclose(mats[1, :3, :3], k, rtol=1e-6)
                assert np.array_equal(mats[1, 3], [0, 0, 0, 1]) and np.array_equal(mats[1, :3, 3], [0, 0, 0])
                assert np.allclose(mats[0], cam.extrinsic, atol=1e-6)


def test_resize_moves_projections_with_the_image(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "s", views=3)
    native = MVSDataset(tmp_path, list_name=None)
    small = MVSDataset(tmp_path, list_name=None, size=(64, 32))
    point = np.array([3.0, -1.5, 40.0, 1.0])
    for v in range(3):
        uvz, uvz_small = native.camera("s", v).projection @ point, small.camera("s", v).projection @ point
        u, v_ = uvz[:2] / uvz[2]
        assert np.allclose(uvz_small[:2] / uvz_small[2], [u * 64 / 96, v_ * 32 / 64])
    s = small[0]
    assert s["imgs"].shape == (3, 3, 32, 64) and s["depth"]["stage1"].shape == (8, 16)
    image = cv2.cvtColor(cv2.imread(str(small.image_path("s", 0, 0))), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    expected = cv2.resize(image, (64, 32), interpolation=cv2.INTER_AREA)
    assert np.allclose(s["imgs"][0].permute(1, 2, 0).numpy(), expected, atol=1e-6)


def test_depth_values_interval_and_min_max(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "a" / "s", views=3)
    write_generic_scene(tmp_path / "b" / "s", views=3, cam_depth=(400.0, 900.0))
    k = np.arange(192)
    assert np.allclose(MVSDataset(tmp_path / "a", None)[0]["depth_values"].numpy(), 425 + 2.5 * 1.06 * k, atol=1e-4)
    scaled = MVSDataset(tmp_path / "a", None, interval_scale=1.06)[0]["depth_values"].numpy()
    assert np.array_equal(scaled, np.float32(425 + 2.65 * k)) and np.isclose(scaled[-1], 931.15)
    with pytest.warns(UserWarning, match="min_max"):
        MVSDataset(tmp_path / "b", None)  # "interval" 900 > min 400: read_cam warns, never reinterprets
    ds = MVSDataset(tmp_path / "b", None, depth_format="min_max", num_depths=5)
    assert np.allclose(ds[0]["depth_values"].numpy(), [400, 525, 650, 775, 900])


def test_sources_padded_by_repeating_the_best_with_one_warning_and_sourceless_views_refused(tmp_path: Path) -> None:
    pair = [
        PairEntry(0, (2,), (1.0,)),
        PairEntry(1, (), ()),
        PairEntry(2, (0, 1), (1.0, 0.5)),
    ]
    write_generic_scene(tmp_path / "s", views=3, pair=pair)
    with pytest.raises(DataError, match=r"pair\.txt:5: view 1 has no source views"):
        MVSDataset(tmp_path, None, num_views=4)
    with pytest.warns(UserWarning) as caught:
        ds = MVSDataset(tmp_path, None, num_views=4, skip_bad=True)
    messages = [str(w.message) for w in caught]
    assert any("pair.txt:5: view 1 has no source views; entry dropped" in m for m in messages)
    padded = [m for m in messages if "best source is repeated" in m]
    assert len(padded) == 1 and "4 views per sample need 3 source views" in padded[0] and "s (1)" in padded[0]
    assert ds.keys == [("s", 0, (2, 2, 2), 0), ("s", 2, (0, 1, 0), 0)]
    assert ds[0]["src_views"].tolist() == [2, 2, 2] and ds[0]["imgs"].shape[0] == 4
    assert torch.equal(ds[0]["imgs"][1], ds[0]["imgs"][3])
    with warnings.catch_warnings(record=True) as again:
        warnings.simplefilter("always")
        MVSDataset(tmp_path, None, num_views=4, skip_bad=True)
    assert not [w for w in again if "best source is repeated" in str(w.message)]  # said once per process


def test_pairs_list_every_usable_source_whatever_num_views(tmp_path: Path) -> None:
    pair = [PairEntry(0, (1, 2, 3, 4), (1.0,) * 4), PairEntry(1, (), ()), PairEntry(2, (4, 0), (1.0, 0.5))]
    pair += [PairEntry(3, (0,), (1.0,)), PairEntry(4, (2, 3), (1.0, 0.5))]
    write_generic_scene(tmp_path / "s", views=5, pair=pair)
    (tmp_path / "s" / "cams" / "00000003_cam.txt").unlink()  # view 3 is dropped: as a reference and a source
    with pytest.warns(UserWarning, match=r"view 3 dropped"):
        ds = MVSDataset(tmp_path, None, num_views=2, skip_bad=True)
    expected = {0: (1, 2, 4), 2: (4, 0), 4: (2,)}  # view 1 has no source: not a reference
    assert ds.pairs("s") == expected and ds.keys[0].sources == (1,)
    with pytest.warns(UserWarning, match=r"view 3 dropped"):
        assert MVSDataset(tmp_path, None, num_views=5, skip_bad=True).pairs("s") == expected
    assert ds.subset(["s/00000002"]).pairs("s") == {2: (4, 0)}
    with pytest.raises(KeyError, match="'t' has no sample"):
        ds.pairs("t")


def test_generic_lights_masks_and_images_post(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "multi", views=3, lights=(0, 1, 2))
    mask = np.full((64, 96), 255, dtype=np.uint8)
    mask[:, :10] = 0
    for v in range(3):
        write_image(tmp_path / "multi" / "masks" / f"{v:08d}.png", mask)
    ds = MVSDataset(tmp_path, None)
    assert len(ds) == 9 and [k[3] for k in ds.keys[:3]] == [0, 1, 2]
    assert ds.image_path("multi", 1, 2).name == "00000001_2.png"
    m = ds[0]["mask"]["stage3"].numpy()
    assert m[:, :10].sum() == 0 and m[:, 10:].min() == 1.0
    assert [k[3] for k in MVSDataset(tmp_path, None, lights=1).keys] == [1, 1, 1]
    with pytest.raises(DataError, match=r"light\(s\) \[5\] not available"):
        MVSDataset(tmp_path, None, lights=[1, 5])

    post = tmp_path / "post"
    write_generic_scene(post / "scan1", views=3, depth=False)
    (post / "scan1" / "images").rename(post / "scan1" / "images_post")
    ds = MVSDataset(post, None)
    assert not ds.has_depth and "depth" not in ds[0] and ds.image_path("scan1", 0, 0).parent.name == "images_post"


def test_generic_scene_lists(tmp_path: Path) -> None:
    for scene in ("a", "b", "c"):
        write_generic_scene(tmp_path / scene, views=3)
    assert MVSDataset(tmp_path, "train").scenes == ["a", "b", "c"]  # no lists/: every scene folder
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "train.txt").write_text("c\na\n")
    assert MVSDataset(tmp_path, "train").scenes == ["c", "a"]
    with pytest.raises(DataError, match=r"val\.txt.*no such scene list"):
        MVSDataset(tmp_path, "val")


# ----------------------------------------------------------------------------------------------- DTU


def dtu_first_sample(root: Path) -> dict:
    """Sample 0 of a 3-view DTU training layout written under ``root`` (raw depth: 1 + 1000*row + col)."""
    write_dtu(root, views=3)
    ds = MVSDataset(root, list_name=None, lights=3)
    assert ds.layout == "dtu_train" and len(ds) == 3
    return ds[0]


def test_dtu_raw_depth_is_halved_and_centre_cropped(tmp_path: Path) -> None:
    raw = raw_depth()
    assert np.array_equal(cv2.resize(raw, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_NEAREST), raw[::2, ::2])
    s = dtu_first_sample(tmp_path)
    depth = s["depth"]["stage3"].numpy()
    assert depth.shape == (32, 64)
    # image pixel (row i, col j) <- halved (i + 6, j + 8) <- raw (2i + 12, 2j + 16); value 1 + 1000*row + col
    assert depth[0, 0] == 12017 and depth[31, 51] == 74119 and depth[10, 40] == 32097
    assert np.array_equal(halve_and_crop(np.zeros((1200, 1600)), 640, 512), np.zeros((512, 640)))


def test_dtu_invalid_depth_visual_masks_the_depth_out(tmp_path: Path) -> None:
    s = dtu_first_sample(tmp_path)
    depth, mask = s["depth"]["stage3"].numpy(), s["mask"]["stage3"].numpy()
    # depth_visual is 10 (invalid) on raw columns >= 120, i.e. halved columns >= 60, i.e. image columns >= 52
    assert mask[:, 52:].sum() == 0 and mask[:, :52].min() == 1 and np.all(depth[:, 52:] == 0)


def test_dtu_coarse_stage_depths_subsample_the_fine_one(tmp_path: Path) -> None:
    s = dtu_first_sample(tmp_path)
    depth = s["depth"]["stage3"].numpy()
    assert np.array_equal(s["depth"]["stage1"].numpy(), depth[::4, ::4])
    assert np.array_equal(s["depth"]["stage2"].numpy(), depth[::2, ::2])


def test_dtu_cams_hold_k_at_a_quarter_of_the_image(tmp_path: Path) -> None:
    """Stage 1's K is the file's, stage 3's four times it; the hypotheses are the cam's range, interval x 1.06."""
    s = dtu_first_sample(tmp_path)
    k_file = make_cam(0, 64, 32).scaled(0.25, 0.25).intrinsic
    assert np.allclose(s["proj_matrices"]["stage1"][0, 1, :3, :3].numpy(), k_file)
    assert np.allclose(s["proj_matrices"]["stage3"][0, 1, :3, :3].numpy(), k_file * [[4], [4], [1]])
    assert np.allclose(s["depth_values"].numpy(), 425 + 2.5 * 1.06 * np.arange(192))


def test_dtu_quarter_depth_fallback(tmp_path: Path) -> None:
    write_dtu(tmp_path, views=3, raw=False)
    s = MVSDataset(tmp_path, list_name=None, lights=0)[0]
    quarter = np.arange(128, dtype=np.float32).reshape(8, 16) + 1
    assert np.array_equal(s["depth"]["stage1"].numpy(), quarter)
    rows, cols = np.mgrid[0:32, 0:64]
    assert np.array_equal(s["depth"]["stage3"].numpy(), quarter[rows // 4, cols // 4])
    with pytest.raises(DataError, match="Depths_raw"):
        MVSDataset(tmp_path, list_name=None, depth_source="raw")


def test_dtu_lists_official_and_lists_folder(tmp_path: Path) -> None:
    write_dtu(tmp_path, scans=(2, 3), views=3)
    assert MVSDataset(tmp_path, "train").scenes == ["scan2"]  # official train list, scans on disk
    assert MVSDataset(tmp_path, "val").scenes == ["scan3"]
    assert len(MVSDataset(tmp_path, None)) == 2 * 3 * 7
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "train.txt").write_text("3\nscan2\n")
    assert MVSDataset(tmp_path, "train").scenes == ["scan3", "scan2"]


# ----------------------------------------------------------------------------------------- BlendedMVS


def test_blendedmvs_lists_masked_images_and_refuses_bad_ranges(tmp_path: Path) -> None:
    write_blended(tmp_path)
    train = MVSDataset(tmp_path, "train")
    assert train.layout == "blendedmvs" and train.scenes == ["5a0001"] and len(train) == 3
    assert train.image_path("5a0001", 2, 0).name == "00000002.jpg"
    assert np.allclose(train[0]["depth_values"].numpy(), 2.0 + 0.05 * np.arange(192))
    assert MVSDataset(tmp_path, "val").scenes == ["5a0002"]
    with pytest.raises(ValueError, match="'train', 'val'"):
        MVSDataset(tmp_path, "test")

    write_cam(tmp_path / "5a0001" / "cams" / "00000001_cam.txt", make_cam(1, 96, 64, (-1.0, 0.05, 128, 8.0)))
    write_pfm(tmp_path / "5a0001" / "rendered_depth_maps" / "00000002.pfm", np.zeros((64, 96), np.float32))
    with pytest.raises(DataError, match=r"00000001_cam\.txt:12: DEPTH_MIN must be positive .* found -1\.0"):
        MVSDataset(tmp_path, "train")  # refused like any bad cam: no published BlendedMVS cam is known to need this
    with pytest.warns(UserWarning, match=r"00000001_cam\.txt:12: DEPTH_MIN .* -> view 1 dropped"):
        ds = MVSDataset(tmp_path, "train", skip_bad=True)
    assert [k[1] for k in ds.keys] == [0, 2] and 1 not in ds.keys[0][2]  # nor a source any more
    with pytest.warns(UserWarning, match=r"00000002\.pfm: no valid GT depth"):
        s = ds[1]
    assert s["mask"]["stage3"].sum() == 0


def source_pixel(ds: MVSDataset, sample: dict, row: int, col: int) -> np.ndarray:
    """Where reference pixel (row, col), lifted with its GT depth, projects into the first source view."""
    ref, src = ds.camera(sample["scene"], sample["ref_view"]), ds.camera(sample["scene"], int(sample["src_views"][0]))
    depth = sample["depth"]["stage3"][row, col].item()
    world = np.linalg.inv(ref.extrinsic) @ np.append(depth * np.linalg.inv(ref.intrinsic) @ [col, row, 1.0], 1.0)
    uvz = src.projection @ world
    return uvz[:2] / uvz[2]


def test_rescale_depth_min_keeps_geometry_consistent(tmp_path: Path) -> None:
    write_blended(tmp_path, scenes=("5a0001",))
    plain = MVSDataset(tmp_path, "train")
    scaled = MVSDataset(tmp_path, "train", rescale_depth_min=100.0)
    factor = 100.0 / 2.0
    a, b = plain[0], scaled[0]
    assert np.isclose(b["depth_values"][0].item(), 100.0)
    assert torch.allclose(b["depth"]["stage3"], a["depth"]["stage3"] * factor)
    # a reference pixel lifted with its GT depth lands on the same source pixel in both unit systems
    assert np.allclose(source_pixel(plain, a, 10, 20), source_pixel(scaled, b, 10, 20), atol=1e-6)


# ------------------------------------------------------------------------------ units and fingerprint


def test_units_subset_and_fingerprint(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "a", views=4, lights=(0, 1))
    write_generic_scene(tmp_path / "b", views=3)
    ds = MVSDataset(tmp_path, None)
    units = ds.units()
    assert units == [f"a/{v:08d}" for v in range(4)] + [f"b/{v:08d}" for v in range(3)]
    sub = ds.subset(["a/00000002", "b/00000000"])
    assert sub.units() == ["a/00000002", "b/00000000"] and len(sub) == 3 and len(ds) == 11
    assert sub.fingerprint() != ds.fingerprint() and sub[0]["unit_id"] == "a/00000002"
    opened = MVSDataset(tmp_path, None, units=["b/00000000", "a/00000002"])
    assert opened.keys == sub.keys and opened.fingerprint() == sub.fingerprint()
    with pytest.raises(ValueError, match="a/00000009"):
        ds.subset(["a/00000009"])

    same = MVSDataset(tmp_path, None, num_views=2, size=(64, 32))
    assert same.fingerprint() == ds.fingerprint() and re.fullmatch(r"[0-9a-f]{64}", ds.fingerprint())
    write_pair(tmp_path / "b" / "pair.txt", ring_pair(3, sources=1))
    assert MVSDataset(tmp_path, None).fingerprint() != ds.fingerprint()


# ----------------------------------------------------------------------------------------- bad scenes


def write_bad_scenes(root: Path) -> None:
    """One good scene and one scene per kind of problem."""
    for scene in ("good", "no_image", "no_cam", "bad_depth", "empty_pair", "ghost_view", "no_gt"):
        write_generic_scene(root / scene, views=3)
    (root / "no_image" / "images" / "00000001.png").unlink()
    (root / "no_cam" / "cams" / "00000002_cam.txt").unlink()
    for v in range(3):
        write_pfm(root / "bad_depth" / "depths" / f"{v:08d}.pfm", np.ones((32, 48), np.float32))
    write_pair(root / "empty_pair" / "pair.txt", [PairEntry(v, (), ()) for v in range(3)])
    write_pair(
        root / "ghost_view" / "pair.txt", [*ring_pair(3)[:2], PairEntry(2, (3,), (1.0,)), PairEntry(3, (0,), (1.0,))]
    )
    (root / "no_gt" / "depths" / "00000000.pfm").unlink()


def test_every_bad_scene_reported_in_one_error(tmp_path: Path) -> None:
    write_bad_scenes(tmp_path)
    with pytest.raises(DataError) as e:
        MVSDataset(tmp_path, None)
    text = str(e.value)
    assert "good" not in re.findall(r"\[(\w+)\]", text)
    expected = {
        "no_image": r"no_image/images: no image .* for view 1",
        "no_cam": r"no_cam/cams: no cam file \(00000002_cam\.txt\) for view 2",
        "bad_depth": r"bad_depth/depths/00000000\.pfm: is 48x32 but the images are 96x64",
        "empty_pair": r"empty_pair/pair\.txt:3: view 0 has no source views",
        "ghost_view": r"ghost_view/cams: no cam file \(00000003_cam\.txt\) for view 3",
        "no_gt": r"no_gt/depths: no GT depth .* for view 0",
    }
    for scene, pattern in expected.items():
        assert re.search(rf"\[{scene}\] .*{pattern}", text), (scene, text)
    assert re.search(r"\[ghost_view\] .*ghost_view/images: no image .* for view 3", text)


def test_skip_bad_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_bad_scenes(tmp_path)
    monkeypatch.setenv("SDA_MVS_SKIP_BAD", "0")
    with pytest.raises(DataError, match="SDA_MVS_SKIP_BAD=1"):
        MVSDataset(tmp_path, None)
    monkeypatch.setenv("SDA_MVS_SKIP_BAD", "1")
    with pytest.warns(UserWarning) as record:
        skipped = MVSDataset(tmp_path, None)
    assert any("scene no_cam:" in str(w.message) for w in record)
    assert {key[0] for key in skipped.keys} >= {"good", "no_cam"}
    with pytest.raises(DataError):
        MVSDataset(tmp_path, None, skip_bad=False)  # an explicit choice wins over the environment
    monkeypatch.setenv("SDA_MVS_SKIP_BAD", "yes")
    with pytest.raises(ValueError, match="SDA_MVS_SKIP_BAD must be 0 or 1"):
        MVSDataset(tmp_path, None)


def test_skip_bad_warns_and_drops(tmp_path: Path) -> None:
    write_bad_scenes(tmp_path)
    with pytest.warns(UserWarning) as record:
        ds = MVSDataset(tmp_path, None, skip_bad=True)
    warned = "\n".join(str(w.message) for w in record)
    for scene in ("no_image", "no_cam", "bad_depth", "empty_pair", "ghost_view", "no_gt"):
        assert f"scene {scene}:" in warned
    by_scene: dict[str, list[tuple[int, tuple[int, ...]]]] = {}
    for scene, ref, srcs, _ in ds.keys:
        by_scene.setdefault(scene, []).append((ref, srcs))
    assert by_scene["good"] == [(0, (1, 2)), (1, (2, 0)), (2, (0, 1))]
    assert by_scene["no_image"] == [(0, (2, 2)), (2, (0, 0))]  # view 1 gone as reference and as source
    assert by_scene["no_cam"] == [(0, (1, 1)), (1, (0, 0))]
    assert by_scene["ghost_view"] == [(0, (1, 2)), (1, (2, 0))]  # view 2's only source does not exist
    assert by_scene["no_gt"] == [(1, (2, 0)), (2, (0, 1))]  # view 0 lacks GT: still a source
    assert "bad_depth" not in by_scene and "empty_pair" not in by_scene
    assert ds[len(ds) - 1]["depth"]["stage3"].shape == (64, 96)


def test_input_size_must_be_a_multiple_of_32(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "s", views=3, size=(100, 64))
    with pytest.raises(ValueError, match=r"1600x1200 .*nearest valid: 1600x1184 or 1600x1216"):
        MVSDataset(tmp_path, None, size=(1600, 1200))
    with pytest.raises(DataError, match=r"00000000\.png: image size 100x64 .*96x64 or 128x64; pass size"):
        MVSDataset(tmp_path, None)
    ds = MVSDataset(tmp_path, None, size=(96, 64))
    assert ds[0]["imgs"].shape == (3, 3, 64, 96)


def test_synth_layouts_read_back_identically(synth_root: Path, tmp_path: Path) -> None:
    """The generator's generic and DTU-training layouts of one seed give the readers identical samples."""
    from common.sources.synth.config import config_for
    from common.sources.synth.generate import generate

    generate(tmp_path / "dtu", config_for("test", layout="dtu"), progress=False)
    generic, dtu = MVSDataset(synth_root, "train"), MVSDataset(tmp_path / "dtu", "train")
    assert (generic.layout, dtu.layout, len(generic)) == ("generic", "dtu_train", len(dtu))
    for i in range(len(generic)):
        a, b = generic[i], dtu[i]
        assert (a["ref_view"], a["light"], a["src_views"].tolist()) == (
            b["ref_view"],
            b["light"],
            b["src_views"].tolist(),
        )
        assert torch.equal(a["imgs"], b["imgs"]) and torch.equal(a["depth_values"], b["depth_values"])
        for stage in ("stage1", "stage2", "stage3"):
            torch.testing.assert_close(a["proj_matrices"][stage], b["proj_matrices"][stage], rtol=0, atol=1e-4)
            assert torch.equal(a["depth"][stage], b["depth"][stage]) and torch.equal(a["mask"][stage], b["mask"][stage])


# ------------------------------------------------------------------------------ cam sanity and usable GT


def test_every_layout_reads_its_cams_without_a_principal_point_warning(tmp_path: Path) -> None:
    """DTU (K at a quarter of the images), BlendedMVS and generic cams, centred or off centre, are cameras."""
    write_dtu(tmp_path / "dtu")
    write_blended(tmp_path / "blended")
    write_generic_scene(tmp_path / "generic" / "s")
    with warnings.catch_warnings():
        warnings.simplefilter("error", PrincipalPointWarning)
        for root, list_name in (("dtu", "train"), ("blended", "train"), ("generic", None)):
            assert len(MVSDataset(tmp_path / root, list_name, skip_bad=False)) > 0


def with_principal_point(root: Path, view: int, cx: float) -> Path:
    path = root / "s" / "cams" / f"{view:08d}_cam.txt"
    cam = make_cam(view, 96, 64)
    cam.intrinsic[0, 2] = cx
    write_cam(path, cam)
    return path


def test_a_principal_point_just_outside_is_warned_about_far_outside_refused(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "s")
    near = with_principal_point(tmp_path, 1, 120.0)  # 96 px wide: 24.5 px outside, an off-axis crop
    with pytest.warns(PrincipalPointWarning, match=rf"1 cam\(s\) .*\n  {re.escape(str(near))}:8: principal point cx"):
        assert len(MVSDataset(tmp_path, None)) == 4
    far = with_principal_point(tmp_path, 2, 400.0)  # K for an image 4x larger
    with pytest.raises(DataError, match=rf"{re.escape(str(far))}:8: principal point cx = 400 lies 304.5 px outside"):
        MVSDataset(tmp_path, None, skip_bad=False)
    with pytest.warns(UserWarning, match=r"scene s: 1 view\(s\) dropped:\n.*00000002_cam\.txt:8: .* -> view 2 dropped"):
        assert [k.ref for k in MVSDataset(tmp_path, None, skip_bad=True).keys] == [0, 1, 3]


def test_check_labels_warns_about_units_that_cannot_teach_and_refuses_when_none_can(tmp_path: Path) -> None:
    write_generic_scene(tmp_path / "s")  # GT 500 + view, inside each cam's range 425 .. 425 + 2.5 * 1.06 * 191
    MVSDataset(tmp_path, None).check_labels()
    empty = tmp_path / "s" / "depths" / "00000001.pfm"
    write_pfm(empty, np.zeros((64, 96), np.float32))
    with pytest.warns(UnusableLabelWarning, match=r"1 of 4 labeled unit\(s\) have GT that cannot teach") as record:
        MVSDataset(tmp_path, None).check_labels()
    assert f"{empty} ({tmp_path / 's' / 'cams' / '00000001_cam.txt'}): no valid pixel" in str(record[0].message)
    for view in range(4):
        write_pfm(tmp_path / "s" / "depths" / f"{view:08d}.pfm", np.full((64, 96), 5000.0, np.float32))
    with pytest.raises(DataError, match=r"none of the 4 labeled unit\(s\) has a usable GT pixel:\n.*all outside"):
        MVSDataset(tmp_path, None).check_labels()
    with pytest.raises(ValueError, match="check_labels needs GT depth"):
        MVSDataset(tmp_path, None, load_depth=False).check_labels()
