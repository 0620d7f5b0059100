"""`stylegen fit-spn`: the GPM on Eq. 10 (:func:`stylegen.spn.spn_loss`).

Its input is the auto-encoder's own distortion, :func:`reconstruct`: the image through the AE's decoders in the
STM's shape (``--shape``; cascade: coarse to fine, deepest level first, each level encoding the previous level's
output and decoding it again; progressive: one pass through the deepest level's decoder), WITHOUT the WCT; i.e.
what ``wct.stylize`` does with alpha = 0, so the SPN learns to undo what the decoders do to an
image (docs/method.md#random-encoder-experiment: most of the geometry loss comes from the decoders). Guide and
target are the original images. The SPN (:class:`stylegen.spn.SPN`) adds the content's propagated detail layer
and keeps x's colour statistics, so it can only learn which structure to bring back, never the content's colours
(on a stylised x it keeps the style's).
One sample (reference + sources of a pair.txt entry, one light) per step, drawn with a seeded generator; one
random crop offset shared by its views. The sparse term uses the COLMAP points of the sample's scene
(``stylegen sparse``) seen in the reference and in each source view (:func:`crop_correspondences`); a scene
without points trains on the dense term alone. The reconstructions are computed once per image on the whole
image (as render distorts whole images) and kept in memory up to ``cache_gb``. ``held_out`` samples are kept
out of training together with every training sample that shares an image with them; PSNR of x and of SPN(x)
against I is measured on them.

SPN.pt records every option and its identity: the training settings (not the device, log path or dataset
path), the STM levels, the dataset fingerprint (:meth:`common.data.datasets.MVSDataset.fingerprint`), the AE's
``ae_id`` and the sha256 of the sparse caches; a request matching an existing SPN.pt is skipped (reuse and
seeds: :mod:`stylegen.options`).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from common.data.io import read_image
from common.data.units import unit_id
from common.errors import DataError
from common.options import select_device
from common.runtime.hashing import file_sha256
from common.runtime.json_values import same_json
from common.runtime.seeding import derive_seed, seeded_rng
from common.settings import check_settings, setting
from stylegen.autoencoder import load_autoencoder
from stylegen.decoder import Decoder, content_skips
from stylegen.options import (
    PURPOSE_HELD_OUT,
    PURPOSE_INIT,
    PURPOSE_SAMPLES,
    DatasetUnion,
    FitOutcome,
    LogWriter,
    check_levels,
    default_log,
    jsonl_log,
    open_datasets,
    parse_levels,
    stm_levels,
)
from stylegen.sparse import SparseScene
from stylegen.spn import SPN, GPMForm, SparseCorrespondences, load_spn, save_spn, spn_loss
from stylegen.vgg import RGB_LEVEL, Encoder
from stylegen.wct import STMShape, check_shape, check_shape_levels

FINAL_LOSS_SHARE = 10  # final losses: mean over the last 1/10 of the steps

# SPN learning rate (Adam's initial rate). Stable only because the gates are bounded (stylegen.spn.bounded_gates):
# unbounded tanh gates saturate at this rate within a few dozen steps and the scan becomes pure propagation.
# The figures behind it and behind MIN_INPUT_WEIGHT: docs/method.md, "The GPM's merge, gain and gate bound".
SPN_LR = 1e-3


@dataclass(frozen=True)
class SPNSettings:
    """What fit-spn's result depends on. levels: the STM levels whose distortion x is (deepest first, the
    render's level set; None: the AE's levels); views: reference + sources per sample; size: input (W, H)
    or None for the images' own size; steps: optimiser steps, one sample each; crop: square crop side (px;
    0: whole images); lr: Adam's initial rate (cosine decay to lr / 100); sparse_weight: weight of Eq. 10's
    sparse term; seed: every random choice (SPN init, held-out samples, draws, crops); shape: the STM's
    (:data:`stylegen.wct.STM_SHAPES`), whose distortion x is; form: what the SPN propagates; held_out: samples
    kept out of training (with every sample sharing an image with them) for the PSNR. The defaults are the
    paper-scale ones (for a GPU); the profiles' [fit-spn] tables (:mod:`common.profiles`) size them per dataset."""

    list_name: str = setting("train", "Scene list of --data to train on ('all': every scene).", flag="--list")
    steps: int = setting(4000, "Adam steps, one sample each.", min=1)
    crop: int = setting(256, "Square crop side in px, 0 = whole images.", min=0)
    levels: tuple[int, ...] | None = setting(
        None,
        "STM levels whose distortion the SPN learns to undo, e.g. 2,1 (default: the AE's; render uses these).",
        parse=parse_levels,
        check=check_levels,
    )
    views: int = setting(3, "Views per sample: reference + sources of its pair.txt entry.", min=2)
    size: tuple[int, int] | None = setting(None, "Image size WxH (default: the images' own).")
    lr: float = setting(SPN_LR, "Adam's initial learning rate (cosine decay to lr / 100), > 0.", min=0.0, min_open=True)
    sparse_weight: float = setting(1.0, "Weight of Eq. 10's sparse cross-view term.", min=0.0)
    seed: int = setting(0, "Seed of every random choice (same seed, same result on the CPU).", min=0)
    held_out: int = setting(4, "Samples kept out of training (with all sharing an image): PSNR on them.", min=1)
    shape: STMShape = setting(
        "progressive",
        "The STM's shape whose distortion the SPN learns (render uses it): cascade (one auto-encoder per level, "
        "Li et al.) or progressive (WCT at every level within one pass of the deepest decoder, WCT2).",
    )
    form: GPMForm = setting(
        "detail",
        "What the SPN propagates: detail (ours: the content's grey level, its detail layer added to the stylised "
        "image) or paper (the distorted image itself, as the paper's GPM section says).",
    )

    def __post_init__(self) -> None:
        check_settings(self)


