"""Speed of the synthetic dataset generator (common.sources.synth).

Run: ``.venv/bin/python -m bench.synth [--views 4] [--skip-demo]``.

- view: one 640x512 view of a ``dtu``-profile scene (49-view rig, 7 lights): the render (ray casting at
  2x2 samples per pixel, textures, shading, tone and noise of every light) plus the exact depth at pixel
  centres; the median over ``--views`` views. Goal: under 1 s on one core.
- extras per view, reported apart: the DTU layout's raw depth (1600x1200), the GT point thinning and the
  observation count, and writing the view's files (generic layout).
- scene: drawing one dtu-profile scene (geometry, style, three 1024x1024 textures).
- demo: ``generate`` of the whole ``demo`` profile (8 scenes x 16 views x 3 lights at 160x128) into a
  temporary folder. Goal: under a minute.
Everything runs on one thread (OpenCV's and BLAS's pools set to 1; numpy's elementwise work is serial).
Wall seconds are printed; the view is also timed in CPU seconds (process time), which other processes on a
shared machine disturb less.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from common.runtime.environment import prefer_huge_pages  # noqa: E402
from common.sources.synth.config import PROFILES  # noqa: E402
from common.sources.synth.generate import generate  # noqa: E402
from common.sources.synth.gt import ObservationCounter, VoxelThinner  # noqa: E402
from common.sources.synth.raycast import backproject_depth, raw_depth_map  # noqa: E402
from common.sources.synth.render import render_view  # noqa: E402
from common.sources.synth.rig import make_rig  # noqa: E402
from common.sources.synth.scene import make_scene  # noqa: E402
from common.sources.synth.writers import GenericWriter  # noqa: E402


def _seconds(fn: Callable[[], object]) -> tuple[float, object]:
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def _cpu_seconds(fn: Callable[[], object]) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--views", type=int, default=4, help="640x512 views to time (the median is reported)")
    parser.add_argument("--skip-demo", action="store_true", help="do not time the demo profile")
    args = parser.parse_args()
    cv2.setNumThreads(1)

    config = PROFILES["dtu"]
    rig = make_rig(config)
    t_scene, scene = _seconds(lambda: make_scene(config, 0))
    print(f"scene (geometry, style, 3 textures of {config.texture_size}^2): {t_scene:.2f} s")
    thinner = VoxelThinner(config.gt_spacing)
    observed = ObservationCounter(config.voxel_size)
    times: dict[str, list[float]] = {
        "view": [],
        "view (cpu)": [],
        "raw depth": [],
        "gt thinning": [],
        "obs count": [],
        "write": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        writer = GenericWriter(Path(tmp))
        for view in np.linspace(0, config.views - 1, args.views).round().astype(int):
            t, render = _seconds(lambda v=view: render_view(scene, rig, v, np.random.default_rng(v)))
            times["view"].append(t)
            times["view (cpu)"].append(
                _cpu_seconds(lambda v=view: render_view(scene, rig, v, np.random.default_rng(v)))
            )
            times["raw depth"].append(_seconds(lambda v=view, r=render: raw_depth_map(scene, rig, v, r.depth))[0])
            times["gt thinning"].append(_seconds(lambda r=render: thinner.add(r.samples, r.sample_colours))[0])
            times["obs count"].append(
                _seconds(lambda v=view, r=render: observed.add(backproject_depth(rig, v, r.depth)))[0]
            )
            times["write"].append(_seconds(lambda v=view, r=render: writer.write_view(0, v, r, None))[0])
    h, w = config.height, config.width
    print(f"per {w}x{h} view, {config.lights} lights, median of {args.views}:")
    for name, values in times.items():
        print(f"  {name:12s} {statistics.median(values):.3f} s  (min {min(values):.3f})")
    print(f"view (all lights + depth): {statistics.median(times['view']):.3f} s  [goal < 1 s on one core]")

    if not args.skip_demo:
        with tempfile.TemporaryDirectory() as tmp:
            t_demo, _ = _seconds(lambda: generate(Path(tmp) / "demo", PROFILES["demo"], progress=False))
        print(f"demo profile total: {t_demo:.1f} s  [goal < 60 s]")


if __name__ == "__main__":
    main()
