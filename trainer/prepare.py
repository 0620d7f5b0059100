"""`trainer prepare`: a folder of photos -> one scene of the generic layout, by COLMAP structure from motion.

Steps (each runs ``trainer/_sfm_worker.py`` as a child process, the crash guard of docs/pycolmap.md; this
module never imports pycolmap): ``features`` (SIFT on the CPU, exhaustive or sequential matching),
``mapping`` (incremental mapping, the model with the most images), ``undistort`` (to PINHOLE, longest side
at most ``max_size``, every image cropped about its centre to one size, multiples of 32 in both dims so the
scene opens at its own size), then ``scene`` (the files below). ``colmap_model`` replaces the first two
steps with an existing reconstruction of these images (its image names are the files' names).

Resumable: the work lives in ``ROOT/.prepare/SCENE/``; a step's output is renamed into place when it is
complete and stamped with the identity of its inputs (image contents by SHA-256, the options, the previous
step's stamp), so a rerun redoes only the steps whose inputs changed. The scene folder is built beside
and swapped in whole; a folder of that name not written by ``trainer prepare`` is refused.

Written (generic layout, docs/formats.md#generic-layout)::

    ROOT/lists/{train,val,test}.txt       the scene added to each (photos have no labels: one pool)
    ROOT/SCENE/images/{id:08d}.{jpg,png}  undistorted, cropped; ids in the order of the source names
    ROOT/SCENE/cams/{id:08d}_cam.txt      K at the image size (pixel centres at integers: COLMAP's
                                          principal point - 0.5), world -> camera extrinsic,
                                          "DEPTH_MIN DEPTH_INTERVAL 192 DEPTH_MAX"
    ROOT/SCENE/pair.txt                   up to 10 sources per view, colmap2mvsnet's score
    ROOT/SCENE/sparse/                    the COLMAP model (binary) of exactly these images and cameras
    ROOT/SCENE/prepare.json               source images, registered and left out, the stamp

Depth ranges and pairs: colmap2mvsnet's rules (:mod:`common.data.view_selection`) on the sparse points each view
sees. Units are COLMAP's (arbitrary scale).
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sqlite3
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.data.io import (
    Camera,
    PairEntry,
    camera_problem,
    read_image,
    write_cam,
    write_image,
    write_pair,
    write_text_atomic,
)
from common.data.scene_checks import SIZE_MULTIPLE
from common.data.view_selection import angle_score, best_sources, range_camera
from common.errors import DataError
from trainer.settings import PrepareOptions

_WORKER = Path(__file__).with_name("_sfm_worker.py")
_VERSION = 1  # of the stamps: bump when a step's output changes for the same inputs
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MIN_REGISTERED = 3  # a scene needs views with two sources each (CasMVSNet trains on 3 views)
LISTS = ("train", "val", "test")
MODEL_FILES = ("cameras", "images", "points3D")


@dataclass(frozen=True)
class PrepareReport:
    """What was written: the scene folder, its image size (W, H), views, sparse points, the images left out
    (not registered), the steps run (the others were already done) and the seconds spent."""

    scene_dir: Path
    size: tuple[int, int]
    views: int
    points: int
    left_out: tuple[str, ...]
    steps_run: tuple[str, ...]
    seconds: float


# ------------------------------------------------------------------------------------------ checking


def _scene_name(images: Path, scene: str | None) -> str:
    name = scene if scene is not None else re.sub(r"[^\w.-]", "_", images.resolve().name)
    if not re.fullmatch(r"[\w.-]+", name) or name.startswith(".") or name == "lists":
        raise ValueError(f"scene name {name!r}: use letters, digits, '_', '-' or '.', not starting with '.'")
    return name


def _list_images(images: Path) -> list[str]:
    """The photo names in ``images`` (sorted); every one must decode. DataError before any work."""
    if not images.is_dir():
        raise DataError(images, "is not a folder of images")
    names = sorted(p.name for p in images.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if len(names) < MIN_REGISTERED:
        raise DataError(
            images, f"holds {len(names)} images ({', '.join(IMAGE_SUFFIXES)}); a scene needs {MIN_REGISTERED}"
        )
    for name in names:
        read_image(images / name)  # DataError naming the file when it does not decode
    return names


def _check_model(model: Path) -> None:
    for stem in MODEL_FILES:
        if not ((model / f"{stem}.bin").is_file() or (model / f"{stem}.txt").is_file()):
            raise DataError(model, f"not a COLMAP model: no {stem}.bin or {stem}.txt")


def _digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode() + b"\0" + hashlib.sha256(path.read_bytes()).digest())
    return h.hexdigest()


def _key(*parts: object) -> str:
    return hashlib.sha256(json.dumps([_VERSION, *parts], sort_keys=True).encode()).hexdigest()


# ----------------------------------------------------------------------------------------- the steps


class _Work:
    """The resumable work folder of one scene: step outputs and their stamps."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)

    def done(self, step: str, key: str) -> bool:
        stamp = self.folder / f"{step}.json"
        try:
            recorded = json.loads(stamp.read_text())["key"]
        except (OSError, ValueError, KeyError, TypeError):
            return False
        return recorded == key and (self.folder / step).is_dir()

    def fresh(self, step: str) -> Path:
        """An empty temporary folder for the step's output (renamed by :meth:`finish`)."""
        (self.folder / f"{step}.json").unlink(missing_ok=True)
        tmp = self.folder / f".{step}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        return tmp

    def finish(self, step: str, key: str) -> None:
        final, tmp = self.folder / step, self.folder / f".{step}.tmp"
        shutil.rmtree(final, ignore_errors=True)
        tmp.rename(final)
        write_text_atomic(self.folder / f"{step}.json", json.dumps({"key": key}))

    def kept(self) -> str:
        """What a refusal after some steps says about this folder: it is kept, and what a rerun does."""
        return (
            f"the work so far is kept in {self.folder} (a rerun redoes only the steps whose inputs changed; "
            "delete it to start afresh)"
        )


