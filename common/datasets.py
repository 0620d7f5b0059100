"""MVS dataset readers: one torch ``Dataset`` (:class:`MVSDataset`) over three on-disk layouts.

Layouts (:func:`detect_layout` picks one; pass ``layout=`` to override)
- ``dtu_train``: the MVSNet DTU training release (``Cameras/``, ``Rectified/``, ``Depths/``, ``Depths_raw/``).
- ``generic``: one folder per scene with ``pair.txt``, ``cams/`` and ``images/`` (or ``images_post/``),
  optional ``depths/`` and ``masks/``; reads DTU test, Tanks and Temples, colmap2mvsnet output and ours.
- ``blendedmvs``: the BlendedMVS low-res release (``{PID}/blended_images``, ``cams``, ``rendered_depth_maps``).

A sample is (scene, reference view, light): the reference plus the first ``num_views - 1`` sources of its
pair.txt entry. An entry with fewer sources is padded by repeating its best (first) source, as CasMVSNet's
loaders do; a view with no sources is not a sample. Samples come scene by scene (the list's order), then in
pair.txt order, then by light.

Sample dict (arrays are torch tensors; torch's default collate adds the batch dimension)
- ``imgs`` float32 (V, 3, H, W) in [0, 1], view 0 the reference.
- ``proj_matrices`` {"stage1", "stage2", "stage3"}: float32 (V, 2, 4, 4); ``[:, 0]`` the world->camera
  extrinsic, ``[:, 1]`` the identity with ``[:3, :3]`` = K at 1/4, 1/2 and 1 of (W, H) (the CasMVSNet input).
- ``depth_values`` float32 (num_depths,): ``depth_min + depth_interval * interval_scale * k`` (k = 0..D-1) for
  interval cams, ``linspace(depth_min, depth_max, D)`` for ``depth_format="min_max"`` cams.
- ``depth``, ``mask`` {"stage1", ...}: float32 (H_s, W_s), GT depth in scene units and its 0/1 validity, by
  nearest resize to (W/4, H/4), (W/2, H/2), (W, H); present when :attr:`MVSDataset.has_depth`.
- ``scene`` str, ``ref_view`` int, ``src_views`` int64 (V-1,), ``light`` int, ``unit_id`` ``"scene/%08d"``.

Conventions and choices
- Pixel centres sit at integer coordinates; resizing an image by (sx, sy) scales K's rows 0 and 1 by sx and sy
  (the MVSNet convention, :meth:`common.io.Camera.scaled`). Images are resized with cv2.INTER_AREA when
  shrinking and INTER_LINEAR when enlarging (``resize_filter="area"``, the default); ``"linear"`` always uses
  INTER_LINEAR as CasMVSNet's test loader does. Depth and mask maps are resized by nearest neighbour.
- The input size (W, H) must be a multiple of 32 in both dimensions (CasMVSNet's three stages and U-Nets);
  ``size=None`` uses each scene's own image size, which must then be one.
- GT: ``dtu_train`` and ``blendedmvs`` always have it; a ``generic`` dataset has it when any listed scene has
  a ``depths/`` folder, and then every scene must (``load_depth=False`` reads such a mix without GT).
- A pixel's mask is 1 where the mask file says valid (DTU ``depth_visual > 10``, generic masks ``> 127``)
  and the depth is finite and > 0; without a mask file, where the depth is finite and > 0.
- ``interval_scale=None`` takes the layout's default: 1.06 for ``dtu_train`` and ``generic`` (CasMVSNet's
  value for DTU training and testing; our synthetic data writes cams for it), 1.0 (the cam's own interval,
  which BlendedMVS computes for its own hypothesis count) for ``blendedmvs``.
- DTU GT (``depth_source``): ``"raw"`` reads ``Depths_raw`` (1600x1200), keeps every second pixel (what
  cv2.resize INTER_NEAREST at fx=fy=0.5 picks) and centre-crops to the image (offsets (80, 44) for 640x512),
  as CasMVSNet trains; ``"quarter"`` reads the 160x128 ``Depths`` maps: stage 1 GT directly, stages 2 and 3
  by nearest upsampling, a blockier target than ``"raw"``; ``"auto"`` uses ``Depths_raw`` when it exists.
- ``rescale_depth_min`` (default None, units unchanged): rescale each scene so the smallest reference
  ``depth_min`` equals this value (BlendedMVS loaders use 100); extrinsic translations, depth ranges and GT
  depths are multiplied by the same factor, so geometry stays consistent. Off by default so predictions and
  fused clouds stay in the dataset's own units.

Bad data is reported when the dataset is opened: every problem found by cheap checks (folders, cam and pair
parsing, file existence, the size of one image and one depth header per scene) is collected and raised as one
:class:`DataError`; ``skip_bad=True`` drops the scenes and views concerned with a warning per scene instead.
``skip_bad=None`` (the default) reads the environment variable ``SDA_MVS_SKIP_BAD`` (:data:`SKIP_BAD_ENV`;
"1" = skip), so one setting reaches every command of both stages (the Makefile's ``SKIP_BAD=1``) and they
all see the same scenes, hence the same dataset fingerprint.
A reference view whose cam depth range is unusable (depth_min <= 0, interval <= 0, max <= min; BlendedMVS
has such cams) is always dropped as a reference with a warning. A GT map without one valid pixel (BlendedMVS
has empty renders) can only be seen when read: that sample is returned with an all-zero mask and a warning.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from common.errors import DataError
from common.io import (
    Camera,
    DepthFormat,
    PairEntry,
    read_cam,
    read_image,
    read_mask,
    read_pair,
    read_pfm,
    read_pfm_header,
)

DepthSource = Literal["auto", "raw", "quarter"]
DepthGrid = Literal["image", "halve_crop", "quarter"]
ResizeFilter = Literal["area", "linear"]
Key = tuple[str, int, tuple[int, ...], int]

STAGE_SCALES = {"stage1": 0.25, "stage2": 0.5, "stage3": 1.0}
SIZE_MULTIPLE = 32

DTU_SCANS = {
    "train": (2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53, 55, 57,
              58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91, 92, 93, 94, 95,
              96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113, 115, 116, 119, 120,
              121, 122, 123, 124, 125, 126, 127, 128),
    "val": (3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117),
    "test": (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118),
}  # fmt: skip
BLENDEDMVS_LISTS = {"train": "training_list.txt", "val": "validation_list.txt", None: "BlendedMVS_list.txt"}


# ------------------------------------------------------------------------------------------ layouts


@dataclass(frozen=True)
class SceneFiles:
    """One scene's files as found on disk (each folder listed once). Views and lights are ints.

    ``cams``/``depths``/``masks`` map view -> file, ``images`` (view, light) -> file; ``lights`` are the lights
    the scene offers; ``required`` the folders/files that must exist; ``depth_grid`` how the GT maps onto the
    image: ``"image"`` same pixels, ``"halve_crop"`` DTU raw (every second pixel, then a centre crop),
    ``"quarter"`` a quarter of the image size.
    """

    pair: Path
    cam_dir: Path
    cams: dict[int, Path]
    image_dir: Path
    images: dict[tuple[int, int], Path]
    lights: tuple[int, ...]
    depth_dir: Path
    depths: dict[int, Path]
    masks: dict[int, Path]
    depth_grid: DepthGrid
    mask_threshold: int
    required: tuple[Path, ...]


@dataclass(frozen=True)
class Layout:
    """A layout's path logic. ``cam_scale`` scales its cams' K rows 0, 1 to the image's own size;
    ``ships_depth``: every scene has GT; the patterns describe file names in error messages."""

    name: str
    looks_for: str
    detect: Callable[[Path], bool]
    list_scenes: Callable[[Path, str | None], list[str]]
    index_scene: Callable[[Path, str, DepthSource], SceneFiles]
    interval_scale: float
    cam_scale: float
    ships_depth: bool
    image_pattern: str
    depth_pattern: str


def _scan(folder: Path, pattern: str, key: Callable[[re.Match[str]], object]) -> dict:
    """Files in ``folder`` whose whole name matches ``pattern``, keyed by ``key(match)``; first name wins."""
    if not folder.is_dir():
        return {}
    regex = re.compile(pattern)
    found: dict = {}
    for name in sorted(p.name for p in folder.iterdir()):
        m = regex.fullmatch(name)
        if m:
            found.setdefault(key(m), folder / name)
    return found


def _view(m: re.Match[str]) -> int:
    return int(m[1])


def _read_list(path: Path) -> list[str]:
    """Scene names from a list file, one a line (blank lines ignored)."""
    try:
        return [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read scene list: {e}") from None


def _subdirs_with(root: Path, marker: str) -> list[str]:
    """Sorted names of ``root``'s subfolders that contain ``marker`` (a relative file path)."""
    return sorted(d.name for d in root.iterdir() if d.is_dir() and (d / marker).is_file())


