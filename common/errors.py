"""The one error type for bad input: it names the file, the line (when there is one) and what was expected."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import typer


class DataError(Exception):
    """Malformed or inconsistent input data.

    The message reads ``<path>:<line>: <what is wrong>`` (or ``<path>: ...`` when no line applies), so a
    user can open the file and fix it.
    """

    def __init__(self, path: str | Path | None, message: str, line: int | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.line = line
        self.reason = message
        where = "" if path is None else f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(f"{where}{message}")


@contextlib.contextmanager
def refuse_bad_input(exit_code: int = 1) -> Iterator[None]:
    """For a command-line command: bad input (DataError naming the file, ValueError for an option) ends it
    with "error: <message>" on stderr and ``exit_code``, no traceback."""
    try:
        yield
    except (DataError, ValueError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(exit_code) from None
