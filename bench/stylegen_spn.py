"""Speed of the GPM (stylegen.spn): inference per view, a training step, and the bare propagation.

Run: ``.venv/bin/python -m bench.stylegen_spn [--repeats 5] [--device cpu]``. Prints, per case, the median
and the best of the repeats in seconds (after one warm-up run). Cases:
- infer: SPN (guidance net + 4-direction propagation of 3 channels) on one H x W view (default 640x512),
  torch.inference_mode; also its two parts separately.
- train: forward + backward of spn_loss on N views of a crop (default 3 views of 128x128, C = 3).
- scan: forward + backward of the propagation alone for C = 32 at 256x256 (the figure in docs/method.md#scan-speed).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch

from bench.timing import timed
from common.runtime.environment import prefer_huge_pages
from stylegen.spn import SPN, SparseCorrespondences, propagate, spn_loss


def _timed(fn: Callable[[], object], repeats: int, device: torch.device) -> tuple[float, float]:
    """(median, best) wall seconds of ``fn`` over ``repeats`` runs after two warm-up runs."""
    timing = timed(fn, repeats, device, warmup=2)
    return timing.median, timing.best


def _report(name: str, result: tuple[float, float]) -> None:
    print(f"{name:<48s} median {result[0]:7.3f} s   best {result[1]:7.3f} s")


def _trained_like(spn: SPN, gen: torch.Generator) -> SPN:
    """Give the zero-initialised gate head random weights, so gates are non-zero as after training."""
    with torch.no_grad():
        head = spn.guidance.head.weight
        head.copy_(torch.randn(head.shape, generator=gen) * 0.05)
    return spn


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--size", type=int, nargs=2, default=(512, 640), metavar=("H", "W"))
    parser.add_argument("--crop", type=int, default=128)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--width", type=int, default=16, help="guidance network base width")
    parser.add_argument("--skip-scan", action="store_true", help="leave out the C=32 256x256 propagation case")
    args = parser.parse_args()
    device = torch.device(args.device)
    gen = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, device {device}, threads {torch.get_num_threads()}, repeats {args.repeats}")

    spn = _trained_like(SPN(channels=3, width=args.width), gen).to(device).eval()
    h, w = args.size
    x, guide = (torch.rand(1, 3, h, w, generator=gen).to(device) for _ in range(2))
    with torch.inference_mode():
        gates = spn.guidance(guide)
        _report(f"infer {w}x{h}: guidance net", _timed(lambda: spn.guidance(guide), args.repeats, device))
        _report(f"infer {w}x{h}: propagation", _timed(lambda: propagate(x, gates), args.repeats, device))
        _report(f"infer {w}x{h}: SPN per view (both)", _timed(lambda: spn(x, guide), args.repeats, device))

    spn.train()
    n, s = args.views, args.crop
    images, distorted = (torch.rand(n, 3, s, s, generator=gen).to(device) for _ in range(2))
    points = [torch.rand(200, 2, generator=gen) * (s - 1) for _ in range(2 * (n - 1))]
    matches = SparseCorrespondences(tuple(points[: n - 1]), tuple(points[n - 1 :])).to(device)

    def train_step() -> None:
        spn.zero_grad(set_to_none=True)
        spn_loss(spn, distorted, images, matches)[0].backward()

    _report(f"train {n} views x {s}x{s}: forward+backward", _timed(train_step, args.repeats, device))

    if not args.skip_scan:
        sig = torch.rand(1, 32, 256, 256, generator=gen).to(device).requires_grad_(True)
        raw = (torch.rand(1, 384, 256, 256, generator=gen) * 2 - 1).to(device).requires_grad_(True)

        def scan_step() -> None:
            propagate(sig, raw).sum().backward()

        _report("scan C=32 256x256: forward+backward", _timed(scan_step, args.repeats, device))


if __name__ == "__main__":
    main()
