"""`trainer fit` checkpoints: one :class:`Checkpoint` type that is written, read and checked against the
run that wants to continue it, and the global RNG states it carries.

On disk a checkpoint is one ``torch.save`` dict of tensors and plain types (``torch.load(weights_only=True)``
reads it): the official CasMVSNet layout ``{"epoch", "model", "optimizer"}`` (so the official code and
:func:`trainer.model.load_checkpoint` take the model state dict from "model") plus "scheduler" (the lr
schedule and the step it reached), "global_step", "steps_per_epoch", "global_batch", "rng", "config",
"fingerprints" (datasets, split, shard manifest digest), "nonfinite" (skipped steps in total and in a row),
"scaler" ({} without fp16), "format" and "version". Every key is read back: the model, optimizer, scaler,
RNG states and counters are restored, the rest are checked against the resuming run
(:meth:`Checkpoint.check_resumes`), the schedule included, so that a resumed run is exact.

Names: ``model_{epoch:06d}.ckpt`` (epoch 0-based, as the official code) at each epoch end, ``last.ckpt``
otherwise; written atomically (temporary file, then rename) by rank 0.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.errors import DataError
from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from trainer.config import FitConfig, changed_settings
from trainer.schedule import LrSchedule

CHECKPOINT_FORMAT = "sda-mvs-fit"
CHECKPOINT_VERSION = 1
LAST_CHECKPOINT = "last.ckpt"


@dataclass
class Checkpoint:
    """Everything a `trainer fit` checkpoint holds. ``epoch`` is the 0-based epoch of the step
    ``global_step`` (steps done) ended in; ``scheduler`` is :meth:`LrSchedule.record` plus "last_step"
    (= ``global_step``); ``config`` is :func:`trainer.loop.run_record` of the run's config (its settings with
    the effective accumulate and global batch, and the process count)."""

    epoch: int
    model: dict[str, torch.Tensor]
    optimizer: dict[str, Any]
    scheduler: dict[str, Any]
    global_step: int
    steps_per_epoch: int
    global_batch: int
    rng: dict[str, Any]
    config: dict[str, Any]
    fingerprints: dict[str, str | None]
    skipped_total: int
    nonfinite_in_a_row: int
    scaler: dict[str, Any]

    def to_record(self) -> dict[str, Any]:
        """The on-disk dict (the keys of the module doc)."""
        return {
            "epoch": self.epoch,
            "model": self.model,
            "optimizer": self.optimizer,
            "scheduler": self.scheduler,
            "global_step": self.global_step,
            "steps_per_epoch": self.steps_per_epoch,
            "global_batch": self.global_batch,
            "rng": self.rng,
            "config": self.config,
            "fingerprints": self.fingerprints,
            "nonfinite": {"skipped_total": self.skipped_total, "in_a_row": self.nonfinite_in_a_row},
            "scaler": self.scaler,
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
        }

    def save(self, path: Path) -> None:
        """torch.save through a temporary file and a rename."""
        save_torch_atomic(self.to_record(), path)

    @classmethod
    def load(cls, path: Path, map_location: str | torch.device = "cpu") -> Checkpoint:
        """Read a checkpoint of ours (weights_only); DataError naming it when it is not one or lacks a key."""
        record = read_checkpoint_record(path, map_location)
        names = [f.name for f in fields(cls) if f.name not in ("skipped_total", "nonfinite_in_a_row")]
        missing = [name for name in (*names, "nonfinite") if name not in record]
        if missing:
            raise DataError(path, f"checkpoint lacks {', '.join(missing)}")
        counters = record["nonfinite"]
        return cls(
            **{name: record[name] for name in names},
            skipped_total=counters["skipped_total"],
            nonfinite_in_a_row=counters["in_a_row"],
        )

    def check_resumes(
        self,
        path: Path,
        config: FitConfig,
        fingerprints: Mapping[str, str | None],
        global_batch: int,
        steps_per_epoch: int,
        schedule: LrSchedule,
    ) -> None:
        """Refuse (DataError naming ``path``) to continue this checkpoint with a run that differs from the
        one that wrote it: settings (but :data:`trainer.config.RESUMABLE_CHANGES`), data fingerprints,
        global batch and epoch length, lr schedule."""
        changed = changed_settings(self.config, config)
        if changed:
            raise DataError(path, f"was written with other settings: {', '.join(changed)}; resume with the same ones")
        different = sorted(k for k, v in fingerprints.items() if self.fingerprints.get(k) != v)
        if different:
            raise DataError(path, f"was trained on other data ({', '.join(different)} fingerprint differs)")
        if (self.global_batch, self.steps_per_epoch) != (global_batch, steps_per_epoch):
            raise DataError(
                path, f"global batch {self.global_batch} and {self.steps_per_epoch} steps per epoch; this run "
                f"has {global_batch} and {steps_per_epoch} (--global-batch, or batch size x accumulate x processes, "
                "must match)"
            )  # fmt: skip
        expected = {**schedule.record(), "last_step": self.global_step}
        differing = [
            f"{key} {self.scheduler.get(key)!r}, expected {expected.get(key)!r}"
            for key in {**self.scheduler, **expected}
            if self.scheduler.get(key) != expected.get(key)
        ]
        if differing:
            raise DataError(path, f"its lr schedule does not continue as this run's: {'; '.join(differing)}")


def read_checkpoint_record(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw dict of a checkpoint of ours (weights_only load; format and version checked); DataError
    naming it when it is not one."""
    record = load_torch_safely(path, map_location)
    if not isinstance(record, dict) or record.get("format") != CHECKPOINT_FORMAT:
        raise DataError(path, f"not a `trainer fit` checkpoint (format {CHECKPOINT_FORMAT!r})")
    if record.get("version") != CHECKPOINT_VERSION:
        raise DataError(path, f"checkpoint version {record.get('version')}, this code reads {CHECKPOINT_VERSION}")
    return record


def epoch_checkpoint_name(epoch: int) -> str:
    """The official name of the checkpoint written at the end of ``epoch`` (0-based)."""
    return f"model_{epoch:06d}.ckpt"


def newest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint in ``run_dir`` with the highest global step (last.ckpt or model_*.ckpt), or None."""
    candidates = sorted(run_dir.glob("model_[0-9]*.ckpt"))[-1:] + sorted(run_dir.glob(LAST_CHECKPOINT))
    if not candidates:
        return None
    return max(candidates, key=lambda p: read_checkpoint_record(p)["global_step"])


# ------------------------------------------------------------------------------------------ RNG states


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
