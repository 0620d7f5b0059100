"""PNG figures of the results (matplotlib, Agg backend): per table, one bar chart per metric (bar: mean over
the runs, whisker: sample std, dots: the single runs); the sweep as curves of mean +- std over the label
percentage."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (the backend is chosen first)

from common.data.io import atomic_path  # noqa: E402
from evidence.protocol import TABLE_TITLES, TABLES, sweep_percent  # noqa: E402
from evidence.tables import Spread, column_title, higher_is_better, metric_names, row_spreads, runs_of  # noqa: E402


def _shown(metric: str, s: Spread | None) -> Spread | None:
    """The spread in plotted units: shares as percent (as in results.md), the rest unchanged."""
    if s is None or not higher_is_better(metric):
        return s
    return Spread(s.mean * 100, None if s.std is None else s.std * 100, s.n)


def _no_values(ax: plt.Axes) -> None:
    ax.text(0.5, 0.5, "no run has this metric\n(empty fused clouds)", ha="center", va="center", transform=ax.transAxes)


def save_png(figure: plt.Figure, path: Path, dpi: int = 110) -> Path:
    """Write ``figure`` to ``path`` (PNG) through a temporary file, then close it; returns ``path``."""
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=dpi, format="png")
    plt.close(figure)
    return path


def table_bars(table: str, runs: Sequence[dict], path: Path) -> Path | None:
    """Bars of every metric for the table's rows that have runs; None when none has."""
    rows = [row for row in TABLES[table] if runs_of(runs, row.name)]
    if not rows:
        return None
    metrics = metric_names(runs)
    columns = min(4, len(metrics))
    lines = -(-len(metrics) // columns)
    figure, axes = plt.subplots(lines, columns, figsize=(4.2 * columns, 3.6 * lines), squeeze=False)
    for ax, metric in zip(axes.flat, metrics, strict=False):
        factor = 100 if higher_is_better(metric) else 1
        for x, row in enumerate(rows):
            s = _shown(metric, row_spreads(runs, row.name, [metric])[metric])
            values = [r["metrics"].get(metric) for r in runs_of(runs, row.name)]
            values = [v * factor for v in values if v is not None]
            if s is not None:
                ax.bar(x, s.mean, yerr=s.std or 0.0, capsize=3, color="#9ecae1" if "sda" not in row.name else "#3182bd")
            ax.scatter([x] * len(values), values, s=10, color="black", zorder=3)
        if all(row_spreads(runs, row.name, [metric])[metric] is None for row in rows):
            _no_values(ax)
        ax.set_xticks(range(len(rows)), [row.label for row in rows], rotation=35, ha="right", fontsize=8)
        ax.set_title(column_title(metric), fontsize=9)
    for ax in axes.flat[len(metrics) :]:
        ax.axis("off")
    figure.suptitle(TABLE_TITLES[table], fontsize=10)
    figure.tight_layout()
    return save_png(figure, path)


def sweep_curve(runs: Sequence[dict], path: Path) -> Path | None:
    """MAE and overall (and every other metric) against the label percentage; None without sweep runs."""
    rows = [row for row in TABLES["sweep"] if runs_of(runs, row.name)]
    if not rows:
        return None
    metrics = metric_names(runs)
    figure, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3.2), squeeze=False)
    percents = [sweep_percent(row) for row in rows]
    for ax, metric in zip(axes.flat, metrics, strict=True):
        spreads = [_shown(metric, row_spreads(runs, row.name, [metric])[metric]) for row in rows]
        points = [(p, s) for p, s in zip(percents, spreads, strict=True) if s is not None]
        if points:
            ax.errorbar(
                [p for p, _ in points],
                [s.mean for _, s in points],
                yerr=[s.std or 0.0 for _, s in points],
                marker="o",
                capsize=3,
            )
        else:
            _no_values(ax)
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(percents, [f"{p}%" for p in percents])
        ax.set_title(column_title(metric), fontsize=9)
    figure.suptitle(TABLE_TITLES["sweep"], fontsize=10)
    figure.tight_layout()
    return save_png(figure, path)


def draw_all(runs: Sequence[dict], out: Path) -> list[Path]:
    """Every figure the runs allow, as ``OUT/TABLE.png`` and ``OUT/sweep.png``; returns the paths written."""
    written = [table_bars(table, runs, out / f"{table}.png") for table in ("uda", "ssl")]
    written.append(sweep_curve(runs, out / "sweep.png"))
    return [p for p in written if p is not None]
