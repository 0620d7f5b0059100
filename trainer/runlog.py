"""A run's log: ``log.jsonl`` (one JSON object per step, written by rank 0 and flushed at once) and
optional TensorBoard events (``tensorboard/``, scalars "train/<key>").

Record keys: "step" (1-based global step), "epoch" (0-based), "lr", each trained term (mean over the
global batch; null when not finite), "total", "grad_norm", "seconds" (the step's wall time with its data
loading, checkpoint writes excluded), "skipped" (no update: a term or the gradient norm was not finite).
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
from typing import Any

from common.data.io import write_text_atomic
from common.errors import OutputError

LOG_NAME = "log.jsonl"


class RunLog:
    """log.jsonl (one JSON object per step) and optional TensorBoard events, written by rank 0 only.

    On opening, entries after ``keep_until_step`` (a resumed run's checkpoint) and a torn last line are
    dropped, so a resumed run's log equals an uninterrupted one's (except the "seconds" timings)."""

    def __init__(self, run_dir: Path, keep_until_step: int, enabled: bool, tensorboard: bool) -> None:
        self.enabled = enabled
        self.file = None
        self.events = None
        if not enabled:
            return
        path = run_dir / LOG_NAME
        kept = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line torn by a kill: nothing after it was complete
                if record["step"] <= keep_until_step:
                    kept.append(line)
        write_text_atomic(path, "".join(line + "\n" for line in kept))
        self.file = open(path, "a")  # noqa: SIM115 (kept open for the run, closed by close())
        if tensorboard:
            self.events = tensorboard_writer(run_dir / "tensorboard", keep_until_step + 1)

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        try:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()
        except OSError as e:
            raise OutputError.from_os_error(self.file.name, e) from None
        if self.events is not None:
            for key, value in record.items():
                if isinstance(value, float) and key != "seconds":
                    self.events.add_scalar(f"train/{key}", value, record["step"])

    def close(self) -> None:
        if self.file is not None:
            with contextlib.suppress(OSError):  # a full disk was reported by write()
                self.file.close()
        if self.events is not None:
            self.events.close()


def tensorboard_writer(log_dir: Path, purge_step: int):
    """A TensorBoard SummaryWriter when tensorboard is installed (an optional dependency), else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(log_dir), purge_step=purge_step)


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN/inf: non-finite values are logged as null (the record's "skipped" says why)."""
    return value if math.isfinite(value) else None
