"""`make gpu-check`: every stage on the device, CPU against the device, the batched semi-supervised step, DDP
and the timings of issue 27, in one script that keeps everything it prints in a JSON file.

Run: ``python -m bench.gpu_check [--device cuda] [--out work/gpu-check.json] [--official DIR] [--small]``
(``make gpu-check``, ``make gpu-check OFFICIAL=DIR``). ``--official DIR`` is a checkout of the official code's
``CasMVSNet`` folder (alibaba/cascade-stereo; ``from models import CascadeMVSNet, cas_mvsnet_loss``,
refinement off): the timings then run it beside ours on the same inputs. It is never committed; get it with
``git clone https://github.com/alibaba/cascade-stereo`` (or ``git --git-dir MIRROR archive HEAD CasMVSNet |
tar x -C work/official``) and pass ``--official work/official/CasMVSNet``.

On a GPU machine: ``make gpu-check`` (the venv needs a CUDA torch: install it first, the Makefile's venv rule
keeps a torch that is there). With the device tool, where nothing outside the machine can be reached and a
venv cannot be carried: the command must build what it needs from the copied tree, e.g. ``python3 -m venv
--system-site-packages /tmp/v && /tmp/v/bin/pip install --no-deps --no-build-isolation -e . && /tmp/v/bin/python
-m bench.gpu_check --out $OUT/gpu-check.json`` (the machine's own CUDA torch, numpy, h5py, opencv, pycolmap,
typer, tqdm must be installed there; pip cannot download anything), with ``timeout_s`` of 600 for the whole.
No pretrained weights are needed (fit-ae uses ``--encoder random``; the timings use random weights).

Budget: <= 8 minutes on one H100 by design; each part has a budget (``BUDGETS``, seconds) and its time is
printed beside it (going over is recorded, not a failure). A failing part is reported (its error and
traceback in the JSON) and the script carries on; the exit status is 1 when any part failed.

Parts and their pass criteria:
- ``setup``: a tiny synthetic dataset (common.sources.synth, the `test` profile: 4 scenes x 5 views x 2 lights, 64x64)
  and a 50% scene split in a temporary folder.
- ``fit-ae``, ``sparse`` (pycolmap, CPU), ``fit-spn``, ``render``, ``fit fp32`` / ``fit bf16`` / ``fit fp16``
  (trainer fit, all four terms, ``--amp none|bf16|fp16``), ``predict``, ``fuse``: each stage's real CLI
  (in this process, click's ``main``) on the device for a few steps. Pass: exit status 0 and its outputs
  written; for fit, every logged term finite and a checkpoint written (fp16 is skipped on a CPU, where trainer
  fit refuses it).
- ``cpu vs device``: the same weights (seed 0) and inputs (a labeled sample of the dataset, its style variant,
  an unlabeled sample and its augmented images) on the CPU and the device, TF32 off on the device (float32 on
  both sides; what remains is the order of summation in cuDNN and cuBLAS kernels). Pass: per stage, depth
  within ``DEPTH_TOL`` depth intervals on all but ``OUTLIER_SHARE`` of the pixels; confidence within
  ``CONF_TOL`` on all but ``OUTLIER_SHARE`` (the confidence gathers the probability around the rounded
  expected index, which flips where the expectation lies at a rounding boundary); each loss term of Eq. 13
  (trainer.objective's pass groups) within ``LOSS_RTOL``, relative. Training mode (batch statistics) and
  inference (folded BatchNorm, the predict path) both.
- ``batched vs sequential``: trainer.objective.train_step with the labeled pair batched under per-sample
  BatchNorm against four batch-1 passes each backpropagated (trainer.pass_reference, the reference of
  tests/trainer/test_objective.py), on the device in float64. Pass: tests/trainer/test_objective.py's tolerances
  (``PASS_TOLS``). The float32 differences are recorded beside them, without a criterion.
- ``ddp``: (a) ``torchrun --nproc_per_node 1 -m trainer.cli fit`` against the ``fit fp32`` run (same
  settings): note that trainer fit joins no process group at WORLD_SIZE 1 (common.runtime.distributed.start_process),
  so this checks the torchrun environment only; (b) a 1-process group (nccl on CUDA, gloo on the CPU) under
  torchrun with the objective in DistributedDataParallel (``find_unused_parameters=True``, as trainer.loop
  sets it when a pass group leaves parameters out; every group's backward all-reduces) for ``DDP_STEPS``
  steps of trainer.objective.train_step, against the same steps without DDP. Pass: each step's terms within
  ``DDP_TERM_RTOL`` and every parameter within ``DDP_PARAM_ATOL`` (Adam moves an entry by at most about lr a
  step, so round-off that flips the sign of a near-zero gradient costs up to 2 lr; on the CPU both are equal
  to the bit).
- ``timing supervised``, ``timing semi``, ``timing inference``, ``timing render``: seconds and peak device
  memory (torch.cuda.max_memory_allocated, reset before each figure) of the supervised step at 640x512
  (bench.train_step), the semi-supervised step (bench.train_semi: all four terms, batched and sequential), the
  model's inference per 1152x864 view with 5 views (eval, inference mode) and the whole ``trainer predict``
  per view (bench.predict's scene), and the render per 640x512 view at the dtu profile's STM levels
  (stylize + SPN, bench.stylegen's networks, and stylegen render's own per-view figure), each beside the
  official CasMVSNet where it applies (the supervised step with its cas_mvsnet_loss, the inference). Torch's
  defaults for TF32 (cuDNN convolutions may use it) on both sides. Pass: the figures are finite; the goals
  are reported, not enforced.

Goals of issue 27 it measures (reported as met / missed in ``goals``; not measured without a GPU):
- a supervised 640x512 step >= 3x as fast as the official code's on the same GPU;
- inference per 1152x864 view at least as fast as the official code on the same GPU, at less memory;
- the semi-supervised step <= 1.5 supervised steps on a GPU.

``--device cpu --small`` runs the same parts at tiny sizes (32x32 stage runs, 64x64 timed steps and views, one
timed repeat, STM levels 2,1; DDP on gloo; fp16 skipped)
so that the script is tested without CUDA (tests/bench/test_gpu_check.py); its figures say nothing about a GPU.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import importlib.util
import io
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from common.profiles import read_profile
from common.runtime.environment import prefer_huge_pages

BUDGETS = {  # seconds on one H100 (the whole: <= 8 minutes)
    "setup": 15,
    "fit-ae": 30,
    "sparse": 20,
    "fit-spn": 20,
    "render": 20,
    "fit fp32": 20,
    "fit bf16": 20,
    "fit fp16": 20,
    "predict": 15,
    "fuse": 10,
    "cpu vs device": 20,
    "batched vs sequential": 20,
    "ddp": 45,
    "timing supervised": 40,
    "timing semi": 40,
    "timing inference": 45,
    "timing render": 30,
}
DEPTH_TOL = 0.01  # depth intervals (DTU: 2.65 mm): float32 round-off of a ~650 mm depth is ~1e-4 mm
CONF_TOL = 1e-3  # confidence (a probability sum): float32 round-off of the softmax is ~1e-6
OUTLIER_SHARE = 1e-3  # pixels allowed past DEPTH_TOL / CONF_TOL (a flipped rounding of the expected index)
LOSS_RTOL = 1e-4  # a term is a mean over pixels of float32 values; round-off ~1e-6 relative, summation order
# tests/trainer/test_objective.py's (float64)
PASS_TOLS = {"terms": 1e-6, "grad": (1e-6, 1e-9), "buffer": (1e-9, 1e-12)}
DDP_STEPS = 2
DDP_LR = 1e-3
DDP_TERM_RTOL = 1e-4  # the terms of each step (step 1: same weights and inputs, round-off apart)
DDP_PARAM_ATOL = 2 * DDP_LR * DDP_STEPS  # see the module doc
TERMS = "sup,photo,consis,style"
DTU_LEVELS = tuple(read_profile("dtu")["fit-ae"]["levels"])  # the STM levels render uses (5, 4, 3, 2, 1)


def format_size(size: tuple[int, int]) -> str:
    """(W, H) as the command lines' WxH."""
    return f"{size[0]}x{size[1]}"


