"""Faults, through the real CLIs: a read-only output location and a full disk (small tmpfs mounts the tests
make, skipped where mounting is refused), a second writer (real processes), SIGKILL and resume.

A full disk must end with "no space left on device while writing X" (exit 1), leave no temporary file and
no file under a final name that is not complete; the same command after freeing space finishes with the
result of an uninterrupted run. SIGKILL and resume of `trainer fit` and `stylegen render` are
tests/trainer/test_resume.py and tests/stylegen/test_render.py; predict's and fit-ae's are here.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from common.data.headers import check_image_header, check_pfm_file
from common.data.io import read_image
from common.data.shards import read_manifest, shard_name
from common.runtime.checkpoints import load_torch_safely
from common.runtime.outputs import LOCK_NAME
from tests.bad_input.cli_runs import SCENE, Probe, ae_args, fit_args, predict_args, render_args, run, split_args
from tests.base import REPO

ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def _remount(disk: Path, size: str) -> None:
    subprocess.run(["mount", "-o", f"remount,size={size}", str(disk)], check=True)


def _temporary_files(folder: Path) -> list[Path]:
    return list(folder.rglob(".*tmp*"))


def _assert_complete_files(folder: Path) -> None:
    """Every file under a final name is whole: images and PFMs by their headers and sizes, PNGs decoded."""
    for path in folder.rglob("*"):
        if path.suffix == ".png":
            check_image_header(path)
            assert read_image(path) is not None
        elif path.suffix == ".pfm":
            check_pfm_file(path)


def _files(folder: Path, pattern: str) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob(pattern))}


@pytest.fixture(scope="module")
def predicted(probe: Probe, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted prediction of SCENE: what a resumed or re-run one must equal."""
    out = tmp_path_factory.mktemp("predicted") / "pred"
    code, output = run("trainer", *predict_args(probe, probe.data, out))
    assert code == 0, output
    return out


