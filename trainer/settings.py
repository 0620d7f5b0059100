"""Settings of the trainer's commands other than fit (:mod:`trainer.config`): predict, fuse and gt-cloud,
evaluate, split, prepare. Each a frozen dataclass declared once with :func:`common.settings.setting` (type,
default, help, limits), so that the command line, the profiles and ``--config`` files read them alike. Light to
import (no torch): the CLI builds its options from them when it is loaded, --help included."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from common.data.scene_checks import SIZE_MULTIPLE
from common.data.splits import SplitMode
from common.options import Layout, check_device_name, dataset_list_name
from common.settings import check_settings, setting
from trainer.choices import AmpMode, CostVolume, EvalProtocol, FusePreset, FusionMethod
from trainer.config import check_input_size

if TYPE_CHECKING:
    from trainer.fusion import FusionConfig


@dataclass(frozen=True)
class PredictSettings:
    """What ``trainer predict`` runs with. size (W, H) None: each scene's own image size. list_name None: every
    scene. light None: each scene's lowest light. scenes None: all of the list. cost_volume: the model's
    (:class:`trainer.model.CascadeMVSNet`)."""

    num_views: int = setting(
        5,
        "Views per sample, reference included; fewer sources repeat the best one (CasMVSNet), with one warning.",
        flag="--views",
        min=2,
    )
    size: tuple[int, int] | None = setting(
        None, "Input size WxH, multiples of 32 (default: native).", check=check_input_size
    )
    list_name: str | None = setting(
        "test", "Scene list of the dataset ('all': every scene).", flag="--list", parse=dataset_list_name
    )
    light: int | None = setting(None, "Light to predict with (default: each scene's lowest: 0 on DTU).", min=0)
    amp: AmpMode = setting("none", "Mixed precision (torch.autocast): bf16 on CUDA or the CPU, fp16 on CUDA only.")
    device: str = setting(
        "auto", "Torch device: auto (CUDA when available, else the CPU), cpu, cuda or cuda:N.", check=check_device_name
    )
    scenes: tuple[str, ...] | None = setting(None, "Comma-separated scenes (default: all of the list).")
    cost_volume: CostVolume = setting(
        "auto",
        "Code of the variance cost volume, the same values to round-off: auto (the compiled CPU kernel on the CPU "
        "where it builds, else eager), eager or cpu-kernel (refused where it cannot run).",
    )

    def __post_init__(self) -> None:
        check_settings(self)


def check_confidence_threshold(value: float) -> None:
    """ValueError unless 0 <= ``value`` < 1: fusion keeps the pixels whose confidence (<= 1) exceeds it."""
    if not 0 <= value < 1:
        raise ValueError(f"must lie in [0, 1) (pixels whose confidence exceeds it are kept), got {value}")


@dataclass(frozen=True)
class FuseSettings:
    """`trainer fuse`'s (and `trainer gt-cloud`'s) settings: a preset and the thresholds that override it
    (None: the preset's), and the scenes (None: every scene folder). :meth:`fusion_config` is the result."""

    preset: FusePreset = setting("casmvsnet", "casmvsnet (conf 0.9, 5 views), mvsnet (0.8, 3) or dynamic.")
    method: FusionMethod | None = setting(None, "Fusion method (default: the preset's).")
    conf: float | None = setting(
        None,
        "Confidence threshold, in [0, 1): pixels above it are kept (default: the preset's, 0.9 casmvsnet, 0.8 mvsnet).",
        check=check_confidence_threshold,
    )
    min_views: int | None = setting(
        None, "Consistent source views needed (default: the preset's, 5 casmvsnet, 3 mvsnet).", min=1
    )
    pixel_threshold: float | None = setting(
        None, "Reprojection error limit, px, > 0 (default: 1).", min=0.0, min_open=True
    )
    depth_threshold: float | None = setting(
        None, "Relative depth error limit, > 0 (default: 0.01).", min=0.0, min_open=True
    )
    scenes: tuple[str, ...] | None = setting(None, "Comma-separated scenes (default: every scene folder).")

    def __post_init__(self) -> None:
        check_settings(self)

    def fusion_config(self) -> FusionConfig:
        """The preset with the thresholds given."""
        overrides = {
            "method": self.method,
            "confidence_threshold": self.conf,
            "min_consistent_views": self.min_views,
            "pixel_threshold": self.pixel_threshold,
            "relative_depth_threshold": self.depth_threshold,
        }
        from trainer.fusion import PRESETS  # imported late: torch is slow to import and --help is not

        return replace(PRESETS[self.preset], **{k: v for k, v in overrides.items() if v is not None})


@dataclass(frozen=True)
class GtCloudSettings:
    """Which dataset views ``trainer gt-cloud`` fuses: the MVSDataset ``layout`` and scene list (``list_name``
    None: every scene), ``size`` (W, H) multiples of 32 or None (each scene's own image size), ``scenes`` a
    subset of the list's scenes (None: all of them)."""

    layout: Layout = setting("auto", "Layout of --data (auto: detected).")
    list_name: str | None = setting(
        "test",
        "Scene list of the dataset (BlendedMVS: val; 'all': every scene).",
        flag="--list",
        parse=dataset_list_name,
    )
    size: tuple[int, int] | None = setting(
        None, "Size WxH to read the GT depth and cams at (default: each scene's image size).", check=check_input_size
    )
    scenes: tuple[str, ...] | None = setting(None, "Comma-separated scenes of the list (default: all of them).")

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass(frozen=True)
class EvalSettings:
    """What ``trainer evaluate`` runs with (:mod:`trainer.evaluate`). ``tau`` and ``spacing``/``cap`` are in
    world units (mm on DTU). ``protocol`` "auto": DTU where the GT has an observation mask, T&T where ``tau``
    is given (both may apply). ``clouds`` None: the prediction folder; a missing PLY there only skips the
    scene's cloud metrics, a missing PLY in an explicit ``clouds`` folder is an error. ``gt_clouds``: the
    ``trainer gt-cloud`` output, used for the scenes whose dataset ships no cloud (and no ``dtu_gt``)."""

    clouds: Path | None = setting(None, "Folder of fused clouds SCENE.ply (default: PRED).")
    protocol: EvalProtocol = setting("auto", "Cloud protocol (auto: DTU where the GT has an ObsMask; T&T with --tau).")
    tau: float | None = setting(None, "T&T distance threshold, world units, > 0.", min=0.0, min_open=True)
    dtu_gt: Path | None = setting(None, "Official DTU 'MVS Data' folder (Points/stl, ObsMask).")
    spacing: float = setting(0.2, "DTU thinning of the prediction, world units (mm).", min=0.0)
    cap: float = setting(20.0, "DTU outlier cap, world units (mm), > 0.", min=0.0, min_open=True)
    scenes: tuple[str, ...] | None = setting(None, "Comma-separated scenes (default: every scene folder of PRED).")
    gt_clouds: Path | None = setting(
        None,
        "Folder of GT clouds SCENE.ply from `trainer gt-cloud`, for scenes whose dataset ships no cloud (a shipped "
        "gt/points.ply or --dtu-gt is used first).",
    )

    def __post_init__(self) -> None:
        check_settings(self)


def check_label_share(ratio: float) -> None:
    """ValueError unless 0 < ``ratio`` < 1: a split labels some samples and leaves some unlabeled."""
    if not 0 < ratio < 1:
        raise ValueError(f"must lie in (0, 1) (some samples labeled, some not), got {ratio}")


@dataclass(frozen=True)
class SplitSettings:
    """`trainer split`'s draw: ``ratio`` labeled (scenes or views, ``mode``) with ``seed``, of scene list
    ``list_name`` of a dataset read with ``layout``."""

    ratio: float = setting(0.1, "Share mu of labeled samples, 0 < mu < 1.", check=check_label_share)
    mode: SplitMode = setting("scenes", "scenes (10%-S: whole scenes labeled) or views (10%-V).")
    seed: int = setting(0, "Seed of the random draw.", min=0)
    layout: Layout = setting("auto", "Layout of --data (auto: detected).")
    list_name: str = setting("train", "Which scene list of the dataset to split ('all': every scene).", flag="--list")

    def __post_init__(self) -> None:
        check_settings(self)


@dataclass(frozen=True)
class PrepareOptions:
    """`trainer prepare`'s COLMAP run. matcher: "exhaustive" (every pair) or "sequential" (neighbours in name
    order, for video frames). max_size: longest side of the undistorted images (px), None: the photos' own.
    max_num_features: SIFT features per image. seed: COLMAP's random seed. num_threads: COLMAP threads; with
    1 a rerun reproduces the result exactly."""

    matcher: Literal["exhaustive", "sequential"] = setting(
        "exhaustive", "'exhaustive' (every pair) or 'sequential' (video frames)."
    )
    max_size: int | None = setting(
        None, "Longest side of the written images, px (default: the photos').", min=SIZE_MULTIPLE
    )
    max_num_features: int = setting(8192, "SIFT features per image.", min=1)
    seed: int = setting(0, "COLMAP's random seed.", min=0)
    num_threads: int = setting(1, "COLMAP threads (1 reproduces a rerun exactly).", min=-1)

    def __post_init__(self) -> None:
        check_settings(self)
