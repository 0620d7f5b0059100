"""The mutation check (``make mutation-check``; outside CI, not part of ``make test``): does the suite catch
the deliberate bugs of ``tests/mutations.py``?

Usage: ``python tests/mutation_check.py [-k ID ...] [--timeout S] [--out FILE]`` from the repository root.

Contract:

1. The list is checked first: ids are unique, every file exists, and every mutation's ``old`` text occurs
   exactly once in its file and differs from ``new``. Otherwise the check refuses (exit 2) naming the
   mutation id and file, so the list cannot rot silently when the code changes.
2. A scratch copy of the working tree (the tracked files as they are on disk, uncommitted edits included,
   and the untracked files git does not ignore) is made in a temporary folder outside the repository and
   removed afterwards. The repository's own files are never written.
3. Every pytest run has cwd = the scratch copy and ``PYTHONPATH`` = the scratch copy, so that the import
   system's PathFinder (on ``sys.path``) finds the copy before the venv's editable-install finder (appended
   to ``sys.meta_path``) would find the repository; test subprocesses (``python -m trainer.cli ...``) inherit
   the variable. ``PYTHONDONTWRITEBYTECODE=1`` keeps stale bytecode of a mutated module out of later runs.
   A relative ``SDA_MVS_WEIGHTS`` (the Makefile's ``work/weights``) is made absolute first.
4. Sanity: a canary mutation of each package's ``__init__.py`` in the scratch copy must be seen, and the
   packages' files must lie in the scratch copy, when imported by a child in the scratch copy and by a
   grandchild it starts from another folder. Then one baseline run of the union of the selected
   mutations' node ids on the unmutated copy: a mutation whose tests fail already is reported BROKEN (not
   "caught"), and its mutated run is skipped.
5. Each selected mutation in turn: the file is mutated in the scratch copy, ``pytest -x -q -p
   no:cacheprovider`` runs its node ids under a wall limit (``--timeout``, the process group killed past it),
   and the file is restored. Results: ``caught`` (pytest exit 1: a test failed, the first failure named),
   ``caught (timeout)`` (a hang, counted as caught but flagged), ``caught (error N)`` (pytest could not run
   the tests, e.g. an import error: counted as caught, flagged), ``SURVIVED`` (every test passed), ``BROKEN``
   (see 4), ``NO TESTS`` (the node ids selected nothing).
6. The table (id, file, description, result, seconds, first failing test) is printed and written to
   ``--out`` (default ``work/mutation-check.md``, not committed). Exit 0 when every selected mutation is
   caught, 1 otherwise (a survivor, a broken baseline, no tests, or a failed sanity check).

``-k`` selects the mutations whose id contains the given text (repeatable; default: all).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mutations import MUTATIONS, Mutation

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "stylegen", "trainer", "pipeline", "evidence", "bench")
PYTEST_ARGS = ("-q", "-p", "no:cacheprovider")
DEFAULT_TIMEOUT_S = 300.0


class ListError(Exception):
    """The mutation list does not fit the tree (a refusal, exit 2)."""


@dataclass(frozen=True)
class Outcome:
    """One mutation's result: ``result`` as in the table, whether it counts as caught, seconds, and the
    first failing test (or a note)."""

    mutation: Mutation
    result: str
    caught: bool
    seconds: float
    detail: str


def check_list(mutations: Sequence[Mutation], root: Path) -> None:
    """ListError naming the first entry whose id repeats, whose file is missing, or whose ``old`` text does
    not occur exactly once in its file under ``root`` (or equals ``new``)."""
    seen: set[str] = set()
    for m in mutations:
        if m.id in seen:
            raise ListError(f"mutation {m.id!r}: the id is used twice")
        seen.add(m.id)
        path = root / m.file
        if not path.is_file():
            raise ListError(f"mutation {m.id!r}: {m.file} does not exist")
        count = path.read_text().count(m.old)
        if count != 1:
            raise ListError(
                f"mutation {m.id!r}: its source text occurs {count} times in {m.file} (must be exactly once); "
                "the code changed: rewrite the entry in tests/mutations.py"
            )
        if m.old == m.new:
            raise ListError(f"mutation {m.id!r}: the replacement equals the source text")
        if not m.tests:
            raise ListError(f"mutation {m.id!r}: no test node ids")
        for node in m.tests:
            if not (root / node.split("::")[0]).is_file():
                raise ListError(f"mutation {m.id!r}: test file of {node} does not exist")


def select(mutations: Sequence[Mutation], patterns: Sequence[str]) -> list[Mutation]:
    """The mutations whose id contains one of ``patterns`` (all when none given); ListError when none does."""
    chosen = [m for m in mutations if not patterns or any(p in m.id for p in patterns)]
    if not chosen:
        raise ListError(f"no mutation id contains any of {list(patterns)}")
    return chosen


def working_tree_files(root: Path) -> list[str]:
    """The tracked files present on disk and the untracked ones git does not ignore, relative to ``root``."""
    listing = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=root,
        check=True,
        capture_output=True,
    ).stdout.decode()
    return sorted({name for name in listing.split("\0") if name and (root / name).is_file()})


def make_scratch(root: Path) -> Path:
    """Copy the working tree into a new temporary folder outside ``root``; returns the folder."""
    scratch = Path(tempfile.mkdtemp(prefix="sda-mvs-mutation-"))
    if scratch.resolve().is_relative_to(root.resolve()):
        shutil.rmtree(scratch)
        raise RuntimeError(f"the temporary folder {scratch} lies inside the repository; set TMPDIR elsewhere")
    for name in working_tree_files(root):
        target = scratch / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / name, target)
    return scratch


def scratch_env(scratch: Path) -> dict[str, str]:
    """The environment of every run in the scratch copy (module doc, 3)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(scratch)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    weights = env.get("SDA_MVS_WEIGHTS", "work/weights")
    env["SDA_MVS_WEIGHTS"] = str(Path(weights).resolve() if Path(weights).is_absolute() else (REPO / weights))
    return env


