"""`stylegen render`: style-augmented copies of every labeled sample, written as HDF5 shards (SDA-MVS Eq. 9, 11).

For each labeled sample (scene, reference view, light), exactly as :class:`common.datasets.MVSDataset` gives it
at ``size`` with ``views`` views, and each variant k = 0..K-1: the style is the REFERENCE image of one unlabeled
sample, drawn by :func:`style_choice` (a pure function of the seed, the sample key and k); every view v becomes

    I^g_v = SPN(Dec(WCT(F(I^l_v), F(I^u_1))), guide = I^l_v)          (STM then GPM; ``gpm=False``: STM only)

with the style's statistics computed once per (sample, variant) and the V views stylised as one batch. Outputs
are clamped to [0, 1] and rounded to uint8.

Shards (format: :mod:`common.shards`): jobs in sorted (scene, ref, light) order, variants inner, cut into fixed
chunks of ``samples_per_shard``; shard i is written by worker i % N (``--workers N`` processes, or torchrun
ranks from RANK / WORLD_SIZE), each to a temporary name renamed when complete. ``render-config.json`` (the
run's identity: everything the shard contents depend on) is written before any shard and ``manifest.json``
last, once every shard exists. A re-run of the same configuration keeps the finished shards and redoes the
rest, so an interrupted run (SIGKILL included) ends with the same files as an uninterrupted one; a finished
one returns at once. Contents do not depend on the worker count (measured: bitwise equal outputs with 1 and 2
intra-op threads on CPU; the tests compare workers 1 and 2).

Self-measurement (:func:`measure_style`, :func:`measure_geometry`, written into the manifest's ``figures``):
up to ``MEASURE_SAMPLES`` jobs, re-rendered four ways (original, RGB-WCT floor, STM only, STM + GPM):

- style: ratios d(output, style) / d(content, style) summed over (sample, view) pairs (lower = more style; 1 =
  no change): CIE Lab (OpenCV float Lab, L 0..100) channel mean (Euclidean) and covariance (Frobenius); a
  grey-level texture Gram of a fixed Gabor bank (Frobenius); the encoder's relu1_1 / relu2_1 Gram matrices,
  which are biased in favour of the STM (it matches statistics of the same features, random or not);
- geometry (the paper's Fig. 1(b)): RANSAC-verified SIFT inliers between the reference view and each source
  view, and COLMAP points triangulated with the known cameras, per mode; kept = mode / original, and the share
  of what the STM loses that the GPM wins back.

:func:`verdicts` turns the figures into plain sentences (printed), saying so when a module does not do its job.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import multiprocessing as mp
import os
import queue
import re
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np
import torch
from tqdm import tqdm

from common.datasets import MVSDataset, check_size
from common.errors import DataError
from common.io import Camera, PairEntry, to_uint8, write_image, write_text_atomic
from common.options import parse_size, select_device
from common.shards import (
    MANIFEST_NAME,
    Manifest,
    ShardWriter,
    StyleSample,
    read_manifest,
    sample_name,
    sha256_file,
    shard_name,
    write_manifest,
)
from common.splits import check_split, read_split, split_fingerprint
from stylegen.decoder import AutoEncoder, load_autoencoder
from stylegen.options import parse_levels, stm_levels
from stylegen.sparse import SparseOptions, triangulate_scene
from stylegen.spn import SPN, load_spn
from stylegen.vgg import RGB_LEVEL, weights_sha256
from stylegen.wct import DEFAULT_CONTENT_REG, DEFAULT_EPS, style_taps, stylize

RENDER_VERSION = 1
CONFIG_NAME = "render-config.json"
PREVIEW_DIR = "preview"
MEASURE_SAMPLES = 8
MODES = ("rgb", "stm", "stm+gpm")  # what the self-measurement compares with the original images
CLEARLY_BELOW = 0.8  # a style ratio at or above this does not count as "clearly below 1"
MOST = 0.5  # the GPM must win back at least this share of the geometry the STM loses
LOSS = 0.9  # STM+GPM below this share of STM alone's count: the GPM itself loses geometry

Key = tuple[str, int, int]  # (scene, reference view, light)
Echo = Callable[[str], None]


# ---------------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class RenderInputs:
    """The files a render reads: dataset root, split (``trainer split``), AE.pt (``fit-ae``), SPN.pt (``fit-spn``)."""

    data: Path
    split: Path
    ae: Path
    spn: Path


@dataclass(frozen=True)
class RenderOptions:
    """What the shards' contents depend on (besides the inputs' contents).

    variants: style copies K per labeled sample; levels: STM levels in the order run (coarse to fine, 0 = RGB
    WCT), None = the levels the SPN was trained for (SPN.pt's config; older files: the AE's decoder levels); alpha: WCT blend; size: (W, H) of the images, multiples
    of 32 (the training size); views: reference + sources per sample (the training ``num_views`` or more);
    seed: of the style draws; samples_per_shard: samples per shard file; gpm: filter the STM output with the
    SPN (False: the STM-only ablation); layout, list_name: how to read ``data`` (as ``trainer split`` did);
    device: "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...
    """

    variants: int = 1
    levels: tuple[int, ...] | None = None
    alpha: float = 1.0
    size: tuple[int, int] = (640, 512)
    views: int = 3
    seed: int = 0
    samples_per_shard: int = 32
    gpm: bool = True
    layout: str = "auto"
    list_name: str = "train"
    device: str = "auto"

    def __post_init__(self) -> None:
        check_size(self.size)
        if self.variants < 1 or self.views < 2 or self.samples_per_shard < 1 or self.seed < 0:
            raise ValueError(
                f"need variants >= 1, views >= 2, samples per shard >= 1 and seed >= 0, got {self.variants}, "
                f"{self.views}, {self.samples_per_shard} and {self.seed}"
            )
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.levels is not None and (not self.levels or len(set(self.levels)) != len(self.levels)):
            raise ValueError(f"levels must be distinct, at least one, got {self.levels}")


def options_from_text(levels: str | None, size: str, **fields: Any) -> RenderOptions:
    """RenderOptions from command-line text: ``levels`` as :func:`stylegen.options.parse_levels` reads them
    (deepest first; None: the AE's), ``size`` as "WxH", the other fields as they are."""
    return RenderOptions(levels=None if levels is None else parse_levels(levels), size=parse_size(size), **fields)


# ------------------------------------------------------------------------------------------------ jobs


@dataclass(frozen=True)
class StyleJob:
    """One style-augmented sample to render: the labeled sample, the variant and the style drawn for it."""

    key: Key
    variant: int
    style: Key

    @property
    def name(self) -> str:
        return sample_name(*self.key, self.variant)


def style_choice(seed: int, key: Key, variant: int, count: int) -> int:
    """Index (0..count-1) of the style of ``variant`` of sample ``key``: a pure function of its arguments.

    A numpy Generator seeded from sha256 of (seed, key) permutes the ``count`` styles; variant k takes the
    k-th (cycling when K > count), so a sample's variants use distinct styles where there are enough.
    """
    if count < 1:
        raise ValueError("no style to choose from")
    text = json.dumps(["stylegen-render-style", int(seed), key[0], int(key[1]), int(key[2])])
    digest = hashlib.sha256(text.encode()).digest()
    order = np.random.default_rng(int.from_bytes(digest[:16], "little")).permutation(count)
    return int(order[variant % count])


def plan_jobs(labeled: Sequence[Key], styles: Sequence[Key], variants: int, seed: int) -> list[StyleJob]:
    """Every (labeled sample, variant), sorted keys then variants, with its style from ``styles`` (sorted)."""
    pool = sorted(set(styles))
    return [
        StyleJob(key, k, pool[style_choice(seed, key, k, len(pool))])
        for key in sorted(set(labeled))
        for k in range(variants)
    ]


def chunk_jobs(jobs: Sequence[StyleJob], per_shard: int) -> list[list[StyleJob]]:
    """Fixed consecutive chunks of ``per_shard`` jobs: shard i holds jobs [i * per_shard, (i + 1) * per_shard)."""
    return [list(jobs[i : i + per_shard]) for i in range(0, len(jobs), per_shard)]


def evenly_spaced(items: Sequence[Any], count: int) -> list[Any]:
    """Up to ``count`` items spread evenly over ``items`` (first and last included), in order."""
    if count <= 0 or not items:
        return []
    picks = sorted({int(round(x)) for x in np.linspace(0, len(items) - 1, min(count, len(items)))})
    return [items[i] for i in picks]


# -------------------------------------------------------------------------------------------- renderer


@dataclass(frozen=True)
class Comparison:
    """One sample rendered every way the self-measurement compares; float (V, 3, H, W) in [0, 1] on CPU,
    uint8-quantised like the shards. ``outputs``: :data:`MODES` -> images; ``style``: (3, H, W)."""

    job: StyleJob
    view_ids: tuple[int, ...]
    cameras: tuple[Camera, ...]
    content: torch.Tensor
    style: torch.Tensor
    outputs: dict[str, torch.Tensor]


class Renderer:
    """The loaded, checked inputs of a render: datasets, the AE and SPN on ``device``, the jobs and shards.

    Use :func:`open_renderer`, which refuses bad input (DataError naming the file) before any work.
    """

    def __init__(
        self,
        inputs: RenderInputs,
        options: RenderOptions,
        samples: MVSDataset,
        labeled: Sequence[Key],
        styles: Sequence[Key],
        ae: AutoEncoder,
        spn: SPN,
        spn_id: str,
        levels: tuple[int, ...],
        split_id: str,
        device: torch.device,
    ) -> None:
        self.inputs, self.options = inputs, options
        self.samples, self.ae, self.spn, self.levels, self.device = samples, ae, spn, levels, device
        self._index = {(s, r, light): i for i, (s, r, _, light) in enumerate(samples.keys)}
        self.jobs = plan_jobs(labeled, styles, options.variants, options.seed)
        self.shards = chunk_jobs(self.jobs, options.samples_per_shard)
        self.config: dict[str, Any] = _canonical(
            {
                "render_version": RENDER_VERSION,
                "ae_id": ae.ae_id,
                "spn_id": spn_id,
                "split_fingerprint": split_id,
                "dataset_fingerprint": samples.fingerprint(),
                "layout": samples.layout,
                "list": options.list_name,
                "image_size": list(options.size),
                "num_views": options.views,
                "variants": options.variants,
                "levels": list(levels),
                "alpha": options.alpha,
                "eps": DEFAULT_EPS,
                "content_reg": {str(k): DEFAULT_CONTENT_REG[k] for k in levels},
                "gpm": options.gpm,
                "seed": options.seed,
                "samples_per_shard": options.samples_per_shard,
                "device": device.type,
                "num_samples": len(self.jobs),
            }
        )

    def sample(self, key: Key) -> dict:
        """The dataset sample (scene, ref, light) at the render size (see :class:`MVSDataset`)."""
        return self.samples[self._index[key]]

    @torch.inference_mode()
    def stylize(self, content: torch.Tensor, style: torch.Tensor, levels: Sequence[int], gpm: bool) -> torch.Tensor:
        """STM (+ GPM) of ``content`` (V, 3, H, W) towards ``style`` (1, 3, H, W), both in [0, 1] on the
        device; style taps computed once for the V views; returns (V, 3, H, W) in [0, 1]."""
        taps = style_taps(self.ae.encoder, style, levels)
        out = stylize(self.ae.encoder, self.ae.decoders, content, taps, levels, self.options.alpha)
        return self.spn(out, content).clamp(0.0, 1.0) if gpm else out

    def render(self, job: StyleJob) -> StyleSample:
        """The style-augmented sample of ``job`` as uint8 images (V, H, W, 3)."""
        sample = self.sample(job.key)
        content = sample["imgs"].to(self.device)
        style = self.sample(job.style)["imgs"][:1].to(self.device)
        images = self.stylize(content, style, self.levels, self.options.gpm)
        views = (sample["ref_view"], *sample["src_views"].tolist())
        (scene, ref, light), (style_scene, style_view, style_light) = job.key, job.style
        return StyleSample(
            images=to_uint8(images.permute(0, 2, 3, 1).cpu().numpy()),
            scene=scene,
            ref_view=ref,
            view_ids=tuple(views),
            light=light,
            style_scene=style_scene,
            style_view=style_view,
            style_light=style_light,
            variant=job.variant,
        )

    def compare(self, job: StyleJob) -> Comparison:
        """``job``'s sample rendered as RGB-WCT, STM only and STM + GPM (all uint8-quantised)."""
        sample = self.sample(job.key)
        content = sample["imgs"].to(self.device)
        style = self.sample(job.style)["imgs"][:1].to(self.device)
        runs = {"rgb": ((RGB_LEVEL,), False), "stm": (self.levels, False), "stm+gpm": (self.levels, True)}
        outputs = {mode: _quantised(self.stylize(content, style, lv, gpm)) for mode, (lv, gpm) in runs.items()}
        views = (sample["ref_view"], *sample["src_views"].tolist())
        cameras = tuple(self.samples.camera(job.key[0], v) for v in views)
        return Comparison(job, views, cameras, sample["imgs"], style[0].cpu(), outputs)


def _quantised(images: torch.Tensor) -> torch.Tensor:
    return torch.round(images.clamp(0, 1) * 255.0).cpu() / 255.0


def _canonical(value: Any) -> Any:
    """The JSON round trip of ``value`` (tuples -> lists, int keys -> str): what a file read back compares equal to."""
    return json.loads(json.dumps(value, sort_keys=True))


def open_renderer(inputs: RenderInputs, options: RenderOptions) -> Renderer:
    """Read and check everything a render needs before any work; DataError naming the file otherwise.

    The split must be of this dataset (list and layout as ``trainer split`` used); the SPN must have been
    trained on this AE; the AE needs a decoder for every level asked for; the split's unlabeled units need
    samples here (the styles). ValueError for bad options.
    """
    split = read_split(inputs.split)
    samples = MVSDataset(inputs.data, list_name=options.list_name, layout=options.layout, num_views=options.views,
                         size=options.size, load_depth=False)  # fmt: skip
    check_split(split, samples.fingerprint(), inputs.split)
    keys = sorted({(s, r, light) for s, r, _, light in samples.keys})
    labeled_units, unlabeled_units = set(split.labeled), set(split.unlabeled)
    labeled = [k for k in keys if f"{k[0]}/{k[1]:08d}" in labeled_units]
    styles = [k for k in keys if f"{k[0]}/{k[1]:08d}" in unlabeled_units]
    if not labeled:
        raise DataError(inputs.split, f"none of its {len(split.labeled)} labeled units has a sample in {inputs.data}")
    if not styles:
        raise DataError(
            inputs.split, f"none of its {len(split.unlabeled)} unlabeled units has a sample in {inputs.data} "
            f"(list {options.list_name!r}): there is no style to transfer"
        )  # fmt: skip
    device = select_device(options.device)
    ae = load_autoencoder(inputs.ae, device)
    checkpoint = load_spn(inputs.spn, device, expected_ae_id=ae.ae_id)
    trained = checkpoint.config.get("levels")
    trained = tuple(trained) if isinstance(trained, list) else tuple(sorted(ae.levels, reverse=True))
    levels = stm_levels(inputs.ae, ae.levels, options.levels if options.levels is not None else trained, "the render")
    if options.gpm and levels != trained:
        warnings.warn(
            f"{inputs.spn}: the SPN was trained on the distortion of STM levels {list(trained)}, the render uses "
            f"{list(levels)}; train it for these levels (fit-spn --levels) for the GPM to fit",
            stacklevel=2,
        )
    spn_id = weights_sha256(checkpoint.spn.state_dict())
    return Renderer(
        inputs, options, samples, labeled, styles, ae, checkpoint.spn, spn_id, levels, split_fingerprint(split), device
    )


# --------------------------------------------------------------------------------------- output folder


def _our_files(out: Path) -> list[Path]:
    """Files and folders in ``out`` that a render writes (and ``--force`` removes)."""
    names = [MANIFEST_NAME, CONFIG_NAME, PREVIEW_DIR]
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
    """Whether ``out`` holds a finished render of ``config``: its manifest records it and every shard exists."""
    if not (out / MANIFEST_NAME).exists():
        return False
    manifest = read_manifest(out)
    return manifest.config.get("identity") == config and all((out / s["name"]).is_file() for s in manifest.shards)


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
    elif any(out.iterdir()):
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
    with _process_group(world) as sync:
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
    figures: dict[str, Any] = {"render_seconds_per_view": seconds / (rendered * options.views) if rendered else None}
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


@contextlib.contextmanager
def _process_group(world: int) -> Iterator[Callable[[Callable[[], Any]], Any]]:
    """A ``sync(fn)`` that runs ``fn`` on rank 0 and hands its result (or its error) to every rank; with one
    process it just calls ``fn``. Under torchrun a gloo group (long timeout: ranks wait for each other's shards)."""
    if world <= 1:
        yield lambda fn: fn()
        return
    import torch.distributed as dist

    owner = not dist.is_initialized()
    if owner:
        dist.init_process_group("gloo", timeout=timedelta(days=7))

    def sync(fn: Callable[[], Any]) -> Any:
        box: list[Any] = [None]
        if dist.get_rank() == 0:
            try:
                box[0] = ("ok", fn())
            except (DataError, ValueError) as e:
                box[0] = ("error", e)
        dist.broadcast_object_list(box, src=0)
        status, value = box[0]
        if status == "error":
            raise value
        return value

    try:
        yield sync
    finally:
        if owner:
            dist.destroy_process_group()


def _render_here(renderer: Renderer, out: Path, rank: int, world: int, threads: int | None, progress: bool) -> None:
    """Render this process's missing shards (rank ``rank`` of ``world``; rank 0 shows its progress)."""
    todo = pending_shards(renderer, out, rank, world)
    count = sum(len(renderer.shards[i]) for i in todo)
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        with tqdm(total=count, desc="render", unit="sample", disable=not progress or rank != 0) as bar:
            for index in todo:
                render_shard(renderer, out, index, lambda: bar.update(1))
    finally:
        torch.set_num_threads(previous)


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
        shards.append({"name": path.name, "sha256": sha256_file(path), "samples": [job.name for job in jobs]})
    inputs = {name: str(value) for name, value in asdict(renderer.inputs).items()}
    config = {"identity": renderer.config, "inputs": inputs}
    manifest = Manifest(
        split_fingerprint=renderer.config["split_fingerprint"],
        dataset_fingerprint=renderer.config["dataset_fingerprint"],
        image_size=tuple(renderer.options.size),
        num_views=renderer.options.views,
        variants=renderer.options.variants,
        config=config,
        shards=shards,
        figures=_canonical(figures),
    )
    write_manifest(out, manifest)
    return manifest


# ------------------------------------------------------------------------------------ self-measurement


def lab_statistics(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (3,) and covariance (3, 3) (over pixels, N - 1) of an RGB float image (H, W, 3) in [0, 1] in
    OpenCV's float CIE Lab (L 0..100, a and b about -127..127)."""
    lab = cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2Lab).reshape(-1, 3)
    mean = lab.mean(axis=0, dtype=np.float64)
    return mean, _second_moments(lab.T - mean[:, None]) * (lab.shape[0] / (lab.shape[0] - 1))


def _second_moments(features: np.ndarray) -> np.ndarray:
    """(C, C) float64 mean over N of outer products of (C, N) features. The product runs in torch (its
    thread setting), not numpy's BLAS, whose own thread pool spin-waits badly beside torch's on a busy CPU
    (measured: 120 ms for a 24 x 4096 Gram on the shared 2 cores, against 1 ms when idle)."""
    f = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float64))
    return (f @ f.T).numpy() / f.shape[1]


