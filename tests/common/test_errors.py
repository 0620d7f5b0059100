"""DataError and OutputError survive pickling (they cross process boundaries: render workers, rank 0's
refusal handed to every rank) with their message and every field."""

from __future__ import annotations

import errno
import pickle
from pathlib import Path

from common.errors import DataError, OutputError


def test_data_error_pickles_with_path_line_and_reason():
    error = pickle.loads(pickle.dumps(DataError("scans/pair.txt", "expected 10 sources, got 3", line=7)))
    assert type(error) is DataError
    assert (error.path, error.line, error.reason) == (Path("scans/pair.txt"), 7, "expected 10 sources, got 3")
    assert str(error) == "scans/pair.txt:7: expected 10 sources, got 3"


def test_data_error_without_path_pickles():
    error = pickle.loads(pickle.dumps(DataError(None, "no scenes")))
    assert (error.path, error.line, str(error)) == (None, None, "no scenes")


def test_output_error_pickles_with_errno():
    original = OutputError.from_os_error("out/a.png", OSError(errno.ENOSPC, "No space left on device"))
    error = pickle.loads(pickle.dumps(original))
    assert type(error) is OutputError
    assert (error.path, error.errno, str(error)) == (Path("out/a.png"), errno.ENOSPC, str(original))
    assert str(error) == "no space left on device while writing out/a.png"
