"""`python -m pipeline TARGET`: one of the chains of :mod:`pipeline.chain`, each step skipped when complete (its
product exists and the ledger WORK/steps.json records it with the same command line), a progress line per
step, each step's output in WORK/logs/NAME.log. The Makefile's targets call it:

    python -m pipeline all --data work/demo-data --work work/demo                # make all
    python -m pipeline all --data ROOT --work W --labeled synthetic              # make all DATA=ROOT LABELED=synthetic
    python -m pipeline ablation --data work/demo-data --work work/demo           # make ablation
    python -m pipeline alpha-sweep --data work/demo-data --work work/demo        # make alpha-sweep (its renders)
    python -m pipeline gpm-forms --data work/demo-data --work work/demo          # make gpm-forms (its renders)
    python -m pipeline level-sets --data ROOT --work W --ae-args "--levels 4,3,2,1"   # make level-sets
    python -m pipeline stm-shapes --data work/demo-data --work work/demo --kinds "upsample wavelet"  # make stm-shapes

A step recorded with other options is refused (naming the ledger): use the same options, or another --work.
A failing step stops the chain with its exit status and its log's last lines; bad input is refused up front.
Exit status 1 for either.
"""

from __future__ import annotations

import re
import shlex
from enum import StrEnum
from pathlib import Path
from typing import Any

import typer

from common.errors import refuse_bad_input
from common.profiles import profile_names
from pipeline.chain import (
    ABLATION_ROWS,
    DECODER_KINDS,
    Inputs,
    ablation,
    alpha_sweep,
    gpm_forms,
    level_sets,
    ordinary,
    photo_size,
    stm_shapes,
    zero_label,
)
from pipeline.ledger import Ledger, StepFailed


class Target(StrEnum):
    all = "all"
    ablation = "ablation"
    alpha_sweep = "alpha-sweep"
    gpm_forms = "gpm-forms"
    level_sets = "level-sets"
    stm_shapes = "stm-shapes"


class SplitMode(StrEnum):
    scenes = "scenes"
    views = "views"


class Labeled(StrEnum):
    synthetic = "synthetic"


def _args(command: str, example: str) -> Any:
    """An option of words appended to ``command``'s command line."""
    return typer.Option(
        "", help=f"Options appended to {command}, one string split as a shell would (e.g. '{example}')."
    )


def words(text: str, option: str, allowed: tuple[str, ...] | None = None) -> list[str]:
    """``text`` split at commas and spaces; with ``allowed``, each must be one of them (BadParameter else)."""
    values = [v for v in re.split(r"[,\s]+", text) if v]
    wrong = [v for v in values if allowed is not None and v not in allowed]
    if not values or wrong:
        expected = f"some of {', '.join(allowed)}" if allowed else "one or more values"
        raise typer.BadParameter(f"expected {expected}, got {text!r}", param_hint=option)
    return values


app = typer.Typer(add_completion=False)


