"""Large CPU tensors on transparent huge pages (Linux), through PyTorch's ``THP_MEM_ALLOC_ENABLE``.

PyTorch's CPU allocator takes every tensor from glibc's ``posix_memalign``, which maps a buffer above 32 MB
afresh from the kernel and unmaps it when it is freed; a training step at 640x512 allocates gigabytes of
such volumes, and the kernel faults each one in 4 KB pages. With ``THP_MEM_ALLOC_ENABLE=1`` (PyTorch >= 2.2,
``c10/core/impl/alloc_cpu.cpp``) buffers of 2 MB and more are aligned to 2 MB and advised
``MADV_HUGEPAGE``: 2 MB pages, a 512th of the faults. Same arithmetic, same bits; more resident memory
(the pages are whole).

PyTorch reads the variable once, at its first allocation (while ``import torch`` runs), so it must be set
before torch is imported: :func:`common.runtime.environment.prefer_huge_pages` (where every environment switch is
read) sets it at the start of a ``trainer`` command, and the ``stylegen`` and ``bench`` packages call it in
their ``__init__``. A value already in the environment is kept (``THP_MEM_ALLOC_ENABLE=0`` turns it off);
subprocesses (torchrun workers, ``make evidence``'s runs) inherit it. It has no effect where the kernel's
THP mode (``/sys/kernel/mm/transparent_hugepage/enabled``) is ``never``, or off Linux.
"""

from __future__ import annotations

from common.runtime.environment import HUGE_PAGES_ENV as VARIABLE
from common.runtime.environment import prefer_huge_pages

__all__ = ["VARIABLE", "prefer_huge_pages"]
