"""Processes under torchrun: this process's place in the run, and rank 0 deciding for every rank.

Conventions: the torchrun environment (WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR, MASTER_PORT; env://
initialisation) says whether a command runs as one of several processes; WORLD_SIZE absent or 1 means a
single process and no process group at all. Rank 0 is the one that writes shared files and prints. On CUDA
each process takes the GPU of its LOCAL_RANK.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist

from common.errors import DataError
from common.options import select_device

RankZeroSync = Callable[[Callable[[], Any]], Any]
"""``sync(fn)``: ``fn()`` run on rank 0, its result (or its DataError / ValueError) handed to every rank."""


@dataclass(frozen=True)
class Process:
    """This process's place in the run: rank, world size and device."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def launched_world_size() -> int:
    """The number of processes torchrun started this one among (WORLD_SIZE; 1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def start_process(device_choice: str) -> Process:
    """Pick the device (``auto``: CUDA when available) and, under torchrun (WORLD_SIZE > 1), join the
    process group (nccl on CUDA, gloo on CPU; env:// initialisation, default timeout). The caller ends the
    group (``torch.distributed.destroy_process_group``) when ``world_size > 1``."""
    use_cuda = select_device(device_choice).type == "cuda"
    world_size = launched_world_size()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if world_size == 1:
        return Process(0, 1, device)
    dist.init_process_group("nccl" if use_cuda else "gloo")
    return Process(dist.get_rank(), dist.get_world_size(), device)


@contextlib.contextmanager
def rank_zero_sync(world: int) -> Iterator[RankZeroSync]:
    """A ``sync(fn)`` that runs ``fn`` on rank 0 and hands its result (or its DataError / ValueError, raised
    again on every rank) to every rank; with one process (``world <= 1``) it just calls ``fn``.

    With several processes it joins a gloo group (env://, a week's timeout: ranks may wait hours for each
    other's work) unless one is already initialised, and ends only the group it started. ``sync`` is a
    barrier as well: ``sync(lambda: None)`` returns on every rank once all have reached it. Results travel
    pickled (``broadcast_object_list``), so they must be picklable."""
    if world <= 1:
        yield lambda fn: fn()
        return
    owner = not dist.is_initialized()
    if owner:
        dist.init_process_group("gloo", timeout=timedelta(days=7))

    def sync(fn: Callable[[], Any]) -> Any:
        box: list[Any] = [None]
        refusal: Exception | None = None
        if dist.get_rank() == 0:
            try:
                box[0] = ("ok", fn())
            except (DataError, ValueError) as error:
                refusal, box[0] = error, ("error", error)
        dist.broadcast_object_list(box, src=0)
        status, value = box[0]
        if refusal is not None:
            raise refusal
        if status == "error":
            raise value
        return value

    try:
        yield sync
    finally:
        if owner:
            dist.destroy_process_group()