CANARY = "_MUTATION_CHECK_CANARY"
IMPORT_PROBE = (
    "import importlib, sys\n"
    "for name in sys.argv[1:]:\n"
    "    module = importlib.import_module(name)\n"
    f"    print(getattr(module, {CANARY!r}, 'unmutated'), module.__file__)\n"
)


def check_imports(scratch: Path, env: dict[str, str]) -> list[str]:
    """The problems (none: empty) with what the tests would import. Each package's ``__init__.py`` in the
    scratch copy is mutated (a canary attribute, removed afterwards); a child in the scratch copy and a
    grandchild it starts from another folder (as the tests' subprocesses, which inherit the variable) must see
    the canary and the scratch copy's files."""
    child = (
        "import subprocess, sys\n"
        f"exec({IMPORT_PROBE!r})\n"
        "sys.stdout.flush()\n"
        f"subprocess.run([sys.executable, '-c', {IMPORT_PROBE!r}, *sys.argv[1:]], cwd='/', check=True)\n"
    )
    inits = {name: scratch / name / "__init__.py" for name in PACKAGES}
    originals = {name: path.read_text() for name, path in inits.items()}
    for name, path in inits.items():
        path.write_text(originals[name] + f"\n{CANARY} = {name!r}\n")
    try:
        run = subprocess.run(
            [sys.executable, "-c", child, *PACKAGES], cwd=scratch, env=env, capture_output=True, text=True, check=False
        )
    finally:
        for name, path in inits.items():
            path.write_text(originals[name])
    if run.returncode != 0:
        return [f"the import probe failed: {run.stderr.strip()}"]
    lines = [line.split(" ", 1) for line in run.stdout.splitlines()]
    expected = [*PACKAGES, *PACKAGES]
    if [canary for canary, _ in lines] != expected:
        return [f"the import probe saw the canaries {[canary for canary, _ in lines]}, expected {expected}"]
    return [
        f"{file} is not in the scratch copy {scratch}" for _, file in lines if not Path(file).is_relative_to(scratch)
    ]