GABOR_RADIUS = 24  # the largest kernel's (wavelength 16 px, support 3 wavelengths)


def _gabor_bank() -> np.ndarray:
    """(24, 49, 49) zero-mean Gabor kernels: wavelengths 4, 8, 16 px, 4 orientations, even and odd phase
    (sigma = wavelength / 2, support 3 wavelengths), each zero-padded to the largest support."""
    size = 2 * GABOR_RADIUS + 1
    bank = np.zeros((24, size, size))
    kernels = []
    for wavelength in (4.0, 8.0, 16.0):
        side = 2 * int(round(1.5 * wavelength)) + 1
        for theta in np.arange(4) * np.pi / 4:
            for phase in (0.0, np.pi / 2):
                k = cv2.getGaborKernel((side, side), wavelength / 2, theta, wavelength, 1.0, phase, cv2.CV_64F)
                kernels.append((k - k.mean()) / np.abs(k).sum())
    for out, k in zip(bank, kernels, strict=True):
        r = k.shape[0] // 2
        out[GABOR_RADIUS - r : GABOR_RADIUS + r + 1, GABOR_RADIUS - r : GABOR_RADIUS + r + 1] = k
    return bank


GABOR_BANK = _gabor_bank()


@functools.lru_cache(maxsize=4)
def _gabor_spectra(shape: tuple[int, int]) -> np.ndarray:
    """rfft2 of the bank's kernels, flipped (correlation as convolution) and centred on the origin, at ``shape``."""
    placed = np.zeros((len(GABOR_BANK), *shape))
    placed[:, : GABOR_BANK.shape[1], : GABOR_BANK.shape[2]] = GABOR_BANK[:, ::-1, ::-1]
    return np.fft.rfft2(np.roll(placed, (-GABOR_RADIUS, -GABOR_RADIUS), axis=(1, 2)))


