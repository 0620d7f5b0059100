"""What a run reads when: the two sample streams cut into epochs, steps and micro-batches, the lr schedule,
and the seeds every random draw is taken under.

Streams and epochs
- Two sample streams: the labeled one (GT depth, and a style variant from the shards when the style term is
  on) and the unlabeled one (no GT used). Either may be absent (``labels="none"``: no labeled stream;
  ``labels="all"``: no unlabeled stream unless ``unlabeled_data`` names one).
- A step consumes one global batch of G = batch_size x accumulate x world_size samples from EACH stream;
  ``global_batch`` fixes G whatever the process count, and each process accumulates G / (world_size x
  batch_size) micro-batches (:meth:`BatchPlan.for_run`).
  steps per epoch = ceil(max(len(labeled), len(unlabeled)) / G): an epoch is one pass over the larger stream.
  Within epoch e a stream is read as the concatenation of fresh shuffles (shuffle c of epoch e is
  ``torch.randperm`` under the seed (seed, stream, e, c)): the larger stream is read once (its last batch
  padded from the next shuffle), the smaller one cycled with a fresh shuffle per cycle.
- Position k of step s in epoch (k = s*G + slot*B + b, b < B) goes to micro-batch ``slot = micro*world + rank``:
  rank r takes micro-batches r, r + world, ...; so (world 2, accumulate 1) and (world 1, accumulate 2) see
  the same micro-batches in the same roles.

The lr is CasMVSNet's WarmupMultiStepLR as a pure function of the global step (0-based, skipped steps
included), milestones given in epochs and turned into steps.

Randomness: every shuffle, style-variant choice and augmentation (L_consis's copy; L_pi's two, sides 0 and 1:
:meth:`trainer.loop.TrainingLoop.augmentations`) is a pure function of (seed, stream or purpose, epoch/cycle,
global step, micro-batch slot, side) through explicit generators (:func:`common.runtime.seeding.seeded_generator`), so a
resumed run is exact by construction; the global RNG states are saved and restored as well (rank 0's,
:mod:`trainer.checkpoint`).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from common.runtime.seeding import derive_seed, seeded_generator
from trainer.config import FitConfig, flag_of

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

    @classmethod
    def for_run(cls, config: FitConfig, world_size: int, called: Callable[[str], str] = flag_of) -> BatchPlan:
        """The plan of ``config`` on ``world_size`` processes: with ``global_batch`` set, each process
        accumulates global_batch / (world_size x batch_size) micro-batches; without it, ``accumulate``
        (default 1). ValueError, naming the settings as ``called`` names them (default: their flags), for a
        global batch that world_size x batch_size does not divide and for an ``accumulate`` that gives
        another global batch."""
        if config.global_batch is None:
            return cls(config.batch_size, config.accumulate or 1, world_size)
        per_micro = world_size * config.batch_size
        accumulate, left = divmod(config.global_batch, per_micro)
        split = f"{world_size} process(es) x batch size {config.batch_size}"
        if left:
            raise ValueError(
                f"{called('global_batch')} {config.global_batch} is not a multiple of {split} = {per_micro}: "
                "the processes cannot accumulate a whole number of micro-batches each"
            )
        if config.accumulate is not None and config.accumulate != accumulate:
            raise ValueError(
                f"{called('accumulate')} {config.accumulate} disagrees with {called('global_batch')} "
                f"{config.global_batch}, which makes it {accumulate} on {split}; give only one of them"
            )
        return cls(config.batch_size, accumulate, world_size)

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.accumulate * self.world_size

    def describe(self) -> str:
        """The effective values, as a run prints them at its start."""
        return (
            f"global batch {self.global_batch} = {self.world_size} process(es) x batch size {self.batch_size} "
            f"x accumulate {self.accumulate}"
        )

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


# ------------------------------------------------------------------------------------------ lr schedule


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


@dataclass(frozen=True)
class LrSchedule:
    """The run's learning rate: ``base_lr`` x :func:`lr_factor` with milestones in steps."""

    base_lr: float
    milestone_steps: tuple[int, ...]
    gamma: float
    warmup_steps: int
    warmup_factor: float

    @classmethod
    def for_run(cls, config: FitConfig, steps_in_epoch: int) -> LrSchedule:
        """The schedule ``config`` asks for, its epoch milestones turned into steps."""
        milestones = tuple(milestone_steps(config.milestones, steps_in_epoch))
        return cls(config.lr, milestones, config.lr_gamma, config.warmup_steps, config.warmup_factor)

    def lr(self, step: int) -> float:
        """The lr of iteration ``step`` (0-based global step)."""
        return self.base_lr * lr_factor(step, self.milestone_steps, self.gamma, self.warmup_steps, self.warmup_factor)

    def record(self) -> dict[str, Any]:
        """The schedule as plain types (a checkpoint's "scheduler" record, without its "last_step")."""
        return {
            "kind": "warmup_multistep",
            "base_lr": self.base_lr,
            "milestone_steps": list(self.milestone_steps),
            "gamma": self.gamma,
            "warmup_steps": self.warmup_steps,
            "warmup_factor": self.warmup_factor,
        }
