"""bench.stage_meter: a real child process measured (its exit code passed on, its wall time and peak memory
recorded), against what the child itself did."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

CHILD = "import sys, time; block = bytearray(300 * 2**20); block[::4096] = b'x' * len(block[::4096]); " \
    "time.sleep(0.3); sys.exit(3)"  # fmt: skip


def test_a_stage_is_recorded_with_its_exit_code_wall_time_and_peak_memory(tmp_path: Path) -> None:
    log = tmp_path / "stages.jsonl"
    for _ in range(2):
        done = subprocess.run([sys.executable, "-m", "bench.stage_meter", str(log), sys.executable, "-c", CHILD])
        assert done.returncode == 3  # the child's
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(records) == 2  # appended, one line a run
    for record in records:
        assert record["program"] == Path(sys.executable).name and record["command"] == "-c"
        assert record["returncode"] == 3 and record["seconds"] >= 0.3
        assert 300 <= record["peak_rss_mb"] < 600  # the child's 300 MiB block, touched page by page


def test_a_python_module_is_recorded_by_its_name_and_subcommand(tmp_path: Path) -> None:
    """``PYTHON -m MODULE SUB ...`` (how pipeline.chain runs every stage): program MODULE, command SUB."""
    log = tmp_path / "stages.jsonl"
    done = subprocess.run(
        [sys.executable, "-m", "bench.stage_meter", str(log), sys.executable, "-m", "json.tool", "-h"]
    )
    assert done.returncode == 0
    record = json.loads(log.read_text())
    assert (record["program"], record["command"], record["args"]) == ("json.tool", "-h", ["-h"])
