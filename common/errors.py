"""The two error types a command ends with cleanly: bad input (:class:`DataError`) and an output that cannot
be written (:class:`OutputError`). Both name the file, so a user can act on the message alone."""

from __future__ import annotations

import contextlib
import os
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

    def __reduce__(self) -> tuple[type[DataError], tuple[Path | None, str, int | None]]:
        """Pickled as its constructor's arguments (the default would call it with the message alone), so it
        crosses process boundaries (multiprocessing, ``broadcast_object_list``) intact."""
        return (type(self), (self.path, self.reason, self.line))


class OutputError(Exception):
    """An output that cannot be written: disk full, read-only location, a file or folder in the way, an
    output folder locked by another process.

    Not a :class:`DataError` on purpose: code that drops bad *input* under ``SDA_MVS_SKIP_BAD`` catches
    DataError and must never swallow a failed write. ``errno`` is the OS error number when an OSError
    caused it (``errno.ENOSPC`` for a full disk), else None. The message reads ``<what is wrong>`` with the
    path in it, e.g. ``no space left on device while writing out/images/00000001.png``.
    """

    def __init__(self, path: str | Path, message: str, errno: int | None = None) -> None:
        self.path = Path(path)
        self.reason = message
        self.errno = errno
        super().__init__(message)

    def __reduce__(self) -> tuple[type[OutputError], tuple[Path, str, int | None]]:
        """Pickled as its constructor's arguments, like :class:`DataError`."""
        return (type(self), (self.path, self.reason, self.errno))

    @classmethod
    def from_os_error(cls, path: str | Path, error: OSError, doing: str = "writing") -> OutputError:
        """``<strerror> while <doing> <path>``: ENOSPC reads "no space left on device while writing X"."""
        what = (error.strerror or os.strerror(error.errno or 0) or str(error)).lower()
        return cls(path, f"{what} while {doing} {path}", error.errno)


@contextlib.contextmanager
def refuse_bad_input(exit_code: int = 1) -> Iterator[None]:
    """For a command-line command: bad input (DataError naming the file, ValueError for an option) and an
    output that cannot be written (OutputError) end it with "error: <message>" on stderr and ``exit_code``,
    no traceback."""
    try:
        yield
    except (DataError, OutputError, ValueError) as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(exit_code) from None
