"""`trainer fit --resume` with real processes: a run SIGKILLed mid-epoch and resumed starts at its checkpoint's
step + 1 and trains no step twice (its log says so), and ends with the same bits (model and optimizer) and the
same log.jsonl (timings aside) as an uninterrupted run; a resume really loads the checkpoint (one whose
weights were changed on purpose ends elsewhere)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tests.base import REPO, read_log, settings, split_and_shards
from trainer.checkpoint import LAST_CHECKPOINT
from trainer.config import build_config
from trainer.loop import fit


def command(synth_root: Path, split_path: Path, shards: Path, out: Path, *extra: str) -> list[str]:
    """All four terms, batch 2: 10 samples per stream -> 5 steps per epoch; 6 steps cross an epoch end."""
    return [
        sys.executable, "-m", "trainer.cli", "fit", "--data", str(synth_root), "--split", str(split_path),
        "--shards", str(shards), "--out", str(out), "--size", "32x32", "--batch-size", "2", "--max-steps", "6",
        "--checkpoint-every", "2", "--threads", "1", "--no-tensorboard", *extra,
    ]  # fmt: skip


def start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(process: subprocess.Popen) -> str:
    output, _ = process.communicate(timeout=300)
    assert process.returncode == 0, output
    return output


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
    before = (killed / "log.jsonl").read_text().splitlines()  # the killed process's steps, with its timings
    assert len(before) >= reached
    output = finish(start(command(synth_root, split_path, shards, killed, "--resume")))
    assert f"resuming {killed / LAST_CHECKPOINT} at step {reached + 1} of 6" in output
    finish(uninterrupted)
    after = (killed / "log.jsonl").read_text().splitlines()
    # Steps up to the checkpoint are the killed process's records, byte for byte (their "seconds" included):
    # not trained again. The steps after it are new records: trained once, by the resumed process.
    assert after[:reached] == before[:reached]
    assert [json.loads(line)["step"] for line in after] == [1, 2, 3, 4, 5, 6]
    assert all(new != old for new, old in zip(after[reached:], before[reached:], strict=False))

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


def test_a_resume_loads_the_checkpoint_it_names(synth_root, inputs, tmp_path, one_thread):
    """Two copies of a 2-step run, one with its checkpoint's weights changed on purpose, both resumed to 4
    steps: they end with other weights (a resume that ignored the checkpoint would train both alike), and
    the changed one still carries its change's trace."""
    split_path, shards = inputs
    run = settings(synth_root, tmp_path / "kept", split=str(split_path), shards=str(shards), batch_size=2)
    fit(build_config(cli={**run, "max_steps": 2}))
    shutil.copytree(tmp_path / "kept", tmp_path / "changed")
    record = torch.load(tmp_path / "changed" / LAST_CHECKPOINT, weights_only=True)
    name = "feature.conv0.0.conv.weight"
    record["model"][name] += 0.5
    torch.save(record, tmp_path / "changed" / LAST_CHECKPOINT)
    ends = {}
    for copy in ("kept", "changed"):
        result = fit(build_config(cli={**run, "out": str(tmp_path / copy), "max_steps": 4}), resume=True)
        assert result.global_step == 4
        ends[copy] = torch.load(tmp_path / copy / LAST_CHECKPOINT, weights_only=True)["model"]
    assert (ends["changed"][name] - ends["kept"][name]).mean() > 0.4  # Adam moves each weight <= ~lr a step