@app.command()
def main(
    target: Target = typer.Argument(
        ...,
        help="all: the whole chain; ablation: all, then the ablation rows; "
        "alpha-sweep: the chain's style artefacts, then a render per --alphas; gpm-forms: then fit-spn and render "
        "per GPM form and --spn-seeds; level-sets: then fit-spn and render per --level-sets; stm-shapes: fit-ae per "
        "--kinds, then fit-spn and render per STM shape and --spn-seeds.",
    ),
    data: Path = typer.Option(..., exists=True, file_okay=False, help="Dataset root (your photos with --labeled)."),
    work: Path = typer.Option(..., help="Output folder of every stage (the ledger steps.json, logs/)."),
    profile: str = typer.Option("demo", help=f"Settings of every stage: {', '.join(profile_names())}."),
    test_data: Path | None = typer.Option(
        None,
        exists=True,
        file_okay=False,
        help="Test set of predict, fuse, evaluate (default --data; not with --labeled).",
    ),
    ratio: float = typer.Option(0.1, help="trainer split: share of labeled samples."),
    mode: SplitMode = typer.Option(SplitMode.scenes, help="trainer split: scenes (10%-S) or views (10%-V)."),
    seed: int = typer.Option(0, min=0, help="Seed of every seeded stage (split, fit-ae, fit-spn, render, fit, synth)."),
    variants: int = typer.Option(1, min=1, help="Style copies rendered per labeled sample."),
    labeled: Labeled | None = typer.Option(
        None, help="synthetic: --data is unlabeled (photos) and the labeled source is generated (docs/usage.md)."
    ),
    synth_args: str = typer.Option("--profile demo", help="Options of the generated labeled source (--labeled)."),
    ae_args: str = _args("stylegen fit-ae", "--steps-per-level 5"),
    spn_args: str = _args("stylegen fit-spn", "--crop 64"),
    fit_args: str = _args("trainer fit, the ablation rows' too", "--max-steps 100"),
    fuse_args: str = _args("trainer fuse", "--min-views 2"),
    eval_args: str = _args("trainer evaluate", "--dtu-gt DIR"),
    rows: str = typer.Option(",".join(ABLATION_ROWS), help="ablation: the rows to run."),
    alphas: str = typer.Option("0.2 0.4 0.6 0.8", help="alpha-sweep: the style strengths (folders WORK/alpha-A)."),
    spn_seeds: str | None = typer.Option(
        None,
        help="gpm-forms: the fit-spn seeds of each form (WORK/gpm/FORM-S; default 0 1 2); stm-shapes (default 0 1 2) "
        "and level-sets (default --seed): the fit-spn and render seeds.",
    ),
    kinds: str = typer.Option("upsample wavelet", help="stm-shapes: the decoder kinds (WORK/shapes/KIND-SHAPE-SEED)."),
    level_sets_: str = typer.Option(
        "2,1", "--level-sets", help="level-sets: STM level sets separated by ';' (WORK/levels/L), e.g. '3,2,1;2,1'."
    ),
) -> None:
    """Run TARGET's chain (pipeline.chain) on --data into --work, each step a subprocess skipped when complete:
    recorded in WORK/steps.json with the same command line, its product there. Output of each step:
    WORK/logs/NAME.log. `make all`, `make ablation` and `make alpha-sweep` call this."""
    if profile not in profile_names():
        raise typer.BadParameter(
            f"must be one of {', '.join(profile_names())}, not {profile!r}", param_hint="--profile"
        )
    if labeled is not None and target is not Target.all:
        raise typer.BadParameter(f"{target.value} runs on labeled data: leave --labeled out", param_hint="--labeled")
    inputs = Inputs(
        data=data,
        work=work,
        profile=profile,
        seed=seed,
        ratio=ratio,
        mode=mode.value,
        variants=variants,
        labeled=None if labeled is None else labeled.value,
        test_data=test_data,
        synth_args=tuple(shlex.split(synth_args)),
        ae_args=tuple(shlex.split(ae_args)),
        spn_args=tuple(shlex.split(spn_args)),
        fit_args=tuple(shlex.split(fit_args)),
        fuse_args=tuple(shlex.split(fuse_args)),
        eval_args=tuple(shlex.split(eval_args)),
    )
    chosen_rows = words(rows, "--rows", ABLATION_ROWS)
    chosen_alphas = words(alphas, "--alphas")
    for alpha in chosen_alphas:
        try:
            float(alpha)
        except ValueError:
            raise typer.BadParameter(f"{alpha!r} is not a number", param_hint="--alphas") from None
    chosen_seeds = words(spn_seeds or ("0 1 2" if target is not Target.level_sets else str(seed)), "--spn-seeds")
    if not all(s.isdigit() for s in chosen_seeds):
        raise typer.BadParameter(f"expected seeds (integers >= 0), got {spn_seeds!r}", param_hint="--spn-seeds")
    chosen_kinds = words(kinds, "--kinds", DECODER_KINDS)
    chosen_sets = [",".join(words(group, "--level-sets")) for group in level_sets_.split(";") if group.strip()]
    if not chosen_sets:
        raise typer.BadParameter("expected one or more level sets", param_hint="--level-sets")
    work.mkdir(parents=True, exist_ok=True)
    ledger = Ledger(work / "steps.json", str(work))
    try:
        with refuse_bad_input():
            if inputs.labeled is not None:
                size = photo_size(inputs)  # the size the other steps are built with: run first
                ledger.run(size, echo=False)
                ledger.run_all(zero_label(inputs, size.product.read_text().strip()))
            elif target is Target.all:
                ledger.run_all(ordinary(inputs))
            elif target is Target.ablation:
                ledger.run_all([*ordinary(inputs), *ablation(inputs, chosen_rows)])
            elif target is Target.gpm_forms:
                ledger.run_all(gpm_forms(inputs, [int(s) for s in chosen_seeds]))
            elif target is Target.level_sets:
                ledger.run_all(level_sets(inputs, chosen_sets, [int(s) for s in chosen_seeds]))
            elif target is Target.stm_shapes:
                ledger.run_all(stm_shapes(inputs, chosen_kinds, [int(s) for s in chosen_seeds]))
            else:
                ledger.run_all(alpha_sweep(inputs, chosen_alphas))
    except StepFailed as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    report(inputs, target, chosen_rows)


def report(inputs: Inputs, target: Target, rows: list[str]) -> None:
    """What the chain made: the metrics table(s) and where the outputs are."""
    work, pred = inputs.work, inputs.work / "pred"
    if target is Target.ablation:
        for row in rows:
            typer.echo(f"== {row}\n" + (work / "ablation" / row / "metrics.md").read_text().rstrip())
    elif target is Target.alpha_sweep:
        typer.echo(f"== done: {work} (renders {work}/alpha-*)")
    elif target is Target.gpm_forms:
        typer.echo(f"== done: {work} (renders {work}/shards, {work}/gpm/*/shards)")
    elif target is Target.level_sets:
        typer.echo(f"== done: {work} (renders {work}/levels/*/shards)")
    elif target is Target.stm_shapes:
        typer.echo(f"== done: {work} (renders {work}/shapes/*/shards)")
    elif inputs.labeled is not None:
        table = work / "metrics.md"
        typer.echo(table.read_text().rstrip() if table.is_file() else f"(no GT depth in {inputs.data}: not evaluated)")
        typer.echo(f"== done: {work} (clouds {pred}/*.ply, drawn as {pred}/*.png)")
    else:
        typer.echo((work / "metrics.md").read_text().rstrip())
        typer.echo(f"== done: {work} (metrics {work / 'metrics.json'}; clouds {pred}/*.ply)")


if __name__ == "__main__":
    app()
