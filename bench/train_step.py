"""Speed and memory of one CasMVSNet training step (trainer.model), batch 1, 3 views.

Run: ``.venv/bin/python -m bench.train_step [--size 160x128|640x512] [--steps 5] [--warmup 2] [--device cpu]
[--threads N] [--amp bf16]``.
A supervised step is forward + the official smooth-L1 loss (trainer.losses.supervised_loss, stage weights
0.5 / 1 / 2) + backward + Adam step on a synthetic scene (random images, three cameras 5 degrees apart around a point 650 mm away, DTU-like
hypotheses 425 + 2.65 k mm). Prints median, best and worst seconds per step after the warm-up steps, and the
process's peak RSS (``ru_maxrss``, so run one size per process) and, on CUDA, the peak allocated memory.
The official CasMVSNet's figures on the same CPU, beside ours: docs/results/speed.md. The semi-supervised step is benchmarked by bench.train_semi; bench.train runs both.
"""

from __future__ import annotations

import argparse
import math

import torch

from bench.timing import precision_label, report_steps, timed
from common.options import parse_size
from common.runtime.environment import prefer_huge_pages
from common.runtime.precision import AMP_DTYPES, amp_dtype
from trainer.losses import supervised_loss
from trainer.model import STAGE_SCALES, STAGES, CascadeMVSNet

NUM_VIEWS = 3


def rotation_y(angle: float) -> torch.Tensor:
    """World -> camera rotation of a camera turned by ``angle`` radians about the world y axis."""
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def synthetic_batch(height: int, width: int, gen: torch.Generator) -> dict:
    """A batch-1 sample in the dataset convention (see trainer.model), labeled, with random content."""
    pivot = torch.tensor([0.0, 0.0, 650.0])
    extrinsics = []
    for angle in (0.0, math.radians(5.0), math.radians(-5.0)):
        rot = rotation_y(angle)
        centre = pivot - rot.T @ torch.tensor([0.0, 0.0, 650.0])
        extrinsic = torch.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = rot, -rot @ centre
        extrinsics.append(extrinsic)
    proj_matrices, depth, mask = {}, {}, {}
    for stage, scale in zip(STAGES, STAGE_SCALES, strict=True):
        h, w = height // scale, width // scale
        intrinsic = torch.tensor([[2.26 * w, 0.0, w / 2], [0.0, 2.26 * w, h / 2], [0.0, 0.0, 1.0]])
        mats = torch.zeros(NUM_VIEWS, 2, 4, 4)
        mats[:, 0] = torch.stack(extrinsics)
        mats[:, 1] = torch.eye(4)
        mats[:, 1, :3, :3] = intrinsic
        proj_matrices[stage] = mats.unsqueeze(0)
        depth[stage] = 500.0 + 300.0 * torch.rand(1, h, w, generator=gen)
        mask[stage] = torch.ones(1, h, w)
    return {
        "imgs": torch.rand(1, NUM_VIEWS, 3, height, width, generator=gen),
        "proj_matrices": proj_matrices,
        "depth_values": (425.0 + 2.65 * torch.arange(192, dtype=torch.float32)).unsqueeze(0),
        "depth": depth,
        "mask": mask,
    }


def to_device(sample: dict, device: torch.device) -> dict:
    """Move every tensor of a (nested) sample dict to ``device``."""
    return {k: to_device(v, device) if isinstance(v, dict) else v.to(device) for k, v in sample.items()}


def supervised_step(
    model: CascadeMVSNet, optimizer: torch.optim.Optimizer, sample: dict, amp: torch.dtype | None = None
) -> None:
    """One supervised training step: forward (under autocast in ``amp`` when given, as trainer fit --amp runs
    it), loss, backward, optimizer step."""
    optimizer.zero_grad(set_to_none=True)
    with torch.autocast(sample["imgs"].device.type, dtype=amp, enabled=amp is not None):
        outputs = model(sample["imgs"], sample["proj_matrices"], sample["depth_values"])
    supervised_loss(outputs, sample["depth"], sample["mask"])[0].backward()
    optimizer.step()


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="160x128", help="WIDTHxHEIGHT, multiples of 32")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's)")
    parser.add_argument("--amp", choices=list(AMP_DTYPES), default="none", help="autocast dtype (trainer fit --amp)")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    width, height = parse_size(args.size)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    model = CascadeMVSNet().to(device).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, betas=(0.9, 0.999))
    sample = to_device(synthetic_batch(height, width, torch.Generator().manual_seed(args.seed)), device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    amp = amp_dtype(args.amp)
    timing = timed(lambda: supervised_step(model, optimizer, sample, amp), args.steps, device, args.warmup)
    report_steps("supervised step" + precision_label(args.amp), (width, height), device, timing, args.warmup)


if __name__ == "__main__":
    main()