@pytest.fixture(scope="module")
def autoencoder(probe: Probe, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The decoders of an uninterrupted `stylegen fit-ae` run (ae_args): what a re-run must equal."""
    out = tmp_path_factory.mktemp("autoencoder") / "AE.pt"
    code, output = run("stylegen", *ae_args(probe, out))
    assert code == 0, output
    decoders = load_torch_safely(out)["decoders"]
    out.unlink()
    return decoders


def _same_decoders(path: Path, expected: dict) -> bool:
    found = load_torch_safely(path)["decoders"]
    return found.keys() == expected.keys() and all(
        torch.equal(found[k][n], t) for k in found for n, t in expected[k].items()
    )


RENDER = ("--size", "64x64", "--samples-per-shard", "1")


@pytest.fixture(scope="module")
def rendered(probe: Probe, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted `stylegen render` (RENDER): the shards a resumed or re-run render must equal."""
    out = tmp_path_factory.mktemp("rendered") / "shards"
    code, output = run("stylegen", *render_args(probe, out, *RENDER))
    assert code == 0, output
    return out


# ------------------------------------------------------------------------------------- read-only location

READ_ONLY = {
    "split": ("trainer", lambda p, d: split_args(p.data, d / "split.json"), "split.json"),
    "predict": ("trainer", lambda p, d: predict_args(p, p.data, d / "pred"), "pred"),
    "fit": ("trainer", lambda p, d: fit_args(p.data, d / "run"), "run"),
    "render": ("stylegen", lambda p, d: render_args(p, d / "shards"), "shards"),
    "fit-ae": ("stylegen", lambda p, d: ae_args(p, d / "AE.pt"), "AE.pt"),
}


@pytest.mark.parametrize("name", list(READ_ONLY))
def test_read_only_location_is_refused_before_work(probe: Probe, mount_tmpfs, name: str) -> None:
    disk = mount_tmpfs("64k", read_only=True)
    cli, args, out = READ_ONLY[name]
    code, output = run(cli, *args(probe, disk))
    assert code == 1 and f"cannot write to {disk / out}: read-only file system" in output, output
    assert "Traceback" not in output


# --------------------------------------------------------------------------------------------- full disk


def test_predict_on_a_full_disk_then_after_freeing_space(probe: Probe, predicted: Path, mount_tmpfs) -> None:
    disk = mount_tmpfs("120k")
    code, output = run("trainer", *predict_args(probe, probe.data, disk / "pred"))
    assert code == 1 and f"error: no space left on device while writing {disk / 'pred'}" in output, output
    assert not _temporary_files(disk) and not (disk / "pred" / SCENE / "predict.json").exists()
    _assert_complete_files(disk)
    _remount(disk, "4m")
    code, output = run("trainer", *predict_args(probe, probe.data, disk / "pred"))
    assert code == 0, output
    assert _files(disk / "pred", "*.pfm") == _files(predicted, "*.pfm")
    assert _files(disk / "pred", "*.png") == _files(predicted, "*.png")


def test_fit_on_a_full_disk_then_after_freeing_space(probe: Probe, tmp_path: Path, mount_tmpfs) -> None:
    disk = mount_tmpfs("1m")  # config.json and the log fit; a checkpoint (~11 MiB) does not
    code, output = run("trainer", *fit_args(probe.data, disk / "run"))
    assert code == 1 and f"error: no space left on device while writing {disk / 'run' / 'last.ckpt'}" in output
    assert not _temporary_files(disk) and not list((disk / "run").glob("*.ckpt"))
    _remount(disk, "64m")
    code, output = run("trainer", *fit_args(probe.data, disk / "run"))
    assert code == 0, output
    code, output = run("trainer", *fit_args(probe.data, tmp_path / "run"))
    assert code == 0, output
    resumed, whole = (load_torch_safely(r / "last.ckpt")["model"] for r in (disk / "run", tmp_path / "run"))
    assert all(torch.equal(resumed[k], whole[k]) for k in whole)


def test_fit_ae_on_a_full_disk_then_after_freeing_space(probe: Probe, autoencoder: dict, mount_tmpfs) -> None:
    disk = mount_tmpfs("1m")  # the log fits; AE.pt (the random encoder included, ~50 MiB) does not
    code, output = run("stylegen", *ae_args(probe, disk / "AE.pt"))
    assert code == 1 and f"error: no space left on device while writing {disk / 'AE.pt'}" in output, output
    assert not _temporary_files(disk) and not (disk / "AE.pt").exists()
    _remount(disk, "128m")
    code, output = run("stylegen", *ae_args(probe, disk / "AE.pt"))
    assert code == 0, output
    assert _same_decoders(disk / "AE.pt", autoencoder)


def test_render_on_a_full_disk_then_after_freeing_space(probe: Probe, rendered: Path, mount_tmpfs) -> None:
    disk = mount_tmpfs("160k")
    code, output = run("stylegen", *render_args(probe, disk / "shards", *RENDER))
    assert code == 1 and f"error: no space left on device while writing {disk / 'shards'}" in output, output
    assert not _temporary_files(disk) and not list(disk.rglob(".shard-*"))
    _remount(disk, "16m")
    code, output = run("stylegen", *render_args(probe, disk / "shards", *RENDER))
    assert code == 0, output
    assert read_manifest(disk / "shards").shards == read_manifest(rendered).shards


def test_render_resume_renders_a_corrupt_shard_again(probe: Probe, rendered: Path, tmp_path: Path) -> None:
    """Not "already complete": the shard whose sha256 does not match is named and rendered again."""
    out = Path(shutil.copytree(rendered, tmp_path / "shards"))
    victim = out / shard_name(1)
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0x01
    victim.write_bytes(bytes(data))
    code, output = run("stylegen", *render_args(probe, out, *RENDER))
    assert code == 0 and "already complete" not in output, output
    assert f"{victim}: shard content does not match the manifest's sha256" in output and "rendering it again" in output
    assert victim.read_bytes() == (rendered / shard_name(1)).read_bytes()
    assert read_manifest(out).shards == read_manifest(rendered).shards


# ---------------------------------------------------------------------------------------- second writer

LOCK_HOLDER = """
import sys
from common.runtime.outputs import lock_output_dir, lock_output_file
with lock_output_dir(sys.argv[1]), lock_output_dir(sys.argv[2]), lock_output_file(sys.argv[3]):
    print("locked", flush=True)
    sys.stdin.read()
"""


def test_a_second_writer_is_refused(probe: Probe, tmp_path: Path) -> None:
    """A process holding the outputs of predict, render and fit-ae: each command is refused, naming it."""
    pred, shards, ae = tmp_path / "pred", tmp_path / "shards", tmp_path / "AE.pt"
    holder = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(pred), str(shards), str(ae)], env=ENV,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        for cli, args, out in (
            ("trainer", predict_args(probe, probe.data, pred), pred),
            ("stylegen", render_args(probe, shards), shards),
            ("stylegen", ae_args(probe, ae), ae),
        ):
            code, output = run(cli, *args)
            assert code == 1 and f"error: {out} is in use: another process (pid {holder.pid})" in output, output
        assert sorted(p.name for p in tmp_path.iterdir()) == [".AE.pt.lock", "pred", "shards"]
        assert [p.name for p in pred.iterdir()] == [LOCK_NAME] and [p.name for p in shards.iterdir()] == [LOCK_NAME]
    finally:
        holder.kill()
        holder.wait()


