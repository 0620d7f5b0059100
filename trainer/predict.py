"""The test-time pipeline over prediction folders: predict depth per view with CasMVSNet and fuse each
scene's depth maps into a point cloud (``trainer predict``, ``fuse``).

Prediction folder (the MVSNet/CasMVSNet inference layout, which :mod:`trainer.fusion` reads)::

    DIR/SCENE/depth_est/{id:08d}.pfm        stage-3 depth at the input size (W, H), scene units
    DIR/SCENE/confidence/{id:08d}.pfm       stage-3 photometric confidence in [0, 1]
    DIR/SCENE/cams/{id:08d}_cam.txt         the view's camera, K at the input size (pixel centres at integers)
    DIR/SCENE/images/{id:08d}.png           the reference image at the input size (fusion's colours)
    DIR/SCENE/depth_png/{id:08d}.png        depth in TURBO over the scene's hypothesis range; black: no depth
    DIR/SCENE/confidence_png/{id:08d}.png   confidence in VIRIDIS over [0, 1]
    DIR/SCENE/pair.txt                      the dataset's pair.txt, copied
    DIR/SCENE/predict.json                  the settings (and the cost-volume code used); written last

A scene is complete, and skipped by a re-run, when predict.json records the same settings (checkpoint
sha256, views, size, light, AMP) and every file of every view exists; every file is written atomically, so
a killed run leaves no half-written file. A complete scene with other settings is refused (``force``
overwrites).

Prediction: batch 1 under ``torch.inference_mode``, ``keep_prob_volumes=False``, nothing kept across views;
AMP: ``torch.autocast`` in bf16 (CUDA or the CPU) or fp16 (CUDA only); the cost volume by ``cost_volume``
(:mod:`trainer.cpu_kernels`: the same values to round-off, so it is not one of the settings that make a
scene complete, as the device is not). A sample is the reference plus the
first ``V - 1`` sources of its pair.txt entry (fewer are padded by repeating the best one, as CasMVSNet does);
depth hypotheses are the dataset's (``MVSDataset`` with its layout's interval_scale: 1.06 generic and DTU, 1.0
BlendedMVS). Scenes with several lights are predicted with one light: ``light``, or the scene's lowest light
id (0 on DTU). Test-time defaults (the paper): the profiles' [predict] tables (:mod:`common.profiles`);
without a profile, 5 views at each scene's own image size, which must then be a multiple of 32.

Evaluation (``trainer evaluate``): :mod:`trainer.evaluate`.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.data.datasets import MVSDataset, depth_hypotheses
from common.data.io import (
    Camera,
    atomic_path,
    read_image,
    read_pair,
    write_cam,
    write_image,
    write_pfm,
    write_text_atomic,
)
from common.data.layouts import LAYOUTS, detect_layout
from common.data.scene_checks import SIZE_MULTIPLE, skip_bad_from_env
from common.errors import DataError
from common.options import select_device
from common.runtime.hashing import file_sha256
from common.runtime.outputs import lock_output_dir
from common.runtime.precision import Amp, amp_dtype, check_amp_device
from trainer.choices import CostVolume
from trainer.cpu_kernels import backend_used
from trainer.fusion import FusionConfig, ViewFusion, check_inputs, fuse_scene_to_ply, prediction_paths
from trainer.model import CascadeMVSNet, load_checkpoint
from trainer.pictures import CONFIDENCE_COLORMAP, DEPTH_COLORMAP, colorize
from trainer.settings import PredictSettings

NUM_HYPOTHESES = 192  # depth hypotheses over a view's range: min + interval * interval_scale * k, k < 192
SETTINGS_FILE = "predict.json"


def _autocast(device: torch.device, amp: Amp) -> contextlib.AbstractContextManager:
    dtype = amp_dtype(amp)
    return contextlib.nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)


def open_with_size_hint(data: str | Path, hint: str, **kwargs) -> MVSDataset:
    """``MVSDataset(data, **kwargs)``; when a scene's image size is no multiple of 32, the DataError gets
    ``hint`` (what option sets the size) appended."""
    try:
        return MVSDataset(data, **kwargs)
    except DataError as e:
        if kwargs.get("size") is None and f"not a multiple of {SIZE_MULTIPLE}" in e.reason:
            raise DataError(e.path, f"{e.reason}\n{hint}", e.line) from None
        raise


def dataset_pair_path(data: str | Path, scene: str) -> Path:
    """The pair.txt a dataset uses for ``scene`` (any layout); DataError when it does not exist."""
    root = Path(data)
    path = LAYOUTS[detect_layout(root)].index_scene(root, scene, "auto").pair
    if not path.is_file():
        raise DataError(path, f"missing: the pair.txt of scene {scene!r}")
    return path


# ----------------------------------------------------------------------------------- output layout


@dataclass(frozen=True)
class ViewOutputs:
    """Every file ``trainer predict`` writes for one view (see the module doc)."""

    depth: Path
    confidence: Path
    cam: Path
    image: Path
    depth_png: Path
    confidence_png: Path

    def all(self) -> tuple[Path, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))


def view_outputs(out: str | Path, scene: str, view: int) -> ViewOutputs:
    """The paths of one view's outputs under the prediction folder ``out``."""
    core = prediction_paths(out, scene, view)
    root, name = Path(out) / scene, f"{view:08d}.png"
    return ViewOutputs(
        core.depth,
        core.confidence,
        core.cam,
        root / "images" / name,
        root / "depth_png" / name,
        root / "confidence_png" / name,
    )