def texture_gram(image: np.ndarray) -> np.ndarray:
    """(24, 24) Gram matrix (mean over pixels of outer products) of the responses (correlation, borders
    reflected as numpy's "symmetric" padding) of :data:`GABOR_BANK` to the grey level (Lab L / 100) of an RGB
    float image (H, W, 3). Position-free texture statistics that do not depend on the STM's encoder; computed
    by FFT on the padded image (the padding is as wide as the largest kernel, so nothing wraps around)."""
    lab = cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2Lab)
    grey = lab[..., 0].astype(np.float64) / 100.0
    h, w = grey.shape
    padded = np.pad(grey, GABOR_RADIUS, mode="symmetric")
    spectra = np.fft.rfft2(padded) * _gabor_spectra(padded.shape)
    responses = np.fft.irfft2(spectra, s=padded.shape)[
        :, GABOR_RADIUS : GABOR_RADIUS + h, GABOR_RADIUS : GABOR_RADIUS + w
    ]
    return _second_moments(responses.reshape(len(GABOR_BANK), -1))


def encoder_grams(encoder: torch.nn.Module, images: torch.Tensor) -> dict[int, np.ndarray]:
    """Gram matrices f f^T / N (uncentred, as Gatys et al.) of the encoder's relu1_1 and relu2_1 features of
    ``images`` (B, 3, H, W): {level: (B, C, C)}."""
    device = next(encoder.parameters()).device
    with torch.inference_mode():
        taps = encoder.taps(images.to(device), (1, 2))
    grams = {}
    for level, f in taps.items():
        flat = f.flatten(2).double()
        grams[level] = (flat @ flat.mT / flat.shape[-1]).cpu().numpy()
    return grams


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


