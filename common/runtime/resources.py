"""Up-front memory estimates: refuse a run whose buffers cannot fit before anything is allocated or written.

Available memory is the smallest of /proc/meminfo's MemAvailable (else ``os.sysconf`` free pages) and the
cgroup's limit minus its usage (v2 ``memory.max``/``memory.current``, v1 ``memory.limit_in_bytes``/
``memory.usage_in_bytes``), since a container is killed at its cgroup limit, not at the machine's.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

_CGROUP = Path("/sys/fs/cgroup")


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # "max": no limit


def available_memory_bytes() -> int:
    """Bytes this process can still allocate (see the module docstring)."""
    candidates = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                candidates.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    if not candidates:
        candidates.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    for limit_name, usage_name in (
        ("memory.max", "memory.current"),
        ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes"),
    ):
        limit, usage = _read_int(_CGROUP / limit_name), _read_int(_CGROUP / usage_name)
        if limit is not None and usage is not None and limit < 1 << 60:  # v1 says "no limit" with ~2**63
            candidates.append(max(limit - usage, 0))
    return min(candidates)


def image_buffer_bytes(
    width: int, height: int, views: int = 1, channels: int = 3, dtype: np.dtype | type = np.float32, copies: int = 1
) -> int:
    """Bytes of ``copies`` buffers of ``views`` images of ``width`` x ``height`` x ``channels`` ``dtype``."""
    if min(width, height, views, channels, copies) < 1:
        raise ValueError(f"sizes must be positive, got {width}x{height}, {views} views, {channels} channels")
    return width * height * views * channels * copies * np.dtype(dtype).itemsize


def check_memory(needed: int, what: str, available: int | None = None, fraction: float = 0.8) -> None:
    """ValueError (an option problem, so the CLIs report it as one) when ``needed`` bytes exceed ``fraction``
    of ``available`` (default: :func:`available_memory_bytes`). ``what`` says what needs them, e.g.
    "--size 320000x320000 with 3 views"."""
    available = available_memory_bytes() if available is None else available
    if needed > fraction * available:
        raise ValueError(
            f"{what} needs about {_gib(needed)} of memory, but only {_gib(available)} is available; "
            "choose a smaller size or fewer views"
        )


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**28 else f"{n / 2**20:.1f} MiB"
