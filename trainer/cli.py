"""`trainer`: label splits, semi-supervised CasMVSNet training, depth prediction, fusion, evaluation.

Each command imports its module lazily so `--help` stays fast.
"""

from __future__ import annotations

import inspect
import typing
from pathlib import Path
from typing import Literal

import typer

from common.cli_options import (
    checked,
    data_option,
    device_option,
    force_option,
    layout_option,
    list_option,
    profile_option,
    size_option,
)
from common.data.splits import SplitMode
from common.errors import refuse_bad_input
from common.options import Layout, check_device_name, check_positive, dataset_list_name
from common.profiles import profile_values
from common.runtime.outputs import check_output_dir, check_output_file
from trainer.choices import AmpMode, Background, CostVolume, EvalProtocol, FusePreset, FusionMethod

if typing.TYPE_CHECKING:
    from trainer.fusion import FusionConfig

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Train CasMVSNet semi-supervised (SDA-MVS) and predict, fuse and evaluate depth.",
)


@app.callback()
def start() -> None:
    """What every command does first, before it imports torch (this module does not): PyTorch's
    ``THP_MEM_ALLOC_ENABLE=1`` unless the environment has a value
    (:func:`common.runtime.environment.prefer_huge_pages`)."""
    from common.runtime.environment import prefer_huge_pages

    prefer_huge_pages()


@app.command()
def split(
    data: Path = data_option(),
    out: Path = typer.Option(..., help="Split file to write (JSON)."),
    ratio: float = typer.Option(0.1, help="Share mu of labeled samples, 0 < mu < 1."),
    mode: SplitMode = typer.Option("scenes", help="scenes (10%-S: whole scenes labeled) or views (10%-V)."),
    seed: int = typer.Option(0, min=0, help="Seed of the random draw."),
    layout: Layout = layout_option(),
    list_name: str = list_option("Which scene list of the dataset to split"),
) -> None:
    """Draw labeled/unlabeled samples and write one split file that stylegen and trainer both read.

    A sample unit is (scene, reference view); all its lights share the label. The file records every
    parameter and the dataset's fingerprint, and both stages refuse it for another dataset.
    """
    from common.data.datasets import MVSDataset
    from common.data.splits import make_split, write_split

    with refuse_bad_input():
        check_output_file(out)
        dataset = MVSDataset(data, list_name=list_name, layout=layout, load_depth=False)
        result = make_split(dataset.units(), dataset.fingerprint(), ratio, mode, seed, dataset=str(data))
        write_split(out, result)
    typer.echo(
        f"{out}: {len(result.labeled)} labeled and {len(result.unlabeled)} unlabeled (scene, reference view) units, "
        f"every light alike (mode {mode}, ratio {ratio}, seed {seed}) of {len(dataset.scenes)} scenes in {data}"
    )


FIT_EXAMPLES = """Examples: each row of the paper's ablation is the same command with other flags.
D is the dataset, S.json a split from `trainer split`, SHARDS the output of `stylegen render`.

0% labels, photo only: trainer fit --data D --out runs/photo0 --labels none --terms photo

10% labels, with consis: trainer fit --data D --split S.json --out runs/consis10 --terms sup,photo,consis

10% labels, consis + style: trainer fit --data D --split S.json --shards SHARDS --out runs/style10

100% supervised: trainer fit --data D --out runs/sup100 --labels all

Settings come from the defaults < --profile NAME (common/profiles/NAME.toml, \\[fit]) < --config FILE < options.

K GPUs: torchrun --nproc_per_node K -m trainer.cli fit ...; --global-batch G (dtu, blendedmvs, gta: 8)
keeps the paper's global batch on any process count, each accumulating G / (K x batch size)."""


