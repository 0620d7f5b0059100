"""`trainer fit`: CasMVSNet trained with the SDA-MVS objective (paper Eq. 13), resumable and DDP-ready.

Streams and epochs
- Two sample streams: the labeled one (GT depth, and a style variant from the shards when the style term is
  on) and the unlabeled one (no GT used). Either may be absent (``labels="none"``: no labeled stream;
  ``labels="all"``: no unlabeled stream unless ``unlabeled_data`` names one).
- A step consumes one global batch of G = batch_size x accumulate x world_size samples from EACH stream.
  steps per epoch = ceil(max(len(labeled), len(unlabeled)) / G): an epoch is one pass over the larger stream.
  Within epoch e a stream is read as the concatenation of fresh shuffles (shuffle c of epoch e is
  ``torch.randperm`` under the seed (seed, stream, e, c)): the larger stream is read once (its last batch
  padded from the next shuffle), the smaller one cycled with a fresh shuffle per cycle.
- Position k of step s in epoch (k = s*G + slot*B + b, b < B) goes to micro-batch ``slot = micro*world + rank``:
  rank r takes micro-batches r, r + world, ...; so (world 2, accumulate 1) and (world 1, accumulate 2) see
  the same micro-batches in the same roles.

The step (Eq. 13, L = sup L_sup + photo L_photo + consis L_consis + style L_style)
- labeled batch -> model -> supervised_loss vs GT; its style variant (same cameras and GT, images from the
  shards) -> model -> style_loss; unlabeled batch -> model -> photometric_loss of each stage's depth (images
  box-filtered to the stage size, weights ``photo_stage_weights``; stage 1/2 would never learn from a
  stage-3-only term, their hypotheses being detached); its augmented copy -> model -> consistency_loss vs
  the clean stage-1 volume. Switched-off terms cost nothing.
- Memory: each pass group is backpropagated right after its forward (gradients accumulate), so one pass's
  graph is alive at a time (two in "photo+consis"): the same gradient as one backward of the sum, at the
  memory of a supervised step (measured: 4.3 GB peak RSS at 640x512 on the CPU). Groups: "photo" (the clean pass;
  it hands its detached stage-1 log-probabilities to "consis"), "consis" (the augmented pass, plus a no-grad
  clean pass when photo is off), "photo+consis" (one group when the clean target is not detached), "style",
  "sup". Each micro-batch's losses are divided by ``accumulate``; DDP averages over ranks. One process
  sums whole micro-batch gradients (:func:`stash_gradients`), as DDP's all-reduce sums ranks, so (world 2,
  accumulate 1) and (world 1, accumulate 2) reach the same parameter bits on the CPU.
- A step is skipped (no update) when a term or the gradient norm is not finite on any rank (the flag is
  all-reduced); ``max_nonfinite`` skipped steps in a row stop the run (:class:`NonFiniteLoss`), keeping the
  last checkpoint written before the streak. The lr follows the step count, skipped steps included.

Randomness: every shuffle, style-variant choice and augmentation is a pure function of (seed, stream,
epoch/cycle, global step, micro-batch slot) through explicit generators (:func:`seeded_generator`), so a
resumed run is exact by construction; the global RNG states are saved and restored as well (rank 0's).

Checkpoints (``torch.load(weights_only=True)``-safe: tensors and plain types only): the official layout
``{"epoch", "model", "optimizer"}`` plus "scheduler" (the lr schedule and its step), "global_step",
"steps_per_epoch", "global_batch", "rng", "config", "fingerprints" (datasets, split, shard manifest digest),
"nonfinite", "scaler", "format", "version". ``model_{epoch:06d}.ckpt`` (epoch 0-based, as the official code)
at each epoch end, ``last.ckpt`` every ``checkpoint_every`` steps and at the run's last step when that is
not an epoch end; written atomically by rank 0. ``resume`` continues from the newest (highest global step)
and truncates log.jsonl after it; on the CPU the resumed run is bit-identical to an uninterrupted one (CUDA
kernels need not be deterministic). log.jsonl: per step "step" (1-based), "epoch", "lr", each term (mean
over the global batch; null when not finite), "total", "grad_norm", "seconds" (wall time with data loading),
"skipped".

Distributed: under torchrun (WORLD_SIZE > 1 in the environment) the objective runs in
DistributedDataParallel (gloo on CPU, nccl on CUDA), initialised from the torchrun variables. Pass groups
run under ``no_sync`` except the last one of a step, whose backward all-reduces the accumulated gradients.
BatchNorm running buffers follow DDP's ``broadcast_buffers``: rank 0's are broadcast before each forward, so
rank 0's (saved) buffers hold its own micro-batches' statistics only, while parameters are identical on
all ranks.
"""

from __future__ import annotations

import bisect
import contextlib
import hashlib
import json
import math
import os
import random
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import repeat
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, Dataset, default_collate
from tqdm import tqdm