@dataclass(frozen=True)
class Sizes:
    """What the parts run at: the stages' data and training size, the timings' sizes and repeats."""

    stage: tuple[int, int]  # fit, render and predict of the stage parts (W, H)
    train: tuple[int, int]  # timing of the training steps
    predict: tuple[int, int]  # timing of inference
    render: tuple[int, int]  # timing of the render
    steps: int  # timed repeats
    warmup: int
    fit_steps: int  # trainer fit's --max-steps in the stage runs
    levels: tuple[int, ...]  # the STM levels of fit-ae and of the render timing


FULL = Sizes(
    stage=(64, 64),
    train=(640, 512),
    predict=(1152, 864),
    render=(640, 512),
    steps=5,
    warmup=2,
    fit_steps=3,
    levels=DTU_LEVELS,
)
SMALL = Sizes(
    stage=(32, 32), train=(64, 64), predict=(64, 64), render=(64, 64), steps=1, warmup=0, fit_steps=1, levels=(2, 1)
)


@dataclass
class Part:
    """One part's record in the JSON file."""

    name: str
    status: str = "ok"  # ok | failed | skipped
    seconds: float = 0.0
    budget_s: float = 0.0
    figures: dict[str, Any] = field(default_factory=dict)
    tolerances: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    error: str | None = None
    output: str = ""


class Skip(Exception):
    """A part that does not apply here (fp16 on a CPU, the official code absent, a failed prerequisite)."""


class Tee(io.TextIOBase):
    """Writes to a stream and keeps a copy."""

    def __init__(self, stream: io.TextIOBase) -> None:
        self.stream, self.copy = stream, io.StringIO()

    def write(self, text: str) -> int:
        self.stream.write(text)
        return self.copy.write(text)

    def flush(self) -> None:
        self.stream.flush()


@dataclass
class Check:
    """The run: settings, the workspace, the parts done so far, everything printed."""

    device: torch.device
    sizes: Sizes
    work: Path
    official: Path | None
    parts: list[Part] = field(default_factory=list)
    printed: list[str] = field(default_factory=list)

    def say(self, text: str) -> None:
        print(text, flush=True)
        self.printed.append(text)

    def ok(self, name: str) -> bool:
        return any(p.name == name and p.status == "ok" for p in self.parts)

    def needs(self, *names: str) -> None:
        missing = [n for n in names if not self.ok(n)]
        if missing:
            raise Skip(f"needs {', '.join(missing)}, which did not pass")

    def run(self, name: str, fn: Callable[[Part], None]) -> None:
        part = Part(name, budget_s=BUDGETS[name])
        out, err = Tee(sys.stdout), Tee(sys.stderr)
        start = time.perf_counter()
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                fn(part)
        except Skip as skip:
            part.status, part.error = "skipped", str(skip)
        except Exception as error:  # a failing part is reported and the run goes on
            part.status, part.error = "failed", f"{type(error).__name__}: {error}\n{traceback.format_exc()}"
        part.seconds = time.perf_counter() - start
        part.output = (out.copy.getvalue() + err.copy.getvalue())[-20000:]
        over = " (over budget)" if part.seconds > part.budget_s else ""
        reason = f": {part.error.splitlines()[0]}" if part.error else ""
        self.say(f"== {name}: {part.status} in {part.seconds:.1f} s (budget {part.budget_s} s){over}{reason}")
        for key, value in part.figures.items():
            self.say(f"   {key}: {value}")
        self.parts.append(part)

    # paths of the stage chain
    @property
    def data(self) -> Path:
        return self.work / "data"

    def path(self, name: str) -> Path:
        return self.work / name


