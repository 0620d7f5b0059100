"""STM encoder (stylegen.vgg) and decoders (stylegen.decoder): loading, taps, training; AE.pt
(stylegen.autoencoder)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.errors import DataError
from stylegen.autoencoder import load_autoencoder, save_autoencoder
from stylegen.decoder import (
    CropSampler,
    Decoder,
    batch_stream,
    fit_output_conv,
    new_decoder,
    reconstruction_loss,
    reconstruction_psnr,
    train_decoders,
)
from stylegen.vgg import CHANNELS, Encoder, choose_encoder, random_encoder, weights_sha256
from stylegen.wct import stylize
from tests.base import EXACT, NETWORK

# torchvision vgg19().features conv layers: index -> (out, in) channels
VGG19_CONVS = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128), 12: (256, 256),
               14: (256, 256), 16: (256, 256), 19: (512, 256), 21: (512, 512), 23: (512, 512), 25: (512, 512),
               28: (512, 512), 30: (512, 512), 32: (512, 512), 34: (512, 512)}  # fmt: skip


def _torchvision_like_state(seed: int) -> dict[str, torch.Tensor]:
    """A state dict with torchvision vgg19's keys and shapes (features up to 34 and a classifier key)."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for i, (c_out, c_in) in VGG19_CONVS.items():
        state[f"features.{i}.weight"] = torch.randn(c_out, c_in, 3, 3, generator=gen) * (2 / (9 * c_in)) ** 0.5
        state[f"features.{i}.bias"] = torch.randn(c_out, generator=gen) * 0.01
    state["classifier.6.bias"] = torch.zeros(1000)
    return state


@pytest.fixture
def hub_dir(tmp_path: Path) -> Iterator[Path]:
    """Point the torch hub cache at an empty folder for the test (no network is ever involved)."""
    before = torch.hub.get_dir()
    hub = tmp_path / "hub"
    torch.hub.set_dir(str(hub))
    yield hub
    torch.hub.set_dir(before)


@pytest.fixture(scope="module")
def encoder() -> Encoder:
    return random_encoder(0)


@pytest.fixture(scope="module")
def images() -> list[np.ndarray]:
    """Smooth random colour images with edges (H, W, 3) in [0, 1]."""
    rng = np.random.default_rng(0)
    out = []
    for _ in range(6):
        coarse = rng.random((5, 6, 3)).astype(np.float32)
        im = np.kron(coarse, np.ones((8, 8, 1), dtype=np.float32))  # 40 x 48, blocky: edges
        im = 0.7 * im + 0.3 * rng.random(im.shape).astype(np.float32) * 0.3
        out.append(np.clip(im, 0, 1))
    return out


# ---------------------------------------------------------------------------------------------- VGG


def test_torchvision_state_dict_loads_and_taps_match_a_manual_forward(tmp_path: Path) -> None:
    state = _torchvision_like_state(1)
    path = tmp_path / "vgg19-dcbb9e9d.pth"
    torch.save(state, path)
    encoder, info = choose_encoder("auto", path, seed=5)
    assert (info.source, info.path, info.seed) == ("file", str(path), 5)
    assert info.sha256 == weights_sha256(encoder.state_dict())
    torch.testing.assert_close(encoder.features[28].weight, state["features.28.weight"])
    image = torch.rand(2, 3, 37, 30, generator=torch.Generator().manual_seed(2))
    taps = encoder.taps(image, range(6))
    for level, feats in taps.items():
        assert feats.shape == (2, CHANNELS[level], 37 >> max(level - 1, 0), 30 >> max(level - 1, 0))
    torch.testing.assert_close(taps[0], image)
    # relu1_1 and relu2_1 by hand, with torchvision's normalisation and zero padding
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    x = (image - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)
    r11 = F.relu(F.conv2d(x, state["features.0.weight"], state["features.0.bias"], padding=1))
    r12 = F.relu(F.conv2d(r11, state["features.2.weight"], state["features.2.bias"], padding=1))
    r21 = F.relu(F.conv2d(F.max_pool2d(r12, 2), state["features.5.weight"], state["features.5.bias"], padding=1))
    torch.testing.assert_close(taps[1], r11, **NETWORK)
    torch.testing.assert_close(taps[2], r21, **NETWORK)
    torch.testing.assert_close(encoder.encode(image, 3), taps[3])


