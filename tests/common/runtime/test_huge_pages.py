"""common.runtime.environment.prefer_huge_pages: a trainer or stylegen command and a bench script, each from
its start, put torch's large CPU tensors on transparent huge pages unless the environment says otherwise;
importing trainer, stylegen or bench alone changes nothing. Real subprocesses; the kernel's own accounting
(/proc/self/smaps, AnonHugePages of the mapping that holds the tensor) is the judge."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.runtime.environment import HUGE_PAGES_ENV as VARIABLE

THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")

# what runs before the probe's first tensor: a command starting (its --help still runs the CLI's callback, and a
# bench script's main() sets the variable before it parses its arguments), or an import alone
HELP = "try:\n    {call}\nexcept SystemExit:\n    pass"
STARTS = {
    "trainer command": "from trainer.cli import app\n" + HELP.format(call="app(['split', '--help'])"),
    "trainer import": "import trainer.cli",
    "stylegen command": "from stylegen.cli import app\n" + HELP.format(call="app(['gap', '--help'])"),
    "stylegen import": "import stylegen.cli",
    "bench script": "import sys\nfrom bench.train_step import main\nsys.argv[1:] = ['--help']\n"
    + HELP.format(call="main()"),
    "bench import": "import bench.train_step",
    "torch alone": "import json",
}

PROBE = """
import os, sys
exec(sys.argv[1])  # trainer's start imports no torch (test_environment); stylegen's and bench's make no tensor
import torch
tensor = torch.ones(16 << 20)  # 64 MB, every page touched
address, huge_kb, inside = tensor.data_ptr(), None, False
with open("/proc/self/smaps") as smaps:
    for line in smaps:
        head = line.split()[0]
        if not head.endswith(":"):
            start, end = (int(value, 16) for value in head.split("-"))
            inside = start <= address < end
        elif inside and head == "AnonHugePages:":
            huge_kb = int(line.split()[1])
print(os.environ.get("THP_MEM_ALLOC_ENABLE"), huge_kb)
"""


def thp_mode() -> str:
    """The kernel's THP mode: always, madvise or never (the bracketed word)."""
    text = THP_MODE.read_text()
    return text[text.index("[") + 1 : text.index("]")]


def probe(start: str, value: str | None) -> tuple[str, int]:
    """Run ``STARTS[start]`` in a fresh interpreter with ``THP_MEM_ALLOC_ENABLE`` set to ``value`` (None:
    unset), then import torch and allocate a 64 MB tensor: (the variable afterwards, the tensor mapping's
    AnonHugePages in kB)."""
    env = {k: v for k, v in os.environ.items() if k != VARIABLE}
    if value is not None:
        env[VARIABLE] = value
    command = [sys.executable, "-c", PROBE, STARTS[start]]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    variable, huge_kb = done.stdout.splitlines()[-1].split()  # after the help text a command prints
    return variable, int(huge_kb)


pytestmark = pytest.mark.skipif(
    not THP_MODE.exists() or thp_mode() == "never", reason="the kernel offers no transparent huge pages"
)


@pytest.mark.parametrize("start", ["trainer command", "stylegen command", "bench script"])
def test_our_commands_put_large_tensors_on_huge_pages(start: str) -> None:
    variable, huge_kb = probe(start, None)
    assert variable == "1"
    assert huge_kb >= 32 << 10  # at least half of the 64 MB in 2 MB pages


@pytest.mark.skipif(THP_MODE.exists() and thp_mode() != "madvise", reason="'always' gives huge pages to all")
def test_torch_alone_importing_our_packages_and_the_users_opt_out_keep_small_pages() -> None:
    assert probe("torch alone", None) == ("None", 0)  # the kernel's madvise mode says no
    for start in ("trainer import", "stylegen import", "bench import"):
        assert probe(start, None) == ("None", 0), start  # no side effect at import
    for start in ("trainer command", "stylegen command", "bench script"):
        assert probe(start, "0") == ("0", 0), start  # the user's value is kept
