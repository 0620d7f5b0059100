"""One pipeline stage run and measured: ``python -m bench.stage_meter LOG.jsonl PROGRAM [ARGS...]``.

Runs ``PROGRAM ARGS`` (e.g. ``python -m stylegen.cli fit-ae ...``) as a child process, waits for it and
appends one JSON line to ``LOG.jsonl``: {"program" (PROGRAM's name, or MODULE for ``PYTHON -m MODULE``),
"command" (the subcommand: the next word), "args" (the words after "program"), "seconds" (wall clock),
"cpu_seconds" (user + system of the child and everything it started), "peak_rss_mb" (the largest resident set
of the child or of any process it started and waited for: Linux's ru_maxrss of RUSAGE_CHILDREN, so the peak of
the biggest process, not the sum of concurrent ones), "returncode"}. Exits with the child's return code.
`make paper-check` runs the real `make all` chain (pipeline.chain) with this as the launcher of every command,
so that it is measured stage by stage without a second definition of the chain.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from common.runtime.environment import prefer_huge_pages


def run_and_measure(log: Path, command: list[str]) -> int:
    """Run ``command``, append its record to ``log`` (module doc), return its exit code."""
    start = time.perf_counter()
    returncode = subprocess.call(command)
    seconds = time.perf_counter() - start
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    program, *args = command[2:] if command[1:2] == ["-m"] else [Path(command[0]).name, *command[1:]]
    record = {
        "program": program,
        "command": args[0] if args else "",
        "args": args,
        "seconds": round(seconds, 2),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),  # ru_maxrss is in KiB on Linux
        "returncode": returncode,
    }
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(json.dumps(record) + "\n")
    return returncode


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    if len(sys.argv) < 3:
        sys.exit("usage: python -m bench.stage_meter LOG.jsonl PROGRAM [ARGS...]")
    sys.exit(run_and_measure(Path(sys.argv[1]), sys.argv[2:]))


if __name__ == "__main__":
    main()
