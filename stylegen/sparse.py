"""Sparse 3D points per scene from COLMAP with the dataset's known cameras, cached as one .npz per scene.

SIFT features (CPU by default), exhaustive or pair.txt-guided matching, then triangulation with the cam
files' intrinsics and world->camera poses held fixed. The COLMAP work runs in a child process
(``stylegen/_colmap_worker.py``, the only importer of pycolmap; see its docstring for why); this module does
the checking, caching and conversion and never imports pycolmap.

Conventions: pixel coordinates have pixel centres at integer coordinates (the top-left pixel's centre is
(0, 0), as in MVSNet/OpenCV K); COLMAP's are 0.5 larger, which is converted here in both directions (the
principal point gets +0.5 going in, keypoints -0.5 coming out). World units are the cam files' (mm on DTU).
Observations are at the images' own size; for an image resized by s, ``u' = s * u`` (as ``Camera.scaled``).

The ``stylegen sparse`` command (:func:`build_sparse`): per scene of the list, the points from one light's
images at their own size and the cameras at that size (:func:`load_or_build`), cached as
``SPARSE_DIR/{scene}.npz``; :func:`sparse_table` reports them.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from tqdm import tqdm

from common.data.io import Camera, PairEntry, atomic_path
from common.errors import DataError
from common.options import Layout
from common.runtime.hashing import file_sha256
from common.settings import declared, setting
from stylegen.options import open_dataset, scene_views

_WORKER = Path(__file__).with_name("_colmap_worker.py")
_FEW_VIEWS = 5  # up to this many views, two-view tracks are kept by default (COLMAP drops them otherwise)
_CACHE_VERSION = 1
_ARRAYS = ("xyz", "error", "obs_point", "obs_view", "obs_uv", "image_size")


@dataclass(frozen=True)
class SparseOptions:
    """COLMAP settings for one scene.

    max_image_size: SIFT runs on images downscaled to this longest side (px; -1: full size); keypoints are
    returned at the full size. max_num_features: SIFT features per image. pair_guided: match each view only
    with its pair.txt sources (``pairs`` must be given) instead of every other view. min_angle_deg: smallest
    triangulation angle (degrees) for creating and for keeping a point. ignore_two_view_tracks: drop points
    seen in only two views; None drops them only for scenes of more than 5 views. seed: COLMAP's RANSAC and
    triangulation seed. num_threads: COLMAP threads (-1: all cores); with 1 a rerun reproduces the result
    exactly, with more the order in which pairs finish matching varies and so do the points, slightly (on 2
    busy cores one thread was also the faster). device: "cpu", "cuda" or "auto" for SIFT and matching.
    """

    max_image_size: int = setting(1600, "SIFT on images downscaled to this longest side (-1: full size).", min=-1)
    max_num_features: int = setting(8192, "SIFT features per image.", min=1)
    pair_guided: bool = setting(False, "Match each view with its pair.txt sources only (default: every view pair).")
    min_angle_deg: float = setting(1.5, "Smallest triangulation angle, degrees.", min=0.0)
    ignore_two_view_tracks: bool | None = setting(
        None, "Drop points seen in only two views (default: for scenes of more than 5 views)."
    )
    seed: int = setting(0, "COLMAP's RANSAC and triangulation seed.", min=0)
    num_threads: int = setting(1, "COLMAP threads (-1: all cores; 1 reproduces a rerun exactly).", min=-1)
    device: Literal["cpu", "cuda", "auto"] = setting("cpu", "SIFT and matching on cpu, cuda or auto.")


@dataclass(frozen=True)
class SparseSettings(SparseOptions):
    """`stylegen sparse`'s settings: the COLMAP settings of every scene, and which images it sees: the scene
    list ``list_name`` and the light ``light`` (one image per view), read with ``layout``."""

    list_name: str = setting("train", "Scene list of --data ('all': every scene).", flag="--list")
    light: int = setting(0, "The light whose images COLMAP sees (one per view).", min=0)
    layout: Layout = setting("auto", "Layout of --data (auto: detected).")

    def colmap(self) -> SparseOptions:
        """The COLMAP part (what each scene's cache is keyed by)."""
        return SparseOptions(**{name: getattr(self, name) for name in declared(SparseOptions)})


@dataclass(frozen=True)
class SparseScene:
    """A scene's triangulated points and where each was observed, one observation per (point, view).

    xyz (P, 3) float64 world; error (P,) float32 mean reprojection error (px); obs_point (M,) int32 row of
    ``xyz``; obs_view (M,) int32 view id; obs_uv (M, 2) float32 pixel (u, v), pixel centres at integer
    coordinates; observations sorted by (point, view). image_size (W, H) of the images observed.
    """

    xyz: np.ndarray
    error: np.ndarray
    obs_point: np.ndarray
    obs_view: np.ndarray
    obs_uv: np.ndarray
    image_size: tuple[int, int]

    @classmethod
    def empty(cls, image_size: tuple[int, int]) -> SparseScene:
        return cls(
            np.zeros((0, 3)),
            np.zeros(0, np.float32),
            np.zeros(0, np.int32),
            np.zeros(0, np.int32),
            np.zeros((0, 2), np.float32),
            image_size,
        )

    @property
    def num_points(self) -> int:
        return len(self.xyz)

    def pairs(self, ref: int, src: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (P_rs, 2) in view ``ref`` and in view ``src`` of the points seen in both, by point index."""
        in_ref, in_src = self.obs_view == ref, self.obs_view == src
        _, i_ref, i_src = np.intersect1d(
            self.obs_point[in_ref], self.obs_point[in_src], assume_unique=True, return_indices=True
        )
        return self.obs_uv[in_ref][i_ref], self.obs_uv[in_src][i_src]

    def save(self, path: str | Path, inputs: str = "") -> None:
        """Write an uncompressed .npz atomically; ``inputs`` records what the scene was built from."""
        arrays = {name: np.asarray(getattr(self, name)) for name in _ARRAYS}
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, inputs=np.array(inputs), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> SparseScene:
        """Read a scene written by :meth:`save`; a malformed file raises DataError."""
        return _read_cache(Path(path))[0]


def triangulate_scene(
    images: Mapping[int, Path],
    cameras: Mapping[int, Camera],
    workdir: Path,
    pairs: Sequence[PairEntry] | None = None,
    options: SparseOptions = SparseOptions(),
    *,
    scene: str | None = None,
) -> SparseScene:
    """Run COLMAP on one scene: ``images`` (view id -> image, one light per view, all the same size),
    ``cameras`` (view id -> camera with K at the images' size), ``pairs`` (pair.txt entries, used when
    ``options.pair_guided``). Works in a temporary directory under ``workdir``, removed afterwards.

    Bad input raises DataError before COLMAP starts. A scene where nothing triangulates gives a warning
    naming ``scene`` and an empty SparseScene. A COLMAP failure raises RuntimeError with its output.
    """
    views = _check_views(images, cameras)
    label = scene if scene is not None else str(Path(images[views[0]]).parent)
    image_size = _common_image_size(images, views)
    for v in views:
        _check_intrinsic(images[v], cameras[v].intrinsic, image_size)
    match_pairs = _match_pairs(views, pairs, options)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    safe_label = re.sub(r"[^\w.-]", "_", label)
    with tempfile.TemporaryDirectory(prefix=f"sparse-{safe_label}-", dir=workdir) as tmp:
        names = _stage_images(images, views, Path(tmp) / "images")
        request = _worker_request(Path(tmp), names, cameras, match_pairs, options)
        raw = _run_worker(request, Path(tmp), label)
    result = _scene_from_tracks(raw, views, cameras, image_size)
    if result.num_points == 0:
        keypoints = raw["keypoints"]
        warnings.warn(
            f"scene {label}: nothing triangulated (SIFT keypoints per view {keypoints.min()}..{keypoints.max()}, "
            f"{int(raw['verified_pairs'])} verified image pairs); its sparse point set is empty",
            stacklevel=2,
        )
    return result


def load_or_build(
    cache_path: str | Path,
    images: Mapping[int, Path],
    cameras: Mapping[int, Camera],
    workdir: Path,
    pairs: Sequence[PairEntry] | None = None,
    options: SparseOptions = SparseOptions(),
    *,
    scene: str | None = None,
) -> SparseScene:
    """The cached scene at ``cache_path`` if it was built from the same inputs (image contents by SHA-256,
    cameras, the matched pairs, options), else :func:`triangulate_scene` and write the cache atomically.
    An unreadable cache is warned about and rebuilt."""
    cache_path = Path(cache_path)
    inputs = _fingerprint(images, cameras, pairs, options)
    if cache_path.exists():
        try:
            cached, recorded = _read_cache(cache_path)
        except DataError as e:
            warnings.warn(f"{e}; rebuilding it", stacklevel=2)
        else:
            if recorded == inputs:
                return cached
    result = triangulate_scene(images, cameras, workdir, pairs, options, scene=scene)
    result.save(cache_path, inputs)
    return result


# ------------------------------------------------------------------------------------------- checking


def _check_views(images: Mapping[int, Path], cameras: Mapping[int, Camera]) -> list[int]:
    if set(images) != set(cameras):
        raise DataError(
            None,
            f"views with an image but no camera: {sorted(set(images) - set(cameras))}; "
            f"with a camera but no image: {sorted(set(cameras) - set(images))}",
        )
    if not images:
        raise DataError(None, "a scene needs at least one view")
    return sorted(images)


def _common_image_size(images: Mapping[int, Path], views: list[int]) -> tuple[int, int]:
    """(W, H) shared by every view's image; unreadable or differently sized images raise DataError."""
    sizes = {}
    for v in views:
        img = cv2.imread(str(images[v]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DataError(images[v], f"cannot read the image of view {v} (missing, empty or not an image)")
        sizes[v] = (img.shape[1], img.shape[0])
    first = views[0]
    for v in views:
        if sizes[v] != sizes[first]:
            raise DataError(images[v], f"is {sizes[v][0]}x{sizes[v][1]} but view {first}'s image is {sizes[first]}")
    return sizes[first]


def _check_intrinsic(image: Path, k: np.ndarray, image_size: tuple[int, int]) -> None:
    """K must be a skew-free pinhole for this image size (COLMAP's PINHOLE model)."""
    w, h = image_size
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    if not (fx > 0 and fy > 0 and abs(k[0, 1]) <= 1e-6 * fx and k[1, 0] == 0 and np.allclose(k[2], [0, 0, 1])):
        raise DataError(image, f"its camera's K is not a skew-free pinhole [fx 0 cx; 0 fy cy; 0 0 1]: {k.tolist()}")
    if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1):
        raise DataError(image, f"its camera's principal point ({cx}, {cy}) lies outside the {w}x{h} image")
    if abs(cx - (w - 1) / 2) > w / 4 or abs(cy - (h - 1) / 2) > h / 4:
        warnings.warn(
            f"{image}: principal point ({cx:.1f}, {cy:.1f}) is far from the centre of the {w}x{h} image; "
            "is K for another image size?",
            stacklevel=3,
        )


def _match_pairs(
    views: list[int], pairs: Sequence[PairEntry] | None, options: SparseOptions
) -> list[tuple[int, int]] | None:
    """The view pairs (a < b) to match when pair-guided, None for exhaustive matching."""
    if not options.pair_guided:
        return None
    if pairs is None:
        raise ValueError("options.pair_guided needs the scene's pair.txt entries (pairs=...)")
    known = set(views)
    edges = set()
    for entry in pairs:
        missing = [v for v in (entry.ref, *entry.sources) if v not in known]
        if missing:
            raise DataError(None, f"pair.txt entry of view {entry.ref} names view {missing[0]}, which has no image")
        edges.update((min(entry.ref, s), max(entry.ref, s)) for s in entry.sources if s != entry.ref)
    return sorted(edges)


def _file_digest(path: Path) -> str:
    try:
        return file_sha256(path)
    except OSError as e:
        raise DataError(path, f"cannot read image: {e}") from None


def _fingerprint(
    images: Mapping[int, Path],
    cameras: Mapping[int, Camera],
    pairs: Sequence[PairEntry] | None,
    options: SparseOptions,
) -> str:
    """Canonical JSON of everything a scene's result depends on (floats exactly, images by content)."""
    views = _check_views(images, cameras)
    record = {
        "version": _CACHE_VERSION,
        "views": {
            str(v): {
                "sha256": _file_digest(images[v]),
                "intrinsic": np.asarray(cameras[v].intrinsic, dtype=np.float64).tolist(),
                "extrinsic": np.asarray(cameras[v].extrinsic, dtype=np.float64).tolist(),
            }
            for v in views
        },
        "pairs": _match_pairs(views, pairs, options),
        "options": asdict(options),
    }
    return json.dumps(record, sort_keys=True)


# ------------------------------------------------------------------------------------------ COLMAP run


def _stage_images(images: Mapping[int, Path], views: list[int], folder: Path) -> dict[int, str]:
    """Link (or copy, where links fail) each view's image into ``folder`` as ``{view:08d}{suffix}``."""
    folder.mkdir(parents=True)
    names = {}
    for v in views:
        source = Path(images[v]).resolve()
        names[v] = f"{v:08d}{source.suffix.lower()}"
        try:
            (folder / names[v]).symlink_to(source)
        except OSError:
            shutil.copyfile(source, folder / names[v])
    return names


def _worker_request(
    tmp: Path,
    names: dict[int, str],
    cameras: Mapping[int, Camera],
    match_pairs: list[tuple[int, int]] | None,
    options: SparseOptions,
) -> dict:
    """The worker's JSON request; intrinsics and poses converted to COLMAP's conventions."""
    images = []
    for v, name in names.items():
        k, e = cameras[v].intrinsic, np.asarray(cameras[v].extrinsic, dtype=np.float64)
        params = [float(k[0, 0]), float(k[1, 1]), float(k[0, 2]) + 0.5, float(k[1, 2]) + 0.5]
        images.append(
            {"name": name, "params": params, "rotation": e[:3, :3].tolist(), "translation": e[:3, 3].tolist()}
        )
    ignore_two_view = options.ignore_two_view_tracks
    if ignore_two_view is None:
        ignore_two_view = len(names) > _FEW_VIEWS
    return {
        "database": str(tmp / "database.db"),
        "image_dir": str(tmp / "images"),
        "output_dir": str(tmp),
        "result": str(tmp / "result.npz"),
        "images": images,
        "pairs": None if match_pairs is None else [[names[a], names[b]] for a, b in match_pairs],
        "max_image_size": options.max_image_size,
        "max_num_features": options.max_num_features,
        "min_angle_deg": options.min_angle_deg,
        "ignore_two_view_tracks": ignore_two_view,
        "num_threads": options.num_threads,
        "seed": options.seed,
        "device": options.device,
    }


def _run_worker(request: dict, tmp: Path, label: str) -> dict[str, np.ndarray]:
    request_path = tmp / "request.json"
    request_path.write_text(json.dumps(request))
    proc = subprocess.run([sys.executable, str(_WORKER), str(request_path)], capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-3000:]
        raise RuntimeError(f"COLMAP failed on scene {label} (exit status {proc.returncode}):\n{tail}")
    with np.load(request["result"], allow_pickle=False) as raw:
        return {name: raw[name] for name in raw.files}


# ------------------------------------------------------------------------------------------ conversion


def _reprojection_residual(xyz: np.ndarray, uv: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray) -> np.ndarray:
    """|project(xyz) - uv| (px) per row; (N, 3) points, (N, 2) pixels, (N, 3, 3) K, (N, 4, 4) world->camera."""
    cam = np.einsum("nij,nj->ni", extrinsic[:, :3, :3], xyz) + extrinsic[:, :3, 3]
    pix = np.einsum("nij,nj->ni", intrinsic, cam)
    return np.linalg.norm(pix[:, :2] / pix[:, 2:3] - uv, axis=1)


def _scene_from_tracks(
    raw: Mapping[str, np.ndarray], views: list[int], cameras: Mapping[int, Camera], image_size: tuple[int, int]
) -> SparseScene:
    """The worker's tracks in our conventions: uv = COLMAP xy - 0.5, view ids, and of several observations of
    a point in one view (SIFT's extra orientations) the one that reprojects best."""
    xyz = raw["xyz"]
    if len(xyz) == 0:
        return SparseScene.empty(image_size)
    point = raw["track_point"]
    view = np.asarray(views)[raw["track_image"]]
    uv = raw["track_xy"] - 0.5
    intrinsic = np.stack([cameras[v].intrinsic for v in views])[raw["track_image"]]
    extrinsic = np.stack([cameras[v].extrinsic for v in views])[raw["track_image"]]
    residual = _reprojection_residual(xyz[point], uv, intrinsic, extrinsic)
    order = np.lexsort((residual, view, point))
    point, view, uv = point[order], view[order], uv[order]
    first = np.ones(len(point), dtype=bool)
    first[1:] = (point[1:] != point[:-1]) | (view[1:] != view[:-1])
    return SparseScene(
        xyz.astype(np.float64),
        raw["error"].astype(np.float32),
        point[first].astype(np.int32),
        view[first].astype(np.int32),
        uv[first].astype(np.float32),
        image_size,
    )


# ----------------------------------------------------------------------------------------------- cache


def _read_cache(path: Path) -> tuple[SparseScene, str]:
    """(scene, recorded inputs) from a .npz written by SparseScene.save; DataError when malformed."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in (*_ARRAYS, "inputs")}
    except (OSError, ValueError, KeyError, TypeError, AttributeError, EOFError, zipfile.BadZipFile) as e:
        raise DataError(path, f"not a readable sparse-scene cache: {e}") from None
    xyz, error, point, view, uv = (arrays[n] for n in _ARRAYS[:5])
    m = len(point)
    shapes_ok = (
        xyz.ndim == 2
        and xyz.shape[1] == 3
        and error.shape == (len(xyz),)
        and point.ndim == 1
        and view.shape == (m,)
        and uv.shape == (m, 2)
        and arrays["image_size"].shape == (2,)
    )
    if not shapes_ok or (m and not 0 <= point.min() <= point.max() < len(xyz)):
        raise DataError(path, "inconsistent sparse-scene arrays (shapes or point indices)")
    w, h = (int(s) for s in arrays["image_size"])
    return SparseScene(xyz, error, point, view, uv, (w, h)), str(arrays["inputs"])


# --------------------------------------------------------------------------------------- the command


@dataclass(frozen=True)
class SparseReport:
    """One scene's sparse result: views used, points, observations, mean reprojection error (px, NaN when
    there is no point), seconds spent, whether the cache was reused."""

    scene: str
    views: int
    points: int
    observations: int
    mean_error: float
    seconds: float
    reused: bool


def _file_state(path: Path) -> tuple[int, int] | None:
    return (path.stat().st_ino, path.stat().st_mtime_ns) if path.exists() else None


def build_sparse(
    data: Path,
    out_dir: Path,
    list_name: str = "train",
    light: int = 0,
    options: SparseOptions = SparseOptions(),
    layout: str = "auto",
) -> list[SparseReport]:
    """Triangulate (or reuse the cache of) every scene of the list: ``out_dir/{scene}.npz`` from the images
    of ``light`` at their own size, every view of the scene's pair lists, the cameras at that size and the
    pairs (used when ``options.pair_guided``). A scene lacking the light is a DataError before any work."""
    dataset = open_dataset(data, list_name, layout, lights=light)
    pairs = {scene: dataset.pairs(scene) for scene in dataset.scenes}
    reports = []
    for scene in tqdm(dataset.scenes, desc="sparse scenes", leave=False):
        views = scene_views(pairs[scene])
        cache = out_dir / f"{scene}.npz"
        before = _file_state(cache)
        start = time.perf_counter()
        result = load_or_build(
            cache,
            {v: dataset.image_path(scene, v, light) for v in views},
            {v: dataset.camera(scene, v) for v in views},
            out_dir,
            [PairEntry(ref, src, (0.0,) * len(src)) for ref, src in pairs[scene].items()],  # scores unused
            options,
            scene=scene,
        )
        reports.append(
            SparseReport(
                scene,
                len(views),
                result.num_points,
                len(result.obs_point),
                float(result.error.mean()) if result.num_points else math.nan,
                time.perf_counter() - start,
                before is not None and _file_state(cache) == before,
            )
        )
    return reports


def sparse_table(reports: Sequence[SparseReport]) -> str:
    """The report table: one row per scene and a total row; empty scenes are named below it."""
    rows = [f"{'scene':<24} {'views':>5} {'points':>8} {'obs':>9} {'err px':>7} {'time s':>7}  cache"]
    for r in reports:
        err = "-" if math.isnan(r.mean_error) else f"{r.mean_error:.3f}"
        rows.append(f"{r.scene:<24} {r.views:>5} {r.points:>8} {r.observations:>9} {err:>7} {r.seconds:>7.1f}  "
                    f"{'reused' if r.reused else 'built'}")  # fmt: skip
    total = sum(r.seconds for r in reports)
    rows.append(f"{'total':<24} {sum(r.views for r in reports):>5} {sum(r.points for r in reports):>8} "
                f"{sum(r.observations for r in reports):>9} {'':>7} {total:>7.1f}")  # fmt: skip
    empty = [r.scene for r in reports if r.points == 0]
    if empty:
        rows.append(f"WARNING: {len(empty)} scene(s) with no sparse point: {', '.join(empty)} "
                    "(fit-spn falls back to the dense term for them)")  # fmt: skip
    return "\n".join(rows)
