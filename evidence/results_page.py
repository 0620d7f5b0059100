"""docs/results/evidence.md, written by `python -m evidence run|report` from results.json's content: the
tables of results.md, the plots (copied beside the page), the per-seed differences of every compared pair,
and where the figures come from (:mod:`evidence.provenance`). Nothing in it is typed by hand but the
explanations of what the rows are and how to read them.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from common.data.io import atomic_path, write_text_atomic
from evidence.protocol import PAIRS, PAIRS_TEXT, TABLE_TITLES, TABLES
from evidence.provenance import REPO, commit_text, provenance_lines
from evidence.tables import (
    format_spread,
    markdown_table,
    paired,
    paired_table,
    per_seed_table,
    row_spreads,
    runs_of,
    summary_lines,
    table_lines,
)

PLOTTED = ("uda", "ssl", "sweep")  # evidence.plots.draw_all's figures: OUT/NAME.png

# Pairs that the README's claims compare beyond each table's PAIRS (SDA-MVS against its row without L_style):
# (row, other row). Shown with the same statistics and per seed; a pair is left out while either row has no run.
COMPARISONS: dict[str, tuple[tuple[str, str], ...]] = {
    "uda": (("sda_uda_rgb", "sda_uda"),),  # RGB-WCT styles against the STM's
    "ssl": (("sda_10v", "photo0"), ("sda_10s", "photo0"), ("sda_10v", "sup100")),  # against photo only, 100%
    "sweep": (("sda_100", "sup100"),),  # 100% labels with L_style against 100% supervised
}
COMPARISONS_TEXT = {
    "uda": "RGB-WCT styles minus the STM's styles (both SDA-MVS)",
    "ssl": "SDA-MVS minus photometric self-supervision alone (0% labels), and 10%-V SDA-MVS minus 100% supervision",
    "sweep": "100% labels with L_style minus 100% supervised without it",
}

EXPLANATION = """\
The benchmark, its datasets and its rows: [../usage.md](../usage.md#make-evidence-the-papers-tables-over-seeds).
Row names: *Source only* is L_sup on the source; *Pi-like* adds L_photo + L_consis on the target; *Pi-model* is
the paper's Eq. 1 baseline (L_sup plus the L2 between the final depths of two augmented passes of each target
sample); *SDA-MVS* adds L_style with the target's styles through the STM and GPM; *RGB-WCT styles* renders the
styles with `--levels rgb` (WCT on the pixels' colours, no network); *Target oracle* is L_sup on the target.
In the SSL table, 10%-S labels one of the six train scenes, 10%-V 10% of the (scene, view) units; the sweep
trains SDA-MVS on the views split at each label percentage (100%: every sample, with L_style). The SSL table's
controls isolate what the style adds to 10%-V SDA-MVS: the same run with L_style on unstyled copies of the
labeled images (`trainer fit --style-images unstyled`: a second L_sup), on RGB-WCT styles, on photometric
jitter only (`--style-images jitter`: L_consis's augmentation of the labeled images), and the semi-supervised
row without L_consis (*sup + photo*). *L_sup x 0.01* is a diagnostic of the loss balance (L_sup, in scene
units, starts about 500 times L_photo), not a recipe.

How to read them: on one machine every figure is deterministic for its seeds; another CPU rounds differently,
and at this scale training amplifies it, so the rows that cross a domain or learn from few labels move by as
much as their seed spread ([../method.md](../method.md#what-the-seed-spread-is-and-is-not)). Read the tables
for what holds over seeds (the paired differences: in how many seeds a row wins), not for digits to
reproduce. The domain gap between the UDA table's source and target is measured by `stylegen gap --data
SOURCE --style-data TARGET --out DIR`. Earlier protocols and what they showed:
[../../CHANGELOG.md](../../CHANGELOG.md#evaluation-protocol-make-evidence)."""


def default_doc(profile: str) -> Path:
    """The page of a profile: docs/results/evidence.md for the demo, docs/results/evidence-PROFILE.md else."""
    return REPO / "docs" / "results" / ("evidence.md" if profile == "demo" else f"evidence-{profile}.md")


def figure_name(doc: Path, table: str) -> str:
    """The file name of a table's plot beside the page: ``evidence-uda.png`` for docs/results/evidence.md."""
    return f"{doc.stem}-{table}.png"


def copy_figures(figures: Sequence[Path], doc: Path) -> dict[str, str]:
    """Copy the plots (OUT/NAME.png) beside ``doc`` and remove the copies of plots not drawn this time (a
    table without runs); returns table -> file name relative to the page."""
    drawn = {path.stem: path for path in figures}
    names = {}
    for table in PLOTTED:
        target = doc.parent / figure_name(doc, table)
        if table in drawn:
            with atomic_path(target) as tmp:
                shutil.copyfile(drawn[table], tmp)
            names[table] = target.name
        elif target.exists():
            target.unlink()
    return names


def provenance_section(document: Mapping[str, Any], writer: Mapping[str, Any]) -> list[str]:
    """Where the figures come from: the runs' invocation (results.json's ``provenance``, kept by `report`) and
    the settings that decide the figures; the page's own writer when it is another command."""
    settings = document["settings"]
    extra = {
        "seeds": ", ".join(map(str, settings.get("seeds", []))) or "not recorded",
        "split seeds": ", ".join(map(str, settings.get("split_seeds", []))) or "not recorded",
        "tables of that invocation": ", ".join(settings.get("tables", [])) or "not recorded",
    }
    runs = document.get("provenance")
    lines = ["## Where these figures come from", ""]
    if runs is None:
        lines += [
            "The runs' machine and commit were not recorded (a results.json from before `python -m evidence run` "
            "kept them); this page was written by:",
            "",
            *provenance_lines(writer, extra),
        ]
    else:
        lines += ["The last `python -m evidence run` over these runs:", "", *provenance_lines(runs, extra)]
        if writer.get("command") != runs.get("command") or writer.get("date") != runs.get("date"):
            lines.append(
                f"- page rewritten from the finished runs by `{writer.get('command')}` on {writer.get('date')} "
                f"at commit {commit_text(writer)}"
            )
    return [*lines, "", *summary_lines(document), ""]


def table_section(table: str, runs: Sequence[dict], figures: Mapping[str, str]) -> list[str]:
    """One table of results.md, its plot, the per-seed differences of its pairs and of its comparisons."""
    lines = table_lines(table, runs)
    if not lines:
        return []
    if table in figures:
        lines += [f"![{TABLE_TITLES[table]}: mean +- std over the runs, dots: single runs]({figures[table]})", ""]
    pairs = [(a, b) for a, b in PAIRS[table] if runs_of(runs, a) and runs_of(runs, b)]
    seeds = per_seed_table(runs, pairs)
    if seeds:
        lines += [f"Per seed, {PAIRS_TEXT[table]}:", "", *seeds, ""]
    others = [(a, b) for a, b in COMPARISONS[table] if runs_of(runs, a) and runs_of(runs, b)]
    if others:
        lines += [
            f"Compared, {COMPARISONS_TEXT[table]} (same seed and split; better: seeds it wins), then per seed:",
            "",
            *paired_table(runs, others),
            "",
            *per_seed_table(runs, others),
            "",
        ]
    return lines


def evidence_page(document: Mapping[str, Any], figures: Mapping[str, str], writer: Mapping[str, Any], out: Path) -> str:
    """The page's Markdown from results.json's content (of the folder ``out``), the plots' names beside it and
    the writer's provenance record."""
    lines = [
        "# Results: `make evidence`",
        "",
        f"Generated by `make evidence` (`python -m evidence run`; the sweep: `make evidence-sweep`) from the "
        f"finished runs in `{out}`; `python -m evidence report --out {out}` rewrites it. Not edited by hand.",
        "",
        *provenance_section(document, writer),
    ]
    for table in TABLES:
        lines += table_section(table, document["runs"], figures)
    if not document["runs"]:
        lines += ["No run has finished yet.", ""]
    lines += ["## What the rows are", "", EXPLANATION, ""]
    return "\n".join(lines)


README = REPO / "README.md"
SUMMARY_METRICS = ("mae", "overall")


def readme_summary(document: Mapping[str, Any]) -> list[str]:
    """The README's results block: per table with runs, each row's MAE and overall (mean +- std, runs), and per
    pair of the table how many seeds the first row wins in MAE."""
    runs = document["runs"]
    lines = []
    for table in ("uda", "ssl"):
        rows = [row for row in TABLES[table] if runs_of(runs, row.name)]
        if not rows:
            continue
        body = []
        for row in rows:
            spreads = row_spreads(runs, row.name, SUMMARY_METRICS)
            body.append([row.label, str(len(runs_of(runs, row.name))),
                         *(format_spread(m, spreads[m]) for m in SUMMARY_METRICS)])  # fmt: skip
        lines += [f"**{TABLE_TITLES[table]}**", "", *markdown_table(["row", "runs", "MAE", "overall"], body), ""]
        wins = []
        for a, b in (*PAIRS[table], *COMPARISONS[table]):
            result = paired(runs, a, b, "mae")
            if result.difference is not None:
                wins.append(f"{a} beats {b} in {result.better}/{result.difference.n}")
        lines += ["Seeds won in MAE: " + "; ".join(wins) + ".", ""] if wins else []
    return lines


def readme_markers(block: str) -> tuple[str, str]:
    """The README's markers around a generated block: ``<!-- BLOCK:begin -->``, ``<!-- BLOCK:end -->``."""
    return f"<!-- {block}:begin -->", f"<!-- {block}:end -->"


def update_readme(readme: Path, block: str, lines: Sequence[str], source: str) -> bool:
    """Replace the text between ``block``'s markers (:func:`readme_markers`) in ``readme`` with a line naming
    ``source`` (what generates it) and ``lines``; False (nothing written) when the markers are not there."""
    begin, end = readme_markers(block)
    text = readme.read_text()
    if begin not in text or end not in text:
        return False
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    body = "\n".join(["", f"Generated by {source}; do not edit by hand.", "", *lines, ""])
    write_text_atomic(readme, head + begin + body + end + tail)
    return True


def write_evidence_page(
    document: Mapping[str, Any], figures: Sequence[Path], doc: Path, writer: Mapping[str, Any], out: Path
) -> Path:
    """Copy the plots beside ``doc`` and write the page there (for the results folder ``out``); returns
    ``doc``. The demo's page (:func:`default_doc`) also rewrites the README's results block."""
    doc.parent.mkdir(parents=True, exist_ok=True)
    names = copy_figures(figures, doc)
    write_text_atomic(doc, evidence_page(document, names, writer, out))
    if doc.resolve() == default_doc("demo").resolve():
        update_readme(README, "evidence", readme_summary(document), "`make evidence` (docs/results/evidence.md)")
    return doc
