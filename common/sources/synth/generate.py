"""Generating a whole dataset: every scene's views and GT, then the rig's cams, pairs, lists and synth.json.

``synth.json`` is written last and records the generator, VERSION, the config and a named domain's
parameters: the same config again is a no-op, another config (another domain included) is refused
(:class:`DataError`), a folder without it is written over. Split lists come from ``default_rng([seed, 0,
0])``, view noise from ``[seed, 3, scene, view]`` (in every domain).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.data.io import write_ply, write_text_atomic
from common.errors import DataError
from common.sources.synth.config import CAP_RADIUS, LOOK_AT, SynthConfig
from common.sources.synth.domains import DOMAINS
from common.sources.synth.gt import GROUND_MARGIN, ObservationCounter, VoxelThinner
from common.sources.synth.pairs import select_pairs, visible_fractions
from common.sources.synth.raycast import backproject_depth, raw_depth_map
from common.sources.synth.render import render_view
from common.sources.synth.rig import DepthRange, Rig, make_rig
from common.sources.synth.scene import make_scene
from common.sources.synth.writers import LayoutWriter, write_npz, writer_for

VERSION = 1


def split_scenes(config: SynthConfig) -> dict[str, list[int]]:
    """Scene indices per list: about 12.5% val and 12.5% test (>= 1 each), the rest train; seeded."""
    order = np.random.default_rng([config.seed, 0, 0]).permutation(config.scenes)
    held = max(1, round(0.125 * config.scenes))
    return {
        "test": sorted(int(i) for i in order[:held]),
        "val": sorted(int(i) for i in order[held : 2 * held]),
        "train": sorted(int(i) for i in order[2 * held :]),
    }


def _stamp(config: SynthConfig) -> dict:
    """What synth.json records of the generator and config. The default domain ``mixed`` is recorded by its
    absence (so the files of datasets made before domains existed still match); a named domain adds its
    parameters under ``domain``. The generator is named ``common.synth``, its module path before common/ had
    sub-packages: a record value, kept so that datasets made before still match."""
    stamp = {"generator": "common.synth", "version": VERSION, "config": dataclasses.asdict(config)}
    if config.domain == "mixed":
        del stamp["config"]["domain"]
    else:
        stamp["domain"] = DOMAINS[config.domain].describe()
    return stamp


def _up_to_date(stamp_path: Path, config: SynthConfig) -> bool:
    """True if ``stamp_path`` records ``config``; False if it does not exist; DataError if it records another."""
    if not stamp_path.exists():
        return False
    try:
        record = json.loads(stamp_path.read_text())
        found = {key: record[key] for key in ("generator", "version", "config")}
        found |= {"domain": record["domain"]} if "domain" in record else {}
        found_config = {"domain": "mixed", **found["config"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DataError(stamp_path, f"unreadable synth.json ({e}); delete the folder to regenerate") from None
    wanted = json.loads(json.dumps(_stamp(config)))  # as read back (tuples become lists)
    if found == wanted:
        return True
    diff = [
        f"{key}: {found_config.get(key)!r} there, {value!r} requested"
        for key, value in dataclasses.asdict(config).items()
        if found_config.get(key) != value
    ]
    if found["version"] != VERSION or found["generator"] != wanted["generator"]:
        diff.insert(0, f"generator {found['generator']} version {found['version']} there, version {VERSION} here")
    elif not diff:
        diff.append(f"domain {config.domain!r} made with other parameters than this generator's")
    raise DataError(
        stamp_path,
        f"holds a different synthetic dataset ({', '.join(diff)}); choose another output folder or delete this one",
    )


@dataclass(frozen=True)
class _SceneSummary:
    """What the dataset-level outputs need from one generated scene."""

    d_min: float
    d_max: float
    fractions: np.ndarray  # (V, V), see visible_fractions
    record: dict  # name, style, objects for synth.json


def _generate_scene(config: SynthConfig, rig: Rig, writer: LayoutWriter, index: int, bar: tqdm) -> _SceneSummary:
    """Render and write every view of scene ``index``, then its GT cloud and observation mask."""
    scene = make_scene(config, index)
    bar.set_postfix_str(f"{writer.scene_name(index)} ({scene.style.family})")
    thinner = VoxelThinner(config.gt_spacing)
    observed = ObservationCounter(config.voxel_size)
    depths = []
    for view in range(config.views):
        render = render_view(scene, rig, view, np.random.default_rng([config.seed, 3, index, view]))
        raw = raw_depth_map(scene, rig, view, render.depth) if writer.needs_raw else None
        writer.write_view(index, view, render, raw)
        thinner.add(render.samples, render.sample_colours)
        observed.add(backproject_depth(rig, view, render.depth))
        depths.append(render.depth)
        bar.update()
    valid = np.concatenate([d[d > 0] for d in depths])
    if len(valid) == 0:
        raise RuntimeError(f"scene {index} is empty in every view (a bug in the rig or the scene)")
    gt = writer.gt_dir(index)
    write_ply(gt / "points.ply", *thinner.result())
    plane = np.array([0.0, 0.0, 1.0, -GROUND_MARGIN])
    write_npz(gt / "obs_mask.npz", origin=observed.origin, voxel_size=np.float64(observed.voxel_size),
              mask=observed.mask(), plane=plane)  # fmt: skip
    record = {"name": writer.scene_name(index), **scene.describe()}
    return _SceneSummary(float(valid.min()), float(valid.max()), visible_fractions(rig, depths), record)


def generate(out: Path, config: SynthConfig, progress: bool = True) -> None:
    """Write the synthetic dataset ``config`` describes into ``out`` (see the module docstring).

    ``out/synth.json`` is written last: if it exists and records the same config this is a no-op; if it
    records another config a :class:`DataError` says so and nothing is touched. A folder without it (an
    interrupted run) is written over. ``progress``: a tqdm bar over the views (stderr).
    """
    out = Path(out)
    stamp_path = out / "synth.json"
    if _up_to_date(stamp_path, config):
        return
    rig = make_rig(config)
    writer = writer_for(out, config.layout)
    with tqdm(total=config.scenes * config.views, unit="view", disable=not progress, desc="synth") as bar:
        summaries = [_generate_scene(config, rig, writer, index, bar) for index in range(config.scenes)]
    d_min, d_max = min(s.d_min for s in summaries), max(s.d_max for s in summaries)
    depth_range = DepthRange.covering(d_min, d_max)
    writer.write_rig(rig, depth_range, select_pairs(rig, np.mean([s.fractions for s in summaries], axis=0)),
                     config.scenes)  # fmt: skip
    splits = split_scenes(config)
    writer.write_lists(splits)
    split_of = {i: name for name, indices in splits.items() for i in indices}
    record = {
        **_stamp(config),
        "rig": {
            "cap_radius_mm": CAP_RADIUS,
            "look_at_mm": list(LOOK_AT),
            "depth_min": depth_range.minimum,
            "depth_interval": depth_range.interval,
            "depth_max": depth_range.maximum,
            "visible_depth_mm": [d_min, d_max],
            "texel_mm": config.texel_mm,
            "gt_spacing_mm": config.gt_spacing,
            "voxel_size_mm": config.voxel_size,
        },
        "scenes": [{**s.record, "split": split_of[i]} for i, s in enumerate(summaries)],
    }
    write_text_atomic(stamp_path, json.dumps(record, indent=1, sort_keys=True) + "\n")
