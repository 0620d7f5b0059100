"""`stylegen render` / `preview` on the synthetic `test` profile with a real (briefly trained) AE.pt and SPN.pt:
what the trainer reads, equality with a direct Eq. 9/11 computation, resume after SIGKILL with a real process,
worker-count independence, refusals before work, and the self-measurement functions against independent
computations."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.io import to_uint8
from common.data.shards import MANIFEST_NAME, VERIFIED_NAME, ShardReader, read_manifest, shard_name
from common.data.splits import Split, make_split, read_split, split_fingerprint, write_split
from common.data.units import unit_id
from common.errors import DataError
from common.runtime.hashing import file_sha256
from common.runtime.outputs import LOCK_NAME
from common.runtime.threads import intra_op_threads
from stylegen.autoencoder import load_autoencoder
from stylegen.cli import app
from stylegen.measure import (
    GABOR_BANK,
    lab_statistics,
    measure_geometry,
    measure_style,
    sift_inliers,
    texture_gram,
    verdicts,
)
from stylegen.preview import contact_sheet
from stylegen.render import (
    Comparison,
    RenderInputs,
    RenderOptions,
    StyleJob,
    chunk_jobs,
    evenly_spaced,
    open_renderer,
    plan_jobs,
    style_choice,
)
from stylegen.render_run import CONFIG_NAME, run_render
from stylegen.spn import SPN, load_spn, save_spn
from stylegen.vgg import random_encoder
from stylegen.wct import stylize
from tests.base import REPO, write_render_models
from trainer.config import FitConfig
from trainer.data import open_shards, style_images

SIZE = (64, 64)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def inputs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> RenderInputs:
    """A 10%-V-like split (ratio 0.5 of the train list's 10 units), AE.pt with levels 1-2 (random encoder, a few
    decoder steps) and an SPN whose gate head has small random weights (so that the GPM changes the images)."""
    folder = tmp_path_factory.mktemp("render-inputs")
    dataset = MVSDataset(synth_root, load_depth=False, size=SIZE)
    write_split(folder / "split.json", make_split(dataset.units(), dataset.fingerprint(), 0.5, "views", 0))
    write_render_models(dataset, folder)
    return RenderInputs(synth_root, folder / "split.json", folder / "AE.pt", folder / "SPN.pt")


def options(**changes) -> RenderOptions:
    return RenderOptions(**{"size": SIZE, "samples_per_shard": 3, "variants": 2, **changes})


def cli_args(inputs: RenderInputs, out: Path, *extra: str) -> list[str]:
    return [
        "render", "--data", str(inputs.data), "--split", str(inputs.split), "--ae", str(inputs.ae), "--spn",
        str(inputs.spn), "--out", str(out), "--size", "64x64", "--threads", "1", "--no-progress", *extra,
    ]  # fmt: skip


def hashes(out: Path) -> list[tuple[str, str]]:
    return [(s["name"], s["sha256"]) for s in read_manifest(out).shards]


@pytest.fixture(scope="module")
def rendered(inputs: RenderInputs, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One complete render with the figures (COLMAP included) and one preview sheet."""
    out = tmp_path_factory.mktemp("render") / "shards"
    with intra_op_threads(1):
        run_render(inputs, options(), out, preview=1, progress=False, echo=lambda _: None)
    return out


# ------------------------------------------------------------------------------------------------- plan


def test_style_draw_is_a_pure_function_and_variants_differ() -> None:
    key = ("scan1", 7, 3)
    draws = [style_choice(0, key, k, 10) for k in range(10)]
    assert draws == [style_choice(0, key, k, 10) for k in range(10)]
    assert sorted(draws) == list(range(10))  # K <= count: distinct styles per sample
    assert style_choice(0, key, 10, 10) == draws[0]  # cycling past the pool
    assert [style_choice(1, key, k, 10) for k in range(10)] != draws
    jobs = plan_jobs([("b", 1, 0), ("a", 2, 1), ("a", 2, 0)], [("u", 5, 0), ("u", 4, 0)], 2, 0)
    assert [(j.key, j.variant) for j in jobs] == [
        (k, v) for k in [("a", 2, 0), ("a", 2, 1), ("b", 1, 0)] for v in (0, 1)
    ]
    assert {j.style for j in jobs} <= {("u", 4, 0), ("u", 5, 0)}
    assert [len(c) for c in chunk_jobs(jobs, 4)] == [4, 2] and sum(chunk_jobs(jobs, 4), []) == jobs
    assert evenly_spaced(list(range(10)), 3) == [0, 4, 9] and evenly_spaced([1, 2], 8) == [1, 2]


