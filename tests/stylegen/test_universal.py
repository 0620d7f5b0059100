"""The universal decoders (stylegen.universal): the photo corpus read from a wheel, the shipped file and its
manifest, and fit-ae starting from them (``--init``)."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.data.io import read_image
from common.errors import DataError
from stylegen.autoencoder import load_autoencoder
from stylegen.decoder import ENCODER_POOLING, CropSampler, reconstruction_psnr, train_decoders
from stylegen.fit_ae import AESettings, fit_autoencoder
from stylegen.universal import (
    MANIFEST_NAME,
    load_universal,
    save_universal,
    ship,
    universal_start,
    wheel_photos,
)
from stylegen.vgg import random_encoder


@pytest.fixture(scope="module")
def encoder():
    return random_encoder(0)  # the one fit-ae --encoder random builds for seed 0 (a VGG19)


@pytest.fixture(scope="module")
def trained(encoder, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Decoders of levels 1-2 for the random encoder, trained 4 steps, saved as a universal file."""
    rng = np.random.default_rng(0)
    images = [rng.random((40, 40, 3)).astype(np.float32) for _ in range(3)]
    decoders = train_decoders(encoder, CropSampler(images, (32, 32), 2, seed=0), [1, 2], 4, seed=7)
    path = tmp_path_factory.mktemp("universal") / "decoders.pt"
    save_universal(path, "upsample", encoder, decoders, {"note": "test"})
    return path


def test_wheel_photos_are_the_files_pixels_and_a_wrong_wheel_is_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    colour = (rng.random((20, 30, 3)) * 255).astype(np.uint8)
    grey = (rng.random((10, 12)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "colour.png"), colour)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    wheel = tmp_path / "fake.whl"
    with zipfile.ZipFile(wheel, "w") as archive:
        for name in ("colour.png", "grey.png"):
            archive.write(tmp_path / name, f"skimage/data/{name}")
    digest = hashlib.sha256(wheel.read_bytes()).hexdigest()
    photos = wheel_photos(wheel, ["colour.png", "grey.png"], digest)
    np.testing.assert_array_equal(photos["colour.png"], read_image(tmp_path / "colour.png"))
    np.testing.assert_array_equal(photos["grey.png"], np.repeat(grey[..., None], 3, axis=2) / np.float32(255))
    with pytest.raises(DataError, match=r"fake\.whl.*sha256 is"):
        wheel_photos(wheel, ["colour.png"])  # the pinned scikit-image sha256
    with pytest.raises(DataError, match="has no skimage/data/absent.png"):
        wheel_photos(wheel, ["absent.png"], digest)
    with pytest.raises(DataError, match="make decoders"):
        wheel_photos(tmp_path / "missing.whl", ["colour.png"], digest)


def test_a_shipped_file_loads_as_stored_and_its_manifest_is_checked(encoder, trained: Path, tmp_path: Path) -> None:
    folder = tmp_path / "shipped"
    dest = ship(trained, "upsample", "vgg16-hed", folder)
    manifest = json.loads((folder / MANIFEST_NAME).read_text())
    assert manifest == {dest.name: hashlib.sha256(dest.read_bytes()).hexdigest()}
    stored = torch.load(trained, weights_only=True)["decoders"]
    loaded = load_universal(encoder, "upsample", [0, 1, 2], folder).decoders
    assert sorted(loaded) == [1, 2]
    for level, decoder in loaded.items():
        for name, tensor in decoder.state_dict().items():
            assert stored[level][name].dtype == torch.float16
            assert torch.equal(tensor, stored[level][name].float())
    with pytest.raises(DataError, match=r"not \[3\]"):
        load_universal(encoder, "upsample", [3, 2], folder)
    with pytest.raises(DataError, match="another encoder"):
        load_universal(random_encoder(1), "upsample", [2], folder)
    with pytest.raises(DataError, match="no shipped universal wavelet"):
        load_universal(encoder, "wavelet", [2], folder)
    data = bytearray(dest.read_bytes())
    data[-100] ^= 1
    dest.write_bytes(bytes(data))
    with pytest.raises(DataError, match="MANIFEST.json records"):
        load_universal(encoder, "upsample", [2], folder)


def test_universal_start_auto_falls_back_to_scratch_and_universal_refuses(encoder, trained, tmp_path, capsys) -> None:
    folder = tmp_path / "shipped"
    ship(trained, "upsample", "vgg16-hed", folder)
    assert universal_start(encoder, "upsample", [2, 1], "scratch", folder) is None
    start = universal_start(encoder, "upsample", [2, 1], "auto", folder)
    assert (
        start is not None
        and start.sha256 == hashlib.sha256((folder / "upsample-vgg16-hed.pt").read_bytes()).hexdigest()
    )
    other = random_encoder(3)
    assert universal_start(other, "upsample", [2, 1], "auto", folder) is None
    assert "decoders from scratch" in capsys.readouterr().out
    with pytest.raises(DataError, match="another encoder"):
        universal_start(other, "upsample", [2, 1], "universal", folder)


