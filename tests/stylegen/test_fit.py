"""`stylegen fit-ae`, `stylegen sparse`, `stylegen fit-spn` (stylegen.fit_ae, stylegen.sparse, stylegen.fit_spn) on the synthetic test data.

Everything runs through the real CLI on real files at tiny settings (levels 2 and 1, a few steps, 32 px
crops); the torch hub cache points at an empty folder, so the encoder is the seeded random one.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.errors import DataError
from common.profiles import profile_names, read_profile
from stylegen.autoencoder import load_autoencoder
from stylegen.cli import app
from stylegen.decoder import new_decoder
from stylegen.fit_ae import AESettings
from stylegen.fit_spn import ReconstructionCache, SPNSettings, crop_correspondences, reconstruct
from stylegen.options import parse_levels, stm_levels
from stylegen.sparse import SparseScene
from stylegen.spn import load_spn
from stylegen.vgg import random_encoder
from stylegen.wct import stylize

TRAIN_SCENES = ("scene001", "scene003")  # the synthetic test profile's train list
AE_ARGS = ["--levels", "2,1", "--steps-per-level", "3", "--crop", "32", "--batch", "2", "--held-out", "2"]
SPN_ARGS = ["--steps", "3", "--crop", "32", "--views", "2", "--held-out", "1"]
COMMON = ["--device", "cpu", "--no-progress"]
RANDOM = ["--encoder", "random"]  # the ablation encoder: no weights file needed, same cost as a pretrained one


def run(*args: str | Path):
    return CliRunner().invoke(app, [str(a) for a in args])


def ok(result) -> None:
    assert result.exit_code == 0, result.stdout + result.stderr


@pytest.fixture(scope="module", autouse=True)
def empty_hub(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The torch hub cache points at an empty folder: no VGG19 weights anywhere, nothing downloaded."""
    before = torch.hub.get_dir()
    hub = tmp_path_factory.mktemp("hub")
    torch.hub.set_dir(str(hub))
    yield hub
    torch.hub.set_dir(before)


def fit_ae(synth_root: Path, out: Path, *extra: str):
    return run("fit-ae", "--data", synth_root, "--out", out, *AE_ARGS, *RANDOM, *COMMON, *extra)


def fit_spn(synth_root: Path, ae: Path, sparse: Path, out: Path, *extra: str):
    return run(
        "fit-spn", "--data", synth_root, "--ae", ae, "--sparse", sparse, "--out", out, *SPN_ARGS, *COMMON, *extra
    )


def stamp(path: Path) -> tuple[int, int]:
    return path.stat().st_ino, path.stat().st_mtime_ns


