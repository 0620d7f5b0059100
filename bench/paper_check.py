"""`make paper-check`: a paper-sized synthetic dataset through the real `make all PROFILE=<profile>` chain
(pipeline.chain.ordinary) with step caps, measured stage by stage, and the cost extrapolated to the full
training set.

Data (generated once into ``--work``, :mod:`common.sources.synth`):

- ``dtu``: a training root in the ``dtu_train`` layout (the release's file names: ``Rectified/scanN_train/
  rect_{v:03d}_{l}_r5000.png``, ``Cameras/train``, ``Depths``, ``Depths_raw``): 49 views per scan at
  640x512, ``--lights`` lights (the release has 7), ``--scenes`` scans (train / val / test lists); and a test
  root (generic layout, ``--test-views`` views, one light) at the profile's predict size, 1152x864, with its
  GT cloud and observation mask, which `trainer evaluate` scores with the DTU protocol;
- ``blendedmvs``: one root in the BlendedMVS low-res layout at 768x576 (``--views`` views per scene, one
  light), whose validation list is predicted and evaluated, as the profile does.

The chain is `make all`'s (split 10%-V, fit-ae at the profile's levels, sparse, fit-spn, render of every
labeled sample, fit with all four terms, predict, fuse, evaluate), every command run under
:mod:`bench.stage_meter` (the chain's launcher), which records each stage's wall time, CPU time and peak
resident memory; each stage's output is in ``--work/<profile>/logs/``. The caps
(``--ae-steps``, ``--spn-steps``, ``--fit-steps``) replace the profile's step counts only; every size, level
and view count is the profile's. Outputs in ``--work/<profile>``: ``stages.jsonl`` (the meter's records),
``report.json`` and ``report.md`` (per stage: time, peak memory; shard bytes per sample; the extrapolation).
The run folder is started afresh on each call (a measurement is of one whole chain); the data are kept.

Extrapolation to the full training set (DTU: 79 scans x 49 views x 7 lights = 27,097 samples; BlendedMVS
low-res: 106 training scenes, 16,904 views): each stage's measured cost per unit of work (a decoder step, an
SPN step, a rendered sample, a training step, a predicted view, a triangulated scan) times the profile's
count of those units, on this CPU; fixed start-up costs are included in the per-unit figure, so small caps
overstate it, except for render, whose own loop time per view (its manifest's figure) is used: its
self-measurement and previews are a fixed cost. GPU figures come from `make gpu-check`'s JSON (``--gpu-check``) when it has run on a GPU, and
are reported as not measured otherwise.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import typer

from common.data.io import write_text_atomic
from common.errors import DataError, refuse_bad_input
from common.profiles import read_profile
from common.runtime.environment import prefer_huge_pages
from common.sources.synth.config import config_for
from common.sources.synth.generate import generate
from evidence.provenance import collect, commit_text
from pipeline.chain import Inputs, ordinary
from pipeline.ledger import Ledger, StepFailed


@dataclass(frozen=True)
class FullScale:
    """What the paper trains on, for the extrapolation: samples (views x lights) of the training set, scans
    whose images `stylegen sparse` triangulates, and test views predicted."""

    samples: int
    scans: int
    test_views: int
    note: str


FULL_SCALE = {
    "dtu": FullScale(27_097, 79, 22 * 49, "DTU training set: 79 scans x 49 views x 7 lights; test: 22 scans x 49"),
    "blendedmvs": FullScale(16_904, 106, 7 * 64, "BlendedMVS low-res: 106 training scenes; 7 validation scenes"),
}
LABELED_SHARE = 0.1  # the paper's 10% labels: only labeled samples are rendered into shards


def generate_data(profile: str, work: Path, scenes: int, views: int, lights: int, test_views: int) -> tuple[Path, Path]:
    """(training root, test root) for ``profile`` under ``work`` (module doc); generation is skipped when a
    root already records the same configuration."""
    if profile == "dtu":
        train = replace(config_for("dtu"), scenes=scenes, views=views, lights=lights, layout="dtu")
        width, height = read_profile("dtu")["predict"]["size"]
        test = replace(config_for("dtu"), scenes=3, views=test_views, lights=1, width=width, height=height)
        roots = (work / "dtu_train", work / "dtu_test")
        for root, config in zip(roots, (train, test), strict=True):
            generate(root, config, progress=True)
        return roots
    width, height = read_profile("blendedmvs")["fit"]["size"]
    config = replace(config_for("dtu"), scenes=scenes, views=views, lights=1, width=width, height=height)
    root = work / "blendedmvs_train"  # not work / profile: that is the run folder, started afresh
    generate(root, replace(config, layout="blendedmvs"), progress=True)
    return root, root


def run_chain(profile: str, train: Path, test: Path, out: Path, caps: dict[str, int]) -> float:
    """`make all`'s chain of ``profile`` on ``train`` / ``test`` into ``out`` with every stage metered; its seconds."""
    inputs = Inputs(
        train,
        out,
        profile=profile,
        mode="views",
        test_data=test,
        ae_args=("--steps-per-level", str(caps["ae"])),
        spn_args=("--steps", str(caps["spn"])),
        fit_args=("--max-steps", str(caps["fit"])),
        launcher=(sys.executable, "-m", "bench.stage_meter", str(out / "stages.jsonl"), sys.executable),
    )
    start = time.perf_counter()
    try:
        Ledger(out / "steps.json", str(out)).run_all(ordinary(inputs))
    except StepFailed as e:
        typer.echo(f"error: {e}\nthe finished stages are in {out / 'stages.jsonl'}", err=True)
        raise typer.Exit(1) from None
    return time.perf_counter() - start


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def stage_records(out: Path) -> dict[str, dict[str, float]]:
    """{subcommand: {"seconds", "cpu_seconds", "peak_rss_mb", "runs"}} summed (peak: max) over its runs."""
    stages: dict[str, dict[str, float]] = {}
    for record in read_jsonl(out / "stages.jsonl"):
        stage = stages.setdefault(
            record["command"], {"seconds": 0.0, "cpu_seconds": 0.0, "peak_rss_mb": 0.0, "runs": 0}
        )
        stage["seconds"] += record["seconds"]
        stage["cpu_seconds"] += record["cpu_seconds"]
        stage["peak_rss_mb"] = max(stage["peak_rss_mb"], record["peak_rss_mb"])
        stage["runs"] += 1
    return stages