# ------------------------------------------------------------------------------------------ the render


def trainer_view(inputs: RenderInputs, rendered: Path) -> tuple[Split, MVSDataset, ShardReader]:
    """The split, its labeled samples and the shards as the trainer opens them (its checks: size, views, split,
    every sample)."""
    config = FitConfig(data=str(inputs.data), split=str(inputs.split), shards=str(rendered), size=SIZE, num_views=3)
    split = read_split(inputs.split)
    labeled = MVSDataset(inputs.data, units=split.labeled, size=SIZE, num_views=3)
    return split, labeled, open_shards(config, split, labeled, split.fingerprint, None)


def test_render_manifest_is_what_the_trainer_reads(inputs: RenderInputs, rendered: Path) -> None:
    split, labeled, reader = trainer_view(inputs, rendered)
    manifest = reader.manifest
    assert manifest.split_fingerprint == split_fingerprint(split)
    assert manifest.dataset_fingerprint == split.fingerprint and manifest.variants == 2
    assert reader.keys() == sorted({(s, r, light) for s, r, _, light in labeled.keys})
    assert [len(s["samples"]) for s in manifest.shards] == [3] * 6 + [2]  # 20 samples in chunks of 3
    assert manifest.config["identity"]["levels"] == [2, 1] and manifest.config["identity"]["gpm"] is True


def test_rendered_samples_are_the_gpm_of_the_stm_of_the_planned_style(inputs: RenderInputs, rendered: Path) -> None:
    """The render's wiring, for two samples and both variants: each stored sample is the SPN (Eq. 11) of
    ``stylize`` (Eq. 9) of the labeled sample's own views with the style image its plan draws from the
    split's unlabeled units, clamped and quantised. It runs the same stylize() and SPN as the renderer: the
    transforms themselves are checked against independent computations in test_wct.py and test_spn.py."""
    split, labeled, reader = trainer_view(inputs, rendered)
    ae = load_autoencoder(inputs.ae)
    spn = load_spn(inputs.spn, "cpu", expected_ae_id=ae.ae_id).spn
    everything = MVSDataset(inputs.data, size=SIZE, num_views=3, load_depth=False)
    index = {(s, r, light): i for i, (s, r, _, light) in enumerate(everything.keys)}
    for number in (0, 7):
        sample = labeled[number]
        for variant in range(2):
            stored = reader.get(sample["scene"], sample["ref_view"], sample["light"], variant)
            assert style_images(reader, sample, variant).shape == sample["imgs"].shape  # views and size checked
            style_key = (stored.style_scene, stored.style_view, stored.style_light)
            assert unit_id(stored.style_scene, stored.style_view) in split.unlabeled
            pool = sorted(k for k in index if unit_id(k[0], k[1]) in split.unlabeled)
            key = (sample["scene"], sample["ref_view"], sample["light"])
            assert style_key == pool[style_choice(0, key, variant, len(pool))]
            style = everything[index[style_key]]["imgs"][:1]
            with torch.inference_mode():
                expected = spn(stylize(ae.encoder, ae.decoders, sample["imgs"], style, (2, 1)), sample["imgs"])
            np.testing.assert_array_equal(stored.images, to_uint8(expected.clamp(0, 1).permute(0, 2, 3, 1).numpy()))


