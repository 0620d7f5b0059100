"""Settings of `trainer fit`: one frozen dataclass holding every option (:mod:`common.settings`).

Precedence: :class:`FitConfig`'s defaults < a packaged profile's ``[fit]`` table (``--profile NAME``,
:mod:`common.profiles`) < a config file (``--config FILE``) < options given explicitly on the command line. A config
file holds top-level keys named like the fields (``lr = 1e-3``, ``size = [640, 512]``, ``milestones = [10, 12, 14]``) and an optional
``[augment]`` table of :class:`trainer.augment.AugmentConfig` fields; unknown keys and wrong types are refused.
A field's range is declared once, in :func:`option` (``min``/``max``/``min_open``): the option's --help states
it, the command line refuses values outside it, and :func:`common.settings.check_value` checks every value
where it comes from, so a refusal names its source (the flag, or the profile's or config file's path and key).
Limits that would make a run learn nothing are among them: lr > 0 and finite, non-negative loss weights (every
term weighted zero is refused once the terms are known, :func:`trainer.data.resolve_terms`).

The defaults are the paper's and CasMVSNet's recipe: Adam lr 1e-3, 16 epochs, lr halved after epochs 10, 12
and 14, a 500-step linear warm-up from lr/3 (stepped per iteration), 3 views at 640x512, batch 1, smooth-L1
stage weights 0.5 / 1 / 2, Eq. 13's weights 1 / 1 / 0.1 / 1; the Pi-model baseline's L_pi (Eq. 1) weighs 1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common import settings
from common.options import Layout, check_device_name, select_device
from trainer.choices import AmpMode, CostVolume, LabelMode, PassBatching, StyleImages, SupKind

if TYPE_CHECKING:
    from trainer.augment import AugmentConfig


def option(
    default: Any,
    panel: str,
    text: str,
    flag: str | None = None,
    cli: bool = True,
    min: float | None = None,
    max: float | None = None,
    min_open: bool = False,
    check: Callable[[Any], Any] | None = None,
) -> Any:
    """A FitConfig field (:func:`common.settings.setting`) in --help panel ``panel``: its default, help text,
    CLI flag (default ``--field-name``), range (``min_open``: ``min`` itself excluded), ``cli=False`` for
    settings only a config file can hold, and ``check`` for what the type and range do not say."""
    return settings.setting(
        default, text, panel=panel, flag=flag, cli=cli, min=min, max=max, min_open=min_open, check=check
    )


def check_stage_weights(weights: tuple[float, ...]) -> None:
    """ValueError unless there are 3 non-negative stage weights (one per CasMVSNet stage)."""
    if len(weights) != 3 or min(weights) < 0:
        raise ValueError(f"needs 3 non-negative stage weights, got {weights}")


def check_input_size(size: tuple[int, int]) -> None:
    """:func:`common.data.scene_checks.check_size` (imported late: --help imports this module)."""
    from common.data.scene_checks import check_size

    check_size(size)


def check_terms(text: str) -> None:
    """:func:`trainer.losses.parse_terms` (imported late: torch is slow to import and --help is not)."""
    from trainer.losses import parse_terms

    parse_terms(text)


DATA, OBJECTIVE, OPTIM, RUN = "Data", "Objective", "Optimisation", "Run"


@dataclass(frozen=True)
class FitConfig:
    """Every setting of a training run (see the module doc for defaults and precedence)."""

    data: str | None = option(None, DATA, "Dataset root (any layout) of the training samples; required.")
    out: str | None = option(None, DATA, "Run directory: log.jsonl, checkpoints, config.json; required.")
    split: str | None = option(None, DATA, "Split file of `trainer split` (needed by --labels split).")
    shards: str | None = option(None, DATA, "Style-shard directory of `stylegen render` (needed by the style term).")
    labels: LabelMode = option(
        "split",
        DATA,
        "split: the split's labeled/unlabeled units; none: every sample unlabeled (0%, no split); "
        "all: every sample labeled (100% supervised).",
    )
    layout: Layout = option("auto", DATA, "Layout of --data (auto: detected).")
    list_name: str = option("train", DATA, "Scene list of --data to train on.", flag="--list")
    unlabeled_data: str | None = option(
        None,
        DATA,
        "Root of a second dataset whose every sample forms the unlabeled stream (domain adaptation; with "
        "--labels all). The style term then needs shards rendered with --style-data this root.",
    )
    unlabeled_layout: Layout = option("auto", DATA, "Layout of --unlabeled-data (auto: detected).")
    unlabeled_list: str = option("train", DATA, "Scene list of --unlabeled-data.")
    num_views: int = option(
        3,
        DATA,
        "Views per sample (reference + sources); fewer sources repeat the best one (CasMVSNet), with one warning.",
        min=2,
    )
    size: tuple[int, int] = option(
        (640, 512), DATA, "Input size WxH, multiples of 32 (DTU 640x512).", check=check_input_size
    )
    num_depths: int = option(192, DATA, "Depth hypotheses of the dataset range (CasMVSNet: 192).", min=2)
    interval_scale: float | None = option(
        None, DATA, "Depth interval scale, > 0; default the layout's (DTU 1.06).", min=0.0, min_open=True
    )
    rescale_depth_min: float | None = option(
        None,
        DATA,
        "Rescale each scene's units so its depth_min is this, > 0 (BlendedMVS loaders use 100); off.",
        min=0.0,
        min_open=True,
    )

    terms: str | None = option(
        None,
        OBJECTIVE,
        "Loss terms, some of sup,photo,consis,style,pi; default every term of Eq. 13 the label mode allows "
        "(split: all four; none: photo,consis; all: sup, plus photo,consis with --unlabeled-data, plus style "
        "with --shards). pi (never a default): L_pi of paper Eq. 1, the Pi-model baseline (sup,pi).",
        check=check_terms,
    )
    sup_kind: SupKind = option("smooth_l1", OBJECTIVE, "Supervised loss: smooth_l1 (CasMVSNet) or l2 (paper Eq. 2).")
    stage_weights: tuple[float, ...] = option(
        (0.5, 1.0, 2.0), OBJECTIVE, "Stage weights of sup and style.", check=check_stage_weights
    )
    photo_stage_weights: tuple[float, ...] = option(
        (0.5, 1.0, 2.0),
        OBJECTIVE,
        "Stage weights of the photometric loss (images resized to each stage); 0,0,1 = stage 3 only.",
        check=check_stage_weights,
    )
    sup_weight: float = option(1.0, OBJECTIVE, "Weight of L_sup in Eq. 13.", min=0.0)
    photo_weight: float = option(1.0, OBJECTIVE, "Weight of L_photo in Eq. 13.", min=0.0)
    consis_weight: float = option(0.1, OBJECTIVE, "lambda1, weight of L_consis in Eq. 13.", min=0.0)
    style_weight: float = option(1.0, OBJECTIVE, "lambda2, weight of L_style in Eq. 13.", min=0.0)
    style_images: StyleImages = option(
        "shards",
        OBJECTIVE,
        "The images of L_style: shards (the style variants of --shards, the method), or a control that reads no "
        "shards: unstyled (the labeled images themselves: a second L_sup) or jitter (the labeled images under "
        "L_consis's photometric augmentation, drawn under (seed, 'style-jitter', step, slot)).",
    )
    pi_weight: float = option(
        1.0,
        OBJECTIVE,
        "Weight of L_pi (paper Eq. 1: the L2 between the final depths of two augmented passes of an unlabeled "
        "sample, scene units squared).",
        min=0.0,
    )
    consis_detach: bool = option(True, OBJECTIVE, "No gradient through the clean prediction in L_consis (VAT).")
    ssim_weight: float = option(0.0, OBJECTIVE, "Weight of the optional SSIM part of L_photo (paper: 0).", min=0.0)
    smooth_weight: float = option(
        0.0, OBJECTIVE, "Weight of the optional smoothness part of L_photo (paper: 0).", min=0.0
    )
    augment: dict[str, Any] = option(
        {},
        OBJECTIVE,
        "AugmentConfig fields (config file [augment] table only).",
        cli=False,
        check=lambda table: augment_config(table),  # defined below
    )

    epochs: int = option(
        16, OPTIM, "Epochs; an epoch is one pass over the larger stream (see trainer.schedule).", min=1
    )
    lr: float = option(1e-3, OPTIM, "Adam learning rate, > 0.", min=0.0, min_open=True)
    milestones: tuple[float, ...] = option((10, 12, 14), OPTIM, "Epochs after which the lr is multiplied by gamma.")
    lr_gamma: float = option(0.5, OPTIM, "lr factor at each milestone, > 0.", min=0.0, min_open=True)
    warmup_steps: int = option(500, OPTIM, "Linear warm-up steps (from lr * warmup_factor).", min=0)
    warmup_factor: float = option(1.0 / 3.0, OPTIM, "lr factor at step 0 of the warm-up.", min=0.0)
    weight_decay: float = option(0.0, OPTIM, "Adam weight decay.", min=0.0)
    batch_size: int = option(1, OPTIM, "Samples per stream per micro-batch on each process.", min=1)
    global_batch: int | None = option(
        None,
        OPTIM,
        "Samples per stream per optimizer step over all processes: each of N processes accumulates "
        "global_batch / (N x batch_size) micro-batches (the paper's 8 GPUs x batch 1: 8, so one GPU accumulates "
        "8); refused when N x batch_size does not divide it. Default: batch_size x accumulate x N.",
        min=1,
    )
    accumulate: int | None = option(
        None,
        OPTIM,
        "Micro-batches accumulated per optimizer step on each process (emulates more GPUs); default 1, or what "
        "--global-batch makes it (a value that disagrees with it is refused).",
        min=1,
    )
    seed: int = option(0, OPTIM, "Seed of the model init, every shuffle, style choice and augmentation.")
    init: str | None = option(None, OPTIM, "Initial weights: a CasMVSNet checkpoint (official or ours).")
    max_nonfinite: int = option(10, OPTIM, "Stop after this many non-finite steps in a row.", min=1)

    max_steps: int | None = option(None, RUN, "Stop after this many optimizer steps in all (smoke runs).", min=1)
    checkpoint_every: int = option(1000, RUN, "Write last.ckpt every this many steps (0: epoch ends only).", min=0)
    device: str = option(
        "auto", RUN, "Torch device: auto (CUDA when available), cpu, cuda or cuda:N.", check=check_device_name
    )
    amp: AmpMode = option(
        "none",
        RUN,
        "Mixed precision (torch.autocast): bf16 on CUDA or the CPU (less memory; on CPUs with AVX-512 BF16 or "
        "AMX), fp16 with a GradScaler on CUDA only.",
    )
    pass_batching: PassBatching = option(
        "auto",
        RUN,
        "The labeled sample and its style variant as one batch of two (per-sample BatchNorm) or one after the "
        "other (each backpropagated at once): the same losses and gradients to round-off. auto: batched on "
        "CUDA, and on the CPU up to 160x128 (larger: sequential, faster there and less memory). Batch size 1.",
    )
    cost_volume: CostVolume = option(
        "auto",
        RUN,
        "Code of the variance cost volume (trainer.cpu_kernels), the same values to round-off: auto (the "
        "compiled CPU kernel on the CPU where it builds, else eager), eager (never the kernel) or cpu-kernel "
        "(refused where it cannot run). SDA_MVS_CPU_KERNELS=0 makes auto eager.",
    )
    workers: int | None = option(None, RUN, "DataLoader workers per stream; default 0 on CPU, 4 on CUDA.", min=0)
    threads: int | None = option(None, RUN, "torch CPU threads of each process; default torch's.", min=1)
    tensorboard: bool = option(True, RUN, "Write TensorBoard events too, when tensorboard is installed.")

    def augment_config(self) -> AugmentConfig:
        """The augmentation of L_consis and of L_pi's two passes: AugmentConfig defaults updated by the [augment]
        table."""
        return augment_config(self.augment)


CONFIG_FIELDS = {f.name: f for f in fields(FitConfig)}
# Settings a resumed run may change: where things are (fingerprints are checked instead) and how it runs.
RESUMABLE_CHANGES = frozenset(
    {"data", "out", "split", "shards", "unlabeled_data", "init", "epochs", "max_steps", "checkpoint_every"}
    | {"device", "workers", "threads", "tensorboard", "max_nonfinite", "accumulate", "global_batch", "cost_volume"}
)  # the global batch a checkpoint was trained at is checked from its own record, whatever the process count


def augment_config(table: dict[str, Any]) -> AugmentConfig:
    """AugmentConfig from a table of its fields (lists become tuples); ValueError naming an unknown key (and
    the known ones), AugmentConfig's own for a value out of range, TypeError for a wrong type."""
    from trainer.augment import AugmentConfig  # imported late: torch is slow to import and --help is not

    known = [spec.name for spec in fields(AugmentConfig)]
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in the [augment] table; known: {', '.join(known)}")
    return AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in table.items()})


