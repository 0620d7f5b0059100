"""Open-time checks of an MVS dataset's scenes: every problem found cheaply, reported at once, or skipped.

:func:`check_scenes` runs the cheap checks on every scene before any sample is read: folders; pair.txt
layout and content (a second entry for a view, a view among its own sources, an entry without sources:
:func:`common.data.io.read_pair` with ``require_sources``); every cam file, its depth range included
(DEPTH_MIN <= 0, DEPTH_INTERVAL <= 0, DEPTH_MAX <= DEPTH_MIN: :func:`common.data.io.depth_range_problem`); the
existence, header and size of every image, GT depth map and mask (:mod:`common.data.headers`, no decoding).
Every problem is collected and raised as one :class:`DataError` naming each file (and line); with
``skip_bad`` the pair.txt entries, views and scenes concerned are dropped with a warning instead, one per
scene, counting the views it drops. A cam must also be a camera (:func:`common.data.io.read_cam`: a proper
rotation, K ``[fx s cx; 0 fy cy; 0 0 1]`` with fx, fy > 0, nothing after the depth line) whose principal
point lies in the scene's images: just outside, it is read with a :class:`common.data.io.PrincipalPointWarning`
(off-axis crops); farther than the image's size, the view is refused (K for another image size).
``SDA_MVS_SKIP_BAD`` (:data:`common.runtime.environment.SKIP_BAD_ENV`, "1" = skip) sets ``skip_bad`` for every
command of both stages (the Makefile's ``SKIP_BAD=1``), so they all see the same scenes. A view whose cam is bad is
dropped as a reference and as a source. (Earlier versions let a view with an unusable range serve as a source,
calling it a BlendedMVS quirk; we found no published account of BlendedMVS shipping such cams, so it is refused
too.)

The input size rule lives here too: (W, H) multiples of :data:`SIZE_MULTIPLE` (CasMVSNet's three stages).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from pathlib import Path

from common.data.headers import check_image_header, check_pfm_file, read_image_header
from common.data.io import (
    Camera,
    DepthFormat,
    PairEntry,
    PrincipalPointWarning,
    cam_matrix_line,
    principal_point_problem,
    read_cam,
    read_pair,
)
from common.data.layouts import DatasetLayout, DepthGrid, SceneFiles
from common.errors import DataError
from common.runtime import environment

SIZE_MULTIPLE = 32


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


def depth_size_problem(grid: DepthGrid, depth_wh: tuple[int, int], image_wh: tuple[int, int]) -> str | None:
    """Why a GT map of ``depth_wh`` cannot belong to images of ``image_wh`` under ``grid``, or None."""
    (dw, dh), (w, h) = depth_wh, image_wh
    if grid == "halve_crop" and (dw // 2 < w or dh // 2 < h):
        return f"is {dw}x{dh}; halved it must cover the {w}x{h} images"
    if grid == "quarter" and (dw * 4, dh * 4) != (w, h):
        return f"is {dw}x{dh}, expected a quarter of the {w}x{h} images ({w // 4}x{h // 4})"
    if grid == "image" and (dw, dh) != (w, h):
        return f"is {dw}x{dh} but the images are {w}x{h}"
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


@dataclass(frozen=True)
class CheckSettings:
    """What the checks need of the dataset's options. lights: "all" or light ids; size: the input (W, H) or
    None (each scene's own image size, which must then be valid); depth_format: the cams' second depth field;
    rescale_depth_min: None or the per-scene rescaling target; expects_depth: GT must be there."""

    lights: str | tuple[int, ...]
    size: tuple[int, int] | None
    depth_format: DepthFormat
    rescale_depth_min: float | None
    expects_depth: bool


@dataclass(frozen=True)
class _Problem:
    """A problem found at open. ``view`` None: the whole scene; ``reference_only``: the view can still be a
    source (its GT is bad, its cam and images are fine)."""

    scene: str
    error: DataError
    view: int | None = None
    reference_only: bool = False


@dataclass(frozen=True)
class CheckedScene:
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
    layout: DatasetLayout,
    scene: str,
    files: SceneFiles,
    settings: CheckSettings,
    cam_cache: dict[Path, Camera | DataError],
    skip_bad: bool,
) -> tuple[CheckedScene | None, list[_Problem]]:
    """Cheap checks of one scene; returns the scene with its bad views dropped (None if unusable) and problems.
    With ``skip_bad`` bad pair.txt entries are dropped (warned about by :func:`common.data.io.read_pair`)."""
    absent = [_Problem(scene, DataError(p, "missing")) for p in files.required if not p.exists()]
    if settings.expects_depth and not files.depth_dir.is_dir():
        absent.append(_Problem(scene, DataError(files.depth_dir, "missing GT depth folder")))
    if absent:
        return None, absent
    try:
        entries = read_pair(files.pair, skip_bad=skip_bad, require_sources=True)
    except DataError as e:
        return None, [_Problem(scene, e)]
    if not entries:  # every entry kept has sources (require_sources)
        return None, [_Problem(scene, DataError(files.pair, "lists no view with source views"))]
    lights = _requested_lights(files, settings.lights)
    if isinstance(lights, str):
        return None, [_Problem(scene, DataError(files.image_dir, lights))]

    problems: list[_Problem] = []
    cams: dict[int, Camera] = {}
    for view in sorted({e.ref for e in entries} | {s for e in entries for s in e.sources}):
        problems += _check_view(layout, scene, files, view, lights, settings, cams, cam_cache)
    for e in entries:
        if settings.expects_depth and e.ref not in files.depths:
            what = f"no GT depth ({layout.depth_pattern}) for view {e.ref}"
            problems.append(_Problem(scene, DataError(files.depth_dir, what), e.ref, reference_only=True))
    pairs = _usable_pairs(entries, problems)
    if not pairs:
        return None, problems

    native, size_problem = _native_size(files.images[(next(iter(pairs)), lights[0])], settings.size)
    if size_problem is not None:
        return None, [*problems, _Problem(scene, size_problem)]
    problems += _principal_point_problems(scene, files, cams, native)
    problems += _file_problems(scene, files, pairs, lights, native, settings.expects_depth)
    pairs = _usable_pairs(entries, problems)
    if not pairs:
        return None, problems

    factor = 1.0
    if settings.rescale_depth_min is not None:
        factor = settings.rescale_depth_min / min(cams[ref].depth_min for ref in pairs)
        cams = {v: _rescaled(c, factor) for v, c in cams.items()}
    return CheckedScene(scene, files, lights, native, cams, pairs, factor), problems


def _check_view(
    layout: DatasetLayout,
    scene: str,
    files: SceneFiles,
    view: int,
    lights: tuple[int, ...],
    settings: CheckSettings,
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
                cam = read_cam(path, settings.depth_format, check_depth=True)
                cam_cache[path] = _native_cam(cam, layout.cam_scale)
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


def _principal_point_problems(
    scene: str, files: SceneFiles, cams: dict[int, Camera], native: tuple[int, int]
) -> list[_Problem]:
    """The views whose principal point lies far outside the scene's images (refused), and one
    :class:`common.data.io.PrincipalPointWarning` naming the cams whose point lies just outside (read).
    ``cams`` are at the native image size (:func:`common.data.io.principal_point_problem`)."""
    problems, outside = [], []
    for view, cam in sorted(cams.items()):
        found = principal_point_problem(cam.intrinsic, native)
        if found is None:
            continue
        row, why, refused = found
        error = DataError(files.cams[view], why, cam_matrix_line(files.cams[view], "intrinsic", row))
        if refused:
            problems.append(_Problem(scene, error, view))
        else:
            outside.append(str(error))
    if outside:
        shown = "\n".join(f"  {line}" for line in outside[:10]) + ("\n  ..." if len(outside) > 10 else "")
        warnings.warn(
            f"scene {scene}: {len(outside)} cam(s) with the principal point outside the image, read as off-axis "
            f"crops:\n{shown}",
            PrincipalPointWarning,
            stacklevel=5,
        )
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
    """The scene's image size (W, H) from the header of one of its images, and a problem when it is
    unreadable or, with ``size=None``, not usable as the input size."""
    try:
        header = read_image_header(path)
    except DataError as e:
        return (0, 0), e
    native = (header.width, header.height)
    if size is None and (native[0] % SIZE_MULTIPLE or native[1] % SIZE_MULTIPLE):
        return native, DataError(path, f"image size {_size_advice(*native)}; pass size=(W, H)")
    return native, None


def _file_problems(
    scene: str,
    files: SceneFiles,
    pairs: dict[int, tuple[int, ...]],
    lights: tuple[int, ...],
    native: tuple[int, int],
    expects_depth: bool,
) -> list[_Problem]:
    """Header and size of every image of the usable views (the scene's size), and of every reference's GT
    depth map (1 channel, on the layout's grid) and mask (the depth map's size). No file is decoded."""
    problems = []
    for view in sorted(set(pairs) | {s for sources in pairs.values() for s in sources}):
        for light in lights:
            try:
                check_image_header(files.images[(view, light)], native)
            except DataError as e:
                problems.append(_Problem(scene, e, view))
    for ref in pairs if expects_depth else ():
        path = files.depths[ref]
        try:
            height, width, _ = check_pfm_file(path, channels=1)
            why = depth_size_problem(files.depth_grid, (width, height), native)
            if why is not None:
                raise DataError(path, why)
            if ref in files.masks:
                check_image_header(files.masks[ref], (width, height))
        except DataError as e:
            problems.append(_Problem(scene, e, ref, reference_only=True))
    return problems


def _report(root: Path, problems: list[_Problem], skip_bad: bool) -> None:
    """Raise one DataError listing every problem (unless ``skip_bad``); warn per scene about drops."""
    if problems and not skip_bad:
        scenes = sorted({p.scene for p in problems})
        lines = "\n".join(f"  [{p.scene}] {p.error}" for p in problems)
        raise DataError(
            root,
            f"{len(problems)} problem(s) in {len(scenes)} scene(s) (SDA_MVS_SKIP_BAD=1, make SKIP_BAD=1, drops them with a warning):\n{lines}",
        )
    for scene in dict.fromkeys(p.scene for p in problems):
        found = [p for p in problems if p.scene == scene]
        lines = "\n".join(f"  {p.error} -> {_consequence(p)}" for p in found)
        warnings.warn(f"{root}: scene {scene}: {_drop_count(found)}:\n{lines}", stacklevel=5)


def _drop_count(problems: list[_Problem]) -> str:
    """What one scene's problems drop, counted: the scene, or its views (some as a reference only)."""
    if any(p.view is None for p in problems):
        return "scene dropped"
    views = {p.view for p in problems if not p.reference_only}
    refs = {p.view for p in problems if p.reference_only} - views
    return f"{len(views)} view(s) dropped" + (f", {len(refs)} more as a reference only" if refs else "")


def _consequence(problem: _Problem) -> str:
    if problem.view is None:
        return "scene dropped"
    return f"view {problem.view} dropped" + (" as a reference" if problem.reference_only else "")


def check_scenes(
    root: Path, layout: DatasetLayout, files: dict[str, SceneFiles], settings: CheckSettings, skip_bad: bool
) -> dict[str, CheckedScene]:
    """Check every scene (in ``files`` order) and return the usable ones with their bad views dropped.

    Every problem is raised as one DataError naming ``root`` unless ``skip_bad``; dropped scenes and views
    are warned about per scene. A cam file shared by several scenes (DTU's) is read once.
    """
    problems: list[_Problem] = []
    checked: dict[str, CheckedScene] = {}
    cam_cache: dict[Path, Camera | DataError] = {}
    for scene, scene_files in files.items():
        meta, found = _check_scene(layout, scene, scene_files, settings, cam_cache, skip_bad)
        problems += found
        if meta is not None:
            checked[scene] = meta
    _report(root, problems, skip_bad)
    return checked


def skip_bad_from_env() -> bool:
    """``SDA_MVS_SKIP_BAD``: unset, "" or "0" = refuse bad data, "1" = drop it with a warning; ValueError else
    (read by :func:`common.runtime.environment.skip_bad_data`)."""
    return environment.skip_bad_data()