# dtu_train ------------------------------------------------------------------------------------------


def _dtu_detect(root: Path) -> bool:
    return (root / "Cameras" / "pair.txt").is_file() and (root / "Rectified").is_dir()


def _dtu_scan_name(path: Path, lineno: int, entry: str) -> str:
    m = re.fullmatch(r"(?:scan)?(\d+)", entry)
    if not m:
        raise DataError(path, f"expected a DTU scan ('scan2' or '2'), found {entry!r}", lineno)
    return f"scan{int(m[1])}"


def _dtu_list_scenes(root: Path, list_name: str | None) -> list[str]:
    """lists/{name}.txt when present, else the official scans that exist under Rectified/; None: all there."""
    rectified = root / "Rectified"
    if not rectified.is_dir():
        raise DataError(rectified, "missing (the DTU training images)")
    on_disk = {int(m[1]) for d in rectified.iterdir() if (m := re.fullmatch(r"scan(\d+)_train", d.name))}
    if list_name is None:
        return [f"scan{n}" for n in sorted(on_disk)]
    list_file = root / "lists" / f"{list_name}.txt"
    if list_file.is_file():
        return [_dtu_scan_name(list_file, i + 1, e) for i, e in enumerate(_read_list(list_file))]
    if list_name not in DTU_SCANS:
        raise DataError(list_file, f"no such list, and {list_name!r} is not an official DTU list {list(DTU_SCANS)}")
    scans = [f"scan{n}" for n in DTU_SCANS[list_name] if n in on_disk]
    if not scans:
        raise DataError(root / "Rectified", f"none of the official DTU {list_name} scans is here (scan{{N}}_train)")
    return scans