def _fit_options() -> list[inspect.Parameter]:
    """One typer option per FitConfig field (default None = not given, so profiles and files can set it)."""
    from common.profiles import profile_values, shown_value
    from trainer.config import CONFIG_FIELDS, FitConfig, field_type, flag_of

    defaults = FitConfig()
    parameters = []
    for name, spec in CONFIG_FIELDS.items():
        if not spec.metadata["cli"]:
            continue
        kind = field_type(name)
        flag = flag_of(name)
        declared = f"{flag}/--no-{flag[2:]}" if kind is bool else flag
        literal = typing.get_origin(kind) is Literal
        annotation = kind if literal else {bool: bool, int: int, float: float}.get(kind, str)
        default = getattr(defaults, name)
        text = spec.metadata["help"] + ("" if default is None else f" (default {shown_value(name, default)})")
        in_profiles = profile_values("fit", name)
        text += f" (profiles: {in_profiles})" if in_profiles else ""
        # a range with its minimum excluded is left to trainer.config.check_value (exit 1, naming the flag)
        ranged = kind in (int, float) and not spec.metadata["min_open"]
        limits = {"min": spec.metadata["min"], "max": spec.metadata["max"]} if ranged else {}
        callback = checked(check_device_name) if name == "device" else None
        option = typer.Option(
            None,
            declared,
            help=text,
            rich_help_panel=spec.metadata["panel"],
            show_default=False,
            callback=callback,
            **limits,
        )
        parameters.append(
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation | None)
        )
    return parameters


@app.command(epilog=FIT_EXAMPLES)
def fit(
    config: Path | None = typer.Option(None, "--config", help="TOML file of settings (keys as the options)."),
    profile: str | None = profile_option("fit"),
    resume: bool = typer.Option(False, help="Continue from the newest checkpoint in --out (fresh if none)."),
    **settings: object,
) -> None:
    """Train CasMVSNet with the SDA-MVS objective, L = L_sup + L_photo + 0.1 L_consis + 1.0 L_style.

    Each step draws a labeled batch (and its style variant) and an unlabeled batch.
    An epoch is one pass over the larger stream, the smaller one cycled (see trainer.schedule).
    Writes log.jsonl, config.json and checkpoints (model_{epoch:06d}.ckpt, last.ckpt) to --out.
    Exit status 1 for bad input or an output that cannot be written, 3 when the loss stays non-finite;
    --resume continues a run. A second process writing into the same --out is refused (a lock in it).
    """
    from trainer.config import build_config
    from trainer.loop import NonFiniteLoss
    from trainer.loop import fit as run_fit

    with refuse_bad_input():
        run_config = build_config(profile, config, settings)
        check_output_dir(run_config.out)
        try:
            result = run_fit(run_config, resume=resume)
        except NonFiniteLoss as error:
            typer.echo(f"error: {error}", err=True)
            raise typer.Exit(3) from None
    typer.echo(
        f"{run_config.out}: {result.global_step} steps ({result.skipped_steps} skipped), checkpoint {result.checkpoint}"
    )


