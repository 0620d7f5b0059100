"""Styles from another dataset (SDA-MVS Table 5, domain adaptation): `stylegen render --labels all --style-data T`
on the synthetic `test` profile with a `dusk` target of the same geometry, what its manifest records, and
`trainer fit --labels all --unlabeled-data T --shards S` training with all four terms; every combination of
options and shards that cannot work is refused before any work."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.shards import MANIFEST_NAME, ShardReader, read_manifest, shard_name
from common.errors import DataError
from common.sources.synth.config import config_for
from common.sources.synth.generate import generate
from stylegen.cli import app
from stylegen.render import RenderInputs, RenderOptions, StyleKey, open_renderer
from stylegen.render_run import prepare_out_dir
from tests.base import (
    SIZE,
    cam_by_hand,
    image_by_hand,
    pfm_by_hand,
    read_log,
    settings,
    split_and_shards,
    write_render_models,
    write_style_shards,
    write_test_split,
)
from trainer.config import build_config
from trainer.loop import fit
from trainer.objective import LABELED_GROUPS, SemiSupervisedObjective

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def target_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The `test` profile imaged in the `dusk` domain: the target domain (same scene names and geometry)."""
    root = tmp_path_factory.mktemp("target") / "dusk"
    generate(root, dataclasses.replace(config_for("test"), domain="dusk"), progress=False)
    return root


