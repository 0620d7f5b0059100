"""GTA-SfM (the paper's third dataset) as published, converted into the generic per-scene layout.

Published layout: Wang and Shen, "Flow-Motion and Depth Network for Monocular Stereo and Beyond" (2020),
github.com/HKUST-Aerial-Robotics/Flow-Motion-Depth, ``extracted_dataset/`` (README and ``read.py``): the
release is ``train/`` (200 sequences) and ``test/`` (19), one HDF5 file per sequence (``SEQ.hdf5``, SEQ a
time stamp such as ``20190124_203632``) holding, for image i = 0..N-1:

    image_{i}   uint8 (B,)    the encoded image (JPEG or PNG bytes; 640x480)
    depth_{i}   float (H, W)  depth per pixel
    K_{i}       float (3, 3)  intrinsics
    pose_{i}    float (4, 4)  camera -> world (the inverse of MVSNet's extrinsic; the SDA-MVS paper says so
                              and public loaders of the release invert it)

Conversion (:func:`convert_gta_sfm`), per sequence into ``OUT/SEQ/`` (generic layout, docs/formats.md):
``images/{i:08d}.jpg|png`` (the stored bytes, unchanged), ``depths/{i:08d}.pfm`` (0 where the depth is not
finite and positive), ``cams/{i:08d}_cam.txt`` (extrinsic = pose^-1; K with the principal point moved by
-0.5 px: the release puts it at (W/2, H/2), the centre of the image when pixel centres sit at +0.5, ours
sit at integers), the depth range from the view's GT depths and pair.txt scored on GT-visible points
(:mod:`common.data.view_selection`), ``lists/train.txt`` and ``lists/test.txt`` (the official split). Each
sequence is written beside its final name and renamed into place; a finished one is skipped on a rerun.

``python -m common.sources.gta_sfm SRC OUT`` runs it. The paper tests with 5 views at the native 640x480.
"""

from __future__ import annotations

import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from common.data.io import (
    Camera,
    camera_problem,
    write_bytes_atomic,
    write_cam,
    write_pair,
    write_pfm,
    write_text_atomic,
)
from common.data.view_selection import angle_score, best_sources, range_camera
from common.errors import DataError

SPLITS = ("train", "test")
PIXEL_CENTRE_SHIFT = -0.5  # release K (pixel centres at +0.5) -> ours (pixel centres at integers)
_VISIBILITY_SAMPLES = 4096  # pixels of the reference tested for visibility in each source (a grid)
_DEPTH_AGREEMENT = 0.01  # a point is visible in a source where its depth there agrees within 1%


@dataclass(frozen=True)
class GtaView:
    """One image of a sequence: the encoded image and its suffix, depth (H, W) float32 (0: invalid),
    K (ours: pixel centres at integers) and the world -> camera extrinsic (4, 4)."""

    encoded: bytes
    suffix: str
    depth: np.ndarray
    intrinsic: np.ndarray
    extrinsic: np.ndarray


def _suffix(encoded: bytes, path: Path, key: str) -> str:
    if encoded[:3] == b"\xff\xd8\xff":
        return ".jpg"
    if encoded[:8] == b"\x89PNG\r\n\x1a\n":
        return ".png"
    raise DataError(path, f"{key} is neither JPEG nor PNG bytes")


def read_sequence(path: str | Path) -> list[GtaView]:
    """The views of one published sequence file, in index order; a missing key, a bad shape, a pose that is
    not rigid or a K that is no camera's (:func:`_check_camera`) is a DataError naming the file and the key."""
    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as e:
        raise DataError(path, f"cannot read as HDF5: {e}") from None
    with h5:
        count = sum(1 for key in h5 if re.fullmatch(r"image_\d+", key))
        if count == 0:
            raise DataError(path, "no image_{i} datasets: not a GTA-SfM sequence")
        views = []
        for i in range(count):
            arrays = {}
            for key, shape in ((f"image_{i}", None), (f"depth_{i}", None), (f"K_{i}", (3, 3)), (f"pose_{i}", (4, 4))):
                if key not in h5:
                    raise DataError(path, f"missing {key} (the sequence has image_0..image_{count - 1})")
                arrays[key] = h5[key][()]
                if shape is not None and arrays[key].shape != shape:
                    raise DataError(path, f"{key} has shape {arrays[key].shape}, expected {shape}")
            depth = np.asarray(arrays[f"depth_{i}"], dtype=np.float32)
            if depth.ndim != 2:
                raise DataError(path, f"depth_{i} has shape {depth.shape}, expected (H, W)")
            pose = np.asarray(arrays[f"pose_{i}"], dtype=np.float64)
            k = np.asarray(arrays[f"K_{i}"], dtype=np.float64).copy()
            k[0, 2] += PIXEL_CENTRE_SHIFT
            k[1, 2] += PIXEL_CENTRE_SHIFT
            _check_camera(path, i, pose, k, depth.shape[::-1])
            encoded = np.asarray(arrays[f"image_{i}"], dtype=np.uint8).tobytes()
            views.append(
                GtaView(
                    encoded,
                    _suffix(encoded, path, f"image_{i}"),
                    np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32),
                    k,
                    np.linalg.inv(pose),
                )
            )
    return views