def test_render_manifest_holds_the_figures(rendered: Path) -> None:
    figures = read_manifest(rendered).figures
    assert len(figures["measured_samples"]) == 8 and figures["encoder"] == "random"
    for mode in ("rgb", "stm", "stm+gpm"):
        assert set(figures["style"][mode]) >= {"lab_mean", "lab_cov", "texture_gram", "encoder_gram_relu1_1"}
    assert figures["style"]["rgb"]["lab_cov"] < 0.5  # RGB WCT matches colour covariances (nearly, in Lab)
    sift = figures["geometry"]["sift_inliers"]["counts"]
    assert sift["original"] > 0 and figures["geometry"]["colmap_points"]["counts"]["original"] > 0
    assert len(figures["verdicts"]) == 5 and figures["render_seconds_per_view"] > 0
    gap = figures["gap"]  # held-out style samples: the unlabeled scene has more samples than the 8 measured jobs use
    assert gap["held_out_style_samples"] > 0 and gap["bandwidth"] > 0
    d = gap["mmd_to_unlabeled"]
    assert set(d) == {"labeled", "rgb", "stm", "stm+gpm"} and all(0 <= x <= 2**0.5 for x in d.values())
    assert d["labeled"] > 0  # the labeled scene is not the unlabeled one
    for mode in ("rgb", "stm", "stm+gpm"):
        assert gap["ratio"][mode] == pytest.approx(d[mode] / d["labeled"])
    assert figures["verdicts"][-1].startswith("gap") and "MMD to" in figures["verdicts"][-1]
    # the pretrained encoder of `make weights` when it is there (make test makes it), else the AE's random one
    assert gap["encoder"]["source"] in {"file", "hub", "random"}


def test_render_preview_sheet_has_four_columns_of_views(rendered: Path) -> None:
    (sheet,) = sorted((rendered / "preview").glob("*.png"))
    image = cv2.imread(str(sheet))
    assert image.shape[1] == 4 * 64 and (image.shape[0] - 3 * 64) in range(8, 40)


def test_rerun_does_nothing_other_configs_are_refused_and_force_renders_stm_only(
    inputs: RenderInputs, rendered: Path, tmp_path: Path
) -> None:
    out = tmp_path / "copy"
    runner = CliRunner()
    args = cli_args(inputs, out, "--variants", "1", "--samples-per-shard", "4", "--no-measure")
    assert runner.invoke(app, args).exit_code == 0

    def stamps() -> dict[str, int]:  # the lock file gets each run's pid; the hash cache appears at the rerun
        return {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name not in (LOCK_NAME, VERIFIED_NAME)}

    before = stamps()
    again = runner.invoke(app, args)
    assert again.exit_code == 0 and "already complete" in again.output
    assert stamps() == before and (out / VERIFIED_NAME).is_file()  # nothing rewritten; the hashes checked

    refused = runner.invoke(app, [*args, "--no-gpm"])
    assert refused.exit_code == 1 and "error:" in refused.output and "--force" in refused.output
    assert stamps() == before
    forced = runner.invoke(app, [*args, "--no-gpm", "--force"])
    assert forced.exit_code == 0, forced.output
    manifest = read_manifest(out)
    assert manifest.config["identity"]["gpm"] is False and len(manifest.shards) == 3

    # STM-only shards: Dec(WCT(F(content), F(style))) with no SPN
    ae = load_autoencoder(inputs.ae)
    everything = MVSDataset(inputs.data, size=SIZE, num_views=3, load_depth=False)
    index = {(s, r, light): i for i, (s, r, _, light) in enumerate(everything.keys)}
    stored = next(iter(ShardReader(out)))
    sample = everything[index[(stored.scene, stored.ref_view, stored.light)]]
    style = everything[index[(stored.style_scene, stored.style_view, stored.style_light)]]["imgs"][:1]
    expected = stylize(ae.encoder, ae.decoders, sample["imgs"], style, (2, 1))
    np.testing.assert_array_equal(stored.images, to_uint8(expected.permute(0, 2, 3, 1).numpy()))


