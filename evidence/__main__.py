"""`python -m evidence run|report`: run the tables' rows for each seed (each step skipped when complete), then
write OUT/results.json, OUT/results.md, the PNG plots and, once every run has finished, the results page
(``--results-doc``, default docs/results/evidence.md: the tables, the plots, the per-seed differences and the
machine and commit, see evidence.results_page); `report` only rewrites those from finished runs.

    python -m evidence run --tables uda,ssl --seeds 0,1,2            # make evidence
    python -m evidence run --tables uda --seeds 0                    # make evidence-quick
    python -m evidence run --tables sweep --seeds 0,1,2              # make evidence-sweep
    python -m evidence run --profile dtu --data GTA --target-data DTU --ssl-data DTU ...   # paper scale

Exit status 1 for bad input (named with its file) and for a step that fails (its log's tail is shown).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common.data.io import write_text_atomic
from common.errors import DataError
from common.options import parse_size
from common.profiles import profile_names
from evidence.plots import draw_all
from evidence.protocol import TABLES, Row, scale_for
from evidence.provenance import collect
from evidence.results_page import default_doc, write_evidence_page
from evidence.runs import Evidence, Settings, size_text
from evidence.tables import results_markdown
from pipeline.ledger import Ledger, StepFailed


def int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected one or more integers >= 0, got {text!r}")
    return values


def table_list(text: str) -> list[str]:
    tables = [t for t in text.split(",") if t]
    unknown = [t for t in tables if t not in TABLES]
    if not tables or unknown:
        raise argparse.ArgumentTypeError(f"tables are some of {','.join(TABLES)}, got {text!r}")
    return tables


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m evidence", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the tables' rows, then write the results")
    run.add_argument("--tables", type=table_list, default=["uda", "ssl"], help="some of uda,ssl,sweep")
    run.add_argument("--seeds", type=int_list, default=[0, 1, 2], help="training seeds (model init, shuffles)")
    run.add_argument("--split-seeds", type=int_list, default=[0], help="seeds of the label splits (SSL, sweep)")
    run.add_argument("--profile", default="demo", help=f"settings of every command: {', '.join(profile_names())}")
    run.add_argument("--data", type=Path, help="UDA source and SSL dataset (default: synthetic, demo only)")
    run.add_argument("--target-data", type=Path, help="UDA target dataset (default: synthetic, demo only)")
    run.add_argument("--ssl-data", type=Path, help="SSL dataset (default: --data)")
    run.add_argument("--steps", type=int, help="optimizer steps per run (default: the profile's scale)")
    run.add_argument("--size", help="training, rendering and test size WxH (default: the profile's scale)")
    run.add_argument(
        "--style-seed",
        type=int,
        help="one seed for every run's STM, GPM and style draws (default: each run's training seed)",
    )
    run.add_argument(
        "--test-list",
        default="test",
        help="scene list of your datasets the runs are tested on (default test; the demo's generated test sets: all)",
    )
    run.add_argument("--dtu-gt", type=Path, help="official DTU 'MVS Data' folder, for evaluate on real DTU")
    run.add_argument(
        "--jobs", type=int, default=1, help="runs trained at once (the shared artefacts are made first, one at a time)"
    )
    run.add_argument(
        "--threads",
        type=int,
        help="OMP_NUM_THREADS of every step (default: torch's choice, and the cores / jobs for the runs)",
    )
    run.add_argument("--out", type=Path, default=Path("work/evidence"))
    report = sub.add_parser("report", help="rewrite results.json/md, the plots and the page from the finished runs")
    report.add_argument("--out", type=Path, default=Path("work/evidence"))
    for command in (run, report):
        page = command.add_mutually_exclusive_group()
        page.add_argument(
            "--results-doc",
            type=Path,
            help="the results page to write, its plots beside it (default: docs/results/evidence.md, "
            "evidence-PROFILE.md for another profile)",
        )
        page.add_argument("--no-results-doc", action="store_true", help="write no results page")
    return p


def datasets(args: argparse.Namespace) -> dict[str, Path]:
    """Roots per role given on the command line (checked to exist); the demo profile builds the missing ones."""
    given = {"source": args.data, "target": args.target_data, "ssl": args.ssl_data or args.data}
    given = {role: path for role, path in given.items() if path is not None}
    for role, path in given.items():
        if not path.is_dir():
            raise DataError(path, f"the {role} dataset is not a folder")
    needed = {"uda": ("source", "target"), "ssl": ("ssl",), "sweep": ("ssl",)}
    missing = sorted({role for t in args.tables for role in needed[t]} - set(given))
    if missing and args.profile != "demo":
        raise ValueError(
            f"profile {args.profile} runs on your data: give the {', '.join(missing)} dataset(s) "
            "(--data, --target-data, --ssl-data; make: DATA=, TARGET_DATA=, SSL_DATA=)"
        )
    return given


def write_results(
    out: Path, settings: dict, provenance: dict | None, writer: dict | None = None, doc: Path | None = None
) -> None:
    """results.json (settings, the provenance of the run invocation, every finished run, the shared steps' wall
    times), results.md and the plots; with ``doc``, the results page (written by ``writer``: its provenance
    record, default the run's)."""
    runs = [json.loads(p.read_text()) for p in sorted(out.glob("runs/*/*/result.json"))]
    prepared = Ledger(out / "prepared.json", "prepare").steps
    document = {
        "settings": settings,
        **({} if provenance is None else {"provenance": provenance}),
        "runs": runs,
        "prepared": {k: {"wall_s": v["wall_s"]} for k, v in prepared.items()},
    }
    write_text_atomic(out / "results.json", json.dumps(document, indent=1) + "\n")
    write_text_atomic(out / "results.md", results_markdown(document))
    figures = draw_all(runs, out)
    written = [out / "results.json", out / "results.md", *figures]
    if doc is not None:
        written.append(write_evidence_page(document, figures, doc, writer or provenance or {}, out))
    print("wrote " + ", ".join(map(str, written)))


def results_doc(args: argparse.Namespace, profile: str) -> Path | None:
    """The page to write: --results-doc, none with --no-results-doc, else the profile's default."""
    if args.no_results_doc:
        return None
    return args.results_doc or default_doc(profile)


Job = tuple[Row, int, int]  # (row, training seed, split seed)


def run_jobs(evidence: Evidence, jobs: list[Job], workers: int) -> None:
    """Every job's chain (:meth:`Evidence.run`), ``workers`` at a time. The shared artefacts all jobs need
    are made first, in order, in this thread (they share one ledger); the runs then only read them and
    each writes its own folder. After a failure no further run starts; the first failure (in job order) is
    raised once the running ones have finished."""
    for row, seed, split_seed in jobs:
        evidence.prepare(row, seed, split_seed)
    failed = threading.Event()

    def one(index: int, job: Job) -> None:
        if failed.is_set():
            return
        row, seed, split_seed = job
        label = f"{row.label}, seed {seed}" + (f", split {split_seed}" if row.split else "")
        print(f"[{index}/{len(jobs)}] {label}", flush=True)
        try:
            evidence.run(row, seed, split_seed)
        except BaseException:
            failed.set()
            raise

    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(one, index, job) for index, job in enumerate(jobs, start=1)]
    errors = [f.exception() for f in futures if f.exception() is not None]
    if errors:
        raise errors[0]


