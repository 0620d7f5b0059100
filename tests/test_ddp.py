"""`trainer fit` under DistributedDataParallel: two real gloo processes on the CPU (torch.multiprocessing
spawn, the torchrun environment variables) train all four terms, several pass groups per backward.

What is compared: the parameters. Both ranks must hold the same bits, and those of one process with
accumulate 2 (the same micro-batches in the same roles). BatchNorm running buffers are not compared: DDP
broadcasts rank 0's before each forward, so they hold rank 0's micro-batches only, while one process with
accumulate 2 updates them with both."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from helpers import read_log, settings, split_and_shards

from trainer.config import FitConfig, build_config
from trainer.loop import fit


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker(rank: int, config: FitConfig, port: int, out: Path) -> None:
    """One torchrun-like process: the environment torchrun would set, then fit."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE="2", RANK=str(rank))
    os.environ["LOCAL_RANK"] = str(rank)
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
    threads = torch.get_num_threads()
    try:
        reference = dict(fit(single).model.named_parameters())  # meanwhile, on the other core
    finally:
        torch.set_num_threads(threads)
    while not context.join():
        pass
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert ranks[0].keys() == ranks[1].keys() == reference.keys()
    for name in reference:
        assert torch.equal(ranks[0][name], ranks[1][name]), name
    max_diff = max((ranks[0][name] - reference[name]).abs().max().item() for name in reference)
    print(f"DDP (2 ranks) vs 1 process x accumulate 2: max parameter difference {max_diff:.3g}")
    assert max_diff <= 1e-6  # the same bits where gloo sums two ranks as one process sums two micro-batches
    assert [r["step"] for r in read_log(tmp_path / "ddp")] == [1, 2, 3]  # rank 0 alone wrote it
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == ["config.json", "last.ckpt", "log.jsonl"]