def cli(app: Any, *args: object) -> None:
    """A typer app's command run in this process as its console script would (RuntimeError on exit != 0)."""
    import typer.main

    code = typer.main.get_command(app).main([str(a) for a in args], prog_name=app.info.name, standalone_mode=False)
    if code not in (None, 0):
        raise RuntimeError(f"{' '.join(str(a) for a in args[:1])} exited with status {code}")


def device_args(check: Check) -> list[str]:
    return ["--device", str(check.device)]


# ------------------------------------------------------------------------------------------------ stages


def part_setup(check: Check, part: Part) -> None:
    from common.sources.synth.config import config_for
    from common.sources.synth.generate import generate
    from trainer.cli import app

    generate(check.data, config_for("test"), progress=False)
    cli(app, "split", "--data", check.data, "--out", check.path("split.json"), "--ratio", "0.5", "--mode", "scenes")
    part.figures["dataset"] = "common.sources.synth test profile: 4 scenes x 5 views x 2 lights, 64x64"


def part_fit_ae(check: Check, part: Part) -> None:
    from stylegen.cli import app

    levels = ",".join(map(str, check.sizes.levels))
    cli(app, "fit-ae", "--data", check.data, "--out", check.path("AE.pt"), "--encoder", "random", "--levels", levels,
        "--steps-per-level", "3", "--crop", "32", "--batch", "2", "--held-out", "2", "--no-progress",
        *device_args(check))  # fmt: skip
    part.figures["levels"] = levels


def part_sparse(check: Check, part: Part) -> None:
    from stylegen.cli import app
    from stylegen.sparse import SparseScene

    cli(app, "sparse", "--data", check.data, "--out", check.path("sparse"))
    scenes = {p.stem: len(SparseScene.load(p).xyz) for p in sorted(check.path("sparse").glob("*.npz"))}
    if not scenes:
        raise RuntimeError("no scene triangulated")
    part.figures["points per scene"] = scenes
    part.notes.append("pycolmap triangulation runs on the CPU")


def part_fit_spn(check: Check, part: Part) -> None:
    from stylegen.cli import app

    check.needs("fit-ae", "sparse")
    cli(app, "fit-spn", "--data", check.data, "--ae", check.path("AE.pt"), "--sparse", check.path("sparse"),
        "--out", check.path("SPN.pt"), "--steps", "3", "--crop", "32", "--views", "2", "--held-out", "1",
        "--no-progress", *device_args(check))  # fmt: skip
    events = [json.loads(line) for line in check.path("SPN.pt.log.jsonl").read_text().splitlines()]
    part.figures["log events"] = len(events)
    part.figures["SPN.pt bytes"] = check.path("SPN.pt").stat().st_size


def part_render(check: Check, part: Part) -> None:
    from stylegen.cli import app

    check.needs("setup", "fit-spn")
    cli(app, "render", "--data", check.data, "--split", check.path("split.json"), "--ae", check.path("AE.pt"),
        "--spn", check.path("SPN.pt"), "--out", check.path("shards"), "--size", format_size(check.sizes.stage),
        "--no-measure", "--no-progress", *device_args(check))  # fmt: skip
    part.figures["shards"] = sorted(p.name for p in check.path("shards").glob("*.h5"))


def fit_args(check: Check, out: Path, amp: str) -> list[object]:
    """trainer fit's arguments of the stage runs (all four terms, ``--amp amp``)."""
    return ["fit", "--data", check.data, "--split", check.path("split.json"), "--shards", check.path("shards"),
            "--out", out, "--size", format_size(check.sizes.stage), "--terms", TERMS, "--amp", amp,
            "--max-steps", check.sizes.fit_steps, "--checkpoint-every", 0, "--no-tensorboard", "--workers", 0,
            "--seed", 0, *device_args(check)]  # fmt: skip


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def part_fit(amp: str) -> Callable[[Check, Part], None]:
    def run(check: Check, part: Part) -> None:
        from trainer.cli import app

        check.needs("render")
        if amp == "fp16" and check.device.type != "cuda":
            raise Skip("trainer fit refuses --amp fp16 off CUDA")
        cli(app, *fit_args(check, check.path(f"run-{amp}"), amp))
        records = read_log(check.path(f"run-{amp}"))
        bad = [r["step"] for r in records if any(r.get(t) is None for t in TERMS.split(","))]
        if len(records) != check.sizes.fit_steps or bad:
            raise RuntimeError(f"{len(records)} steps logged, non-finite terms at steps {bad}")
        if not (check.path(f"run-{amp}") / "last.ckpt").is_file():
            raise RuntimeError("no last.ckpt written")
        for name in (*TERMS.split(","), "grad_norm", "seconds"):
            part.figures[name] = [r[name] for r in records]

    return run