def reference_image_path(out: str | Path, scene: str, view: int) -> Path:
    """The reference image fusion colours a view with: ``images/{view:08d}.png``, else ``.jpg``."""
    png = view_outputs(out, scene, view).image
    return png if png.is_file() or not png.with_suffix(".jpg").is_file() else png.with_suffix(".jpg")


def write_view_outputs(
    out: str | Path,
    scene: str,
    view: int,
    depth: np.ndarray,
    confidence: np.ndarray,
    camera: Camera,
    image: np.ndarray,
    depth_range: tuple[float, float],
) -> None:
    """Write one view's files: depth (H, W) and confidence (H, W) float maps, the camera with K at (W, H),
    the (H, W, 3) reference image (float [0, 1] or uint8) and the coloured PNGs (depth over
    ``depth_range``, non-positive depth black)."""
    paths = view_outputs(out, scene, view)
    write_image(paths.image, image)
    write_cam(paths.cam, camera)
    write_image(paths.depth_png, colorize(depth, *depth_range, DEPTH_COLORMAP, valid=depth > 0))
    write_image(paths.confidence_png, colorize(confidence, 0.0, 1.0, CONFIDENCE_COLORMAP))
    write_pfm(paths.confidence, confidence)
    write_pfm(paths.depth, depth)


def prediction_scenes(pred: str | Path) -> list[str]:
    """Sorted names of the scene folders (with a ``depth_est`` folder) in a prediction folder."""
    pred = Path(pred)
    if not pred.is_dir():
        raise DataError(pred, "prediction folder not found")
    return sorted(d.name for d in pred.iterdir() if (d / "depth_est").is_dir())


def chosen_scenes(available: Sequence[str], wanted: Sequence[str] | None, where: Path, what: str) -> list[str]:
    """``wanted`` (all of them must be available) or every available scene; DataError for none/unknown."""
    if wanted is None:
        if not available:
            raise DataError(where, f"no scenes ({what})")
        return list(available)
    unknown = [s for s in wanted if s not in available]
    if unknown:
        raise DataError(where, f"no such scene(s) {unknown} ({what}: {list(available)[:20]})")
    return list(wanted)


# ------------------------------------------------------------------------------------------ predict


@dataclass(frozen=True)
class SceneResult:
    """One scene of a run: its views and whether it was skipped as already complete."""

    scene: str
    views: tuple[int, ...]
    skipped: bool


def resolve_checkpoint(checkpoint: str | Path) -> Path:
    """A checkpoint file as given, or for a `trainer fit` run directory its newest checkpoint."""
    from trainer.checkpoint import newest_checkpoint

    checkpoint = Path(checkpoint)
    if not checkpoint.is_dir():
        return checkpoint
    newest = newest_checkpoint(checkpoint)
    if newest is None:
        raise DataError(checkpoint, "run directory holds no checkpoint (model_*.ckpt or last.ckpt)")
    return newest


