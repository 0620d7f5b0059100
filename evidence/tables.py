"""The tables of results.md from the runs of results.json: per row, mean +- std over the seeds of each metric;
per SDA-MVS row, the paired difference to its row without L_style (and, in the UDA table, to the Pi-model).

Conventions: std is the sample standard deviation (ddof=1; none for a single value); a run whose metric is
None (an empty fused cloud) is left out of that metric, and each cell's n says how many runs it holds.
Pairs match runs of the same seed and split seed (a row without a split matches every split seed of its
seed). Lower is better for ``mae`` and the cloud metrics, higher for the ``within_K`` shares; "better" counts
the pairs whose difference has the better sign (a tie is not better). :mod:`evidence.results_page` draws the
same tables into docs/results/evidence.md.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from evidence.protocol import PAIRS, PAIRS_TEXT, TABLE_TITLES, TABLES, sweep_percent


@dataclass(frozen=True)
class Spread:
    """Mean, sample std (None for one value) and count of a set of values."""

    mean: float
    std: float | None
    n: int


def spread(values: Iterable[float | None]) -> Spread | None:
    """Mean +- sample std of the values that are not None; None when there are none."""
    kept = [float(v) for v in values if v is not None]
    if not kept:
        return None
    mean = sum(kept) / len(kept)
    std = math.sqrt(sum((v - mean) ** 2 for v in kept) / (len(kept) - 1)) if len(kept) > 1 else None
    return Spread(mean, std, len(kept))


def higher_is_better(metric: str) -> bool:
    return metric.startswith("within_")


def metric_names(runs: Sequence[dict]) -> list[str]:
    """The metrics of the runs, in the order of the first run that has each."""
    names: list[str] = []
    for run in runs:
        names += [k for k in run["metrics"] if k not in names]
    return names


def runs_of(runs: Sequence[dict], row: str) -> list[dict]:
    return [r for r in runs if r["row"] == row]


def row_spreads(runs: Sequence[dict], row: str, metrics: Sequence[str]) -> dict[str, Spread | None]:
    """Per metric, the spread over ``row``'s runs."""
    mine = runs_of(runs, row)
    return {m: spread(r["metrics"].get(m) for r in mine) for m in metrics}


@dataclass(frozen=True)
class Paired:
    """Differences (with L_style minus without) over matched runs: their spread and how many are better."""

    difference: Spread | None
    better: int


def matched_runs(runs: Sequence[dict], row: str, other: str) -> list[tuple[dict, dict]]:
    """The (``row``, ``other``) run pairs of the same seed and split seed, in ``row``'s run order; a run without a
    split (split seed None: no labels drawn) matches every split seed of its seed."""

    def matches(a: dict, b: dict) -> bool:
        if a["seed"] != b["seed"]:
            return False
        return None in (a["split_seed"], b["split_seed"]) or a["split_seed"] == b["split_seed"]

    return [(a, b) for a in runs_of(runs, row) for b in runs_of(runs, other) if matches(a, b)]


def differences(runs: Sequence[dict], row: str, other: str, metric: str) -> list[tuple[dict, float]]:
    """Per matched pair (:func:`matched_runs`) where both have ``metric``: (``row``'s run, its value minus
    ``other``'s)."""
    return [
        (a, a["metrics"][metric] - b["metrics"][metric])
        for a, b in matched_runs(runs, row, other)
        if a["metrics"].get(metric) is not None and b["metrics"].get(metric) is not None
    ]


def is_better(metric: str, difference: float) -> bool:
    """Whether a difference (row minus other) has the better sign for ``metric`` (a tie is not better)."""
    return (difference > 0) if higher_is_better(metric) else (difference < 0)


def paired(runs: Sequence[dict], with_style: str, without: str, metric: str) -> Paired:
    """``metric`` of ``with_style`` minus ``without`` for every matched pair both have a value for."""
    values = [d for _, d in differences(runs, with_style, without, metric)]
    return Paired(spread(values), sum(1 for d in values if is_better(metric, d)))


def format_value(metric: str, value: float, signed: bool = False) -> str:
    """Shares as percent (1 decimal), MAE with 2 decimals, cloud metrics (mm) with 3."""
    plus = "+" if signed else ""
    if higher_is_better(metric):
        return f"{value * 100:{plus}.1f}"
    return f"{value:{plus}.2f}" if metric == "mae" else f"{value:{plus}.3f}"


def format_spread(metric: str, s: Spread | None, signed: bool = False) -> str:
    if s is None:
        return "-"
    text = format_value(metric, s.mean, signed)
    return text + (f" +- {format_value(metric, s.std)}" if s.std is not None else "")


def column_title(metric: str) -> str:
    if higher_is_better(metric):
        return f"<{metric.removeprefix('within_')} int. (%)"
    return {"mae": "MAE", "accuracy": "acc.", "completeness": "comp.", "overall": "overall"}.get(metric, metric)


def markdown_table(header: Sequence[str], lines: Sequence[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(cells) + " |" for cells in lines),
    ]


