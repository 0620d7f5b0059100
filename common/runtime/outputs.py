"""Output locations, checked before work starts, and the lock that keeps a second writer out of them.

- :func:`check_output_dir` / :func:`check_output_file`: a file where a folder is wanted (or the reverse), a
  parent that cannot be created, a read-only location; each an :class:`~common.errors.OutputError` naming
  the path. Writability is probed by creating (and removing) a hidden file in the nearest existing folder,
  since root ignores permission bits and only a real write sees a read-only mount.
- :func:`lock_output_dir` / :func:`lock_output_file`: an exclusive, non-blocking ``fcntl.flock`` on a hidden
  lock file (``.sda-mvs.lock`` inside a folder output, ``.<name>.lock`` beside a file output). The OS
  releases it when the process ends, however it ends (SIGKILL included); forked DataLoader workers share it.
  The holder writes its pid into the file, so a refused second writer is told whom it waits for. Lock files
  are left in place: removing one while another process waits on it would let two writers in.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from common.errors import OutputError

LOCK_NAME = ".sda-mvs.lock"


def _nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (``exists`` is False below a file, too)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _check_can_create(target: Path, folder: Path) -> None:
    """OutputError unless ``folder`` exists as a writable folder or can be created (for ``target``)."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputError(target, f"cannot create {folder}: {base} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".sda-mvs-probe-", dir=base)
    except OSError as e:
        reason = (e.strerror or str(e)).lower()
        raise OutputError(target, f"cannot write to {target}: {reason} ({base})", e.errno) from None
    os.close(fd)
    os.unlink(probe)


def check_output_dir(path: str | Path) -> Path:
    """Check that ``path`` is, or can be created as, a folder this process can write into; returns it.

    Creates nothing that stays. Raises OutputError: a file is in the way, a parent is a file, or the
    location is read-only / not writable."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(path, f"{path} is a file, but an output folder is wanted there")
    _check_can_create(path, path)
    return path


def check_output_file(path: str | Path) -> Path:
    """Check that ``path`` can be written as a file (through a temp file + rename in its folder); returns it.

    Raises OutputError: a folder is in the way, a parent is a file, or the folder is read-only."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(path, f"{path} is a folder, but an output file is wanted there")
    _check_can_create(path, path.parent)
    return path


@contextlib.contextmanager
def _hold(lock_path: Path, owner: Path, what: str) -> Iterator[None]:
    try:
        lock_path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise OutputError.from_os_error(lock_path, e, "locking") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise OutputError(
                owner,
                f"{owner} is in use: another process (pid {holder}) is writing {what}; wait for it to end or "
                "choose another output",
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def lock_output_dir(folder: str | Path) -> contextlib.AbstractContextManager[None]:
    """``with lock_output_dir(out):`` hold the exclusive lock of output folder ``out`` (created if need be).

    Raises OutputError naming the folder and the holder's pid when another process holds it."""
    folder = Path(folder)
    return _hold(folder / LOCK_NAME, folder, "into it")


def lock_output_file(path: str | Path) -> contextlib.AbstractContextManager[None]:
    """``with lock_output_file(out):`` hold the exclusive lock of output file ``out`` (``.<name>.lock``
    beside it). Raises OutputError naming the file and the holder's pid when another process holds it."""
    path = Path(path)
    return _hold(path.with_name(f".{path.name}.lock"), path, "it")