def work_units(out: Path, caps: dict[str, int], levels: list[int]) -> dict[str, float]:
    """How much each metered stage did: decoder steps, SPN steps, rendered samples (and shard bytes),
    training steps (and the median step's seconds), predicted views, sparse scans."""
    manifest = json.loads((out / "shards" / "manifest.json").read_text())
    samples = sum(len(entry["samples"]) for entry in manifest["shards"])
    shard_bytes = sum((out / "shards" / entry["name"]).stat().st_size for entry in manifest["shards"])
    steps = read_jsonl(out / "run" / "log.jsonl")
    config = json.loads((out / "run" / "config.json").read_text())
    return {
        "fit-ae": caps["ae"] * len([k for k in levels if k > 1]) or 1,
        "fit-spn": caps["spn"],
        "render": samples,
        # render's own loop (manifest figure), without its self-measurement and previews (a fixed cost)
        "render_seconds_per_view": manifest["figures"]["render_seconds_per_view"],
        "fit": len(steps),
        "predict": len(list((out / "pred").glob("*/depth_est/*.pfm"))),
        "sparse": len(list((out / "sparse").glob("*.npz"))),  # one point file per triangulated scene
        "shard_bytes": shard_bytes,
        "shard_bytes_per_sample": shard_bytes / max(samples, 1),
        "fit_step_median_seconds": statistics.median(r["seconds"] for r in steps),
        "fit_global_batch": config.get("global_batch") or config["batch_size"] * config.get("accumulate", 1),
    }