def test_set_lines(runs: Sequence[dict]) -> list[str]:
    """The "Tested on ..." line: the test sets the runs were scored on (none for runs from before it was kept)."""
    sets = sorted({(r["test"]["data"], r["test"]["list"], r["test"]["scenes"]) for r in runs if "test" in r})
    if not sets:
        return []
    named = [f"{data} (list {name}, {n} scene{'s' if n != 1 else ''})" for data, name, n in sets]
    return ["Tested on " + "; ".join(named) + ".", ""]


def table_lines(table: str, runs: Sequence[dict]) -> list[str]:
    """Markdown lines of one table (rows with at least one run; nothing when none has run)."""
    metrics = metric_names(runs)
    rows = [row for row in TABLES[table] if runs_of(runs, row.name)]
    if not rows:
        return []
    lines = [f"### {TABLE_TITLES[table]}", "", *test_set_lines([r for row in rows for r in runs_of(runs, row.name)])]
    body = []
    for row in rows:
        label = f"{sweep_percent(row)}%" if table == "sweep" else row.label
        spreads = row_spreads(runs, row.name, metrics)
        body.append([label, str(len(runs_of(runs, row.name))), *(format_spread(m, spreads[m]) for m in metrics)])
    lines += markdown_table(["row", "runs", *map(column_title, metrics)], body)
    pairs = [(a, b) for a, b in PAIRS[table] if runs_of(runs, a) and runs_of(runs, b)]
    if pairs:
        lines += ["", f"Paired, {PAIRS_TEXT[table]} (same seed and split); better: seeds it wins.", ""]
        lines += paired_table(runs, pairs)
    return [*lines, ""]


def paired_table(runs: Sequence[dict], pairs: Sequence[tuple[str, str]]) -> list[str]:
    """Per pair (row, other): mean +- std over the matched seeds of row minus other, per metric, and in how many
    of them row is better."""
    metrics = metric_names(runs)
    body = []
    for row, other in pairs:
        cells = []
        for m in metrics:
            p = paired(runs, row, other, m)
            n = 0 if p.difference is None else p.difference.n
            cells.append(f"{format_spread(m, p.difference, signed=True)} ({p.better}/{n})")
        body.append([f"{row} - {other}", *cells])
    return markdown_table(["pair", *map(column_title, metrics)], body)


def per_seed_table(runs: Sequence[dict], pairs: Sequence[tuple[str, str]]) -> list[str]:
    """Per pair (row, other) and matched seed: row minus other, per metric (``-`` where either lacks it)."""
    metrics = metric_names(runs)
    body = []
    for row, other in pairs:
        for a, b in matched_runs(runs, row, other):
            seed = f"seed {a['seed']}" + ("" if a["split_seed"] is None else f", split {a['split_seed']}")
            cells = [
                "-"
                if a["metrics"].get(m) is None or b["metrics"].get(m) is None
                else format_value(m, a["metrics"][m] - b["metrics"][m], signed=True)
                for m in metrics
            ]
            body.append([f"{row} - {other}", seed, *cells])
    return markdown_table(["pair", "seed", *map(column_title, metrics)], body) if body else []


def invocation_line(settings: dict) -> list[str]:
    """The last invocation's wall time and parallelism, when recorded (runs in parallel overlap, so it is
    less than the sum of the steps), the threads of the shared artefacts' steps (fit-ae's and fit-spn's
    round-off depends on them, and the rows with L_style on those artefacts move with it) and the seed of
    the style artefacts."""
    if "wall_min" not in settings:
        return []
    default = "torch's choice of"
    threads = settings.get("threads") or default
    line = (
        f"Last invocation: {settings['wall_min']:.1f} min, {settings['jobs']} run(s) at once, {threads} thread(s) each"
    )
    if "prepare_threads" in settings:
        line += f"; shared artefacts made with {settings['prepare_threads'] or default} thread(s)"
    if "style_seed" in settings:
        fixed = settings["style_seed"]
        line += "; style artefacts (STM, GPM, renders) " + (
            "of each run's training seed" if fixed is None else f"of seed {fixed} for every run"
        )
    return [line + "."]


def summary_lines(document: dict) -> list[str]:
    """The scale, the number of runs and the wall times of results.json's content, one line each."""
    settings, runs = document["settings"], document["runs"]
    fit_total = sum(r["wall_s"]["total"] for r in runs)
    prepared_total = sum(step["wall_s"] for step in document["prepared"].values())
    size = settings["size"] or "the profile's"
    steps = f"{settings['steps']} steps" if settings["steps"] else "the profile's epochs"
    return [
        f"Profile {settings['profile']}, size {size}, {steps} per run, global batch x{settings['accumulate']}; "
        f"{len(runs)} runs. Depth MAE in scene units, shares in % within K depth intervals, "
        "DTU cloud metrics in scene units (lower is better except the shares). Mean +- sample std over the runs.",
        f"Wall time: runs {fit_total / 60:.1f} min, shared artefacts {prepared_total / 60:.1f} min "
        "(summed over the steps, as recorded by the attempt that finished each).",
        *invocation_line(settings),
    ]


def results_markdown(document: dict) -> str:
    """results.md from results.json's content (``settings``, ``runs``, ``prepared``)."""
    runs = document["runs"]
    lines = ["# Evidence: the paper's tables over seeds", "", *summary_lines(document), ""]
    for table in TABLES:
        lines += table_lines(table, runs)
    return "\n".join(lines)
