"""The one error type for bad input: it names the file, the line (when there is one) and what was expected."""

from __future__ import annotations

from pathlib import Path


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