def build_config(
    profile: str | None = None, config_file: str | Path | None = None, cli: dict[str, Any] | None = None
) -> FitConfig:
    """Defaults < profile's [fit] table < config file < ``cli`` (explicit options; None values count as not
    given): :func:`common.settings.resolve`, so a refusal names its source (the profile's file and key, the
    config file and key, or the option's flag); the result is then checked with :func:`validate`, and its
    batch settings against the process count torchrun announces (WORLD_SIZE; 1 without torchrun:
    :meth:`trainer.schedule.BatchPlan.for_run`, which :func:`trainer.loop.fit` applies again), so a global
    batch the processes cannot split is refused before any work, naming where it was set."""
    resolved = settings.resolve(FitConfig, "fit", profile, config_file, cli)
    config = resolved.settings
    validate(config)
    from common.runtime.distributed import (
        launched_world_size,  # imported late: torch is slow to import and --help is not
    )
    from trainer.schedule import BatchPlan

    BatchPlan.for_run(config, launched_world_size(), lambda name: settings.source_of(resolved, FitConfig, name))
    return config


def flag_of(name: str) -> str:
    """The command-line flag of FitConfig setting ``name``."""
    return settings.flag_of(FitConfig, name)


def validate(config: FitConfig) -> None:
    """ValueError for a setting :func:`check_value` refuses or one inconsistent with the others (data-dependent
    checks are the loop's)."""
    settings.check_settings(config)
    for name in ("data", "out"):
        if not getattr(config, name):
            raise ValueError(f"--{name} is required (on the command line or in the config file)")
    from common.runtime.precision import check_amp_device  # imported late: torch is slow to import and --help is not

    check_amp_device(config.amp, select_device(config.device))  # also --device auto without CUDA


def to_record(config: FitConfig) -> dict[str, Any]:
    """The config as plain Python types (lists for tuples), for checkpoints and config.json."""
    return {name: list(v) if isinstance(v, tuple) else v for name, v in vars(config).items()}


def changed_settings(saved: dict[str, Any], config: FitConfig) -> list[str]:
    """Settings that differ between a checkpoint's config record and ``config``, except
    :data:`RESUMABLE_CHANGES`. A setting the record lacks (a checkpoint older than the setting, e.g.
    pi_weight) counts as its default: a new setting's default keeps the behaviour the code had before it."""
    now, defaults = to_record(config), to_record(FitConfig())
    return sorted(
        name for name in now if name not in RESUMABLE_CHANGES and saved.get(name, defaults[name]) != now[name]
    )
