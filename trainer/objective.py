"""The SDA-MVS objective (paper Eq. 13) and one optimizer step over a process's micro-batches.

L = sup L_sup + photo L_photo + consis L_consis + style L_style (+ pi L_pi, the Pi-model baseline's Eq. 1)
- labeled batch -> model -> supervised_loss vs GT; its style variant (same cameras and GT, images from the
  shards) -> model -> style_loss; unlabeled batch -> model -> photometric_loss of each stage's depth (images
  box-filtered to the stage size, weights ``photo_stage_weights``; stage 1/2 would never learn from a
  stage-3-only term, their hypotheses being detached); its augmented copy -> model (stage 1 only) -> consistency_loss vs
  the clean stage-1 volume; L_pi: the unlabeled batch under two augmentations -> model, twice (every stage)
  -> pi_model_loss of their final depths. Switched-off terms cost nothing, nor do stages a term does not read.
- Memory: each pass group is backpropagated right after its forward (gradients accumulate): the same gradient
  as one backward of the sum. Groups: "photo" (the clean pass; it hands its detached stage-1 log-probabilities
  to "consis"), "consis" (the augmented pass, plus a no-grad clean pass when photo is off), "photo+consis"
  (one group when the clean target is not detached), "pi" (both augmented passes: L_pi's gradient flows
  through both, so they are backpropagated together; peak memory two passes'), then the style variant and
  the labeled sample: either
  "style" and "sup", one pass each, or, batched, "labeled", both as one batch of two (same cameras,
  hypotheses and GT) under :func:`trainer.model.per_sample_batch_norm`: each sample gets the BatchNorm
  statistics it would get alone at batch 1 (the paper's setting) and the running statistics the updates of
  the sequential passes, in the order clean, augmented, style, labeled; losses are taken per sample, so the
  result is that of batch-1 passes in turn, float round-off apart. Batched only at batch 1 and when
  ``pass_batching`` says so (:func:`batches_labeled_passes`: auto batches on accelerators, and on the CPU
  only small images). Peak memory: the largest group's graph (batched: two passes').
  The clean and augmented passes are not batched: L_consis reads stage 1 only, so the augmented pass stops
  there, and a batch with the clean pass (which runs every stage for L_photo) would pay the augmented copy's
  stages 2-3 forward and backward (docs/method.md, "Training step").
- Each micro-batch's losses are divided by ``accumulate``; DDP averages over ranks. One process
  sums whole micro-batch gradients (:func:`stash_gradients`), as DDP's all-reduce sums ranks, so (world 2,
  accumulate 1) and (world 1, accumulate 2) reach the same parameter bits on the CPU.
- A step is skipped (no update) when a term or the gradient norm is not finite on any rank (the flag is
  all-reduced); what a run does about a streak of them is :mod:`trainer.loop`'s business.
- Under DDP (``module`` is the objective's DistributedDataParallel wrapper) pass groups run under
  ``no_sync`` except the last one of a step, whose backward all-reduces the accumulated gradients.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from trainer.choices import PassBatching
from trainer.config import FitConfig
from trainer.losses import (
    TERM_NAMES,
    LossWeights,
    Terms,
    consistency_loss,
    photometric_loss,
    pi_model_loss,
    split_cameras,
    style_loss,
    supervised_loss,
    total_loss,
)
from trainer.model import STAGE_SCALES, STAGES, CascadeMVSNet, per_sample_batch_norm


def stage_images(imgs: torch.Tensor, scale: int) -> torch.Tensor:
    """Images (B, V, 3, H, W) box-filtered to 1/scale of their size so that output pixel i is centred on
    input pixel scale*i, the convention of the stage's K (u' = u / scale): a (scale+1)-wide average with
    stride ``scale`` (edges average the pixels inside)."""
    if scale == 1:
        return imgs
    flat = F.avg_pool2d(imgs.flatten(0, 1), scale + 1, stride=scale, padding=scale // 2, count_include_pad=False)
    return flat.unflatten(0, imgs.shape[:2])


class SemiSupervisedObjective(nn.Module):
    """The model and the enabled terms of Eq. 13 (and L_pi); ``forward(group, batch, augmented, target)`` runs
    one pass group (see the module doc; ``augmented``: the consis group's augmented images (B, V, 3, H, W),
    the pi group's two augmentations stacked (2, B, V, 3, H, W)) and returns {"loss": weighted group loss,
    term: unweighted value, and for the "photo" group with consis on, "target": the detached clean stage-1
    log-probabilities}."""

    def __init__(self, model: CascadeMVSNet, terms: Terms, config: FitConfig, amp_dtype: torch.dtype | None) -> None:
        super().__init__()
        self.model = model
        self.terms = terms
        self.weights = LossWeights(
            config.sup_weight, config.photo_weight, config.consis_weight, config.style_weight, config.pi_weight
        )
        self.stage_weights = tuple(config.stage_weights)
        self.photo_stage_weights = tuple(config.photo_stage_weights)
        self.sup_kind = config.sup_kind
        self.consis_detach = config.consis_detach
        self.ssim_weight, self.smooth_weight = config.ssim_weight, config.smooth_weight
        self.amp_dtype = amp_dtype
        device = next(model.parameters()).device
        self.batch_labeled = config.batch_size == 1 and batches_labeled_passes(
            config.pass_batching, device, tuple(config.size)
        )

    def groups(self) -> list[str]:
        """The pass groups of one micro-batch, in order (the last one's backward synchronises DDP)."""
        terms = self.terms
        if terms.photo and terms.consis and not self.consis_detach:
            groups = ["photo+consis"]
        else:
            groups = [name for name in ("photo", "consis") if getattr(terms, name)]
        groups += ["pi"] if terms.pi else []
        labeled = [name for name in ("style", "sup") if getattr(terms, name)]  # the running statistics' order
        return groups + (["labeled"] if self.batch_labeled and len(labeled) == 2 else labeled)

    def last_group_uses_every_parameter(self) -> bool:
        """Whether the last group's loss reaches every parameter (else DDP must look for unused ones):
        sup and style do through all stages, photo when every stage weighs, consis never (stage 1 only), nor pi
        (stage 3 only: the earlier stages' hypotheses reach it detached)."""
        last = self.groups()[-1]
        return last in LABELED_GROUPS or (last == "photo" and min(self.photo_stage_weights) > 0)

    def run_model(self, imgs: torch.Tensor, batch: dict, num_stages: int = len(STAGES)) -> dict:
        """The model on ``imgs`` with the batch's cameras and hypotheses (under autocast when AMP is on),
        its first ``num_stages`` stages."""
        with torch.autocast(imgs.device.type, dtype=self.amp_dtype, enabled=self.amp_dtype is not None):
            return self.model(imgs, batch["proj_matrices"], batch["depth_values"], num_stages=num_stages)

    def run_pair(self, batch: dict) -> tuple[dict, dict]:
        """The model's outputs on the style variant and on the labeled sample (batch 1 each) as one batch of
        two under per-sample BatchNorm (the outputs, gradients and running statistics of batch-1 passes in
        turn, round-off apart)."""
        if batch["imgs"].shape[0] != 1:
            raise ValueError(f"the labeled pair is batched at batch size 1 only, got {batch['imgs'].shape[0]}")
        shared = {
            "proj_matrices": {stage: m.expand(2, *m.shape[1:]) for stage, m in batch["proj_matrices"].items()},
            "depth_values": batch["depth_values"].expand(2, -1),
        }
        with per_sample_batch_norm(self.model):
            outputs = self.run_model(torch.cat((batch["style_imgs"], batch["imgs"])), shared)
        return sample_outputs(outputs, 0), sample_outputs(outputs, 1)

    def photometric(self, outputs: dict, batch: dict) -> torch.Tensor:
        """Sum over stages of photo_stage_weight x L_photo of the stage's depth (images box-filtered to it)."""
        total = outputs["depth"].new_zeros(())
        for stage, scale, weight in zip(STAGES, STAGE_SCALES, self.photo_stage_weights, strict=True):
            if weight > 0:
                imgs = stage_images(batch["imgs"], scale)
                loss, _ = photometric_loss(
                    imgs[:, 0],
                    imgs[:, 1:],
                    outputs[stage]["depth"].to(imgs.dtype),  # float32 under AMP too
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
                # L_consis alone reads stage 1 only
                with torch.set_grad_enabled("photo" in parts or not self.consis_detach):
                    clean = self.run_model(batch["imgs"], batch, len(STAGES) if "photo" in parts else 1)
            if "photo" in parts:
                result["photo"] = self.photometric(clean, batch)
                if self.terms.consis and "consis" not in parts:
                    result["target"] = clean["stage1"]["log_prob_volume"].detach()
            if "consis" in parts:
                reference = clean if clean is not None else {"stage1": {"log_prob_volume": target}}
                augmented_outputs = self.run_model(augmented, batch, num_stages=1)
                result["consis"] = consistency_loss(reference, augmented_outputs, detach_clean=self.consis_detach)
        elif group == "pi":
            first, second = (self.run_model(views, batch) for views in augmented.unbind(0))
            result["pi"] = pi_model_loss(first, second)
        elif group in LABELED_GROUPS:
            if group == "labeled":
                names, passes = ("style", "sup"), self.run_pair(batch)
            else:
                names, passes = (group,), (self.run_model(batch["style_imgs" if group == "style" else "imgs"], batch),)
            for name, outputs in zip(names, passes, strict=True):
                loss = style_loss if name == "style" else supervised_loss
                result[name], _ = loss(outputs, batch["depth"], batch["mask"], self.stage_weights, self.sup_kind)
        else:
            raise ValueError(f"unknown pass group {group!r}")
        result["loss"] = total_loss({k: v for k, v in result.items() if k in TERM_NAMES}, self.weights)
        return result


LABELED_GROUPS = ("labeled", "style", "sup")  # the pass groups of the labeled stream


CPU_BATCHED_MAX_PIXELS = 160 * 128  # pass_batching "auto" on the CPU: the largest images batched


def batches_labeled_passes(choice: PassBatching, device: torch.device, size: tuple[int, int]) -> bool:
    """Whether the style variant and the labeled sample (images of ``size`` (W, H)) run as one batch of two
    on ``device``: "batched", "sequential", or "auto": on accelerators, and on the CPU up to
    ``CPU_BATCHED_MAX_PIXELS`` (W * H), above which a CPU batch of two is slower than two passes and needs
    more memory (docs/method.md, "Training step"). Batched and sequential passes agree up to float round-off
    only, so the threshold is part of a CPU run's arithmetic: moving it changes the bits of the runs at the
    sizes it moves."""
    if choice != "auto":
        return choice == "batched"
    return device.type != "cpu" or size[0] * size[1] <= CPU_BATCHED_MAX_PIXELS


def sample_outputs(outputs: dict, index: int) -> dict:
    """Sample ``index`` of the model's (nested) outputs, as a batch of one."""
    return {
        key: sample_outputs(value, index) if isinstance(value, dict) else value[index : index + 1]
        for key, value in outputs.items()
    }


@dataclass
class MicroBatch:
    """One micro-batch of each stream (None where the stream is absent), the augmented unlabeled images of
    L_consis (B, V, 3, H, W) and the two augmentations of L_pi (2, B, V, 3, H, W), each None when its term
    is off."""

    labeled: dict | None
    unlabeled: dict | None
    augmented: torch.Tensor | None = None
    pi_views: torch.Tensor | None = None

    def augmented_for(self, group: str) -> torch.Tensor | None:
        """The augmented images pass group ``group`` reads."""
        return self.pi_views if group == "pi" else self.augmented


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
            batch = micro.labeled if group in LABELED_GROUPS else micro.unlabeled
            with synced:
                result = module(group, batch, micro.augmented_for(group), target)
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
