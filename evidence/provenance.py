"""Where a generated page's figures come from: the machine, the code, the date and the command. One record per
producing command, kept in its JSON (evidence's results.json, bench's NAME.json) and drawn as the provenance
block of docs/results/{evidence,speed,demo}.md and of the paper-check reports.

No torch import: the version is read from the installed package's metadata unless torch is already loaded.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
UNKNOWN = "unknown"


def cpu_model() -> str:
    """The first ``model name`` of /proc/cpuinfo (Linux); else platform.processor(), else "unknown"."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or UNKNOWN


def torch_version() -> str:
    """torch.__version__ when torch is imported, else the installed distribution's version."""
    if "torch" in sys.modules:
        return str(sys.modules["torch"].__version__)
    try:
        return metadata.version("torch")
    except metadata.PackageNotFoundError:
        return "not installed"


def git_state(repo: Path = REPO) -> tuple[str, bool | None]:
    """(HEAD's full hash, whether a tracked file differs from it); ("unknown", None) outside a git checkout."""

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=False)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return UNKNOWN, None
        status = git("status", "--porcelain", "--untracked-files=no")
    except OSError:  # no git
        return UNKNOWN, None
    return head.stdout.strip(), bool(status.stdout.strip()) if status.returncode == 0 else None


def collect(command: str, repo: Path = REPO) -> dict[str, Any]:
    """The provenance record of a command (``command``: its command line as a user would type it)."""
    commit, dirty = git_state(repo)
    return {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": command,
        "commit": commit,
        "dirty": dirty,
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch_version(),
        "load_average": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }


def commit_text(record: Mapping[str, Any]) -> str:
    """The commit as ``git describe --always --dirty`` spells it: the short hash, ``-dirty`` when modified."""
    commit = record.get("commit") or UNKNOWN
    return commit[:7] + ("-dirty" if record.get("dirty") else "") if commit != UNKNOWN else UNKNOWN


def machine_text(record: Mapping[str, Any]) -> str:
    """One line: CPU model, cores, platform, Python and torch versions."""
    return (
        f"{record.get('cpu', UNKNOWN)}, {record.get('cores', '?')} cores, {record.get('platform', UNKNOWN)}, "
        f"Python {record.get('python', UNKNOWN)}, torch {record.get('torch', UNKNOWN)}"
    )


def provenance_lines(record: Mapping[str, Any], extra: Mapping[str, str] | None = None) -> list[str]:
    """The provenance block (Markdown bullets): machine, code, date, command, then ``extra`` items in order."""
    dirty = record.get("dirty")
    state = {True: "with uncommitted changes to tracked files", False: "clean", None: "state unknown"}[dirty]
    load = record.get("load_average")
    lines = [
        f"- machine: {machine_text(record)}" + (f"; load average {load} at the start" if load is not None else ""),
        f"- code: commit {record.get('commit', UNKNOWN)} ({state})",
        f"- date: {record.get('date', UNKNOWN)}",
        f"- command: `{record.get('command', UNKNOWN)}`",
    ]
    return lines + [f"- {key}: {value}" for key, value in (extra or {}).items()]