def measure_style(comparisons: Sequence[Comparison], encoder: torch.nn.Module) -> dict[str, Any]:
    """Style ratios per mode, sum over (sample, view) of d(output, style) over the same sum of d(content, style):
    ``lab_mean`` (Euclidean), ``lab_cov`` (Frobenius), ``texture_gram`` (Frobenius, :func:`texture_gram`),
    ``encoder_gram_relu1_1`` / ``relu2_1`` (Frobenius, :func:`encoder_grams`; biased towards the STM).
    1 = as far from the style as the content, 0 = the style's statistics exactly."""
    names = ("lab_mean", "lab_cov", "texture_gram", "encoder_gram_relu1_1", "encoder_gram_relu2_1")
    sums = {mode: dict.fromkeys(names, 0.0) for mode in ("content", *MODES)}
    for c in comparisons:
        style_img = c.style.permute(1, 2, 0).numpy()
        s_mean, s_cov = lab_statistics(style_img)
        s_tex = texture_gram(style_img)
        s_gram = {k: g[0] for k, g in encoder_grams(encoder, c.style[None]).items()}
        for mode, images in (("content", c.content), *c.outputs.items()):
            grams = encoder_grams(encoder, images)
            for v in range(images.shape[0]):
                img = images[v].permute(1, 2, 0).numpy()
                mean, cov = lab_statistics(img)
                d = sums[mode]
                d["lab_mean"] += float(np.linalg.norm(mean - s_mean))
                d["lab_cov"] += float(np.linalg.norm(cov - s_cov))
                d["texture_gram"] += float(np.linalg.norm(texture_gram(img) - s_tex))
                d["encoder_gram_relu1_1"] += float(np.linalg.norm(grams[1][v] - s_gram[1]))
                d["encoder_gram_relu2_1"] += float(np.linalg.norm(grams[2][v] - s_gram[2]))
    return {mode: {n: _ratio(sums[mode][n], sums["content"][n]) for n in names} for mode in MODES}