def test_wrong_files_are_refused_naming_file_and_key(tmp_path: Path) -> None:
    state = _torchvision_like_state(1)
    state["features.5.weight"] = torch.zeros(128, 32, 3, 3)
    bad_shape = tmp_path / "shape.pth"
    torch.save(state, bad_shape)
    with pytest.raises(DataError, match=r"shape\.pth.*features\.5\.weight"):
        choose_encoder("auto", bad_shape, 0)
    del state["features.5.weight"]
    missing = tmp_path / "missing.pth"
    torch.save(state, missing)
    with pytest.raises(DataError, match=r"missing\.pth.*missing key 'features\.5\.weight'"):
        choose_encoder("auto", missing, 0)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(DataError, match="garbage.pth"):
        choose_encoder("auto", garbage, 0)


def test_random_encoder_when_asked_for_never_downloads(hub_dir: Path) -> None:
    encoder, info = choose_encoder("random", None, seed=3)
    assert (info.source, info.path, info.seed) == ("random", None, 3)
    assert not (hub_dir / "checkpoints").exists() or not any((hub_dir / "checkpoints").iterdir())
    assert info.sha256 == weights_sha256(random_encoder(3).state_dict())
    assert info.sha256 != weights_sha256(random_encoder(4).state_dict())
    assert all(not p.requires_grad for p in encoder.parameters())
    encoder.train()
    assert not encoder.training
    # activations keep their scale through the random network
    taps = encoder.taps(torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0)), (1, 5))
    assert 0.1 < float(taps[5].std()) / float(taps[1].std()) < 10


def test_hub_cache_weights_are_found(hub_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDA_MVS_WEIGHTS", str(tmp_path / "no-weights"))  # no default VGG16 to prefer
    (hub_dir / "checkpoints").mkdir(parents=True)
    path = hub_dir / "checkpoints" / "vgg19-dcbb9e9d.pth"
    torch.save(_torchvision_like_state(2), path)
    _, info = choose_encoder("auto", None, seed=0)
    assert (info.source, info.path) == ("hub", str(path))


def test_gradients_reach_the_input_of_the_frozen_encoder(encoder: Encoder) -> None:
    image = torch.rand(1, 3, 16, 16, requires_grad=True)
    encoder.encode(image, 2).sum().backward()
    assert image.grad is not None and float(image.grad.abs().sum()) > 0
    assert all(p.grad is None for p in encoder.parameters())


# ------------------------------------------------------------------------------------------ decoders


def test_decoders_mirror_the_encoder_and_restore_odd_sizes(encoder: Encoder) -> None:
    image = torch.rand(2, 3, 29, 43)
    for level in range(1, 6):
        decoder = new_decoder(level, 0)
        out = decoder(encoder.encode(image, level), (29, 43))
        assert out.shape == image.shape
        convs = [m for m in decoder.modules() if isinstance(m, torch.nn.Conv2d)]
        assert (convs[0].in_channels, convs[-1].out_channels) == (CHANNELS[level], 3)
        enc_convs = [m for m in encoder.features[: encoder.tap_index[level] + 1] if isinstance(m, torch.nn.Conv2d)]
        assert len(convs) == len(enc_convs)
        if level > 1:  # decoder k = stage k + decoder k-1, same parameter names (the warm start)
            assert set(Decoder(level - 1).state_dict()) < set(decoder.state_dict())
    with pytest.raises(ValueError, match=re.escape("decoders exist for levels 1..5, got 0")):
        Decoder(0)


def test_output_conv_least_squares_matches_numpy_lstsq(encoder: Encoder, images: list[np.ndarray]) -> None:
    decoder = new_decoder(1, 1).eval()
    h, w = 24, 32
    batch = torch.from_numpy(np.stack([im[:h, :w] for im in images[:3]])).permute(0, 3, 1, 2)
    mse = fit_output_conv(encoder, decoder, batch_stream([batch]), 1, torch.device("cpu"))
    with torch.no_grad():
        feats = encoder.encode(batch, 1).numpy()
        pred = decoder(encoder.encode(batch, 1), (h, w)).numpy()
    # independent: explicit 3x3 zero-padded patches per pixel, numpy least squares
    padded = np.pad(feats, ((0, 0), (0, 0), (1, 1), (1, 1)))
    cols = [padded[:, :, dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)]
    design = np.stack(cols, axis=2).transpose(0, 3, 4, 1, 2).reshape(-1, 64 * 9).astype(np.float64)
    design = np.concatenate([design, np.ones((design.shape[0], 1))], axis=1)
    target = batch.permute(0, 2, 3, 1).reshape(-1, 3).numpy().astype(np.float64)
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    expected = (design @ coef).reshape(3, h, w, 3).transpose(0, 3, 1, 2)
    np.testing.assert_allclose(pred, expected, atol=2e-3)
    actual_mse = float(np.mean((pred - batch.numpy()) ** 2))
    assert mse == pytest.approx(actual_mse, rel=0.05, abs=1e-7)


def test_crop_sampler_and_batch_stream(images: list[np.ndarray]) -> None:
    first, second = CropSampler(images, (16, 24), 3, seed=1), CropSampler(images, (16, 24), 3, seed=1)
    a, b = first(), second()
    assert a.shape == (3, 3, 16, 24) and a.dtype == torch.float32
    torch.testing.assert_close(a, b)
    # every crop is a window of one of the images
    im = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)
    windows = im.unfold(2, 16, 1).unfold(3, 24, 1)  # (N, 3, y, x, 16, 24)
    for crop in a:
        assert bool((windows == crop[None, :, None, None]).flatten(4).all(-1).all(1).any())
    with pytest.raises(ValueError, match="smaller than the crop"):
        CropSampler(images, (64, 64), 1, 0)
    stream = batch_stream([torch.zeros(1), torch.ones(1)])
    assert [float(next(stream)) for _ in range(5)] == [0, 1, 0, 1, 0]
    with pytest.raises(ValueError, match="yielded no batch"):
        next(batch_stream([]))


