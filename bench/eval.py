"""Speed of depth fusion (trainer.fusion) and point-cloud evaluation (trainer.metrics).

Run: ``.venv/bin/python -m bench.eval [--repeats 2] [--views 49] [--size 1152 864] [--points 2000000]
[--threads 1]``.

- fuse: a synthetic scene of ``--views`` cameras on a spherical cap (DTU-like: 650 mm from a ground plane
  carrying three spheres), exact depth maps at W x H (default 1152x864, the CasMVSNet DTU test size),
  confidence 1, pair.txt = the 10 cameras with the closest viewing direction; normal (CasMVSNet defaults)
  and dynamic fusion of the whole scene, files written to a temporary folder first (not timed).
- evaluate: a GT and a predicted cloud of ``--points`` points each (surface samples of the same scene, the
  prediction with 0.3 mm noise and 2% outliers), an observation mask of 2 mm voxels and a ground plane;
  the DTU protocol (0.2 mm thinning included) and the T&T protocol (tau = 1 mm).
Prints wall seconds per repeat (the median and the best). Goals: fusion under 30 s, DTU evaluation under 15 s.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy.ndimage
import torch

from bench.timing import timed
from common.data.io import Camera, PairEntry, write_cam, write_pfm
from common.runtime.environment import prefer_huge_pages
from trainer.fusion import PRESETS, fuse_scene, prediction_paths
from trainer.metrics import GroundTruth, ObservationMask, evaluate_dtu, evaluate_tnt

SPHERES = [((-60.0, -40.0, 60.0), 60.0), ((70.0, -20.0, 80.0), 80.0), ((0.0, 90.0, 45.0), 45.0)]  # centre, radius
CAP_RADIUS = 650.0  # mm from the scene centre
GROUND_HALF_SIZE = 200.0  # mm, the sampled part of the ground plane z = 0


def _timed(name: str, fn: Callable[[], object], repeats: int) -> object:
    """Run ``fn`` ``repeats`` times; print the median and best wall seconds and the median CPU seconds
    (process time: on a machine shared with other jobs, wall time also counts the waiting)."""
    timing = timed(fn, repeats)
    print(
        f"{name:<40s} wall median {timing.median:6.2f} s  best {timing.best:6.2f} s   "
        f"CPU median {timing.cpu_median:6.2f} s   ({repeats} runs)"
    )
    return timing.result


def _cap_cameras(count: int, width: int, height: int) -> list[Camera]:
    """Cameras on rows of a spherical cap (polar angles 15-45 degrees), looking at the origin, image-up +y."""
    rows = max(1, round(np.sqrt(count)))
    per_row = [count // rows + (r < count % rows) for r in range(rows)]
    focal = 2892.0 * width / 1600  # DTU's focal length at 1600 px, scaled
    k = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]])
    cams = []
    for r, n in enumerate(per_row):
        polar = np.radians(15 + 30 * r / max(1, rows - 1))
        for azimuth in np.radians(np.linspace(-60, 60, n)):
            centre = CAP_RADIUS * np.array(
                [np.sin(polar) * np.sin(azimuth), -np.sin(polar) * np.cos(azimuth), np.cos(polar)]
            )
            z = -centre / np.linalg.norm(centre)
            x = np.cross(z, [0.0, 1.0, 0.0])
            x /= np.linalg.norm(x)
            rot = np.stack((x, np.cross(z, x), z))
            ext = np.eye(4)
            ext[:3, :3], ext[:3, 3] = rot, -rot @ centre
            cams.append(Camera(ext, k, 425.0, 2.5))
    return cams


def _depth_map(cam: Camera, width: int, height: int) -> np.ndarray:
    """Exact camera-z depth of the ground plane z = 0 and the spheres (nearest hit), float32 (H, W)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = cam.extrinsic[:3, :3].T @ (np.linalg.inv(cam.intrinsic) @ np.stack((u.ravel(), v.ravel(), np.ones(u.size))))
    origin = cam.center
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(rays[2] < 0, -origin[2] / rays[2], np.inf)  # camera-z depth: rays have z_cam = 1
    for centre, radius in SPHERES:
        oc = origin - np.array(centre)
        a, b, c = (rays * rays).sum(0), 2 * (oc @ rays), oc @ oc - radius**2
        disc = b * b - 4 * a * c
        hit = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        depth = np.where((disc > 0) & (hit > 0), np.minimum(depth, hit), depth)
    return np.where(np.isfinite(depth), depth, 0).reshape(height, width).astype(np.float32)


