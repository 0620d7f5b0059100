"""`trainer`: label splits, semi-supervised CasMVSNet training, depth prediction, fusion, evaluation.

Each command imports its module lazily so `--help` stays fast.
"""

from __future__ import annotations

import inspect
from pathlib import Path

import typer

from common.errors import refuse_bad_input

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Train CasMVSNet semi-supervised (SDA-MVS) and predict, fuse and evaluate depth.",
)


@app.command()
def split(
    data: Path = typer.Option(..., help="Dataset root (any supported layout)."),
    out: Path = typer.Option(..., help="Split file to write (JSON)."),
    ratio: float = typer.Option(0.1, help="Share mu of labeled samples, 0 < mu < 1."),
    mode: str = typer.Option("scenes", help="'scenes' (10%-S: whole scenes labeled) or 'views' (10%-V)."),
    seed: int = typer.Option(0, help="Seed of the random draw."),
    layout: str = typer.Option("auto", help="Dataset layout: auto, dtu_train, generic, blendedmvs."),
    list_name: str = typer.Option("train", "--list", help="Which scene list of the dataset to split."),
) -> None:
    """Draw labeled/unlabeled samples and write one split file that stylegen and trainer both read.

    A sample unit is (scene, reference view); all its lights share the label. The file records every
    parameter and the dataset's fingerprint, and both stages refuse it for another dataset.
    """
    from common.datasets import MVSDataset
    from common.splits import make_split, write_split

    with refuse_bad_input():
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