def test_short_training_lowers_the_loss_and_is_deterministic(encoder: Encoder, images: list[np.ndarray]) -> None:
    logs: list[dict] = []

    def run(log: list[dict] | None) -> dict[int, Decoder]:
        return train_decoders(encoder, CropSampler(images, (32, 32), 4, seed=3), [0, 1, 2], 6, lr=1e-3,
                              seed=4, log=None if log is None else log.append)  # fmt: skip

    decoders = run(logs)
    assert sorted(decoders) == [1, 2]
    assert {(d["level"], d["phase"]) for d in logs} == {(1, "lsq"), (2, "stage"), (2, "joint"), (2, "lsq")}
    held_out = torch.from_numpy(np.stack(images[:2])).permute(0, 3, 1, 2)
    with torch.no_grad():
        fresh = reconstruction_loss(encoder, new_decoder(2, 4), held_out)[1]
        trained = reconstruction_loss(encoder, decoders[2], held_out)[1]
    assert float(trained) < 0.5 * float(fresh)
    psnr = reconstruction_psnr(encoder, decoders, [held_out], "cpu")
    assert psnr[1] > 30 and psnr[2] > 10
    again = run(None)
    for level in (1, 2):
        assert weights_sha256(again[level].state_dict()) == weights_sha256(decoders[level].state_dict())


# --------------------------------------------------------------------------------------------- AE.pt