from common.datasets import MVSDataset
from common.errors import DataError
from common.io import atomic_path, write_text_atomic
from common.options import select_device
from common.shards import MANIFEST_NAME, ShardReader
from common.splits import Split, check_split, read_split, split_fingerprint
from trainer.augment import augment_views
from trainer.config import FitConfig, changed_settings, to_record
from trainer.losses import (
    TERM_NAMES,
    LossWeights,
    Terms,
    consistency_loss,
    parse_terms,
    photometric_loss,
    split_cameras,
    style_loss,
    supervised_loss,
    total_loss,
)
from trainer.model import STAGE_SCALES, STAGES, CascadeMVSNet, load_checkpoint

CHECKPOINT_FORMAT = "sda-mvs-fit"
CHECKPOINT_VERSION = 1
LAST_CHECKPOINT = "last.ckpt"
LOG_NAME = "log.jsonl"
CONFIG_NAME = "config.json"


class NonFiniteLoss(RuntimeError):
    """Too many non-finite steps in a row: the run stopped (its last good checkpoint is kept)."""


# ------------------------------------------------------------------------------------------- randomness


def derive_seed(seed: int, *keys: object) -> int:
    """A 63-bit seed that is a pure function of ``seed`` and ``keys`` (JSON-able): sha256, not Python's
    salted hash, so every process and every run agrees."""
    digest = hashlib.sha256(json.dumps([seed, *keys]).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def seeded_generator(seed: int, *keys: object) -> torch.Generator:
    """A CPU torch.Generator seeded with :func:`derive_seed` (``seed``, ``keys``)."""
    return torch.Generator().manual_seed(derive_seed(seed, *keys))


# ------------------------------------------------------------------------------------- streams, epochs


def steps_per_epoch(num_labeled: int, num_unlabeled: int, global_batch: int) -> int:
    """ceil(max(len(labeled), len(unlabeled)) / global batch): one pass over the larger stream."""
    return math.ceil(max(num_labeled, num_unlabeled) / global_batch)


def stream_order(seed: int, stream: str, length: int, epoch: int, count: int) -> list[int]:
    """Sample indices at positions 0..count-1 of ``stream`` (``length`` samples) in ``epoch``: fresh
    shuffles (cycle c: randperm under (seed, stream, epoch, c)) concatenated."""
    order: list[int] = []
    cycle = 0
    while len(order) < count:
        order += torch.randperm(length, generator=seeded_generator(seed, stream, epoch, cycle)).tolist()
        cycle += 1
    return order[:count]


@dataclass(frozen=True)
class BatchPlan:
    """How a global batch splits: ``batch_size`` samples per micro-batch, ``accumulate`` micro-batches per
    step and process, ``world_size`` processes."""

    batch_size: int
    accumulate: int
    world_size: int

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.accumulate * self.world_size

    def slot(self, micro: int, rank: int) -> int:
        """The micro-batch's index within the global batch."""
        return micro * self.world_size + rank

    def positions(self, step_in_epoch: int, micro: int, rank: int) -> range:
        """Epoch positions of micro-batch ``micro`` of ``rank`` in step ``step_in_epoch``."""
        start = step_in_epoch * self.global_batch + self.slot(micro, rank) * self.batch_size
        return range(start, start + self.batch_size)


def micro_batches(
    plan: BatchPlan, seed: int, stream: str, length: int, epoch: int, steps: range, rank: int, styled: bool
) -> list[list[Any]]:
    """Per step of ``steps`` (within ``epoch``) and micro-batch, this rank's items of ``stream``: dataset
    indices, or (index, style variant draw) pairs for the labeled stream when ``styled``."""
    order = stream_order(seed, stream, length, epoch, steps.stop * plan.global_batch)
    batches = []
    for step in steps:
        for micro in range(plan.accumulate):
            positions = plan.positions(step, micro, rank)
            if styled:
                batches.append([(order[p], derive_seed(seed, "style", epoch, p) % 2**31) for p in positions])
            else:
                batches.append([order[p] for p in positions])
    return batches


def lr_factor(
    step: int, milestone_steps: Sequence[int], gamma: float, warmup_steps: int, warmup_factor: float
) -> float:
    """CasMVSNet's WarmupMultiStepLR at iteration ``step`` (0-based): linear warm-up from ``warmup_factor``
    to 1 over ``warmup_steps``, times gamma per milestone passed (``step >= milestone``)."""
    warmup = 1.0
    if step < warmup_steps:
        alpha = step / warmup_steps
        warmup = warmup_factor * (1 - alpha) + alpha
    return warmup * gamma ** bisect.bisect_right(list(milestone_steps), step)


def milestone_steps(milestones: Sequence[float], steps_in_epoch: int) -> list[int]:
    """Epoch milestones as step counts (epoch x steps per epoch, rounded)."""
    return [round(m * steps_in_epoch) for m in milestones]


# ------------------------------------------------------------------------------------------------- data


class LabeledSamples(Dataset):
    """Labeled samples addressed by (index, style variant draw); with ``shards`` each sample also carries
    "style_imgs" (V, 3, H, W) float in [0, 1], its style variant number ``draw % variants``."""

    def __init__(self, dataset: MVSDataset, shards: ShardReader | None) -> None:
        self.dataset = dataset
        self.shards = shards

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, int]) -> dict:
        index, variant = item
        sample = self.dataset[index]
        if self.shards is not None:
            sample["style_imgs"] = style_images(self.shards, sample, variant)
        return sample