def load_model(checkpoint: str | Path, device: torch.device, cost_volume: CostVolume = "auto") -> CascadeMVSNet:
    """CascadeMVSNet (its cost volume by ``cost_volume``) in eval mode on ``device`` with the checkpoint's
    weights (ours or official, strict)."""
    model = CascadeMVSNet(cost_volume=cost_volume)
    model.load_state_dict(load_checkpoint(checkpoint, map_location="cpu"), strict=True)
    return model.to(device).eval()


def _scene_record(settings: PredictSettings, checkpoint_sha: str, size: tuple[int, int], light: int, views) -> dict:
    return {
        "checkpoint_sha256": checkpoint_sha,
        "num_views": settings.num_views,
        "size": list(size),
        "light": light,
        "amp": settings.amp,
        "views": [int(v) for v in views],
    }


def _scene_is_complete(out: Path, scene: str, record: dict) -> bool:
    """True when the scene's settings file matches ``record`` and every file is there; DataError when the
    folder holds a complete prediction made with other settings."""
    settings_path = out / scene / SETTINGS_FILE
    if not settings_path.is_file():
        return False
    try:
        found = json.loads(settings_path.read_text())["record"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(settings_path, f"unreadable prediction settings ({e}); delete it or pass --force") from None
    if found != record:
        changed = sorted(k for k in record if found.get(k) != record[k])
        raise DataError(
            settings_path, f"holds a prediction made with other settings ({', '.join(changed)}); "
            "pass --force to overwrite it or choose another --out"
        )  # fmt: skip
    files = [p for v in record["views"] for p in view_outputs(out, scene, v).all()] + [out / scene / "pair.txt"]
    return all(p.is_file() for p in files)


def _scene_depth_range(dataset: MVSDataset, scene: str, views: Sequence[int], interval_scale: float) -> tuple:
    """(first, last) depth hypothesis over the scene's reference views: the colour range of depth PNGs."""
    ends = [depth_hypotheses(dataset.camera(scene, v), NUM_HYPOTHESES, interval_scale)[[0, -1]] for v in views]
    return float(min(e[0] for e in ends)), float(max(e[1] for e in ends))


def predict_dataset(
    data: str | Path,
    checkpoint: str | Path,
    out: str | Path,
    settings: PredictSettings = PredictSettings(),
    force: bool = False,
    progress: bool = True,
) -> list[SceneResult]:
    """Predict depth and confidence for every reference view of the dataset's scenes into ``out`` (the
    layout of the module doc). The checkpoint is checked first, then the dataset, before anything is
    written; meanwhile a second process writing into ``out`` is refused (a lock in it). Returns one result
    per scene, in list order."""
    out = Path(out)
    checkpoint = resolve_checkpoint(checkpoint)
    device = select_device(settings.device)
    check_amp_device(settings.amp, device)
    cost_volume = backend_used(settings.cost_volume, device)  # ValueError for cpu-kernel where it cannot run
    model = load_model(checkpoint, device, settings.cost_volume)
    checkpoint_sha = file_sha256(checkpoint)
    layout = detect_layout(data)
    interval_scale = LAYOUTS[layout].interval_scale
    dataset = open_with_size_hint(
        data,
        "With no --size and no --profile, predict runs at each scene's own image size: pass --size WxH "
        "(multiples of 32) or --profile dtu|blendedmvs|tnt.",
        list_name=settings.list_name,
        layout=layout,
        num_views=settings.num_views,
        size=settings.size,
        num_depths=NUM_HYPOTHESES,
        interval_scale=interval_scale,
        lights="all" if settings.light is None else settings.light,
        load_depth=False,
    )
    scenes = chosen_scenes(dataset.scenes, settings.scenes, Path(data), f"dataset list {settings.list_name!r}")
    results = []
    with lock_output_dir(out):  # one writer per prediction folder
        for scene in scenes:
            light = settings.light if settings.light is not None else min(k[3] for k in dataset.keys if k[0] == scene)
            indices = [i for i, k in enumerate(dataset.keys) if k[0] == scene and k[3] == light]
            views = tuple(dataset.keys[i][1] for i in indices)
            record = _scene_record(settings, checkpoint_sha, dataset.input_size(scene), light, views)
            if not force and _scene_is_complete(out, scene, record):
                results.append(SceneResult(scene, views, skipped=True))
                continue
            (out / scene / SETTINGS_FILE).unlink(missing_ok=True)
            depth_range = _scene_depth_range(dataset, scene, views, interval_scale)
            for index in tqdm(indices, desc=scene, unit="view", disable=not progress):
                _predict_view(model, dataset, index, device, settings.amp, out, depth_range)
            with atomic_path(out / scene / "pair.txt") as tmp:
                shutil.copyfile(dataset_pair_path(data, scene), tmp)
            payload = {
                "record": record,
                "checkpoint": str(checkpoint),
                "data": str(data),
                "device": str(device),
                "cost_volume": {"setting": settings.cost_volume, "used": cost_volume},
            }
            write_text_atomic(out / scene / SETTINGS_FILE, json.dumps(payload, indent=2) + "\n")
            results.append(SceneResult(scene, views, skipped=False))
    return results


def _predict_view(
    model: CascadeMVSNet,
    dataset: MVSDataset,
    index: int,
    device: torch.device,
    amp: Amp,
    out: Path,
    depth_range: tuple[float, float],
) -> None:
    """Predict one sample (batch 1) and write its view's files."""
    sample = dataset[index]
    imgs = sample["imgs"].unsqueeze(0).to(device)
    proj = {stage: m.unsqueeze(0).to(device) for stage, m in sample["proj_matrices"].items()}
    depth_values = sample["depth_values"].unsqueeze(0).to(device)
    with torch.inference_mode(), _autocast(device, amp):
        outputs = model(imgs, proj, depth_values, keep_prob_volumes=False)
    depth = outputs["depth"][0].float().cpu().numpy()
    confidence = outputs["photometric_confidence"][0].float().cpu().numpy()
    del outputs
    scene, view = sample["scene"], sample["ref_view"]
    image = sample["imgs"][0].permute(1, 2, 0).numpy()
    write_view_outputs(out, scene, view, depth, confidence, dataset.camera(scene, view), image, depth_range)


# --------------------------------------------------------------------------------------------- fuse


def fusion_pair_path(depths: Path, scene: str, data: str | Path | None) -> Path:
    """The dataset's pair.txt of ``scene`` when ``data`` is given, else the prediction's copy."""
    if data is not None:
        return dataset_pair_path(data, scene)
    path = depths / scene / "pair.txt"
    if not path.is_file():
        raise DataError(path, "missing; pass the dataset (--data) to take the pair.txt from there")
    return path


def fuse_predictions(
    depths: str | Path,
    out: str | Path,
    config: FusionConfig = FusionConfig(),
    data: str | Path | None = None,
    scenes: Sequence[str] | None = None,
    force: bool = False,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> dict[str, int | None]:
    """Fuse every scene of the prediction folder ``depths`` into ``out/{scene}.ply`` (trainer.fusion, its
    one-thread default kept). Inputs of all scenes (pair.txt, depth, confidence, cams, reference images)
    are checked before any fusion. A scene whose PLY exists is skipped unless ``force``. Returns the number
    of points per scene (None: skipped)."""
    depths, out = Path(depths), Path(out)
    chosen = chosen_scenes(prediction_scenes(depths), scenes, depths, "scene folders with depth_est/")
    skipped = {s for s in chosen if (out / f"{s}.ply").is_file() and not force}
    todo = {}
    for scene in (s for s in chosen if s not in skipped):
        entries = read_pair(fusion_pair_path(depths, scene, data), skip_bad=skip_bad_from_env())
        check_inputs(depths, scene, entries, config)
        refs = [e.ref for e in entries if e.sources[: config.num_src]]
        for ref in refs:
            image = reference_image_path(depths, scene, ref)
            if not image.is_file():
                raise DataError(image, f"missing: the reference image of view {ref} (colours of the fused points)")
        todo[scene] = (entries, len(refs))
    counts: dict[str, int | None] = dict.fromkeys(chosen)
    for scene, (entries, num_refs) in todo.items():
        ply = out / f"{scene}.ply"
        with tqdm(total=num_refs, desc=scene, unit="view", disable=not progress) as bar:

            def step(_: ViewFusion, bar=bar) -> None:
                bar.update()

            def image(view: int, scene=scene) -> np.ndarray:
                return read_image(reference_image_path(depths, scene, view))

            cloud = fuse_scene_to_ply(depths, scene, entries, image, ply, config, device=device, on_view=step)
        counts[scene] = len(cloud)
        if not len(cloud):
            warnings.warn(f"{ply}: fusion kept no point (thresholds too strict for this prediction?)", stacklevel=2)
    return counts