def test_autoencoder_round_trip_and_refusals(tmp_path: Path, hub_dir: Path) -> None:
    encoder, info = choose_encoder("random", None, seed=6)
    decoders = {k: new_decoder(k, 6).eval() for k in (1, 2)}
    path = tmp_path / "AE.pt"
    ae_id = save_autoencoder(path, info, decoders, {"steps": 10, "lr": 1e-3, "crop": [32, 32]}, {"psnr": {1: 40.0}})
    ae = load_autoencoder(path, "cpu")
    assert ae.ae_id == ae_id and ae.levels == (1, 2) and ae.encoder_info == info
    assert ae.config["crop"] == [32, 32] and ae.metrics["psnr"][1] == 40.0
    assert weights_sha256(ae.encoder.state_dict()) == info.sha256
    image, style = torch.rand(1, 3, 24, 24), torch.rand(1, 3, 24, 24)
    torch.testing.assert_close(
        stylize(ae.encoder, ae.decoders, image, style, levels=(2, 1)), stylize(encoder, decoders, image, style, (2, 1))
    )
    with pytest.raises(TypeError, match="object is not a plain value"):
        save_autoencoder(tmp_path / "x.pt", info, decoders, {"bad": object()}, {})

    edited = torch.load(path, weights_only=True)
    edited["decoders"][2]["stages.1.first.bias"] += 1.0
    torch.save(edited, tmp_path / "edited.pt")
    with pytest.raises(DataError, match="ae_id"):
        load_autoencoder(tmp_path / "edited.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(DataError, match="other.pt"):
        load_autoencoder(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00junk")
    with pytest.raises(DataError, match="junk.pt"):
        load_autoencoder(tmp_path / "junk.pt")


def test_pretrained_encoder_is_found_again_and_checked(tmp_path: Path, hub_dir: Path) -> None:
    weights = tmp_path / "vgg19-test.pth"
    torch.save(_torchvision_like_state(3), weights)
    encoder, info = choose_encoder("auto", weights, seed=0)
    path = tmp_path / "AE.pt"
    save_autoencoder(path, info, {1: new_decoder(1, 0)}, {}, {})
    assert "encoder_state" not in torch.load(path, weights_only=True)
    assert weights_sha256(load_autoencoder(path).encoder.state_dict()) == info.sha256
    torch.save(_torchvision_like_state(4), weights)  # the file changed since training
    with pytest.raises(DataError, match="differ"):
        load_autoencoder(path)
    weights.unlink()
    with pytest.raises(DataError, match="not there"):
        load_autoencoder(path)
    assert isinstance(encoder, Encoder)


# ------------------------------------------------------------------------------------ VGG16 family

# torchvision vgg16().features conv layers: index -> (out, in) channels
VGG16_CONVS = {0: (64, 3), 2: (64, 64), 5: (128, 64), 7: (128, 128), 10: (256, 128), 12: (256, 256),
               14: (256, 256), 17: (512, 256), 19: (512, 512), 21: (512, 512), 24: (512, 512), 26: (512, 512),
               28: (512, 512)}  # fmt: skip


def _vgg16_state(seed: int, normalisation: str | None = None) -> dict[str, object]:
    gen = torch.Generator().manual_seed(seed)
    state: dict[str, object] = {}
    for i, (c_out, c_in) in VGG16_CONVS.items():
        state[f"features.{i}.weight"] = torch.randn(c_out, c_in, 3, 3, generator=gen) * (2 / (9 * c_in)) ** 0.5
        state[f"features.{i}.bias"] = torch.randn(c_out, generator=gen) * 0.01
    if normalisation is not None:
        state["input_normalisation"] = normalisation
    return state


def test_vgg16_files_are_detected_and_tap_relu5_1_after_eleven_convs(tmp_path: Path) -> None:
    state = _vgg16_state(1, "caffe")
    path = tmp_path / "vgg16.pth"
    torch.save(state, path)
    encoder, info = choose_encoder("auto", path, seed=0)
    assert (info.family, info.normalisation, encoder.family) == ("vgg16", "caffe", "vgg16")
    assert encoder.tap_index == {1: 1, 2: 6, 3: 11, 4: 18, 5: 25}  # torchvision vgg16's relu{k}_1
    assert sum(isinstance(m, torch.nn.Conv2d) for m in encoder.features) == 11  # 2+2+3+3+1
    image = torch.rand(1, 3, 32, 48, generator=torch.Generator().manual_seed(3))
    # by hand: BGR, 0..255, minus the caffe mean, then the convs up to relu5_1
    x = image.flip(1) * 255 - torch.tensor([104.00699, 116.66877, 122.67892]).view(1, 3, 1, 1)
    for i in sorted(VGG16_CONVS)[:11]:
        if i in (5, 10, 17, 24):
            x = F.max_pool2d(x, 2)
        x = F.relu(F.conv2d(x, state[f"features.{i}.weight"], state[f"features.{i}.bias"], padding=1))
    torch.testing.assert_close(encoder.encode(image, 5), x, atol=1e-3, rtol=1e-4)
    torch.save(_vgg16_state(1), path)  # a plain torchvision file: ImageNet normalisation
    assert choose_encoder("auto", path, 0)[1].normalisation == "imagenet"
    torch.save({**_torchvision_like_state(1), **_vgg16_state(1)}, tmp_path / "both.pth")
    with pytest.raises(DataError, match=r"both\.pth.*VGG16/VGG19"):
        choose_encoder("auto", tmp_path / "both.pth", 0)
    torch.save(_vgg16_state(1, "sRGB"), tmp_path / "norm.pth")
    with pytest.raises(DataError, match=r"norm\.pth.*input_normalisation"):
        choose_encoder("auto", tmp_path / "norm.pth", 0)


def test_vgg16_autoencoder_mirrors_its_encoder_and_records_family_and_normalisation(tmp_path: Path) -> None:
    path = tmp_path / "vgg16.pth"
    torch.save(_vgg16_state(2, "caffe"), path)
    encoder, info = choose_encoder("auto", path, seed=0)
    image = torch.rand(2, 3, 24, 40)
    decoders = train_decoders(encoder, [image], [1, 4], 2)
    convs = [m for m in decoders[4].modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 2 + 2 + 3 + 1 == sum(isinstance(m, torch.nn.Conv2d) for m in encoder.features[:19])
    assert decoders[4](encoder.encode(image, 4), (24, 40)).shape == image.shape
    ae_path = tmp_path / "AE.pt"
    save_autoencoder(ae_path, info, decoders, {}, {})
    record = torch.load(ae_path, weights_only=True)
    assert (record["encoder_info"]["family"], record["encoder_info"]["normalisation"]) == ("vgg16", "caffe")
    ae = load_autoencoder(ae_path)
    assert (ae.encoder.family, ae.encoder.normalisation.name) == ("vgg16", "caffe")
    torch.testing.assert_close(ae.decoders[4](ae.encoder.encode(image, 4), (24, 40)),
                               decoders[4](encoder.encode(image, 4), (24, 40)))  # fmt: skip
    state = _vgg16_state(2)  # same weights, but the file now says ImageNet input
    torch.save(state, path)
    with pytest.raises(DataError, match="normalisation"):
        load_autoencoder(ae_path)


def test_explicit_encoder_choices(tmp_path: Path, hub_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDA_MVS_WEIGHTS", str(tmp_path / "weights"))
    encoder, info = choose_encoder("random", None, seed=3)  # no warning: asked for
    assert (info.source, info.family) == ("random", "vgg19")
    assert info.sha256 == weights_sha256(random_encoder(3).state_dict())
    for choice in ("auto", "vgg16", "vgg19"):
        with pytest.raises(DataError, match="make weights"):
            choose_encoder(choice, None, 0)  # type: ignore[arg-type]
    (tmp_path / "weights").mkdir()
    (hub_dir / "checkpoints").mkdir(parents=True)
    torch.save(_torchvision_like_state(5), hub_dir / "checkpoints" / "vgg19-dcbb9e9d.pth")
    assert choose_encoder("auto", None, 0)[1].family == "vgg19"  # the hub's VGG19 when no VGG16 was made
    default = tmp_path / "weights" / "vgg16-imagenet-hed-scale.pth"
    torch.save(_vgg16_state(4, "caffe"), tmp_path / "weights" / "vgg16-hed.pth")  # not the default VGG16
    assert choose_encoder("auto", None, 0)[1].family == "vgg19"
    torch.save(_vgg16_state(4, "caffe"), default)
    _, info = choose_encoder("auto", None, 0)
    assert (info.family, info.path) == ("vgg16", str(default))  # make weights' VGG16 first: the shipped decoders' one
    assert choose_encoder("vgg16", None, 0)[1].family == "vgg16"
    with pytest.raises(DataError, match="holds vgg19 weights"):
        choose_encoder("vgg16", hub_dir / "checkpoints" / "vgg19-dcbb9e9d.pth", 0)
    with pytest.raises(ValueError, match="random"):
        choose_encoder("random", tmp_path / "weights" / "vgg16-hed.pth", 0)
    with pytest.raises(ValueError, match="encoder must be"):
        choose_encoder("resnet", None, 0)  # type: ignore[arg-type]


def test_crop_sampler_groups_weigh_alike_and_its_state_resumes_the_draws(images: list[np.ndarray]) -> None:
    # one image against many: with groups, half the crops come from the single image
    many = [np.full((20, 20, 3), 0.5, np.float32) for _ in range(9)] + [np.ones((20, 20, 3), np.float32)]
    grouped = CropSampler(many, (8, 8), 200, seed=0, groups=[[9], list(range(9))])
    plain = CropSampler(many, (8, 8), 200, seed=0)
    share = lambda batch: float((batch[:, 0, 0, 0] == 1).float().mean())  # noqa: E731
    assert 0.4 < share(grouped()) < 0.6 and share(plain()) < 0.2
    sampler = CropSampler(images, (16, 16), 2, seed=5)
    sampler()
    saved = sampler.state()
    expected = [sampler() for _ in range(3)]
    again = CropSampler(images, (16, 16), 2, seed=99)
    again.restore(saved)
    for batch in expected:
        torch.testing.assert_close(again(), batch, **EXACT)
    with pytest.raises(ValueError, match="groups must be non-empty"):
        CropSampler(images, (16, 16), 2, seed=0, groups=[[0], []])


def test_an_interrupted_checkpointed_training_resumes_to_the_same_bits(
    encoder: Encoder, images: list[np.ndarray], tmp_path: Path
) -> None:
    """Stopped inside a stage phase, inside a joint phase and between levels, then resumed: the decoders equal
    an uninterrupted run's bit for bit, and the resumed runs log no step the saved position covered."""
    from stylegen.decoder import TrainingCheckpoint

    def run(checkpoint: TrainingCheckpoint | None, stop_after: int | None, log: list[dict]) -> dict[int, Decoder]:
        def write(record: dict) -> None:
            log.append(record)
            if stop_after is not None and sum("loss" in r for r in log) == stop_after:
                raise KeyboardInterrupt

        sampler = CropSampler(images, (32, 32), 2, seed=5, groups=[[0], list(range(1, len(images)))])
        return train_decoders(encoder, sampler, [1, 2, 3], 8, seed=1, log=write, checkpoint=checkpoint,
                              evaluate=lambda level, d: {"level_seen": float(level)}, evaluate_every=2)  # fmt: skip

    reference = run(None, None, [])
    checkpoint = TrainingCheckpoint(tmp_path / "progress.pt", {"test": 1}, every=3)
    positions, logs = [], []
    for _ in range(3):  # 4 steps a run: inside level 2's stage (6 steps), its joint phase (2), level 3's stage
        logs.append([])
        with pytest.raises(KeyboardInterrupt):
            run(checkpoint, 4, logs[-1])
        positions.append(torch.load(checkpoint.path, weights_only=True)["position"])
    assert positions == [[2, 1, 3], [2, 1, 6], [2, 3, 1]]  # (level, operation, steps done): every 3 steps
    logs.append([])
    resumed = run(checkpoint, None, logs[-1])
    for level, decoder in reference.items():
        for (name, a), b in zip(decoder.state_dict().items(), resumed[level].state_dict().values(), strict=True):
            assert torch.equal(a, b), (level, name)
    first_resumed = next(r for r in logs[1] if "loss" in r)
    assert (first_resumed["level"], first_resumed["phase"], first_resumed["step"]) == (2, "stage", 3)
    assert any(r.get("event") == "eval" for r in logs[0])
    with pytest.raises(ValueError, match="another decoder training"):
        run(TrainingCheckpoint(checkpoint.path, {"test": 2}), None, [])
