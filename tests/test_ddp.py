"""`trainer fit` under DistributedDataParallel: two real gloo processes on the CPU (torch.multiprocessing
spawn, the torchrun environment variables) train all four terms, several pass groups per backward; and
common.distributed.rank_zero_sync between two such processes.

What is compared: the parameters. Both ranks must hold the same bits, and those of one process with
accumulate 2 (the same micro-batches in the same roles). BatchNorm running buffers are not compared: DDP
broadcasts rank 0's before each forward, so they hold rank 0's micro-batches only, while one process with
accumulate 2 updates them with both."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from helpers import read_log, settings, split_and_shards

from common.distributed import rank_zero_sync
from common.errors import DataError
from common.outputs import LOCK_NAME
from trainer.config import FitConfig, build_config
from trainer.loop import fit


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_environment(rank: int, port: int) -> None:
    """The environment torchrun sets for ``rank`` of 2."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2", RANK=str(rank))
    os.environ["LOCAL_RANK"] = str(rank)


def worker(rank: int, config: FitConfig, port: int, out: Path) -> None:
    """One torchrun-like process: the environment torchrun would set, then fit."""
    torchrun_environment(rank, port)
    result = fit(config)
    torch.save(dict(result.model.named_parameters()), out / f"rank{rank}.pt")


@pytest.fixture(scope="module")
def inputs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return split_and_shards(synth_root, tmp_path_factory.mktemp("inputs"))


def test_two_gloo_ranks_match_one_process_accumulating_two(synth_root, inputs, tmp_path):
    split_path, shards = inputs
    common = dict(split=str(split_path), shards=str(shards), max_steps=3, checkpoint_every=0, threads=1)
    ddp = build_config(cli=settings(synth_root, tmp_path / "ddp", **common))
    single = build_config(cli=settings(synth_root, tmp_path / "single", accumulate=2, **common))
    context = mp.start_processes(worker, args=(ddp, free_port(), tmp_path), nprocs=2, join=False, start_method="spawn")
    reference = dict(fit(single).model.named_parameters())  # meanwhile, on the other core
    while not context.join():
        pass
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert ranks[0].keys() == ranks[1].keys() == reference.keys()
    for name in reference:
        assert torch.equal(ranks[0][name], ranks[1][name]), name
        assert torch.equal(ranks[0][name], reference[name]), name  # gloo's sum of 2 ranks = 2 micro-batches' sum
    assert [r["step"] for r in read_log(tmp_path / "ddp")] == [1, 2, 3]  # rank 0 alone wrote it
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == [LOCK_NAME, "config.json", "last.ckpt", "log.jsonl"]


def sync_worker(rank: int, port: int, out: Path) -> None:
    """One torchrun-like process: what rank_zero_sync hands it, which functions ran here, the error it got."""
    torchrun_environment(rank, port)
    ran: list[str] = []

    def refuse() -> None:
        ran.append("refuse")
        raise DataError(out / "input.json", "bad input")

    with rank_zero_sync(2) as sync:
        value = sync(lambda: ran.append("value") or {"from": dist.get_rank()})
        try:
            sync(refuse)
            error = None
        except DataError as caught:
            error = [str(caught.path), str(caught)]
        sync(lambda: None)  # a barrier
        inside = dist.is_initialized()
    record = {"value": value, "ran": ran, "error": error, "inside": inside, "after": dist.is_initialized()}
    (out / f"sync{rank}.json").write_text(json.dumps(record))


def test_rank_zero_sync_runs_on_rank_0_and_hands_result_and_error_to_every_rank(tmp_path):
    mp.start_processes(sync_worker, args=(free_port(), tmp_path), nprocs=2, start_method="spawn")
    records = [json.loads((tmp_path / f"sync{rank}.json").read_text()) for rank in (0, 1)]
    error = [str(tmp_path / "input.json"), f"{tmp_path / 'input.json'}: bad input"]
    for rank, record in enumerate(records):
        assert record["value"] == {"from": 0}  # rank 0's result on both ranks
        assert record["error"] == error  # rank 0's DataError raised on both ranks
        assert record["ran"] == (["value", "refuse"] if rank == 0 else [])  # the functions ran on rank 0 only
        assert record["inside"] and not record["after"]  # the group it started is ended on leaving
    with rank_zero_sync(1) as sync:  # one process: no group, the function is just called
        assert sync(lambda: 42) == 42 and not dist.is_initialized()
