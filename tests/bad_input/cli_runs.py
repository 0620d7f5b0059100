"""What the CLI probe tests share: the inputs they break copies of (built once per session by the
``probe`` fixture of conftest.py), one in-process CLI call, and the argument lists of tiny runs."""

from __future__ import annotations

import shutil
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.splits import make_split, write_split
from stylegen.autoencoder import save_autoencoder
from stylegen.cli import app as stylegen_app
from stylegen.decoder import CropSampler, train_decoders
from stylegen.spn import SPN, save_spn
from stylegen.vgg import choose_encoder
from tests.base import write_style_shards
from trainer.cli import app as trainer_app
from trainer.model import CascadeMVSNet

SCENE = "scene001"  # of the synthetic test profile's train list; 5 views, 2 lights
APPS = {"trainer": trainer_app, "stylegen": stylegen_app}


@dataclass(frozen=True)
class Probe:
    """Shared inputs (never modified by a case): the dataset, a split, a CasMVSNet checkpoint, AE and SPN
    files, style shards, random bytes."""

    data: Path
    split: Path
    checkpoint: Path
    ae: Path
    spn: Path
    shards: Path
    junk: Path


def make_probe(synth_root: Path, folder: Path) -> Iterator[Probe]:
    """Build the shared inputs in ``folder``; yields them, then restores the torch hub dir and threads."""
    hub = torch.hub.get_dir()
    torch.hub.set_dir(str(folder / "empty-hub"))  # no VGG19 anywhere; fit-ae asks for the random encoder
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    dataset = MVSDataset(synth_root, load_depth=False)
    split = make_split(dataset.units(), dataset.fingerprint(), 0.5, "scenes", 0)
    write_split(folder / "split.json", split)
    torch.save({"model": CascadeMVSNet().state_dict()}, folder / "casmvsnet.ckpt")
    encoder, info = choose_encoder("random", None, seed=0)
    images = [np.random.default_rng(0).random((64, 64, 3), dtype=np.float32) for _ in range(2)]
    ae_id = save_autoencoder(
        folder / "AE.pt", info, train_decoders(encoder, CropSampler(images, (32, 32), 2, 0), [1], 1), {}, {}
    )
    save_spn(folder / "SPN.pt", SPN(), ae_id, {}, {})
    shards = write_style_shards(synth_root, split, folder / "shards", (32, 32))
    (folder / "junk.pt").write_bytes(np.random.default_rng(1).bytes(4096))
    yield Probe(synth_root, folder / "split.json", folder / "casmvsnet.ckpt", folder / "AE.pt", folder / "SPN.pt",
                shards, folder / "junk.pt")  # fmt: skip
    torch.hub.set_dir(hub)
    torch.set_num_threads(threads)


def run(cli: str, *args: object) -> tuple[int, str]:
    """Exit code and stdout + stderr of one CLI call in this process (warnings recorded, not printed)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = CliRunner().invoke(APPS[cli], [str(a) for a in args])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result.exit_code, result.output + "".join(f"\nwarning: {w.message}" for w in caught)


def copy_data(probe: Probe, tmp: Path) -> Path:
    """A private copy of the dataset that a case may break."""
    return Path(shutil.copytree(probe.data, tmp / "D"))


def fit_args(data: Path, out: Path, *extra: object) -> list[object]:
    return ["fit", "--data", data, "--out", out, "--labels", "all", "--terms", "sup", "--size", "32x32",
            "--max-steps", "1", "--threads", "1", "--workers", "0", "--no-tensorboard", *extra]  # fmt: skip


def predict_args(probe: Probe, data: Path, out: Path, *extra: object, checkpoint: Path | None = None) -> list[object]:
    return ["predict", "--data", data, "--checkpoint", checkpoint or probe.checkpoint, "--out", out, "--size",
            "64x64", "--list", "all", "--scenes", SCENE, "--device", "cpu", *(extra or ("--views", "3"))]  # fmt: skip


def split_args(data: Path, out: Path) -> list[object]:
    return ["split", "--data", data, "--out", out, "--ratio", "0.5"]


def render_args(probe: Probe, out: Path, *extra: object, spn: Path | None = None) -> list[object]:
    return ["render", "--data", probe.data, "--split", probe.split, "--ae", probe.ae, "--spn", spn or probe.spn,
            "--out", out, "--threads", "1", "--no-progress", "--no-measure", *(extra or ("--size", "64x64"))]  # fmt: skip


def ae_args(probe: Probe, out: Path) -> list[object]:
    return ["fit-ae", "--data", probe.data, "--out", out, "--levels", "1", "--steps-per-level", "2", "--crop", "32",
            "--batch", "1", "--held-out", "1", "--max-images", "3", "--encoder", "random", "--device", "cpu",
            "--no-progress"]  # fmt: skip


def spn_args(probe: Probe, ae: Path, out: Path, *extra: object) -> list[object]:
    return ["fit-spn", "--data", probe.data, "--ae", ae, "--sparse", out.parent / "sparse", "--out", out, "--steps",
            "2", "--crop", "32", "--views", "2", "--held-out", "1", "--device", "cpu", "--no-progress", *extra]  # fmt: skip