@torch.no_grad()
def reconstruct(
    encoder: Encoder, decoders: Mapping[int, Decoder], image: torch.Tensor, shape: STMShape = "cascade"
) -> torch.Tensor:
    """The SPN's training input x = Dec(F(I)) of ``image`` (B, 3, H, W) in [0, 1], as ``wct.stylize`` in
    ``shape`` with alpha = 0 (the same passes without the transform, the image's own pooling skips).
    Cascade: through every decoder's level, deepest first, each level encoding the previous level's output
    (intermediate results unclamped); progressive: one pass through the deepest decoder. Clamped to [0, 1]."""
    size = (image.shape[-2], image.shape[-1])
    chain = sorted(decoders, reverse=True) if check_shape(shape) == "cascade" else [max(decoders)]
    skips = content_skips(encoder, {k: decoders[k] for k in chain}, image)
    x = image
    for level in chain:
        x = decoders[level](encoder.encode(x, level), size, skips)
    return x.clamp(0.0, 1.0)


ImageKey = tuple[str, int, int]  # (scene, view, light)


class ReconstructionCache:
    """x = :func:`reconstruct` per image, kept (on the device it was computed on) while the total stays under
    ``limit_bytes``. The images a call lacks are computed together, in one batch (1.5-2x faster per image on
    the CPU than one at a time); results then differ from one-at-a-time ones by float rounding only, so a run
    is repeated exactly for the same draws and limit, and another limit changes nothing more than rounding."""

    def __init__(
        self, encoder: Encoder, decoders: Mapping[int, Decoder], limit_bytes: int, shape: STMShape = "cascade"
    ) -> None:
        self._encoder, self._decoders, self._limit, self._shape = encoder, decoders, limit_bytes, shape
        self._store: dict[ImageKey, torch.Tensor] = {}
        self._bytes = 0

    def __call__(self, keys: Sequence[ImageKey], images: torch.Tensor) -> torch.Tensor:
        """x (N, 3, H, W) of ``images`` (N, 3, H, W), image i being ``keys[i]``."""
        missing = {key: i for i, key in enumerate(keys) if key not in self._store}
        fresh: dict[ImageKey, torch.Tensor] = {}
        if missing:
            computed = reconstruct(self._encoder, self._decoders, images[list(missing.values())], self._shape)
            for key, x in zip(missing, computed, strict=True):
                fresh[key] = x
                if self._bytes + x.numel() * x.element_size() <= self._limit:
                    self._store[key] = x
                    self._bytes += x.numel() * x.element_size()
        return torch.stack([fresh[key] if key in fresh else self._store[key] for key in keys])