def extrapolate(profile: str, stages: dict[str, dict[str, float]], units: dict[str, float]) -> dict[str, Any]:
    """Hours on this CPU per stage at the profile's full counts (module doc), and the shard size."""
    recipe = read_profile(profile)
    full = FULL_SCALE[profile]
    labeled = math.ceil(full.samples * LABELED_SHARE)
    steps_per_epoch = math.ceil(full.samples / units["fit_global_batch"])  # the larger stream, the unlabeled 90%
    counts = {
        "fit-ae": recipe["fit-ae"]["steps_per_level"] * len([k for k in recipe["fit-ae"]["levels"] if k > 1]),
        "fit-spn": recipe["fit-spn"]["steps"],
        "sparse": full.scans,
        "render": labeled,
        "fit": recipe["fit"]["epochs"] * math.ceil(0.9 * steps_per_epoch),
        "predict": full.test_views,
    }
    views = recipe["fit"]["num_views"]
    per_unit = {stage: stages[stage]["seconds"] / max(units[stage], 1) for stage in counts}
    per_unit["fit"] = units["fit_step_median_seconds"]
    per_unit["render"] = units["render_seconds_per_view"] * views  # a sample is its reference and sources
    hours = {stage: round(per_unit[stage] * count / 3600, 1) for stage, count in counts.items()}
    return {
        "full_scale": full.note,
        "labeled_samples": labeled,
        "counts": counts,
        "cpu_hours": hours,
        "shard_gb": round(units["shard_bytes_per_sample"] * labeled / 1e9, 2),
    }


def gpu_figures(path: Path | None, extrapolation: dict[str, Any], global_batch: int, views: int) -> dict[str, Any]:
    """One GPU's render and training hours at full scale from `make gpu-check`'s JSON (its batched
    semi-supervised 640x512 step times ``global_batch`` micro-batches per step, its render seconds per 640x512
    view times ``views`` per sample), or why there are none."""
    if path is None or not path.is_file():
        return {"measured": False, "why": f"no gpu-check result ({path}): run `make gpu-check` on a GPU"}
    result = json.loads(path.read_text())
    environment = result.get("environment", {})
    if environment.get("device") != "cuda" or environment.get("small"):
        return {"measured": False, "why": f"{path} was not measured on a GPU at full size"}
    figures = {name: part.get("figures", {}) for name, part in result["parts"].items()}
    semi = next(v for k, v in figures["timing semi"].items() if k.startswith("semi batched") and k.endswith(" s"))
    render = figures["timing render"]["stylegen render per view (its loop) s"]
    counts = extrapolation["counts"]
    return {
        "measured": True,
        "source": f"{path} ({environment.get('gpu')})",
        "train_hours": round(semi * global_batch * counts["fit"] / 3600, 1),
        "render_hours": round(render * views * counts["render"] / 3600, 1),
    }


def machine() -> dict[str, Any]:
    """Where the figures come from (evidence.provenance): the CPU model and count, torch's version, the commit."""
    record = collect("python -m bench.paper_check")
    return {"cpu": record["cpu"], "cores": record["cores"], "torch": record["torch"], "commit": commit_text(record)}


def report_markdown(profile: str, report: dict[str, Any]) -> str:
    """The report as Markdown: the stage table, the shards, the extrapolation."""
    lines = [
        f"# paper-check, profile {profile}",
        "",
        f"Generated by `make paper-check` (`python -m bench.paper_check --profile {profile}`) on "
        f"{report['machine']['cpu']} ({report['machine']['cores']} cores), torch {report['machine']['torch']}, "
        f"commit {report['machine']['commit']}; data: {report['data']}.",
        "",
        f"Chain wall time {report['wall_minutes']} min (data generated in {report['generate_minutes']} min, 0 when "
        f"it existed); caps {report['caps']}; peak memory of any stage "
        f"{report['peak_rss_gb']} GB.",
        "",
        "| stage | runs | seconds | CPU seconds | peak RSS (MB) | units measured | CPU hours, full scale |",
        "|---|---|---|---|---|---|---|",
    ]
    extrapolated = report["extrapolation"]
    for stage, figures in report["stages"].items():
        lines.append(
            f"| {stage} | {figures['runs']} | {figures['seconds']:.0f} | {figures['cpu_seconds']:.0f} | "
            f"{figures['peak_rss_mb']:.0f} | {report['units'].get(stage, '')} | "
            f"{extrapolated['cpu_hours'].get(stage, '')} |"
        )
    units = report["units"]
    lines += [
        "",
        f"Shards: {units['shard_bytes'] / 1e6:.1f} MB for {units['render']} samples, "
        f"{units['shard_bytes_per_sample'] / 1e6:.2f} MB per sample; {extrapolated['labeled_samples']} labeled "
        f"samples at full scale: {extrapolated['shard_gb']} GB.",
        f"Training: median step {units['fit_step_median_seconds']:.1f} s at global batch "
        f"{units['fit_global_batch']}; {extrapolated['counts']['fit']} steps at full scale.",
        f"Full scale: {extrapolated['full_scale']}.",
        "One GPU: "
        + (
            f"render {report['gpu']['render_hours']} h, training {report['gpu']['train_hours']} h "
            f"(from {report['gpu']['source']})"
            if report["gpu"]["measured"]
            else f"not measured ({report['gpu']['why']})"
        ),
        "",
    ]
    return "\n".join(lines)