def log_events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One fit-ae, one sparse and one fit-spn run on the test data; the outputs are not modified by tests."""
    root = tmp_path_factory.mktemp("fit")
    paths = {"ae": root / "AE.pt", "sparse": root / "sparse", "spn": root / "SPN.pt"}
    ok(fit_ae(synth_root, paths["ae"]))
    ok(run("sparse", "--data", synth_root, "--out", paths["sparse"]))
    ok(fit_spn(synth_root, paths["ae"], paths["sparse"], paths["spn"]))
    return paths


# ----------------------------------------------------------------------------------------------- fit-ae


def test_fit_ae_writes_a_loadable_ae_with_the_random_encoder_recorded(runs: dict[str, Path]) -> None:
    ae = load_autoencoder(runs["ae"])
    assert ae.encoder_info.source == "random" and ae.encoder_info.seed == 0
    assert ae.levels == (1, 2)
    for option in ("levels", "steps_per_level", "crop", "batch", "lr", "seed", "held_out", "max_images", "device"):
        assert option in ae.config
    assert ae.config["identity"]["settings"]["levels"] == [2, 1]
    psnr = ae.metrics["psnr_db"]
    assert set(psnr) == {"1", "2"} and psnr["1"] > 25 and psnr["2"] > 10  # closed-form level 1 is near exact
    assert ae.metrics["train_images"] == 2 * 5 * 2 - 2  # 2 scenes x 5 views x 2 lights, 2 held out
    events = log_events(runs["ae"].with_name("AE.pt.log.jsonl"))
    assert events[0]["event"] == "config" and events[-1]["event"] == "metrics"
    assert {(e["level"], e["phase"]) for e in events if e["event"] == "step"} >= {(1, "lsq"), (2, "stage")}


def test_fit_ae_rerun_is_skipped_same_seed_repeats_and_a_changed_option_retrains(
    synth_root: Path, runs: dict[str, Path], tmp_path: Path
) -> None:
    before = stamp(runs["ae"])
    again = fit_ae(synth_root, runs["ae"])
    ok(again)
    assert "skipped" in again.stdout and stamp(runs["ae"]) == before

    copy = tmp_path / "AE.pt"
    ok(fit_ae(synth_root, copy))
    first, second = load_autoencoder(runs["ae"]), load_autoencoder(copy)
    assert first.ae_id == second.ae_id and first.metrics["psnr_db"] == second.metrics["psnr_db"]

    changed = fit_ae(synth_root, copy, "--seed", "1")
    ok(changed)
    assert "training again" in changed.stdout
    assert load_autoencoder(copy).ae_id != first.ae_id


def test_fit_ae_rerun_trains_nothing_and_a_changed_ae_is_trained_again_to_the_same_bits(
    synth_root: Path, runs: dict[str, Path], tmp_path: Path
) -> None:
    """A rerun on a finished AE.pt logs no training step (it reads the file and stops); an AE.pt whose decoder
    weights were changed on purpose is not reused but trained again, to the bits of the first training."""
    copy, log = tmp_path / "AE.pt", tmp_path / "AE.pt.log.jsonl"
    shutil.copy(runs["ae"], copy)
    shutil.copy(runs["ae"].with_name("AE.pt.log.jsonl"), log)
    ok(fit_ae(synth_root, copy))
    assert log.read_text() == runs["ae"].with_name("AE.pt.log.jsonl").read_text()  # nothing trained, nothing logged

    record = torch.load(copy, weights_only=True)
    level, state = next(iter(record["decoders"].items()))
    name = next(k for k, v in state.items() if v.is_floating_point())
    state[name] += 0.25
    torch.save(record, copy)
    again = fit_ae(synth_root, copy)
    ok(again)
    assert "training again" in again.stdout
    assert any(event["event"] == "step" for event in log_events(log)[-5:])
    first, second = load_autoencoder(runs["ae"]), load_autoencoder(copy)
    assert second.ae_id == first.ae_id  # the changed weights are gone: retrained, and deterministically
    for k in first.decoders:
        for key, value in first.decoders[k].state_dict().items():
            assert torch.equal(value, second.decoders[k].state_dict()[key]), (level, key)


def test_fit_ae_refuses_a_vgg_file_of_the_wrong_shape_naming_it(synth_root: Path, tmp_path: Path) -> None:
    bad = tmp_path / "vgg19-bad.pth"
    torch.save({"features.0.weight": torch.zeros(64, 3, 5, 5), "features.0.bias": torch.zeros(64)}, bad)
    result = run("fit-ae", "--data", synth_root, "--out", tmp_path / "AE.pt", "--vgg-weights", bad, *AE_ARGS, *COMMON)
    assert result.exit_code == 1
    assert result.stderr.startswith("error: ") and str(bad) in result.stderr and "features.0.weight" in result.stderr
    assert not (tmp_path / "AE.pt").exists()


def test_fit_ae_bad_input_is_one_clear_error(synth_root: Path, tmp_path: Path) -> None:
    missing = run("fit-ae", "--data", tmp_path / "nowhere", "--out", tmp_path / "AE.pt", *COMMON)
    assert missing.exit_code == 1 and "error: " in missing.stderr and "nowhere" in missing.stderr
    levels = run("fit-ae", "--data", synth_root, "--out", tmp_path / "AE.pt", "--levels", "6,1", *COMMON)
    assert levels.exit_code == 2 and "--levels" in levels.stderr  # refused while the command line is read
    crop = run("fit-ae", "--data", synth_root, "--out", tmp_path / "AE.pt", "--crop", "128", *RANDOM, *COMMON)
    assert crop.exit_code == 1 and "smaller than the crop" in crop.stderr


def test_fit_ae_without_pretrained_weights_stops_naming_make_weights(
    synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """auto (the default) never falls back to the random encoder: no hub VGG19 (the module's empty hub) and no
    converted VGG16-HED is one clear error, before any training; --encoder vgg16 says the same."""
    monkeypatch.setenv("SDA_MVS_WEIGHTS", str(tmp_path / "no-weights"))
    for extra in ([], ["--encoder", "vgg16"]):
        result = run("fit-ae", "--data", synth_root, "--out", tmp_path / "AE.pt", *AE_ARGS, *COMMON, *extra)
        assert result.exit_code == 1 and "make weights" in result.stderr and "--encoder random" in result.stderr
        assert "Traceback" not in result.stdout + result.stderr and not (tmp_path / "AE.pt").exists()


def test_parse_levels() -> None:
    assert parse_levels("5,4,3,2,1") == (5, 4, 3, 2, 1)
    assert parse_levels("1, rgb,3") == (3, 1, 0)
    for bad, message in (("6", "comma-separated list"), ("1,1", "levels repeat one"), ("", "comma"), ("x", "comma")):
        with pytest.raises(ValueError, match=message):
            parse_levels(bad)


def test_stm_levels_default_to_the_ae_and_name_it_when_one_is_missing(tmp_path: Path) -> None:
    ae = tmp_path / "AE.pt"
    assert stm_levels(ae, (1, 2, 5), None) == (5, 2, 1)
    assert stm_levels(ae, (5, 4, 3, 2, 1), (1, 2)) == (2, 1)
    assert stm_levels(ae, (1,), (0, 1)) == (1, 0)  # RGB WCT needs no decoder
    with pytest.raises(DataError, match=r"AE\.pt.*levels \[1\].*\[3, 1\]"):
        stm_levels(ae, (1,), (3, 1))


def test_help_states_every_default_of_the_settings() -> None:
    for command, settings in (("fit-ae", AESettings()), ("fit-spn", SPNSettings())):
        text = " ".join(run(command, "--help").stdout.replace("\u2502", " ").split())  # without the box borders
        for profile in profile_names():
            for key, value in read_profile(profile).get(command, {}).items():
                shown = ",".join(map(str, value)) if isinstance(value, list) else value
                assert f"{profile} {shown}" in text, (command, profile, key)
        for name in ("lr", "held_out", "seed"):
            assert f"(default {getattr(settings, name):g}" in text, (command, name)


# ----------------------------------------------------------------------------------------------- sparse


def test_sparse_triangulates_every_train_scene_and_a_rerun_reuses_the_caches(
    synth_root: Path, runs: dict[str, Path]
) -> None:
    caches = {scene: runs["sparse"] / f"{scene}.npz" for scene in TRAIN_SCENES}
    for cache in caches.values():
        scene = SparseScene.load(cache)
        assert scene.num_points > 50  # measured 134 and 149 on the 64x64 images
        assert scene.image_size == (64, 64) and 0 < scene.error.mean() < 1.0
    before = {scene: stamp(cache) for scene, cache in caches.items()}
    again = run("sparse", "--data", synth_root, "--out", runs["sparse"])
    ok(again)
    assert again.stdout.count("reused") == 2 and "WARNING" not in again.stdout
    assert {scene: stamp(cache) for scene, cache in caches.items()} == before


def test_sparse_refuses_a_light_the_data_lacks(synth_root: Path, tmp_path: Path) -> None:
    result = run("sparse", "--data", synth_root, "--out", tmp_path / "sparse", "--light", "7")
    assert result.exit_code == 1 and "error: " in result.stderr and "light" in result.stderr
    assert not (tmp_path / "sparse").exists()


# ---------------------------------------------------------------------------------------------- fit-spn


def test_fit_spn_trains_records_the_ae_id_and_is_skipped_on_rerun(synth_root: Path, runs: dict[str, Path]) -> None:
    ae = load_autoencoder(runs["ae"])
    checkpoint = load_spn(runs["spn"], "cpu", expected_ae_id=ae.ae_id)
    assert checkpoint.ae_id == ae.ae_id and checkpoint.config["steps"] == 3
    metrics = checkpoint.metrics
    assert metrics["scenes_without_points"] == [] and metrics["final_sparse"] is not None
    assert np.isfinite(metrics["psnr_x_db"]) and np.isfinite(metrics["psnr_spn_db"])
    steps = [e for e in log_events(runs["spn"].with_name("SPN.pt.log.jsonl")) if e["event"] == "step"]
    assert len(steps) == 3 and all(e["points"] > 0 for e in steps)

    before = stamp(runs["spn"])
    again = fit_spn(synth_root, runs["ae"], runs["sparse"], runs["spn"])
    ok(again)
    assert "skipped" in again.stdout and stamp(runs["spn"]) == before


def test_fit_spn_repeats_for_a_seed_and_is_refused_with_another_ae(
    synth_root: Path, runs: dict[str, Path], tmp_path: Path
) -> None:
    copy = tmp_path / "SPN.pt"
    ok(fit_spn(synth_root, runs["ae"], runs["sparse"], copy))
    first, second = load_spn(runs["spn"], "cpu"), load_spn(copy, "cpu")
    for name, value in first.spn.state_dict().items():
        assert torch.equal(value, second.spn.state_dict()[name]), name
    assert {k: v for k, v in first.metrics.items() if k != "seconds"} == {
        k: v for k, v in second.metrics.items() if k != "seconds"
    }
    with pytest.raises(DataError, match="auto-encoder"):
        load_spn(copy, "cpu", expected_ae_id="0" * 64)


def test_fit_spn_paper_form_trains_that_form_from_the_same_draws(
    synth_root: Path, runs: dict[str, Path], tmp_path: Path
) -> None:
    """--form paper: the checkpoint holds the paper's SPN (three gate sets per direction), trained on the same
    samples as the default form's run, and a rerun with the other form is not taken for it."""
    out = tmp_path / "SPN.pt"
    ok(fit_spn(synth_root, runs["ae"], runs["sparse"], out, "--form", "paper"))
    paper, detail = load_spn(out, "cpu"), load_spn(runs["spn"], "cpu")
    assert paper.spn.form == "paper" and detail.spn.form == "detail"
    assert paper.spn.guidance.head.out_channels == 36 and detail.spn.guidance.head.out_channels == 12
    samples = [[e["sample"] for e in log_events(path) if e["event"] == "step"]
               for path in (out.with_name("SPN.pt.log.jsonl"), runs["spn"].with_name("SPN.pt.log.jsonl"))]  # fmt: skip
    assert samples[0] == samples[1]
    assert paper.metrics["psnr_x_db"] == detail.metrics["psnr_x_db"]  # the same held-out reconstructions
    again = fit_spn(synth_root, runs["ae"], runs["sparse"], out)
    ok(again)
    assert "skipped" not in again.stdout and load_spn(out, "cpu").spn.form == "detail"


def test_fit_spn_scene_without_points_trains_on_the_dense_term(
    synth_root: Path, runs: dict[str, Path], tmp_path: Path
) -> None:
    sparse = tmp_path / "sparse"
    shutil.copytree(runs["sparse"], sparse)
    SparseScene.empty((64, 64)).save(sparse / "scene001.npz")
    out = tmp_path / "SPN.pt"
    ok(fit_spn(synth_root, runs["ae"], sparse, out, "--steps", "4"))
    metrics = load_spn(out, "cpu").metrics
    assert metrics["scenes_without_points"] == ["scene001"]
    steps = [e for e in log_events(out.with_name("SPN.pt.log.jsonl")) if e["event"] == "step"]
    empty = [e for e in steps if e["sample"].startswith("scene001/")]
    assert empty and all(e["points"] == 0 and e["sparse"] == 0 for e in empty)
    assert metrics["dense_only_steps"] == len(empty)


def test_fit_spn_refuses_an_unreadable_ae_and_missing_sparse_scenes(
    synth_root: Path, runs: dict[str, Path], tmp_path: Path
) -> None:
    garbage = tmp_path / "AE.pt"
    garbage.write_bytes(b"not a torch file")
    result = fit_spn(synth_root, garbage, runs["sparse"], tmp_path / "SPN.pt")
    assert result.exit_code == 1 and str(garbage) in result.stderr

    partial = tmp_path / "sparse"
    partial.mkdir()
    shutil.copy(runs["sparse"] / "scene001.npz", partial)
    result = fit_spn(synth_root, runs["ae"], partial, tmp_path / "SPN.pt")
    assert result.exit_code == 1 and str(partial) in result.stderr and "scene003" in result.stderr
    assert "scene001" not in result.stderr.replace(str(partial), "")
    assert not (tmp_path / "SPN.pt").exists()

    result = fit_spn(synth_root, runs["ae"], runs["sparse"], tmp_path / "SPN.pt", "--shape", "progressive", "--levels",
                     "2,1,rgb")  # fmt: skip
    assert result.exit_code == 1 and "progressive STM runs on VGG levels" in result.stderr, result.stderr
    assert not (tmp_path / "SPN.pt").exists()


# ------------------------------------------------------------------------------------- pieces of fit-spn


def test_reconstruction_is_the_stylize_chain_without_the_transform() -> None:
    encoder = random_encoder(0)
    decoders = {k: new_decoder(k, 0).eval().requires_grad_(False) for k in (1, 2, 3)}
    image = torch.rand(1, 3, 40, 36, generator=torch.Generator().manual_seed(1))
    expected = stylize(encoder, decoders, image, image, levels=(3, 2, 1, 0), alpha=0.0)
    x = reconstruct(encoder, decoders, image)
    assert torch.allclose(x, expected, atol=1e-5)
    one_pass = stylize(encoder, decoders, image, image, levels=(3, 2, 1), alpha=0.0, shape="progressive")
    torch.testing.assert_close(reconstruct(encoder, decoders, image, "progressive"), one_pass, atol=1e-5, rtol=0)
    other = torch.rand(1, 3, 40, 36, generator=torch.Generator().manual_seed(2))
    cache = ReconstructionCache(encoder, decoders, limit_bytes=x.numel() * 4)  # room for one image
    keys = [("s", 0, 0), ("s", 1, 0), ("s", 0, 0)]
    first = cache(keys, torch.cat([image, other, image]))  # both computed in one batch; the first kept
    again = cache(keys, torch.cat([image, other, image]))  # the first from the cache, the second computed alone
    assert torch.equal(again[0], first[0]) and torch.equal(again[2], first[0])
    assert torch.equal(again[1], reconstruct(encoder, decoders, other)[0])
    # batched vs alone: float rounding, amplified by the untrained decoders' large activations
    assert torch.allclose(first[0], x[0], atol=1e-3) and torch.allclose(first[1], again[1], atol=1e-3)


def test_crop_correspondences_match_a_plain_loop() -> None:
    rng = np.random.default_rng(3)
    num_points, views = 200, (2, 5, 7)
    obs = [(p, v) for p in range(num_points) for v in views if rng.random() < 0.7]
    uv = (rng.uniform(-0.05, 1.05, (len(obs), 2)) * (80, 60)).astype(np.float32)
    scene = SparseScene(
        rng.normal(size=(num_points, 3)),
        np.ones(num_points, np.float32),
        np.array([p for p, _ in obs], np.int32),
        np.array([v for _, v in obs], np.int32),
        uv,
        (80, 60),
    )
    scale, offset, size = (0.5, 0.75), (3, 2), (30, 36)
    matches = crop_correspondences(scene, 5, (2, 7), scale, offset, size)
    where = {(p, v): uv[i] for i, (p, v) in enumerate(obs)}
    for k, src in enumerate((2, 7)):
        expected_ref, expected_src = [], []
        for p in range(num_points):
            if (p, 5) not in where or (p, src) not in where:
                continue
            a = [where[p, 5][0] * scale[0] - offset[0], where[p, 5][1] * scale[1] - offset[1]]
            b = [where[p, src][0] * scale[0] - offset[0], where[p, src][1] * scale[1] - offset[1]]
            if all(0 <= c[0] <= size[0] - 1 and 0 <= c[1] <= size[1] - 1 for c in (a, b)):
                expected_ref.append(a)
                expected_src.append(b)
        assert 5 < len(expected_ref) < len(scene.pairs(5, src)[0])  # some points in the crop, some outside
        assert np.allclose(matches.ref_uv[k].numpy(), np.array(expected_ref), atol=1e-5)
        assert np.allclose(matches.src_uv[k].numpy(), np.array(expected_src), atol=1e-5)