@pytest.fixture(scope="module")
def models(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_render_models(MVSDataset(synth_root, load_depth=False, size=SIZE), tmp_path_factory.mktemp("models"))


def render_args(data: Path, models: tuple[Path, Path], out: Path, *extra: str) -> list[str]:
    return [
        "render", "--data", str(data), "--ae", str(models[0]), "--spn", str(models[1]), "--out", str(out),
        "--size", "x".join(map(str, SIZE)), "--variants", "1", "--samples-per-shard", "8", "--threads", "1",
        "--no-measure", "--no-progress", *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def uda_shards(synth_root, target_root, models, tmp_path_factory) -> Path:
    """Every sample of the source rendered in the styles of the target (`--labels all --style-data`)."""
    out = tmp_path_factory.mktemp("uda") / "shards"
    args = render_args(synth_root, models, out, "--labels", "all", "--style-data", str(target_root))
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def split_inputs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A split of the source and shards rendered for its labeled units (styles: its unlabeled units)."""
    return split_and_shards(synth_root, tmp_path_factory.mktemp("split"))


# ------------------------------------------------------------------------------------------------ render


def test_render_takes_every_source_sample_and_styles_from_every_target_sample(
    synth_root, target_root, models, uda_shards
):
    source = MVSDataset(synth_root, load_depth=False, size=SIZE)
    target = MVSDataset(target_root, load_depth=False, size=SIZE, num_views=2)
    manifest = read_manifest(uda_shards)
    identity = manifest.config["identity"]
    assert manifest.split_fingerprint is None and identity["labels"] == "all"
    assert manifest.dataset_fingerprint == source.fingerprint()
    assert source.fingerprint() == target.fingerprint()  # one geometry, two domains
    assert identity["style_dataset_fingerprint"] == target.imaging_fingerprint() != source.imaging_fingerprint()
    reader = ShardReader(uda_shards)
    assert reader.keys() == sorted({(s, r, light) for s, r, _, light in source.keys})
    target_keys = {(s, r, light) for s, r, _, light in target.keys}
    styles = {(x.style_scene, x.style_view, x.style_light) for x in reader}
    assert styles <= target_keys and len(styles) > 1

    inputs = RenderInputs(synth_root, None, *models, style_data=target_root)
    renderer = open_renderer(inputs, RenderOptions(size=SIZE, variants=1, samples_per_shard=8, labels="all"))
    assert renderer.config == identity
    job = renderer.jobs[0]
    style = renderer.style_image(job.style)
    index = [(s, r, light) for s, r, _, light in target.keys].index(tuple(job.style))
    own = source[[(s, r, light) for s, r, _, light in source.keys].index(tuple(job.style))]["imgs"][:1]
    assert torch.equal(style, target[index]["imgs"][:1]) and not torch.equal(style, own)  # dusk, not the source
    stored = reader.get(*job.key, job.variant)
    assert np.array_equal(renderer.render(job).images, stored.images)


def test_render_identity_tells_style_sources_apart(synth_root, target_root, models, uda_shards, tmp_path):
    options = RenderOptions(size=SIZE, variants=1, samples_per_shard=8, labels="all")
    itself = open_renderer(RenderInputs(synth_root, None, *models, style_data=synth_root), options)
    assert itself.config["style_dataset_fingerprint"] == MVSDataset(synth_root).imaging_fingerprint()
    with pytest.raises(DataError, match="another render configuration"):
        prepare_out_dir(uda_shards, itself.config, force=False)
    target_list = dataclasses.replace(options, style_list="all")
    other = open_renderer(RenderInputs(synth_root, None, *models, style_data=target_root), target_list)
    assert (
        other.config["style_dataset_fingerprint"]
        != read_manifest(uda_shards).config["identity"]["style_dataset_fingerprint"]
    )


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (("--labels", "all"), "--labels all leaves no unlabeled units to take styles from"),
        (("--labels", "all", "--split", "SPLIT", "--style-data", "TARGET"), "--labels all renders every sample"),
        (("--style-data", "TARGET"), "--labels split renders a split's labeled units: pass --split"),
        (("--labels", "some", "--style-data", "TARGET"), "labels"),
    ],
)
def test_render_refuses_options_that_do_not_go_together(
    synth_root, target_root, models, split_inputs, tmp_path, extra, match
):
    names = {"SPLIT": str(split_inputs[0]), "TARGET": str(target_root)}
    out = tmp_path / "shards"
    result = CliRunner().invoke(app, render_args(synth_root, models, out, *(names.get(x, x) for x in extra)))
    assert result.exit_code != 0 and match in result.output, result.output
    assert not out.exists() or not any(out.iterdir())


def test_render_style_data_with_a_split_keeps_the_split_and_records_the_target(
    synth_root, target_root, models, split_inputs
):
    inputs = RenderInputs(synth_root, split_inputs[0], *models, style_data=target_root)
    renderer = open_renderer(inputs, RenderOptions(size=SIZE, variants=1))
    target = MVSDataset(target_root, load_depth=False, num_views=2)
    assert renderer.config["split_fingerprint"] is not None and renderer.config["labels"] == "split"
    assert renderer.config["style_dataset_fingerprint"] == target.imaging_fingerprint()
    assert {job.style for job in renderer.jobs} <= {StyleKey(s, r, light) for s, r, _, light in target.keys}


# ------------------------------------------------------------------------------------------------- train


def test_labels_all_with_unlabeled_target_and_target_styled_shards_trains_all_four_terms(
    synth_root, target_root, uda_shards, tmp_path
):
    run = settings(synth_root, tmp_path, labels="all", unlabeled_data=str(target_root), shards=str(uda_shards))
    result = fit(build_config(cli={**run, "max_steps": 2}))
    assert result.global_step == 2 and result.skipped_steps == 0
    for record in read_log(tmp_path):
        assert {"sup", "photo", "consis", "style"} <= set(record)
        assert all(np.isfinite(record[name]) for name in ("sup", "photo", "consis", "style", "total"))
        # the same labeled samples and GT, other images: the target-styled ones, not the samples' own
        assert record["style"] > 0 and record["style"] != pytest.approx(record["sup"], rel=1e-3)


def expect_refusal(config_settings: dict, error: type[Exception], match: str, path: Path | None = None) -> None:
    """fit refuses (``error`` matching ``match``; a DataError naming ``path``) before anything is written."""
    config = build_config(cli=config_settings)
    with pytest.raises(error, match=match) as caught:
        fit(config)
    if path is not None:
        assert caught.value.path == path
    assert not Path(config.out, "log.jsonl").exists() and not list(Path(config.out).glob("*.ckpt"))


def test_refuses_a_split_with_unlabeled_data(synth_root, target_root, split_inputs, tmp_path):
    run = settings(synth_root, tmp_path, split=str(split_inputs[0]), unlabeled_data=str(target_root), terms="sup")
    expect_refusal(run, ValueError, "--labels split takes its unlabeled stream from the split's unlabeled units")


def test_refuses_the_style_term_without_shards(synth_root, target_root, tmp_path):
    run = settings(synth_root, tmp_path, labels="all", unlabeled_data=str(target_root), terms="sup,style")
    expect_refusal(run, ValueError, "the style term needs --shards")


def test_refuses_the_style_term_without_labeled_samples(synth_root, uda_shards, tmp_path):
    run = settings(synth_root, tmp_path, labels="none", terms="photo,style", shards=str(uda_shards))
    expect_refusal(run, ValueError, "'style' cannot be trained: --labels none has no labeled samples")


def test_refuses_split_shards_for_labels_all(synth_root, split_inputs, tmp_path):
    shards = split_inputs[1]
    run = settings(synth_root, tmp_path, labels="all", shards=str(shards))
    expect_refusal(run, DataError, "rendered for a split's labeled units", shards / MANIFEST_NAME)


def test_refuses_labels_all_shards_for_a_split(synth_root, split_inputs, uda_shards, tmp_path):
    run = settings(synth_root, tmp_path, split=str(split_inputs[0]), shards=str(uda_shards), terms="sup,style")
    expect_refusal(run, DataError, "rendered for every sample", uda_shards / MANIFEST_NAME)


def test_refuses_shards_whose_styles_are_not_the_unlabeled_data(synth_root, target_root, uda_shards, tmp_path):
    run = settings(synth_root, tmp_path, labels="all", unlabeled_data=str(synth_root), shards=str(uda_shards))
    expect_refusal(run, DataError, "styles come from another dataset", uda_shards / MANIFEST_NAME)


def test_refuses_split_styled_shards_with_unlabeled_data(synth_root, target_root, uda_shards, tmp_path):
    """Shards whose styles are a split's unlabeled units (no style dataset recorded) cannot serve a target."""
    shards = copy_manifest(uda_shards, tmp_path / "no-style", identity={"style_dataset_fingerprint": None})
    run = settings(synth_root, tmp_path / "run", labels="all", unlabeled_data=str(target_root), shards=str(shards))
    expect_refusal(run, DataError, "styles come from the split's unlabeled units", shards / MANIFEST_NAME)


def test_refuses_shards_of_another_dataset(synth_root, uda_shards, tmp_path):
    shards = copy_manifest(uda_shards, tmp_path / "other", dataset_fingerprint="0" * 64)
    run = settings(synth_root, tmp_path / "run", labels="all", shards=str(shards))
    expect_refusal(run, DataError, "rendered for another dataset than", shards / MANIFEST_NAME)


def copy_manifest(shards: Path, folder: Path, identity: dict | None = None, **changes: object) -> Path:
    """A shard folder linking ``shards``' files, whose manifest has ``changes`` and its render identity
    ``identity``'s."""
    folder.mkdir()
    body = {**json.loads((shards / MANIFEST_NAME).read_text()), **changes}
    body["config"]["identity"].update(identity or {})
    for entry in body["shards"]:
        (folder / entry["name"]).symlink_to(shards / entry["name"])
    (folder / MANIFEST_NAME).write_text(json.dumps(body))
    assert (folder / shard_name(0)).exists()
    return folder


# ------------------------------------------------------------------- what the objective is handed


def test_the_objective_receives_the_dataset_files_and_the_shards_bytes(synth_root, tmp_path, monkeypatch):
    """A real 4-term run at the images' own 64x64 (no resize): every tensor the objective's forward receives
    (images, cameras, GT depth and mask, style images) equals what the files hold, read by hand: the PNGs,
    the cam.txt lines, the depth PFMs and mask PNGs, and each sample's group in the shard HDF5 file."""
    split = write_test_split(synth_root, tmp_path / "split.json")
    shards = write_style_shards(synth_root, split, tmp_path / "shards", (64, 64))
    seen: list[tuple[str, dict]] = []
    forward = SemiSupervisedObjective.forward

    def recording(self, group, batch, augmented=None, target=None):
        seen.append((group, batch))
        return forward(self, group, batch, augmented, target)

    monkeypatch.setattr(SemiSupervisedObjective, "forward", recording)
    run = settings(synth_root, tmp_path / "run", size="64x64", split=str(tmp_path / "split.json"))
    fit(build_config(cli={**run, "shards": str(shards), "max_steps": 2}))

    labeled_units, unlabeled_units = set(split.labeled), set(split.unlabeled)
    streams = {"labeled": 0, "unlabeled": 0}
    for group, batch in seen:
        stream = "labeled" if group in LABELED_GROUPS else "unlabeled"
        streams[stream] += 1
        for b, scene in enumerate(batch["scene"]):
            ref, light = int(batch["ref_view"][b]), int(batch["light"][b])
            views = [ref, *batch["src_views"][b].tolist()]
            assert batch["unit_id"][b] in (labeled_units if stream == "labeled" else unlabeled_units)
            folder = synth_root / scene
            for v, view in enumerate(views):
                image = image_by_hand(folder / "images" / f"{view:08d}_{light}.png")
                np.testing.assert_array_equal(batch["imgs"][b, v].permute(1, 2, 0).numpy(), image)
                extrinsic, intrinsic, _ = cam_by_hand(folder / "cams" / f"{view:08d}_cam.txt")
                for stage, scale in (("stage1", 0.25), ("stage2", 0.5), ("stage3", 1.0)):
                    matrices = batch["proj_matrices"][stage][b, v].double().numpy()
                    np.testing.assert_allclose(matrices[0], extrinsic, rtol=1e-6, atol=1e-5)
                    np.testing.assert_allclose(matrices[1, :3, :3], np.diag([scale, scale, 1]) @ intrinsic, rtol=1e-6)
            if stream == "unlabeled":
                continue
            depth, _ = pfm_by_hand(folder / "depths" / f"{ref:08d}.pfm")
            mask = cv2.imread(str(folder / "masks" / f"{ref:08d}.png"), cv2.IMREAD_GRAYSCALE) > 127
            valid = mask & np.isfinite(depth) & (depth > 0)
            np.testing.assert_array_equal(batch["mask"]["stage3"][b].numpy(), valid.astype(np.float32))
            np.testing.assert_array_equal(batch["depth"]["stage3"][b].numpy(), np.where(valid, depth, 0))
            with h5py.File(shards / shard_name(0), "r") as shard:
                variants = [g for name, g in shard.items() if name.startswith(f"{scene}|{ref:08d}|{light}|")]
                stored = [g["images"][()] for g in variants]
            received = np.rint(batch["style_imgs"][b].permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
            assert any(np.array_equal(received, images[: len(views)]) for images in stored), (scene, ref, light)
            assert not np.array_equal(received / 255.0, batch["imgs"][b].permute(0, 2, 3, 1).numpy())
    assert streams["labeled"] >= 2 and streams["unlabeled"] >= 2
