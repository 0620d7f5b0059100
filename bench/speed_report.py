"""`make bench`: run the speed benchmarks of docs/results/speed.md and write that page from what they print.

    python -m bench.speed_report [--bench train predict bf16 stylegen eval synth] [--out work/bench]
        [--doc docs/results/speed.md] [--report-only]

It runs each named benchmark's commands (:data:`BENCHES`) in child processes, echoing their output, and keeps
it in OUT/NAME.json with its provenance (machine, commit, date, command; evidence.provenance); then (alone with
``--report-only``) writes the page from every OUT/NAME.json there, so that a benchmark not rerun keeps its
last figures (each with its own provenance). The training and inference figures are read back from the
benchmarks' summary lines and set against the goals (issue 11); the others' output is quoted as printed.
Exit status 1 when a benchmark fails (its output's tail is shown; its previous record is kept).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.train import STEP_LINE, SUMMARY_LINE
from common.data.io import write_text_atomic
from common.errors import DataError
from common.runtime.environment import prefer_huge_pages
from evidence.provenance import REPO, collect, commit_text, provenance_lines
from evidence.results_page import README, update_readme
from evidence.tables import markdown_table

DEFAULT_OUT = Path("work/bench")
DEFAULT_DOC = REPO / "docs" / "results" / "speed.md"


@dataclass(frozen=True)
class Bench:
    """One benchmark of the page: its section title and the ``python -m`` command lines it runs."""

    title: str
    commands: tuple[tuple[str, ...], ...]


BENCHES: dict[str, Bench] = {
    "train": Bench("Training steps", (("bench.train", "--sizes", "160x128,640x512"),)),
    "predict": Bench("Inference", (("bench.predict", "--size", "1152x864"),)),
    "bf16": Bench(
        "bf16 against float32",
        tuple(
            (module, "--size", size, *extra, "--amp", amp)
            for module, size, extra in (
                ("bench.train_step", "640x512", ("--steps", "3", "--warmup", "1")),
                ("bench.predict", "1152x864", ()),
            )
            for amp in ("bf16", "none")
        ),
    ),
    "stylegen": Bench(
        "Rendering (`stylegen render`: STM, GPM)",
        (
            ("bench.stylegen", "--level-sets", "3,2,1;2,1;rgb"),
            ("bench.stylegen", "--levels", "3,2,1", "--repeats", "2"),
            ("bench.stylegen", "--levels", "2,1", "--repeats", "2"),
        ),
    ),
    "eval": Bench("Fusion and point-cloud evaluation", (("bench.eval",),)),
    "synth": Bench("Synthetic data (common.sources.synth)", (("bench.synth",),)),
}

# Goals of issue 11 on the project's 2-core CPU: seconds (and GB) per supervised step by size, the semi-supervised
# step in supervised steps, and seconds (and GB) per predicted view by size.
SUPERVISED_GOALS: dict[str, tuple[float, float | None]] = {"160x128": (0.5, None), "640x512": (5.7, 4.0)}
SEMI_RATIO_GOAL = 1.5
PREDICT_GOALS: dict[str, tuple[float, float | None]] = {"1152x864": (5.0, 2.0)}

# bench.predict's report line.
PREDICT_LINE = re.compile(
    r"^predict (?P<size>\d+x\d+)(?: \(amp (?P<amp>\w+)\))?, (?P<views>\d+) views per sample, \d+ views on "
    r"(?P<device>\S+) \((?P<context>[^)]*)\): (?P<seconds>[\d.]+) s per view.*?peak RSS (?P<rss>[\d.]+) GB; "
    r"(?P<gflop>[\d.]+) GFLOP per view, (?P<rate>[\d.]+) GFLOP/s",
    re.MULTILINE,
)
# bench.timing.report_steps's line (bench.train_step, bench.train_semi).
STEP_HEAD = re.compile(r"^(?P<what>.+?) (?P<size>\d+x\d+) on (?P<device>\S+) \((?P<context>[^)]*)\):", re.MULTILINE)


def command_text(command: Sequence[str]) -> str:
    return shlex.join(["python", "-m", *command])


def run_command(command: Sequence[str]) -> dict[str, Any]:
    """Run ``python -m COMMAND`` with this interpreter, echoing its output as it comes; the record of a
    successful run (command line, output, wall seconds). Raises RuntimeError with the output's tail on failure."""
    print(f"== {command_text(command)}", flush=True)
    start = time.perf_counter()
    child = subprocess.Popen(
        [sys.executable, "-m", *command], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO
    )
    assert child.stdout is not None
    lines = []
    for line in child.stdout:
        print(line, end="", flush=True)
        lines.append(line)
    code = child.wait()
    output = "".join(lines)
    if code != 0:
        tail = "".join(lines[-15:])
        raise RuntimeError(f"{command_text(command)} failed (exit {code}):\n{tail}")
    return {"command": command_text(command), "output": output, "wall_s": round(time.perf_counter() - start, 1)}


