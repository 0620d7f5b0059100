"""Speed and memory of one FULL semi-supervised training step (trainer.objective.train_step), batch 1, 3 views.

Run: ``.venv/bin/python -m bench.train_semi [--size 160x128|640x512] [--steps 3] [--warmup 1] [--device cpu]
[--pass-batching auto|batched|sequential]``.
A step is what `trainer fit` runs with all four terms of Eq. 13 (trainer.objective's pass groups): the
unlabeled sample's clean pass (L_photo on every stage), its augmented pass through stage 1 (L_consis against
the clean pass's detached stage-1 volume), then the labeled sample's style variant (L_style) and the labeled
sample itself (L_sup), as one batch of two under per-sample BatchNorm or one after the other
(``--pass-batching``, default trainer fit's: auto), each group backpropagated after its forward, then Adam.
The samples are bench.train_step's synthetic scene (random images, three cameras 5 degrees apart, DTU-like
hypotheses); the style images are a tinted copy and the augmentation is trainer.augment's default. Prints
median, best and worst seconds per step after the warm-up steps and the process's peak RSS (``ru_maxrss``:
run one size per process) and, on CUDA, the peak allocated memory. ``--threads`` sets torch's CPU threads.
"""

from __future__ import annotations

import argparse
from typing import get_args

import torch

from bench.timing import report_steps, timed
from bench.train_step import synthetic_batch, to_device
from common.options import parse_size
from common.runtime.environment import prefer_huge_pages
from trainer.augment import AugmentConfig, augment_views
from trainer.choices import PassBatching
from trainer.config import FitConfig
from trainer.losses import parse_terms
from trainer.model import CascadeMVSNet
from trainer.objective import MicroBatch, SemiSupervisedObjective, train_step


def semi_supervised_batch(height: int, width: int, seed: int, device: torch.device) -> MicroBatch:
    """A labeled sample with a style variant, an unlabeled sample (no GT) and its augmented images."""
    generator = torch.Generator().manual_seed(seed)
    labeled = synthetic_batch(height, width, generator)
    labeled["style_imgs"] = (labeled["imgs"] * torch.tensor([0.8, 1.0, 1.2])[:, None, None]).clamp(0, 1)
    unlabeled = synthetic_batch(height, width, generator)
    del unlabeled["depth"], unlabeled["mask"]
    labeled, unlabeled = to_device(labeled, device), to_device(unlabeled, device)
    augmented = augment_views(unlabeled["imgs"], AugmentConfig(), torch.Generator().manual_seed(seed + 1))
    return MicroBatch(labeled, unlabeled, augmented)


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="160x128", help="WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's)")
    parser.add_argument("--pass-batching", default="auto", choices=get_args(PassBatching))
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    width, height = parse_size(args.size)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    model = CascadeMVSNet().to(device).train()
    config = FitConfig(pass_batching=args.pass_batching, size=(width, height))  # auto reads the size
    objective = SemiSupervisedObjective(model, parse_terms("sup,photo,consis,style"), config, None)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, betas=(0.9, 0.999))
    scaler = torch.amp.GradScaler(device.type, enabled=False)
    batch = semi_supervised_batch(height, width, args.seed, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    timing = timed(
        lambda: train_step(objective, objective, optimizer, scaler, [batch]), args.steps, device, args.warmup
    )
    label = f"semi-supervised step (sup+photo+consis+style, labeled passes {args.pass_batching})"
    report_steps(label, (width, height), device, timing, args.warmup)


if __name__ == "__main__":
    main()