def style_images(shards: ShardReader, sample: dict, variant: int) -> torch.Tensor:
    """The style variant's images for ``sample`` as (V, 3, H, W) float /255; DataError naming the shard
    directory if its views or size do not match the sample."""
    views = (sample["ref_view"], *sample["src_views"].tolist())
    style = shards.get(sample["scene"], sample["ref_view"], sample["light"], variant)
    images = style.images[: len(views)]
    if tuple(style.view_ids[: len(views)]) != views:
        raise DataError(shards.directory, f"style sample {style.name} has views {style.view_ids}, expected {views}")
    if images.shape[1:3] != tuple(sample["imgs"].shape[-2:]):
        raise DataError(
            shards.directory, f"style sample {style.name} is {images.shape[2]}x{images.shape[1]} (WxH), the sample "
            f"{sample['imgs'].shape[-1]}x{sample['imgs'].shape[-2]}"
        )  # fmt: skip
    return torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float() / 255.0


@dataclass
class TrainingData:
    """The two streams (either may be None), the terms they support and what identifies them."""

    labeled: LabeledSamples | None
    unlabeled: MVSDataset | None
    terms: Terms
    fingerprints: dict[str, str | None]


def open_training_data(config: FitConfig) -> TrainingData:
    """Open the streams the label mode asks for and refuse bad input before any training (DataError naming
    the file): a split of another dataset, labeled samples without GT, unusable shards."""
    options = dict(
        num_views=config.num_views,
        size=tuple(config.size),
        num_depths=config.num_depths,
        interval_scale=config.interval_scale,
        rescale_depth_min=config.rescale_depth_min,
    )
    source = dict(list_name=config.list_name, layout=config.layout, **options)
    split, labeled, unlabeled = None, None, None
    if config.labels == "split":
        if config.split is None:
            raise ValueError("--labels split needs --split SPLIT.json (made by `trainer split`)")
        split = read_split(config.split)
        everything = MVSDataset(config.data, load_depth=False, **source)
        check_split(split, everything.fingerprint(), config.split)
        labeled = MVSDataset(config.data, units=split.labeled, **source)
        unlabeled = everything.subset(split.unlabeled)
        dataset_fingerprint = everything.fingerprint()
    else:
        if config.split is not None:
            raise ValueError(f"--labels {config.labels} uses every sample of --data; drop --split")
        everything = MVSDataset(config.data, load_depth=config.labels == "all", **source)
        labeled, unlabeled = (everything, None) if config.labels == "all" else (None, everything)
        dataset_fingerprint = everything.fingerprint()
    if labeled is not None and not labeled.has_depth:
        raise DataError(config.data, "labeled samples need GT depth, but their scenes have none (depths/ folders)")
    if config.unlabeled_data is not None:
        if config.labels == "none":
            raise ValueError("--labels none already makes every sample of --data unlabeled; drop --unlabeled-data")
        unlabeled = MVSDataset(
            config.unlabeled_data,
            list_name=config.unlabeled_list,
            layout=config.unlabeled_layout,
            load_depth=False,
            **options,
        )
    terms = resolve_terms(config, labeled is not None, unlabeled is not None)
    shards = open_shards(config, split, labeled) if terms.style else None
    if config.shards is not None and not terms.style:
        raise ValueError("--shards is only read by the style term; add style to --terms or drop --shards")
    fingerprints = {
        "dataset": dataset_fingerprint,
        "unlabeled_dataset": None if config.unlabeled_data is None else unlabeled.fingerprint(),
        "split": None if split is None else split_fingerprint(split),
        "shards": None if shards is None else shards.manifest.digest,
    }
    return TrainingData(None if labeled is None else LabeledSamples(labeled, shards), unlabeled, terms, fingerprints)


def resolve_terms(config: FitConfig, has_labeled: bool, has_unlabeled: bool) -> Terms:
    """The terms to train with: ``config.terms``, or every term the label mode allows; ValueError for a term
    the streams cannot feed."""
    why_not = {
        "sup": None if has_labeled else f"--labels {config.labels} has no labeled samples",
        "style": (
            None
            if config.labels == "split"
            else "style-augmented samples belong to a split's labeled samples (--labels split)"
        ),
        "photo": None if has_unlabeled else "there is no unlabeled stream (use --labels split or --unlabeled-data)",
        "consis": None if has_unlabeled else "there is no unlabeled stream (use --labels split or --unlabeled-data)",
    }
    if config.terms is None:
        terms = Terms(**{name: why_not[name] is None for name in TERM_NAMES})
        if terms.style and config.shards is None:
            raise ValueError(
                "the default terms include style, which needs --shards DIR (`stylegen render`); "
                "pass --terms sup,photo,consis to train without it"
            )
        return terms
    terms = parse_terms(config.terms)
    for name in terms.names():
        if why_not[name] is not None:
            raise ValueError(f"term {name!r} cannot be trained: {why_not[name]}")
    if terms.style and config.shards is None:
        raise ValueError("the style term needs --shards DIR (the output of `stylegen render`)")
    return terms


