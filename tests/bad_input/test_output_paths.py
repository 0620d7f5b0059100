"""Output paths checked before work starts, and the run lock: real files, a real read-only mount, real
second processes (one of them SIGKILLed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common.errors import OutputError
from common.runtime.outputs import LOCK_NAME, check_output_dir, check_output_file, lock_output_dir, lock_output_file
from tests.base import REPO


def test_output_dir_checks(tmp_path: Path) -> None:
    assert check_output_dir(tmp_path / "new" / "run") == tmp_path / "new" / "run"
    assert not (tmp_path / "new").exists()  # nothing created
    assert check_output_dir(tmp_path) == tmp_path
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match=rf"^{tmp_path}/file is a file, but an output folder is wanted"):
        check_output_dir(tmp_path / "file")
    with pytest.raises(OutputError, match=rf"cannot create {tmp_path}/file/run: {tmp_path}/file is a file"):
        check_output_dir(tmp_path / "file" / "run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # no probe left


def test_output_file_checks(tmp_path: Path) -> None:
    assert check_output_file(tmp_path / "sub" / "decoder.pt") == tmp_path / "sub" / "decoder.pt"
    (tmp_path / "decoder.pt").mkdir()
    with pytest.raises(OutputError, match=rf"{tmp_path}/decoder.pt is a folder, but an output file is wanted"):
        check_output_file(tmp_path / "decoder.pt")
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is a file, not a folder") as info:
        check_output_file(tmp_path / "file" / "decoder.pt")
    assert info.value.path == tmp_path / "file" / "decoder.pt"


def test_read_only_location_is_refused(mount_tmpfs) -> None:
    read_only = mount_tmpfs("64k", read_only=True)
    for check, target in ((check_output_dir, read_only / "run"), (check_output_file, read_only / "a" / "x.pt")):
        with pytest.raises(OutputError, match=rf"cannot write to {target}: read-only file system \({read_only}\)"):
            check(target)
    with pytest.raises(OutputError, match="read-only file system"):
        check_output_dir(read_only)


LOCK_HOLDER = """
import sys, time
from common.runtime.outputs import lock_output_dir
with lock_output_dir(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def _hold_in_a_child(folder: Path, seconds: float) -> subprocess.Popen:
    child = subprocess.Popen(
        [sys.executable, "-c", LOCK_HOLDER, str(folder), str(seconds)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert child.stdout is not None and child.stdout.readline().strip() == "locked"
    return child


def test_second_writer_is_refused_with_the_holders_pid(tmp_path: Path) -> None:
    out = tmp_path / "run"
    child = _hold_in_a_child(out, 60)
    try:
        with pytest.raises(OutputError) as info, lock_output_dir(out):
            pass
        assert str(info.value).startswith(f"{out} is in use: another process (pid {child.pid}) is writing into it")
    finally:
        child.kill()
        child.wait()
    with lock_output_dir(out):  # the OS released it with the dead child
        assert (out / LOCK_NAME).read_text() == f"{os.getpid()}\n"


def test_sigkilled_holder_releases_the_lock(tmp_path: Path) -> None:
    child = _hold_in_a_child(tmp_path, 60)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL
    with lock_output_dir(tmp_path):
        pass


def test_lock_is_free_again_after_a_normal_end(tmp_path: Path) -> None:
    child = _hold_in_a_child(tmp_path, 0.2)
    child.wait()
    with lock_output_dir(tmp_path):
        pass


def test_one_process_cannot_take_the_lock_twice(tmp_path: Path) -> None:
    with lock_output_dir(tmp_path), pytest.raises(OutputError, match=f"pid {os.getpid()}"), lock_output_dir(tmp_path):
        pass


def test_file_output_lock(tmp_path: Path) -> None:
    target = tmp_path / "decoder.pt"
    with lock_output_file(target):
        assert (tmp_path / ".decoder.pt.lock").is_file() and not target.exists()
        refused = pytest.raises(OutputError, match=rf"{target} is in use: another process \(pid \d+\) is writing it")
        with refused, lock_output_file(target):
            pass
    with lock_output_file(target):  # free again
        pass
