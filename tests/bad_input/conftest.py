"""Small tmpfs mounts the fault tests make themselves: a full disk (``size=64k``) and a read-only location;
the CLI probe's shared inputs; the probe's count ("N cases tried, M handled") in the terminal summary.

Mounting needs root in a mount-capable environment; where it is refused, the tests that need it skip and
say why. A case is one test of this folder (one malformed input or fault, by parameter)."""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.bad_input.cli_runs import Probe, make_probe


@pytest.fixture
def mount_tmpfs(tmp_path: Path) -> Iterator[Callable[..., Path]]:
    """``mount_tmpfs(size="64k", read_only=False)`` -> a fresh tmpfs folder, unmounted at teardown."""
    mounted: list[Path] = []

    def mount(size: str = "64k", read_only: bool = False) -> Path:
        where = tmp_path / f"tmpfs{len(mounted)}"
        where.mkdir()
        options = f"size={size}" + (",ro" if read_only else "")
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root and mount rights): {done.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in reversed(mounted):
        subprocess.run(["umount", str(where)], check=True)


@pytest.fixture(scope="session")
def probe(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Probe]:
    """The CLI probe's shared inputs (cli_runs.Probe), built once; cases break copies, never these."""
    yield from make_probe(synth_root, tmp_path_factory.mktemp("probe"))


_OUTCOMES: dict[str, str] = {}


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Record each case's outcome: failed if any phase failed, skipped if skipped, else passed."""
    if not report.nodeid.startswith(f"{Path(__file__).parent.parent.name}/{Path(__file__).parent.name}/"):
        return
    if report.failed or (report.skipped and _OUTCOMES.get(report.nodeid) != "failed"):
        _OUTCOMES[report.nodeid] = report.outcome
    elif report.when == "call":
        _OUTCOMES.setdefault(report.nodeid, "passed")


def pytest_terminal_summary(terminalreporter) -> None:
    if _OUTCOMES:
        handled = sum(outcome == "passed" for outcome in _OUTCOMES.values())
        skipped = sum(outcome == "skipped" for outcome in _OUTCOMES.values())
        terminalreporter.write_line(
            f"bad-input probe: {len(_OUTCOMES)} cases tried, {handled} handled ({skipped} skipped)"
        )