def part_predict(check: Check, part: Part) -> None:
    from trainer.cli import app

    check.needs("fit fp32")
    cli(app, "predict", "--data", check.data, "--checkpoint", check.path("run-none"), "--out", check.path("pred"),
        "--size", format_size(check.sizes.stage), "--views", 3, *device_args(check))  # fmt: skip
    part.figures["depth maps"] = len(list(check.path("pred").glob("*/depth_est/*.pfm")))


def part_fuse(check: Check, part: Part) -> None:
    from trainer.cli import app

    check.needs("predict")
    cli(app, "fuse", "--depths", check.path("pred"), "--out", check.path("clouds"), "--data", check.data,
        "--conf", 0, *device_args(check))  # fmt: skip
    clouds = sorted(check.path("clouds").glob("*.ply"))
    if not clouds:
        raise RuntimeError("no cloud written")
    part.figures["points per cloud"] = {p.stem: ply_points(p) for p in clouds}
    part.notes.append("--conf 0: the model has trained for a few steps only")


def ply_points(path: Path) -> int:
    """The vertex count of a PLY file's header."""
    with path.open("rb") as ply:
        for line in ply:
            if line.startswith(b"element vertex"):
                return int(line.split()[2])
            if line.strip() == b"end_header":
                break
    raise RuntimeError(f"{path}: no vertex element in the header")


# ------------------------------------------------------------------------------------------ comparisons


@contextlib.contextmanager
def tf32_off() -> Iterator[None]:
    """float32 matmuls and cuDNN convolutions without TF32 (restored after)."""
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def seeded_model(seed: int = 0) -> Any:
    from trainer.model import CascadeMVSNet

    torch.manual_seed(seed)
    return CascadeMVSNet()


def model_terms(model: Any, batch: Any) -> tuple[dict, dict[str, float]]:
    """The model's training-mode outputs on the labeled sample and each term of Eq. 13 (the objective's
    sequential pass groups, no gradient)."""
    from trainer.config import FitConfig
    from trainer.losses import parse_terms
    from trainer.objective import SemiSupervisedObjective

    config = FitConfig(pass_batching="sequential")
    objective = SemiSupervisedObjective(model, parse_terms(TERMS), config, None)
    terms: dict[str, float] = {}
    with torch.no_grad():
        lab = batch.labeled
        outputs = model(lab["imgs"], lab["proj_matrices"], lab["depth_values"])
        target = None
        for group in objective.groups():
            result = objective(group, lab if group in ("style", "sup") else batch.unlabeled, batch.augmented, target)
            target = result.get("target", target)
            terms.update({k: float(v) for k, v in result.items() if k in TERMS.split(",")})
    return outputs, terms


def output_differences(a: dict, b: dict, interval: float) -> dict[str, float]:
    """Per stage: the largest and the 1 - OUTLIER_SHARE quantile of |depth a - depth b| in depth intervals
    and of |confidence a - confidence b|."""
    figures = {}
    for stage in ("stage1", "stage2", "stage3"):
        for key, name, scale in (("depth", "depth", interval), ("photometric_confidence", "conf", 1.0)):
            diff = ((a[stage][key].double().cpu() - b[stage][key].double().cpu()).abs() / scale).flatten()
            figures[f"{stage} {name} max"] = float(diff.max())
            figures[f"{stage} {name} q{1 - OUTLIER_SHARE:g}"] = float(torch.quantile(diff, 1 - OUTLIER_SHARE))
    return figures


def part_cpu_vs_device(check: Check, part: Part) -> None:
    from trainer.pass_reference import cast, dataset_micro_batches

    check.needs("setup")
    (batch,) = dataset_micro_batches(check.data, 1, torch.float32, size=check.sizes.stage)
    moved = dataclasses.replace(
        batch,
        labeled=cast(batch.labeled, torch.float32, check.device),
        unlabeled=cast(batch.unlabeled, torch.float32, check.device),
        augmented=batch.augmented.to(check.device),
    )
    values = batch.labeled["depth_values"][0]
    interval = float(values[-1] - values[0]) / len(values)
    cpu_model = seeded_model().train()
    device_model = copy.deepcopy(cpu_model).to(check.device)
    with tf32_off():
        cpu_out, cpu_terms = model_terms(cpu_model, batch)
        dev_out, dev_terms = model_terms(device_model, moved)
        lab, dlab = batch.labeled, moved.labeled
        with torch.inference_mode():
            cpu_eval = cpu_model.eval()(lab["imgs"], lab["proj_matrices"], lab["depth_values"])
            dev_eval = device_model.eval()(dlab["imgs"], dlab["proj_matrices"], dlab["depth_values"])
    figures = {f"train {k}": v for k, v in output_differences(cpu_out, dev_out, interval).items()}
    figures.update({f"eval {k}": v for k, v in output_differences(cpu_eval, dev_eval, interval).items()})
    for name, value in cpu_terms.items():
        figures[f"{name} cpu"], figures[f"{name} device"] = value, dev_terms[name]
        figures[f"{name} rel diff"] = abs(dev_terms[name] - value) / max(abs(value), 1e-12)
    part.figures.update(figures)
    part.tolerances.update(
        depth_intervals=DEPTH_TOL, confidence=CONF_TOL, outlier_share=OUTLIER_SHARE, loss_rtol=LOSS_RTOL, tf32="off"
    )
    quantile = f"q{1 - OUTLIER_SHARE:g}"
    failed = [k for k, v in figures.items() if k.endswith(quantile) and v > (DEPTH_TOL if "depth" in k else CONF_TOL)]
    failed += [k for k, v in figures.items() if k.endswith("rel diff") and v > LOSS_RTOL]
    if failed or not set(cpu_terms) == set(dev_terms) == set(TERMS.split(",")):
        raise RuntimeError(f"past the tolerances: {failed}; terms {sorted(cpu_terms)} / {sorted(dev_terms)}")


