"""The tests' one shared base: where the repository and the reference files are, the tolerances the
comparisons use, and the temporary data several test modules build.

- Paths: :data:`REPO` (the repository root: the cwd of the subprocess runs) and :data:`TEST_DATA` (tests/data:
  the CasMVSNet reference, the HED photo).
- Tolerances: keyword arguments of ``torch.testing.assert_close``, ``numpy.testing.assert_allclose`` and
  ``allclose`` for the comparisons that recur; a comparison with a reason of its own keeps its numbers inline.
- Temporary data (for the `trainer fit` and `stylegen render` tests: trainer/test_loop, test_ddp, test_resume,
  stylegen/test_render, test_style_data): a split of the synthetic dataset with real style shards, a tiny AE
  and SPN, tiny-run settings, the run log; a file system filled to its last byte (bad_input/test_disk_full).
- Independent readers of the file formats (no common.data.io).

The fixtures built on these (the session's synthetic dataset, the CasMVSNet reference, ``one_thread``) are
in tests/conftest.py; the bad-input probe's own in tests/bad_input/conftest.py.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from common.data.datasets import MVSDataset
from common.data.io import read_image, to_uint8
from common.data.shards import Manifest, ShardWriter, StyleSample, shard_name, write_manifest
from common.data.splits import Split, make_split, split_fingerprint, write_split
from common.runtime.hashing import file_sha256
from common.runtime.threads import intra_op_threads
from stylegen.autoencoder import save_autoencoder
from stylegen.decoder import CropSampler, train_decoders
from stylegen.spn import SPN, save_spn
from stylegen.vgg import choose_encoder

REPO = Path(__file__).resolve().parents[1]
TEST_DATA = REPO / "tests" / "data"

# ------------------------------------------------------------------------------------------------ tolerances

EXACT = {"rtol": 0, "atol": 0}  # the same bits: the same arithmetic, in the same order
FLOAT32 = {"rtol": 1e-5, "atol": 1e-5}  # float32, the same operation summed in another order (a kernel, a batch)
NETWORK = {"rtol": 1e-4, "atol": 1e-5}  # float32 through a deep network in another order (CasMVSNet, VGG)

# -------------------------------------------------------------------------------------------- temporary data

SIZE = (32, 32)  # the synthetic 64x64 images at half size: a 4-term step takes about a second on one core
TINTS = ((0.8, 1.0, 1.2), (1.2, 0.9, 0.7))  # the "style" of the test shards: a colour change per variant


def write_style_shards(root: Path, split: Split, out: Path, size: tuple[int, int], skip: int = 0) -> Path:
    """A real shard directory for the split's labeled samples: their own images, tinted (one variant per
    tint); ``skip`` leaves the first samples out (a shard set that misses some)."""
    dataset = MVSDataset(root, units=split.labeled, size=size, num_views=3)
    out.mkdir(parents=True, exist_ok=True)
    with ShardWriter(out / shard_name(0), 0) as writer:
        for index in range(skip, len(dataset)):
            sample = dataset[index]
            images = sample["imgs"].permute(0, 2, 3, 1).numpy()
            views = (sample["ref_view"], *sample["src_views"].tolist())
            for variant, tint in enumerate(TINTS):
                styled = to_uint8(np.clip(images * np.asarray(tint, dtype=np.float32), 0, 1))
                writer.add(
                    StyleSample(styled, sample["scene"], sample["ref_view"], views, sample["light"], "s", 0, 0, variant)
                )
    entry = {"name": shard_name(0), "sha256": file_sha256(out / shard_name(0)), "samples": writer.names}
    manifest = Manifest(split_fingerprint(split), split.fingerprint, size, 3, len(TINTS), {"test": True}, [entry])
    write_manifest(out, manifest)
    return out


def write_render_models(dataset: MVSDataset, folder: Path) -> tuple[Path, Path]:
    """AE.pt with levels 1-2 (random encoder, a few decoder steps on the dataset's first images) and an SPN.pt
    whose gate head has small random weights (so that the GPM changes the images), under ``folder``."""
    encoder, info = choose_encoder("random", None, seed=0)
    images = [read_image(dataset.image_path(s, r, light)) for s, r, _, light in dataset.keys[:6]]
    with intra_op_threads(1):
        decoders = train_decoders(encoder, CropSampler(images, (32, 32), 4, seed=0), [1, 2], 2)
    ae_id = save_autoencoder(folder / "AE.pt", info, decoders, {}, {})
    spn = SPN()
    with torch.no_grad():
        spn.guidance.head.weight.normal_(0.0, 0.05, generator=torch.Generator().manual_seed(0))
    save_spn(folder / "SPN.pt", spn, ae_id, {}, {})
    return folder / "AE.pt", folder / "SPN.pt"


def write_test_split(root: Path, path: Path) -> Split:
    """A 50% scene split of the synthetic train list: one labeled and one unlabeled scene (10 samples each)."""
    dataset = MVSDataset(root, load_depth=False)
    split = make_split(dataset.units(), dataset.fingerprint(), ratio=0.5, mode="scenes", seed=0)
    write_split(path, split)
    return split


def split_and_shards(root: Path, folder: Path) -> tuple[Path, Path]:
    """The test split file and its style shards at SIZE, under ``folder``."""
    split = write_test_split(root, folder / "split.json")
    return folder / "split.json", write_style_shards(root, split, folder / "shards", SIZE)


def settings(root: Path, out: Path, **overrides: object) -> dict:
    """CLI-style settings of a tiny run."""
    return {"data": str(root), "out": str(out), "size": "32x32", "tensorboard": False, **overrides}


def read_log(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]


def fill(folder: Path) -> Path:
    """Fill the file system holding ``folder`` to its last byte with a file ``ballast``; returns its path."""
    ballast = folder / "ballast"
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT)
    try:
        for block in (4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * block)
    finally:
        os.close(fd)
    return ballast


# ------------------------------------------------------------------ independent readers (no common.data.io)


def pfm_by_hand(path: Path) -> tuple[np.ndarray, float]:
    """A 1-channel PFM file read with nothing but the format's definition: the "Pf" line, "W H", the scale
    line (negative: little-endian float32), then the rows bottom to top. Returns ((H, W) top row first, scale)."""
    data = Path(path).read_bytes()
    header, dims, scale, body = data.split(b"\n", 3)
    assert header == b"Pf", header
    width, height = (int(d) for d in dims.split())
    scale = float(scale)
    rows = np.frombuffer(body, dtype="<f4" if scale < 0 else ">f4", count=width * height).reshape(height, width)
    return rows[::-1].astype(np.float32), scale


def image_by_hand(path: Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1]: the file's decoded bytes / 255, channels reversed from OpenCV's BGR."""
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert bgr is not None and bgr.dtype == np.uint8 and bgr.shape[2] == 3, path
    return bgr[:, :, ::-1].astype(np.float32) / 255.0


def cam_by_hand(path: Path) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """(extrinsic 4x4, intrinsic 3x3, the depth line's numbers) of an MVSNet cam.txt, read line by line."""
    lines = [line.strip() for line in Path(path).read_text().splitlines()]
    assert lines[0] == "extrinsic" and lines[6] == "intrinsic", path
    extrinsic = np.array([[float(x) for x in lines[1 + r].split()] for r in range(4)])
    intrinsic = np.array([[float(x) for x in lines[7 + r].split()] for r in range(3)])
    return extrinsic, intrinsic, [float(x) for x in lines[11].split()]
