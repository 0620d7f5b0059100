"""--global-batch: the real-data profiles' global batch 8 split over 1, 2 and 8 processes, the refusals (a global
batch the processes cannot split, an --accumulate that disagrees; each names where the value was set, before
any work), the sample order of every split against one process accumulating, and what a run prints and
records. The real-process runs (1 x 8 against 2 x 4 and 8 x 1) are tests/trainer/test_ddp.py's."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from common.errors import DataError
from common.profiles import profile_path, read_profile
from tests.base import settings
from trainer.cli import app
from trainer.config import FitConfig, build_config
from trainer.loop import fit
from trainer.schedule import BatchPlan, micro_batches

PAPER_PROFILES = ("blendedmvs", "dtu", "gta")  # the profiles with a [fit] table besides demo (tnt has none)


@pytest.mark.parametrize("name", PAPER_PROFILES)
def test_the_real_data_profiles_train_at_the_papers_global_batch_on_any_process_count(name: str) -> None:
    config = build_config(name, cli={"data": "D", "out": "O"})
    assert (config.global_batch, config.batch_size, config.accumulate) == (8, 1, None)
    for world, accumulate in ((1, 8), (2, 4), (8, 1)):
        assert BatchPlan.for_run(config, world) == BatchPlan(1, accumulate, world)
    assert "--accumulate" not in profile_path(name).read_text()  # no advice left to add it by hand


def test_the_demo_and_the_defaults_keep_batch_size_x_accumulate_x_processes() -> None:
    assert "fit" not in read_profile("tnt")
    demo = build_config("demo", cli={"data": "D", "out": "O"})
    assert (demo.global_batch, demo.accumulate) == (None, None)
    assert BatchPlan.for_run(demo, 1) == BatchPlan(1, 1, 1) and BatchPlan.for_run(demo, 4).global_batch == 4
    assert BatchPlan.for_run(dataclasses.replace(demo, batch_size=2, accumulate=3), 2).global_batch == 12


def test_a_global_batch_the_processes_cannot_split_is_refused_naming_where_it_was_set(monkeypatch, tmp_path):
    dtu = str(profile_path("dtu"))
    monkeypatch.setenv("WORLD_SIZE", "3")  # what torchrun --nproc_per_node 3 sets
    with pytest.raises(ValueError, match=rf"^{dtu} \[fit\] global_batch 8 is not a multiple of 3 process\(es\)"):
        build_config("dtu", cli={"data": "D", "out": "O"})
    monkeypatch.setenv("WORLD_SIZE", "1")
    with pytest.raises(ValueError, match=r"^--global-batch 6 is not a multiple of 1 process\(es\) x batch size 4 = 4"):
        build_config(cli={"data": "D", "out": "O", "global_batch": 6, "batch_size": 4})
    file = tmp_path / "run.toml"
    file.write_text("global_batch = 6\nbatch_size = 4\n")
    with pytest.raises(ValueError, match=rf"^{file} global_batch 6 is not a multiple"):
        build_config(config_file=file, cli={"data": "D", "out": "O"})
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert build_config(config_file=file, cli={"data": "D", "out": "O", "batch_size": 3}).global_batch == 6


def test_an_accumulate_that_disagrees_with_the_global_batch_is_refused_naming_both(monkeypatch):
    dtu = str(profile_path("dtu"))
    monkeypatch.setenv("WORLD_SIZE", "1")
    with pytest.raises(ValueError, match=rf"^--accumulate 4 disagrees with {dtu} \[fit\] global_batch 8, which makes"):
        build_config("dtu", cli={"data": "D", "out": "O", "accumulate": 4})
    assert build_config("dtu", cli={"data": "D", "out": "O", "accumulate": 8}).accumulate == 8  # agrees
    with pytest.raises(ValueError, match=r"^--accumulate 2 disagrees with --global-batch 8, which makes it 4 on 2"):
        BatchPlan.for_run(dataclasses.replace(FitConfig(), global_batch=8, accumulate=2), 2)
    monkeypatch.setenv("WORLD_SIZE", "2")  # torchrun --nproc_per_node 2: 8 = 2 x 1 x 4
    assert build_config("dtu", cli={"data": "D", "out": "O", "accumulate": 4}).accumulate == 4


def test_fit_refuses_before_any_work_and_the_command_line_names_the_option(tmp_path: Path, monkeypatch):
    """fit itself (a config built in code) refuses before it reads the data or writes anything; on the
    command line the refusal is exit 1 naming the option and the profile."""
    out = tmp_path / "out"
    config = dataclasses.replace(FitConfig(), data=str(tmp_path / "missing"), out=str(out), global_batch=3)
    with pytest.raises(ValueError, match=r"--global-batch 3 is not a multiple of 1 process\(es\) x batch size 2"):
        fit(dataclasses.replace(config, batch_size=2, device="cpu"))
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["fit", "--profile", "dtu", "--data", "D", "--out", str(out), "--accumulate", "2"])
    assert result.exit_code == 1 and "--accumulate 2 disagrees with" in result.output, result.output
    assert "dtu.toml [fit] global_batch 8" in " ".join(result.output.split())
    assert not out.exists()


def test_every_split_of_a_global_batch_reads_the_samples_of_one_process_accumulating():
    """Slot k of a step (its k-th micro-batch over all processes, the key of its augmentation and style
    draws) holds the same samples whether one process accumulates 8, two accumulate 4 or eight take one."""
    length, steps = 13, range(3)  # more steps than an epoch of 13 samples needs: the next shuffle pads it
    for stream, styled in (("labeled", True), ("unlabeled", False)):
        single = micro_batches(BatchPlan(1, 8, 1), 5, stream, length, 0, steps, rank=0, styled=styled)
        for world in (2, 8):
            plan = BatchPlan(1, 8 // world, world)
            slots = {}
            for rank in range(world):
                items = micro_batches(plan, 5, stream, length, 0, steps, rank=rank, styled=styled)
                for index, batch in enumerate(items):
                    step, micro = divmod(index, plan.accumulate)
                    slots[step * 8 + plan.slot(micro, rank)] = batch
            assert [slots[k] for k in range(len(single))] == single


def test_a_run_prints_and_records_its_effective_batch(synth_root: Path, tmp_path: Path, capsys, one_thread):
    """Rank 0 prints the effective values at the start; config.json and the checkpoint's config hold them."""
    import torch

    config = build_config(cli=settings(synth_root, tmp_path, labels="all", global_batch=2, max_steps=1))
    fit(config)
    assert "global batch 2 = 1 process(es) x batch size 1 x accumulate 2" in capsys.readouterr().out
    recorded = json.loads((tmp_path / "config.json").read_text())
    assert (recorded["global_batch"], recorded["accumulate"], recorded["processes"]) == (2, 2, 1)
    checkpoint = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert checkpoint["global_batch"] == 2 and checkpoint["config"]["processes"] == 1
    resumed = build_config(cli=settings(synth_root, tmp_path, labels="all", global_batch=4, max_steps=2))
    with pytest.raises(DataError, match="global batch 2 and .* this run has 4"):
        fit(resumed, resume=True)
