"""What every benchmark measures the same way: repeated timed calls and the training-step report line."""

from __future__ import annotations

import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class Timing:
    """Seconds of each timed run: wall clock and process CPU time (all threads), plus the last run's result.

    On a CPU shared with other jobs the wall time swings 2-3x; CPU time / threads stays close to the wall time
    the run would take alone (OpenMP threads spin while they wait, so waits are counted too)."""

    walls: list[float]
    cpus: list[float]
    result: Any = None

    @property
    def median(self) -> float:
        return statistics.median(self.walls)

    @property
    def best(self) -> float:
        return min(self.walls)

    @property
    def cpu_median(self) -> float:
        return statistics.median(self.cpus)


def timed(fn: Callable[[], Any], repeats: int, device: torch.device | None = None, warmup: int = 0) -> Timing:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times timed; on CUDA the device is synchronised
    around each timed call."""
    for _ in range(warmup):
        fn()
    cuda = device is not None and device.type == "cuda"
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        if cuda:
            torch.cuda.synchronize(device)
        start, cpu = time.perf_counter(), time.process_time()
        result = fn()
        if cuda:
            torch.cuda.synchronize(device)
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    return Timing(walls, cpus, result)


def precision_label(amp: str) -> str:
    """The report lines' note of an ``--amp`` setting: nothing for float32, " (amp bf16)" otherwise."""
    return "" if amp == "none" else f" (amp {amp})"


def report_steps(what: str, size: tuple[int, int], device: torch.device, timing: Timing, warmup: int) -> None:
    """Print a training benchmark's line: median, best and worst seconds per step, peak RSS of the process
    (``ru_maxrss``, so one size per process) and, on CUDA, the peak allocated memory."""
    width, height = size
    peak_rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is in KiB on Linux
    print(
        f"{what} {width}x{height} on {device} (torch {torch.__version__}, {torch.get_num_threads()} threads):"
        f" median {timing.median:.3f} s, best {timing.best:.3f} s, worst {max(timing.walls):.3f} s"
        f" over {len(timing.walls)} steps after {warmup} warm-up; peak RSS {peak_rss_gb:.2f} GB"
    )
    if device.type == "cuda":
        print(f"peak CUDA memory allocated {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GB")