def open_shards(config: FitConfig, split: Split | None, labeled: MVSDataset) -> ShardReader:
    """The shard directory, checked against the run: image size, views, split, a variant for every labeled
    sample. DataError naming its manifest otherwise."""
    reader = ShardReader(config.shards)
    manifest, path = reader.manifest, Path(config.shards) / MANIFEST_NAME
    if tuple(manifest.image_size) != tuple(config.size):
        raise DataError(
            path, f"style images are {'x'.join(map(str, manifest.image_size))} but --size is "
            f"{'x'.join(map(str, config.size))}; render the shards at the training size"
        )  # fmt: skip
    if manifest.num_views < config.num_views:
        raise DataError(path, f"style samples have {manifest.num_views} views, training uses {config.num_views}")
    if split is not None and manifest.split_fingerprint != split_fingerprint(split):
        raise DataError(path, f"shards were rendered for another split than {config.split}; render them for it")
    wanted = sorted({(scene, ref, light) for scene, ref, _, light in labeled.keys})
    missing = reader.missing(wanted)
    if missing:
        scene, ref, light = missing[0]
        raise DataError(
            path, f"{len(missing)} of {len(wanted)} labeled samples have no style variant, e.g. {scene} view "
            f"{ref} light {light}"
        )  # fmt: skip
    return reader


# ----------------------------------------------------------------------------------------- the objective


