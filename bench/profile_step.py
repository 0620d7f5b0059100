"""Where the time of one supervised CasMVSNet training step goes (torch.profiler), and what a batch costs.

Run: ``.venv/bin/python -m bench.profile_step [--size 160x128] [--steps 3] [--threads N] [--rows 15]``.
Profiles ``--steps`` steps of bench.train_step's supervised step (after two warm-up steps) on the CPU and
prints the operators by self CPU time (forward and backward kernels alike: ``convolution_backward``,
``grid_sampler_2d_backward`` ...) and the forward's stages (the model's ``record_function`` labels:
feature, stageK.hypotheses / variance / regularization / regression; backward time is not attributed to
them). Then, with ``--batch-cost``, the seconds of forward + backward for batches of 1, 2 and 3 samples
under per-sample BatchNorm (trainer.model.per_sample_batch_norm: what batching the semi-supervised step's
passes would cost), each the best of two. ``--inference`` profiles ``--steps`` forwards without autograd in
eval mode instead (what ``trainer predict`` runs per sample: no probability volumes kept); ``--by-shape``
lists the operators per input shape (which layer a convolution or BatchNorm is).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile

from bench.train_step import supervised_step, synthetic_batch
from common.options import parse_size
from common.runtime.environment import prefer_huge_pages
from trainer.model import STAGES, CascadeMVSNet, per_sample_batch_norm

STAGE_LABELS = ("feature", *(f"{s}.{part}" for s in STAGES for part in ("variance", "regularization", "regression")))


def batch_seconds(model: CascadeMVSNet, sample: dict, count: int) -> float:
    """Best of two forward + backward passes of ``count`` copies of ``sample`` as one batch."""
    imgs = sample["imgs"].expand(count, -1, -1, -1, -1).contiguous()
    proj = {stage: m.expand(count, *m.shape[1:]) for stage, m in sample["proj_matrices"].items()}
    depth_values = sample["depth_values"].expand(count, -1)
    best = float("inf")
    for _ in range(2):
        start = time.perf_counter()
        with per_sample_batch_norm(model):
            outputs = model(imgs, proj, depth_values)
        sum(outputs[stage]["depth"].mean() for stage in STAGES).backward()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="160x128", help="WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's)")
    parser.add_argument("--rows", type=int, default=15, help="operators to print")
    parser.add_argument("--batch-cost", action="store_true", help="also time batches of 1, 2 and 3 samples")
    parser.add_argument("--inference", action="store_true", help="profile eval forwards without autograd")
    parser.add_argument("--by-shape", action="store_true", help="operators per input shape")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    width, height = parse_size(args.size)
    torch.manual_seed(0)
    model = CascadeMVSNet().train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    sample = synthetic_batch(height, width, torch.Generator().manual_seed(0))
    if args.inference:
        model.eval()

    def step() -> None:
        if not args.inference:
            supervised_step(model, optimizer, sample)
            return
        with torch.inference_mode():
            model(sample["imgs"], sample["proj_matrices"], sample["depth_values"], keep_prob_volumes=False)

    for _ in range(2):
        step()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=args.by_shape) as prof:
        for _ in range(args.steps):
            step()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events) / 1e6 / args.steps
    work = "inference forward" if args.inference else "supervised step"
    print(f"{work} {width}x{height}, {torch.get_num_threads()} threads: {total:.3f} CPU s per step (profiled)")
    print("operator                                  self CPU s/step   share")
    listed = prof.key_averages(group_by_input_shape=True) if args.by_shape else events
    top = sorted(listed, key=lambda e: e.self_cpu_time_total, reverse=True)[: args.rows]
    for event in top:
        seconds = event.self_cpu_time_total / 1e6 / args.steps
        shapes = f"  {str(event.input_shapes)[:90]}" if args.by_shape else ""
        print(f"{event.key[:40]:40s}  {seconds:14.3f}   {100 * seconds / total:5.1f}%{shapes}")
    print("forward stage                             CPU s/step (incl. children)")
    for event in events:
        if event.key in STAGE_LABELS:
            print(f"{event.key:40s}  {event.cpu_time_total / 1e6 / args.steps:14.3f}")
    if args.batch_cost:
        for count in (1, 2, 3):
            seconds = batch_seconds(model, sample, count)
            print(
                f"forward + backward, batch {count} (per-sample BatchNorm): {seconds:.3f} s, {seconds / count:.3f} s per sample"
            )


if __name__ == "__main__":
    main()
