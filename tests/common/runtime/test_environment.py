"""common.runtime.environment: every switch read there and nowhere else, each read as documented, and no import of
common, trainer, stylegen or bench changing the environment (a command or a bench script's main() sets what it
needs at its start: test_huge_pages)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from common.runtime import environment
from tests.base import REPO

# bench.synth, the single-thread generator benchmark, sets the BLAS / OpenMP pools at its import, before numpy and
# cv2 load them (they read the variables once, then); it is imported last and on its own
THREADS_AT_IMPORT = ("bench.synth", ["MKL_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"])

IMPORT_ALL = """
import importlib, json, os, pkgutil, sys
import cv2, torch  # third-party imports first: cv2 sets LD_LIBRARY_PATH when imported
last = sys.argv[1]
def changed(before):
    after = dict(os.environ)
    return sorted(key for key in before.keys() | after.keys() if before.get(key) != after.get(key))
before = dict(os.environ)
import bench, common, stylegen, trainer
names = [
    info.name
    for package in (common, trainer, stylegen, bench)
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")
    if not info.name.endswith("__main__") and info.name != last  # python -m entry points run their command
]
for name in names:
    importlib.import_module(name)
result = {"modules": len(names), "packages": sorted({name.split(".")[0] for name in names}), "changed": changed(before)}
before = dict(os.environ)
importlib.import_module(last)
print(json.dumps({**result, "last changed": changed(before)}))
"""


def test_importing_any_module_of_common_trainer_stylegen_or_bench_leaves_the_environment_alone():
    env = {key: value for key, value in os.environ.items() if key != environment.HUGE_PAGES_ENV}
    for name in THREADS_AT_IMPORT[1]:
        env.pop(name, None)
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL, THREADS_AT_IMPORT[0]],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    result = json.loads(done.stdout.splitlines()[-1])
    assert result["packages"] == ["bench", "common", "stylegen", "trainer"]
    assert result["modules"] > 90 and result["changed"] == []
    assert result["last changed"] == THREADS_AT_IMPORT[1]


def test_the_trainer_cli_imports_no_torch_before_its_command_starts():
    """So that the command's start (trainer.cli.start) can still set what torch reads at its import."""
    script = "import sys, trainer.cli; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["False"]


def test_the_switches_read_as_documented(monkeypatch):
    for name in (environment.CPU_KERNELS_ENV, environment.SKIP_BAD_ENV, environment.WEIGHTS_ENV):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv(environment.TORCH_EXTENSIONS_ENV, raising=False)
    assert environment.cpu_kernels_allowed() and not environment.skip_bad_data()
    assert environment.weights_dir() == Path("work/weights") and environment.torch_extensions_dir() is None
    for value, allowed in (("", True), ("1", True), ("0", False), (" 0 ", False)):
        monkeypatch.setenv(environment.CPU_KERNELS_ENV, value)
        monkeypatch.setenv(environment.SKIP_BAD_ENV, value)
        assert environment.cpu_kernels_allowed() is allowed and environment.skip_bad_data() is (value.strip() == "1")
    for name, read in (
        (environment.CPU_KERNELS_ENV, environment.cpu_kernels_allowed),
        (environment.SKIP_BAD_ENV, environment.skip_bad_data),
    ):
        monkeypatch.setenv(name, "off")
        with pytest.raises(ValueError, match=f"{name} must be 0 or 1, got 'off'"):
            read()
    monkeypatch.setenv(environment.WEIGHTS_ENV, "/elsewhere/weights")
    monkeypatch.setenv(environment.TORCH_EXTENSIONS_ENV, "/tmp/ext")
    assert environment.weights_dir() == Path("/elsewhere/weights")
    assert environment.torch_extensions_dir() == Path("/tmp/ext")


def test_prefer_huge_pages_keeps_a_users_value(monkeypatch):
    monkeypatch.delenv(environment.HUGE_PAGES_ENV, raising=False)
    environment.prefer_huge_pages()
    assert os.environ[environment.HUGE_PAGES_ENV] == "1"
    monkeypatch.setenv(environment.HUGE_PAGES_ENV, "0")
    environment.prefer_huge_pages()
    assert os.environ[environment.HUGE_PAGES_ENV] == "0"


OUR_SWITCHES = re.compile(r"SDA_MVS_|THP_MEM_ALLOC_ENABLE|TORCH_EXTENSIONS_DIR|_ENV\b")


def test_no_other_module_reads_the_switches():
    """A module that touches os.environ names none of the switches (nor a ``*_ENV`` constant): it reads
    torchrun's variables or sets thread counts, nothing of ours."""
    offenders = []
    for folder in ("common", "trainer", "stylegen", "bench", "evidence"):
        for path in sorted((REPO / folder).rglob("*.py")):
            text = path.read_text()
            if (
                path != REPO / "common" / "runtime" / "environment.py"
                and re.search(r"os\.environ|getenv", text)
                and OUR_SWITCHES.search(text)
            ):
                offenders.append(str(path.relative_to(REPO)))
    assert offenders == []
