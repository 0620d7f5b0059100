"""What the figure-drawing report commands of bench/ share: the command line "FOLDER... --png PNG --table MD"
that draws one figure and one markdown table from run folders (the PNG written by
:func:`evidence.plots.save_png`)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path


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
