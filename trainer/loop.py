"""`trainer fit`: CasMVSNet trained with the SDA-MVS objective (paper Eq. 13), resumable and DDP-ready.

The run is assembled here from its parts: the streams (:mod:`trainer.data`), their epochs, steps and lr
(:mod:`trainer.schedule`), the objective and its step (:mod:`trainer.objective`), checkpoints
(:mod:`trainer.checkpoint`) and the log (:mod:`trainer.runlog`); :func:`fit` runs it.

- Non-finite steps are skipped (no update; the lr still follows the step count); ``max_nonfinite`` skipped
  steps in a row stop the run (:class:`NonFiniteLoss`), keeping the last checkpoint written before the streak.
- Checkpoints: ``model_{epoch:06d}.ckpt`` at each epoch end, ``last.ckpt`` every ``checkpoint_every`` steps
  and at the run's last step when that is not an epoch end; none during a non-finite streak. ``resume``
  continues from the newest (highest global step) after checking that it belongs to this run, prints
  "resuming CHECKPOINT at step N of TOTAL" (N: its step + 1, the first one trained now) and truncates
  log.jsonl after it; on the CPU the resumed run is bit-identical to an uninterrupted one (CUDA kernels need
  not be deterministic). Without ``resume`` a run directory holding checkpoints is refused.
- Distributed: under torchrun (WORLD_SIZE > 1 in the environment) the objective runs in
  DistributedDataParallel (gloo on CPU, nccl on CUDA; :func:`common.runtime.distributed.start_process`).
  BatchNorm running buffers follow DDP's ``broadcast_buffers``: rank 0's are broadcast before each forward,
  so rank 0's (saved) buffers hold its own micro-batches' statistics only, while parameters are identical
  on all ranks. Rank 0 alone writes config.json, the log and checkpoints.
- The global batch: ``global_batch`` (or batch size x accumulate x processes) is split over the processes
  (:meth:`trainer.schedule.BatchPlan.for_run`); rank 0 prints the effective values at the start ("global
  batch G = N process(es) x batch size B x accumulate A"), and config.json and every checkpoint's config
  record them (accumulate, global_batch, processes). A resumed run must have the checkpoint's global batch,
  however its processes reach it.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from itertools import repeat
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, default_collate
from tqdm import tqdm

from common.data.io import write_text_atomic
from common.errors import DataError
from common.runtime.distributed import Process, start_process
from common.runtime.outputs import lock_output_dir
from common.runtime.precision import amp_dtype
from common.runtime.seeding import seeded_generator
from common.runtime.threads import intra_op_threads
from trainer.augment import augment_views
from trainer.checkpoint import (
    LAST_CHECKPOINT,
    Checkpoint,
    epoch_checkpoint_name,
    newest_checkpoint,
    restore_rng_states,
    rng_states,
)
from trainer.config import FitConfig, to_record
from trainer.cpu_kernels import backend_used
from trainer.data import TrainingData, open_training_data
from trainer.losses import TERM_NAMES
from trainer.model import CascadeMVSNet, load_checkpoint
from trainer.objective import MicroBatch, SemiSupervisedObjective, train_step
from trainer.runlog import RunLog, finite_or_none
from trainer.schedule import BatchPlan, LrSchedule, micro_batches, steps_per_epoch

CONFIG_NAME = "config.json"


class NonFiniteLoss(RuntimeError):
    """Too many non-finite steps in a row: the run stopped (its last good checkpoint is kept)."""


def to_device(batch: Any, device: torch.device) -> Any:
    """Tensors of a (nested) collated batch moved to ``device``; everything else as is."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {key: to_device(value, device) for key, value in batch.items()}
    return batch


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
        model = CascadeMVSNet(cost_volume=config.cost_volume)
    if config.init is not None and load_init:
        model.load_state_dict(load_checkpoint(config.init), strict=True)
    return model


def fit(config: FitConfig, resume: bool = False) -> FitResult:
    """Train as ``config`` says (see the module doc); ``resume`` continues from the newest checkpoint in
    ``config.out`` (or starts fresh when there is none). Raises DataError / ValueError for bad input before
    training, :class:`NonFiniteLoss` when the run diverges."""
    with intra_op_threads(config.threads):
        process = start_process(config.device)
        try:
            return _fit(config, resume, process)
        finally:
            if process.world_size > 1:
                dist.destroy_process_group()


