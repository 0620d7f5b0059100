"""`stylegen render`: style-augmented copies of every labeled sample, written as HDF5 shards (SDA-MVS Eq. 9, 11).

The run around :class:`stylegen.render.Renderer`: the output folder, resume, the workers, and the figures and
previews at the end. Shards (format: :mod:`common.data.shards`): shard i holds the i-th chunk of the render's jobs
and is written by worker i % N (``--workers N`` processes, or torchrun ranks from RANK / WORLD_SIZE), each to
a temporary name renamed when complete. ``render-config.json`` (the run's identity: everything the shard
contents depend on) is written before any shard and ``manifest.json`` last, once every shard exists. A re-run
of the same configuration keeps the finished shards and redoes the rest, so an interrupted run (SIGKILL
included) ends with the same files as an uninterrupted one; a finished one returns at once. Contents do not
depend on the worker count (the tests compare workers 1 and 2); 1 and 2 intra-op CPU threads gave bitwise
equal outputs too (checked once, not tested). The manifest's ``figures`` hold the self-measurement
(:mod:`stylegen.measure`).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import queue
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import torch
from tqdm import tqdm

from common.data.io import write_text_atomic
from common.data.shards import (
    MANIFEST_NAME,
    VERIFIED_NAME,
    Manifest,
    ShardWriter,
    read_manifest,
    shard_name,
    shard_problems,
    write_manifest,
)
from common.errors import DataError
from common.runtime.distributed import rank_zero_sync
from common.runtime.hashing import file_sha256
from common.runtime.json_values import canonical_json
from common.runtime.outputs import LOCK_NAME, lock_output_dir
from common.runtime.threads import intra_op_threads
from common.settings import SETTINGS_SUFFIX
from stylegen.measure import MEASURE_SAMPLES, measure_all
from stylegen.preview import write_previews
from stylegen.render import (
    Comparison,
    Echo,
    Renderer,
    RenderInputs,
    RenderOptions,
    StyleJob,
    evenly_spaced,
    open_renderer,
)

CONFIG_NAME = "render-config.json"
PREVIEW_DIR = "preview"


# --------------------------------------------------------------------------------------- output folder


def _our_files(out: Path) -> list[Path]:
    """Files and folders in ``out`` that a render writes (and ``--force`` removes)."""
    names = [MANIFEST_NAME, VERIFIED_NAME, CONFIG_NAME, PREVIEW_DIR, "render" + SETTINGS_SUFFIX]
    found = [out / n for n in names if (out / n).exists()]
    return found + sorted(out.glob("shard-*.h5")) + sorted(out.glob(".shard-*.tmp*.h5"))


def _recorded_config(out: Path) -> dict[str, Any] | None:
    """The identity recorded in ``out`` (manifest's, else render-config.json's), None if neither is there."""
    if (out / MANIFEST_NAME).exists():
        return read_manifest(out).config.get("identity")
    path = out / CONFIG_NAME
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(path, f"unreadable render configuration: {e}") from None


def is_complete(out: Path, config: dict[str, Any]) -> bool:
    """Whether ``out`` holds a finished render of ``config``: its manifest records it and every shard matches
    the manifest's sha256 (:func:`common.data.shards.shard_problems`). A shard that does not (missing, truncated,
    modified) is removed with a warning naming it, so that the render goes on and renders it again."""
    if not (out / MANIFEST_NAME).exists():
        return False
    manifest = read_manifest(out)
    if manifest.config.get("identity") != config:
        return False
    problems = shard_problems(out, manifest)
    for name, why in problems.items():
        warnings.warn(f"{out / name}: {why}; rendering it again", stacklevel=2)
        (out / name).unlink(missing_ok=True)
    return not problems


def prepare_out_dir(out: Path, config: dict[str, Any], force: bool) -> bool:
    """Make ``out`` ready for a render of ``config``; True when it is already complete (nothing to do).

    Another configuration's output (or any other files) in ``out`` is refused unless ``force``, which removes
    the render's own files (shards, manifest, configuration, previews) and leaves foreign ones. The
    configuration is recorded (render-config.json) before any shard is written.
    """
    out.mkdir(parents=True, exist_ok=True)
    try:
        recorded = _recorded_config(out)
    except DataError:
        if not force:
            raise
        recorded = None
    if recorded == config and not force:
        if is_complete(out, config):
            return True
    elif any(p.name not in (LOCK_NAME, VERIFIED_NAME) for p in out.iterdir()):
        if not force:
            what = "another render configuration" if recorded is not None else "files that no render wrote"
            raise DataError(out, f"holds {what}; pass --force to replace it, or choose another --out")
        for path in _our_files(out):
            if path.is_dir():
                for child in sorted(path.iterdir()):
                    child.unlink()
                path.rmdir()
            else:
                path.unlink()
    (out / MANIFEST_NAME).unlink(missing_ok=True)
    write_text_atomic(out / CONFIG_NAME, json.dumps(config, indent=1, sort_keys=True) + "\n")
    return False


def shard_done(path: Path, jobs: Sequence[StyleJob]) -> bool:
    """Whether the shard file ``path`` exists and holds exactly ``jobs``' samples (a renamed, finished file)."""
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            return list(f.keys()) == [job.name for job in jobs]
    except OSError:
        return False