def _run_step(step: str, request: dict, log: Path, bar: tqdm, count: Callable[[], int]) -> None:
    """Run one worker step, updating ``bar`` with ``count()`` twice a second; RuntimeError on failure."""
    request_path = log.with_suffix(".request.json")
    request_path.write_text(json.dumps(request))
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, str(_WORKER), step, str(request_path)], stdout=out, stderr=out)
        while proc.poll() is None:
            time.sleep(0.5)
            bar.n = count()
            bar.refresh()
    bar.n = count()
    bar.close()
    if proc.returncode != 0:
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"COLMAP step {step} failed (exit status {proc.returncode}); {log}:\n{tail}")


def _database_rows(database: Path, table: str) -> int:
    """Rows of a table of the (growing) feature database, read-only from this process; 0 while unreadable."""
    try:
        with sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=0.1) as db:
            return int(db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
    except sqlite3.Error:
        return 0


def _features(work: _Work, images: Path, names: list[str], options: PrepareOptions, key: str, progress: bool) -> None:
    tmp = work.fresh("features")
    database = tmp / "database.db"
    request = {
        "database": str(database),
        "image_dir": str(images.resolve()),
        "images": names,
        "max_image_size": 3200,
        "max_num_features": options.max_num_features,
        "num_threads": options.num_threads,
        "seed": options.seed,
        "matcher": options.matcher,
    }
    n = len(names)
    total = n + n * (n - 1) // 2 if options.matcher == "exhaustive" else None
    bar = tqdm(total=total, desc="SIFT + matching (images + pairs)", disable=not progress, leave=False)
    counts = lambda: _database_rows(database, "keypoints") + _database_rows(database, "two_view_geometries")  # noqa: E731
    _run_step("features", request, tmp / "features.log", bar, counts)
    work.finish("features", key)


def _mapping(work: _Work, images: Path, names: list[str], options: PrepareOptions, key: str, progress: bool) -> None:
    tmp = work.fresh("mapping")
    request = {
        "database": str(work.folder / "features" / "database.db"),
        "image_dir": str(images.resolve()),
        "scratch_dir": str(tmp / "models"),
        "model_dir": str(tmp / "model"),
        "num_threads": options.num_threads,
        "seed": options.seed,
    }
    log = tmp / "mapping.log"
    bar = tqdm(total=len(names), desc="mapping (images registered)", disable=not progress, leave=False)
    _run_step("mapping", request, log, bar, lambda: _registered_count(log))
    shutil.rmtree(tmp / "models", ignore_errors=True)
    if not any((tmp / "model").glob("images.*")):
        raise DataError(
            images, f"COLMAP registered none of the {len(names)} images (no model; see {log}); {work.kept()}"
        )
    work.finish("mapping", key)


def _registered_count(log: Path) -> int:
    """Images registered so far: the worker logs each one after the initial pair (two images)."""
    count = log.read_text(errors="replace").count("registered") if log.exists() else 0
    return count + 1 if count else 0


def _undistort(
    work: _Work, images: Path, model: Path, n: int, options: PrepareOptions, key: str, progress: bool
) -> None:
    tmp = work.fresh("undistort")
    request = {
        "model_dir": str(model.resolve()),
        "image_dir": str(images.resolve()),
        "undistort_dir": str(tmp / "undistorted"),
        "sparse_dir": str(tmp / "sparse"),
        "export": str(tmp / "export.npz"),
        "max_size": -1 if options.max_size is None else options.max_size,
        "multiple": SIZE_MULTIPLE,
        "num_threads": options.num_threads,
        "seed": options.seed,
    }
    folder = tmp / "undistorted" / "images"
    bar = tqdm(total=n, desc="undistorting (images)", disable=not progress, leave=False)
    _run_step(
        "undistort", request, tmp / "undistort.log", bar, lambda: len(list(folder.glob("*"))) if folder.is_dir() else 0
    )
    work.finish("undistort", key)


# --------------------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class _Model:
    """The worker's export: per view (registered image, in name order) its names, K (ours), extrinsic and
    crop; the points and their observations (point row, view row; a view may observe a point twice)."""

    names: list[str]
    sources: list[str]
    undistorted: list[Path]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    crops: np.ndarray
    size: tuple[int, int]
    xyz: np.ndarray
    track_point: np.ndarray
    track_view: np.ndarray


def _read_export(path: Path, undistorted_dir: Path) -> _Model:
    with np.load(path, allow_pickle=False) as z:
        params, pose = z["params"], z["cam_from_world"]
        k = np.zeros((len(params), 3, 3))
        k[:, 0, 0], k[:, 1, 1] = params[:, 0], params[:, 1]
        k[:, 0, 2], k[:, 1, 2] = params[:, 2] - 0.5, params[:, 3] - 0.5  # COLMAP pixel centres at +0.5
        k[:, 2, 2] = 1.0
        e = np.tile(np.eye(4), (len(params), 1, 1))
        e[:, :3, :] = pose
        sources = [str(s) for s in z["source"]]
        return _Model(
            [str(s) for s in z["name"]],
            sources,
            [undistorted_dir / s for s in sources],
            k,
            e,
            z["crop"],
            (int(z["size"][0]), int(z["size"][1])),
            z["xyz"],
            z["track_point"],
            z["track_image"],
        )


def _points_of_views(model: _Model) -> list[np.ndarray]:
    """Per view, the sorted unique rows of the points it observes."""
    return [np.unique(model.track_point[model.track_view == v]) for v in range(len(model.names))]


def _cameras(model: _Model, seen: list[np.ndarray]) -> list[Camera]:
    """Each view's camera with the depth range of the sparse points it sees."""
    cams = []
    for v, points in enumerate(seen):
        depths = model.xyz[points] @ model.extrinsics[v][2, :3] + model.extrinsics[v][2, 3]
        cams.append(range_camera(model.extrinsics[v], model.intrinsics[v], depths))
    return cams


def _pairs(model: _Model, seen: list[np.ndarray]) -> list[PairEntry]:
    """colmap2mvsnet's view selection over the sparse points both views see."""
    centres = np.stack([-e[:3, :3].T @ e[:3, 3] for e in model.extrinsics])
    score = np.zeros((len(seen), len(seen)))
    for i in range(len(seen)):
        for j in range(i + 1, len(seen)):
            common = model.xyz[np.intersect1d(seen[i], seen[j], assume_unique=True)]
            score[i, j] = score[j, i] = angle_score(common, centres[i], centres[j])
    return best_sources(score)


def _check_registered(work: _Work, images: Path, names: list[str], registered: list[str]) -> tuple[str, ...]:
    """The images left out (warned about); too few registered is a DataError naming them (and the kept work)."""
    done = set(registered)
    left_out = tuple(n for n in names if n not in done)
    if len(registered) < MIN_REGISTERED:
        raise DataError(
            images,
            f"only {len(registered)} of {len(names)} images registered ({', '.join(registered) or 'none'}); a scene "
            f"needs {MIN_REGISTERED}. Not registered: {', '.join(left_out)}. Photos need overlapping, textured "
            f"views; {work.kept()}",
        )
    if left_out:
        warnings.warn(
            f"{images}: {len(left_out)} of {len(names)} images did not register and are left out: {', '.join(left_out)}",
            stacklevel=3,
        )
    return left_out


def _check_cameras(work: _Work, images: Path, model: _Model) -> None:
    """DataError naming the photo (and the kept work) unless every view's camera passes the checks every cam
    file gets (:func:`common.data.io.camera_problem`) for the written images' size."""
    for source, k, e in zip(model.sources, model.intrinsics, model.extrinsics, strict=True):
        problem = camera_problem(e, k, model.size)
        if problem is not None:
            raise DataError(images / source, f"COLMAP's camera of this photo is no camera: {problem}; {work.kept()}")


def _write_scene(out: Path, scene: str, model: _Model, sparse: Path, record: dict, progress: bool) -> None:
    """Build the scene folder beside ``out/scene`` and swap it in; add the scene to the lists."""
    final = out / scene
    if final.exists() and not (final / "prepare.json").is_file():
        raise DataError(final, "exists and was not written by trainer prepare; choose another --scene or --out")
    staging = out / ".prepare" / scene / ".scene.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    seen = _points_of_views(model)
    cams = _cameras(model, seen)
    (w, h) = model.size
    for v in tqdm(range(len(model.names)), desc="writing views", disable=not progress, leave=False):
        ox, oy = model.crops[v]
        image = read_image(model.undistorted[v])[oy : oy + h, ox : ox + w]
        write_image(staging / "images" / model.names[v], image)
        write_cam(staging / "cams" / f"{v:08d}_cam.txt", cams[v])
    write_pair(staging / "pair.txt", _pairs(model, seen))
    shutil.copytree(sparse, staging / "sparse")
    write_text_atomic(staging / "prepare.json", json.dumps(record, indent=1) + "\n")
    old = out / ".prepare" / scene / ".scene.old"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        final.rename(old)
    staging.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    for name in LISTS:
        path = out / "lists" / f"{name}.txt"
        scenes = path.read_text().split() if path.is_file() else []
        if scene not in scenes:
            write_text_atomic(path, "".join(f"{s}\n" for s in [*scenes, scene]))


def _recorded_key(record: Path) -> str | None:
    """The stamp in a scene's prepare.json, None when it is absent or unreadable."""
    try:
        return json.loads(record.read_text()).get("key")
    except (OSError, ValueError, AttributeError):
        return None


def prepare_scene(
    images: Path,
    out: Path,
    scene: str | None = None,
    options: PrepareOptions = PrepareOptions(),
    colmap_model: Path | None = None,
    progress: bool = True,
) -> PrepareReport:
    """Structure from motion on the photos in ``images`` (or ``colmap_model``, a reconstruction of them), then
    the scene ``out/SCENE`` (default: the folder's name); see the module docstring. Bad input is a
    DataError before COLMAP starts; fewer than 3 registered images a DataError naming them."""
    start = time.perf_counter()
    images, out = Path(images), Path(out)
    scene = _scene_name(images, scene)
    names = _list_images(images)
    if colmap_model is not None:
        _check_model(Path(colmap_model))
    work = _Work(out / ".prepare" / scene)
    image_key = _digest([images / n for n in names])
    steps_run = []
    if colmap_model is None:
        sfm = {k: v for k, v in asdict(options).items() if k != "max_size"}
        features_key = _key("features", image_key, sfm)
        if not work.done("features", features_key):
            _features(work, images, names, options, features_key, progress)
            steps_run.append("features")
        model_key = _key("mapping", features_key)
        if not work.done("mapping", model_key):
            _mapping(work, images, names, options, model_key, progress)
            steps_run.append("mapping")
        model_dir = work.folder / "mapping" / "model"
    else:
        model_dir = Path(colmap_model)
        model_key = _key("model", image_key, _digest(sorted(p for p in model_dir.iterdir() if p.is_file())))
    undistort_key = _key("undistort", model_key, image_key, options.max_size, options.num_threads)
    if not work.done("undistort", undistort_key):
        _undistort(work, images, model_dir, len(names), options, undistort_key, progress)
        steps_run.append("undistort")
    done = work.folder / "undistort"
    model = _read_export(done / "export.npz", done / "undistorted" / "images")
    left_out = _check_registered(work, images, names, model.sources)
    _check_cameras(work, images, model)
    scene_key = _key("scene", undistort_key)
    record = {
        "key": scene_key,
        "images": str(images.resolve()),
        "colmap_model": None if colmap_model is None else str(Path(colmap_model).resolve()),
        "options": asdict(options),
        "views": {name: source for name, source in zip(model.names, model.sources, strict=True)},
        "left_out": list(left_out),
    }
    if _recorded_key(out / scene / "prepare.json") != scene_key:
        _write_scene(out, scene, model, done / "sparse", record, progress)
        steps_run.append("scene")
    return PrepareReport(
        out / scene, model.size, len(model.names), len(model.xyz), left_out, tuple(steps_run),
        time.perf_counter() - start,
    )  # fmt: skip