def stage_images(imgs: torch.Tensor, scale: int) -> torch.Tensor:
    """Images (B, V, 3, H, W) box-filtered to 1/scale of their size so that output pixel i is centred on
    input pixel scale*i, the convention of the stage's K (u' = u / scale): a (scale+1)-wide average with
    stride ``scale`` (edges average the pixels inside)."""
    if scale == 1:
        return imgs
    flat = F.avg_pool2d(imgs.flatten(0, 1), scale + 1, stride=scale, padding=scale // 2, count_include_pad=False)
    return flat.unflatten(0, imgs.shape[:2])


class SemiSupervisedObjective(nn.Module):
    """The model and the enabled terms of Eq. 13; ``forward(group, batch, augmented, target)`` runs one pass
    group (see the module doc) and returns {"loss": weighted group loss, term: unweighted value, and for the
    "photo" group with consis on, "target": the detached clean stage-1 log-probabilities}."""

    def __init__(self, model: CascadeMVSNet, terms: Terms, config: FitConfig, amp_dtype: torch.dtype | None) -> None:
        super().__init__()
        self.model = model
        self.terms = terms
        self.weights = LossWeights(config.sup_weight, config.photo_weight, config.consis_weight, config.style_weight)
        self.stage_weights = tuple(config.stage_weights)
        self.photo_stage_weights = tuple(config.photo_stage_weights)
        self.sup_kind = config.sup_kind
        self.consis_detach = config.consis_detach
        self.ssim_weight, self.smooth_weight = config.ssim_weight, config.smooth_weight
        self.amp_dtype = amp_dtype

    def groups(self) -> list[str]:
        """The pass groups of one micro-batch, in order (the last one's backward synchronises DDP)."""
        terms = self.terms
        if terms.photo and terms.consis and not self.consis_detach:
            groups = ["photo+consis"]
        else:
            groups = [name for name in ("photo", "consis") if getattr(terms, name)]
        return groups + [name for name in ("style", "sup") if getattr(terms, name)]

    def last_group_uses_every_parameter(self) -> bool:
        """Whether the last group's loss reaches every parameter (else DDP must look for unused ones):
        sup and style do through all stages, photo when every stage weighs, consis never (stage 1 only)."""
        last = self.groups()[-1]
        return last in ("sup", "style") or (last == "photo" and min(self.photo_stage_weights) > 0)

    def run_model(self, imgs: torch.Tensor, batch: dict) -> dict:
        """The model on ``imgs`` with the batch's cameras and hypotheses (under autocast when AMP is on)."""
        with torch.autocast(imgs.device.type, dtype=self.amp_dtype, enabled=self.amp_dtype is not None):
            return self.model(imgs, batch["proj_matrices"], batch["depth_values"])

    def photometric(self, outputs: dict, batch: dict) -> torch.Tensor:
        """Sum over stages of photo_stage_weight x L_photo of the stage's depth (images box-filtered to it)."""
        total = outputs["depth"].new_zeros(())
        for stage, scale, weight in zip(STAGES, STAGE_SCALES, self.photo_stage_weights, strict=True):
            if weight > 0:
                imgs = stage_images(batch["imgs"], scale)
                loss, _ = photometric_loss(
                    imgs[:, 0],
                    imgs[:, 1:],
                    outputs[stage]["depth"].float(),
                    *split_cameras(batch["proj_matrices"][stage]),
                    ssim_weight=self.ssim_weight,
                    smooth_weight=self.smooth_weight,
                )
                total = total + weight * loss
        return total

    def forward(
        self, group: str, batch: dict, augmented: torch.Tensor | None = None, target: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        parts = set(group.split("+"))
        result: dict[str, torch.Tensor] = {}
        if parts & {"photo", "consis"}:
            clean = None
            if "photo" in parts or target is None:
                with torch.set_grad_enabled("photo" in parts or not self.consis_detach):
                    clean = self.run_model(batch["imgs"], batch)
            if "photo" in parts:
                result["photo"] = self.photometric(clean, batch)
                if self.terms.consis and "consis" not in parts:
                    result["target"] = clean["stage1"]["log_prob_volume"].detach()
            if "consis" in parts:
                reference = clean if clean is not None else {"stage1": {"log_prob_volume": target}}
                augmented_outputs = self.run_model(augmented, batch)
                result["consis"] = consistency_loss(reference, augmented_outputs, detach_clean=self.consis_detach)
        elif group == "style":
            outputs = self.run_model(batch["style_imgs"], batch)
            result["style"], _ = style_loss(outputs, batch["depth"], batch["mask"], self.stage_weights, self.sup_kind)
        elif group == "sup":
            outputs = self.run_model(batch["imgs"], batch)
            result["sup"], _ = supervised_loss(
                outputs, batch["depth"], batch["mask"], self.stage_weights, self.sup_kind
            )
        else:
            raise ValueError(f"unknown pass group {group!r}")
        result["loss"] = total_loss({k: v for k, v in result.items() if k in TERM_NAMES}, self.weights)
        return result


@dataclass
class MicroBatch:
    """One micro-batch of each stream (None where the stream is absent) and the augmented unlabeled images."""

    labeled: dict | None
    unlabeled: dict | None
    augmented: torch.Tensor | None = None


@dataclass
class StepResult:
    """Mean term values over the global batch (NaN where not finite), their Eq. 13 total, the gradient norm
    and whether the step was skipped."""

    terms: dict[str, float]
    total: float
    grad_norm: float
    skipped: bool


def train_step(
    module: nn.Module,
    objective: SemiSupervisedObjective,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    batches: Sequence[MicroBatch],
    world_size: int = 1,
) -> StepResult:
    """One optimizer step over this process's micro-batches: every pass group forward + backward (losses
    divided by the number of micro-batches), the gradient all-reduced by DDP (``module`` is the objective
    or its DistributedDataParallel wrapper), then Adam unless a term or the gradient norm is non-finite on
    any rank (all ranks agree)."""
    optimizer.zero_grad(set_to_none=True)
    groups = objective.groups()
    names = objective.terms.names()
    parameters = list(objective.parameters())
    stash: list[torch.Tensor | None] = [None] * len(parameters)
    sums = torch.zeros(len(names), dtype=torch.float64)
    for index, micro in enumerate(batches):
        target = None
        for position, group in enumerate(groups):
            last = index == len(batches) - 1 and position == len(groups) - 1
            synced = contextlib.nullcontext() if last or world_size == 1 else module.no_sync()
            batch = micro.labeled if group in ("style", "sup") else micro.unlabeled
            with synced:
                result = module(group, batch, micro.augmented, target)
                scaler.scale(result["loss"] / len(batches)).backward()
            target = result.get("target")
            for k, name in enumerate(names):
                if name in result:
                    sums[k] += result[name].detach().double().cpu() / len(batches)
        if world_size == 1 and len(batches) > 1:
            stash_gradients(parameters, stash)
    if world_size == 1 and len(batches) > 1:
        for parameter, grad in zip(parameters, stash, strict=True):
            parameter.grad = grad
    scaler.unscale_(optimizer)
    grads = [p.grad for p in parameters if p.grad is not None]
    grad_norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g.float()) for g in grads]))
    device = grads[0].device
    summary = torch.cat([sums.to(device=device, dtype=torch.float64), grad_norm.double().reshape(1)])
    checked = summary[:-1] if scaler.is_enabled() else summary  # fp16: the GradScaler handles gradient overflow
    if world_size > 1:
        finite = torch.isfinite(checked).all().double().reshape(1)
        summary = torch.cat([summary, finite])
        dist.all_reduce(summary)
        finite_everywhere = bool(summary[-1] == world_size)
        summary = summary[:-1] / world_size
    else:
        finite_everywhere = bool(torch.isfinite(checked).all())
    values = summary.cpu().tolist()
    terms = dict(zip(names, values[: len(names)], strict=True))
    if finite_everywhere:
        scaler.step(optimizer)
    else:
        optimizer.zero_grad(set_to_none=True)
    scaler.update()
    total = float(total_loss({k: torch.tensor(v) for k, v in terms.items()}, objective.weights))
    return StepResult(terms, total, values[len(names)], skipped=not finite_everywhere)


def stash_gradients(parameters: Sequence[torch.Tensor], stash: list[torch.Tensor | None]) -> None:
    """Move each parameter's gradient into ``stash`` (adding to what is there) and clear it.

    Accumulation sums whole micro-batch gradients, (m0 + m1) + ..., the order in which DDP's all-reduce sums
    the ranks' gradients, so world 2 x accumulate 1 and world 1 x accumulate 2 give the same gradient bits
    (and not merely the same up to round-off, which Adam's first step turns into +-lr on near-zero entries).
    """
    for k, parameter in enumerate(parameters):
        if parameter.grad is not None:
            stash[k] = parameter.grad if stash[k] is None else stash[k].add_(parameter.grad)
            parameter.grad = None


