"""bench.gpu_check (`make gpu-check`) tested where there is no GPU: ``--device cpu --small`` runs every part at
tiny sizes and the JSON file must hold each of them, passed, with finite figures (fp16 skipped: trainer fit
refuses it off CUDA); the command line's refusals. The whole run takes about 2.5 minutes on the project's
2-core machine (17 parts, two torchrun children, the stage CLIs), so it is marked slow (``make test-all``);
with the official CasMVSNet at work/official/CasMVSNet (never committed) it is timed beside ours too."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from tests.base import REPO

OFFICIAL = REPO / "work" / "official" / "CasMVSNet"
PARTS = [
    "setup", "fit-ae", "sparse", "fit-spn", "render", "fit fp32", "fit bf16", "fit fp16", "predict", "fuse",
    "cpu vs device", "batched vs sequential", "ddp", "timing supervised", "timing semi", "timing inference",
    "timing render",
]  # fmt: skip
SKIPPED_ON_CPU = {"fit fp16": "fp16 off CUDA"}


def gpu_check(*args: object, timeout: float = 60) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "bench.gpu_check", *map(str, args)]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def numbers(value: object) -> list[float]:
    """Every number in a (nested) figure."""
    if isinstance(value, dict):
        return [n for item in value.values() for n in numbers(item)]
    if isinstance(value, list):
        return [n for item in value for n in numbers(item)]
    return [float(value)] if isinstance(value, int | float) and not isinstance(value, bool) else []


@pytest.mark.slow
def test_small_cpu_run_records_every_part_passed_with_finite_figures(tmp_path):
    out = tmp_path / "check.json"
    official = ["--official", OFFICIAL] if OFFICIAL.is_dir() else []
    done = gpu_check("--device", "cpu", "--small", "--out", out, *official, timeout=1200)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    record = json.loads(out.read_text())
    assert list(record["parts"]) == PARTS and record["passed"]
    for name, part in record["parts"].items():
        if name in SKIPPED_ON_CPU:
            assert part["status"] == "skipped" and SKIPPED_ON_CPU[name] in part["error"], name
            continue
        assert part["status"] == "ok" and part["error"] is None, (name, part["error"])
        assert part["figures"], name
        values = numbers(part["figures"])
        assert all(math.isfinite(v) for v in values), (name, part["figures"])
        assert f"== {name}: ok" in "\n".join(record["printed"])
    tolerances = record["parts"]["cpu vs device"]["tolerances"]
    assert tolerances["tf32"] == "off" and tolerances["loss_rtol"] > 0
    assert record["parts"]["ddp"]["figures"]["(b) DDP gloo world 1: params max abs diff"] == 0.0  # the CPU: bits
    environment = record["environment"]
    assert environment["torch"] and environment["device"] == "cpu" and environment["small"]
    assert environment["gpu"] is None and record["goals"] == {
        "all": "not measured: the goals are about a GPU at full sizes"
    }
    if official:
        assert "speed-up over the official" in record["parts"]["timing supervised"]["figures"]
        assert "speed-up over the official" in record["parts"]["timing inference"]["figures"]


def test_help_and_refusals():
    shown = gpu_check("--help")
    assert shown.returncode == 0 and "--official" in shown.stdout and ">= 3x as fast as the official" in shown.stdout
    unknown = gpu_check("--device", "cpu", "--only", "nothing")
    assert (
        unknown.returncode == 2
        and "unknown part(s) ['nothing']" in unknown.stderr
        and "timing render" in unknown.stderr
    )
    missing = gpu_check("--device", "cpu", "--official", REPO / "nowhere")
    assert missing.returncode == 2 and "no models/cas_mvsnet.py there" in missing.stderr
