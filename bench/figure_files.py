"""What the figure-drawing report commands of bench/ share: saving a matplotlib figure atomically, and the
command line "FOLDER... --png PNG --table MD" that draws one figure and one markdown table from run folders."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (the backend is chosen first)

from common.data.io import atomic_path  # noqa: E402


def save_png(figure: plt.Figure, path: Path, dpi: int = 100) -> None:
    """Write ``figure`` to ``path`` (PNG) through a temporary file, then close it."""
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=dpi, format="png")
    plt.close(figure)


def folders_report_main(
    doc: str, report: Callable[[list[Path], Path, Path], None], folders_help: str, png: Path, table: Path
) -> None:
    """Parse "FOLDER... [--png PNG] [--table MD]" (``doc``'s first line as the description) and call
    ``report(folders, png, table)``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help=folders_help)
    parser.add_argument("--png", type=Path, default=png)
    parser.add_argument("--table", type=Path, default=table)
    args = parser.parse_args()
    report(args.folders, args.png, args.table)