def render_shard(renderer: Renderer, out: Path, index: int, on_sample: Callable[[], None]) -> None:
    """Write shard ``index`` (its stale temporary files from killed runs removed first)."""
    path = out / shard_name(index)
    for stale in out.glob(f".{path.stem}.tmp*{path.suffix}"):
        stale.unlink(missing_ok=True)
    with ShardWriter(path, index) as writer:
        for job in renderer.shards[index]:
            writer.add(renderer.render(job))
            on_sample()


def pending_shards(renderer: Renderer, out: Path, worker: int = 0, workers: int = 1) -> list[int]:
    """The shards worker ``worker`` of ``workers`` owns (i % workers == worker) that are not finished yet."""
    owned = range(worker, len(renderer.shards), workers)
    return [i for i in owned if not shard_done(out / shard_name(i), renderer.shards[i])]


# ------------------------------------------------------------------------------------------ the run


@dataclass
class RenderResult:
    """What a render did: ``complete`` (already finished before: nothing done), samples rendered now, and
    the manifest (None when another rank writes it)."""

    complete: bool
    rendered: int
    manifest: Manifest | None
    figures: dict[str, Any] = field(default_factory=dict)


def run_render(
    inputs: RenderInputs,
    options: RenderOptions,
    out: Path,
    *,
    workers: int = 1,
    threads: int | None = None,
    force: bool = False,
    measure: bool = True,
    colmap: bool = True,
    preview: int = 0,
    progress: bool = True,
    echo: Echo = print,
) -> RenderResult:
    """The ``stylegen render`` command: check, render the missing shards, measure, write the manifest.

    ``workers`` > 1: that many spawned processes with ``threads`` intra-op threads each (default: the cores
    divided among them). Under torchrun (WORLD_SIZE > 1) each rank renders its shards and rank 0 measures
    and writes the manifest; ``workers`` must then be 1. ``preview`` > 0 writes that many contact sheets to
    ``out/preview``. Bad input raises DataError before any work.
    """
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    if workers < 1 or (world > 1 and workers > 1):
        raise ValueError(f"--workers must be >= 1, and 1 under torchrun (WORLD_SIZE {world}), got {workers}")
    out = Path(out)
    if world > 1 and options.device in ("auto", "cuda") and torch.cuda.is_available():
        options = _replace_device(options, f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
    renderer = open_renderer(inputs, options)
    # rank 0 holds the output's lock over the whole run: preparing, rendering, measuring and the manifest
    with lock_output_dir(out) if rank == 0 else contextlib.nullcontext():
        with rank_zero_sync(world) as sync:
            rendered = sync(lambda: _prepare(renderer, out, force))  # samples to render; None: complete
            if rendered is None:
                if rank == 0:
                    echo(f"{out}: already complete ({len(renderer.jobs)} samples, same configuration); nothing to do")
                return RenderResult(True, 0, read_manifest(out) if rank == 0 else None)
            start = time.perf_counter()
            if workers > 1 and rendered:
                _render_in_workers(inputs, options, out, renderer, workers, threads, progress)
            elif rendered:
                _render_here(renderer, out, rank, world, threads, progress)
            sync(lambda: None)  # every rank's shards exist past this point
            seconds = time.perf_counter() - start
        if rank != 0:
            return RenderResult(False, rendered, None)
        seconds_per_view = seconds / (rendered * options.views) if rendered else None
        return _measure_and_finish(renderer, out, rendered, seconds_per_view, measure, colmap, preview, echo)


def _measure_and_finish(
    renderer: Renderer,
    out: Path,
    rendered: int,
    seconds_per_view: float | None,
    measure: bool,
    colmap: bool,
    preview: int,
    echo: Echo,
) -> RenderResult:
    """Rank 0, once every shard exists: the self-measurement, the previews and the manifest."""
    figures: dict[str, Any] = {"render_seconds_per_view": seconds_per_view}
    cache: dict[str, Comparison] = {}

    def comparisons(count: int) -> list[Comparison]:
        """Comparisons of ``count`` evenly spaced jobs, each rendered once for the figures and the previews."""
        jobs = evenly_spaced(renderer.jobs, count)
        for job in jobs:
            if job.name not in cache:
                cache[job.name] = renderer.compare(job)
        return [cache[job.name] for job in jobs]

    if measure:
        figures.update(measure_all(renderer, comparisons(MEASURE_SAMPLES), colmap))
        for line in figures["verdicts"]:
            echo(line)
    for path in write_previews(comparisons(preview), out / PREVIEW_DIR):
        echo(f"preview: {path}")
    manifest = _write_manifest(renderer, out, figures)
    echo(f"{out}: {len(manifest.shards)} shards, {len(renderer.jobs)} samples ({rendered} rendered now)")
    return RenderResult(False, rendered, manifest, figures)


def _prepare(renderer: Renderer, out: Path, force: bool) -> int | None:
    """Rank 0's set-up: :func:`prepare_out_dir`, then the number of samples still to render (None: complete)."""
    if prepare_out_dir(out, renderer.config, force):
        return None
    return sum(len(renderer.shards[i]) for i in pending_shards(renderer, out))


def _replace_device(options: RenderOptions, device: str) -> RenderOptions:
    return RenderOptions(**{**asdict(options), "device": device})


def _render_here(renderer: Renderer, out: Path, rank: int, world: int, threads: int | None, progress: bool) -> None:
    """Render this process's missing shards (rank ``rank`` of ``world``; rank 0 shows its progress)."""
    todo = pending_shards(renderer, out, rank, world)
    count = sum(len(renderer.shards[i]) for i in todo)
    with (
        intra_op_threads(threads),
        tqdm(total=count, desc="render", unit="sample", disable=not progress or rank != 0) as bar,
    ):
        for index in todo:
            render_shard(renderer, out, index, lambda: bar.update(1))


def _render_in_workers(
    inputs: RenderInputs,
    options: RenderOptions,
    out: Path,
    renderer: Renderer,
    workers: int,
    threads: int | None,
    progress: bool,
) -> None:
    """Spawn ``workers`` processes (worker w renders shards i % workers == w); a progress bar over samples."""
    todo = pending_shards(renderer, out)
    count = sum(len(renderer.shards[i]) for i in todo)
    threads = threads or max(1, len(os.sched_getaffinity(0)) // workers)
    context = mp.get_context("spawn")
    done: mp.Queue = context.Queue()
    procs = [
        context.Process(target=_worker_main, args=(inputs, options, out, w, workers, threads, done, os.getpid()))
        for w in range(workers)
    ]
    for p in procs:
        p.start()
    with tqdm(total=count, desc="render", unit="sample", disable=not progress) as bar:
        while any(p.is_alive() for p in procs) or not done.empty():
            with contextlib.suppress(queue.Empty):
                bar.update(done.get(timeout=0.2))
    for p in procs:
        p.join()
    failed = [(w, p.exitcode) for w, p in enumerate(procs) if p.exitcode != 0]
    if failed:
        raise RuntimeError(f"render workers failed (worker, exit code): {failed}; see their messages above")


def _worker_main(
    inputs: RenderInputs,
    options: RenderOptions,
    out: Path,
    worker: int,
    workers: int,
    threads: int,
    done: mp.Queue,
    parent: int,
) -> None:
    """A spawned worker: its own models, its shards; exits when its parent is gone (killed)."""
    torch.set_num_threads(threads)
    if options.device in ("auto", "cuda") and torch.cuda.is_available():
        options = _replace_device(options, f"cuda:{worker % torch.cuda.device_count()}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the parent already showed the inputs' warnings
        renderer = open_renderer(inputs, options)

    def on_sample() -> None:
        if os.getppid() != parent:
            sys.exit(1)
        done.put(1)

    for index in pending_shards(renderer, out, worker, workers):
        render_shard(renderer, out, index, on_sample)


def _write_manifest(renderer: Renderer, out: Path, figures: dict[str, Any]) -> Manifest:
    """The manifest over every shard (sha256 of each file), the configuration and the figures."""
    shards = []
    for index, jobs in enumerate(renderer.shards):
        path = out / shard_name(index)
        if not shard_done(path, jobs):
            raise RuntimeError(f"{path} is missing or incomplete after rendering")
        shards.append({"name": path.name, "sha256": file_sha256(path), "samples": [job.name for job in jobs]})
    inputs = {name: None if value is None else str(value) for name, value in asdict(renderer.inputs).items()}
    config = {"identity": renderer.config, "inputs": inputs}
    manifest = Manifest(
        split_fingerprint=renderer.config["split_fingerprint"],
        dataset_fingerprint=renderer.config["dataset_fingerprint"],
        image_size=tuple(renderer.options.size),
        num_views=renderer.options.views,
        variants=renderer.options.variants,
        config=config,
        shards=shards,
        figures=canonical_json(figures),
    )
    write_manifest(out, manifest)
    return manifest