def main(
    profile: str = typer.Option("dtu", help="dtu or blendedmvs."),
    work: Path = typer.Option(Path("work/paper-check"), help="Folder for the data and the runs."),
    scenes: int = typer.Option(3, min=3, help="Scenes generated (train, val and test lists need one each)."),
    views: int | None = typer.Option(None, min=5, max=49, help="Views per scene (default: dtu 49, blendedmvs 16)."),
    lights: int = typer.Option(3, min=1, max=7, help="dtu: lights per view (the release has 7; 3 keeps it short)."),
    test_views: int = typer.Option(6, min=5, max=49, help="dtu: views of the test root at 1152x864."),
    ae_steps: int = typer.Option(4, min=2, help="fit-ae steps per level (the profile's: 2000)."),
    spn_steps: int = typer.Option(4, min=1, help="fit-spn steps (the profile's: 4000)."),
    fit_steps: int = typer.Option(2, min=1, help="trainer fit steps (the profile's: 16 epochs)."),
    gpu_check: Path | None = typer.Option(Path("work/gpu-check.json"), help="`make gpu-check`'s JSON, if any."),
    report_only: bool = typer.Option(False, "--report-only", help="Report on the last run's folder again."),
    doc: Path | None = typer.Option(
        Path("docs/results/paper-check-{profile}.md"), help="A copy of the report ({profile}: the profile's name)."
    ),
) -> None:
    """Run the real chain of ``--profile`` on paper-sized synthetic data with step caps and report the cost."""
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    if profile not in FULL_SCALE:
        raise typer.BadParameter(f"must be one of {', '.join(FULL_SCALE)}", param_hint="--profile")
    with refuse_bad_input():  # bad data or a run folder that is not one: one line naming it, exit 1
        views = views or (49 if profile == "dtu" else 16)
        caps = {"ae": ae_steps, "spn": spn_steps, "fit": fit_steps}
        out = work / profile
        if report_only:
            if not (out / "chain.json").is_file():
                raise DataError(out / "chain.json", "missing: no finished paper-check run to report on")
            recorded = json.loads((out / "chain.json").read_text())
            train, test, wall = Path(recorded["train"]), Path(recorded["test"]), recorded["seconds"]
            generating = recorded["generate_seconds"]
        else:
            start = time.perf_counter()
            train, test = generate_data(profile, work, scenes, views, lights, test_views)
            generating = time.perf_counter() - start
            if out.exists():
                shutil.rmtree(out)
            wall = run_chain(profile, train, test, out, caps)
            record = {"train": str(train), "test": str(test), "seconds": wall, "generate_seconds": generating}
            write_text_atomic(out / "chain.json", json.dumps(record))
        stages = stage_records(out)
        units = work_units(out, caps, read_profile(profile)["fit-ae"]["levels"])
        extrapolation = extrapolate(profile, stages, units)
        num_views = read_profile(profile)["fit"]["num_views"]
        report = {
            "profile": profile,
            "caps": caps,
            "data": {
                "train": str(train),
                "test": str(test),
                "scenes": scenes,
                "views": views,
                "lights": lights if profile == "dtu" else 1,
            },
            "wall_minutes": round(wall / 60, 1),
            "generate_minutes": round(generating / 60, 1),
            "peak_rss_gb": round(max(s["peak_rss_mb"] for s in stages.values()) / 1024, 2),
            "stages": stages,
            "units": units,
            "extrapolation": extrapolation,
            "gpu": gpu_figures(gpu_check, extrapolation, units["fit_global_batch"], num_views),
            "machine": machine(),
        }
        write_text_atomic(out / "report.json", json.dumps(report, indent=1) + "\n")
        text = report_markdown(profile, report)
        write_text_atomic(out / "report.md", text)
        if doc is not None:
            write_text_atomic(Path(str(doc).format(profile=profile)), text)
        typer.echo(text)


if __name__ == "__main__":
    typer.run(main)