def run_pytest(
    scratch: Path, env: dict[str, str], args: Sequence[str], timeout: float
) -> tuple[int | None, str, float]:
    """pytest in the scratch copy in its own process group: (exit code or None on timeout, output, seconds).
    Past ``timeout`` the whole group (the tests' subprocesses too) is killed."""
    start = time.monotonic()
    process = subprocess.Popen(
        [sys.executable, "-m", "pytest", *PYTEST_ARGS, *args],
        cwd=scratch,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        output, _ = process.communicate(timeout=timeout)
        code: int | None = process.returncode
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        output, _ = process.communicate()
        code = None
    return code, output, time.monotonic() - start


OUTCOME_LINE = re.compile(r"^(PASSED|FAILED|ERROR|SKIPPED|XFAIL|XPASS) (.+?)(?: - .*)?$", re.MULTILINE)
FAILURE_LINE = re.compile(r"^(?:FAILED|ERROR) (.+?)(?: - .*)?$", re.MULTILINE)


def pytest_outcomes(output: str) -> dict[str, str]:
    """Node id -> outcome from pytest's ``-rA`` summary lines."""
    return {node: outcome for outcome, node in OUTCOME_LINE.findall(output)}


def node_matches(selector: str, node: str) -> bool:
    """Whether collected ``node`` belongs to the node id ``selector`` (a file, a test, or a parametrisation)."""
    return node == selector or node.startswith((selector + "::", selector + "["))


def first_failure(output: str) -> str:
    """The first ``FAILED``/``ERROR`` node id of pytest's short summary, or a note."""
    match = FAILURE_LINE.search(output)
    return match.group(1) if match else "(no failing test named)"


def baseline(
    scratch: Path, env: dict[str, str], chosen: Sequence[Mutation], timeout: float
) -> tuple[dict[str, list[str]], float]:
    """One run of the union of the node ids on the unmutated copy: mutation id -> its problems (the node ids
    that fail or select nothing; absent when all pass), and the seconds it took."""
    nodes = list(dict.fromkeys(node for m in chosen for node in m.tests))
    code, output, seconds = run_pytest(scratch, env, ["-rA", *nodes], timeout * max(1, len(nodes)))
    if code is None:
        return {m.id: ["the baseline run timed out"] for m in chosen}, seconds
    outcomes = pytest_outcomes(output)
    if code not in (0, 1) or not outcomes:
        tail = "\n".join(output.strip().splitlines()[-15:])
        raise RuntimeError(f"the baseline pytest run failed (exit {code}):\n{tail}")
    problems: dict[str, list[str]] = {}
    for m in chosen:
        for selector in m.tests:
            mine = {n: o for n, o in outcomes.items() if node_matches(selector, n)}
            if not mine:
                problems.setdefault(m.id, []).append(f"{selector} selects no test")
            problems.setdefault(m.id, []).extend(n for n, o in mine.items() if o in ("FAILED", "ERROR"))
        if not problems.get(m.id):
            problems.pop(m.id, None)
    return problems, seconds


def run_mutation(scratch: Path, env: dict[str, str], m: Mutation, timeout: float) -> Outcome:
    """Apply ``m`` in the scratch copy, run its tests, restore the file."""
    path = scratch / m.file
    original = path.read_text()
    path.write_text(original.replace(m.old, m.new, 1))
    try:
        code, output, seconds = run_pytest(scratch, env, ["-x", *m.tests], timeout)
    finally:
        path.write_text(original)
    if code is None:
        return Outcome(m, "caught (timeout)", True, seconds, f"no result within {timeout:g} s")
    if code == 0:
        return Outcome(m, "SURVIVED", False, seconds, "every test passed")
    if code == 1:
        return Outcome(m, "caught", True, seconds, first_failure(output))
    if code == 5:
        return Outcome(m, "NO TESTS", False, seconds, "the node ids selected no test")
    last = output.strip().splitlines()[-1] if output.strip() else ""
    return Outcome(m, f"caught (error {code})", True, seconds, last)


def table(outcomes: Sequence[Outcome]) -> str:
    """The markdown table of the outcomes (``|`` in a cell escaped)."""
    lines = ["| id | file | bug | result | s | first failing test / note |", "|---|---|---|---|---|---|"]
    for o in outcomes:
        m = o.mutation
        cells = (m.id, m.file, m.bug, o.result, f"{o.seconds:.1f}", o.detail)
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", dest="patterns", action="append", default=[], help="run the ids containing this")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="wall limit per mutation, s")
    parser.add_argument("--out", type=Path, default=REPO / "work" / "mutation-check.md", help="results file")
    args = parser.parse_args(argv)
    start = time.monotonic()
    try:
        check_list(MUTATIONS, REPO)
        chosen = select(MUTATIONS, args.patterns)
    except ListError as error:
        print(f"mutation-check: {error}", file=sys.stderr)
        return 2
    command = " ".join(["python", "tests/mutation_check.py", *(sys.argv[1:] if argv is None else argv)])
    scratch = make_scratch(REPO)
    try:
        env = scratch_env(scratch)
        import_problems = check_imports(scratch, env)
        if import_problems:
            print("mutation-check: the tests would not run the scratch copy:", *import_problems, sep="\n  ")
            return 1
        print(f"scratch copy {scratch}: {', '.join(PACKAGES)} import from it, canaries seen (child and grandchild)")
        broken, base_seconds = baseline(scratch, env, chosen, args.timeout)
        print(f"baseline on the unmutated copy: {len(chosen) - len(broken)}/{len(chosen)} clean ({base_seconds:.0f} s)")
        outcomes = []
        for m in chosen:
            if m.id in broken:
                outcome = Outcome(m, "BROKEN", False, 0.0, "fails unmutated: " + ", ".join(broken[m.id]))
            else:
                outcome = run_mutation(scratch, env, m, args.timeout)
            print(f"{outcome.result:18} {outcome.seconds:6.1f} s  {m.id}: {outcome.detail}", flush=True)
            outcomes.append(outcome)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    caught = sum(o.caught for o in outcomes)
    wall = time.monotonic() - start
    summary = (
        f"{caught}/{len(outcomes)} mutations caught; {len(outcomes) - caught} not; {wall:.0f} s wall "
        f"(baseline {base_seconds:.0f} s); command: `{command}`"
    )
    report = f"# Mutation check\n\n{summary}\n\n{table(outcomes)}\n"
    print("\n" + table(outcomes) + "\n\n" + summary)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report)
    print(f"written to {args.out}")
    return 0 if caught == len(outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
