"""trainer.checkpoint: the Checkpoint type round-trips every field through a weights_only file in the official
layout, refuses files that are not ours, and refuses to resume a run that differs from the one that wrote it
(each refusal names the file and what differs); the global RNG states come back exactly."""

from __future__ import annotations

import dataclasses
import random
from typing import Any

import numpy as np
import pytest
import torch

from common.errors import DataError
from trainer.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    Checkpoint,
    read_checkpoint_record,
    restore_rng_states,
    rng_states,
)
from trainer.config import FitConfig, build_config, to_record
from trainer.model import CascadeMVSNet, load_checkpoint
from trainer.schedule import LrSchedule

STEPS_PER_EPOCH = 5
GLOBAL_BATCH = 4
FINGERPRINTS = {"dataset": "d" * 64, "unlabeled_dataset": None, "split": "s" * 64, "shards": "m" * 64}


def run_config(**overrides: object) -> FitConfig:
    return build_config(cli={"data": "D", "out": "O", "milestones": "1,2", "warmup_steps": 3, **overrides})


def run_schedule(config: FitConfig) -> LrSchedule:
    return LrSchedule.for_run(config, STEPS_PER_EPOCH)


def trained_state() -> tuple[CascadeMVSNet, torch.optim.Optimizer]:
    """A model and an Adam optimizer after one real step (so the optimizer has per-parameter state)."""
    torch.manual_seed(0)
    model = CascadeMVSNet()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    for parameter in model.parameters():
        parameter.grad = torch.ones_like(parameter)
    optimizer.step()
    return model, optimizer


@pytest.fixture(scope="module")
def checkpoint() -> Checkpoint:
    config = run_config()
    model, optimizer = trained_state()
    return Checkpoint(
        epoch=1,
        model=model.state_dict(),
        optimizer=optimizer.state_dict(),
        scheduler={**run_schedule(config).record(), "last_step": 7},
        global_step=7,
        steps_per_epoch=STEPS_PER_EPOCH,
        global_batch=GLOBAL_BATCH,
        rng=rng_states(),
        config=to_record(config),
        fingerprints=dict(FINGERPRINTS),
        skipped_total=2,
        nonfinite_in_a_row=1,
        scaler={"scale": 1024.0, "growth_factor": 2.0, "backoff_factor": 0.5, "growth_interval": 2000},
    )