def _dtu_index_scene(root: Path, scene: str, depth_source: DepthSource) -> SceneFiles:
    raw = depth_source == "raw" or (depth_source == "auto" and (root / "Depths_raw").is_dir())
    depth_dir = root / "Depths_raw" / scene if raw else root / "Depths" / f"{scene}_train"
    image_dir = root / "Rectified" / f"{scene}_train"
    cam_dir = root / "Cameras" / "train"
    images = _scan(image_dir, r"rect_(\d{3})_(\d+)_r5000\.png", lambda m: (int(m[1]) - 1, int(m[2])))
    return SceneFiles(
        pair=root / "Cameras" / "pair.txt",
        cam_dir=cam_dir,
        cams=_scan(cam_dir, r"(\d{8})_cam\.txt", _view),
        image_dir=image_dir,
        images=images,
        lights=tuple(sorted({light for _, light in images})),
        depth_dir=depth_dir,
        depths=_scan(depth_dir, r"depth_map_(\d{4})\.pfm", _view),
        masks=_scan(depth_dir, r"depth_visual_(\d{4})\.png", _view),
        depth_grid="halve_crop" if raw else "quarter",
        mask_threshold=10,
        required=(root / "Cameras" / "pair.txt", cam_dir, image_dir),
    )


# generic ------------------------------------------------------------------------------------------


def _generic_detect(root: Path) -> bool:
    return bool(_subdirs_with(root, "pair.txt"))


def _generic_list_scenes(root: Path, list_name: str | None) -> list[str]:
    """lists/{name}.txt when the lists folder exists; otherwise (or for None) every subfolder with a pair.txt."""
    lists = root / "lists"
    if list_name is None or not lists.is_dir():
        return _subdirs_with(root, "pair.txt")
    list_file = lists / f"{list_name}.txt"
    if not list_file.is_file():
        have = sorted(p.stem for p in lists.glob("*.txt"))
        raise DataError(list_file, f"no such scene list; {lists} holds {have}")
    return _read_list(list_file)


def _generic_image(m: re.Match[str]) -> tuple[int, int]:
    return int(m[1]), int(m[2]) if m[2] is not None else 0


def _generic_index_scene(root: Path, scene: str, depth_source: DepthSource) -> SceneFiles:
    folder = root / scene
    image_dir = folder / "images"
    if not image_dir.is_dir() and (folder / "images_post").is_dir():
        image_dir = folder / "images_post"
    images = _scan(image_dir, r"(\d{8})(?:_(\d+))?\.(?:png|jpg)", _generic_image)
    return SceneFiles(
        pair=folder / "pair.txt",
        cam_dir=folder / "cams",
        cams=_scan(folder / "cams", r"(\d{8})_cam\.txt", _view),
        image_dir=image_dir,
        images=images,
        lights=tuple(sorted({light for _, light in images})),
        depth_dir=folder / "depths",
        depths=_scan(folder / "depths", r"(\d{8})\.pfm", _view),
        masks=_scan(folder / "masks", r"(\d{8})\.png", _view),
        depth_grid="image",
        mask_threshold=127,
        required=(folder / "pair.txt", folder / "cams", image_dir),
    )


# blendedmvs ---------------------------------------------------------------------------------------


def _blended_detect(root: Path) -> bool:
    return any((root / s / "blended_images").is_dir() for s in _subdirs_with(root, "cams/pair.txt"))


def _blended_list_scenes(root: Path, list_name: str | None) -> list[str]:
    """training_list.txt / validation_list.txt; None: BlendedMVS_list.txt, else every scene folder."""
    if list_name not in BLENDEDMVS_LISTS:
        raise ValueError(f"BlendedMVS has the lists 'train', 'val' and None (all), not {list_name!r}")
    list_file = root / BLENDEDMVS_LISTS[list_name]
    if list_file.is_file():
        return _read_list(list_file)
    if list_name is None:
        return _subdirs_with(root, "cams/pair.txt")
    raise DataError(list_file, f"missing: the BlendedMVS {list_name} list")


def _blended_index_scene(root: Path, scene: str, depth_source: DepthSource) -> SceneFiles:
    folder = root / scene
    return SceneFiles(
        pair=folder / "cams" / "pair.txt",
        cam_dir=folder / "cams",
        cams=_scan(folder / "cams", r"(\d{8})_cam\.txt", _view),
        image_dir=folder / "blended_images",
        images=_scan(folder / "blended_images", r"(\d{8})\.jpg", lambda m: (int(m[1]), 0)),
        lights=(0,),
        depth_dir=folder / "rendered_depth_maps",
        depths=_scan(folder / "rendered_depth_maps", r"(\d{8})\.pfm", _view),
        masks={},
        depth_grid="image",
        mask_threshold=0,
        required=(folder / "cams" / "pair.txt", folder / "blended_images"),
    )


# In detection order: the most specific layout first.
LAYOUTS = {
    layout.name: layout
    for layout in (
        Layout(
            "dtu_train",
            "Cameras/pair.txt and Rectified/",
            _dtu_detect,
            _dtu_list_scenes,
            _dtu_index_scene,
            interval_scale=1.06,
            cam_scale=4.0,
            ships_depth=True,
            image_pattern="rect_{view+1:03d}_{light}_r5000.png",
            depth_pattern="depth_map_{view:04d}.pfm",
        ),
        Layout(
            "blendedmvs",
            "SCENE/blended_images/ and SCENE/cams/pair.txt",
            _blended_detect,
            _blended_list_scenes,
            _blended_index_scene,
            interval_scale=1.0,
            cam_scale=1.0,
            ships_depth=True,
            image_pattern="{view:08d}.jpg",
            depth_pattern="{view:08d}.pfm",
        ),
        Layout(
            "generic",
            "SCENE/pair.txt (with SCENE/cams/, SCENE/images/)",
            _generic_detect,
            _generic_list_scenes,
            _generic_index_scene,
            interval_scale=1.06,
            cam_scale=1.0,
            ships_depth=False,
            image_pattern="{view:08d}.{png,jpg} or {view:08d}_{light}.{png,jpg}",
            depth_pattern="{view:08d}.pfm",
        ),
    )
}


