"""The semi-supervised step's independent reference, shared by tests/trainer/test_objective.py (CPU, float64) and
bench.gpu_check (on the device): the four passes of Eq. 13 in turn (clean, augmented, style variant, labeled
sample), each with its own backward, computed from the model and the loss functions alone, and the
micro-batches both feed it (labeled samples of a dataset with a tinted style variant, unlabeled ones with
their augmented images).

:func:`sequential_reference` leaves the reference gradient in the model's ``.grad`` and returns the mean
terms; a caller runs :func:`trainer.objective.train_step` on a copy of the same model and compares terms,
gradients and BatchNorm running buffers (:func:`step_differences`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from common.data.datasets import MVSDataset
from trainer.augment import AugmentConfig, augment_views
from trainer.config import FitConfig
from trainer.losses import (
    Terms,
    consistency_loss,
    photometric_loss,
    split_cameras,
    style_loss,
    supervised_loss,
)
from trainer.model import STAGE_SCALES, STAGES, CascadeMVSNet
from trainer.objective import MicroBatch, stage_images

STYLE_TINT = (0.8, 1.0, 1.2)  # the style variant of a labeled sample: its images tinted per channel


def cast(value: object, dtype: torch.dtype, device: torch.device | str = "cpu") -> object:
    """Floating tensors of a (nested) sample dict in ``dtype``, every tensor on ``device``."""
    if isinstance(value, dict):
        return {key: cast(item, dtype, device) for key, item in value.items()}
    if not isinstance(value, torch.Tensor):
        return value
    return value.to(device, dtype) if value.is_floating_point() else value.to(device)


def dataset_micro_batches(
    root: Path,
    count: int,
    dtype: torch.dtype,
    batch: int = 1,
    *,
    size: tuple[int, int],
    device: torch.device | str = "cpu",
) -> list[MicroBatch]:
    """``count`` micro-batches of ``batch`` samples per stream from the dataset at ``root`` (images resized
    to ``size``, W x H): labeled samples with a tinted style variant, the next ones as the unlabeled samples
    (no GT) and their augmented images (drawn on the CPU, so every device gets the same ones)."""
    dataset = MVSDataset(root, size=size)
    batches = []
    for index in range(count):
        first = 2 * batch * index
        labeled = torch.utils.data.default_collate([dataset[first + k] for k in range(batch)])
        labeled["style_imgs"] = (labeled["imgs"] * torch.tensor(STYLE_TINT)[:, None, None]).clamp(0, 1)
        unlabeled = torch.utils.data.default_collate([dataset[first + batch + k] for k in range(batch)])
        del unlabeled["depth"], unlabeled["mask"]
        augmented = augment_views(unlabeled["imgs"], AugmentConfig(), torch.Generator().manual_seed(index))
        batches.append(
            MicroBatch(cast(labeled, dtype, device), cast(unlabeled, dtype, device), augmented.to(device, dtype))
        )
    return batches


def sequential_reference(
    model: CascadeMVSNet, terms: Terms, config: FitConfig, batches: list[MicroBatch]
) -> dict[str, float]:
    """Mean terms over ``batches``; leaves in ``model``'s .grad the gradient of the Eq. 13 loss divided by the
    number of micro-batches, from four passes per micro-batch (of its batch size), each with its own backward.
    Passes whose outputs only L_consis reads (the augmented one, a no-grad clean target) run stage 1 alone."""

    def run(imgs: torch.Tensor, batch: dict, num_stages: int = 3) -> dict:
        return model(imgs, batch["proj_matrices"], batch["depth_values"], num_stages=num_stages)

    def backward(name: str, value: torch.Tensor) -> None:
        sums[name] = sums.get(name, 0.0) + value.item() / len(batches)
        (getattr(config, f"{name}_weight") * value / len(batches)).backward(retain_graph=True)

    sums: dict[str, float] = {}
    model.zero_grad(set_to_none=True)
    for micro in batches:
        lab, unl = micro.labeled, micro.unlabeled
        if terms.photo or terms.consis:
            with torch.set_grad_enabled(terms.photo or not config.consis_detach):
                clean = run(unl["imgs"], unl, 3 if terms.photo else 1)
            if terms.photo:
                photo = 0.0
                for stage, scale, weight in zip(STAGES, STAGE_SCALES, config.photo_stage_weights, strict=True):
                    imgs = stage_images(unl["imgs"], scale)
                    cameras = split_cameras(unl["proj_matrices"][stage])
                    depth = clean[stage]["depth"]
                    loss, _ = photometric_loss(
                        imgs[:, 0], imgs[:, 1:], depth, *cameras, config.ssim_weight, config.smooth_weight
                    )
                    photo = photo + weight * loss
                backward("photo", photo)
            if terms.consis:
                augmented = run(micro.augmented, unl, 1)
                backward("consis", consistency_loss(clean, augmented, detach_clean=config.consis_detach))
        if terms.style:
            styled = run(lab["style_imgs"], lab)
            backward("style", style_loss(styled, lab["depth"], lab["mask"], config.stage_weights, config.sup_kind)[0])
        if terms.sup:
            outputs = run(lab["imgs"], lab)
            backward(
                "sup", supervised_loss(outputs, lab["depth"], lab["mask"], config.stage_weights, config.sup_kind)[0]
            )
    return sums


@dataclass(frozen=True)
class StepDifferences:
    """How far a step's model (``.grad`` and buffers after it) lies from the reference's: per quantity, the
    largest excess of |a - b| over ``atol + rtol * |b|`` (<= 0: within tolerance) and the largest |a - b|."""

    terms: dict[str, float]
    grad_excess: float
    grad_max_abs: float
    buffer_excess: float
    buffer_max_abs: float
    unexpected_grads: list[str]

    def within(self) -> bool:
        return self.grad_excess <= 0 and self.buffer_excess <= 0 and not self.unexpected_grads


def _excess(a: torch.Tensor, b: torch.Tensor, rtol: float, atol: float) -> tuple[float, float]:
    diff = (a.double() - b.double()).abs()
    return float((diff - atol - rtol * b.double().abs()).max()), float(diff.max())


def step_differences(
    stepped: CascadeMVSNet,
    reference: CascadeMVSNet,
    terms: dict[str, float],
    expected: dict[str, float],
    grad_tol: tuple[float, float],
    buffer_tol: tuple[float, float],
) -> StepDifferences:
    """Terms (relative differences), gradients and buffers of ``stepped`` against ``reference``; tolerances
    as (rtol, atol). A parameter no enabled term reaches in the reference must have no (or a zero) gradient."""
    grad, buffer, unexpected = [(float("-inf"), 0.0)], [(float("-inf"), 0.0)], []
    for (name, a), b in zip(stepped.named_parameters(), reference.parameters(), strict=True):
        if b.grad is None:
            if a.grad is not None and a.grad.any():
                unexpected.append(name)
        else:
            grad.append(_excess(a.grad, b.grad, *grad_tol))
    for a, b in zip(stepped.buffers(), reference.buffers(), strict=True):
        if a.is_floating_point():
            buffer.append(_excess(a, b, *buffer_tol))
    relative = {name: abs(terms[name] - value) / max(abs(value), 1e-12) for name, value in expected.items()}
    return StepDifferences(
        relative,
        max(e for e, _ in grad),
        max(d for _, d in grad),
        max(e for e, _ in buffer),
        max(d for _, d in buffer),
        unexpected,
    )
