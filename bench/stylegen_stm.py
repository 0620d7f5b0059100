"""Speed of the STM (stylegen.wct.stylize): seconds per view for multi-level WCT style transfer.

Run: ``.venv/bin/python -m bench.stylegen_stm [--size 512 640] [--views 3] [--repeats 3] [--ae AE.pt]``.
Prints, in seconds, the median and best wall time of the repeats (after one warm-up) and the median process
CPU time divided by the thread count (the figure to trust on a machine shared with other jobs: it tracks
the wall time of an unshared run):
- taps: the style's statistics at every level (one encoder pass + eigendecompositions), once per sample;
- view: ``stylize`` of one view with precomputed taps (the per-view figure; taps excluded);
- batch: all ``--views`` views of a sample in one ``stylize`` call, divided by the number of views;
- per level (one view): encode, transfer (WCT) and decode, to show where the time goes.
Weights do not change the timing: without ``--ae`` a random encoder and fresh decoders are used.
Level 0 (RGB WCT) can be timed with ``--levels 0``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch

from bench.timing import timed
from common.runtime.environment import prefer_huge_pages
from stylegen.autoencoder import load_autoencoder
from stylegen.decoder import Decoder, new_decoder
from stylegen.vgg import RGB_LEVEL, Encoder, random_encoder
from stylegen.wct import DEFAULT_CONTENT_REG, style_taps, stylize, transfer


def _timed(fn: Callable[[], object], repeats: int, device: torch.device) -> tuple[float, float, float]:
    """(median wall s, best wall s, median process CPU s / threads) of ``fn`` over ``repeats`` runs after one
    warm-up (:class:`bench.timing.Timing` on why CPU / threads)."""
    timing = timed(fn, repeats, device, warmup=1)
    return timing.median, timing.best, timing.cpu_median / torch.get_num_threads()


def _report(name: str, result: tuple[float, float, float], per: int = 1) -> None:
    wall, best, cpu = (r / per for r in result)
    line = f"{name:<40s} wall median {wall:7.3f} s  best {best:7.3f} s   cpu/threads {cpu:7.3f} s"
    print(line, flush=True)


def _networks(ae: str | None, levels: list[int], device: torch.device) -> tuple[Encoder, dict[int, Decoder]]:
    if ae is not None:
        loaded = load_autoencoder(ae, device)
        return loaded.encoder, loaded.decoders
    decoders = {k: new_decoder(k, 0).eval().requires_grad_(False).to(device) for k in levels if k != RGB_LEVEL}
    return random_encoder(0).to(device), decoders


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, nargs=2, default=(512, 640), metavar=("H", "W"))
    parser.add_argument("--views", type=int, default=3, help="views per sample (for the batched case)")
    parser.add_argument("--levels", type=int, nargs="+", default=[5, 4, 3, 2, 1])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--ae", default=None, help="an AE.pt to use instead of random networks")
    parser.add_argument("--skip-batch", action="store_true", help="leave out the batched-views case")
    args = parser.parse_args()
    device = torch.device(args.device)
    encoder, decoders = _networks(args.ae, args.levels, device)
    gen = torch.Generator().manual_seed(0)
    h, w = args.size
    views = torch.rand(args.views, 3, h, w, generator=gen).to(device)
    style = torch.rand(1, 3, h, w, generator=gen).to(device)
    print(f"STM levels {args.levels} at {w}x{h}, {args.views} views, {torch.get_num_threads()} threads, {device}")

    taps: dict = {}
    _report(
        "taps (once per sample)",
        _timed(lambda: taps.update(style_taps(encoder, style, args.levels)), args.repeats, device),
    )
    _report(
        "view (taps excluded)",
        _timed(lambda: stylize(encoder, decoders, views[:1], taps, args.levels), args.repeats, device),
    )
    if not args.skip_batch:
        batch = _timed(lambda: stylize(encoder, decoders, views, taps, args.levels), args.repeats, device)
        _report(f"batch of {args.views}, per view", batch, per=args.views)

    with torch.inference_mode():
        x = views[:1]
        for level in args.levels:
            reg = DEFAULT_CONTENT_REG[level]
            feats = encoder.encode(x, level)
            out = transfer(feats, taps[level], content_reg=reg)
            _report(
                f"  level {level} encode", _timed(lambda lv=level, im=x: encoder.encode(im, lv), args.repeats, device)
            )
            _report(f"  level {level} transfer", _timed(lambda f=feats, lv=level, r=reg: transfer(f, taps[lv], content_reg=r), args.repeats, device))  # fmt: skip
            if level != RGB_LEVEL:
                _report(f"  level {level} decode", _timed(lambda lv=level, f=out: decoders[lv](f, (h, w)), args.repeats, device))  # fmt: skip
                x = decoders[level](out, (h, w))
            else:
                x = out


if __name__ == "__main__":
    main()