def run_bench(name: str, out: Path) -> Path:
    """Run one benchmark's commands and keep their output in OUT/NAME.json (written only when all succeed)."""
    bench = BENCHES[name]
    provenance = collect(f"python -m bench.speed_report --bench {name}")
    record = {"name": name, "provenance": provenance, "runs": [run_command(c) for c in bench.commands]}
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")
    return path


def read_records(out: Path) -> dict[str, dict]:
    """The kept benchmark records OUT/NAME.json, for the names of :data:`BENCHES`."""
    records = {}
    for name in BENCHES:
        path = out / f"{name}.json"
        if path.is_file():
            try:
                records[name] = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise DataError(path, f"unreadable benchmark record: {e}; rerun `make bench BENCH={name}`") from None
    return records


def figures(pattern: re.Pattern, record: Mapping[str, Any], what: str) -> list[dict[str, str]]:
    """Every match of ``pattern`` in the record's outputs, in order; DataError when there is none."""
    found = [m.groupdict() for run in record["runs"] for m in pattern.finditer(run["output"])]
    if not found:
        raise DataError(None, f"the {record['name']} benchmark's output holds no {what} line")
    return found


def verdict(met: bool) -> str:
    return "met" if met else "missed"


def goal_text(seconds: float, gb: float | None, unit: str = "s") -> str:
    return f"<= {seconds:g} {unit}" + ("" if gb is None else f", <= {gb:g} GB")


def training_rows(record: Mapping[str, Any]) -> list[list[str]]:
    """Per size: the supervised and the semi-supervised step against their goals."""
    rows = []
    for f in figures(SUMMARY_LINE, record, "summary"):
        size = f["size"]
        seconds, rss = float(f["supervised"]), float(f["supervised_rss"])
        goal = SUPERVISED_GOALS.get(size)
        rows.append(
            [
                f"supervised step, {size}",
                f"{seconds:.3f} s (best {float(f['supervised_best']):.3f}), {rss:.2f} GB",
                "-" if goal is None else goal_text(*goal),
                "" if goal is None else verdict(seconds <= goal[0] and (goal[1] is None or rss <= goal[1])),
            ]
        )
        ratio = float(f["ratio"])
        rows.append(
            [
                f"semi-supervised step (all four terms), {size}",
                f"{float(f['semi']):.3f} s (best {float(f['semi_best']):.3f}), {float(f['semi_rss']):.2f} GB: "
                f"{ratio:.2f} supervised steps",
                f"<= {SEMI_RATIO_GOAL:g} supervised steps",
                verdict(ratio <= SEMI_RATIO_GOAL),
            ]
        )
    return rows


def inference_rows(record: Mapping[str, Any]) -> list[list[str]]:
    """Per predict line: seconds and GB per view against the goal, and the arithmetic rate."""
    rows = []
    for f in figures(PREDICT_LINE, record, "predict"):
        seconds, rss, goal = float(f["seconds"]), float(f["rss"]), PREDICT_GOALS.get(f["size"])
        rows.append(
            [
                f"inference (`trainer predict`), {f['size']}, {f['views']} views",
                f"{seconds:.2f} s/view, {rss:.2f} GB; {f['gflop']} GFLOP per view at {f['rate']} GFLOP/s",
                "-" if goal is None else goal_text(*goal, unit="s/view"),
                "" if goal is None else verdict(seconds <= goal[0] and (goal[1] is None or rss <= goal[1])),
            ]
        )
    return rows


def precision_rows(record: Mapping[str, Any]) -> list[list[str]]:
    """The training step and the inference, bf16 beside float32 (the commands alternate the two)."""
    cells: dict[str, dict[str, str]] = {}
    for run in record["runs"]:
        amp = "float32" if run["command"].endswith("--amp none") else "bf16"
        step, head = STEP_LINE.search(run["output"]), STEP_HEAD.search(run["output"])
        if step is not None and head is not None:
            work = f"training step, {head['size']}"
            cells.setdefault(work, {})[amp] = (
                f"{float(step['median']):.3f} s (best {float(step['best']):.3f}), {float(step['rss']):.2f} GB"
            )
        for f in PREDICT_LINE.finditer(run["output"]):
            work = f"inference, {f['size']}"
            cells.setdefault(work, {})[amp] = f"{float(f['seconds']):.2f} s/view, {float(f['rss']):.2f} GB"
    if not cells:
        raise DataError(None, "the bf16 benchmark's output holds no step or predict line")
    return [[work, by.get("bf16", "-"), by.get("float32", "-")] for work, by in cells.items()]


def measured_line(record: Mapping[str, Any]) -> str:
    """Which commands measured the record's figures, when and at which commit."""
    p = record["provenance"]
    commands = "; ".join(f"`{run['command']}`" for run in record["runs"])
    return (
        f"Measured by {commands} on {p.get('date', '?')} at commit {commit_text(p)} "
        "([machine](#where-these-figures-come-from))."
    )


