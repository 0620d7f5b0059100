"""Zero labels on real photos (`make zero-label-check`): the Middlebury Motorcycle pair (scikit-image's, GT depth
from its disparity), zero-label SDA-MVS (`make all LABELED=synthetic`: L_sup on a synthetic source, L_photo +
L_consis + L_style on the photos) against photometric self-supervision alone on the photos (`trainer fit
--labels none --terms photo`), the same size and number of steps, over seeds. Each run skips what is complete,
so an interrupted check resumes. Writes OUT/results.json and the page (default docs/results/zero-label.md):
per seed and mean +- std, and per seed which row is better.

    python -m bench.zero_label --out work/zero-label --seeds 0,1,2 --doc docs/results/zero-label.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from common.data.io import write_text_atomic
from evidence.provenance import collect, provenance_lines
from evidence.tables import markdown_table

SIZE = "160x96"
STEPS = 100
# The zero-label chain's knobs, small enough for a 2-core machine: a 5-scene synthetic source, 40 SPN steps,
# 100 training steps with the lr halved from step 72 (the synthetic source's epoch is 60 samples).
CHAIN = {
    "SYNTH_ARGS": "--profile demo --scenes 5 --views 10 --lights 2",
    "SPN_ARGS": "--crop 96 --steps 40",
    "FIT_ARGS": f"--epochs 2 --max-steps {STEPS} --warmup-steps 10 --milestones 1.2 --checkpoint-every 50 --threads 2",
    "FUSE_ARGS": "--min-views 1",
    "EVAL_ARGS": "--tau 50",
}
# Photometric only on the same 2 samples (an epoch is 2 steps): 100 steps, lr halved from step 72.
PHOTO_FIT = ["--labels", "none", "--terms", "photo", "--epochs", "50", "--max-steps", str(STEPS),
             "--warmup-steps", "10", "--milestones", "36", "--checkpoint-every", "50", "--threads", "2"]  # fmt: skip
ROWS = {"zero_label": "zero-label SDA-MVS (`make all LABELED=synthetic`)", "photo0": "photometric only"}
METRICS = {"mae": "MAE (mm)", "within_0.8": "<= 0.8 int. %", "fscore": "F-score % (tau 50 mm)"}


def photos(out: Path) -> Path:
    """The Middlebury pair as a two-view scene at :data:`SIZE` (made once)."""
    root = out / "photos" / "mc"
    if not (root / "motorcycle" / "pair.txt").is_file():
        run([sys.executable, "-m", "common.sources.middlebury", "--out", str(root), "--size", SIZE])
    return root


def run(argv: list[str], log: Path | None = None) -> None:
    """Run ``argv``; its output to ``log`` (appended) or ours; CalledProcessError on failure."""
    if log is None:
        subprocess.run(argv, check=True)
        return
    with log.open("a") as stream:
        subprocess.run(argv, check=True, stdout=stream, stderr=subprocess.STDOUT)


def zero_label_run(data: Path, work: Path, seed: int) -> Path:
    """`make all DATA=data LABELED=synthetic WORK=work SEED=seed` with :data:`CHAIN`; its metrics.json."""
    make = ["make", "all", f"DATA={data}", "LABELED=synthetic", f"WORK={work}", f"SEED={seed}"]
    run(make + [f"{key}={value}" for key, value in CHAIN.items()], work.with_suffix(".log"))
    return work / "metrics.json"


def photometric_run(data: Path, work: Path, seed: int) -> Path:
    """fit (photometric only), predict, fuse and evaluate on the photos, as the chain does; its metrics.json."""
    metrics, log = work / "metrics.json", work.with_suffix(".log")
    if metrics.is_file():
        return metrics
    trainer = [sys.executable, "-m", "trainer.cli"]
    fit = ["fit", "--data", str(data), "--out", str(work / "run"), "--profile", "demo", "--seed", str(seed)]
    run(trainer + fit + ["--size", SIZE, *PHOTO_FIT, "--resume", "--no-tensorboard"], log)
    pred = str(work / "pred")
    predict = ["predict", "--data", str(data), "--checkpoint", str(work / "run"), "--out", pred, "--profile", "demo"]
    run(trainer + predict + ["--size", SIZE], log)
    run(
        trainer
        + ["fuse", "--data", str(data), "--depths", pred, "--out", pred, "--profile", "demo", "--min-views", "1"],
        log,
    )
    run(trainer + ["evaluate", "--pred", pred, "--data", str(data), "--out", str(metrics), "--tau", "50"], log)
    return metrics


def figures(metrics: Path) -> dict[str, float]:
    """MAE, share within 0.8 intervals (%) and the T&T F-score (%) of one evaluation report."""
    report = json.loads(metrics.read_text())
    depth = report["depth"]["overall"]
    return {"mae": depth["mae"], "within_0.8": 100 * depth["within"][0],
            "fscore": report["clouds"]["mean"]["tnt"]["fscore"]}  # fmt: skip


def page(results: dict[str, dict[int, dict[str, float]]], provenance: dict) -> str:
    """The results page: per seed and mean +- std per row, and the per-seed winner (lower MAE, higher F)."""
    seeds = sorted(set(results["zero_label"]) & set(results["photo0"]))
    body = []
    for row, label in ROWS.items():
        body += [[label, str(seed), *(f"{results[row][seed][m]:.2f}" for m in METRICS)] for seed in seeds]
        means = [[results[row][s][m] for s in seeds] for m in METRICS]
        body.append([label, "mean", *(f"{statistics.mean(v):.2f} +- {statistics.stdev(v) if len(v) > 1 else 0:.2f}"
                                      for v in means)])  # fmt: skip
    wins_mae = sum(results["zero_label"][s]["mae"] < results["photo0"][s]["mae"] for s in seeds)
    wins_f = sum(results["zero_label"][s]["fscore"] > results["photo0"][s]["fscore"] for s in seeds)
    lines = [
        "# Results: zero labels on real photos (the Middlebury Motorcycle pair)",
        "",
        "Generated by `make zero-label-check` (bench/zero_label.py); do not edit by hand.",
        "",
        *provenance_lines(provenance),
        "",
        f"The pair at {SIZE} (two views, GT depth in mm from the disparity). Zero-label SDA-MVS: L_sup on a "
        "synthetic source (5 scenes x 10 views x 2 lights), L_photo + L_consis + L_style on the photos; "
        f"photometric only: L_photo on the photos. {STEPS} steps each, the same seeds.",
        "",
        *markdown_table(["row", "seed", *METRICS.values()], body),
        "",
        f"Zero-label SDA-MVS is better in MAE in {wins_mae} of {len(seeds)} seeds and in F-score in {wins_f} of "
        f"{len(seeds)}.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("work/zero-label"))
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--doc", type=Path, default=Path("docs/results/zero-label.md"))
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    provenance = collect(f"python -m bench.zero_label --out {args.out} --seeds {args.seeds}")
    data = photos(args.out)
    results: dict[str, dict[int, dict[str, float]]] = {row: {} for row in ROWS}
    for seed in seeds:
        results["zero_label"][seed] = figures(zero_label_run(data, args.out / f"zl-seed{seed}", seed))
        results["photo0"][seed] = figures(photometric_run(data, args.out / f"photo0-seed{seed}", seed))
        print(f"seed {seed}: {results['zero_label'][seed]} against {results['photo0'][seed]}", flush=True)
    write_text_atomic(args.out / "results.json", json.dumps(results, indent=1) + "\n")
    write_text_atomic(args.doc, page(results, provenance))
    print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