def detect_layout(root: str | Path) -> str:
    """The name of the layout under ``root`` (``dtu_train``, ``blendedmvs`` or ``generic``, tried in that order)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "dataset root is not a folder")
    for layout in LAYOUTS.values():
        if layout.detect(root):
            return layout.name
    looked = "; ".join(f"{layout.name}: {layout.looks_for}" for layout in LAYOUTS.values())
    raise DataError(root, f"no known MVS dataset layout here; looked for {looked}")


# ---------------------------------------------------------------------------------- small helpers


def nearest_valid_sizes(n: int) -> tuple[int, int]:
    """The multiples of 32 just below and just above ``n`` (at least 32)."""
    low = max(SIZE_MULTIPLE, n // SIZE_MULTIPLE * SIZE_MULTIPLE)
    return low, low if low >= n else low + SIZE_MULTIPLE


def _size_advice(width: int, height: int) -> str:
    (w0, w1), (h0, h1) = nearest_valid_sizes(width), nearest_valid_sizes(height)
    return f"{width}x{height} is not a multiple of {SIZE_MULTIPLE} in both dims; nearest valid: {w0}x{h0} or {w1}x{h1}"


def check_size(size: tuple[int, int]) -> tuple[int, int]:
    """Validate an input size (W, H): positive multiples of 32. Raises ValueError naming the nearest valid ones."""
    width, height = (int(v) for v in size)
    if width <= 0 or height <= 0 or width % SIZE_MULTIPLE or height % SIZE_MULTIPLE:
        raise ValueError(f"input size (W, H) = {_size_advice(width, height)}")
    return width, height


def depth_hypotheses(cam: Camera, num_depths: int, interval_scale: float) -> np.ndarray:
    """float32 (num_depths,): ``min + interval*interval_scale*k`` (interval cams) or linspace(min, max) (min/max)."""
    if cam.depth_interval is None:
        return np.linspace(cam.depth_min, cam.depth_max, num_depths).astype(np.float32)
    return (cam.depth_min + cam.depth_interval * interval_scale * np.arange(num_depths)).astype(np.float32)


def stage_projections(cams: Sequence[Camera]) -> dict[str, torch.Tensor]:
    """CasMVSNet ``proj_matrices``: per stage (V, 2, 4, 4) float32, [:, 0] extrinsic, [:, 1] = K in an identity,
    K scaled by the stage's factor (1/4, 1/2, 1) of the input size the cams are at."""
    out = {}
    for stage, s in STAGE_SCALES.items():
        mats = np.zeros((len(cams), 2, 4, 4))
        for i, cam in enumerate(cams):
            mats[i, 0] = cam.extrinsic
            mats[i, 1] = np.eye(4)
            mats[i, 1, :3, :3] = cam.scaled(s, s).intrinsic
        out[stage] = torch.from_numpy(mats.astype(np.float32))
    return out


def pick_sources(sources: Sequence[int], count: int) -> tuple[int, ...]:
    """The first ``count`` sources, padded by repeating the best (first) one when there are fewer."""
    chosen = list(sources[:count])
    return tuple(chosen + [chosen[0]] * (count - len(chosen)))


def _resize_image(image: np.ndarray, size: tuple[int, int], resize_filter: ResizeFilter) -> np.ndarray:
    h, w = image.shape[:2]
    if (w, h) == size:
        return image
    shrinking = size[0] < w or size[1] < h
    interp = cv2.INTER_AREA if resize_filter == "area" and shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, size, interpolation=interp)


