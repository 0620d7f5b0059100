"""The on-disk layouts of a synthetic dataset (``generic``, ``dtu`` and ``blendedmvs``, see :mod:`common.sources.synth`)
and the byte-stable ``.npz`` writer.

Every file is written atomically (temp + rename) by :mod:`common.data.io`; file names use 8-digit view ids
(``generic``), DTU's own patterns (``dtu``: ``rect_{vid+1:03d}``, ``depth_map_{vid:04d}``) or the BlendedMVS
low-res release's (``blendedmvs``: ``{PID}/blended_images/{vid:08d}.jpg``, ``cams/``, ``rendered_depth_maps/``,
``training_list.txt`` / ``validation_list.txt``; one image per view, so one light).
"""

from __future__ import annotations

import io as _io
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Protocol

import cv2
import numpy as np

from common.data.io import (
    Camera,
    PairEntry,
    atomic_path,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
    write_text_atomic,
)
from common.data.view_selection import NUM_DEPTHS
from common.sources.synth.config import SynthLayout
from common.sources.synth.render import ViewRender
from common.sources.synth.rig import DepthRange, Rig


class LayoutWriter(Protocol):
    """Where and how one layout writes a scene's views, its GT folder and the rig's cams and pairs."""

    needs_raw: bool

    def scene_name(self, index: int) -> str: ...
    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None: ...
    def gt_dir(self, index: int) -> Path: ...
    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None: ...
    def write_lists(self, lists: dict[str, list[int]]) -> None: ...


def _write_list_files(out: Path, lists: dict[str, list[int]], name_of: Callable[[int], str]) -> None:
    """``out/lists/{train,val,test}.txt``: one scene name per line (the generic and DTU layouts' lists)."""
    for name, indices in lists.items():
        write_text_atomic(out / "lists" / f"{name}.txt", "".join(f"{name_of(i)}\n" for i in indices))


def _mask_png(depth: np.ndarray) -> np.ndarray:
    return np.where(depth > 0, 255, 0).astype(np.uint8)


def _camera(rig: Rig, view: int, depth_range: DepthRange, four_fields: bool) -> Camera:
    if four_fields:
        return Camera(rig.extrinsics[view], rig.intrinsic, depth_range.minimum, depth_range.interval, NUM_DEPTHS,
                      depth_range.maximum)  # fmt: skip
    return Camera(rig.extrinsics[view], rig.intrinsic, depth_range.minimum, depth_range.interval)


@dataclass(frozen=True)
class GenericWriter:
    """The per-scene layout (see the module docstring)."""

    out: Path
    needs_raw: ClassVar[bool] = False

    def scene_name(self, index: int) -> str:
        return f"scene{index:03d}"

    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None:
        root = self.out / self.scene_name(index)
        for light, image in enumerate(render.images):
            write_image(root / "images" / f"{view:08d}_{light}.png", image)
        write_pfm(root / "depths" / f"{view:08d}.pfm", render.depth)
        write_image(root / "masks" / f"{view:08d}.png", _mask_png(render.depth))

    def gt_dir(self, index: int) -> Path:
        return self.out / self.scene_name(index) / "gt"

    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None:
        for index in range(scenes):
            root = self.out / self.scene_name(index)
            write_pair(root / "pair.txt", pairs)
            for view in range(len(rig)):
                write_cam(root / "cams" / f"{view:08d}_cam.txt", _camera(rig, view, depth_range, True))

    def write_lists(self, lists: dict[str, list[int]]) -> None:
        _write_list_files(self.out, lists, self.scene_name)


@dataclass(frozen=True)
class DtuWriter:
    """The DTU training layout (see the module docstring)."""

    out: Path
    needs_raw: ClassVar[bool] = True

    def scene_name(self, index: int) -> str:
        return f"scan{index + 1}"

    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None:
        assert raw is not None
        scan = self.scene_name(index)
        for light, image in enumerate(render.images):
            write_image(self.out / "Rectified" / f"{scan}_train" / f"rect_{view + 1:03d}_{light}_r5000.png", image)
        h, w = render.depth.shape
        quarter = cv2.resize(render.depth, (w // 4, h // 4), interpolation=cv2.INTER_NEAREST)
        for folder, depth in ((self.out / "Depths" / f"{scan}_train", quarter), (self.out / "Depths_raw" / scan, raw)):
            write_pfm(folder / f"depth_map_{view:04d}.pfm", depth.astype(np.float32))
            write_image(folder / f"depth_visual_{view:04d}.png", _mask_png(depth))

    def gt_dir(self, index: int) -> Path:
        return self.out / f"{self.scene_name(index)}_gt"

    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None:
        write_pair(self.out / "Cameras" / "pair.txt", pairs)
        for view in range(len(rig)):
            cam = _camera(rig, view, depth_range, False).scaled(0.25, 0.25)
            write_cam(self.out / "Cameras" / "train" / f"{view:08d}_cam.txt", cam)

    def write_lists(self, lists: dict[str, list[int]]) -> None:
        _write_list_files(self.out, lists, self.scene_name)


BLENDEDMVS_PID_BASE = 0x5A0000000000000000000000  # scene names: 24 hex digits, as the release's PIDs


@dataclass(frozen=True)
class BlendedMvsWriter:
    """The BlendedMVS low-res layout (see the module docstring): per scene ``blended_images/`` (JPEG, light 0
    only), ``cams/{vid:08d}_cam.txt`` (four-field depth line) with ``cams/pair.txt``, ``rendered_depth_maps/``."""

    out: Path
    needs_raw: ClassVar[bool] = False

    def scene_name(self, index: int) -> str:
        return f"{BLENDEDMVS_PID_BASE + index:024x}"

    def write_view(self, index: int, view: int, render: ViewRender, raw: np.ndarray | None) -> None:
        root = self.out / self.scene_name(index)
        write_image(root / "blended_images" / f"{view:08d}.jpg", render.images[0])
        write_pfm(root / "rendered_depth_maps" / f"{view:08d}.pfm", render.depth)

    def gt_dir(self, index: int) -> Path:
        return self.out / self.scene_name(index) / "gt"

    def write_rig(self, rig: Rig, depth_range: DepthRange, pairs: list[PairEntry], scenes: int) -> None:
        for index in range(scenes):
            root = self.out / self.scene_name(index)
            write_pair(root / "cams" / "pair.txt", pairs)
            for view in range(len(rig)):
                write_cam(root / "cams" / f"{view:08d}_cam.txt", _camera(rig, view, depth_range, True))

    def write_lists(self, lists: dict[str, list[int]]) -> None:
        """training_list.txt (train) and validation_list.txt (val and test: the release has no test list,
        and its validation list is what is predicted and evaluated)."""
        for file, names in (("training_list.txt", ("train",)), ("validation_list.txt", ("val", "test"))):
            scenes = [self.scene_name(i) for name in names for i in lists.get(name, [])]
            write_text_atomic(self.out / file, "".join(f"{scene}\n" for scene in scenes))


def writer_for(out: Path, layout: SynthLayout) -> LayoutWriter:
    """The writer of ``layout`` into ``out``."""
    return {"generic": GenericWriter, "dtu": DtuWriter, "blendedmvs": BlendedMvsWriter}[layout](out)


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """Write arrays as an ``.npz`` (deflated members; np.load reads it) with fixed member timestamps, so
    reruns are byte-identical (np.savez stamps the current time)."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as zf:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            buf = _io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(array), allow_pickle=False)
            zf.writestr(info, buf.getvalue())