def _fit(config: FitConfig, resume: bool, process: Process) -> FitResult:
    plan = BatchPlan.for_run(config, process.world_size)
    config = replace(config, accumulate=plan.accumulate, global_batch=plan.global_batch)  # the effective values
    cost_volume = backend_used(config.cost_volume, process.device)  # ValueError for cpu-kernel where it cannot run
    if process.is_main:
        print(plan.describe(), flush=True)
        print(f"cost volume: {cost_volume} (--cost-volume {config.cost_volume})", flush=True)
    data = open_training_data(config)
    lengths = {"labeled": len(data.labeled or ()), "unlabeled": len(data.unlabeled or ())}
    epoch_steps = steps_per_epoch(lengths["labeled"], lengths["unlabeled"], plan.global_batch)
    schedule = LrSchedule.for_run(config, epoch_steps)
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
        state = restore(checkpoint, config, data, plan, epoch_steps, schedule, model, optimizer, scaler)
        if process.is_main:
            print(f"resuming {checkpoint} at step {state.global_step + 1} of {total_steps}", flush=True)
    module: nn.Module = objective
    if process.world_size > 1:
        module = nn.parallel.DistributedDataParallel(
            objective,
            device_ids=[process.device.index] if process.device.type == "cuda" else None,
            find_unused_parameters=not objective.last_group_uses_every_parameter(),
        )
    with lock_output_dir(run_dir) if process.is_main else contextlib.nullcontext():  # one writer per run dir
        if process.is_main:
            write_text_atomic(run_dir / CONFIG_NAME, json.dumps(run_record(config, plan), indent=1) + "\n")
        log = RunLog(run_dir, state.global_step, process.is_main, config.tensorboard)
        loop = TrainingLoop(config, data, plan, process, module, objective, optimizer, scaler, epoch_steps, schedule)
        try:
            checkpoint = loop.run(state, total_steps, log) or checkpoint
        finally:
            log.close()
    return FitResult(model, state.global_step, state.global_step // epoch_steps, state.skipped_total, checkpoint)


def run_record(config: FitConfig, plan: BatchPlan) -> dict[str, Any]:
    """What config.json and a checkpoint's "config" hold: the settings with their effective accumulate and
    global batch, and the process count ("processes") the run trained on."""
    return {**to_record(config), "processes": plan.world_size}


def restore(
    path: Path,
    config: FitConfig,
    data: TrainingData,
    plan: BatchPlan,
    epoch_steps: int,
    schedule: LrSchedule,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
) -> RunState:
    """Load a checkpoint into the model, optimizer and scaler and restore the RNG states, after checking
    that it belongs to this run (:meth:`Checkpoint.check_resumes`); DataError naming it otherwise.
    Read onto the CPU (RNG states must live there); load_state_dict moves the rest to the model's device."""
    saved = Checkpoint.load(path)
    saved.check_resumes(path, config, data.fingerprints, plan.global_batch, epoch_steps, schedule)
    model.load_state_dict(saved.model, strict=True)
    optimizer.load_state_dict(saved.optimizer)
    if saved.scaler:
        scaler.load_state_dict(saved.scaler)
    restore_rng_states(saved.rng)
    return RunState(saved.global_step, saved.skipped_total, saved.nonfinite_in_a_row)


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
    schedule: LrSchedule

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
                key = (epoch * self.epoch_steps + step, self.plan.slot(micro, self.process.rank))
                self.add_control_style_images(labeled, *key)
                batches.append(MicroBatch(labeled, unlabeled, *self.augmentations(unlabeled, *key)))
            yield batches

    def add_control_style_images(self, labeled: dict | None, global_step: int, slot: int) -> None:
        """Set the labeled micro-batch's "style_imgs" (B, V, 3, H, W) for a control of ``--style-images``
        (the shards' variants are loaded with the sample instead): unstyled, its own images; jitter, its
        images under L_consis's augmentation, drawn under (seed, "style-jitter", global step, slot)."""
        choice = self.config.style_images
        if labeled is None or not self.data.terms.style or choice == "shards":
            return
        if choice == "unstyled":
            labeled["style_imgs"] = labeled["imgs"]
        else:
            generator = seeded_generator(self.config.seed, "style-jitter", global_step, slot)
            labeled["style_imgs"] = augment_views(labeled["imgs"], self.config.augment_config(), generator)

    def augmentations(
        self, unlabeled: dict | None, global_step: int, slot: int
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The augmented copies of the unlabeled micro-batch in ``slot`` of ``global_step``: L_consis's
        (B, V, 3, H, W), drawn under (seed, "augment", global step, slot), and L_pi's two stacked
        (2, B, V, 3, H, W), drawn under (seed, "pi", global step, slot, side) for sides 0 and 1; None for a
        term that is off. The keys are every draw's record: the same on any process count."""
        terms, augment = self.data.terms, self.config.augment_config()

        def augmented(*keys: str | int) -> torch.Tensor:
            return augment_views(unlabeled["imgs"], augment, seeded_generator(self.config.seed, *keys))

        consis = augmented("augment", global_step, slot) if terms.consis else None
        pi = torch.stack([augmented("pi", global_step, slot, side) for side in (0, 1)]) if terms.pi else None
        return consis, pi

    def step(self, state: RunState, epoch: int, batches: list[MicroBatch]) -> dict[str, Any]:
        """One optimizer step at ``state.global_step``; updates the counters and returns the log record
        (its "seconds", the step's wall time with its data loading, checkpoint writes excluded, is filled in
        by :meth:`run`)."""
        lr = self.schedule.lr(state.global_step)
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
        Checkpoint(
            epoch=epoch,
            model=self.objective.model.state_dict(),
            optimizer=self.optimizer.state_dict(),
            scheduler={**self.schedule.record(), "last_step": state.global_step},
            global_step=state.global_step,
            steps_per_epoch=self.epoch_steps,
            global_batch=self.plan.global_batch,
            rng=rng_states(),
            config=run_record(self.config, self.plan),
            fingerprints=dict(self.data.fingerprints),
            skipped_total=state.skipped_total,
            nonfinite_in_a_row=state.nonfinite_in_a_row,
            scaler=self.scaler.state_dict() if self.scaler.is_enabled() else {},
        ).save(path)
        return path