def _within(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(P,) bool: the pixel lies within the outer pixel centres of a width x height image."""
    return (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)


def crop_correspondences(
    scene: SparseScene,
    ref: int,
    sources: Sequence[int],
    scale: tuple[float, float],
    offset: tuple[int, int],
    size: tuple[int, int],
) -> SparseCorrespondences:
    """The points of ``scene`` seen in ``ref`` and in each source, in a crop of the resized images.

    Pixels (u, v) at the scene's image size are resized by ``scale`` = (sx, sy) (u' = sx * u, as
    ``Camera.scaled``), shifted by the crop's top-left ``offset`` = (x0, y0), and kept where both lie within
    the crop's outer pixel centres, [0, w - 1] x [0, h - 1] for ``size`` = (w, h): bilinear samples there
    read only pixels of the crop."""
    factor, shift = np.asarray(scale, np.float64), np.asarray(offset, np.float64)
    ref_sets, src_sets = [], []
    for src in sources:
        ref_uv, src_uv = (uv * factor - shift for uv in scene.pairs(ref, src))
        keep = _within(ref_uv, *size) & _within(src_uv, *size)
        ref_sets.append(torch.from_numpy(ref_uv[keep].astype(np.float32)))
        src_sets.append(torch.from_numpy(src_uv[keep].astype(np.float32)))
    return SparseCorrespondences(tuple(ref_sets), tuple(src_sets))


def load_sparse_dir(sparse_dir: Path, scenes: Sequence[str]) -> tuple[dict[str, SparseScene], str]:
    """Every scene's cache ``sparse_dir/{scene}.npz`` and a sha256 over their contents.

    DataError naming the folder and the scenes when caches are missing, or the file when one is malformed."""
    missing = [s for s in scenes if not (sparse_dir / f"{s}.npz").is_file()]
    if missing:
        shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise DataError(
            sparse_dir, f"has no sparse cache for {len(missing)} scene(s) of the list: {shown} (run stylegen sparse)"
        )
    digest = hashlib.sha256()
    loaded = {}
    for scene in scenes:
        path = sparse_dir / f"{scene}.npz"
        digest.update(f"{scene}:{file_sha256(path)}|".encode())
        loaded[scene] = SparseScene.load(path)
    return loaded, digest.hexdigest()


def _check_sparse_sizes(dataset: DatasetUnion, sparse: Mapping[str, SparseScene], sparse_dir: Path) -> None:
    """Each cache must come from images of the scene's own size (read from one of its images)."""
    for scene, points in sparse.items():
        scene_key = next(k for k in dataset.keys if k[0] == scene)
        height, width = read_image(dataset.image_path(scene, scene_key[1], scene_key[3])).shape[:2]
        if points.image_size != (width, height):
            w, h = points.image_size
            raise DataError(
                sparse_dir / f"{scene}.npz",
                f"was built from {w}x{h} images, scene {scene}'s are {width}x{height}; run stylegen sparse again",
            )


def _held_out_samples(dataset: DatasetUnion, count: int, seed: int) -> tuple[list[int], list[int]]:
    """(held-out sample indices, training sample indices): ``count`` samples drawn with the seed, and every
    sample that shares no image (scene, view, light) with them."""
    if count >= len(dataset):
        raise ValueError(f"held_out {count} leaves no training sample of the {len(dataset)} in the list")
    held = sorted(int(i) for i in seeded_rng(seed, PURPOSE_HELD_OUT).permutation(len(dataset))[:count])
    images = {(s, v, light) for s, r, src, light in (dataset.keys[i] for i in held) for v in (r, *src)}
    train = [
        i for i, (s, r, src, light) in enumerate(dataset.keys) if not any((s, v, light) in images for v in (r, *src))
    ]
    if not train:
        raise ValueError(f"every sample shares an image with the {count} held-out one(s); lower held_out")
    return held, train


