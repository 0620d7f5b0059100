"""Skip-when-complete subprocess steps: a ledger file (JSON) records every step that finished, with its
command line and wall time, so an interrupted chain (`make all`, `make evidence`) resumes where it stopped.

A step is skipped when the ledger holds it with the same command line, its product exists and the files it
depends on besides its command line (:attr:`Step.depends`: the profile it reads, the earlier products and
pretrained files it takes) have the sha256 recorded when it finished. A step recorded with another command
line is refused (the folder was made with other settings): the error names the ledger file. A step whose files changed runs again, and its command decides:
each skips its own output when its settings are unchanged and refuses or replaces it otherwise. Entries
written before the files were recorded (no ``depends``) are taken as they are. The ledger is rewritten
atomically after each step; a step's output goes to ``logs/NAME.log`` beside the ledger (its standard error
only, when the step keeps its standard output in a file of its own: :attr:`Step.stdout`).
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

from common.data.io import write_text_atomic
from common.errors import DataError
from common.runtime.hashing import file_sha256


class Step(NamedTuple):
    """One subprocess step: its ledger name, command line and the product whose existence marks it done.
    ``stdout``: a file the command's standard output is written to (atomically, once it has succeeded), for a
    command whose output is a result (`trainer evaluate`'s table, `fitting_size`'s size). ``depends``: files
    the result depends on that the command line only names or does not name (a profile, an earlier step's
    product, the default weights), compared by sha256; their names must differ (the ledger keys them by name)."""

    name: str
    argv: list[str]
    product: Path
    stdout: Path | None = None
    depends: tuple[Path, ...] = ()


class StepFailed(RuntimeError):
    """A step's command exited non-zero; the message holds its log's last lines."""


class Ledger:
    """Completed steps of one folder, kept in ``path`` (``{name: {"argv": [...], "started": Unix time,
    "wall_s": float}}``); ``label`` names the folder in progress lines."""

    def __init__(self, path: Path, label: str) -> None:
        self.path = Path(path)
        self.label = label
        self.steps: dict[str, dict] = {}
        if self.path.is_file():
            try:
                self.steps = json.loads(self.path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise DataError(self.path, f"unreadable step ledger: {e}; remove it to run its steps again") from None
            if not isinstance(self.steps, dict):
                raise DataError(self.path, "not a step ledger (expected a JSON object)")

    def log(self, name: str) -> Path:
        """Where the output of step ``name`` goes."""
        return self.path.parent / "logs" / f"{name}.log"

    def is_done(self, step: Step) -> bool:
        """Whether ``step`` finished with this command line, its product exists and its :attr:`Step.depends`
        files are as they were then. Raises DataError when it finished with another command line."""
        entry = self.steps.get(step.name)
        if entry is None:
            return False
        if entry.get("argv") != list(step.argv):
            raise DataError(
                self.path,
                f"step {step.name!r} was made with another command line ({' '.join(entry.get('argv', []))}); "
                "remove this folder (or the step's entry) to make it again, or choose another output folder",
            )
        recorded = entry.get("depends")
        return step.product.exists() and (recorded is None or recorded == _digests(step))

    def wall(self, name: str) -> float:
        """Seconds the recorded step took (in the attempt that finished it)."""
        return float(self.steps[name]["wall_s"])

    def run(self, step: Step, env: Mapping[str, str] | None = None, echo: bool = True) -> float:
        """Run ``step.argv`` (in ``env``, default this process's) unless done (see :meth:`is_done`); returns its
        wall seconds as recorded (to the millisecond; the same figure when the step is skipped later). The
        product must exist afterwards. Raises StepFailed on a non-zero exit. ``env`` is not part of what is
        compared, though its thread count can change a step's round-off (fit-ae's, fit-spn's: results.md
        records it)."""
        if self.is_done(step):
            return self.wall(step.name)
        return self._execute(step, env, echo)

    def _execute(self, step: Step, env: Mapping[str, str] | None, echo: bool) -> float:
        """:meth:`run` past its completeness check (which hashes the step's :attr:`Step.depends`)."""
        log = self.log(step.name)
        log.parent.mkdir(parents=True, exist_ok=True)
        if echo:
            print(f"{self.label}: {step.name} ...", flush=True)
        started, start = time.time(), time.perf_counter()
        with log.open("w") as out:
            if step.stdout is None:
                code = subprocess.call(list(step.argv), stdout=out, stderr=subprocess.STDOUT, env=env)
            else:
                kept = step.stdout.with_name(f".{step.stdout.name}.tmp")
                with kept.open("w") as stdout:
                    code = subprocess.call(list(step.argv), stdout=stdout, stderr=out, env=env)
        wall = time.perf_counter() - start
        if code != 0:
            tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-15:])
            raise StepFailed(f"{step.name} failed (exit {code}); log {log}:\n{tail}")
        if step.stdout is not None:
            kept.replace(step.stdout)
        if not step.product.exists():
            raise StepFailed(f"{step.name} exited 0 but did not write {step.product}; log {log}")
        self.steps[step.name] = {"argv": list(step.argv), "depends": _digests(step), "started": round(started, 3),
                                 "wall_s": round(wall, 3)}  # fmt: skip
        write_text_atomic(self.path, json.dumps(self.steps, indent=1) + "\n")
        if echo:
            print(f"{self.label}: {step.name} done in {wall:.0f} s", flush=True)
        return self.wall(step.name)

    def run_all(self, steps: Sequence[Step], env: Mapping[str, str] | None = None) -> None:
        """Run ``steps`` in order (:meth:`run`) with a progress line each: skipped when complete, else where its
        log goes and, once it has finished, its wall time. The first failure stops the chain (StepFailed;
        DataError for a step recorded with another command line)."""
        for index, step in enumerate(steps, start=1):
            head = f"{self.label} [{index}/{len(steps)}] {step.name}"
            if self.is_done(step):
                print(f"{head}: complete, skipped", flush=True)
                continue
            print(f"{head}: running (log {self.log(step.name)})", flush=True)
            print(f"{head}: done in {self._execute(step, env, echo=False):.0f} s", flush=True)


def _digests(step: Step) -> dict[str, str]:
    """sha256 of each of ``step``'s :attr:`Step.depends` files, by file name (the same wherever the repository
    lies)."""
    return {path.name: file_sha256(path) for path in step.depends}