fit.__signature__ = inspect.Signature(
    [p for p in inspect.signature(fit).parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    + _fit_options()
)


def _scene_list(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(s.strip() for s in text.split(",") if s.strip())


@app.command()
def predict(
    data: Path = data_option(),
    checkpoint: Path = typer.Option(
        ..., help="CasMVSNet checkpoint: ours (trainer fit), an official .ckpt, or a run directory (its newest)."
    ),
    out: Path = typer.Option(..., help="Prediction folder (MVSNet layout: SCENE/depth_est, confidence, cams)."),
    views: int | None = typer.Option(
        None,
        min=2,
        help="Views per sample, reference included; fewer sources repeat the best one (CasMVSNet), with one "
        f"warning (default 5; profiles: {profile_values('predict', 'views')}).",
    ),
    size: str | None = size_option(f"Input size (default: native; profiles: {profile_values('predict', 'size')})"),
    list_name: str | None = list_option(
        f"Scene list of the dataset (default test; profiles: {profile_values('predict', 'list_name')})", default=None
    ),
    device: str = device_option(),
    amp: AmpMode = typer.Option(
        "none", help="Mixed precision (torch.autocast): bf16 on CUDA or the CPU, fp16 on CUDA only."
    ),
    light: int | None = typer.Option(
        None, min=0, help="Light to predict with (default: each scene's lowest: 0 on DTU)."
    ),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes (default: all of the list)."),
    cost_volume: CostVolume = typer.Option(
        "auto",
        help="Code of the variance cost volume, the same values to round-off: auto (the compiled CPU kernel on "
        "the CPU where it builds, else eager), eager or cpu-kernel (refused where it cannot run).",
    ),
    profile: str | None = profile_option("predict"),
    force: bool = force_option("Predict complete scenes again."),
) -> None:
    """Predict depth and confidence per view (batch 1, inference mode); complete scenes are skipped.

    A reference view with fewer sources than --views - 1 repeats its best source (CasMVSNet's padding),
    said once in a warning naming the scenes. A second process writing into the same --out is refused."""
    from common.options import parse_size
    from common.profiles import profile_table
    from trainer.predict import PREDICT_PROFILE_KEYS, PredictSettings, predict_dataset, resolve_views_and_size

    with refuse_bad_input():
        check_output_dir(out)
        num_views, input_size = resolve_views_and_size(profile, views, None if size is None else parse_size(size))
        if list_name is None:
            table = {} if profile is None else profile_table(profile, "predict", PREDICT_PROFILE_KEYS)
            list_name = table.get("list_name", "test")
        settings = PredictSettings(
            num_views=num_views,
            size=input_size,
            list_name=dataset_list_name(list_name),
            light=light,
            amp=amp,
            device=device,
            scenes=_scene_list(scenes),
            cost_volume=cost_volume,
        )
        results = predict_dataset(data, checkpoint, out, settings, force=force)
    for r in results:
        state = "complete, skipped" if r.skipped else "predicted"
        typer.echo(f"{out / r.scene}: {len(r.views)} views {state}")


FUSE_PROFILE_KEYS = {
    "preset": FusePreset,
    "method": FusionMethod,
    "conf": float,
    "min_views": int,
    "pixel_threshold": float,
    "depth_threshold": float,
}


def check_confidence_threshold(value: float) -> None:
    """ValueError unless 0 <= ``value`` < 1: fusion keeps the pixels whose confidence (<= 1) exceeds it."""
    if not 0 <= value < 1:
        raise ValueError(f"must lie in [0, 1) (pixels whose confidence exceeds it are kept), got {value}")


def _method_option() -> typing.Any:
    return typer.Option(None, help="Fusion method (default: the preset's).")


def _preset_option() -> typing.Any:
    return typer.Option(
        None,
        help="casmvsnet (conf 0.9, 5 views), mvsnet (0.8, 3) or dynamic "
        f"(default casmvsnet; profiles: {profile_values('fuse', 'preset')}).",
    )


def _min_views_option() -> typing.Any:
    return typer.Option(
        None, min=1, help="Consistent source views needed (default: the preset's, 5 casmvsnet, 3 mvsnet)."
    )


def _pixel_threshold_option() -> typing.Any:
    return typer.Option(None, callback=checked(check_positive), help="Reprojection error limit, px, > 0 (default: 1).")


def _depth_threshold_option() -> typing.Any:
    return typer.Option(None, callback=checked(check_positive), help="Relative depth error limit, > 0 (default: 0.01).")


def _fusion_config(
    profile: str | None,
    preset: FusePreset | None,
    method: FusionMethod | None,
    conf: float | None,
    min_views: int | None,
    pixel_threshold: float | None,
    depth_threshold: float | None,
) -> FusionConfig:
    """The options given (None: not given) over the profile's [fuse] table over the preset (default
    casmvsnet): the settings trainer fuse and trainer gt-cloud (``conf`` None) fuse with."""
    from dataclasses import replace

    from common.profiles import profile_table
    from trainer.fusion import PRESETS

    given = {
        "preset": preset,
        "method": method,
        "conf": conf,
        "min_views": min_views,
        "pixel_threshold": pixel_threshold,
        "depth_threshold": depth_threshold,
    }
    chosen = {"preset": "casmvsnet", **(profile_table(profile, "fuse", FUSE_PROFILE_KEYS) if profile else {})}
    chosen.update({k: v for k, v in given.items() if v is not None})
    overrides = {
        "method": chosen.get("method"),
        "confidence_threshold": chosen.get("conf"),
        "min_consistent_views": chosen.get("min_views"),
        "pixel_threshold": chosen.get("pixel_threshold"),
        "relative_depth_threshold": chosen.get("depth_threshold"),
    }
    return replace(PRESETS[chosen["preset"]], **{k: v for k, v in overrides.items() if v is not None})


@app.command()
def fuse(
    depths: Path = typer.Option(..., help="Prediction folder (trainer predict --out)."),
    out: Path = typer.Option(..., help="Folder for the clouds: OUT/SCENE.ply."),
    data: Path | None = typer.Option(None, help="Dataset root, for its pair.txt (default: DEPTHS/SCENE/pair.txt)."),
    method: FusionMethod | None = _method_option(),
    preset: FusePreset | None = _preset_option(),
    conf: float | None = typer.Option(
        None,
        callback=checked(check_confidence_threshold),
        help="Confidence threshold, in [0, 1): pixels above it are kept (default: the preset's, 0.9 casmvsnet, "
        "0.8 mvsnet).",
    ),
    min_views: int | None = _min_views_option(),
    pixel_threshold: float | None = _pixel_threshold_option(),
    depth_threshold: float | None = _depth_threshold_option(),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes (default: every scene folder)."),
    force: bool = force_option("Fuse scenes whose PLY exists again."),
    device: str = device_option(),
    profile: str | None = profile_option("fuse"),
) -> None:
    """Fuse each scene's depth maps into one binary PLY (geometric-consistency filter, colours from images/)."""
    from common.options import select_device
    from trainer.predict import fuse_predictions

    with refuse_bad_input():
        check_output_dir(out)
        config = _fusion_config(profile, preset, method, conf, min_views, pixel_threshold, depth_threshold)
        torch_device = select_device(device)
        counts = fuse_predictions(depths, out, config, data, _scene_list(scenes), force=force, device=torch_device)
    for scene, count in counts.items():
        typer.echo(f"{out / scene}.ply: " + ("exists, skipped" if count is None else f"{count} points"))


@app.command()
def evaluate(
    pred: Path = typer.Option(..., help="Prediction folder (trainer predict --out)."),
    data: Path = typer.Option(..., help="Dataset root: GT depth maps and, for synthetic data, GT clouds."),
    out: Path = typer.Option(..., help="Metrics file to write (JSON)."),
    clouds: Path | None = typer.Option(None, help="Folder of fused clouds SCENE.ply (default: PRED)."),
    protocol: EvalProtocol = typer.Option(
        "auto", help="Cloud protocol (auto: DTU where the GT has an ObsMask; T&T with --tau)."
    ),
    tau: float | None = typer.Option(
        None, callback=checked(check_positive), help="T&T distance threshold, world units, > 0."
    ),
    dtu_gt: Path | None = typer.Option(None, help="Official DTU 'MVS Data' folder (Points/stl, ObsMask)."),
    gt_clouds: Path | None = typer.Option(
        None,
        help="Folder of GT clouds SCENE.ply from `trainer gt-cloud`, for scenes whose dataset ships no cloud "
        "(a shipped gt/points.ply or --dtu-gt is used first).",
    ),
    spacing: float = typer.Option(0.2, min=0.0, help="DTU thinning of the prediction, world units (mm)."),
    cap: float = typer.Option(20.0, callback=checked(check_positive), help="DTU outlier cap, world units (mm), > 0."),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes (default: every scene folder of PRED)."),
) -> None:
    """Depth-map metrics (MAE, % within 0.8/1.6/3.2 intervals) and point-cloud metrics; table and JSON."""
    import json

    from common.data.io import write_text_atomic
    from trainer.evaluate import EvalSettings, evaluate_predictions, table_rows
    from trainer.metrics import format_table

    with refuse_bad_input():
        check_output_file(out)
        settings = EvalSettings(clouds, protocol, tau, dtu_gt, spacing, cap, _scene_list(scenes), gt_clouds)
        report = evaluate_predictions(pred, data, settings, log=lambda note: typer.echo(note, err=True))
        rows = table_rows(report)
        if not rows:
            raise ValueError("nothing to evaluate: no GT depth maps and no fused clouds")
        report = {"pred": str(pred), "data": str(data), **report}
        write_text_atomic(out, json.dumps(report, indent=2, allow_nan=False) + "\n")
    if report["depth"]:
        typer.echo(f"Depth maps: {report['depth']['note']}.\n")
    typer.echo(format_table(rows))
    typer.echo(f"\nwrote {out}")


@app.command("gt-cloud")
def gt_cloud(
    data: Path = data_option(
        "Dataset root with GT depth maps: generic (GTA-SfM as common.sources.gta_sfm converts it), dtu_train, blendedmvs."
    ),
    out: Path = typer.Option(
        ..., help="Folder for the GT clouds, OUT/SCENE.ply (binary PLY); give it to trainer evaluate --gt-clouds."
    ),
    layout: Layout = layout_option(),
    list_name: str = list_option("Scene list of the dataset (BlendedMVS: val)", default="test"),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes of the list (default: all of them)."),
    size: str | None = size_option("Size to read the GT depth and cams at (default: each scene's image size)"),
    method: FusionMethod | None = _method_option(),
    preset: FusePreset | None = _preset_option(),
    min_views: int | None = _min_views_option(),
    pixel_threshold: float | None = _pixel_threshold_option(),
    depth_threshold: float | None = _depth_threshold_option(),
    force: bool = force_option("Build scenes whose OUT/SCENE.ply exists again."),
    device: str = device_option(),
    profile: str | None = profile_option("fuse"),
) -> None:
    """Fuse each scene's GT depth maps into its GT point cloud, for trainer evaluate --gt-clouds OUT.

    Same geometric-consistency filter and settings as trainer fuse (preset, the profile's fuse table,
    threshold options); there is no confidence for GT, the GT validity mask takes its place. Every view with
    GT is a reference, its pair.txt sources with GT its sources. Finished scenes are skipped (--force: built
    again); each PLY is written atomically, so a rerun resumes. The dataset is never written to: a cloud it
    ships stays as it is, and trainer evaluate uses that one for its scene."""
    from common.options import parse_size, select_device
    from trainer.evaluate import synthetic_gt_dir
    from trainer.gt_cloud import GtCloudSettings, build_gt_clouds, gt_cloud_path

    with refuse_bad_input():
        check_output_dir(out)
        config = _fusion_config(profile, preset, method, None, min_views, pixel_threshold, depth_threshold)
        settings = GtCloudSettings(
            layout=layout,
            list_name=dataset_list_name(list_name),
            size=None if size is None else parse_size(size),
            scenes=_scene_list(scenes),
        )
        counts = build_gt_clouds(data, out, config, settings, force=force, device=select_device(device))
    for scene, count in counts.items():
        state = "exists, skipped" if count is None else f"{count} points"
        shipped = synthetic_gt_dir(data, scene)
        note = "" if shipped is None else f" (the dataset ships {shipped / 'points.ply'}: trainer evaluate uses that)"
        typer.echo(f"{gt_cloud_path(out, scene)}: {state}{note}")


@app.command("render-cloud")
def render_cloud(
    ply: Path = typer.Option(..., help="Point cloud to render (PLY)."),
    data: Path = data_option("Dataset root (the cameras)."),
    scene: str = typer.Option(..., help="Scene whose camera to render from."),
    out: Path = typer.Option(..., help="PNG to write."),
    view: int | None = typer.Option(None, min=0, help="View id (default: the scene's first reference view)."),
    size: str | None = size_option("Render size (default: the scene's image size)"),
    error_vs: Path | None = typer.Option(None, help="GT cloud: also write OUT_error.ply/.png and OUT_compare.png."),
    error_max: float | None = typer.Option(None, help="Error given the brightest colour (default: 95th percentile)."),
    point_radius: int = typer.Option(1, min=0, help="Splat half-size in px (1: 3x3 squares)."),
    background: Background = typer.Option("white", help="Background colour."),
) -> None:
    """Render a point cloud from one of the scene's cameras (z-buffered splats), optionally coloured by error."""
    from common.options import parse_size
    from trainer.pictures import render_cloud_files
    from trainer.predict import open_with_size_hint

    with refuse_bad_input():
        check_output_file(out)
        dataset = open_with_size_hint(
            data,
            "pass --size WxH (multiples of 32) to render at another size",
            list_name=None,
            num_views=2,
            size=None if size is None else parse_size(size),
            load_depth=False,
        )
        refs = sorted({k[1] for k in dataset.keys if k[0] == scene})
        if not refs:
            raise ValueError(f"scene {scene!r} is not in {data} (scenes: {dataset.scenes[:20]})")
        view = refs[0] if view is None else view
        if view not in refs:
            raise ValueError(f"view {view} is not a reference view of scene {scene!r} (views: {refs})")
        result = render_cloud_files(
            ply,
            dataset.camera(scene, view),
            dataset.input_size(scene),
            out,
            error_vs,
            error_max,
            point_radius,
            background,  # fmt: skip
        )
    typer.echo(f"wrote {result.render}")
    if result.error_ply is not None:
        typer.echo(f"wrote {result.error_ply}, {result.error_render}, {result.comparison}")
        typer.echo(
            f"error colours: dark purple = 0 .. yellow = {result.max_error:.4g} (and beyond), world units; "
            f"median point error {result.median_error:.4g}"
        )


@app.command()
def prepare(
    images: Path = typer.Option(..., help="Folder of photos of one scene (.jpg, .jpeg, .png)."),
    out: Path = typer.Option(..., help="Dataset root to write the scene into (generic layout)."),
    scene: str | None = typer.Option(None, help="Scene name (default: the images folder's name)."),
    matcher: str = typer.Option("exhaustive", help="'exhaustive' (every pair) or 'sequential' (video frames)."),
    max_size: int | None = typer.Option(None, help="Longest side of the written images, px (default: the photos')."),
    colmap_model: Path | None = typer.Option(None, help="Start from this COLMAP model of the photos (no SfM)."),
    quiet: bool = typer.Option(False, help="No progress bars."),
) -> None:
    """Photos -> cameras, depth ranges and pairs by COLMAP structure from motion (CPU), as one scene of the
    generic layout (images/, cams/, pair.txt, sparse/, lists/). Rerunning redoes only what changed."""
    from trainer.prepare import PrepareOptions, prepare_scene

    with refuse_bad_input():
        options = PrepareOptions(matcher=matcher, max_size=max_size)
        report = prepare_scene(images, out, scene, options, colmap_model, progress=not quiet)
    w, h = report.size
    typer.echo(
        f"{report.scene_dir}: {report.views} views at {w}x{h}, {report.points} sparse points"
        + (f", {len(report.left_out)} images left out" if report.left_out else "")
        + f" ({', '.join(report.steps_run) or 'nothing'} run, {report.seconds:.1f} s)"
    )


if __name__ == "__main__":
    app()