def new_spn(seed: int, form: GPMForm = "detail") -> SPN:
    """An SPN of ``form`` with PyTorch's default initialisation drawn from ``seed`` (the global RNG is left
    untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(seed, PURPOSE_INIT))
        return SPN(form=form)


def _views(dataset: DatasetUnion, index: int) -> tuple[str, tuple[int, ...], int]:
    scene, ref, sources, light = dataset.keys[index]
    return scene, (ref, *sources), light


@torch.no_grad()
def _held_out_psnr(
    spn: SPN, dataset: DatasetUnion, held: Sequence[int], cache: ReconstructionCache, device: torch.device
) -> tuple[float, float]:
    """PSNR (dB, peak 1) of x and of clamp(SPN(x, I)) against I over every view of the held-out samples."""
    spn.eval()
    before = after = 0.0
    count = 0
    for index in held:
        scene, views, light = _views(dataset, index)
        images = dataset[index]["imgs"].to(device)
        x = cache([(scene, v, light) for v in views], images)
        before += float((x - images).square().sum())
        after += float((spn(x, images).clamp(0.0, 1.0) - images).square().sum())
        count += images.numel()
    return _psnr(before, count), _psnr(after, count)


def _psnr(sse: float, count: int) -> float:
    return 10.0 * math.log10(count / max(sse, 1e-20))


def _reusable_spn(out: Path, identity: Mapping[str, Any]) -> dict[str, Any] | None:
    """The metrics of ``out`` when it exists and was made for ``identity``, else None (with the reason)."""
    if not out.exists():
        return None
    try:
        existing = load_spn(out, "cpu")
    except DataError as e:
        print(f"{out}: cannot be reused ({e}); training again")
        return None
    if existing.ae_id == identity["ae_id"] and same_json(existing.config.get("identity", {}), identity):
        return existing.metrics
    print(f"{out}: made for other settings, data, sparse points or auto-encoder; training again")
    return None


def _crop_window(rng: np.random.Generator, crop: int, size: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """((x0, y0), (w, h)) of a random crop of side ``crop`` in an image of ``size`` (W, H); 0: the image."""
    if crop == 0:
        return (0, 0), size
    return (int(rng.integers(size[0] - crop + 1)), int(rng.integers(size[1] - crop + 1))), (crop, crop)


def fit_spn(
    data: Sequence[Path],
    ae_path: Path,
    sparse_dir: Path,
    out: Path,
    settings: SPNSettings,
    layout: str = "auto",
    device: str = "auto",
    log: Path | None = None,
    force: bool = False,
    cache_gb: float = 4.0,
    progress: bool = True,
) -> FitOutcome:
    """Train the GPM's SPN on Eq. 10 with the AE's reconstructions and the sparse points of the samples of
    every root of ``data`` (one or several, :class:`stylegen.options.DatasetUnion`); write SPN.pt
    (module docstring). Refuses (DataError) an unreadable AE.pt and a sparse folder lacking scenes of the
    list before any work; skipped when ``out`` is complete for the same settings, data, sparse points and
    AE, unless ``force``."""
    torch_device = select_device(device)
    dataset = open_datasets(data, settings.list_name, layout, num_views=settings.views, size=settings.size)
    ae = load_autoencoder(ae_path, torch_device)
    levels = stm_levels(ae_path, ae.levels, settings.levels)
    check_shape_levels(settings.shape, levels)
    sparse, sparse_sha = load_sparse_dir(sparse_dir, dataset.scenes)
    identity = {"settings": asdict(settings), "levels": list(levels), "dataset_fingerprint": dataset.fingerprint(),
                "sparse_sha256": sparse_sha, "ae_id": ae.ae_id}  # fmt: skip
    if not force and (metrics := _reusable_spn(out, identity)) is not None:
        return FitOutcome(out, True, metrics)
    _check_sparse_sizes(dataset, sparse, sparse_dir)
    small = [s for s in dataset.scenes if settings.crop > min(dataset.input_size(s))]
    if small:
        w, h = dataset.input_size(small[0])
        raise ValueError(f"crop {settings.crop} is larger than scene {small[0]}'s {w}x{h} images; lower crop")
    held, train = _held_out_samples(dataset, settings.held_out, settings.seed)
    log_path = log or default_log(out)
    config = {**asdict(settings), "levels": list(levels), "data": [str(root) for root in data], "ae": str(ae_path), "sparse": str(sparse_dir),
              "device": str(torch_device), "log": str(log_path), "cache_gb": cache_gb, "identity": identity}  # fmt: skip
    start = time.perf_counter()
    spn = new_spn(settings.seed, settings.form).to(torch_device)
    cache = ReconstructionCache(
        ae.encoder, {k: ae.decoders[k] for k in levels if k != RGB_LEVEL}, int(cache_gb * 2**30), settings.shape
    )
    with jsonl_log(log_path) as write:
        write({"event": "config", **config})
        history = _train_spn(spn, dataset, train, sparse, cache, settings, torch_device, write, progress)
        psnr_x, psnr_spn = _held_out_psnr(spn, dataset, held, cache, torch_device)
        tail = history[-max(1, settings.steps // FINAL_LOSS_SHARE) :]
        with_points = [h["sparse"] for h in tail if h["points"] > 0]
        metrics = {
            "final_dense": float(np.mean([h["dense"] for h in tail])),
            "final_sparse": float(np.mean(with_points)) if with_points else None,
            "dense_only_steps": sum(h["points"] == 0 for h in history),
            "scenes_without_points": [s for s in dataset.scenes if sparse[s].num_points == 0],
            "psnr_x_db": round(psnr_x, 3),
            "psnr_spn_db": round(psnr_spn, 3),
            "train_samples": len(train),
            "held_out_samples": len(held),
            "seconds": round(time.perf_counter() - start, 1),
        }
        write({"event": "metrics", **metrics})
    save_spn(out, spn.cpu(), ae.ae_id, config, metrics)
    return FitOutcome(out, False, metrics)


def _train_spn(
    spn: SPN,
    dataset: DatasetUnion,
    train: Sequence[int],
    sparse: Mapping[str, SparseScene],
    cache: ReconstructionCache,
    settings: SPNSettings,
    device: torch.device,
    write: LogWriter,
    progress: bool,
) -> list[dict[str, Any]]:
    """The optimisation loop: Adam, cosine decay to lr / 100, gradient norm clipped at 1; returns the log."""
    optimiser = torch.optim.Adam(spn.parameters(), lr=settings.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, settings.steps, eta_min=settings.lr / 100)
    rng = seeded_rng(settings.seed, PURPOSE_SAMPLES)
    history = []
    start = time.perf_counter()
    spn.train()
    bar = tqdm(range(settings.steps), desc="fit-spn", disable=not progress, leave=False)
    for step in bar:
        index = train[int(rng.integers(len(train)))]
        scene, views, light = _views(dataset, index)
        images = dataset[index]["imgs"].to(device)
        x = cache([(scene, v, light) for v in views], images)
        width, height = dataset.input_size(scene)
        (x0, y0), (w, h) = _crop_window(rng, settings.crop, (width, height))
        native_w, native_h = sparse[scene].image_size
        matches = crop_correspondences(
            sparse[scene], views[0], views[1:], (width / native_w, height / native_h), (x0, y0), (w, h)
        )
        window = (..., slice(y0, y0 + h), slice(x0, x0 + w))
        loss, parts = spn_loss(
            spn, x[window].contiguous(), images[window].contiguous(), matches.to(device), settings.sparse_weight
        )
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(spn.parameters(), 1.0)
        optimiser.step()
        record = {"step": step, "loss": float(loss.detach()), "dense": parts.dense, "sparse": parts.sparse,
                  "points": parts.num_points, "lr": scheduler.get_last_lr()[0],
                  "sample": f"{unit_id(scene, views[0])}/{light}", "seconds": round(time.perf_counter() - start, 2)}  # fmt: skip
        scheduler.step()
        write({"event": "step", **record})
        history.append(record)
        bar.set_postfix(loss=f"{record['loss']:.4f}", points=parts.num_points)
    spn.eval()
    return history