def _pairs(cams: list[Camera], num_src: int = 10) -> list[PairEntry]:
    forward = np.stack([c.extrinsic[2, :3] for c in cams])
    entries = []
    for i in range(len(cams)):
        order = [j for j in np.argsort(-(forward @ forward[i])) if j != i][:num_src]
        entries.append(PairEntry(i, tuple(int(j) for j in order), tuple(1.0 for _ in order)))
    return entries


def _write_scene(root: Path, scene: str, views: int, width: int, height: int) -> list[PairEntry]:
    cams = _cap_cameras(views, width, height)
    for view, cam in enumerate(cams):
        paths = prediction_paths(root, scene, view)
        depth = _depth_map(cam, width, height)
        write_pfm(paths.depth, depth)
        write_pfm(paths.confidence, np.ones_like(depth))
        write_cam(paths.cam, cam)
    return _pairs(cams)


def _surface_samples(rng: np.random.Generator, count: int) -> np.ndarray:
    """Uniform samples of the ground square and the upper sphere halves (by area)."""
    areas = np.array([(2 * GROUND_HALF_SIZE) ** 2] + [2 * np.pi * r**2 for _, r in SPHERES])
    counts = rng.multinomial(count, areas / areas.sum())
    parts = [np.column_stack((rng.uniform(-GROUND_HALF_SIZE, GROUND_HALF_SIZE, (counts[0], 2)), np.zeros(counts[0])))]
    for (centre, radius), n in zip(SPHERES, counts[1:], strict=True):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d[:, 2] = np.abs(d[:, 2])
        parts.append(np.array(centre) + radius * d)
    return np.concatenate(parts)


def _clouds(count: int, seed: int = 0) -> tuple[np.ndarray, GroundTruth]:
    rng = np.random.default_rng(seed)
    gt = _surface_samples(rng, count)
    pred = _surface_samples(rng, count) + rng.normal(0, 0.3, (count, 3))
    outliers = rng.random(count) < 0.02
    pred[outliers] += rng.normal(0, 15, (int(outliers.sum()), 3))
    voxel = 2.0
    origin = gt.min(axis=0) - 10
    shape = np.ceil((gt.max(axis=0) + 10 - origin) / voxel).astype(int)
    mask = np.zeros(shape, dtype=bool)
    idx = np.floor((gt - origin) / voxel).astype(int)
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    mask = scipy.ndimage.binary_dilation(mask, iterations=2)
    return pred, GroundTruth(gt, ObservationMask(origin, voxel, mask, np.array([0.0, 0.0, 1.0, -1.0])))


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--views", type=int, default=49)
    parser.add_argument("--size", type=int, nargs=2, default=(1152, 864), metavar=("W", "H"))
    parser.add_argument("--points", type=int, default=2_000_000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="fusion's torch threads (0: torch's default)")
    parser.add_argument("--skip-fusion", action="store_true")
    parser.add_argument("--skip-eval", action="store_true")
    args = parser.parse_args()
    width, height = args.size
    threads = args.threads or None
    print(f"fusion torch threads: {threads or torch.get_num_threads()}")
    if not args.skip_fusion:
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            pair = _write_scene(Path(tmp), "scan1", args.views, width, height)
            print(f"scene of {args.views} views at {width}x{height} written in {time.perf_counter() - start:.1f} s")
            grey = np.full((height, width, 3), 0.5, dtype=np.float32)
            for preset in ("casmvsnet", "dynamic"):
                cloud = _timed(
                    f"fuse {args.views} views, {preset}",
                    lambda p=preset: fuse_scene(
                        tmp, "scan1", pair, lambda _: grey, PRESETS[p], device=args.device, threads=threads
                    ),
                    args.repeats,
                )
                print(f"    {len(cloud):,} points")
    if not args.skip_eval:
        pred, gt = _clouds(args.points)
        result = _timed(f"DTU evaluation, 2 x {args.points:,} points", lambda: evaluate_dtu(pred, gt), args.repeats)
        print(f"    acc {result['accuracy']:.4f} comp {result['completeness']:.4f} (thinned {result['n_thinned']:,})")
        result = _timed(
            f"T&T evaluation, 2 x {args.points:,} points", lambda: evaluate_tnt(pred, gt.points, 1.0), args.repeats
        )
        print(f"    P {result['precision']:.2f} R {result['recall']:.2f} F {result['fscore']:.2f}")


if __name__ == "__main__":
    main()