def pass_differences(check: Check, dtype: torch.dtype) -> Any:
    """trainer.objective's batched step against trainer.pass_reference's four passes on the device."""
    from trainer.config import FitConfig
    from trainer.losses import parse_terms
    from trainer.objective import SemiSupervisedObjective, train_step
    from trainer.pass_reference import dataset_micro_batches, sequential_reference, step_differences

    terms, config = parse_terms(TERMS), FitConfig(pass_batching="batched")
    batches = dataset_micro_batches(check.data, 1, dtype, size=check.sizes.stage, device=check.device)
    reference = seeded_model(3).to(check.device, dtype).train()
    batched = copy.deepcopy(reference)
    expected = sequential_reference(reference, terms, config, batches)
    objective = SemiSupervisedObjective(batched, terms, config, None)
    if objective.groups()[-1] != "labeled":
        raise RuntimeError(f"the labeled pair is not batched: groups {objective.groups()}")
    optimizer = torch.optim.SGD(batched.parameters(), lr=0.0)
    scaler = torch.amp.GradScaler(check.device.type, enabled=False)
    result = train_step(objective, objective, optimizer, scaler, batches)
    if result.skipped:
        raise RuntimeError("the step was skipped (non-finite)")
    return step_differences(batched, reference, result.terms, expected, PASS_TOLS["grad"], PASS_TOLS["buffer"])


def part_batched(check: Check, part: Part) -> None:
    check.needs("setup")
    with tf32_off():
        exact = pass_differences(check, torch.float64)
        single = pass_differences(check, torch.float32)
    for label, diff in (("float64", exact), ("float32", single)):
        part.figures[f"{label} terms rel diff"] = diff.terms
        part.figures[f"{label} grad max abs diff"] = diff.grad_max_abs
        part.figures[f"{label} buffer max abs diff"] = diff.buffer_max_abs
    part.tolerances.update(PASS_TOLS, applies_to="float64; float32 recorded only")
    worst = max(exact.terms.values())
    if not exact.within() or worst > PASS_TOLS["terms"]:
        raise RuntimeError(
            f"float64 past tolerance: terms {worst:.3g}, grad excess {exact.grad_excess:.3g}, buffer excess "
            f"{exact.buffer_excess:.3g}, gradients where the reference has none: {exact.unexpected_grads}"
        )


# -------------------------------------------------------------------------------------------------- DDP


def torchrun(check: Check, *args: object) -> str:
    """``torchrun --standalone --nproc_per_node 1 ARGS`` in a child process; its output (RuntimeError on exit != 0)."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1"]
    done = subprocess.run(
        [*command, *map(str, args)], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1]
    )
    print(done.stdout[-4000:], done.stderr[-4000:])
    if done.returncode:
        raise RuntimeError(f"torchrun exited with status {done.returncode}: {done.stderr[-2000:]}")
    return done.stdout


def ddp_steps(device: torch.device, data: Path, size: tuple[int, int], ddp: bool) -> tuple[list[dict], dict]:
    """``DDP_STEPS`` steps of trainer.objective.train_step (all four terms, Adam at ``DDP_LR``) from seed 0 on
    the dataset's first micro-batch; with ``ddp`` in a 1-process group under DistributedDataParallel."""
    import torch.distributed as dist
    from torch import nn

    from trainer.config import FitConfig
    from trainer.losses import parse_terms
    from trainer.objective import SemiSupervisedObjective, train_step
    from trainer.pass_reference import dataset_micro_batches

    batches = dataset_micro_batches(data, 1, torch.float32, size=size, device=device)
    model = seeded_model().to(device).train()
    objective = SemiSupervisedObjective(model, parse_terms(TERMS), FitConfig(size=size), None)
    module: nn.Module = objective
    if ddp:
        module = nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )
    optimizer = torch.optim.Adam(model.parameters(), lr=DDP_LR)
    scaler = torch.amp.GradScaler(device.type, enabled=False)
    steps = []
    for _ in range(DDP_STEPS):
        result = train_step(module, objective, optimizer, scaler, batches, dist.get_world_size() if ddp else 1)
        steps.append(result.terms)
    return steps, {name: p.detach().cpu() for name, p in model.named_parameters()}


def ddp_worker(args: argparse.Namespace) -> None:
    """The torchrun child of part (b): joins the group, runs :func:`ddp_steps` with DDP, saves the result."""
    import torch.distributed as dist

    device = torch.device(args.device)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        steps, params = ddp_steps(device, Path(args.ddp_worker), tuple(args.ddp_size), ddp=True)
        torch.save({"steps": steps, "params": params, "backend": dist.get_backend()}, Path(args.out))
    finally:
        dist.destroy_process_group()


def compare_runs(steps_a: list[dict], params_a: dict, steps_b: list[dict], params_b: dict) -> dict[str, float]:
    """The largest relative term difference over the steps and the largest parameter difference."""
    terms = max(abs(a[k] - b[k]) / max(abs(b[k]), 1e-12) for a, b in zip(steps_a, steps_b, strict=True) for k in b)
    param = max(float((params_a[k].double() - params_b[k].double()).abs().max()) for k in params_b)
    return {"terms max rel diff": terms, "params max abs diff": param}