# ------------------------------------------------------------------------------------------ checkpoints


def rng_states() -> dict[str, Any]:
    """The global RNG states (torch, CUDA, numpy, python) as tensors and plain types."""
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (the legacy global RNG is saved)
    version, internal, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
        "python": [version, list(internal), gauss],
    }


def restore_rng_states(states: dict[str, Any]) -> None:
    """Inverse of :func:`rng_states` (CUDA states only where the devices exist)."""
    torch.set_rng_state(states["torch"])
    if states["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"][: torch.cuda.device_count()])
    name, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))  # noqa: NPY002
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """torch.save through a temporary file and a rename."""
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def read_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """A checkpoint of ours (weights_only load); DataError naming it when it is not one."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # unpickling failures come as several exception types
        raise DataError(path, f"not a readable checkpoint ({error})") from error
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise DataError(path, f"not a `trainer fit` checkpoint (format {CHECKPOINT_FORMAT!r})")
    if state.get("version") != CHECKPOINT_VERSION:
        raise DataError(path, f"checkpoint version {state.get('version')}, this code reads {CHECKPOINT_VERSION}")
    return state


def epoch_checkpoint_name(epoch: int) -> str:
    """The official name of the checkpoint written at the end of ``epoch`` (0-based)."""
    return f"model_{epoch:06d}.ckpt"


def newest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint in ``run_dir`` with the highest global step (last.ckpt or model_*.ckpt), or None."""
    candidates = sorted(run_dir.glob("model_[0-9]*.ckpt"))[-1:] + sorted(run_dir.glob(LAST_CHECKPOINT))
    if not candidates:
        return None
    return max(candidates, key=lambda p: read_checkpoint(p)["global_step"])


# -------------------------------------------------------------------------------------------------- log


class RunLog:
    """log.jsonl (one JSON object per step) and optional TensorBoard events, written by rank 0 only.

    On opening, entries after ``keep_until_step`` (a resumed run's checkpoint) and a torn last line are
    dropped, so a resumed run's log equals an uninterrupted one's (except the "seconds" timings)."""

    def __init__(self, run_dir: Path, keep_until_step: int, enabled: bool, tensorboard: bool) -> None:
        self.enabled = enabled
        self.file = None
        self.events = None
        if not enabled:
            return
        path = run_dir / LOG_NAME
        kept = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line torn by a kill: nothing after it was complete
                if record["step"] <= keep_until_step:
                    kept.append(line)
        write_text_atomic(path, "".join(line + "\n" for line in kept))
        self.file = open(path, "a")  # noqa: SIM115 (kept open for the run, closed by close())
        if tensorboard:
            self.events = tensorboard_writer(run_dir / "tensorboard", keep_until_step + 1)

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.events is not None:
            for key, value in record.items():
                if isinstance(value, float) and key != "seconds":
                    self.events.add_scalar(f"train/{key}", value, record["step"])

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
        if self.events is not None:
            self.events.close()


def tensorboard_writer(log_dir: Path, purge_step: int):
    """A TensorBoard SummaryWriter when tensorboard is installed (an optional dependency), else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(log_dir), purge_step=purge_step)


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN/inf: non-finite values are logged as null (the record's "skipped" says why)."""
    return value if math.isfinite(value) else None


