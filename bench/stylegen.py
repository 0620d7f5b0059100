"""Speed of `stylegen render`: seconds per view for the STM, the GPM and the whole render (the 3 s goal).

Run: ``.venv/bin/python -m bench.stylegen [--size 640x512] [--views 3] [--repeats 3] [--level-sets "3,2,1;rgb"]``.
Networks of the right shapes with arbitrary weights (timing does not depend on training): a random encoder of
``--family`` (default vgg16, the shape of the VGG16-HED that ``make weights`` provides), fresh decoders for levels 1-5, an SPN whose gate head has small random weights (non-zero gates, as trained).

Cases, each the median and best wall time over ``--repeats`` runs after a warm-up, and the median process CPU
time / threads (the figure to trust while other jobs share the machine; from :mod:`bench.stylegen_stm`):
- taps: the style's statistics at every level, once per (sample, variant), reported apart;
- STM per view: ``stylize`` of the ``--views`` views of a sample in one batch (taps excluded), divided by V;
  also per level set of ``--level-sets`` (";"-separated, e.g. "3,2,1;rgb") to show what fits the goal;
- GPM per view: SPN inference (guidance network + 4-direction propagation) on the V views, divided by V;
- render per view: ``stylegen render`` (dataset reading, taps, STM, GPM, uint8, HDF5 shard writing; no
  self-measurement) on a small synthetic dataset resized to ``--size``: the render's own figure (wall seconds
  of its rendering loop / views), and the whole call with its set-up (loading and checking the inputs);
- the arithmetic: GFLOP per view of the STM and the GPM (torch's FlopCounterMode) and the rate they ran at,
  which bounds what any schedule of the same network can reach on this CPU.
This supersedes nothing: ``bench.stylegen_stm`` (per-level breakdown) and ``bench.stylegen_spn`` (SPN training
and the bare scan) stay the detailed views of the two modules.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.stylegen_stm import _report, _timed
from common.data.datasets import MVSDataset
from common.data.splits import make_split, write_split
from common.options import parse_size
from common.runtime.environment import prefer_huge_pages
from common.sources.synth.config import config_for
from common.sources.synth.generate import generate
from stylegen.autoencoder import save_autoencoder
from stylegen.decoder import new_decoder
from stylegen.options import parse_levels
from stylegen.render import RenderInputs, RenderOptions
from stylegen.render_run import run_render
from stylegen.spn import SPN, save_spn
from stylegen.vgg import FAMILY_BLOCK_CONVS, VGG_LEVELS, EncoderInfo, Family, random_encoder
from stylegen.wct import style_taps, stylize


def _networks(folder: Path, device: torch.device, family: Family) -> tuple[RenderInputs, torch.nn.Module, dict, SPN]:
    """AE.pt (random ``family`` encoder seed 0, fresh decoders 1-5) and SPN.pt (gate head ~ N(0, 0.05)) in ``folder``."""
    encoder = random_encoder(0, family)
    info = EncoderInfo.of(encoder, "random", None, 0)
    decoders = {k: new_decoder(k, 0, family).eval().requires_grad_(False) for k in VGG_LEVELS}
    ae_id = save_autoencoder(folder / "AE.pt", info, decoders, {"bench": True}, {})
    spn = SPN()
    with torch.no_grad():
        spn.guidance.head.weight.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(0))
    save_spn(folder / "SPN.pt", spn, ae_id, {"bench": True}, {})
    inputs = RenderInputs(folder / "data", folder / "split.json", folder / "AE.pt", folder / "SPN.pt")
    decoders = {k: d.to(device) for k, d in decoders.items()}
    return inputs, encoder.to(device), decoders, spn.eval().to(device)


def _dataset(inputs: RenderInputs, views: int) -> None:
    """A small synthetic dataset (3 scenes of ``views + 1`` views, one light, at the demo size: the render
    resizes) and a 50% views split of its train list."""
    generate(inputs.data, config_for("demo", scenes=3, views=views + 1, lights=1), progress=False)
    dataset = MVSDataset(inputs.data, load_depth=False)
    write_split(inputs.split, make_split(dataset.units(), dataset.fingerprint(), 0.5, "views", 0))


def _gflop(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x512", help="WxH")
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--levels", default="5,4,3,2,1", help="the STM levels of the main cases")
    parser.add_argument("--level-sets", default="", help='extra STM level sets, e.g. "4,3,2,1;3,2,1;2,1;1;rgb"')
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--render-variants", type=int, default=1, help="variants in the end-to-end render")
    parser.add_argument("--skip-render", action="store_true", help="leave out the end-to-end render")
    parser.add_argument("--family", default="vgg16", choices=sorted(FAMILY_BLOCK_CONVS), help="encoder shape")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    (w, h), v, levels = parse_size(args.size), args.views, parse_levels(args.levels)
    print(f"stylegen render at {w}x{h}, {v} views per sample, levels {list(levels)}, {args.family}, {device}, "
          f"{torch.get_num_threads()} threads, {args.repeats} repeats")  # fmt: skip

    with tempfile.TemporaryDirectory(prefix="bench-stylegen-") as tmp:
        inputs, encoder, decoders, spn = _networks(Path(tmp), device, args.family)
        gen = torch.Generator().manual_seed(0)
        content, style = (
            torch.rand(v, 3, h, w, generator=gen).to(device),
            torch.rand(1, 3, h, w, generator=gen).to(device),
        )
        taps: dict = {}
        _report("taps (once per sample)", _timed(lambda: taps.update(style_taps(encoder, style, levels)), args.repeats, device))  # fmt: skip
        stm = stylize(encoder, decoders, content, taps, levels)
        stm_time = _timed(lambda: stylize(encoder, decoders, content, taps, levels), args.repeats, device)
        _report(f"STM per view, levels {args.levels} (taps excluded)", stm_time, per=v)
        with torch.inference_mode():
            gpm_time = _timed(lambda: spn(stm, content), args.repeats, device)
            _report("GPM per view (SPN inference)", gpm_time, per=v)
            stm_gflop = _gflop(lambda: stylize(encoder, decoders, content[:1], taps, levels))
            gpm_gflop = _gflop(lambda: spn(stm[:1], content[:1]))
        for name, gflop, timing in (("STM", stm_gflop, stm_time), ("GPM", gpm_gflop, gpm_time)):
            cpu = timing[2] / v
            print(f"  {name}: {gflop:7.1f} GFLOP per view; at the cpu/threads time {gflop / cpu:6.1f} GFLOP/s")
        print("  (GPM: the guidance network's convolutions; the propagation scan is memory-bound and not counted)")
        for text in filter(None, (s.strip() for s in args.level_sets.split(";"))):
            lv = parse_levels(text)
            subset = style_taps(encoder, style, lv)
            timing = _timed(lambda lv=lv, t=subset: stylize(encoder, decoders, content, t, lv), args.repeats, device)
            gflop = _gflop(lambda lv=lv, t=subset: stylize(encoder, decoders, content[:1], t, lv))
            _report(f"STM per view, levels {text} ({gflop:.0f} GFLOP)", timing, per=v)

        if args.skip_render:
            return
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _dataset(inputs, v)
        print(f"(dataset generated in {time.perf_counter() - start:.1f} s)")
        options = RenderOptions(levels=levels, size=(w, h), views=v, variants=args.render_variants, device=args.device)
        loop, whole, cpus = [], [], []
        for repeat in range(args.repeats):
            start, cpu = time.perf_counter(), time.process_time()
            result = run_render(inputs, options, Path(tmp) / f"shards-{repeat}", measure=False, progress=False,
                                echo=lambda _: None)  # fmt: skip
            views = result.rendered * v
            loop.append(result.figures["render_seconds_per_view"])
            whole.append((time.perf_counter() - start) / views)
            cpus.append((time.process_time() - cpu) / torch.get_num_threads() / views)
        print(f"render per view, {views} views (goal < 3 s): its rendering loop wall median {statistics.median(loop):.3f} s"
              f" best {min(loop):.3f} s; the whole call with set-up wall median {statistics.median(whole):.3f} s, "
              f"cpu/threads {statistics.median(cpus):.3f} s")  # fmt: skip


if __name__ == "__main__":
    main()