def assert_same(a: Any, b: Any, where: str) -> None:
    """Equal values, tensors bit for bit (with their dtype), containers element by element."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), where
        for index, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{index}]")
    else:
        assert type(a) is type(b) and a == b, (where, a, b)


def test_round_trip_keeps_every_field(checkpoint, tmp_path):
    path = tmp_path / "last.ckpt"
    checkpoint.save(path)
    loaded = Checkpoint.load(path)
    for field in dataclasses.fields(Checkpoint):
        assert_same(getattr(checkpoint, field.name), getattr(loaded, field.name), field.name)
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]  # written through a temporary, renamed


def test_the_file_is_weights_only_in_the_official_layout(checkpoint, tmp_path):
    path = tmp_path / "model_000001.ckpt"
    checkpoint.save(path)
    record = torch.load(path, weights_only=True)
    assert list(record)[:3] == ["epoch", "model", "optimizer"]  # the official CasMVSNet keys
    assert record["format"] == CHECKPOINT_FORMAT and record["version"] == CHECKPOINT_VERSION
    assert record["nonfinite"] == {"skipped_total": 2, "in_a_row": 1}
    model = CascadeMVSNet()
    model.load_state_dict(load_checkpoint(path), strict=True)  # what predict and the official code read
    for name, value in model.state_dict().items():
        assert torch.equal(value, checkpoint.model[name]), name


def test_check_resumes_accepts_the_same_run_and_resumable_changes(checkpoint, tmp_path):
    config = run_config(max_steps=50, epochs=3, workers=2)  # settings a resume may change
    checkpoint.check_resumes(tmp_path / "c", config, FINGERPRINTS, GLOBAL_BATCH, STEPS_PER_EPOCH, run_schedule(config))


def test_a_checkpoint_older_than_a_setting_resumes_at_its_default(checkpoint, tmp_path):
    """A record without pi_weight (written before the setting existed) continues a run at the default and
    is refused with another value, naming the setting."""
    older = dataclasses.replace(checkpoint, config={k: v for k, v in checkpoint.config.items() if k != "pi_weight"})
    config = run_config()
    older.check_resumes(tmp_path / "c", config, FINGERPRINTS, GLOBAL_BATCH, STEPS_PER_EPOCH, run_schedule(config))
    other = run_config(pi_weight=0.5)
    with pytest.raises(DataError, match="was written with other settings: pi_weight"):
        older.check_resumes(tmp_path / "c", other, FINGERPRINTS, GLOBAL_BATCH, STEPS_PER_EPOCH, run_schedule(other))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"config": {"lr": 0.5}}, "was written with other settings: lr; resume with the same ones"),
        ({"fingerprints": {"split": "0" * 64}}, r"was trained on other data \(split fingerprint differs\)"),
        ({"global_batch": 8}, "global batch 4 and 5 steps per epoch; this run has 8 and 5"),
        ({"steps_per_epoch": 6}, "global batch 4 and 5 steps per epoch; this run has 4 and 6"),
        (
            {"schedule": {"milestone_steps": (5, 11)}},
            r"lr schedule does not .*: milestone_steps \[5, 10\], expected \[5, 11\]$",
        ),
        ({"schedule": {"last_step": 6}}, "lr schedule does not continue as this run's: last_step 6, expected 7$"),
    ],
)
def test_check_resumes_refuses_a_different_run_naming_the_file(checkpoint, tmp_path, change, match):
    config = run_config(**change.get("config", {}))
    fingerprints = {**FINGERPRINTS, **change.get("fingerprints", {})}
    schedule = run_schedule(config)
    saved = checkpoint
    if "schedule" in change:
        edits = change["schedule"]
        if "last_step" in edits:  # a record whose step disagrees with the checkpoint's
            saved = dataclasses.replace(checkpoint, scheduler={**checkpoint.scheduler, **edits})
        else:
            schedule = dataclasses.replace(schedule, **edits)
    global_batch = change.get("global_batch", GLOBAL_BATCH)
    epoch_steps = change.get("steps_per_epoch", STEPS_PER_EPOCH)
    path = tmp_path / "last.ckpt"
    with pytest.raises(DataError, match=match) as caught:
        saved.check_resumes(path, config, fingerprints, global_batch, epoch_steps, schedule)
    assert caught.value.path == path


def test_load_refuses_files_that_are_not_complete_checkpoints_of_ours(checkpoint, tmp_path):
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a torch file")
    official = tmp_path / "official.ckpt"
    torch.save({"epoch": 0, "model": checkpoint.model, "optimizer": {}}, official)
    newer = tmp_path / "newer.ckpt"
    torch.save({**checkpoint.to_record(), "version": CHECKPOINT_VERSION + 1}, newer)
    partial = tmp_path / "partial.ckpt"
    torch.save({k: v for k, v in checkpoint.to_record().items() if k not in ("scheduler", "nonfinite")}, partial)
    for path, match in [
        (garbage, "is not a checkpoint of ours"),
        (official, "not a `trainer fit` checkpoint"),
        (newer, f"checkpoint version {CHECKPOINT_VERSION + 1}, this code reads {CHECKPOINT_VERSION}"),
        (partial, "checkpoint lacks scheduler, nonfinite"),
    ]:
        with pytest.raises(DataError, match=match) as caught:
            Checkpoint.load(path)
        assert caught.value.path == path
    assert read_checkpoint_record(partial)["global_step"] == 7  # what newest_checkpoint reads is there


def test_rng_states_restore_every_global_generator(tmp_path):
    states = rng_states()
    first = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002 (the legacy global RNG is saved)
    restore_rng_states(states)
    again = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1]) and first[2] == again[2]
    path = tmp_path / "rng.pt"
    torch.save(states, path)
    restore_rng_states(torch.load(path, weights_only=True))  # plain types and tensors only
    assert torch.equal(torch.rand(3), first[0])