# ---------------------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class Process:
    """This process's place in the run: rank, world size and device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def start_process(device_choice: str) -> Process:
    """Pick the device (``auto``: CUDA when available) and, under torchrun (WORLD_SIZE > 1), join the
    process group (nccl on CUDA, gloo on CPU; env:// initialisation)."""
    use_cuda = select_device(device_choice).type == "cuda"
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if world_size == 1:
        return Process(0, 1, device)
    dist.init_process_group("nccl" if use_cuda else "gloo")
    return Process(dist.get_rank(), dist.get_world_size(), device)


def to_device(batch: Any, device: torch.device) -> Any:
    """Tensors of a (nested) collated batch moved to ``device``; everything else as is."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {key: to_device(value, device) for key, value in batch.items()}
    return batch


# ------------------------------------------------------------------------------------------------- fit


@dataclass
class FitResult:
    """What a finished run leaves: the trained model (on its device), the step and epoch reached, the
    number of skipped steps and the newest checkpoint."""

    model: CascadeMVSNet
    global_step: int
    epoch: int
    skipped_steps: int
    checkpoint: Path | None


@dataclass
class RunState:
    """The counters a checkpoint carries besides the model and optimizer."""

    global_step: int = 0
    skipped_total: int = 0
    nonfinite_in_a_row: int = 0


def build_model(config: FitConfig, load_init: bool = True) -> CascadeMVSNet:
    """CasMVSNet initialised under ``seed`` (without touching the global RNG), then loaded from ``init``
    when given and ``load_init`` (a resumed run takes its weights from its checkpoint instead)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = CascadeMVSNet()
    if config.init is not None and load_init:
        model.load_state_dict(load_checkpoint(config.init), strict=True)
    return model


def amp_dtype(amp: str) -> torch.dtype | None:
    return {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}[amp]


def fit(config: FitConfig, resume: bool = False) -> FitResult:
    """Train as ``config`` says (see the module doc); ``resume`` continues from the newest checkpoint in
    ``config.out`` (or starts fresh when there is none). Raises DataError / ValueError for bad input before
    training, :class:`NonFiniteLoss` when the run diverges."""
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    process = start_process(config.device)
    try:
        return _fit(config, resume, process)
    finally:
        if process.world_size > 1:
            dist.destroy_process_group()


def _fit(config: FitConfig, resume: bool, process: Process) -> FitResult:
    data = open_training_data(config)
    plan = BatchPlan(config.batch_size, config.accumulate, process.world_size)
    lengths = {"labeled": len(data.labeled or ()), "unlabeled": len(data.unlabeled or ())}
    epoch_steps = steps_per_epoch(lengths["labeled"], lengths["unlabeled"], plan.global_batch)
    milestones = milestone_steps(config.milestones, epoch_steps)
    total_steps = config.epochs * epoch_steps
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)

    run_dir = Path(config.out)
    checkpoint = newest_checkpoint(run_dir) if run_dir.is_dir() else None
    if checkpoint is not None and not resume:
        raise DataError(
            run_dir, "holds checkpoints of an earlier run; pass --resume to continue it or pick another --out"
        )
    model = build_model(config, load_init=checkpoint is None).to(process.device)
    objective = SemiSupervisedObjective(model, data.terms, config, amp_dtype(config.amp)).to(process.device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, betas=(0.9, 0.999), weight_decay=config.weight_decay)
    scaler = torch.amp.GradScaler(process.device.type, enabled=config.amp == "fp16")
    state = RunState()
    if checkpoint is not None:
        state = restore(checkpoint, config, data, plan, epoch_steps, model, optimizer, scaler)
    module: nn.Module = objective
    if process.world_size > 1:
        module = nn.parallel.DistributedDataParallel(
            objective,
            device_ids=[process.device.index] if process.device.type == "cuda" else None,
            find_unused_parameters=not objective.last_group_uses_every_parameter(),
        )
    if process.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_text_atomic(run_dir / CONFIG_NAME, json.dumps(to_record(config), indent=1) + "\n")
    log = RunLog(run_dir, state.global_step, process.is_main, config.tensorboard)
    loop = TrainingLoop(config, data, plan, process, module, objective, optimizer, scaler, epoch_steps, milestones)
    try:
        checkpoint = loop.run(state, total_steps, log) or checkpoint
    finally:
        log.close()
    return FitResult(model, state.global_step, state.global_step // epoch_steps, state.skipped_total, checkpoint)


def restore(
    path: Path,
    config: FitConfig,
    data: TrainingData,
    plan: BatchPlan,
    epoch_steps: int,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
) -> RunState:
    """Load a checkpoint into the model, optimizer and scaler and restore the RNG states, after checking
    that it belongs to this run (settings, data fingerprints, global batch); DataError naming it otherwise.
    Read onto the CPU (RNG states must live there); load_state_dict moves the rest to the model's device."""
    saved = read_checkpoint(path)
    changed = changed_settings(saved["config"], config)
    if changed:
        raise DataError(path, f"was written with other settings: {', '.join(changed)}; resume with the same ones")
    different = sorted(k for k, v in data.fingerprints.items() if saved["fingerprints"].get(k) != v)
    if different:
        raise DataError(path, f"was trained on other data ({', '.join(different)} fingerprint differs)")
    if (saved["global_batch"], saved["steps_per_epoch"]) != (plan.global_batch, epoch_steps):
        raise DataError(
            path, f"global batch {saved['global_batch']} and {saved['steps_per_epoch']} steps per epoch; this run "
            f"has {plan.global_batch} and {epoch_steps} (batch size x accumulate x processes must match)"
        )  # fmt: skip
    model.load_state_dict(saved["model"], strict=True)
    optimizer.load_state_dict(saved["optimizer"])
    if saved["scaler"]:
        scaler.load_state_dict(saved["scaler"])
    restore_rng_states(saved["rng"])
    counters = saved["nonfinite"]
    return RunState(saved["global_step"], counters["skipped_total"], counters["in_a_row"])


@dataclass
class TrainingLoop:
    """The epoch / step loop of one process (built by :func:`fit`)."""

    config: FitConfig
    data: TrainingData
    plan: BatchPlan
    process: Process
    module: nn.Module
    objective: SemiSupervisedObjective
    optimizer: torch.optim.Optimizer
    scaler: torch.amp.GradScaler
    epoch_steps: int
    milestones: list[int]

    def run(self, state: RunState, total_steps: int, log: RunLog) -> Path | None:
        """Steps from ``state.global_step`` to ``total_steps``; returns the last checkpoint written."""
        config = self.config
        written = None
        bar = tqdm(total=total_steps, initial=state.global_step, desc="fit", disable=not self.process.is_main)
        try:
            while state.global_step < total_steps:
                epoch, first = divmod(state.global_step, self.epoch_steps)
                steps = range(first, min(self.epoch_steps, first + total_steps - state.global_step))
                tick = time.perf_counter()
                for batches in self.epoch_batches(epoch, steps):
                    record = self.step(state, epoch, batches)
                    record["seconds"] = time.perf_counter() - tick
                    log.write(record)
                    if state.nonfinite_in_a_row >= config.max_nonfinite:
                        raise NonFiniteLoss(
                            f"{state.nonfinite_in_a_row} non-finite steps in a row (up to step {state.global_step});"
                            f" the last good checkpoint in {config.out} is kept; lower --lr or check the data"
                        )
                    bar.update(1)
                    bar.set_postfix({k: f"{v:.4g}" for k, v in record.items() if k in TERM_NAMES and v is not None})
                    name = self.checkpoint_due(state, epoch, total_steps)
                    if name is not None:
                        written = self.save(state, epoch, name)
                    tick = time.perf_counter()
        finally:
            bar.close()
        return written

    def checkpoint_due(self, state: RunState, epoch: int, total_steps: int) -> str | None:
        """The checkpoint the step just done ends with: the epoch's at its end, else last.ckpt every
        ``checkpoint_every`` steps and at the run's last step; none during a non-finite streak (the last good
        one stays the newest)."""
        step = state.global_step
        if state.nonfinite_in_a_row:
            return None
        if step % self.epoch_steps == 0:
            return epoch_checkpoint_name(epoch)
        every = self.config.checkpoint_every
        return LAST_CHECKPOINT if step == total_steps or (every and step % every == 0) else None

    def epoch_batches(self, epoch: int, steps: range) -> Iterator[list[MicroBatch]]:
        """Per step of ``steps`` in ``epoch``, this process's micro-batches on its device."""
        loaders = {}
        for stream, dataset in (("labeled", self.data.labeled), ("unlabeled", self.data.unlabeled)):
            if dataset is None:
                loaders[stream] = repeat(None)
                continue
            styled = stream == "labeled"
            items = micro_batches(
                self.plan, self.config.seed, stream, len(dataset), epoch, steps, self.process.rank, styled
            )
            workers = self.config.workers
            if workers is None:
                workers = 4 if self.process.device.type == "cuda" else 0
            loaders[stream] = iter(
                DataLoader(
                    dataset,
                    batch_sampler=items,
                    num_workers=workers,
                    collate_fn=default_collate,
                    pin_memory=self.process.device.type == "cuda",
                    generator=seeded_generator(self.config.seed, "loader", stream, epoch),
                )
            )
        for step in steps:
            batches = []
            for micro in range(self.plan.accumulate):
                labeled = to_device(next(loaders["labeled"]), self.process.device)
                unlabeled = to_device(next(loaders["unlabeled"]), self.process.device)
                augmented = None
                if self.data.terms.consis:
                    slot = self.plan.slot(micro, self.process.rank)
                    generator = seeded_generator(self.config.seed, "augment", epoch * self.epoch_steps + step, slot)
                    augmented = augment_views(unlabeled["imgs"], self.config.augment_config(), generator)
                batches.append(MicroBatch(labeled, unlabeled, augmented))
            yield batches

    def step(self, state: RunState, epoch: int, batches: list[MicroBatch]) -> dict[str, Any]:
        """One optimizer step at ``state.global_step``; updates the counters and returns the log record
        (its "seconds", the step's wall time with its data loading, checkpoint writes excluded, is filled in
        by :meth:`run`)."""
        config = self.config
        lr = config.lr * lr_factor(
            state.global_step, self.milestones, config.lr_gamma, config.warmup_steps, config.warmup_factor
        )
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        result = train_step(self.module, self.objective, self.optimizer, self.scaler, batches, self.process.world_size)
        state.global_step += 1
        if result.skipped:
            state.skipped_total += 1
            state.nonfinite_in_a_row += 1
        else:
            state.nonfinite_in_a_row = 0
        record = {"step": state.global_step, "epoch": epoch, "lr": lr}
        record.update({name: finite_or_none(value) for name, value in result.terms.items()})
        record.update(
            total=finite_or_none(result.total),
            grad_norm=finite_or_none(result.grad_norm),
            seconds=None,
            skipped=result.skipped,
        )
        return record

    def save(self, state: RunState, epoch: int, name: str) -> Path:
        """Write a checkpoint (rank 0) and return its path."""
        path = Path(self.config.out) / name
        if not self.process.is_main:
            return path
        model = self.objective.model
        checkpoint = {
            "epoch": epoch,
            "model": model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": {
                "kind": "warmup_multistep",
                "base_lr": self.config.lr,
                "milestone_steps": list(self.milestones),
                "gamma": self.config.lr_gamma,
                "warmup_steps": self.config.warmup_steps,
                "warmup_factor": self.config.warmup_factor,
                "last_step": state.global_step,
            },
            "global_step": state.global_step,
            "steps_per_epoch": self.epoch_steps,
            "global_batch": self.plan.global_batch,
            "rng": rng_states(),
            "config": to_record(self.config),
            "fingerprints": dict(self.data.fingerprints),
            "nonfinite": {"skipped_total": state.skipped_total, "in_a_row": state.nonfinite_in_a_row},
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {},
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
        }
        save_checkpoint(path, checkpoint)
        return path
