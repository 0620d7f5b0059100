"""Large CPU tensors on transparent huge pages (Linux), through PyTorch's ``THP_MEM_ALLOC_ENABLE``.

PyTorch's CPU allocator takes every tensor from glibc's ``posix_memalign``, which maps a buffer above 32 MB
afresh from the kernel and unmaps it when it is freed; a training step at 640x512 allocates gigabytes of
such volumes, and the kernel faults each one in 4 KB pages. With ``THP_MEM_ALLOC_ENABLE=1`` (PyTorch >= 2.2,
``c10/core/impl/alloc_cpu.cpp``) buffers of 2 MB and more are aligned to 2 MB and advised
``MADV_HUGEPAGE``: 2 MB pages, a 512th of the faults. Same arithmetic, same bits; on the project's 2-core
CPU a 640x512 supervised step took 5.4-7.9 s instead of 8.5-9.2 s, peak RSS 0.15-0.4 GB more (README,
"Speed").

PyTorch reads the variable once, at its first allocation (while ``import torch`` runs), so the ``trainer``,
``stylegen`` and ``bench`` packages call :func:`prefer_huge_pages` in their ``__init__``, before anything
of theirs imports torch. A value already in the environment is kept (``THP_MEM_ALLOC_ENABLE=0`` turns it
off); subprocesses (torchrun workers, ``make evidence``'s runs) inherit it. It has no effect where the
kernel's THP mode (``/sys/kernel/mm/transparent_hugepage/enabled``) is ``never``, or off Linux.
"""

from __future__ import annotations

import os

VARIABLE = "THP_MEM_ALLOC_ENABLE"


def prefer_huge_pages() -> None:
    """Set ``THP_MEM_ALLOC_ENABLE=1`` unless the environment has a value. It takes effect in this process
    only if torch is not imported yet, and in every subprocess started after it."""
    os.environ.setdefault(VARIABLE, "1")
