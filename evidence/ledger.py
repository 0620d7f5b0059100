"""Skip-when-complete subprocess steps: a ledger file (JSON) records every step that finished, with its
command line and wall time, so an interrupted `make evidence` resumes where it stopped.

A step is skipped when the ledger holds it with the same command line and its product exists. A step
recorded with another command line is refused (the folder was made with other settings): the error names
the ledger file. The ledger is rewritten atomically after each step; a step's output goes to
``logs/NAME.log`` beside the ledger.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from common.data.io import write_text_atomic
from common.errors import DataError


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

    def is_done(self, name: str, argv: Sequence[str], product: Path) -> bool:
        """Whether ``name`` finished with this command line and ``product`` exists. Raises DataError when it
        finished with another command line."""
        entry = self.steps.get(name)
        if entry is None:
            return False
        if entry.get("argv") != list(argv):
            raise DataError(
                self.path,
                f"step {name!r} was made with another command line ({' '.join(entry.get('argv', []))}); "
                "remove this folder (or the step's entry) to make it again, or choose another --out",
            )
        return product.exists()

    def wall(self, name: str) -> float:
        """Seconds the recorded step took (in the attempt that finished it)."""
        return float(self.steps[name]["wall_s"])

    def run(
        self, name: str, argv: Sequence[str], product: Path, env: Mapping[str, str] | None = None, echo: bool = True
    ) -> float:
        """Run ``argv`` (in ``env``, default this process's) unless done (see :meth:`is_done`); returns its wall
        seconds as recorded (to the millisecond; the same figure when the step is skipped later). The product
        must exist afterwards. Raises StepFailed on a non-zero exit. ``env`` is not part of what is compared,
        though its thread count can change a step's round-off (fit-ae's, fit-spn's: results.md records it)."""
        if self.is_done(name, argv, product):
            return self.wall(name)
        log = self.path.parent / "logs" / f"{name}.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        if echo:
            print(f"{self.label}: {name} ...", flush=True)
        started, start = time.time(), time.perf_counter()
        with log.open("w") as out:
            code = subprocess.call(list(argv), stdout=out, stderr=subprocess.STDOUT, env=env)
        wall = time.perf_counter() - start
        if code != 0:
            tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-15:])
            raise StepFailed(f"{name} failed (exit {code}); log {log}:\n{tail}")
        if not product.exists():
            raise StepFailed(f"{name} exited 0 but did not write {product}; log {log}")
        self.steps[name] = {"argv": list(argv), "started": round(started, 3), "wall_s": round(wall, 3)}
        write_text_atomic(self.path, json.dumps(self.steps, indent=1) + "\n")
        if echo:
            print(f"{self.label}: {name} done in {wall:.0f} s", flush=True)
        return self.wall(name)
