"""`trainer fit` (trainer.loop and the modules it assembles, trainer.config): short real runs on the synthetic dataset in every label mode,
the log and checkpoint layout, the lr schedule and epoch definition against hand computations, the refusals
of bad input (each names its file), non-finite handling with a real divergence, and config precedence."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from typer.testing import CliRunner

from common.data.datasets import MVSDataset
from common.data.shards import MANIFEST_NAME, shard_name
from common.data.splits import Split, read_split, write_split
from common.errors import DataError
from common.runtime.seeding import seeded_generator
from common.settings import read_config_file
from tests.base import SIZE, read_log, settings, split_and_shards
from trainer.augment import AugmentConfig, augment_views
from trainer.checkpoint import CHECKPOINT_FORMAT, LAST_CHECKPOINT, epoch_checkpoint_name, newest_checkpoint
from trainer.cli import app
from trainer.config import FitConfig, build_config
from trainer.data import LabeledSamples
from trainer.loop import NonFiniteLoss, TrainingLoop, fit
from trainer.losses import parse_terms
from trainer.model import CascadeMVSNet, load_checkpoint
from trainer.objective import LABELED_GROUPS, MicroBatch, SemiSupervisedObjective, stage_images
from trainer.schedule import BatchPlan, lr_factor, micro_batches, steps_per_epoch, stream_order

pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def inputs(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return split_and_shards(synth_root, tmp_path_factory.mktemp("inputs"))


@pytest.fixture
def split_path(inputs: tuple[Path, Path]) -> Path:
    return inputs[0]


@pytest.fixture
def shards(inputs: tuple[Path, Path]) -> Path:
    return inputs[1]


# ------------------------------------------------------------------------------------------ real runs


@pytest.mark.parametrize(
    ("labels", "terms", "expected"),
    [
        ("split", None, ("sup", "photo", "consis", "style")),
        ("split", "sup,photo,consis", ("sup", "photo", "consis")),
        ("none", None, ("photo", "consis")),
        ("none", "photo", ("photo",)),
        ("all", None, ("sup",)),
        ("split", "sup,pi", ("sup", "pi")),  # the Pi-model baseline
    ],
)
def test_label_modes_and_terms_train_and_log(synth_root, split_path, shards, tmp_path, labels, terms, expected):
    extra = {"split": str(split_path)} if labels == "split" else {}
    if labels == "split" and terms is None:
        extra["shards"] = str(shards)
    config = build_config(cli=settings(synth_root, tmp_path, labels=labels, terms=terms, max_steps=2, **extra))
    result = fit(config)
    assert result.global_step == 2 and result.skipped_steps == 0
    log = read_log(tmp_path)
    assert [r["step"] for r in log] == [1, 2]
    for record in log:
        assert set(record) == {"step", "epoch", "lr", "total", "grad_norm", "seconds", "skipped", *expected}
        assert all(math.isfinite(record[name]) for name in (*expected, "total", "grad_norm"))
        weights = {"sup": 1.0, "photo": 1.0, "consis": 0.1, "style": 1.0, "pi": 1.0}
        assert record["total"] == pytest.approx(sum(weights[n] * record[n] for n in expected), rel=1e-6)
        assert record["skipped"] is False
    assert json.loads((tmp_path / "config.json").read_text())["labels"] == labels


def test_each_pass_group_runs_only_the_passes_its_terms_need(synth_root, split_path, shards):
    split = read_split(split_path)
    labeled = LabeledSamples(MVSDataset(synth_root, units=split.labeled, size=SIZE), None)
    unlabeled = MVSDataset(synth_root, units=split.unlabeled, size=SIZE, load_depth=False)
    model = CascadeMVSNet()
    calls: list[tuple[bool, int]] = []  # per model call: grad enabled, batch size
    model.register_forward_hook(lambda module, args, out: calls.append((torch.is_grad_enabled(), len(args[0]))))
    config = build_config(cli=settings(synth_root, Path("unused")))
    undetached = build_config(cli=settings(synth_root, Path("unused"), consis_detach=False))
    batched = build_config(cli=settings(synth_root, Path("unused"), pass_batching="batched"))
    sequential = build_config(cli=settings(synth_root, Path("unused"), pass_batching="sequential"))
    lab = torch.utils.data.default_collate([labeled[(0, 0)]])
    lab["style_imgs"] = lab["imgs"].flip(2)
    unl = torch.utils.data.default_collate([unlabeled[0]])
    micro = MicroBatch(lab, unl, unl["imgs"] * 0.9, torch.stack([unl["imgs"] * 0.8, unl["imgs"] * 1.1]))
    cases = [
        ("sup", config, ["sup"], [(True, 1)]),
        ("sup,style", batched, ["labeled"], [(True, 2)]),  # one batch of two: the style variant and the sample
        ("sup,style", sequential, ["style", "sup"], [(True, 1), (True, 1)]),  # one pass each
        ("photo", config, ["photo"], [(True, 1)]),
        ("consis", config, ["consis"], [(False, 1), (True, 1)]),  # a no-grad clean pass (the target)
        ("photo,consis", config, ["photo", "consis"], [(True, 1), (True, 1)]),  # photo's pass is the target
        ("photo,consis", undetached, ["photo+consis"], [(True, 1), (True, 1)]),
        ("sup,photo,consis,style", batched, ["photo", "consis", "labeled"], [(True, 1), (True, 1), (True, 2)]),
        ("sup,pi", config, ["pi", "sup"], [(True, 1), (True, 1), (True, 1)]),  # both augmented passes, one group
        ("photo,pi", config, ["photo", "pi"], [(True, 1), (True, 1), (True, 1)]),
    ]
    for text, fit_config, groups, passes in cases:
        objective = SemiSupervisedObjective(model, parse_terms(text), fit_config, None)
        assert objective.groups() == groups
        calls.clear()
        names: set[str] = set()
        target = None
        for group in groups:
            batch = micro.labeled if group in LABELED_GROUPS else micro.unlabeled
            result = objective(group, batch, micro.augmented_for(group), target)
            target = result.get("target")
            names |= set(result) - {"loss", "target"}
        assert names == set(text.split(","))
        assert calls == passes, text


def test_the_augmentations_are_drawn_under_their_recorded_keys(synth_root):
    """L_consis's copy under (seed, "augment", global step, slot), L_pi's two under (seed, "pi", global step,
    slot, side 0 / 1): distinct draws, each reproduced from its key alone; None for a term that is off."""
    config = build_config(cli=settings(synth_root, Path("unused"), seed=4))
    imgs = torch.utils.data.default_collate([MVSDataset(synth_root, size=SIZE, load_depth=False)[0]])["imgs"]

    def augmentations(terms: str) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        data = SimpleNamespace(terms=parse_terms(terms))  # all TrainingLoop.augmentations reads of the loop
        return TrainingLoop.augmentations(SimpleNamespace(data=data, config=config), {"imgs": imgs}, 7, 3)

    consis, pi = augmentations("photo,consis,pi")
    drawn = [augment_views(imgs, AugmentConfig(), seeded_generator(4, *key)) for key in KEYS]
    assert torch.equal(consis, drawn[0]) and torch.equal(pi, torch.stack(drawn[1:])) and pi.shape[0] == 2
    assert not torch.equal(pi[0], pi[1]) and not torch.equal(pi[0], consis)
    assert augmentations("sup,pi")[0] is None and augmentations("photo,consis")[1] is None


KEYS = (("augment", 7, 3), ("pi", 7, 3, 0), ("pi", 7, 3, 1))  # global step 7, slot 3


@pytest.mark.parametrize("batching", ["batched", "sequential"])
def test_the_unstyled_control_is_a_second_sup_pass_and_jitter_a_recorded_draw(
    synth_root, split_path, tmp_path, batching
):
    """--style-images unstyled: L_style reads the labeled images, so at the first step (the same weights)
    it equals L_sup; jitter: L_consis's augmentation of them under (seed, "style-jitter", step, slot), so it
    differs; neither reads shards, and --shards beside a control is refused."""
    base = dict(split=str(split_path), terms="sup,style", max_steps=1, pass_batching=batching)
    fit(build_config(cli=settings(synth_root, tmp_path / "unstyled", style_images="unstyled", **base)))
    first = read_log(tmp_path / "unstyled")[0]
    assert first["style"] == pytest.approx(first["sup"], rel=1e-5)
    fit(build_config(cli=settings(synth_root, tmp_path / "jitter", style_images="jitter", **base)))
    jittered = read_log(tmp_path / "jitter")[0]
    assert jittered["sup"] == pytest.approx(first["sup"], rel=1e-6) and jittered["style"] != pytest.approx(first["sup"])
    labeled = {"imgs": MVSDataset(synth_root, size=SIZE)[0]["imgs"][None]}
    config = build_config(cli=settings(synth_root, Path("unused"), seed=4, style_images="jitter"))
    loop = SimpleNamespace(data=SimpleNamespace(terms=parse_terms("sup,style")), config=config)
    TrainingLoop.add_control_style_images(loop, labeled, 7, 3)
    drawn = augment_views(labeled["imgs"], AugmentConfig(), seeded_generator(4, "style-jitter", 7, 3))
    assert torch.equal(labeled["style_imgs"], drawn)
    with pytest.raises(ValueError, match="drop --shards"):
        fit(build_config(cli=settings(synth_root, tmp_path / "x", style_images="unstyled", shards="s", **base)))


def test_checkpoints_official_layout_epochs_and_lr_schedule(synth_root, tmp_path):
    # labels all: 20 samples, batch 4 -> 5 steps per epoch; 6 steps cross into epoch 1
    config = build_config(
        cli=settings(
            synth_root, tmp_path, labels="all", batch_size=4, max_steps=6, checkpoint_every=2,
            warmup_steps=4, milestones="1", lr=1e-3,
        )
    )  # fmt: skip
    result = fit(config)
    assert result.global_step == 6 and result.epoch == 1
    assert sorted(p.name for p in tmp_path.glob("*.ckpt")) == [LAST_CHECKPOINT, epoch_checkpoint_name(0)]
    epoch_end = torch.load(tmp_path / "model_000000.ckpt", weights_only=True)
    last = torch.load(tmp_path / LAST_CHECKPOINT, weights_only=True)
    assert {"epoch", "model", "optimizer"} <= set(epoch_end)
    assert {"scheduler", "global_step", "rng", "config", "fingerprints", "nonfinite"} <= set(epoch_end)
    assert epoch_end["format"] == CHECKPOINT_FORMAT and epoch_end["epoch"] == 0 and epoch_end["global_step"] == 5
    assert last["epoch"] == 1 and last["global_step"] == 6 and last["steps_per_epoch"] == 5
    assert newest_checkpoint(tmp_path) == tmp_path / LAST_CHECKPOINT
    model = CascadeMVSNet()
    model.load_state_dict(load_checkpoint(tmp_path / LAST_CHECKPOINT), strict=True)
    model.load_state_dict(last["model"], strict=True)
    for name, value in result.model.state_dict().items():
        assert torch.equal(value, last["model"][name]), name
    log = read_log(tmp_path)
    assert [r["epoch"] for r in log] == [0, 0, 0, 0, 0, 1]
    # CasMVSNet's WarmupMultiStepLR by hand: iteration t uses lr * (1/3 (1 - t/4) + t/4) for t < 4, then lr,
    # halved from iteration 5 = the milestone "after epoch 1" x 5 steps per epoch
    expected = [1e-3 * (1 / 3 * (1 - t / 4) + t / 4) for t in range(4)] + [1e-3, 0.5e-3]
    assert [r["lr"] for r in log] == pytest.approx(expected, rel=1e-12)


def test_lr_factor_against_hand_computation():
    milestones = [100, 120, 140]
    for step, want in [(0, 1 / 3), (250, 1 / 3 * 0.5 + 0.5), (499, 1 / 3 * (1 / 500) + 499 / 500), (500, 1.0)]:
        assert lr_factor(step, [1000], 0.5, 500, 1 / 3) == pytest.approx(want, rel=1e-12)
    assert [lr_factor(s, milestones, 0.5, 0, 1 / 3) for s in (99, 100, 119, 120, 140, 10**6)] == [
        1.0, 0.5, 0.5, 0.25, 0.125, 0.125,
    ]  # fmt: skip


def test_epoch_length_stream_order_and_micro_batch_roles():
    assert steps_per_epoch(10, 27, 4) == 7 and steps_per_epoch(12, 3, 4) == 3 and steps_per_epoch(0, 5, 1) == 5
    order = stream_order(seed=3, stream="unlabeled", length=5, epoch=0, count=12)
    assert sorted(order[:5]) == list(range(5)) and sorted(order[5:10]) == list(range(5))  # a fresh shuffle per cycle
    assert order[:5] != order[5:10] or order[5:10] != order[10:] + order[:3]
    assert order == stream_order(3, "unlabeled", 5, 0, 12)  # a pure function of its arguments
    assert order != stream_order(3, "unlabeled", 5, 1, 12) and order != stream_order(4, "unlabeled", 5, 0, 12)
    # rank r of two processes takes the micro-batch that micro-batch r of one process with accumulate 2 takes
    single = micro_batches(BatchPlan(1, 2, 1), 0, "labeled", 7, 0, range(3), rank=0, styled=True)
    ranks = [micro_batches(BatchPlan(1, 1, 2), 0, "labeled", 7, 0, range(3), rank=r, styled=True) for r in (0, 1)]
    assert single[0::2] == ranks[0] and single[1::2] == ranks[1]
    flat = [item for batch in single for item in batch]
    assert [index for index, _ in flat] == stream_order(0, "labeled", 7, 0, 6)


def test_stage_images_box_filter_centred_on_the_stage_pixel_grid():
    imgs = torch.rand(1, 2, 3, 16, 12, dtype=torch.float64)
    for scale in (2, 4):
        small = stage_images(imgs, scale)
        assert small.shape == (1, 2, 3, 16 // scale, 12 // scale)
        r = scale // 2
        for i, j in [(0, 0), (1, 2), (16 // scale - 1, 12 // scale - 1)]:
            rows = slice(max(scale * i - r, 0), scale * i + r + 1)
            cols = slice(max(scale * j - r, 0), scale * j + r + 1)
            want = imgs[0, :, :, rows, cols].mean(dim=(-1, -2))
            torch.testing.assert_close(small[0, :, :, i, j], want)
    assert stage_images(imgs, 1) is imgs


# ----------------------------------------------------------------------------------------------- refusals


def expect_refusal(config_settings: dict, path: Path, match: str) -> None:
    """fit refuses with a DataError naming ``path`` before anything is written."""
    config = build_config(cli=config_settings)
    with pytest.raises(DataError, match=match) as caught:
        fit(config)
    assert caught.value.path == path
    assert not Path(config.out, "log.jsonl").exists() and not list(Path(config.out).glob("*.ckpt"))


def test_refuses_a_split_of_another_dataset(synth_root, split_path, tmp_path):
    other = tmp_path / "other.json"
    split = read_split(split_path)
    write_split(other, Split(split.labeled, split.unlabeled, 0.5, "scenes", 0, "f" * 64))
    expect_refusal(settings(synth_root, tmp_path / "run", split=str(other), terms="sup"), other, "made for dataset")


def test_refuses_labeled_samples_without_gt_depth(synth_root, tmp_path):
    root = tmp_path / "nogt"
    for scene in (synth_root / "lists" / "train.txt").read_text().split():
        for part in ("images", "cams", "pair.txt"):
            (root / scene).mkdir(parents=True, exist_ok=True)
            (root / scene / part).symlink_to(synth_root / scene / part)
    shutil.copytree(synth_root / "lists", root / "lists")
    expect_refusal(settings(root, tmp_path / "run", labels="all"), root, "need GT depth")


def test_refuses_unusable_shards(synth_root, split_path, shards, tmp_path):
    base = settings(synth_root, tmp_path / "run", split=str(split_path))
    manifest = json.loads((shards / MANIFEST_NAME).read_text())

    def variant(name: str, **changes: object) -> Path:
        folder = tmp_path / name
        folder.mkdir()
        (folder / shard_name(0)).symlink_to(shards / shard_name(0))
        (folder / MANIFEST_NAME).write_text(json.dumps({**manifest, **changes}))
        return folder

    size = variant("size", image_size=[64, 64])
    expect_refusal({**base, "shards": str(size)}, size / MANIFEST_NAME, "style images are 64x64 but --size is 32x32")
    split = variant("split", split_fingerprint="0" * 64)
    expect_refusal({**base, "shards": str(split)}, split / MANIFEST_NAME, "another split")
    entries = [{**manifest["shards"][0], "samples": manifest["shards"][0]["samples"][4:]}]
    partial = variant("partial", shards=entries)
    expect_refusal({**base, "shards": str(partial)}, partial / MANIFEST_NAME, "2 of 10 labeled samples have no style")


def test_refuses_an_init_checkpoint_for_another_architecture(synth_root, tmp_path):
    state = CascadeMVSNet().state_dict()
    state.pop("feature.conv0.0.conv.weight")
    state["extra.weight"] = torch.zeros(1)
    bad = tmp_path / "bad.ckpt"
    torch.save({"epoch": 0, "model": state}, bad)
    run = settings(synth_root, tmp_path / "run", labels="all", init=str(bad))
    expect_refusal(run, bad, "missing keys: feature.conv0.0.conv.weight; unexpected keys: extra.weight")


def test_refuses_terms_the_streams_cannot_feed_and_an_unasked_resume(synth_root, split_path, tmp_path):
    with pytest.raises(ValueError, match="needs --shards"):
        fit(build_config(cli=settings(synth_root, tmp_path, split=str(split_path))))
    with pytest.raises(ValueError, match="'sup' cannot be trained"):
        fit(build_config(cli=settings(synth_root, tmp_path, labels="none", terms="sup,photo")))
    with pytest.raises(ValueError, match="needs --split"):
        fit(build_config(cli=settings(synth_root, tmp_path, terms="sup")))
    fit(build_config(cli=settings(synth_root, tmp_path, labels="all", max_steps=1)))
    with pytest.raises(DataError, match="pass --resume"):
        fit(build_config(cli=settings(synth_root, tmp_path, labels="all", max_steps=2)))
    with pytest.raises(DataError, match="other settings: lr") as caught:
        fit(build_config(cli=settings(synth_root, tmp_path, labels="all", max_steps=2, lr=0.5)), resume=True)
    assert caught.value.path == tmp_path / LAST_CHECKPOINT


# -------------------------------------------------------------------------------------------- non-finite


def test_non_finite_steps_are_skipped_then_stop_the_run_keeping_the_last_good_checkpoint(synth_root, tmp_path):
    # an absurd learning rate: the first Adam step moves weights by ~1e29, the next forward overflows
    args = ["fit", "--data", str(synth_root), "--out", str(tmp_path), "--size", "32x32", "--labels", "all"]
    args += ["--lr", "1e30", "--max-nonfinite", "3", "--checkpoint-every", "1", "--max-steps", "8", "--no-tensorboard"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 3, result.output
    assert "3 non-finite steps in a row" in result.output
    log = read_log(tmp_path)
    assert [r["skipped"] for r in log] == [False, True, True, True]
    assert all(r["sup"] is None and r["total"] is None for r in log[1:])
    kept = torch.load(tmp_path / LAST_CHECKPOINT, weights_only=True)
    assert kept["global_step"] == 1 and kept["nonfinite"] == {"skipped_total": 0, "in_a_row": 0}
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())
    with pytest.raises(NonFiniteLoss, match="non-finite steps in a row .*lower --lr"):
        fit(build_config(cli=settings(synth_root, tmp_path, labels="all", lr=1e30, max_nonfinite=3)), resume=True)


# ---------------------------------------------------------------------------------------------- config


def test_config_precedence_defaults_profile_file_cli(tmp_path):
    file = tmp_path / "run.toml"
    file.write_text('epochs = 3\nlr = 0.5\nmilestones = [2]\nsize = "96x64"\n[augment]\nblur_prob = 0.0\n')
    config = build_config(profile="demo", config_file=file, cli={"lr": 0.25, "data": "D", "out": "O", "seed": None})
    assert config.lr == 0.25  # CLI over file
    assert (config.epochs, config.milestones, config.size) == (3, (2.0,), (96, 64))  # file over profile
    assert config.warmup_steps == 20 and config.max_steps == 200  # profile over defaults
    assert config.seed == 0 and config.consis_weight == 0.1 and config.batch_size == 1  # defaults
    assert config.augment_config().blur_prob == 0.0 and config.augment_config().brightness == 0.2
    dtu = build_config(profile="dtu", cli={"data": "D", "out": "O"})
    assert (dtu.size, dtu.epochs, dtu.milestones, dtu.warmup_steps, dtu.lr) == ((640, 512), 16, (10, 12, 14), 500, 1e-3)
    for text, match in [("lr = 'fast'\n", "lr must be a number"), ("speed = 1\n", "unknown setting"), ("lr =", "TOML")]:
        file.write_text(text)
        with pytest.raises(DataError, match=match) as caught:
            read_config_file(FitConfig, file)
        assert caught.value.path == file
    with pytest.raises(ValueError, match="no profile 'fast'"):
        build_config(profile="fast", cli={"data": "D", "out": "O"})
    with pytest.raises(ValueError, match="multiple of 32"):
        build_config(cli={"data": "D", "out": "O", "size": "100x64"})
