"""Opening a run's two sample streams from its config, with every open-time refusal.

The labeled stream (GT depth; with the style term, each sample also carries a style variant's images from
the shards) and the unlabeled stream (GT not loaded) follow the label mode: ``split`` (a `trainer split`
file: its labeled and unlabeled units), ``all`` (every sample labeled) or ``none`` (every sample
unlabeled); ``unlabeled_data`` adds the unlabeled stream to ``all`` (domain adaptation; refused with
``split``, whose unlabeled units are the stream, and with ``none``). Bad input (a split of another dataset
or naming units it lacks, labeled samples without GT or with no usable GT pixel at all, shards that do not
fit the run) is refused here, before any training, with a DataError naming the file; labeled units whose GT
cannot teach are warned about (:meth:`common.data.datasets.MVSDataset.check_labels`); a setting the streams cannot
serve, or terms all weighted zero, with a ValueError.

Shards fit a run when they were rendered for its labeled set (the same split; or, for ``all``, every sample
of the same dataset, ``stylegen render --labels all``) at its size and views, and, when the run has
``unlabeled_data``, with their styles taken from that dataset (``stylegen render --style-data``). The
fingerprints returned identify the data a checkpoint was trained on (:mod:`trainer.checkpoint`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from common.data.datasets import MVSDataset
from common.data.shards import MANIFEST_NAME, ShardReader
from common.data.splits import Split, check_split, read_split, split_fingerprint
from common.errors import DataError
from trainer.config import FitConfig
from trainer.losses import SDA_TERMS, Terms, parse_terms


class LabeledSamples(Dataset):
    """Labeled samples addressed by (index, style variant draw); with ``shards`` each sample also carries
    "style_imgs" (V, 3, H, W) float in [0, 1], its style variant number ``draw % variants``."""

    def __init__(self, dataset: MVSDataset, shards: ShardReader | None) -> None:
        self.dataset = dataset
        self.shards = shards

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, int]) -> dict:
        index, variant = item
        sample = self.dataset[index]
        if self.shards is not None:
            sample["style_imgs"] = style_images(self.shards, sample, variant)
        return sample


def style_images(shards: ShardReader, sample: dict, variant: int) -> torch.Tensor:
    """The style variant's images for ``sample`` as (V, 3, H, W) float /255; DataError naming the shard
    directory if its views or size do not match the sample."""
    views = (sample["ref_view"], *sample["src_views"].tolist())
    style = shards.get(sample["scene"], sample["ref_view"], sample["light"], variant)
    images = style.images[: len(views)]
    if tuple(style.view_ids[: len(views)]) != views:
        raise DataError(shards.directory, f"style sample {style.name} has views {style.view_ids}, expected {views}")
    if images.shape[1:3] != tuple(sample["imgs"].shape[-2:]):
        raise DataError(
            shards.directory, f"style sample {style.name} is {images.shape[2]}x{images.shape[1]} (WxH), the sample "
            f"{sample['imgs'].shape[-1]}x{sample['imgs'].shape[-2]}"
        )  # fmt: skip
    return torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float() / 255.0


@dataclass
class TrainingData:
    """The two streams (either may be None), the terms they support and what identifies them."""

    labeled: LabeledSamples | None
    unlabeled: MVSDataset | None
    terms: Terms
    fingerprints: dict[str, str | None]


def open_training_data(config: FitConfig) -> TrainingData:
    """Open the streams the label mode asks for and refuse bad input before any training (DataError naming
    the file): a split of another dataset, labeled samples without GT, unusable shards."""
    options = dict(
        num_views=config.num_views,
        size=tuple(config.size),
        num_depths=config.num_depths,
        interval_scale=config.interval_scale,
        rescale_depth_min=config.rescale_depth_min,
    )
    source = dict(list_name=config.list_name, layout=config.layout, **options)
    split, labeled, unlabeled = None, None, None
    check_label_mode(config)
    if config.labels == "split":
        if config.split is None:
            raise ValueError("--labels split needs --split SPLIT.json (made by `trainer split`)")
        split = read_split(config.split)
        everything = MVSDataset(config.data, load_depth=False, **source)
        check_split(split, everything.fingerprint(), config.split, everything.units())
        labeled = MVSDataset(config.data, units=split.labeled, **source)
        unlabeled = everything.subset(split.unlabeled)
        dataset_fingerprint = everything.fingerprint()
    else:
        if config.split is not None:
            raise ValueError(f"--labels {config.labels} uses every sample of --data; drop --split")
        everything = MVSDataset(config.data, load_depth=config.labels == "all", **source)
        labeled, unlabeled = (everything, None) if config.labels == "all" else (None, everything)
        dataset_fingerprint = everything.fingerprint()
    if labeled is not None and not labeled.has_depth:
        raise DataError(config.data, "labeled samples need GT depth, but their scenes have none (depths/ folders)")
    if config.unlabeled_data is not None:
        unlabeled = MVSDataset(
            config.unlabeled_data,
            list_name=config.unlabeled_list,
            layout=config.unlabeled_layout,
            load_depth=False,
            **options,
        )
    terms = resolve_terms(config, labeled is not None, unlabeled is not None)
    unlabeled_fingerprint = None if config.unlabeled_data is None else unlabeled.fingerprint()
    styles_wanted = None if config.unlabeled_data is None or not terms.style else unlabeled.imaging_fingerprint()
    reads_shards = terms.style and config.style_images == "shards"
    shards = open_shards(config, split, labeled, dataset_fingerprint, styles_wanted) if reads_shards else None
    if config.shards is not None and not reads_shards:
        raise ValueError(
            "--shards is only read by the style term with --style-images shards; "
            + ("drop --shards" if terms.style else "add style to --terms or drop --shards")
        )
    if terms.sup or terms.style:  # the terms that read GT; last, as it reads every labeled GT map
        labeled.check_labels()
    fingerprints = {
        "dataset": dataset_fingerprint,
        "unlabeled_dataset": unlabeled_fingerprint,
        "split": None if split is None else split_fingerprint(split),
        "shards": None if shards is None else shards.manifest.digest,
    }
    return TrainingData(None if labeled is None else LabeledSamples(labeled, shards), unlabeled, terms, fingerprints)


def check_label_mode(config: FitConfig) -> None:
    """ValueError for data options the label mode cannot use (before any dataset is read)."""
    if config.unlabeled_data is not None and config.labels == "none":
        raise ValueError("--labels none already makes every sample of --data unlabeled; drop --unlabeled-data")
    if config.unlabeled_data is not None and config.labels == "split":
        raise ValueError(
            "--labels split takes its unlabeled stream from the split's unlabeled units; --unlabeled-data would "
            "replace it: use --labels all --unlabeled-data ROOT (domain adaptation) or drop --unlabeled-data"
        )


def resolve_terms(config: FitConfig, has_labeled: bool, has_unlabeled: bool) -> Terms:
    """The terms to train with: ``config.terms``, or every term of Eq. 13 the label mode allows (style: with
    --labels split, with --shards, or with a control's --style-images; never the Pi-model's pi); ValueError for a term the streams cannot feed, and for terms all weighted zero
    (:func:`check_weighted`)."""
    terms = _chosen_terms(config, has_labeled, has_unlabeled)
    check_weighted(config, terms)
    return terms


def check_weighted(config: FitConfig, terms: Terms) -> None:
    """ValueError naming the weights when every term of ``terms`` is weighted zero (its weight, or all the
    stage weights it sums over: --stage-weights for sup and style, --photo-stage-weights for photo; consis
    reads stage 1 alone, pi stage 3): such a run would learn nothing."""
    weights = {
        "sup": (config.sup_weight * sum(config.stage_weights), "--sup-weight, --stage-weights"),
        "photo": (config.photo_weight * sum(config.photo_stage_weights), "--photo-weight, --photo-stage-weights"),
        "consis": (config.consis_weight, "--consis-weight"),
        "style": (config.style_weight * sum(config.stage_weights), "--style-weight, --stage-weights"),
        "pi": (config.pi_weight, "--pi-weight"),
    }
    chosen = [weights[name] for name in terms.names()]
    if all(weight == 0 for weight, _ in chosen):
        flags = "; ".join(flags for _, flags in chosen)
        raise ValueError(f"every loss term of this run ({terms}) is weighted zero ({flags}): it would learn nothing")


def _chosen_terms(config: FitConfig, has_labeled: bool, has_unlabeled: bool) -> Terms:
    no_unlabeled = None if has_unlabeled else "there is no unlabeled stream (use --labels split or --unlabeled-data)"
    why_not = {
        "sup": None if has_labeled else f"--labels {config.labels} has no labeled samples",
        "style": None if has_labeled else f"--labels {config.labels} has no labeled samples to style",
        "photo": no_unlabeled,
        "consis": no_unlabeled,
        "pi": no_unlabeled,
    }
    needs_shards = config.style_images == "shards"
    if config.terms is None:
        default_style = config.labels == "split" or config.shards is not None or not needs_shards
        terms = Terms(**{name: why_not[name] is None and (name != "style" or default_style) for name in SDA_TERMS})
        if terms.style and needs_shards and config.shards is None:
            raise ValueError(
                "the default terms include style, which needs --shards DIR (`stylegen render`); "
                "pass --terms sup,photo,consis to train without it"
            )
        return terms
    terms = parse_terms(config.terms)
    for name in terms.names():
        if why_not[name] is not None:
            raise ValueError(f"term {name!r} cannot be trained: {why_not[name]}")
    if terms.style and needs_shards and config.shards is None:
        raise ValueError("the style term needs --shards DIR (the output of `stylegen render`)")
    return terms


def open_shards(
    config: FitConfig,
    split: Split | None,
    labeled: MVSDataset,
    dataset_fingerprint: str,
    styles_wanted: str | None,
) -> ShardReader:
    """The shard directory, checked against the run (module doc): image size, views, the labeled set they
    were rendered for (``dataset_fingerprint``: :meth:`MVSDataset.fingerprint` of --data), the style source
    (``styles_wanted``: the unlabeled dataset's :meth:`MVSDataset.imaging_fingerprint`, None: any), a variant
    for every labeled sample. DataError naming its manifest otherwise."""
    reader = ShardReader(config.shards)
    manifest, path = reader.manifest, Path(config.shards) / MANIFEST_NAME
    identity = manifest.config.get("identity", {})
    if tuple(manifest.image_size) != tuple(config.size):
        raise DataError(
            path, f"style images are {'x'.join(map(str, manifest.image_size))} but --size is "
            f"{'x'.join(map(str, config.size))}; render the shards at the training size"
        )  # fmt: skip
    if manifest.num_views < config.num_views:
        raise DataError(path, f"style samples have {manifest.num_views} views, training uses {config.num_views}")
    if manifest.dataset_fingerprint != dataset_fingerprint:
        raise DataError(
            path, f"shards were rendered for another dataset than {config.data} (list {config.list_name!r})"
        )
    if split is not None and manifest.split_fingerprint is None:
        raise DataError(
            path, f"shards were rendered for every sample (stylegen render --labels all), not for the split "
            f"{config.split}; render them with --split"
        )  # fmt: skip
    if split is not None and manifest.split_fingerprint != split_fingerprint(split):
        raise DataError(path, f"shards were rendered for another split than {config.split}; render them for it")
    if split is None and manifest.split_fingerprint is not None:
        raise DataError(
            path, f"shards were rendered for a split's labeled units, but --labels {config.labels} labels every "
            "sample; render them with --labels all"
        )  # fmt: skip
    style_fingerprint = identity.get("style_dataset_fingerprint")
    if styles_wanted is not None and style_fingerprint != styles_wanted:
        source = "the split's unlabeled units" if style_fingerprint is None else "another dataset"
        raise DataError(
            path, f"the shards' styles come from {source}, not from --unlabeled-data {config.unlabeled_data} "
            f"(list {config.unlabeled_list!r}); render them with --style-data {config.unlabeled_data}"
        )  # fmt: skip
    wanted = sorted({(scene, ref, light) for scene, ref, _, light in labeled.keys})
    missing = reader.missing(wanted)
    if missing:
        scene, ref, light = missing[0]
        raise DataError(
            path, f"{len(missing)} of {len(wanted)} labeled samples have no style variant, e.g. {scene} view "
            f"{ref} light {light}"
        )  # fmt: skip
    return reader