def part_ddp(check: Check, part: Part) -> None:
    from trainer.checkpoint import Checkpoint

    check.needs("fit fp32")
    part.tolerances.update(terms_rtol=DDP_TERM_RTOL, params_atol=DDP_PARAM_ATOL)
    run = check.path("run-torchrun")
    torchrun(check, "-m", "trainer.cli", *fit_args(check, run, "none"))
    plain = check.path("run-none")
    a = Checkpoint.load(run / "last.ckpt").model
    b = Checkpoint.load(plain / "last.ckpt").model
    log_a, log_b = read_log(run), read_log(plain)
    terms = TERMS.split(",")
    figures = compare_runs([{k: r[k] for k in terms} for r in log_a], a, [{k: r[k] for k in terms} for r in log_b], b)
    part.figures.update({f"(a) trainer fit under torchrun: {k}": v for k, v in figures.items()})
    part.notes.append("(a): at WORLD_SIZE 1 trainer fit joins no process group and uses no DDP")

    out = check.path("ddp-worker.pt")
    argv = ["--device", str(check.device), "--out", out, "--ddp-worker", check.data, "--ddp-size", *check.sizes.stage]
    torchrun(check, "-m", "bench.gpu_check", *argv)
    worker = torch.load(out, weights_only=True)
    plain_steps, plain_params = ddp_steps(check.device, check.data, check.sizes.stage, ddp=False)
    figures_b = compare_runs(worker["steps"], worker["params"], plain_steps, plain_params)
    part.figures.update({f"(b) DDP {worker['backend']} world 1: {k}": v for k, v in figures_b.items()})
    if check.device.type != "cuda":
        part.notes.append("(b) on the CPU: gloo, not NCCL")
    failed = [
        k
        for k, v in {**figures, **figures_b}.items()
        if v > (DDP_TERM_RTOL if k.startswith("terms") else DDP_PARAM_ATOL)
    ]
    if failed:
        raise RuntimeError(f"past the tolerances: {failed}")


# ---------------------------------------------------------------------------------------------- timings


@contextlib.contextmanager
def official_models(directory: Path) -> Iterator[Any]:
    """The official ``models`` package of ``directory`` (imported with it on sys.path; removed after). Its
    utils.py imports torchvision.utils for TensorBoard images, which the model never calls: where torchvision
    is not installed an empty module stands in for it (said in the part's notes)."""
    stubbed = "torchvision" not in sys.modules and importlib.util.find_spec("torchvision") is None
    if stubbed:
        sys.modules["torchvision"] = types.ModuleType("torchvision")
        sys.modules["torchvision.utils"] = types.ModuleType("torchvision.utils")
    sys.path.insert(0, str(directory))
    try:
        import models  # the official code's package

        yield models, stubbed
    finally:
        sys.path.remove(str(directory))
        if stubbed:
            del sys.modules["torchvision"], sys.modules["torchvision.utils"]


def peak_memory(check: Check) -> float | None:
    """GB allocated at the peak since the last reset (CUDA), else None."""
    if check.device.type != "cuda":
        return None
    return torch.cuda.max_memory_allocated(check.device) / 2**30


def measure(check: Check, part: Part, label: str, fn: Callable[[], object], views: int = 1) -> float:
    """Time ``fn`` (bench.timing.timed, the check's repeats) and record seconds (per ``views``) and peak memory."""
    from bench.timing import timed

    if check.device.type == "cuda":
        torch.cuda.synchronize(check.device)
        torch.cuda.reset_peak_memory_stats(check.device)
    timing = timed(fn, check.sizes.steps, check.device, check.sizes.warmup)
    seconds = timing.median / views
    part.figures[f"{label} s"] = seconds
    memory = peak_memory(check)
    if memory is not None:
        part.figures[f"{label} peak GB"] = memory
    return seconds


@contextlib.contextmanager
def official_model(check: Check, part: Part, train: bool) -> Iterator[tuple[Any, Any] | None]:
    """The official ``models`` package and its CascadeMVSNet (seed 0, refinement off) on the device, in
    training mode or not; None (said in the part's notes) without ``--official``."""
    if check.official is None:
        part.notes.append("the official CasMVSNet not run (no --official DIR)")
        yield None
        return
    with official_models(check.official) as (official, stubbed):
        if stubbed:
            part.notes.append(
                "torchvision absent: an empty torchvision.utils stood in for the official utils.py's import"
            )
        torch.manual_seed(0)
        yield official, official.CascadeMVSNet(refine=False).to(check.device).train(train)


