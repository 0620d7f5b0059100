"""Speed and peak memory of ``trainer predict`` (trainer.predict.predict_dataset) on a synthetic scene.

Run: ``.venv/bin/python -m bench.predict [--size 1152x864] [--views 5] [--threads N] [--device cpu]
[--amp bf16]``.
A child process writes a small synthetic dataset (common.sources.synth: 3 scenes x ``--views`` views, one light,
rendered at a third or quarter of ``--size``, same aspect; the dataset resizes images and K to ``--size``);
this process then predicts its test scene through the real predict code (random seeded weights saved as a
checkpoint, ``--views`` views per sample, every reference view) and prints the wall seconds per view (the
whole predict_dataset call over the number of views: model load, data loading, inference and writing the
outputs) and the process's peak RSS (``ru_maxrss``), and the arithmetic: the forward's GFLOP per view
(torch's FlopCounterMode: convolutions and products; counted on the same network at a third of the size and
scaled by the pixel count: counted at half the size instead, 1152x864 gives 332.7 rather than 332.3) and the
rate the whole call achieved.
Goal (issue 11): at most 5 s per view and 2 GB at 1152x864 on the project's 2-core CPU (the official
CasMVSNet's figures beside ours: docs/results/speed.md). The load average is printed with the figures: on a shared
machine other processes slow the run down.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.timing import precision_label
from bench.train_step import synthetic_batch
from common.options import parse_size
from common.runtime.environment import prefer_huge_pages
from common.runtime.precision import AMP_DTYPES
from trainer import cpu_kernels
from trainer.model import CascadeMVSNet
from trainer.predict import PredictSettings, predict_dataset


def render_size(width: int, height: int) -> tuple[int, int]:
    """(width, height) divided by the largest of 4, 3, 2, 1 that leaves both sides multiples of 32 (same
    aspect): the size the synthetic images are rendered at (1152x864 -> 384x288)."""
    divisor = next(k for k in (4, 3, 2, 1) if width % (32 * k) == 0 and height % (32 * k) == 0)
    return width // divisor, height // divisor


def write_scene(out: Path, width: int, height: int, views: int) -> None:
    """The synthetic dataset, written by a child process so that its memory does not count here."""
    w, h = render_size(width, height)
    command = [sys.executable, "-m", "common.sources.synth", "--out", str(out), "--profile", "test", "--scenes", "3",
               "--views", str(views), "--lights", "1", "--size", f"{w}x{h}", "--quiet"]  # fmt: skip
    subprocess.run(command, check=True)


def gflop_per_view(width: int, height: int, views: int) -> float:
    """GFLOP of one eval forward of a ``views``-view sample at ``width`` x ``height``, counted at
    :func:`render_size` (random seeded weights and inputs: the count depends on the shapes only) and scaled
    by the pixel ratio."""
    small_w, small_h = render_size(width, height)
    sample = synthetic_batch(small_h, small_w, torch.Generator().manual_seed(0))
    order = [0, *[1 + i % 2 for i in range(views - 1)]]  # reference, then the two sources in turn
    proj = {stage: m[:, order] for stage, m in sample["proj_matrices"].items()}
    model = CascadeMVSNet().eval()
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(sample["imgs"][:, order], proj, sample["depth_values"], keep_prob_volumes=False)
    return counter.get_total_flops() / 1e9 * (width * height) / (small_w * small_h)


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="1152x864", help="WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--views", type=int, default=5, help="views per sample and reference views predicted")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's)")
    parser.add_argument(
        "--amp", choices=list(AMP_DTYPES), default="none", help="autocast dtype (trainer predict --amp)"
    )
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    width, height = parse_size(args.size)
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "data", Path(tmp) / "pred"
        write_scene(data, width, height, args.views)
        torch.manual_seed(0)
        checkpoint = Path(tmp) / "model.ckpt"
        torch.save({"model": CascadeMVSNet().state_dict()}, checkpoint)
        settings = PredictSettings(num_views=args.views, size=(width, height), amp=args.amp, device=args.device)
        kernel = cpu_kernels.kernel_loaded()  # built (once per machine) before the clock starts
        start = time.perf_counter()
        results = predict_dataset(data, checkpoint, out, settings, progress=False)
        seconds = time.perf_counter() - start
    views = sum(len(result.views) for result in results)
    peak_rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    load = os.getloadavg()[0]
    gflop = gflop_per_view(width, height, args.views)
    print(
        f"predict {width}x{height}{precision_label(args.amp)}, {args.views} views per sample, {views} views on {settings.device}"
        f" (torch {torch.__version__}, {torch.get_num_threads()} threads, load average {load:.1f},"
        f" compiled CPU variance kernel {'on' if kernel else 'off'}):"
        f" {seconds / views:.2f} s per view (incl. model load and writing); peak RSS {peak_rss_gb:.2f} GB;"
        f" {gflop:.0f} GFLOP per view, {gflop * views / seconds:.1f} GFLOP/s"
    )


if __name__ == "__main__":
    main()
