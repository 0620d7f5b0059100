"""`trainer fit` under DistributedDataParallel: real gloo processes on the CPU (torch.multiprocessing spawn,
the torchrun environment variables) train all four terms, several pass groups per backward; the paper's
global batch 8 as 1 process x accumulate 8, 2 x 4 and 8 x 1; and common.runtime.distributed.rank_zero_sync between
two such processes.

What is compared: the parameters. Every rank must hold the same bits, and two ranks those of one process
with accumulate 2 (the same micro-batches in the same roles; gloo's sum of two ranks is the sum of two
micro-batch gradients, trainer.objective.stash_gradients). With more micro-batches per rank the sums
associate differently (((m0 + m2) + m4) + ... per rank, then the ranks, against m0 + m1 + m2 + ... in one
process), so 2 x 4 and 8 x 1 match 1 x 8 to round-off: the stated tolerance. BatchNorm running buffers are
not compared: DDP broadcasts rank 0's before each forward, so they hold rank 0's micro-batches only, while
one process accumulating updates them with all."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from common.errors import DataError
from common.runtime.distributed import rank_zero_sync
from common.runtime.outputs import LOCK_NAME
from tests.base import read_log, settings, split_and_shards
from trainer.config import FitConfig, build_config
from trainer.loop import build_model, fit


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_environment(rank: int, port: int, world: int = 2) -> None:
    """The environment torchrun sets for ``rank`` of ``world``."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank))
    os.environ["LOCAL_RANK"] = str(rank)


def worker(rank: int, config: FitConfig, port: int, out: Path, world: int = 2) -> None:
    """One torchrun-like process: the environment torchrun would set, then fit."""
    torchrun_environment(rank, port, world)
    result = fit(config)
    torch.save(dict(result.model.named_parameters()), out / f"rank{rank}.pt")


def spawn_ranks(config: FitConfig, world: int, out: Path) -> mp.ProcessContext:
    """``world`` torchrun-like processes training ``config`` (their parameters saved under ``out``), started."""
    args = (config, free_port(), out, world)
    return mp.start_processes(worker, args=args, nprocs=world, join=False, start_method="spawn")


def rank_parameters(out: Path, world: int) -> list[dict[str, torch.Tensor]]:
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(world)]


@pytest.fixture(scope="module")
def inputs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return split_and_shards(synth_root, tmp_path_factory.mktemp("inputs"))


def test_two_gloo_ranks_match_one_process_accumulating_two(synth_root, inputs, tmp_path):
    split_path, shards = inputs
    common = dict(split=str(split_path), shards=str(shards), max_steps=3, checkpoint_every=0, threads=1)
    ddp = build_config(cli=settings(synth_root, tmp_path / "ddp", **common))
    single = build_config(cli=settings(synth_root, tmp_path / "single", accumulate=2, **common))
    context = spawn_ranks(ddp, 2, tmp_path)
    reference = dict(fit(single).model.named_parameters())  # meanwhile, on the other core
    while not context.join():
        pass
    ranks = rank_parameters(tmp_path, 2)
    assert ranks[0].keys() == ranks[1].keys() == reference.keys()
    for name in reference:
        assert torch.equal(ranks[0][name], ranks[1][name]), name
        assert torch.equal(ranks[0][name], reference[name]), name  # gloo's sum of 2 ranks = 2 micro-batches' sum
    assert [r["step"] for r in read_log(tmp_path / "ddp")] == [1, 2, 3]  # rank 0 alone wrote it
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == [LOCK_NAME, "config.json", "last.ckpt", "log.jsonl"]


# 1 x 8 against 2 x 4 and 8 x 1: ||update - reference update|| / ||reference update||, the update being the
# parameters' change from their initial values. Adam's update is about lr x sign(gradient), so round-off
# in a near-zero gradient entry moves it by up to 2 lr; after step 2 (its second moments mixing both
# steps' gradients) that spreads: measured 6.5e-5 after one step (2 x 4; 8 x 1 likewise, its largest
# parameter difference 1.8e-5 against an lr of 3.3e-4) and 1.7e-3 after two (2 x 4).
UPDATE_RTOL = {1: 1e-3, 2: 1e-2}


@pytest.fixture(scope="module")
def global_batch_8(synth_root, inputs, tmp_path_factory) -> tuple[dict, dict]:
    """The settings of a tiny run at global batch 8 (all four terms), and one process's parameters (initial,
    after steps 1 and 2) and log (accumulating 8 micro-batches; step 2 resumed from step 1's checkpoint)."""
    split_path, shards = inputs
    out = tmp_path_factory.mktemp("global8")
    common = dict(split=str(split_path), shards=str(shards), global_batch=8, checkpoint_every=0, threads=1)
    run = settings(synth_root, out / "single", **common)
    parameters = {0: dict(build_model(build_config(cli=run)).named_parameters())}
    parameters[1] = dict(fit(build_config(cli={**run, "max_steps": 1})).model.named_parameters())
    parameters[2] = dict(fit(build_config(cli={**run, "max_steps": 2}), resume=True).model.named_parameters())
    return run, {"parameters": parameters, "log": read_log(out / "single")}


@torch.no_grad()
def update_difference(after: dict[str, torch.Tensor], reference: dict[str, torch.Tensor], initial: dict) -> float:
    """||after - reference|| / ||reference - initial|| over every parameter."""
    assert after.keys() == reference.keys() == initial.keys()
    difference = torch.cat([(after[name] - reference[name]).flatten() for name in reference])
    update = torch.cat([(reference[name] - initial[name]).flatten() for name in reference])
    return float(difference.norm() / update.norm())


@pytest.mark.parametrize(("world", "steps"), [(2, 2), (8, 1)])
def test_global_batch_8_is_one_update_on_1_2_and_8_processes(global_batch_8, tmp_path, world, steps):
    """The same settings (global batch 8, no --accumulate) on ``world`` processes: each accumulates 8 / world
    micro-batches and records the effective values; the ranks hold the same bits; they read the samples one
    process accumulating 8 reads (step 1's logged terms, means over the global batch, agree to the
    round-off of their float64 sums; step 2's, computed on parameters that differ by round-off, to 1e-5,
    measured 3e-7) and make its update (UPDATE_RTOL). 8 x 1 runs one step: 8 processes share 2 cores."""
    run, single = global_batch_8
    config = build_config(cli={**run, "out": str(tmp_path / "ddp"), "max_steps": steps})
    context = spawn_ranks(config, world, tmp_path)
    while not context.join():
        pass
    ranks = rank_parameters(tmp_path, world)
    for other in ranks[1:]:
        assert all(torch.equal(ranks[0][name], other[name]) for name in other)
    reference = single["parameters"]
    assert update_difference(ranks[0], reference[steps], reference[0]) <= UPDATE_RTOL[steps]
    recorded = json.loads((tmp_path / "ddp" / "config.json").read_text())
    assert (recorded["global_batch"], recorded["accumulate"], recorded["processes"]) == (8, 8 // world, world)
    for record, expected in zip(read_log(tmp_path / "ddp"), single["log"][:steps], strict=True):
        rel = 1e-12 if record["step"] == 1 else 1e-5
        for term in ("sup", "photo", "consis", "style"):
            assert record[term] == pytest.approx(expected[term], rel=rel, abs=0), (term, record["step"])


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
