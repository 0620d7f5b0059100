"""`stylegen fit-ae`: the STM decoders (:func:`stylegen.decoder.train_decoders`) on random crops of the training
list's images at their own size: every view named in the list's pair lists, every light, labeled and unlabeled
alike (the auto-encoder never sees GT). A seeded set of ``held_out`` images is kept out of training; the
reconstruction PSNR per level is measured on crops of them.

AE.pt records every option and its identity: the training settings (not the device, log path or dataset
path), the dataset fingerprint (:meth:`common.data.datasets.MVSDataset.fingerprint`: scenes, pairs and lights; not
the pixel contents) and the encoder (source, path, sha256); a request matching an existing AE.pt is skipped
(reuse and seeds: :mod:`stylegen.options`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from common.data.datasets import MVSDataset
from common.data.io import read_image
from common.errors import DataError
from common.options import select_device
from common.runtime.json_values import canonical_json, same_json
from common.runtime.outputs import lock_output_file
from common.runtime.seeding import derive_seed, seeded_rng
from common.settings import check_settings, setting
from stylegen.autoencoder import load_autoencoder, save_autoencoder
from stylegen.decoder import ENCODER_POOLING, CropSampler, DecoderKind, reconstruction_psnr
from stylegen.decoder import train_decoders as run_decoder_training
from stylegen.options import (
    PURPOSE_CROPS,
    PURPOSE_EVAL,
    PURPOSE_HELD_OUT,
    PURPOSE_POOL,
    FitOutcome,
    default_log,
    jsonl_log,
    open_dataset,
    parse_levels,
    roots_fingerprint,
    scene_views,
)
from stylegen.universal import SHIPPED_DIR, UniversalStart, universal_start
from stylegen.vgg import EncoderChoice, choose_encoder

AE_EVAL_BATCHES = 4  # batches of held-out crops for the AE's PSNR
DecoderInit = Literal["auto", "universal", "scratch"]


@dataclass(frozen=True)
class AESettings:
    """What fit-ae's result depends on. levels: deepest first (:func:`stylegen.options.parse_levels`); steps_per_level:
    optimiser steps of each level >= 2 (level 1 is solved in closed form); crop: square crop side (px, >= 16:
    level 5 features are crop / 16); batch: crops per step; lr: Adam's peak rate; seed: every random choice
    (encoder when random, decoder init, held-out images, crops); max_images: training images drawn from the
    pool (0: all); held_out: images kept out of training for the PSNR; decoder: the decoders' kind,
    "upsample" (nearest), "unpool" (the encoder's max-pooling indices, PhotoWCT) or "wavelet" (Haar
    pooling, the content's high-frequency bands as skips, WCT2) (:mod:`stylegen.decoder`), recorded in
    AE.pt and used by every consumer; init: where the decoders start, "universal" (the shipped universal
    decoders, :mod:`stylegen.universal`, fine-tuned on the dataset's images: every step joint), "scratch"
    (trained from He-normal weights, level by level) or "auto" (universal when they are shipped for this
    encoder, kind and levels, else scratch). The defaults are the paper-scale ones
    (for a GPU); the profiles' [fit-ae] tables (:mod:`common.profiles`) size them per dataset."""

    list_name: str = setting("train", "Scene list of --data to train on ('all': every scene).", flag="--list")
    levels: tuple[int, ...] = setting(
        (5, 4, 3, 2, 1),
        "STM levels to train and use: 1..5 (relu{k}_1) and rgb (or 0, RGB WCT: no decoder).",
        parse=parse_levels,
    )
    steps_per_level: int = setting(
        2000, "Adam steps per level (level 1 is closed form; fine-tuning steps with --init universal).", min=2
    )
    crop: int = setting(256, "Square crop side in px.", min=16)
    batch: int = setting(8, "Crops per step.", min=1)
    lr: float = setting(1e-3, "Adam's peak learning rate (warm-up, cosine decay), > 0.", min=0.0, min_open=True)
    seed: int = setting(0, "Seed of every random choice (same seed, same result on the CPU).", min=0)
    max_images: int = setting(1024, "Training images drawn from the list's, 0 = all.", min=0)
    held_out: int = setting(8, "Images kept out of training; PSNR per level is measured on their crops.", min=1)
    decoder: DecoderKind = setting(
        "upsample",
        "Decoder kind: upsample (nearest x2), unpool (max-unpooling with the content's pooling indices, PhotoWCT) "
        "or wavelet (Haar pooling, the content's high-frequency bands as skips, WCT2).",
    )
    init: DecoderInit = setting(
        "auto",
        "Where the decoders start: universal (the shipped universal decoders of `make decoders`, fine-tuned on "
        "this dataset's images), scratch (trained from random weights) or auto (universal when shipped for this "
        "encoder, kind and levels, else scratch).",
    )

    def __post_init__(self) -> None:
        check_settings(self)


def _identity_ae(
    settings: AESettings, fingerprint: str, encoder: Mapping[str, Any], start: UniversalStart | None
) -> dict[str, Any]:
    start_record = {"init": "scratch"} if start is None else {"init": "universal", "file_sha256": start.sha256}
    return {"settings": asdict(settings), "dataset_fingerprint": fingerprint, "encoder": dict(encoder),
            "start": start_record}  # fmt: skip


def _reusable_ae(out: Path, identity: Mapping[str, Any], vgg_weights: Path | None) -> dict[str, Any] | None:
    """The metrics of ``out`` when it exists and was made for ``identity``, else None (with the reason)."""
    if not out.exists():
        return None
    try:
        existing = load_autoencoder(out, "cpu", vgg_weights)
    except DataError as e:
        print(f"{out}: cannot be reused ({e}); training again")
        return None
    if same_json(existing.config.get("identity", {}), identity):
        return existing.metrics
    print(f"{out}: made for other settings, data or encoder; training again")
    return None


def _ae_images(
    datasets: Sequence[MVSDataset], settings: AESettings, progress: bool
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(training images, held-out images): float RGB (H, W, 3) at their own size, chosen with the seed from
    every view of every listed scene and light of every root (roots may share scene names: only the image
    files count)."""
    found: set[Path] = set()
    for dataset in datasets:
        for scene, light in {(scene, light) for scene, _, _, light in dataset.keys}:
            found.update(dataset.image_path(scene, v, light) for v in scene_views(dataset.pairs(scene)))
    paths = sorted(found)
    if settings.held_out >= len(paths):
        raise ValueError(f"held_out {settings.held_out} leaves no training image of the {len(paths)} in the list")
    order = seeded_rng(settings.seed, PURPOSE_HELD_OUT).permutation(len(paths))
    held, pool = sorted(order[: settings.held_out]), order[settings.held_out :]
    if 0 < settings.max_images < len(pool):
        pool = seeded_rng(settings.seed, PURPOSE_POOL).choice(pool, settings.max_images, replace=False)
    chosen = [paths[i] for i in sorted(pool)]
    train = [read_image(p) for p in tqdm(chosen, desc="reading images", leave=False, disable=not progress)]
    small = [(p, im.shape) for p, im in zip(chosen, train, strict=True) if min(im.shape[:2]) < settings.crop]
    if small:
        p, shape = small[0]
        raise DataError(p, f"is {shape[1]}x{shape[0]}, smaller than the crop {settings.crop}; lower --crop")
    return train, [read_image(paths[i]) for i in held]


def fit_autoencoder(
    data: Sequence[Path],
    out: Path,
    settings: AESettings,
    encoder_choice: EncoderChoice = "auto",
    vgg_weights: Path | None = None,
    layout: str = "auto",
    device: str = "auto",
    log: Path | None = None,
    force: bool = False,
    progress: bool = True,
    universal_folder: Path = SHIPPED_DIR,
) -> FitOutcome:
    """Train the decoders of ``settings.levels`` on the images of every root of ``data`` (one or several; their
    scene names may repeat, e.g. a source and a target domain generated alike) and write AE.pt (module
    docstring).

    The encoder: :func:`stylegen.vgg.choose_encoder` of ``encoder_choice`` and ``vgg_weights`` (auto: the file,
    else the default VGG16 of ``make weights``, else the torch hub cache's VGG19, else a DataError naming ``make weights``;
    random only when asked for). The decoders start as ``settings.init`` says, from the universal decoders
    shipped in ``universal_folder`` (:func:`stylegen.universal.universal_start`). Skipped when ``out`` is complete for the same settings,
    dataset and encoder, unless ``force``. DataError / ValueError for bad input before training starts;
    OutputError when another process is writing ``out`` (:func:`common.runtime.outputs.lock_output_file`).
    """
    torch_device = select_device(device)
    datasets = [open_dataset(root, settings.list_name, layout) for root in data]
    vgg_path = None if vgg_weights is None else Path(vgg_weights).resolve()
    encoder, info = choose_encoder(encoder_choice, vgg_path, settings.seed)
    encoder.pooling = ENCODER_POOLING[settings.decoder]
    universal = universal_start(encoder, settings.decoder, settings.levels, settings.init, universal_folder)
    identity = _identity_ae(settings, roots_fingerprint(datasets), info.to_dict(), universal)
    if not force and (metrics := _reusable_ae(out, identity, vgg_path)) is not None:
        return FitOutcome(out, True, metrics)
    train, held = _ae_images(datasets, settings, progress)
    log_path = log or default_log(out)
    config = canonical_json({**asdict(settings), "data": [str(root) for root in data], "vgg_weights": None if vgg_path is None else str(vgg_path),
                     "device": str(torch_device), "log": str(log_path), "identity": identity})  # fmt: skip
    start = time.perf_counter()
    with lock_output_file(out), jsonl_log(log_path) as write:  # one writer of out (and its log)
        write({"event": "config", **config})
        decoders = run_decoder_training(
            encoder,
            CropSampler(
                train, (settings.crop, settings.crop), settings.batch, derive_seed(settings.seed, PURPOSE_CROPS)
            ),
            settings.levels,
            settings.steps_per_level,
            lr=settings.lr,
            seed=settings.seed,
            device=torch_device,
            log=lambda record: write({"event": "step", **record}),
            progress=progress,
            kind=settings.decoder,
            init=None if universal is None else universal.decoders,
        )
        sampler = CropSampler(
            held, (settings.crop, settings.crop), settings.batch, derive_seed(settings.seed, PURPOSE_EVAL)
        )
        psnr = reconstruction_psnr(encoder, decoders, [sampler() for _ in range(AE_EVAL_BATCHES)], torch_device)
        metrics = {
            "psnr_db": {str(k): round(v, 3) for k, v in sorted(psnr.items())},
            "train_images": len(train),
            "held_out_images": len(held),
            "encoder_source": info.source,
            "decoder_kind": settings.decoder,
            "init": identity["start"]["init"],
            "seconds": round(time.perf_counter() - start, 1),
        }
        write({"event": "metrics", **metrics})
        save_autoencoder(out, info, decoders, config, metrics)
    return FitOutcome(out, False, metrics)