def sift_inliers(image_a: np.ndarray, image_b: np.ndarray, ratio: float = 0.75, threshold_px: float = 1.0) -> int:
    """RANSAC-verified SIFT matches between two uint8 RGB images (H, W, 3): Lowe's ratio test, then a
    fundamental matrix by RANSAC (``threshold_px``, confidence 0.999, OpenCV RNG seeded 0); 0 below 8 matches."""
    sift = cv2.SIFT_create()
    found = [sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in (image_a, image_b)]
    (kp_a, des_a), (kp_b, des_b) = found
    if des_a is None or des_b is None or len(kp_a) < 2 or len(kp_b) < 2:
        return 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_a, des_b, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < 8:
        return 0
    pts_a = np.float32([kp_a[m.queryIdx].pt for m in good])
    pts_b = np.float32([kp_b[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(pts_a, pts_b, cv2.FM_RANSAC, threshold_px, 0.999)
    return 0 if mask is None else int(mask.sum())


def _uint8_views(images: torch.Tensor) -> list[np.ndarray]:
    return [to_uint8(im.permute(1, 2, 0).numpy()) for im in images]


def colmap_points(
    image_sets: Sequence[Sequence[np.ndarray]], cameras: Sequence[Sequence[Camera]], workdir: Path | None = None
) -> int:
    """Points COLMAP triangulates (known cameras) from several samples' views at once: each set of uint8
    images with its cameras is matched only within itself (pair-guided, view 0 with the others); two-view
    tracks kept. One COLMAP run (:func:`stylegen.sparse.triangulate_scene`), single-threaded and seeded."""
    with tempfile.TemporaryDirectory(prefix="measure-", dir=workdir) as tmp:
        images, cams, pairs = {}, {}, []
        for s, (views, views_cams) in enumerate(zip(image_sets, cameras, strict=True)):
            ids = [s * 1000 + v for v in range(len(views))]
            for vid, image, cam in zip(ids, views, views_cams, strict=True):
                path = Path(tmp) / f"{vid:08d}.png"
                write_image(path, image)
                images[vid], cams[vid] = path, cam
            pairs.append(PairEntry(ids[0], tuple(ids[1:]), tuple(1.0 for _ in ids[1:])))
        options = SparseOptions(pair_guided=True, ignore_two_view_tracks=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "nothing triangulated" is a figure here, not a warning
            return triangulate_scene(images, cams, Path(tmp), pairs, options, scene="measure").num_points


def measure_geometry(
    comparisons: Sequence[Comparison], colmap: bool = True, workdir: Path | None = None
) -> dict[str, Any]:
    """Cross-view geometry per mode (and the original): ``sift_inliers`` summed over samples and (reference,
    source) view pairs; ``colmap_points`` (if ``colmap``); for each, ``kept`` = mode / original and
    ``gpm_recovered`` = (STM+GPM - STM) / (original - STM), the share of what the STM loses that the GPM keeps
    (None when the STM loses nothing)."""
    sets = {"original": [_uint8_views(c.content) for c in comparisons]}
    sets.update({mode: [_uint8_views(c.outputs[mode]) for c in comparisons] for mode in MODES})
    counts: dict[str, dict[str, int]] = {"sift_inliers": {}}
    for mode, samples in sets.items():
        counts["sift_inliers"][mode] = sum(
            sift_inliers(views[0], views[v]) for views in samples for v in range(1, len(views))
        )
    if colmap:
        cameras = [c.cameras for c in comparisons]
        counts["colmap_points"] = {mode: colmap_points(samples, cameras, workdir) for mode, samples in sets.items()}
    figures: dict[str, Any] = {}
    for name, per_mode in counts.items():
        orig, stm, gpm = per_mode["original"], per_mode["stm"], per_mode["stm+gpm"]
        figures[name] = {
            "counts": per_mode,
            "kept": {mode: _ratio(per_mode[mode], orig) for mode in MODES},
            "gpm_recovered": _ratio(gpm - stm, orig - stm) if orig > stm else None,
        }
    return figures


def measure_all(renderer: Renderer, comparisons: Sequence[Comparison], colmap: bool = True) -> dict[str, Any]:
    """The manifest's self-measurement figures (style, geometry, what was measured) and their verdicts."""
    figures: dict[str, Any] = {
        "measured_samples": [c.job.name for c in comparisons],
        "levels": list(renderer.levels),
        "encoder": renderer.ae.encoder_info.source,
        "style": measure_style(comparisons, renderer.ae.encoder),
        "geometry": measure_geometry(comparisons, colmap),
    }
    figures["verdicts"] = verdicts(figures)
    return figures


def _fmt(x: float | None) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def verdicts(figures: dict[str, Any]) -> list[str]:
    """Plain sentences on whether the STM moves the style (ratios clearly below 1, i.e. < ``CLEARLY_BELOW``),
    beside the RGB-WCT floor, and whether the GPM keeps most (>= ``MOST``) of the geometry the STM loses, or
    itself loses some (STM+GPM below ``LOSS`` times STM alone)."""
    style, lines = figures["style"], []
    random = " (random encoder)" if figures.get("encoder") == "random" else ""
    for key, what in (("lab_cov", "colour (Lab covariance)"), ("texture_gram", "texture (Gabor Gram)")):
        stm, gpm, rgb = style["stm"][key], style["stm+gpm"][key], style["rgb"][key]
        ok = stm is not None and stm < CLEARLY_BELOW
        lines.append(
            f"STM{random} {what}: ratio {_fmt(stm)} (STM+GPM {_fmt(gpm)}, RGB-WCT floor {_fmt(rgb)}): "
            + (
                "moves it toward the style"
                if ok
                else f"does NOT clearly move it toward the style (not < {CLEARLY_BELOW})"
            )
        )
    for name, what in (("sift_inliers", "SIFT inliers"), ("colmap_points", "COLMAP points")):
        if name not in figures["geometry"]:
            continue
        g = figures["geometry"][name]
        counts, kept, recovered = g["counts"], g["kept"], g["gpm_recovered"]
        head = (f"geometry, {what}: original {counts['original']}, RGB-WCT {counts['rgb']} (kept {_fmt(kept['rgb'])}), "
                f"STM {counts['stm']} (kept {_fmt(kept['stm'])}), STM+GPM {counts['stm+gpm']} (kept {_fmt(kept['stm+gpm'])})")  # fmt: skip
        if counts["original"] == 0:
            tail = "nothing to compare (no matches on the originals)"
        elif counts["stm+gpm"] < LOSS * counts["stm"]:
            tail = f"the GPM LOSES geometry the STM alone kept ({counts['stm+gpm']} vs {counts['stm']}): it harms"
        elif recovered is None:
            tail = "the STM loses nothing here"
        elif recovered >= MOST:
            tail = f"the GPM keeps {recovered:.0%} of what the STM loses"
        else:
            tail = f"the GPM does NOT keep most of what the STM loses (recovers {recovered:.0%}, needs >= {MOST:.0%})"
        lines.append(f"{head}: {tail}")
    return lines


# -------------------------------------------------------------------------------------------- previews


PREVIEW_COLUMNS = ("content", "style", "STM only", "STM+GPM")


def _label(image: np.ndarray, text: str, origin: tuple[int, int], scale: float) -> None:
    """Draw ``text`` in white with a black outline onto uint8 RGB ``image`` (in place)."""
    for colour, thickness in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def contact_sheet(comparison: Comparison) -> np.ndarray:
    """uint8 RGB sheet: rows = views, columns content | style | STM only | STM+GPM, a header row of labels."""
    content = _uint8_views(comparison.content)
    style = to_uint8(comparison.style.permute(1, 2, 0).numpy())
    stm, gpm = _uint8_views(comparison.outputs["stm"]), _uint8_views(comparison.outputs["stm+gpm"])
    h, w = style.shape[:2]
    scale = max(0.3, w / 640)
    header_h = int(round(30 * scale)) + 4
    sheet = np.full((header_h + h * len(content), 4 * w, 3), 32, np.uint8)
    for j, name in enumerate(PREVIEW_COLUMNS):
        _label(sheet, name, (j * w + 3, header_h - 6), scale)
    for i, view in enumerate(comparison.view_ids):
        top = header_h + i * h
        for j, image in enumerate((content[i], style, stm[i], gpm[i])):
            sheet[top : top + h, j * w : (j + 1) * w] = image
        _label(sheet, f"view {view}", (3, top + int(round(24 * scale))), scale)
    return sheet


def write_previews(comparisons: Sequence[Comparison], folder: Path) -> list[Path]:
    """One contact sheet PNG per comparison in ``folder``, named after the sample; returns the paths."""
    paths = []
    for c in comparisons:
        scene, ref, light = c.job.key
        safe = re.sub(r"[^\w.-]", "_", scene)
        path = Path(folder) / f"{safe}_{ref:08d}_l{light}_v{c.job.variant}.png"
        write_image(path, contact_sheet(c))
        paths.append(path)
    return paths


def run_preview(
    inputs: RenderInputs, options: RenderOptions, out: Path, samples: int = 4, echo: Echo = print
) -> list[Path]:
    """The ``stylegen preview`` command: contact sheets of ``samples`` evenly spaced jobs in ``out``."""
    renderer = open_renderer(inputs, options)
    paths = write_previews([renderer.compare(job) for job in evenly_spaced(renderer.jobs, samples)], Path(out))
    for path in paths:
        echo(f"preview: {path}")
    return paths