def _check_camera(path: Path, i: int, pose: np.ndarray, k: np.ndarray, size: tuple[int, int]) -> None:
    """DataError naming the file and the keys unless ``pose_{i}`` is a rigid camera -> world transform and
    ``K_{i}`` (ours) a camera's K for the ``size`` (W, H) images (:func:`common.data.io.camera_problem`)."""
    if not np.allclose(pose[3], [0, 0, 0, 1]):
        raise DataError(path, f"pose_{i} is not a rigid camera -> world transform: {pose.tolist()}")
    problem = camera_problem(pose, k, size, tolerance=1e-4)  # R and its inverse R^T pass or fail alike
    if problem is not None:
        raise DataError(path, f"pose_{i}, K_{i}: {problem}")


def _points(view: GtaView, stride: int) -> np.ndarray:
    """World points (N, 3) of the view's valid depth on a pixel grid of ``stride``."""
    h, w = view.depth.shape
    rows, cols = np.mgrid[0:h:stride, 0:w:stride]
    z = view.depth[rows, cols]
    valid = z > 0
    pix = np.stack([cols[valid] * z[valid], rows[valid] * z[valid], z[valid]])
    cam = np.linalg.solve(view.intrinsic, pix)
    rotation, translation = view.extrinsic[:3, :3], view.extrinsic[:3, 3:4]
    return (rotation.T @ (cam - translation)).T


def _visible(points: np.ndarray, view: GtaView) -> np.ndarray:
    """Which points project inside ``view`` where its depth agrees within 1%."""
    cam = view.extrinsic[:3, :3] @ points.T + view.extrinsic[:3, 3:4]
    z = cam[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = view.intrinsic @ cam
        col, row = np.rint(pix[0] / z), np.rint(pix[1] / z)
    h, w = view.depth.shape
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    seen = np.zeros(len(points), dtype=bool)
    there = view.depth[row[inside].astype(int), col[inside].astype(int)]
    seen[inside] = np.abs(there - z[inside]) <= _DEPTH_AGREEMENT * z[inside]
    return seen


def sequence_pairs(views: list[GtaView]) -> list:
    """pair.txt entries: score(i, j) = sum of G(angle) over a grid of view i's valid pixels visible in j."""
    h, w = views[0].depth.shape
    stride = max(1, round(np.sqrt(h * w / _VISIBILITY_SAMPLES)))
    centres = [-v.extrinsic[:3, :3].T @ v.extrinsic[:3, 3] for v in views]
    score = np.zeros((len(views), len(views)))
    for i, ref in enumerate(views):
        points = _points(ref, stride)
        for j, src in enumerate(views):
            if j != i and len(points):
                score[i, j] = angle_score(points[_visible(points, src)], centres[i], centres[j])
    return best_sources(score)


def write_scene(folder: Path, views: list[GtaView]) -> None:
    """One sequence in the generic layout, built in a hidden folder beside ``folder`` and renamed onto it."""
    staging = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(staging, ignore_errors=True)
    for i, view in enumerate(views):
        valid = view.depth[view.depth > 0]
        if len(valid) == 0:
            raise DataError(folder, f"view {i} has no valid depth; its depth range is undefined")
        write_bytes_atomic(staging / "images" / f"{i:08d}{view.suffix}", view.encoded)
        write_pfm(staging / "depths" / f"{i:08d}.pfm", view.depth)
        cam: Camera = range_camera(view.extrinsic, view.intrinsic, valid)
        write_cam(staging / "cams" / f"{i:08d}_cam.txt", cam)
    write_pair(staging / "pair.txt", sequence_pairs(views))
    staging.rename(folder)


def convert_gta_sfm(src: str | Path, out: str | Path, progress: bool = True) -> dict[str, list[str]]:
    """Convert the release at ``src`` (``train/*.hdf5``, ``test/*.hdf5``) into ``out``; returns the split's
    scene names. A sequence already converted is skipped; the lists are rewritten."""
    src, out = Path(src), Path(out)
    files = {split: sorted((src / split).glob("*.hdf5")) for split in SPLITS}
    if not any(files.values()):
        raise DataError(src, "no train/*.hdf5 or test/*.hdf5: not the GTA-SfM release")
    names = {split: [p.stem for p in paths] for split, paths in files.items()}
    twice = set(names["train"]) & set(names["test"])
    if twice:
        raise DataError(src, f"sequences in both train/ and test/: {sorted(twice)[:5]}")
    todo = [p for paths in files.values() for p in paths if not (out / p.stem).is_dir()]
    for path in tqdm(todo, desc="GTA-SfM sequences", disable=not progress):
        write_scene(out / path.stem, read_sequence(path))
    for split, scenes in names.items():
        write_text_atomic(out / "lists" / f"{split}.txt", "".join(f"{s}\n" for s in scenes))
    return names


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m common.sources.gta_sfm SRC OUT  (SRC: the release with train/ and test/ of .hdf5)")
    converted = convert_gta_sfm(sys.argv[1], sys.argv[2])
    print(f"{sys.argv[2]}: " + ", ".join(f"{len(v)} {k} sequences" for k, v in converted.items()))