def test_the_stm_shape_is_the_spns_and_only_the_progressive_one_is_recorded(
    inputs: RenderInputs, tmp_path: Path
) -> None:
    """An SPN trained for the progressive STM (SPN.pt's config) makes the render run it: the stored sample is the
    SPN of the progressive stylize(); the render's configuration records the shape, the cascade's records none
    (renders made before shapes existed stay complete); a progressive render with RGB levels is refused, and RGB
    levels alone are rendered in the cascade whatever the SPN's shape."""
    ae = load_autoencoder(inputs.ae)
    spn = load_spn(inputs.spn, "cpu", expected_ae_id=ae.ae_id).spn
    progressive_spn = tmp_path / "progressive.pt"
    save_spn(progressive_spn, spn, ae.ae_id, {"shape": "progressive", "levels": [2, 1]}, {})
    renderer = open_renderer(RenderInputs(inputs.data, inputs.split, inputs.ae, progressive_spn), options())
    assert renderer.config["shape"] == "progressive"
    assert "shape" not in open_renderer(inputs, options()).config
    job = renderer.jobs[0]
    stored = renderer.render(job)
    sample, style = renderer.sample(job.key), renderer.style_image(job.style)
    with torch.inference_mode():
        expected = spn(
            stylize(ae.encoder, ae.decoders, sample["imgs"], style, (2, 1), shape="progressive"), sample["imgs"]
        )
    np.testing.assert_array_equal(stored.images, to_uint8(expected.clamp(0, 1).permute(0, 2, 3, 1).numpy()))
    with pytest.raises(ValueError, match="progressive STM runs on VGG levels"):
        open_renderer(inputs, options(shape="progressive", levels=(2, 1, 0)))
    # RGB WCT alone (the RGB-WCT rows' shards) has one form: a progressive SPN's render of it is the cascade's
    rgb = RenderInputs(inputs.data, inputs.split, inputs.ae, progressive_spn)
    assert "shape" not in open_renderer(rgb, options(levels=(0,))).config
    with pytest.raises(ValueError, match="progressive STM runs on VGG levels"):
        open_renderer(rgb, options(shape="progressive", levels=(0,)))
    save_spn(tmp_path / "odd.pt", spn, ae.ae_id, {"shape": "spiral"}, {})
    with pytest.raises(DataError, match="odd.pt.*STM shape must be one of"):
        open_renderer(RenderInputs(inputs.data, inputs.split, inputs.ae, tmp_path / "odd.pt"), options())


