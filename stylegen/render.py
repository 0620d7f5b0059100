"""The render's jobs and its renderer: what `stylegen render` computes for one sample (SDA-MVS Eq. 9, 11).

For each labeled sample (scene, reference view, light), exactly as :class:`common.data.datasets.MVSDataset` gives it
at ``size`` with ``views`` views, and each variant k = 0..K-1: the style is the REFERENCE image of one style
sample, drawn by :func:`style_choice` (a pure function of the seed, the sample key and k); every view v becomes

    I^g_v = SPN(Dec(WCT(F(I^l_v), F(I^u_1))), guide = I^l_v)          (STM then GPM; ``gpm=False``: STM only)

with the style's statistics computed once per (sample, variant) and the V views stylised as one batch. Outputs
are clamped to [0, 1] and rounded to uint8.

Which samples (``labels``): ``split``: the labeled units of a ``trainer split`` file are rendered; ``all``: every
sample of the dataset (no split). Where the styles come from: the split's unlabeled units of the same dataset,
or (``style_data``) every sample of another dataset root, the target domain (SDA-MVS Table 5), its reference
images resized to the render size as the content is. ``labels="all"`` needs ``style_data``. The run's identity
records the label mode, the split's fingerprint (None for ``all``) and the style dataset's
:meth:`~common.data.datasets.MVSDataset.imaging_fingerprint` (None: the split's unlabeled units; it tells apart two
domains of one geometry), so that the trainer and a resume can tell shard sets apart.

Jobs are in sorted (scene, ref, light) order, variants inner, cut into fixed chunks of ``samples_per_shard``
(one chunk per shard). :class:`Renderer` holds the checked inputs (:func:`open_renderer`), the jobs, their
shards and the run's identity (``config``), and renders one job (:meth:`Renderer.render`) or every way the
self-measurement compares (:meth:`Renderer.compare`: RGB-WCT, STM only, STM + GPM). Writing the shards, resume
and workers: :mod:`stylegen.render_run`; the figures: :mod:`stylegen.measure`; contact sheets:
:mod:`stylegen.preview`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from common.data.datasets import MVSDataset
from common.data.io import Camera, to_uint8
from common.data.scene_checks import check_size
from common.data.shards import StyleSample, sample_name
from common.data.splits import check_split, read_split, split_fingerprint
from common.data.units import unit_id
from common.errors import DataError
from common.options import Layout, check_device_name, dataset_list_name, select_device
from common.runtime.json_values import canonical_json
from common.runtime.seeding import seeded_rng
from common.settings import check_settings, setting
from stylegen.autoencoder import AutoEncoder, load_autoencoder
from stylegen.options import check_levels, parse_levels, stm_levels
from stylegen.spn import SPN, load_spn
from stylegen.vgg import RGB_LEVEL, weights_sha256
from stylegen.wct import DEFAULT_CONTENT_REG, DEFAULT_EPS, STMShape, check_shape, check_shape_levels, stylize

RENDER_VERSION = 1
MODES = ("rgb", "stm", "stm+gpm")  # what the self-measurement compares with the original images
Echo = Callable[[str], None]  # where a command prints its lines (print, typer.echo)
RenderLabels = Literal["split", "all"]  # which samples are rendered: a split's labeled units, or every sample


class StyleKey(NamedTuple):
    """A labeled sample, or the style sample whose reference image is a style: (scene, reference view, light)."""

    scene: str
    ref_view: int
    light: int


# ---------------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class RenderInputs:
    """The files a render reads: dataset root, split (``trainer split``; None with ``labels="all"``), AE.pt
    (``fit-ae``), SPN.pt (``fit-spn``), and the root of the style dataset (None: the split's unlabeled units)."""

    data: Path
    split: Path | None
    ae: Path
    spn: Path
    style_data: Path | None = None


@dataclass(frozen=True)
class RenderOptions:
    """What the shards' contents depend on (besides the inputs' contents).

    variants: style copies K per labeled sample; levels: STM levels in the order run (coarse to fine, 0 = RGB
    WCT), None = the levels the SPN was trained for (SPN.pt's config; older files: the AE's decoder levels); shape:
    the STM's (:data:`stylegen.wct.STM_SHAPES`), None = the SPN's (older files: cascade); alpha: WCT blend; size: (W, H) of the images, multiples
    of 32 (the training size); views: reference + sources per sample (the training ``num_views`` or more);
    seed: of the style draws; samples_per_shard: samples per shard file; gpm: filter the STM output with the
    SPN (False: the STM-only ablation); layout, list_name: how to read ``data`` (as ``trainer split`` did);
    labels: which samples are rendered (module doc); style_layout, style_list: how to read the style dataset
    (``RenderInputs.style_data``); device: "auto" (CUDA when available), "cpu", "cuda", "cuda:1", ...
    """

    variants: int = setting(1, "Style-augmented copies K of every labeled sample.", min=1)
    levels: tuple[int, ...] | None = setting(
        None,
        "STM levels, coarse to fine, e.g. 5,4,3,2,1 or rgb (RGB WCT) (default: the SPN's).",
        parse=parse_levels,
        check=check_levels,
    )
    shape: STMShape | None = setting(
        None, "STM shape: cascade or progressive (WCT2: one pass of the deepest decoder) (default: the SPN's)."
    )
    alpha: float = setting(1.0, "WCT blend alpha (1: full style).", min=0.0, max=1.0)
    size: tuple[int, int] = setting((640, 512), "Image size WxH, multiples of 32: the training size.", check=check_size)
    views: int = setting(3, "Views per sample (reference + sources), at least the training's.", min=2)
    seed: int = setting(0, "Seed of the style draws.", min=0)
    samples_per_shard: int = setting(32, "Samples per shard file, the unit of resuming.", min=1)
    gpm: bool = setting(True, "Filter the STM output with the SPN (--no-gpm: STM only, the ablation).")
    layout: Layout = setting("auto", "Layout of --data (auto: detected).")
    list_name: str = setting(
        "train", "Scene list of --data (as `trainer split` used; 'all': every scene).", flag="--list"
    )
    labels: RenderLabels = setting(
        "split", "split: render the split's labeled units; all: every sample of --data (no split)."
    )
    style_layout: Layout = setting("auto", "Layout of --style-data (auto: detected).")
    style_list: str = setting("train", "Scene list of --style-data ('all': every scene).")
    device: str = setting(
        "auto", "Torch device: auto (CUDA when available, else the CPU), cpu, cuda or cuda:N.", check=check_device_name
    )

    def __post_init__(self) -> None:
        check_settings(self)


# ------------------------------------------------------------------------------------------------ jobs


@dataclass(frozen=True)
class StyleJob:
    """One style-augmented sample to render: the labeled sample, the variant and the style drawn for it."""

    key: StyleKey
    variant: int
    style: StyleKey

    @property
    def name(self) -> str:
        return sample_name(*self.key, self.variant)


def style_choice(seed: int, key: StyleKey, variant: int, count: int) -> int:
    """Index (0..count-1) of the style of ``variant`` of sample ``key``: a pure function of its arguments.

    A numpy Generator seeded by (seed, "render-style", scene, reference view, light) (:mod:`common.runtime.seeding`)
    permutes the ``count`` styles; variant k takes the k-th (cycling when K > count), so a sample's variants
    use distinct styles where there are enough.
    """
    if count < 1:
        raise ValueError("no style to choose from")
    order = seeded_rng(int(seed), "render-style", key[0], int(key[1]), int(key[2])).permutation(count)
    return int(order[variant % count])


def plan_jobs(labeled: Sequence[StyleKey], styles: Sequence[StyleKey], variants: int, seed: int) -> list[StyleJob]:
    """Every (labeled sample, variant), sorted keys then variants, with its style from ``styles`` (sorted)."""
    pool = sorted(set(styles))
    return [
        StyleJob(key, k, pool[style_choice(seed, key, k, len(pool))])
        for key in sorted(set(labeled))
        for k in range(variants)
    ]


def chunk_jobs(jobs: Sequence[StyleJob], per_shard: int) -> list[list[StyleJob]]:
    """Fixed consecutive chunks of ``per_shard`` jobs: shard i holds jobs [i * per_shard, (i + 1) * per_shard)."""
    return [list(jobs[i : i + per_shard]) for i in range(0, len(jobs), per_shard)]


def evenly_spaced(items: Sequence[Any], count: int) -> list[Any]:
    """Up to ``count`` items spread evenly over ``items`` (first and last included), in order."""
    if count <= 0 or not items:
        return []
    picks = sorted({int(round(x)) for x in np.linspace(0, len(items) - 1, min(count, len(items)))})
    return [items[i] for i in picks]


# -------------------------------------------------------------------------------------------- renderer


@dataclass(frozen=True)
class Comparison:
    """One sample rendered every way the self-measurement compares; float (V, 3, H, W) in [0, 1] on CPU,
    uint8-quantised like the shards. ``outputs``: :data:`MODES` -> images; ``style``: (3, H, W)."""

    job: StyleJob
    view_ids: tuple[int, ...]
    cameras: tuple[Camera, ...]
    content: torch.Tensor
    style: torch.Tensor
    outputs: dict[str, torch.Tensor]


class Renderer:
    """The loaded, checked inputs of a render: the labeled dataset and the style dataset (the same object when
    the styles are the split's unlabeled units), the AE and SPN on ``device``, the jobs and shards.

    Use :func:`open_renderer`, which refuses bad input (DataError naming the file) before any work.
    """

    def __init__(
        self,
        inputs: RenderInputs,
        options: RenderOptions,
        samples: MVSDataset,
        style_samples: MVSDataset,
        labeled: Sequence[StyleKey],
        styles: Sequence[StyleKey],
        ae: AutoEncoder,
        spn: SPN,
        spn_id: str,
        levels: tuple[int, ...],
        shape: STMShape,
        split_id: str | None,
        device: torch.device,
    ) -> None:
        self.inputs, self.options, self.shape = inputs, options, shape
        self.samples, self.style_samples = samples, style_samples
        self.ae, self.spn, self.levels, self.device = ae, spn, levels, device
        self._index = _key_index(samples)
        self._style_index = _key_index(style_samples)
        self.styles = tuple(styles)
        self.jobs = plan_jobs(labeled, styles, options.variants, options.seed)
        self.shards = chunk_jobs(self.jobs, options.samples_per_shard)
        self.config: dict[str, Any] = canonical_json(
            {
                "render_version": RENDER_VERSION,
                "ae_id": ae.ae_id,
                "spn_id": spn_id,
                "labels": options.labels,
                "split_fingerprint": split_id,
                "dataset_fingerprint": samples.fingerprint(),
                "layout": samples.layout,
                "list": options.list_name,
                "style_dataset_fingerprint": None if inputs.style_data is None else style_samples.imaging_fingerprint(),
                "style_layout": None if inputs.style_data is None else style_samples.layout,
                "style_list": None if inputs.style_data is None else options.style_list,
                "image_size": list(options.size),
                "num_views": options.views,
                "variants": options.variants,
                "levels": list(levels),
                "alpha": options.alpha,
                "eps": DEFAULT_EPS,
                "content_reg": {str(k): DEFAULT_CONTENT_REG[k] for k in levels},
                "gpm": options.gpm,
                "seed": options.seed,
                "samples_per_shard": options.samples_per_shard,
                "device": device.type,
                "num_samples": len(self.jobs),
                # Recorded only when not the cascade, so that renders made before shapes existed stay complete.
                **({"shape": shape} if shape != "cascade" else {}),
            }
        )

    def sample(self, key: StyleKey) -> dict:
        """The dataset sample (scene, ref, light) at the render size (see :class:`MVSDataset`)."""
        return self.samples[self._index[key]]

    def style_image(self, key: StyleKey) -> torch.Tensor:
        """The reference image (1, 3, H, W) in [0, 1] of style sample ``key``, at the render size."""
        return self.style_samples[self._style_index[key]]["imgs"][:1]

    @torch.inference_mode()
    def stylize(
        self, content: torch.Tensor, style: torch.Tensor, levels: Sequence[int], shape: STMShape, gpm: bool
    ) -> torch.Tensor:
        """STM (+ GPM) of ``content`` (V, 3, H, W) towards ``style`` (1, 3, H, W), both in [0, 1] on the
        device, in ``shape``; the style's statistics computed once for the V views (:func:`stylegen.wct.stylize`);
        returns (V, 3, H, W) in [0, 1]."""
        out = stylize(self.ae.encoder, self.ae.decoders, content, style, levels, self.options.alpha, shape=shape)
        return self.spn(out, content).clamp(0.0, 1.0) if gpm else out

    def render(self, job: StyleJob) -> StyleSample:
        """The style-augmented sample of ``job`` as uint8 images (V, H, W, 3)."""
        sample = self.sample(job.key)
        content = sample["imgs"].to(self.device)
        style = self.style_image(job.style).to(self.device)
        images = self.stylize(content, style, self.levels, self.shape, self.options.gpm)
        views = (sample["ref_view"], *sample["src_views"].tolist())
        (scene, ref, light), (style_scene, style_view, style_light) = job.key, job.style
        return StyleSample(
            images=to_uint8(images.permute(0, 2, 3, 1).cpu().numpy()),
            scene=scene,
            ref_view=ref,
            view_ids=tuple(views),
            light=light,
            style_scene=style_scene,
            style_view=style_view,
            style_light=style_light,
            variant=job.variant,
        )

    def compare(self, job: StyleJob) -> Comparison:
        """``job``'s sample rendered as RGB-WCT, STM only and STM + GPM (all uint8-quantised)."""
        sample = self.sample(job.key)
        content = sample["imgs"].to(self.device)
        style = self.style_image(job.style).to(self.device)
        runs = {  # RGB-WCT has no network to shape: it is the cascade's level 0 alone
            "rgb": ((RGB_LEVEL,), "cascade", False),
            "stm": (self.levels, self.shape, False),
            "stm+gpm": (self.levels, self.shape, True),
        }
        outputs = {mode: _quantised(self.stylize(content, style, *run)) for mode, run in runs.items()}
        views = (sample["ref_view"], *sample["src_views"].tolist())
        cameras = tuple(self.samples.camera(job.key[0], v) for v in views)
        return Comparison(job, views, cameras, sample["imgs"], style[0].cpu(), outputs)


def _key_index(samples: MVSDataset) -> dict[StyleKey, int]:
    return {StyleKey(s, r, light): i for i, (s, r, _, light) in enumerate(samples.keys)}


def _quantised(images: torch.Tensor) -> torch.Tensor:
    return torch.round(images.clamp(0, 1) * 255.0).cpu() / 255.0


def uint8_views(images: torch.Tensor) -> list[np.ndarray]:
    """uint8 RGB (H, W, 3) arrays of float images (V, 3, H, W) in [0, 1] on the CPU (as a Comparison holds)."""
    return [to_uint8(im.permute(1, 2, 0).numpy()) for im in images]


def open_renderer(inputs: RenderInputs, options: RenderOptions) -> Renderer:
    """Read and check everything a render needs before any work; DataError naming the file otherwise.

    The split must be of this dataset (list and layout as ``trainer split`` used); the SPN must have been
    trained on this AE; the AE needs a decoder for every level asked for; the labeled set and the styles
    (the split's unlabeled units, or every sample of ``style_data``) must have samples. ValueError for
    options that do not go together (a split with ``labels="all"``, none with ``split``, ``all`` without
    ``style_data``).
    """
    if options.labels == "split" and inputs.split is None:
        raise ValueError("--labels split renders a split's labeled units: pass --split SPLIT.json (`trainer split`)")
    if options.labels == "all" and inputs.split is not None:
        raise ValueError("--labels all renders every sample of --data; drop --split")
    if options.labels == "all" and inputs.style_data is None:
        raise ValueError(
            "--labels all leaves no unlabeled units to take styles from: pass --style-data ROOT (the target "
            "domain; --style-data set to --data takes the styles from the dataset itself)"
        )
    samples = MVSDataset(inputs.data, list_name=dataset_list_name(options.list_name), layout=options.layout,
                         num_views=options.views, size=options.size, load_depth=False)  # fmt: skip
    keys = sorted({StyleKey(s, r, light) for s, r, _, light in samples.keys})
    split = None if inputs.split is None else read_split(inputs.split)
    if split is None:
        labeled, styles = keys, []
    else:
        check_split(split, samples.fingerprint(), inputs.split)
        labeled_units, unlabeled_units = set(split.labeled), set(split.unlabeled)
        labeled = [k for k in keys if unit_id(k.scene, k.ref_view) in labeled_units]
        styles = [k for k in keys if unit_id(k.scene, k.ref_view) in unlabeled_units]
        if not labeled:
            raise DataError(
                inputs.split, f"none of its {len(split.labeled)} labeled units has a sample in {inputs.data}"
            )
        if not styles and inputs.style_data is None:
            raise DataError(
                inputs.split, f"none of its {len(split.unlabeled)} unlabeled units has a sample in {inputs.data} "
                f"(list {options.list_name!r}): there is no style to transfer; pass --style-data ROOT"
            )  # fmt: skip
    style_samples = samples
    if inputs.style_data is not None:  # every sample of the style dataset; only reference images are read
        style_samples = MVSDataset(inputs.style_data, list_name=dataset_list_name(options.style_list),
                                   layout=options.style_layout, num_views=2, size=options.size, load_depth=False)  # fmt: skip
        styles = sorted({StyleKey(s, r, light) for s, r, _, light in style_samples.keys})
    device = select_device(options.device)
    ae = load_autoencoder(inputs.ae, device)
    checkpoint = load_spn(inputs.spn, device, expected_ae_id=ae.ae_id)
    trained = checkpoint.config.get("levels")
    trained = tuple(trained) if isinstance(trained, list) else tuple(sorted(ae.levels, reverse=True))
    levels = stm_levels(inputs.ae, ae.levels, options.levels if options.levels is not None else trained, "the render")
    try:
        trained_shape = check_shape(checkpoint.config.get("shape", "cascade"))
    except ValueError as e:
        raise DataError(inputs.spn, str(e)) from None
    if options.shape is not None:
        shape = options.shape
    elif tuple(levels) == (RGB_LEVEL,):
        shape = "cascade"  # RGB WCT has no network to shape: the cascade's level 0 is its one form
    else:
        shape = trained_shape
    check_shape_levels(shape, levels)
    if options.gpm and (levels, shape) != (trained, trained_shape):
        warnings.warn(
            f"{inputs.spn}: the SPN was trained on the distortion of the {trained_shape} STM of levels {list(trained)}, "
            f"the render uses the {shape} one of {list(levels)}; train it for these (fit-spn --levels, --shape) for "
            "the GPM to fit",
            stacklevel=2,
        )
    spn_id = weights_sha256(checkpoint.spn.state_dict())
    split_id = None if split is None else split_fingerprint(split)
    return Renderer(
        inputs,
        options,
        samples,
        style_samples,
        labeled,
        styles,
        ae,
        checkpoint.spn,
        spn_id,
        levels,
        shape,
        split_id,
        device,
    )