def test_two_fit_processes_on_one_run_dir(probe: Probe, tmp_path: Path) -> None:
    """A real `trainer fit` holds its run dir; a second `trainer fit` on it is refused and changes nothing."""
    run_dir = tmp_path / "run"
    args = [str(a) for a in fit_args(probe.data, run_dir, "--max-steps", "200")]
    first = subprocess.Popen([sys.executable, "-m", "trainer.cli", *args], cwd=REPO, env=ENV,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not (run_dir / "config.json").exists():
            assert first.poll() is None and time.monotonic() < deadline, first.stderr and first.stderr.read()
            time.sleep(0.05)
        config = (run_dir / "config.json").read_bytes()
        code, output = run("trainer", *fit_args(probe.data, run_dir, "--max-steps", "200", "--resume"))
        assert code == 1 and f"error: {run_dir} is in use: another process (pid {first.pid})" in output, output
        assert (run_dir / "config.json").read_bytes() == config and first.poll() is None
    finally:
        first.kill()
        first.wait()


# --------------------------------------------------------------------------------------- SIGKILL, resume


def _start_and_kill(module: str, args: list[object], ready: Path, timeout: float = 240) -> None:
    """Run ``python -m module args`` and SIGKILL it once ``ready`` exists."""
    process = subprocess.Popen([sys.executable, "-m", module, *map(str, args)], cwd=REPO, env=ENV,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + timeout
    while not ready.exists():
        assert process.poll() is None and time.monotonic() < deadline, process.stderr and process.stderr.read()
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL


def test_sigkilled_predict_resumes_to_the_same_files(probe: Probe, predicted: Path, tmp_path: Path) -> None:
    out = tmp_path / "pred"
    _start_and_kill("trainer.cli", predict_args(probe, probe.data, out), out / SCENE / "depth_est" / "00000000.pfm")
    assert not (out / SCENE / "predict.json").exists()
    _assert_complete_files(out)
    code, output = run("trainer", *predict_args(probe, probe.data, out))
    assert code == 0 and "predicted" in output, output
    assert _files(out, "*.pfm") == _files(predicted, "*.pfm") and _files(out, "*.png") == _files(predicted, "*.png")
    assert not _temporary_files(out)


def test_sigkilled_fit_ae_reruns_to_the_same_file(probe: Probe, autoencoder: dict, tmp_path: Path) -> None:
    """fit-ae writes AE.pt once, at the end: killed mid-training it leaves none, and a rerun gives the same."""
    args = [*ae_args(probe, tmp_path / "killed" / "AE.pt"), "--steps-per-level", "400"]
    log = tmp_path / "killed" / "AE.pt.log.jsonl"
    _start_and_kill("stylegen.cli", args, log)
    assert not (tmp_path / "killed" / "AE.pt").exists() and not _temporary_files(tmp_path)
    code, output = run("stylegen", *ae_args(probe, tmp_path / "killed" / "AE.pt"))
    assert code == 0, output
    assert _same_decoders(tmp_path / "killed" / "AE.pt", autoencoder)