def default_threads(jobs: int, threads: int | None) -> int | None:
    """OMP_NUM_THREADS of every step: the given value; torch's choice for one job at a time; else the
    cores shared out among the jobs (at least one each)."""
    if threads is not None or jobs == 1:
        return threads
    return max(1, (os.cpu_count() or 1) // jobs)


def run(args: argparse.Namespace, command: str) -> None:
    if args.profile not in profile_names():
        raise ValueError(f"--profile must be one of {', '.join(profile_names())}, not {args.profile!r}")
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if args.style_seed is not None and args.style_seed < 0:
        raise ValueError(f"--style-seed must be >= 0, got {args.style_seed}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    scale = scale_for(args.profile, parse_size(args.size) if args.size else None, args.steps)
    threads = default_threads(args.jobs, args.threads)
    evidence = Evidence(
        Settings(
            out=args.out,
            profile=args.profile,
            scale=scale,
            data=datasets(args),
            test_list=args.test_list,
            threads=threads,
            prepare_threads=args.threads,
            dtu_gt=args.dtu_gt,
            style_seed=args.style_seed,
        )
    )
    jobs: list[Job] = []  # seed by seed (every row of a seed, then the next): a cut-short run has whole seeds
    for seed in args.seeds:
        for table in args.tables:
            for row in TABLES[table]:
                for split_seed in args.split_seeds if row.split is not None else [args.split_seeds[0]]:
                    if (row, seed, split_seed) not in jobs:
                        jobs.append((row, seed, split_seed))
    settings = {
        "profile": args.profile,
        "size": None if scale.size is None else size_text(scale.size),
        "steps": scale.steps,
        "accumulate": scale.accumulate,
        "seeds": args.seeds,
        "split_seeds": args.split_seeds,
        "tables": args.tables,
        "test_list": args.test_list,
        "jobs": args.jobs,
        "threads": threads,
        "prepare_threads": args.threads,
        "style_seed": args.style_seed,
    }
    provenance, complete = collect(command), False
    start = time.perf_counter()
    try:
        run_jobs(evidence, jobs, args.jobs)
        complete = True
    finally:  # the results of the finished runs in any case; the page only when every run finished
        wall = {"wall_min": round((time.perf_counter() - start) / 60, 1)}
        doc = results_doc(args, args.profile) if complete else None
        write_results(args.out, {**settings, **wall}, provenance, doc=doc)
    print(f"{len(jobs)} runs complete in {(time.perf_counter() - start) / 60:.1f} min (this invocation)")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parser().parse_args(argv)
    command = shlex.join(["python", "-m", "evidence", *argv])
    try:
        if args.command == "run":
            run(args, command)
        else:
            previous = args.out / "results.json"
            if not previous.is_file():
                raise DataError(previous, "missing: `python -m evidence run` writes it (with the settings)")
            recorded = json.loads(previous.read_text())
            settings = recorded["settings"]
            doc = results_doc(args, settings["profile"])
            write_results(args.out, settings, recorded.get("provenance"), collect(command), doc)
    except (DataError, ValueError, StepFailed) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