def _resize_nearest(array: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if array.shape[1::-1] == size:
        return array
    return cv2.resize(array, size, interpolation=cv2.INTER_NEAREST)


def halve_and_crop(array: np.ndarray, width: int, height: int) -> np.ndarray:
    """DTU raw GT onto the image grid: every second pixel (cv2.resize INTER_NEAREST at fx=fy=0.5 picks
    exactly these), then a centre crop of (width, height) at offsets ((W/2 - width)//2, (H/2 - height)//2)."""
    half = array[::2, ::2]
    top, left = (half.shape[0] - height) // 2, (half.shape[1] - width) // 2
    return half[top : top + height, left : left + width]


def _depth_size_problem(grid: DepthGrid, depth_wh: tuple[int, int], image_wh: tuple[int, int]) -> str | None:
    """Why a GT map of ``depth_wh`` cannot belong to images of ``image_wh`` under ``grid``, or None."""
    (dw, dh), (w, h) = depth_wh, image_wh
    if grid == "halve_crop" and (dw // 2 < w or dh // 2 < h):
        return f"is {dw}x{dh}; halved it must cover the {w}x{h} images"
    if grid == "quarter" and (dw * 4, dh * 4) != (w, h):
        return f"is {dw}x{dh}, expected a quarter of the {w}x{h} images ({w // 4}x{h // 4})"
    if grid == "image" and (dw, dh) != (w, h):
        return f"is {dw}x{dh} but the images are {w}x{h}"
    return None


def _depth_range_problem(cam: Camera) -> str | None:
    """Why a reference camera's depth range cannot give hypotheses, or None."""
    if not cam.depth_min > 0:
        return f"depth_min {cam.depth_min} <= 0"
    if cam.depth_interval is not None and not cam.depth_interval > 0:
        return f"depth interval {cam.depth_interval} <= 0"
    if cam.depth_interval is None and not cam.depth_max > cam.depth_min:
        return f"depth_max {cam.depth_max} <= depth_min {cam.depth_min}"
    return None


def _rescaled(cam: Camera, factor: float) -> Camera:
    """The camera with scene units multiplied by ``factor`` (translation and depth fields; K unchanged)."""
    extrinsic = cam.extrinsic.copy()
    extrinsic[:3, 3] *= factor
    return replace(
        cam,
        extrinsic=extrinsic,
        depth_min=cam.depth_min * factor,
        depth_interval=None if cam.depth_interval is None else cam.depth_interval * factor,
        depth_max=None if cam.depth_max is None else cam.depth_max * factor,
    )


def _native_cam(cam: Camera, cam_scale: float) -> Camera:
    return cam if cam_scale == 1.0 else cam.scaled(cam_scale, cam_scale)


def _lights_option(lights: str | int | Sequence[int]) -> str | tuple[int, ...]:
    """``"all"`` or a tuple of light ids."""
    if isinstance(lights, str):
        if lights != "all":
            raise ValueError(f"lights must be 'all', an int or a list of ints, not {lights!r}")
        return lights
    return (int(lights),) if np.ndim(lights) == 0 else tuple(int(light) for light in lights)


def _parse_unit(unit: str) -> tuple[str, int]:
    scene, _, ref = unit.rpartition("/")
    if not scene or not ref.isdigit():
        raise ValueError(f"unit id {unit!r} is not 'scene/%08d'")
    return scene, int(ref)


# ------------------------------------------------------------------------------------ open checks


@dataclass(frozen=True)
class _Options:
    num_views: int
    size: tuple[int, int] | None
    num_depths: int
    interval_scale: float
    lights: str | tuple[int, ...]
    load_depth: bool
    depth_format: DepthFormat
    resize_filter: ResizeFilter
    rescale_depth_min: float | None
    depth_source: DepthSource


@dataclass(frozen=True)
class _Problem:
    """A problem found at open. ``view`` None: the whole scene; ``reference_only``: the view can still be a
    source; ``fatal`` False: a known data quirk, always dropped with a warning."""

    scene: str
    error: DataError
    view: int | None = None
    reference_only: bool = False
    fatal: bool = True


@dataclass(frozen=True)
class _Scene:
    """A checked scene: cams at the native image size (rescaled), usable refs -> usable sources (pair order)."""

    name: str
    files: SceneFiles
    lights: tuple[int, ...]
    native_size: tuple[int, int]
    cams: dict[int, Camera]
    pairs: dict[int, tuple[int, ...]]
    depth_factor: float


def _requested_lights(files: SceneFiles, lights: str | tuple[int, ...]) -> tuple[int, ...] | str:
    """The lights to read in this scene, or why they are not available."""
    if lights == "all":
        return files.lights if files.lights else f"no images in {files.image_dir}"
    missing = [light for light in lights if light not in files.lights]
    if missing:
        return f"light(s) {missing} not available (this scene has {list(files.lights)})"
    return lights


def _check_scene(
    layout: Layout,
    scene: str,
    files: SceneFiles,
    opts: _Options,
    expects_depth: bool,
    cam_cache: dict[Path, Camera | DataError],
) -> tuple[_Scene | None, list[_Problem]]:
    """Cheap checks of one scene; returns the scene with its bad views dropped (None if unusable) and problems."""
    absent = [_Problem(scene, DataError(p, "missing")) for p in files.required if not p.exists()]
    if expects_depth and not files.depth_dir.is_dir():
        absent.append(_Problem(scene, DataError(files.depth_dir, "missing GT depth folder")))
    if absent:
        return None, absent
    try:
        entries = read_pair(files.pair)
    except DataError as e:
        return None, [_Problem(scene, e)]
    if not any(e.sources for e in entries):
        return None, [_Problem(scene, DataError(files.pair, "lists no view with source views"))]
    lights = _requested_lights(files, opts.lights)
    if isinstance(lights, str):
        return None, [_Problem(scene, DataError(files.image_dir, lights))]

    problems: list[_Problem] = []
    cams: dict[int, Camera] = {}
    for view in sorted({e.ref for e in entries} | {s for e in entries for s in e.sources}):
        problems += _check_view(layout, scene, files, view, lights, opts, cams, cam_cache)
    refs = [e for e in entries if e.sources]
    for e in refs:
        if expects_depth and e.ref not in files.depths:
            what = f"no GT depth ({layout.depth_pattern}) for view {e.ref}"
            problems.append(_Problem(scene, DataError(files.depth_dir, what), e.ref, reference_only=True))
        why = _depth_range_problem(cams[e.ref]) if e.ref in cams else None
        if why is not None:
            what = f"unusable depth range for a reference view: {why}"
            problems.append(_Problem(scene, DataError(files.cams[e.ref], what), e.ref, True, fatal=False))
    pairs = _usable_pairs(entries, problems)
    if not pairs:
        return None, problems

    native, size_problem = _native_size(files.images[(next(iter(pairs)), lights[0])], opts.size)
    if size_problem is not None:
        return None, [*problems, _Problem(scene, size_problem)]
    depth_problem = _depth_header_problem(files, pairs, native) if expects_depth else None
    if depth_problem is not None:
        return None, [*problems, _Problem(scene, depth_problem)]

    factor = 1.0
    if opts.rescale_depth_min is not None:
        factor = opts.rescale_depth_min / min(cams[ref].depth_min for ref in pairs)
        cams = {v: _rescaled(c, factor) for v, c in cams.items()}
    return _Scene(scene, files, lights, native, cams, pairs, factor), problems


def _check_view(
    layout: Layout,
    scene: str,
    files: SceneFiles,
    view: int,
    lights: tuple[int, ...],
    opts: _Options,
    cams: dict[int, Camera],
    cam_cache: dict[Path, Camera | DataError],
) -> list[_Problem]:
    """Cam parse and image existence of one view named in pair.txt; a parsed cam goes into ``cams``."""
    problems = []
    if view not in files.cams:
        problems.append(
            _Problem(scene, DataError(files.cam_dir, f"no cam file ({view:08d}_cam.txt) for view {view}"), view)
        )
    else:
        path = files.cams[view]
        if path not in cam_cache:
            try:
                cam_cache[path] = _native_cam(read_cam(path, opts.depth_format), layout.cam_scale)
            except DataError as e:
                cam_cache[path] = e
        cam = cam_cache[path]
        if isinstance(cam, DataError):
            problems.append(_Problem(scene, cam, view))
        else:
            cams[view] = cam
    missing = [light for light in lights if (view, light) not in files.images]
    if missing:
        what = f"no image ({layout.image_pattern}) for view {view}, light(s) {missing}"
        problems.append(_Problem(scene, DataError(files.image_dir, what), view))
    return problems


def _usable_pairs(entries: list[PairEntry], problems: list[_Problem]) -> dict[int, tuple[int, ...]]:
    """Refs -> sources without the views that problems rule out; refs left with no source are dropped."""
    bad_views = {p.view for p in problems if not p.reference_only}
    bad_refs = bad_views | {p.view for p in problems if p.reference_only}
    pairs = {}
    for e in entries:
        sources = tuple(s for s in e.sources if s not in bad_views)
        if e.ref not in bad_refs and sources:
            pairs[e.ref] = sources
    return pairs


def _native_size(path: Path, size: tuple[int, int] | None) -> tuple[tuple[int, int], DataError | None]:
    """The scene's image size (W, H) from one of its images, and a problem when it is unreadable or, with
    ``size=None``, not usable as the input size."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        return (0, 0), DataError(path, "cannot read image (missing, empty or not an image)")
    native = (image.shape[1], image.shape[0])
    if size is None and (native[0] % SIZE_MULTIPLE or native[1] % SIZE_MULTIPLE):
        return native, DataError(path, f"image size {_size_advice(*native)}; pass size=(W, H)")
    return native, None


def _depth_header_problem(
    files: SceneFiles, pairs: dict[int, tuple[int, ...]], native: tuple[int, int]
) -> DataError | None:
    """Checks the PFM header of one reference view's GT against the image size."""
    path = files.depths[next(iter(pairs))]
    try:
        why = _depth_size_problem(files.depth_grid, read_pfm_header(path)[1::-1], native)
    except DataError as e:
        return e
    return None if why is None else DataError(path, why)


def _report(root: Path, problems: list[_Problem], skip_bad: bool) -> None:
    """Raise one DataError listing every fatal problem (unless ``skip_bad``); warn per scene about drops."""
    fatal = [p for p in problems if p.fatal]
    if fatal and not skip_bad:
        scenes = sorted({p.scene for p in fatal})
        lines = "\n".join(f"  [{p.scene}] {p.error}" for p in fatal)
        raise DataError(
            root,
            f"{len(fatal)} problem(s) in {len(scenes)} scene(s) (SDA_MVS_SKIP_BAD=1, make SKIP_BAD=1, drops them with a warning):\n{lines}",
        )
    for scene in dict.fromkeys(p.scene for p in problems):
        lines = "\n".join(f"  {p.error} -> {_consequence(p)}" for p in problems if p.scene == scene)
        warnings.warn(f"{root}: scene {scene}:\n{lines}", stacklevel=4)


def _consequence(problem: _Problem) -> str:
    if problem.view is None:
        return "scene dropped"
    return f"view {problem.view} dropped" + (" as a reference" if problem.reference_only else "")


# ------------------------------------------------------------------------------------------ dataset


SKIP_BAD_ENV = "SDA_MVS_SKIP_BAD"


def skip_bad_from_env() -> bool:
    """``SDA_MVS_SKIP_BAD``: unset, "" or "0" = refuse bad data, "1" = drop it with a warning; ValueError else."""
    value = os.environ.get(SKIP_BAD_ENV, "").strip()
    if value not in ("", "0", "1"):
        raise ValueError(f"{SKIP_BAD_ENV} must be 0 or 1, got {value!r}")
    return value == "1"


class MVSDataset(Dataset):
    """Multi-view samples (reference + sources) from a DTU-train, generic or BlendedMVS folder.

    root: the dataset folder. list_name: "train" | "val" | "test" | None (every scene). layout: "auto" or a
    name in :data:`LAYOUTS`. num_views: reference + sources per sample (>= 2). size: input (W, H), multiples of
    32, or None for each scene's own image size. num_depths: hypotheses in ``depth_values``. interval_scale:
    None = the layout's default (1.06 DTU train, 1.0 elsewhere). lights: "all", one light or a list.
    load_depth: read GT when the layout has it. skip_bad: drop bad scenes/views with a warning instead of
    raising (None: :func:`skip_bad_from_env`). depth_format: "interval" | "min_max" (second cam depth field,
    see :func:`common.io.read_cam`).
    units: restrict to these unit ids ("scene/%08d"). depth_source: DTU train GT, "auto" | "raw" | "quarter".
    resize_filter: "area" | "linear". rescale_depth_min: None, or per-scene rescaling (module doc).
    Per-scene metadata (cams, pair) is read when the dataset is opened; images and GT in ``__getitem__``.
    """

    def __init__(
        self,
        root: str | Path,
        list_name: str | None = "train",
        layout: str = "auto",
        num_views: int = 3,
        size: tuple[int, int] | None = None,
        num_depths: int = 192,
        interval_scale: float | None = None,
        lights: str | int | Sequence[int] = "all",
        load_depth: bool = True,
        skip_bad: bool | None = None,
        depth_format: DepthFormat = "interval",
        units: Iterable[str] | None = None,
        depth_source: DepthSource = "auto",
        resize_filter: ResizeFilter = "area",
        rescale_depth_min: float | None = None,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(self.root, "dataset root is not a folder")
        name = detect_layout(self.root) if layout == "auto" else layout
        if name not in LAYOUTS:
            raise ValueError(f"unknown layout {name!r}; known: {list(LAYOUTS)}")
        if num_views < 2 or num_depths < 2:
            raise ValueError(f"need num_views >= 2 and num_depths >= 2, got {num_views} and {num_depths}")
        if depth_source != "auto" and name != "dtu_train":
            raise ValueError(f"depth_source={depth_source!r} applies to the dtu_train layout only, not {name}")
        self._layout = LAYOUTS[name]
        self._opts = _Options(
            num_views=num_views,
            size=None if size is None else check_size(size),
            num_depths=num_depths,
            interval_scale=self._layout.interval_scale if interval_scale is None else float(interval_scale),
            lights=_lights_option(lights),
            load_depth=load_depth,
            depth_format=depth_format,
            resize_filter=resize_filter,
            rescale_depth_min=rescale_depth_min,
            depth_source=depth_source,
        )
        wanted = None if units is None else sorted(set(units))
        scenes = self._layout.list_scenes(self.root, list_name)
        if wanted is not None:
            named = {_parse_unit(u)[0] for u in wanted}
            if named - set(scenes):
                raise ValueError(f"units name scenes not in this dataset's list: {sorted(named - set(scenes))[:10]}")
            scenes = [s for s in scenes if s in named]
        skip_bad = skip_bad_from_env() if skip_bad is None else skip_bad
        self._scenes, self.has_depth = self._open_scenes(scenes, skip_bad)
        self.keys: list[Key] = [
            (scene.name, ref, pick_sources(sources, num_views - 1), light)
            for scene in self._scenes.values()
            for ref, sources in scene.pairs.items()
            for light in scene.lights
        ]
        if wanted is not None:
            self.keys = self._restricted(wanted, dropped_ok=skip_bad)
        if not self.keys:
            raise DataError(self.root, f"no samples (layout {name}, list {list_name!r})")

    def _open_scenes(self, scenes: list[str], skip_bad: bool) -> tuple[dict[str, _Scene], bool]:
        """Index and check every scene; returns the usable ones and whether their samples carry GT."""
        files = {scene: self._layout.index_scene(self.root, scene, self._opts.depth_source) for scene in scenes}
        expects_depth = self._opts.load_depth and (
            self._layout.ships_depth or any(f.depth_dir.is_dir() for f in files.values())
        )
        problems: list[_Problem] = []
        checked: dict[str, _Scene] = {}
        cam_cache: dict[Path, Camera | DataError] = {}
        for scene, scene_files in files.items():
            meta, found = _check_scene(self._layout, scene, scene_files, self._opts, expects_depth, cam_cache)
            problems += found
            if meta is not None:
                checked[scene] = meta
        _report(self.root, problems, skip_bad)
        return checked, expects_depth

    def _restricted(self, unit_ids: Iterable[str], dropped_ok: bool = False) -> list[Key]:
        """The keys of these units. A unit with no sample here is a ValueError, or (``dropped_ok``, for
        units dropped as bad with ``skip_bad``) a warning."""
        wanted = {_parse_unit(u) for u in unit_ids}
        unknown = sorted(f"{s}/{r:08d}" for s, r in wanted - {(k[0], k[1]) for k in self.keys})
        if unknown and not dropped_ok:
            raise ValueError(f"{len(unknown)} unit id(s) name no sample of {self.root}: {unknown[:10]}")
        if unknown:
            warnings.warn(f"{self.root}: {len(unknown)} requested unit(s) have no sample: {unknown[:10]}", stacklevel=3)
        return [k for k in self.keys if (k[0], k[1]) in wanted]

    # ------------------------------------------------------------------------------------------ queries

    @property
    def layout(self) -> str:
        """The layout's name."""
        return self._layout.name

    @property
    def scenes(self) -> list[str]:
        """Scenes with at least one sample, in list order."""
        return list(dict.fromkeys(k[0] for k in self.keys))

    def __len__(self) -> int:
        return len(self.keys)

    def units(self) -> list[str]:
        """Sorted unique unit ids ``"scene/%08d"`` (one per (scene, reference view), all lights)."""
        return sorted({f"{scene}/{ref:08d}" for scene, ref, _, _ in self.keys})

    def subset(self, unit_ids: Iterable[str]) -> MVSDataset:
        """The same dataset (same config, shared metadata) restricted to these unit ids."""
        out = copy.copy(self)
        out.keys = self._restricted(unit_ids)
        return out

    def fingerprint(self) -> str:
        """sha256 hex over the layout name and, per scene, the sorted (ref, pair.txt sources) of its samples
        and its light ids: identifies the sample set, whatever the size or number of views."""
        refs: dict[str, set[int]] = {}
        for scene, ref, _, _ in self.keys:
            refs.setdefault(scene, set()).add(ref)
        content = [
            [scene, list(self._scenes[scene].lights), [[r, list(self._scenes[scene].pairs[r])] for r in sorted(rs)]]
            for scene, rs in sorted(refs.items())
        ]
        return hashlib.sha256(json.dumps([self.layout, content]).encode()).hexdigest()

    def input_size(self, scene: str) -> tuple[int, int]:
        """The (W, H) the scene's samples come at: ``size``, or the scene's own image size."""
        return self._opts.size or self._scenes[scene].native_size

    def camera(self, scene: str, view: int) -> Camera:
        """The view's camera at the input size (K scaled from the image's own size; rescaled units)."""
        meta = self._scenes[scene]
        (w, h), (w0, h0) = self.input_size(scene), meta.native_size
        return meta.cams[view].scaled(w / w0, h / h0)

    def image_path(self, scene: str, view: int, light: int) -> Path:
        """The image file of (scene, view, light)."""
        return self._scenes[scene].files.images[(view, light)]

    # ------------------------------------------------------------------------------------------ samples

    def __getitem__(self, index: int) -> dict:
        scene, ref, sources, light = self.keys[index]
        views = (ref, *sources)
        size = self.input_size(scene)
        imgs = np.stack([self._image(scene, v, light, size) for v in views]).transpose(0, 3, 1, 2)
        cams = [self.camera(scene, v) for v in views]
        sample = {
            "imgs": torch.from_numpy(np.ascontiguousarray(imgs)),
            "proj_matrices": stage_projections(cams),
            "depth_values": torch.from_numpy(
                depth_hypotheses(cams[0], self._opts.num_depths, self._opts.interval_scale)
            ),
            "scene": scene,
            "ref_view": ref,
            "src_views": torch.tensor(sources, dtype=torch.int64),
            "light": light,
            "unit_id": f"{scene}/{ref:08d}",
        }
        if self.has_depth:
            sample["depth"], sample["mask"] = self._ground_truth(scene, ref, size)
        return sample

    def _image(self, scene: str, view: int, light: int, size: tuple[int, int]) -> np.ndarray:
        """(H, W, 3) float32 in [0, 1] at the input size."""
        meta = self._scenes[scene]
        path = meta.files.images[(view, light)]
        image = read_image(path)
        if image.shape[1::-1] != meta.native_size:
            w, h = meta.native_size
            raise DataError(path, f"is {image.shape[1]}x{image.shape[0]} but scene {scene}'s images are {w}x{h}")
        return _resize_image(image, size, self._opts.resize_filter)

    def _ground_truth(
        self, scene: str, ref: int, size: tuple[int, int]
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Per-stage GT depth (scene units, rescaled) and 0/1 mask, nearest-resized to the stage sizes."""
        meta = self._scenes[scene]
        files = meta.files
        path = files.depths[ref]
        depth = read_pfm(path)
        valid = np.isfinite(depth) & (depth > 0)
        if ref in files.masks:
            mask = read_mask(files.masks[ref], files.mask_threshold)
            if mask.shape != depth.shape:
                raise DataError(
                    files.masks[ref], f"is {mask.shape[::-1]} (WxH) but its depth map is {depth.shape[::-1]}"
                )
            valid &= mask
        why = _depth_size_problem(files.depth_grid, depth.shape[::-1], meta.native_size)
        if why is not None:
            raise DataError(path, why)
        depth = np.where(valid, depth * meta.depth_factor, 0.0).astype(np.float32)
        if files.depth_grid == "halve_crop":
            depth, valid = (halve_and_crop(a, *meta.native_size) for a in (depth, valid))
        if not valid.any():
            warnings.warn(
                f"{path}: no valid GT depth pixel; sample {scene}/{ref:08d} gets an all-zero mask", stacklevel=2
            )
        depths, masks = {}, {}
        for stage, s in STAGE_SCALES.items():
            stage_size = (int(size[0] * s), int(size[1] * s))
            depths[stage] = torch.from_numpy(np.ascontiguousarray(_resize_nearest(depth, stage_size)))
            masks[stage] = torch.from_numpy(_resize_nearest(valid.astype(np.float32), stage_size))
        return depths, masks
