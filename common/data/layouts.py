"""The on-disk MVS dataset layouts: where each keeps its scenes' files, how it is recognised and listed.

- ``dtu_train``: the MVSNet DTU training release (``Cameras/``, ``Rectified/``, ``Depths/``, ``Depths_raw/``).
- ``generic``: one folder per scene with ``pair.txt``, ``cams/`` and ``images/`` (or ``images_post/``),
  optional ``depths/`` and ``masks/``; reads DTU test, Tanks and Temples, colmap2mvsnet output and ours.
- ``blendedmvs``: the BlendedMVS low-res release (``{PID}/blended_images``, ``cams``, ``rendered_depth_maps``).

:func:`detect_layout` tries them in that order; :data:`LAYOUTS` maps a name to its :class:`DatasetLayout`,
whose ``index_scene`` lists one scene's files (:class:`SceneFiles`) without reading any. Views and lights
are ints; a view's files are found by pattern (first name in sorted order wins).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from common.errors import DataError

DepthSource = Literal["auto", "raw", "quarter"]
DepthGrid = Literal["image", "halve_crop", "quarter"]

DTU_SCANS = {
    "train": (2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53, 55, 57,
              58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91, 92, 93, 94, 95,
              96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113, 115, 116, 119, 120,
              121, 122, 123, 124, 125, 126, 127, 128),
    "val": (3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117),
    "test": (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118),
}  # fmt: skip
BLENDEDMVS_LISTS = {"train": "training_list.txt", "val": "validation_list.txt", None: "BlendedMVS_list.txt"}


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
class DatasetLayout:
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
        DatasetLayout(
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
        DatasetLayout(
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
        DatasetLayout(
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
