"""Every environment variable the project reads or sets, each through one function of this module (the only
place that touches ``os.environ`` for them). Nothing is read or set at import: a switch acts where its
function is called. torchrun's ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` (:mod:`common.runtime.distributed`,
:mod:`stylegen.render_run`) and the thread counts the benchmarks pass to their subprocesses are read where
they are used.

======================== ============================ ==============================================================
variable                 values                       effect
======================== ============================ ==============================================================
``SDA_MVS_CPU_KERNELS``  unset or 1; 0                0: the cost-volume backend ``auto`` resolves to ``eager``
                                                      (never the compiled CPU kernel; ``cpu-kernel`` is then
                                                      refused): :func:`cpu_kernels_allowed`
``SDA_MVS_SKIP_BAD``     unset, "" or 0; 1            1: bad scenes and views of a dataset are dropped with a
                                                      warning instead of refused (every command):
                                                      :func:`skip_bad_data`
``SDA_MVS_WEIGHTS``      a folder (``work/weights``)  where ``make weights`` puts the converted VGG16-HED trunk
                                                      that stylegen reads: :func:`weights_dir`
``THP_MEM_ALLOC_ENABLE`` unset; 0; 1                  PyTorch's: 1 puts CPU tensors of 2 MB and more on
                                                      transparent huge pages (why: :func:`prefer_huge_pages`); a
                                                      command sets 1 at its start unless a value is there:
                                                      :func:`prefer_huge_pages`
``TORCH_EXTENSIONS_DIR`` a folder                     torch's: where the compiled CPU kernel is built and kept
                                                      (default ``~/.cache/torch_extensions``):
                                                      :func:`torch_extensions_dir`
======================== ============================ ==============================================================
"""

from __future__ import annotations

import os
from pathlib import Path

CPU_KERNELS_ENV = "SDA_MVS_CPU_KERNELS"
SKIP_BAD_ENV = "SDA_MVS_SKIP_BAD"
WEIGHTS_ENV = "SDA_MVS_WEIGHTS"
HUGE_PAGES_ENV = "THP_MEM_ALLOC_ENABLE"
TORCH_EXTENSIONS_ENV = "TORCH_EXTENSIONS_DIR"
DEFAULT_WEIGHTS_DIR = "work/weights"


def _switch(name: str, default: bool) -> bool:
    """A 0 / 1 switch: unset or "" gives ``default``, "0" False, "1" True; ValueError naming it otherwise."""
    value = os.environ.get(name, "").strip()
    if value not in ("", "0", "1"):
        raise ValueError(f"{name} must be 0 or 1, got {value!r}")
    return default if value == "" else value == "1"


def cpu_kernels_allowed() -> bool:
    """``SDA_MVS_CPU_KERNELS``: whether the compiled CPU kernel may compute cost volumes (unset or 1: yes,
    0: no, for comparisons); ValueError for another value."""
    return _switch(CPU_KERNELS_ENV, default=True)


def skip_bad_data() -> bool:
    """``SDA_MVS_SKIP_BAD``: unset, "" or "0" = refuse bad data, "1" = drop it with a warning; ValueError
    for another value."""
    return _switch(SKIP_BAD_ENV, default=False)


def weights_dir() -> Path:
    """``SDA_MVS_WEIGHTS``: the folder of downloaded and converted weights (default ``work/weights``,
    relative to the working directory, as the Makefile runs)."""
    return Path(os.environ.get(WEIGHTS_ENV, DEFAULT_WEIGHTS_DIR))


def torch_extensions_dir() -> Path | None:
    """``TORCH_EXTENSIONS_DIR`` (torch's own): where torch.utils.cpp_extension builds; None when unset or
    empty (torch's default then)."""
    return Path(os.environ[TORCH_EXTENSIONS_ENV]) if os.environ.get(TORCH_EXTENSIONS_ENV) else None


def prefer_huge_pages() -> None:
    """Set ``THP_MEM_ALLOC_ENABLE=1`` unless the environment has a value (a user's 0 turns huge pages off):
    large CPU tensors on transparent huge pages (Linux).

    PyTorch's CPU allocator takes every tensor from glibc's ``posix_memalign``, which maps a buffer above
    32 MB afresh from the kernel and unmaps it when it is freed; a training step at 640x512 allocates
    gigabytes of such volumes, and the kernel faults each one in 4 KB pages. With ``THP_MEM_ALLOC_ENABLE=1``
    (PyTorch >= 2.2, ``c10/core/impl/alloc_cpu.cpp``) buffers of 2 MB and more are aligned to 2 MB and
    advised ``MADV_HUGEPAGE``: 2 MB pages, a 512th of the faults. Same arithmetic, same bits; more resident
    memory (the pages are whole). It has no effect where the kernel's THP mode
    (``/sys/kernel/mm/transparent_hugepage/enabled``) is ``never``, or off Linux.

    PyTorch reads the variable once, at the process's first CPU allocation, so this takes effect in this
    process only before its first tensor (importing torch makes none; a module that made a tensor at import
    would), and in every subprocess started after it (torchrun workers, spawned and DataLoader workers,
    ``make evidence``'s runs). Nothing calls it at import: ``trainer`` and ``stylegen`` call it at the start
    of every command (their CLI callbacks, ``trainer.cli.start`` before torch is even imported), each
    ``bench`` script first thing in its ``main()``; tests/common/runtime/test_huge_pages.py checks each
    start with the kernel's accounting."""
    os.environ.setdefault(HUGE_PAGES_ENV, "1")
