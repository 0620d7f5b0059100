"""`trainer fit --resume` with real processes: a run SIGKILLed mid-epoch and resumed ends with the same bits
(model and optimizer) and the same log.jsonl (timings aside) as an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import read_log, split_and_shards

from trainer.checkpoint import LAST_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]


def command(synth_root: Path, split_path: Path, shards: Path, out: Path, *extra: str) -> list[str]:
    """All four terms, batch 2: 10 samples per stream -> 5 steps per epoch; 6 steps cross an epoch end."""
    return [
        sys.executable, "-m", "trainer.cli", "fit", "--data", str(synth_root), "--split", str(split_path),
        "--shards", str(shards), "--out", str(out), "--size", "32x32", "--batch-size", "2", "--max-steps", "6",
        "--checkpoint-every", "2", "--threads", "1", "--no-tensorboard", *extra,
    ]  # fmt: skip


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(process: subprocess.Popen) -> None:
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output


@pytest.fixture(scope="module")
def inputs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return split_and_shards(synth_root, tmp_path_factory.mktemp("inputs"))


def test_sigkilled_run_resumes_to_the_same_bits(synth_root, inputs, tmp_path):
    split_path, shards = inputs
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    uninterrupted = start(command(synth_root, split_path, shards, whole))  # runs beside the killed one
    victim = start(command(synth_root, split_path, shards, killed))
    deadline = time.monotonic() + 240
    while not (killed / LAST_CHECKPOINT).exists():  # appears complete (written to a temp name, then renamed)
        assert victim.poll() is None and time.monotonic() < deadline, "the run ended before its first checkpoint"
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL
    reached = torch.load(killed / LAST_CHECKPOINT, weights_only=True)["global_step"]
    assert reached < 6, "killed too late to test a resume"
    finish(start(command(synth_root, split_path, shards, killed, "--resume")))
    finish(uninterrupted)

    a = torch.load(whole / LAST_CHECKPOINT, weights_only=True)
    b = torch.load(killed / LAST_CHECKPOINT, weights_only=True)
    assert a["global_step"] == b["global_step"] == 6
    assert a["model"].keys() == b["model"].keys()
    for name in a["model"]:
        assert torch.equal(a["model"][name], b["model"][name]), name
    for key, state in a["optimizer"]["state"].items():
        for name, value in state.items():
            assert torch.equal(value, b["optimizer"]["state"][key][name]), (key, name)
    assert sorted(p.name for p in killed.glob("*.ckpt")) == sorted(p.name for p in whole.glob("*.ckpt"))

    def timeless(run: Path) -> list[dict]:
        return [{k: v for k, v in record.items() if k != "seconds"} for record in read_log(run)]

    assert len(timeless(killed)) == 6 and timeless(killed) == timeless(whole)
    resumed, reference = (json.loads((run / "config.json").read_text()) for run in (killed, whole))
    assert resumed.pop("out") == str(killed) and reference.pop("out") == str(whole) and resumed == reference