def test_fit_ae_fine_tunes_the_shipped_decoders(encoder, trained, synth_root: Path, tmp_path: Path) -> None:
    """--init universal: the AE starts from the shipped weights (a few low-lr joint steps stay near them, far
    from a scratch decoder) and records the file's sha256; --init scratch ignores them."""
    folder = tmp_path / "shipped"
    ship(trained, "upsample", "vgg16-hed", folder)
    settings = dict(levels=(2, 1), steps_per_level=2, crop=32, batch=2, held_out=2, lr=1e-4)
    runs = {}
    for init in ("universal", "scratch"):
        out = tmp_path / f"{init}.pt"
        result = fit_autoencoder([synth_root], out, AESettings(**settings, init=init), "random", device="cpu",
                                 progress=False, universal_folder=folder)  # fmt: skip
        assert result.metrics["init"] == init
        runs[init] = load_autoencoder(out)
    assert (
        runs["universal"].config["identity"]["start"]["file_sha256"]
        == json.loads((folder / MANIFEST_NAME).read_text())["upsample-vgg16-hed.pt"]
    )
    start = load_universal(encoder, "upsample", [2], folder).decoders[2].stages["2"].first.weight
    tuned = runs["universal"].decoders[2].stages["2"].first.weight
    scratch = runs["scratch"].decoders[2].stages["2"].first.weight
    assert float((tuned - start).norm() / start.norm()) < 0.05
    assert float((scratch - start).norm() / start.norm()) > 0.5
    batch = [
        CropSampler([read_image(p) for p in sorted(synth_root.glob("scene001/images/*.png"))[:2]], (32, 32), 2, 0)()
    ]
    assert reconstruction_psnr(encoder, {2: runs["universal"].decoders[2]}, batch, "cpu")[2] > 0


@pytest.mark.parametrize("kind", ["upsample", "wavelet"])
def test_the_shipped_decoders_load_for_make_weights_encoder_and_reconstruct_a_scene_they_never_saw(
    kind: str, synth_root: Path
) -> None:
    """The committed stylegen/decoders/ files: the manifest's sha256, the default VGG16 of `make weights` (the
    ImageNet trunk at HED's scale), levels 1 and 2, which reconstruct a view of the test scenes (seed 0: not in
    the corpus) far better than its mean colour does; each file's report holds the held-out photo PSNR
    (docs/results/decoders.md), at least the 26 dB at relu2_1 that the upsample kind is held to."""
    from stylegen.universal import SHIPPED_DIR, UNIVERSAL_ENCODER, shipped_name
    from stylegen.vgg import converted_vgg16_path, encoder_from_file

    encoder = encoder_from_file(converted_vgg16_path())
    encoder.pooling = ENCODER_POOLING[kind]
    record = torch.load(SHIPPED_DIR / shipped_name(kind, UNIVERSAL_ENCODER), weights_only=True)
    decoders = load_universal(encoder, kind, [1, 2]).decoders
    assert sorted(record["decoders"]) == [1, 2] and sorted(decoders) == [1, 2]
    image = read_image(sorted(synth_root.glob("scene000/images/*.png"))[0])
    batch = torch.from_numpy(image).permute(2, 0, 1)[None]
    psnr = reconstruction_psnr(encoder, decoders, [batch], "cpu")
    mean_colour = -10 * np.log10(float(np.mean((image - image.mean(axis=(0, 1))) ** 2)))
    assert psnr[1] > mean_colour + 10 and psnr[2] > mean_colour + 5, (psnr, mean_colour)
    recorded = record["report"]["held_out_psnr_db"]["photos"]
    assert float(recorded["2"]) > 26.0 and float(recorded["1"]) > 30.0


def test_the_file_trained_for_the_encoder_is_found_among_several(encoder, trained, tmp_path: Path) -> None:
    """A folder may hold one file per encoder for a kind: load_universal takes the one whose recorded encoder
    sha256 is the encoder's, whatever its name, and refuses an encoder none was trained for."""
    folder = tmp_path / "shipped"
    first = ship(trained, "upsample", "vgg16-hed", folder)
    other_encoder = random_encoder(1)
    record = torch.load(trained, weights_only=True)
    decoders = load_universal(encoder, "upsample", [1, 2], folder).decoders
    save_universal(tmp_path / "other.pt", "upsample", other_encoder, decoders, record["report"])
    second = ship(tmp_path / "other.pt", "upsample", "another-vgg", folder)
    digest = json.loads((folder / MANIFEST_NAME).read_text())
    assert load_universal(encoder, "upsample", [2], folder).sha256 == digest[first.name]
    assert load_universal(other_encoder, "upsample", [2], folder).sha256 == digest[second.name]
    with pytest.raises(DataError, match=r"upsample-\*\.pt: was trained for another encoder"):
        load_universal(random_encoder(2), "upsample", [2], folder)


def test_fit_ae_universal_dir_starts_from_that_folder_and_a_missing_one_is_refused(
    trained, synth_root: Path, tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    from stylegen.cli import app

    folder = tmp_path / "mine"
    ship(trained, "upsample", "vgg16-hed", folder)
    args = ["fit-ae", "--data", str(synth_root), "--levels", "2,1", "--steps-per-level", "2", "--crop", "32",
            "--batch", "1", "--held-out", "1", "--max-images", "3", "--encoder", "random", "--device", "cpu",
            "--no-progress", "--init", "universal"]  # fmt: skip
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "a.pt"), "--universal-dir", str(folder)])
    assert result.exit_code == 0, result.output
    start = load_autoencoder(tmp_path / "a.pt").config["identity"]["start"]
    assert start == {"init": "universal", "file_sha256": json.loads((folder / MANIFEST_NAME).read_text())[
        "upsample-vgg16-hed.pt"]}  # fmt: skip
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "b.pt"), "--universal-dir", str(tmp_path / "no")])
    assert result.exit_code == 1 and "no: is not a folder (--universal-dir)" in result.output
    assert not (tmp_path / "b.pt").exists()


def test_fit_universal_refuses_a_missing_encoder_file_before_any_work(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from stylegen.cli import app

    result = CliRunner().invoke(app, ["fit-universal", "--out", str(tmp_path / "w"), "--photos", str(tmp_path / "p.whl"),
                                      "--vgg-weights", str(tmp_path / "none.pth")])  # fmt: skip
    assert result.exit_code == 1 and "none.pth: is not there (--vgg-weights" in result.output
    assert not (tmp_path / "w").exists()