def part_timing_supervised(check: Check, part: Part) -> None:
    from bench.train_step import supervised_step, synthetic_batch, to_device

    width, height = check.sizes.train
    sample = to_device(synthetic_batch(height, width, torch.Generator().manual_seed(0)), check.device)
    model = seeded_model().to(check.device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    ours = measure(check, part, f"ours {width}x{height}", lambda: supervised_step(model, optimizer, sample))
    if check.device.type == "cuda":  # a CPU without bf16 units emulates it: no figure worth the time
        bf16 = torch.bfloat16
        measure(check, part, f"ours bf16 {width}x{height}", lambda: supervised_step(model, optimizer, sample, bf16))
    with official_model(check, part, train=True) as loaded:
        if loaded is not None:
            official, theirs = loaded
            their_optimizer = torch.optim.Adam(theirs.parameters(), lr=1e-3)

            def official_step() -> None:
                their_optimizer.zero_grad(set_to_none=True)
                outputs = theirs(sample["imgs"], sample["proj_matrices"], sample["depth_values"])
                loss, _ = official.cas_mvsnet_loss(outputs, sample["depth"], sample["mask"], dlossw=[0.5, 1.0, 2.0])
                loss.backward()
                their_optimizer.step()

            seconds = measure(check, part, f"official {width}x{height}", official_step)
            part.figures["speed-up over the official"] = seconds / ours


def part_timing_semi(check: Check, part: Part) -> None:
    from bench.train_semi import semi_supervised_batch
    from bench.train_step import supervised_step, synthetic_batch, to_device
    from trainer.config import FitConfig
    from trainer.losses import parse_terms
    from trainer.objective import SemiSupervisedObjective, train_step

    width, height = check.sizes.train
    sample = to_device(synthetic_batch(height, width, torch.Generator().manual_seed(0)), check.device)
    batch = semi_supervised_batch(height, width, 0, check.device)
    model = seeded_model().to(check.device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler(check.device.type, enabled=False)
    sup = measure(check, part, f"supervised {width}x{height}", lambda: supervised_step(model, optimizer, sample))
    for batching in ("batched", "sequential"):
        config = FitConfig(pass_batching=batching, size=(width, height))
        objective = SemiSupervisedObjective(model, parse_terms(TERMS), config, None)
        seconds = measure(
            check,
            part,
            f"semi {batching} {width}x{height}",
            lambda o=objective: train_step(o, o, optimizer, scaler, [batch]),
        )
        part.figures[f"semi {batching} / supervised"] = seconds / sup


def five_view_sample(width: int, height: int, views: int) -> dict:
    """bench.train_step's sample with ``views`` views: the reference, then its two sources in turn (as
    bench.predict counts the arithmetic)."""
    from bench.train_step import synthetic_batch

    sample = synthetic_batch(height, width, torch.Generator().manual_seed(0))
    order = [0, *[1 + i % 2 for i in range(views - 1)]]
    return {
        "imgs": sample["imgs"][:, order],
        "proj_matrices": {stage: m[:, order] for stage, m in sample["proj_matrices"].items()},
        "depth_values": sample["depth_values"],
    }


def part_timing_inference(check: Check, part: Part) -> None:
    from bench.predict import write_scene
    from bench.train_step import to_device
    from trainer.model import CascadeMVSNet
    from trainer.predict import PredictSettings, predict_dataset

    views = 5
    width, height = check.sizes.predict
    sample = to_device(five_view_sample(width, height, views), check.device)
    args = sample["imgs"], sample["proj_matrices"], sample["depth_values"]
    model = seeded_model().to(check.device).eval()

    def ours() -> None:
        with torch.inference_mode():
            model(*args, keep_prob_volumes=False)

    mine = measure(check, part, f"ours forward {width}x{height} {views} views per view", ours)
    with official_model(check, part, train=False) as loaded:
        if loaded is not None:
            theirs = loaded[1]

            def official_forward() -> None:
                with torch.no_grad():
                    theirs(*args)

            label = f"official forward {width}x{height} {views} views per view"
            part.figures["speed-up over the official"] = measure(check, part, label, official_forward) / mine
    data, out, checkpoint = check.path("predict-scene"), check.path("predict-timing"), check.path("random.ckpt")
    write_scene(data, width, height, views)
    torch.save({"model": CascadeMVSNet().state_dict()}, checkpoint)
    settings = PredictSettings(num_views=views, size=(width, height), device=str(check.device))
    if check.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(check.device)
    start = time.perf_counter()
    results = predict_dataset(data, checkpoint, out, settings, progress=False)
    predicted = sum(len(r.views) for r in results)
    part.figures["trainer predict per view (whole call) s"] = (time.perf_counter() - start) / predicted
    memory = peak_memory(check)
    if memory is not None:
        part.figures["trainer predict peak GB"] = memory


def part_timing_render(check: Check, part: Part) -> None:
    from bench.stylegen import _networks
    from stylegen.render import RenderOptions
    from stylegen.render_run import run_render
    from stylegen.wct import style_taps, stylize

    check.needs("setup")
    width, height = check.sizes.render
    views = 3
    inputs, encoder, decoders, spn = _networks(check.path("render-timing"), check.device, "vgg16")
    gen = torch.Generator().manual_seed(0)
    content = torch.rand(views, 3, height, width, generator=gen).to(check.device)
    style = torch.rand(1, 3, height, width, generator=gen).to(check.device)
    levels = check.sizes.levels
    taps = style_taps(encoder, style, levels)

    def stm_gpm() -> None:
        with torch.inference_mode():
            spn(stylize(encoder, decoders, content, taps, levels), content)

    label = f"STM+GPM {width}x{height} levels {','.join(map(str, levels))} per view"
    measure(check, part, label, stm_gpm, views=views)
    inputs = dataclasses.replace(inputs, data=check.data, split=check.path("split.json"))
    options = RenderOptions(levels=levels, size=(width, height), views=views, device=str(check.device))
    result = run_render(
        inputs, options, check.path("render-timing/shards"), measure=False, progress=False, echo=lambda _: None
    )
    part.figures["stylegen render per view (its loop) s"] = result.figures["render_seconds_per_view"]
    part.notes.append("random VGG16 encoder and fresh decoders (timing does not depend on the weights)")


PARTS: list[tuple[str, Callable[[Check, Part], None]]] = [
    ("setup", part_setup),
    ("fit-ae", part_fit_ae),
    ("sparse", part_sparse),
    ("fit-spn", part_fit_spn),
    ("render", part_render),
    ("fit fp32", part_fit("none")),
    ("fit bf16", part_fit("bf16")),
    ("fit fp16", part_fit("fp16")),
    ("predict", part_predict),
    ("fuse", part_fuse),
    ("cpu vs device", part_cpu_vs_device),
    ("batched vs sequential", part_batched),
    ("ddp", part_ddp),
    ("timing supervised", part_timing_supervised),
    ("timing semi", part_timing_semi),
    ("timing inference", part_timing_inference),
    ("timing render", part_timing_render),
]


def goals(check: Check) -> dict[str, str]:
    """Issue 27's GPU goals: met / missed from the figures, or why they were not measured."""
    parts = {p.name: p.figures for p in check.parts if p.status == "ok"}
    if check.device.type != "cuda" or check.sizes is SMALL:
        return {"all": "not measured: the goals are about a GPU at full sizes"}
    result = {}
    sup = parts.get("timing supervised", {}).get("speed-up over the official")
    result["supervised 640x512 step >= 3x the official"] = (
        "not measured" if sup is None else f"{sup:.2f}x: " + ("met" if sup >= 3 else "missed")
    )
    inference = parts.get("timing inference", {})
    speed = inference.get("speed-up over the official")
    ours_gb = next((v for k, v in inference.items() if k.startswith("ours") and k.endswith("peak GB")), None)
    theirs_gb = next((v for k, v in inference.items() if k.startswith("official") and k.endswith("peak GB")), None)
    if speed is None or ours_gb is None or theirs_gb is None:
        result["inference per 1152x864 view as fast as the official, less memory"] = "not measured"
    else:
        met = speed >= 1 and ours_gb < theirs_gb
        result["inference per 1152x864 view as fast as the official, less memory"] = (
            f"{speed:.2f}x, {ours_gb:.2f} GB vs {theirs_gb:.2f} GB: " + ("met" if met else "missed")
        )
    ratio = parts.get("timing semi", {}).get("semi batched / supervised")
    result["semi-supervised step <= 1.5 supervised steps"] = (
        "not measured" if ratio is None else f"{ratio:.2f}: " + ("met" if ratio <= 1.5 else "missed")
    )
    return result


def environment(check: Check) -> dict[str, Any]:
    cuda = check.device.type == "cuda"
    return {
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if cuda else None,
        "gpu": torch.cuda.get_device_name(check.device) if cuda else None,
        "device": str(check.device),
        "python": platform.python_version(),
        "host": platform.node(),
        "cpu threads": torch.get_num_threads(),
        "small": check.sizes is SMALL,
        "official": None if check.official is None else str(check.official),
        "tf32 (timings)": {"matmul": torch.backends.cuda.matmul.allow_tf32, "cudnn": torch.backends.cudnn.allow_tf32},
    }


def main(argv: list[str] | None = None) -> int:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(
        prog="python -m bench.gpu_check", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda", help="torch device of every part (default cuda)")
    parser.add_argument("--out", type=Path, default=Path("work/gpu-check.json"), help="the JSON file to write")
    parser.add_argument("--official", type=Path, default=None, help="the official code's CasMVSNet folder")
    parser.add_argument("--small", action="store_true", help="tiny sizes (the CPU test of the script)")
    parser.add_argument("--only", default=None, help="comma-separated part names to run (default: all)")
    parser.add_argument("--ddp-worker", default=None, help=argparse.SUPPRESS)  # the torchrun child of part ddp
    parser.add_argument("--ddp-size", type=int, nargs=2, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.ddp_worker is not None:
        ddp_worker(args)
        return 0
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available here (--device cpu --small tests the script)")
    if args.official is not None and not (args.official / "models" / "cas_mvsnet.py").is_file():
        parser.error(f"--official {args.official}: no models/cas_mvsnet.py there (the official CasMVSNet folder)")
    only = None if args.only is None else {name.strip() for name in args.only.split(",")}
    unknown = (only or set()) - {name for name, _ in PARTS}
    if unknown:
        parser.error(f"--only: unknown part(s) {sorted(unknown)}; parts: {', '.join(name for name, _ in PARTS)}")
    official = None if args.official is None else args.official.resolve()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        check = Check(device, SMALL if args.small else FULL, Path(tmp), official)
        record = {"command": [sys.executable, "-m", "bench.gpu_check", *(argv or sys.argv[1:])]}
        record["environment"] = environment(check)
        check.say(f"gpu-check on {device} ({record['environment']['gpu'] or 'no GPU'}), torch {torch.__version__}")
        for name, fn in PARTS:
            if only is None or name in only:
                check.run(name, lambda part, fn=fn: fn(check, part))
    record["seconds"] = time.perf_counter() - start
    record["goals"] = goals(check)
    record["parts"] = {p.name: dataclasses.asdict(p) for p in check.parts}
    failed = [p.name for p in check.parts if p.status == "failed"]
    check.say(f"== {len(check.parts)} parts in {record['seconds']:.0f} s; failed: {', '.join(failed) or 'none'}")
    for goal, state in record["goals"].items():
        check.say(f"   goal {goal}: {state}")
    record["passed"] = not failed
    record["printed"] = check.printed
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1, default=str, allow_nan=True) + "\n")
    print(f"written {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