Settings come from the defaults < --profile demo|dtu|blendedmvs (trainer/profiles/*.toml) < --config FILE < options.
K GPUs: torchrun --nproc_per_node K -m trainer.cli fit ...; one GPU, same global batch: --accumulate K."""


def _fit_options() -> list[inspect.Parameter]:
    """One typer option per FitConfig field (default None = not given, so profiles and files can set it)."""
    from trainer.config import CONFIG_FIELDS, FitConfig, field_type

    defaults = FitConfig()
    parameters = []
    for name, spec in CONFIG_FIELDS.items():
        if not spec.metadata["cli"]:
            continue
        kind = field_type(name)
        flag = spec.metadata["flag"] or "--" + name.replace("_", "-")
        declared = f"{flag}/--no-{flag[2:]}" if kind is bool else flag
        annotation = {bool: bool, int: int, float: float}.get(kind, str)
        default = getattr(defaults, name)
        shown = "x".join(map(str, default)) if name == "size" else default
        shown = ",".join(f"{v:g}" for v in shown) if isinstance(shown, tuple) else shown
        shown = f"{shown:g}" if isinstance(shown, float) else shown
        text = spec.metadata["help"] + ("" if default is None else f" (default {shown})")
        option = typer.Option(None, declared, help=text, rich_help_panel=spec.metadata["panel"], show_default=False)
        parameters.append(
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation | None)
        )
    return parameters


@app.command(epilog=FIT_EXAMPLES)
def fit(
    config: Path | None = typer.Option(None, "--config", help="TOML file of settings (keys as the options)."),
    profile: str | None = typer.Option(None, help="Packaged profile: demo, dtu, blendedmvs."),
    resume: bool = typer.Option(False, help="Continue from the newest checkpoint in --out (fresh if none)."),
    **settings: object,
) -> None:
    """Train CasMVSNet with the SDA-MVS objective, L = L_sup + L_photo + 0.1 L_consis + 1.0 L_style.

    Each step draws a labeled batch (and its style variant) and an unlabeled batch.
    An epoch is one pass over the larger stream, the smaller one cycled (see trainer.loop).
    Writes log.jsonl, config.json and checkpoints (model_{epoch:06d}.ckpt, last.ckpt) to --out.
    Exit status 1 for bad input, 3 when the loss stays non-finite; --resume continues a run.
    """
    from trainer.config import build_config
    from trainer.loop import NonFiniteLoss
    from trainer.loop import fit as run_fit

    with refuse_bad_input():
        run_config = build_config(profile, config, settings)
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
    data: Path = typer.Option(..., help="Dataset root (any supported layout)."),
    checkpoint: Path = typer.Option(
        ..., help="CasMVSNet checkpoint: ours (trainer fit), an official .ckpt, or a run directory (its newest)."
    ),
    out: Path = typer.Option(..., help="Prediction folder (MVSNet layout: SCENE/depth_est, confidence, cams)."),
    views: int | None = typer.Option(None, help="Views per sample, reference included (default: profile's, else 5)."),
    size: str | None = typer.Option(None, help="Input size WxH, multiples of 32 (default: profile's, else native)."),
    list_name: str = typer.Option("test", "--list", help="Scene list of the dataset; 'all': every scene."),
    device: str = typer.Option("auto", help="auto (CUDA when available), cpu or cuda."),
    amp: str = typer.Option("none", help="none, bf16 or fp16 (torch.autocast, CUDA only)."),
    light: int | None = typer.Option(None, help="Light to predict with (default: each scene's lowest: 0 on DTU)."),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes (default: all of the list)."),
    profile: str | None = typer.Option(
        None, help="Test-time defaults: dtu (5 views, 1152x864), blendedmvs (5, 768x576), tnt (7, 1920x1056)."
    ),
    force: bool = typer.Option(False, help="Predict complete scenes again."),
) -> None:
    """Predict depth and confidence per view (batch 1, inference mode); complete scenes are skipped."""
    from common.options import parse_size
    from trainer.predict import PredictSettings, predict_dataset, resolve_views_and_size

    with refuse_bad_input():
        if amp not in ("none", "bf16", "fp16"):
            raise ValueError(f"--amp must be none, bf16 or fp16, got {amp!r}")
        num_views, input_size = resolve_views_and_size(profile, views, None if size is None else parse_size(size))
        settings = PredictSettings(
            num_views=num_views,
            size=input_size,
            list_name=None if list_name == "all" else list_name,
            light=light,
            amp=amp,
            device=device,
            scenes=_scene_list(scenes),
        )
        results = predict_dataset(data, checkpoint, out, settings, force=force)
    for r in results:
        state = "complete, skipped" if r.skipped else "predicted"
        typer.echo(f"{out / r.scene}: {len(r.views)} views {state}")


@app.command()
def fuse(
    depths: Path = typer.Option(..., help="Prediction folder (trainer predict --out)."),
    out: Path = typer.Option(..., help="Folder for the clouds: OUT/SCENE.ply."),
    data: Path | None = typer.Option(None, help="Dataset root, for its pair.txt (default: DEPTHS/SCENE/pair.txt)."),
    method: str | None = typer.Option(None, help="normal or dynamic (default: the preset's)."),
    preset: str = typer.Option("casmvsnet", help="casmvsnet (conf 0.9, 5 views), mvsnet (0.8, 3) or dynamic."),
    conf: float | None = typer.Option(
        None, help="Confidence threshold (default: the preset's, 0.9 casmvsnet, 0.8 mvsnet)."
    ),
    min_views: int | None = typer.Option(
        None, help="Consistent source views needed (default: the preset's, 5 casmvsnet, 3 mvsnet)."
    ),
    pixel_threshold: float | None = typer.Option(None, help="Reprojection error limit, px (default: 1)."),
    depth_threshold: float | None = typer.Option(None, help="Relative depth error limit (default: 0.01)."),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes (default: every scene folder)."),
    force: bool = typer.Option(False, help="Fuse scenes whose PLY exists again."),
    device: str = typer.Option("cpu", help="Torch device for fusion."),
) -> None:
    """Fuse each scene's depth maps into one binary PLY (geometric-consistency filter, colours from images/)."""
    from dataclasses import replace

    from trainer.fusion import PRESETS
    from trainer.predict import fuse_predictions

    with refuse_bad_input():
        if preset not in PRESETS:
            raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {preset!r}")
        overrides = {
            "method": method,
            "confidence_threshold": conf,
            "min_consistent_views": min_views,
            "pixel_threshold": pixel_threshold,
            "relative_depth_threshold": depth_threshold,
        }
        config = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
        counts = fuse_predictions(depths, out, config, data, _scene_list(scenes), force=force, device=device)
    for scene, count in counts.items():
        typer.echo(f"{out / scene}.ply: " + ("exists, skipped" if count is None else f"{count} points"))


@app.command()
def evaluate(
    pred: Path = typer.Option(..., help="Prediction folder (trainer predict --out)."),
    data: Path = typer.Option(..., help="Dataset root: GT depth maps and, for synthetic data, GT clouds."),
    out: Path = typer.Option(..., help="Metrics file to write (JSON)."),
    clouds: Path | None = typer.Option(None, help="Folder of fused clouds SCENE.ply (default: PRED)."),
    protocol: str = typer.Option(
        "auto", help="Clouds: dtu, tnt or auto (DTU where the GT has an ObsMask; T&T with --tau)."
    ),
    tau: float | None = typer.Option(None, help="T&T distance threshold, world units."),
    dtu_gt: Path | None = typer.Option(None, help="Official DTU 'MVS Data' folder (Points/stl, ObsMask)."),
    spacing: float = typer.Option(0.2, help="DTU thinning of the prediction, world units (mm)."),
    cap: float = typer.Option(20.0, help="DTU outlier cap, world units (mm)."),
    scenes: str | None = typer.Option(None, help="Comma-separated scenes (default: every scene folder of PRED)."),
) -> None:
    """Depth-map metrics (MAE, % within 0.8/1.6/3.2 intervals) and point-cloud metrics; table and JSON."""
    import json

    from common.io import write_text_atomic
    from trainer.metrics import format_table
    from trainer.predict import EvalSettings, evaluate_predictions, table_rows

    with refuse_bad_input():
        if protocol not in ("auto", "dtu", "tnt"):
            raise ValueError(f"--protocol must be auto, dtu or tnt, got {protocol!r}")
        settings = EvalSettings(clouds, protocol, tau, dtu_gt, spacing, cap, _scene_list(scenes))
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


@app.command("render-cloud")
def render_cloud(
    ply: Path = typer.Option(..., help="Point cloud to render (PLY)."),
    data: Path = typer.Option(..., help="Dataset root (the cameras)."),
    scene: str = typer.Option(..., help="Scene whose camera to render from."),
    out: Path = typer.Option(..., help="PNG to write."),
    view: int | None = typer.Option(None, help="View id (default: the scene's first reference view)."),
    size: str | None = typer.Option(None, help="Render size WxH, multiples of 32 (default: the scene's image size)."),
    error_vs: Path | None = typer.Option(None, help="GT cloud: also write OUT_error.ply/.png and OUT_compare.png."),
    error_max: float | None = typer.Option(None, help="Error given the brightest colour (default: 95th percentile)."),
    point_radius: int = typer.Option(1, help="Splat half-size in px (1: 3x3 squares)."),
    background: str = typer.Option("white", help="white or black."),
) -> None:
    """Render a point cloud from one of the scene's cameras (z-buffered splats), optionally coloured by error."""
    from common.options import parse_size
    from trainer.pictures import BACKGROUNDS, render_cloud_files
    from trainer.predict import open_dataset

    with refuse_bad_input():
        if background not in BACKGROUNDS:
            raise ValueError(f"--background must be one of {sorted(BACKGROUNDS)}, got {background!r}")
        dataset = open_dataset(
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
