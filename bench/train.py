"""``make bench-train``: per image size, the supervised step (bench.train_step), the semi-supervised step
(bench.train_semi) and their ratio, each with its process's peak RSS.

Run: ``.venv/bin/python -m bench.train [--sizes 160x128,640x512] [--threads N] [--device cpu]``.
Each benchmark runs in its own child process (peak RSS is per process); this prints their lines and then one
summary line per size. The load average before each run is printed with it: on a shared machine other
processes slow the runs down, so compare figures taken under similar load (or with ``--threads 1``).
Goals (issue 11, 2-core CPU): supervised at most 0.5 s (160x128) and 5.7 s (640x512); semi-supervised at
most 1.5 supervised steps.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys

from common.runtime.environment import prefer_huge_pages

STEP_LINE = re.compile(r"median (?P<median>[\d.]+) s, best (?P<best>[\d.]+) s.*peak RSS (?P<rss>[\d.]+) GB")
# The summary line of one size (summary_line), as bench.speed_report reads it back.
SUMMARY_LINE = re.compile(
    r"^(?P<size>\d+x\d+): supervised (?P<supervised>[\d.]+) s \(best (?P<supervised_best>[\d.]+), "
    r"(?P<supervised_rss>[\d.]+) GB\), semi-supervised (?P<semi>[\d.]+) s \(best (?P<semi_best>[\d.]+), "
    r"(?P<semi_rss>[\d.]+) GB\), ratio (?P<ratio>[\d.]+) \(best (?P<ratio_best>[\d.]+)\)$",
    re.MULTILINE,
)


def run_bench(module: str, size: str, extra: list[str]) -> dict[str, float]:
    """Run ``python -m module --size size *extra`` in a child process, echo its output, parse its step line."""
    print(f"== {module} --size {size} (load average {os.getloadavg()[0]:.1f})", flush=True)
    done = subprocess.run(
        [sys.executable, "-m", module, "--size", size, *extra], check=True, capture_output=True, text=True
    )
    print(done.stdout, end="", flush=True)
    match = STEP_LINE.search(done.stdout)
    if match is None:
        raise RuntimeError(f"{module} printed no step line:\n{done.stdout}{done.stderr}")
    return {key: float(value) for key, value in match.groupdict().items()}


def summary_line(size: str, supervised: dict[str, float], semi: dict[str, float]) -> str:
    """One size's figures (each step's ``median``, ``best`` seconds and ``rss`` GB) and their ratio."""
    return (
        f"{size}: supervised {supervised['median']:.3f} s (best {supervised['best']:.3f}, {supervised['rss']:.2f} GB),"
        f" semi-supervised {semi['median']:.3f} s (best {semi['best']:.3f}, {semi['rss']:.2f} GB),"
        f" ratio {semi['median'] / supervised['median']:.2f} (best {semi['best'] / supervised['best']:.2f})"
    )


def main() -> None:
    prefer_huge_pages()  # before this process makes a tensor: see common.runtime.environment
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="160x128,640x512", help="comma-separated WIDTHxHEIGHT")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's)")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    args = parser.parse_args()
    extra = [] if args.device is None else ["--device", args.device]
    if args.threads is not None:
        extra += ["--threads", str(args.threads)]
    rows = []
    for size in args.sizes.split(","):
        supervised = run_bench("bench.train_step", size, extra)
        semi = run_bench("bench.train_semi", size, extra)
        rows.append((size, supervised, semi))
    for size, supervised, semi in rows:
        print(summary_line(size, supervised, semi))


if __name__ == "__main__":
    main()