def test_bad_inputs_are_refused_before_any_work(inputs: RenderInputs, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "out"

    def refused(args: list[str], why: str) -> None:
        result = runner.invoke(app, args)
        assert result.exit_code == 1, result.output
        assert "error:" in result.output and why in result.output, result.output
        assert not out.exists()

    save_spn(tmp_path / "other.pt", SPN(), "0" * 64, {}, {})
    refused(cli_args(RenderInputs(inputs.data, inputs.split, inputs.ae, tmp_path / "other.pt"), out), "trained on")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    refused(cli_args(RenderInputs(inputs.data, inputs.split, tmp_path / "garbage.pt", inputs.spn), out), "garbage.pt")
    refused([*cli_args(inputs, out), "--levels", "3,2,1"], "has decoders for levels [1, 2]")

    split = json.loads(inputs.split.read_text())
    other = Split(tuple(split["labeled"]), tuple(split["unlabeled"]), 0.5, "views", 0, "f" * 64)
    write_split(tmp_path / "other.json", other)
    refused(
        cli_args(RenderInputs(inputs.data, tmp_path / "other.json", inputs.ae, inputs.spn), out), "made for dataset"
    )
    no_styles = Split(tuple(split["labeled"]), ("scene001/00000099",), 0.5, "views", 0, split["fingerprint"])
    write_split(tmp_path / "no-styles.json", no_styles)
    refused(cli_args(RenderInputs(inputs.data, tmp_path / "no-styles.json", inputs.ae, inputs.spn), out), "no style")


def test_sigkill_resume_workers_and_ranks_give_the_uninterrupted_shards(inputs: RenderInputs, tmp_path: Path) -> None:
    extra = ("--samples-per-shard", "2", "--no-measure")
    reference = tmp_path / "reference"
    assert CliRunner().invoke(app, cli_args(inputs, reference, *extra)).exit_code == 0

    killed = tmp_path / "killed"
    command = [sys.executable, "-m", "stylegen.cli", *cli_args(inputs, killed, *extra)]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while not (killed / shard_name(0)).exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    output = process.communicate()[0].decode()
    assert process.returncode == -signal.SIGKILL, output
    assert (killed / CONFIG_NAME).exists() and not (killed / MANIFEST_NAME).exists()
    finished = sorted(p.name for p in killed.glob("shard-*.h5"))
    assert 1 <= len(finished) < 10
    kept = {name: (killed / name).stat().st_mtime_ns for name in finished}

    resumed = CliRunner().invoke(app, cli_args(inputs, killed, *extra))
    assert resumed.exit_code == 0, resumed.output
    assert hashes(killed) == hashes(reference)
    assert {name: (killed / name).stat().st_mtime_ns for name in finished} == kept  # finished shards were kept
    assert not list(killed.glob(".shard-*"))  # no temporary file left behind

    workers = tmp_path / "workers"
    result = CliRunner().invoke(app, [*cli_args(inputs, workers, *extra), "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert hashes(workers) == hashes(reference)

    ranks = tmp_path / "ranks"  # torchrun: each rank writes its shards, rank 0 the manifest
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    run = subprocess.run([*launcher, "-m", "stylegen.cli", *cli_args(inputs, ranks, *extra)], cwd=REPO,
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    assert hashes(ranks) == hashes(reference)


# ------------------------------------------------------------------------------------- measurement


def test_lab_statistics_and_texture_gram_match_direct_computations() -> None:
    rng = np.random.default_rng(0)
    image = rng.random((20, 24, 3), dtype=np.float32)
    mean, cov = lab_statistics(image)
    lab = np.array([cv2.cvtColor(px.reshape(1, 1, 3), cv2.COLOR_RGB2Lab)[0, 0] for px in image.reshape(-1, 3)])
    lab = lab.astype(np.float64)
    centred = lab - lab.mean(axis=0)
    np.testing.assert_allclose(mean, lab.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(cov, centred.T @ centred / (len(lab) - 1), rtol=1e-6)

    grey = lab[:, 0].reshape(20, 24) / 100.0
    responses = []
    for kernel in GABOR_BANK:
        r = kernel.shape[0] // 2
        padded = np.pad(grey, r, mode="symmetric")  # OpenCV's BORDER_REFLECT
        windows = np.lib.stride_tricks.sliding_window_view(padded, kernel.shape)
        responses.append(np.einsum("ijkl,kl->ij", windows, kernel).ravel())  # correlation, as filter2D
    flat = np.stack(responses)
    np.testing.assert_allclose(texture_gram(image), flat @ flat.T / flat.shape[1], rtol=1e-5, atol=1e-12)


def _comparison(content: torch.Tensor, style: torch.Tensor, output: torch.Tensor) -> Comparison:
    views = tuple(range(content.shape[0]))
    job = StyleJob(("s", 0, 0), 0, ("u", 1, 0))
    return Comparison(job, views, (), content, style, dict.fromkeys(("rgb", "stm", "stm+gpm"), output))


def test_measure_style_ratios_are_zero_for_the_style_and_one_for_the_content() -> None:
    gen = torch.Generator().manual_seed(0)
    content = torch.rand(2, 3, 32, 32, generator=gen)
    style = torch.rand(3, 32, 32, generator=gen) * 0.5 + 0.25
    encoder = random_encoder(0)
    as_style = measure_style([_comparison(content, style, style.expand(2, -1, -1, -1))], encoder)
    as_content = measure_style([_comparison(content, style, content)], encoder)
    for name, value in as_style["stm"].items():
        assert value == pytest.approx(0.0, abs=1e-6), name
    for name, value in as_content["stm+gpm"].items():
        assert value == pytest.approx(1.0), name


def test_sift_inliers_and_geometry_kept_fractions() -> None:
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.random((140, 160)).astype(np.float32), (0, 0), 1.5)
    texture = to_uint8((texture - texture.min()) / (texture.max() - texture.min()))
    texture = np.repeat(texture[..., None], 3, axis=2)
    a, b = texture[:128, :128], texture[6:134, 9:137]  # the same surface, shifted: every match fits one motion
    assert sift_inliers(a, b) >= 20 and sift_inliers(a, b) == sift_inliers(a, b)
    noise = to_uint8(rng.random((128, 128, 3)))
    assert sift_inliers(a, noise) < 0.2 * sift_inliers(a, b)

    views = torch.from_numpy(np.stack([a, b])).permute(0, 3, 1, 2).float() / 255.0
    same = measure_geometry([_comparison(views, views[0], views)], colmap=False)["sift_inliers"]
    assert same["kept"] == {"rgb": 1.0, "stm": 1.0, "stm+gpm": 1.0} and same["gpm_recovered"] is None
    blurred = _comparison(views, views[0], views)
    blurred.outputs["stm"] = torch.from_numpy(np.stack([a, noise])).permute(0, 3, 1, 2).float() / 255.0
    lost = measure_geometry([blurred], colmap=False)["sift_inliers"]
    assert lost["kept"]["stm"] < 0.2 and lost["gpm_recovered"] == pytest.approx(1.0)


def test_contact_sheet_layout() -> None:
    gen = torch.Generator().manual_seed(0)
    content, style, stm = (torch.rand(3, 3, 64, 96, generator=gen) for _ in range(3))
    comparison = _comparison(content, style[0], content)
    comparison.outputs["stm"] = stm
    sheet = contact_sheet(comparison)
    header = sheet.shape[0] - 3 * 64
    assert sheet.shape[1:] == (4 * 96, 3) and 8 < header < 40
    for row in range(3):
        cell = sheet[header + 64 * row : header + 64 * (row + 1)]
        np.testing.assert_array_equal(cell[:, 96:192], to_uint8(style[0].permute(1, 2, 0).numpy()))
        np.testing.assert_array_equal(cell[:, 192:288], to_uint8(stm[row].permute(1, 2, 0).numpy()))
        np.testing.assert_array_equal(cell[:, 288:], to_uint8(content[row].permute(1, 2, 0).numpy()))


def test_verdicts_say_plainly_when_a_module_does_not_do_its_job() -> None:
    def figures(stm_cov: float, counts: dict[str, int]) -> dict:
        ratios = {"lab_cov": stm_cov, "texture_gram": 0.5}
        orig, stm, gpm = counts["original"], counts["stm"], counts["stm+gpm"]
        geometry = {"counts": counts, "kept": {m: counts[m] / orig for m in ("rgb", "stm", "stm+gpm")},
                    "gpm_recovered": (gpm - stm) / (orig - stm) if orig > stm else None}  # fmt: skip
        style = {"rgb": {"lab_cov": 0.2, "texture_gram": 0.9}, "stm": ratios, "stm+gpm": ratios}
        return {"encoder": "random", "style": style, "geometry": {"sift_inliers": geometry}}

    good = verdicts(figures(0.3, {"original": 100, "rgb": 90, "stm": 20, "stm+gpm": 80}))
    assert "random encoder" in good[0] and "moves it toward the style" in good[0]
    assert "the GPM keeps 75% of what the STM loses" in good[2]
    bad = verdicts(figures(0.95, {"original": 100, "rgb": 90, "stm": 20, "stm+gpm": 30}))
    assert "does NOT clearly move it" in bad[0] and "does NOT keep most" in bad[2]
    harmful = verdicts(figures(0.3, {"original": 100, "rgb": 90, "stm": 100, "stm+gpm": 10}))
    assert "the GPM LOSES geometry" in harmful[2]


def test_resume_renders_only_the_missing_shards_and_keeps_the_finished_ones_as_they_are(
    inputs: RenderInputs, tmp_path: Path
) -> None:
    """An interrupted render (manifest not yet written, the last shard missing) whose first shard was changed
    on purpose (its pixels, not its sample names): the resumed render renders the missing shard's samples
    only, as the uninterrupted render did, and keeps the first shard byte for byte, changes included."""
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"
    render = options(variants=1, samples_per_shard=4)
    with intra_op_threads(1):
        first = run_render(inputs, render, reference, measure=False, progress=False, echo=lambda _: None)
    entries = read_manifest(reference).shards
    assert first.rendered == sum(len(e["samples"]) for e in entries) and len(entries) >= 2
    shutil.copytree(reference, interrupted)
    (interrupted / MANIFEST_NAME).unlink()
    (interrupted / entries[-1]["name"]).unlink()
    with h5py.File(interrupted / entries[0]["name"], "r+") as shard:
        images = shard[entries[0]["samples"][0]]["images"]
        images[...] = 255 - images[()]
    changed = file_sha256(interrupted / entries[0]["name"])
    assert changed != entries[0]["sha256"]

    with intra_op_threads(1):
        resumed = run_render(inputs, render, interrupted, measure=False, progress=False, echo=lambda _: None)
    assert not resumed.complete and resumed.rendered == len(entries[-1]["samples"])
    expected = [(e["name"], e["sha256"]) for e in entries]
    expected[0] = (entries[0]["name"], changed)
    assert hashes(interrupted) == expected