def quoted_outputs(record: Mapping[str, Any]) -> list[str]:
    """Each command of the record and what it printed, as a fenced block."""
    lines = []
    for run in record["runs"]:
        lines += [f"`{run['command']}` ({run['wall_s']:.0f} s):", "", "```", run["output"].rstrip(), "```", ""]
    return lines


def not_measured(name: str) -> list[str]:
    return [f"Not measured yet: `make bench BENCH={name}`.", ""]


def speed_page(records: Mapping[str, Mapping[str, Any]], writer: Mapping[str, Any], out: Path = DEFAULT_OUT) -> str:
    """The page's Markdown from the records kept in ``out`` (name -> NAME.json's content) and the writer's
    provenance."""
    lines = [
        "# Results: speed (`make bench`)",
        "",
        "Generated by `make bench` (`python -m bench.speed_report`; `BENCH=train,predict` picks benchmarks) "
        f"from what the benchmarks printed, kept in `{out}/NAME.json`; `python -m bench.speed_report --report-only "
        f"--out {out}` rewrites it. Not edited by hand. A benchmark not rerun keeps its last figures, each "
        "section with its own date and commit.",
        "",
        "Timings on a machine shared with other jobs drift from run to run: compare figures taken back to back "
        "(the load average at each start is recorded below). Float32, batch 1, 3 views in training and 5 in "
        "inference unless a row says otherwise. What each choice behind these figures does, and what was "
        "tried and left out: [../performance.md](../performance.md). The official CasMVSNet timed beside ours "
        "on the same inputs, and every figure on a GPU: `make gpu-check [OFFICIAL=DIR]` (bench/gpu_check.py). "
        "Whole commands: `make evidence`'s wall times are in [evidence.md](evidence.md); `make paper-check`'s "
        "stages in [paper-check-dtu.md](paper-check-dtu.md) and "
        "[paper-check-blendedmvs.md](paper-check-blendedmvs.md).",
        "",
        "## Training and inference on the CPU",
        "",
    ]
    lines += main_table(records)
    for name in ("train", "predict"):
        lines += [measured_line(records[name]), ""] if name in records else not_measured(name)
    lines += [f"## {BENCHES['bf16'].title}", ""]
    if "bf16" in records:
        lines += markdown_table(["work", "bf16", "float32"], precision_rows(records["bf16"]))
        lines += ["", "`--amp bf16` as `trainer fit` and `trainer predict` run it (cost volumes stay float32).", ""]
        lines += [measured_line(records["bf16"]), ""]
    else:
        lines += not_measured("bf16")
    for name in ("stylegen", "eval", "synth"):
        lines += [f"## {BENCHES[name].title}", ""]
        lines += [measured_line(records[name]), "", *quoted_outputs(records[name])] if name in records else []
        lines += [] if name in records else not_measured(name)
    lines += ["## Where these figures come from", ""]
    for name, record in records.items():
        lines += [f"`{name}`:", "", *provenance_lines(record["provenance"]), ""]
    lines += [f"This page: `{writer.get('command')}` on {writer.get('date')} at commit {commit_text(writer)}.", ""]
    return "\n".join(lines)


def main_table(records: Mapping[str, Any]) -> list[str]:
    """The training and inference table (the page's first, the README's speed block); none without records."""
    rows = []
    for name, rows_of in (("train", training_rows), ("predict", inference_rows)):
        if name in records:
            rows += rows_of(records[name])
    return markdown_table(["work", "ours", "goal (issue 11)", ""], rows) + [""] if rows else []


def write_speed_page(out: Path, doc: Path, command: str) -> Path:
    """Write the page from every record kept in ``out`` and, for the default page, the README's speed block
    (its main table); returns ``doc``."""
    doc.parent.mkdir(parents=True, exist_ok=True)
    records = read_records(out)
    write_text_atomic(doc, speed_page(records, collect(command), out))
    if doc.resolve() == DEFAULT_DOC.resolve() and main_table(records):
        update_readme(README, "speed", main_table(records), "`make bench` (docs/results/speed.md)")
    return doc


def main(argv: list[str] | None = None) -> int:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    argv = sys.argv[1:] if argv is None else argv
    options = argparse.ArgumentParser(
        prog="python -m bench.speed_report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    options.add_argument("--bench", nargs="+", choices=list(BENCHES), default=list(BENCHES), help="default: all")
    options.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder of the kept outputs NAME.json")
    options.add_argument("--doc", type=Path, default=DEFAULT_DOC, help="the page to write")
    options.add_argument("--report-only", action="store_true", help="run nothing: the page from the kept outputs")
    args = options.parse_args(argv)
    failed = []
    if not args.report_only:
        for name in args.bench:
            try:
                print(f"kept {run_bench(name, args.out)}", flush=True)
            except RuntimeError as e:
                print(f"error: {e}", file=sys.stderr)
                failed.append(name)
    command = shlex.join(["python", "-m", "bench.speed_report", *argv])
    try:
        print(f"wrote {write_speed_page(args.out, args.doc, command)}")
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if failed:
        print(f"error: failed: {', '.join(failed)} (their previous figures, if any, are kept)", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
