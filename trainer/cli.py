"""`trainer`: label splits, semi-supervised CasMVSNet training, depth prediction, fusion, evaluation.

Each command imports its module lazily so `--help` stays fast; the options of each come from its settings
dataclass (trainer.config, trainer.settings; :mod:`common.settings`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import typer

from common.cli_options import data_option, device_option, force_option, profile_option, size_option
from common.errors import refuse_bad_input
from common.options import dataset_list_name
from common.runtime.outputs import check_output_dir, check_output_file
from common.settings import config_option, declared, resolve, with_settings, write_effective
from trainer.choices import Background
from trainer.config import FitConfig
from trainer.settings import EvalSettings, FuseSettings, GtCloudSettings, PredictSettings, PrepareOptions, SplitSettings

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
@with_settings(SplitSettings, "split")
def split(
    data: Path = data_option(),
    out: Path = typer.Option(..., help="Split file to write (JSON)."),
    config: Path | None = config_option(),
    **settings: Any,
) -> None:
    """Draw labeled/unlabeled samples and write one split file that stylegen and trainer both read.

    A sample unit is (scene, reference view); all its lights share the label. The file records every
    parameter and the dataset's fingerprint, and both stages refuse it for another dataset.
    """
    from common.data.datasets import MVSDataset
    from common.data.splits import make_split, write_split

    with refuse_bad_input():
        check_output_file(out)
        resolved = resolve(SplitSettings, "split", None, config, settings)
        chosen = resolved.settings
        dataset = MVSDataset(
            data, list_name=dataset_list_name(chosen.list_name), layout=chosen.layout, load_depth=False
        )
        result = make_split(
            dataset.units(), dataset.fingerprint(), chosen.ratio, chosen.mode, chosen.seed, dataset=str(data)
        )
        write_split(out, result)
        write_effective(out, "split", resolved)
    typer.echo(
        f"{out}: {len(result.labeled)} labeled and {len(result.unlabeled)} unlabeled (scene, reference view) units, "
        f"every light alike (mode {chosen.mode}, ratio {chosen.ratio}, seed {chosen.seed}) of "
        f"{len(dataset.scenes)} scenes in {data}"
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


@app.command(epilog=FIT_EXAMPLES)
@with_settings(FitConfig, "fit")
def fit(
    config: Path | None = config_option(),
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


@app.command()
@with_settings(PredictSettings, "predict")
def predict(
    data: Path = data_option(),
    checkpoint: Path = typer.Option(
        ..., help="CasMVSNet checkpoint: ours (trainer fit), an official .ckpt, or a run directory (its newest)."
    ),
    out: Path = typer.Option(..., help="Prediction folder (MVSNet layout: SCENE/depth_est, confidence, cams)."),
    profile: str | None = profile_option("predict"),
    config: Path | None = config_option(),
    force: bool = force_option("Predict complete scenes again."),
    **settings: Any,
) -> None:
    """Predict depth and confidence per view (batch 1, inference mode); complete scenes are skipped.

    A reference view with fewer sources than --views - 1 repeats its best source (CasMVSNet's padding),
    said once in a warning naming the scenes. A second process writing into the same --out is refused."""
    from trainer.predict import predict_dataset

    with refuse_bad_input():
        check_output_dir(out)
        resolved = resolve(PredictSettings, "predict", profile, config, settings)
        results = predict_dataset(data, checkpoint, out, resolved.settings, force=force)
        write_effective(out, "predict", resolved)
    for r in results:
        state = "complete, skipped" if r.skipped else "predicted"
        typer.echo(f"{out / r.scene}: {len(r.views)} views {state}")


@app.command()
@with_settings(FuseSettings, "fuse")
def fuse(
    depths: Path = typer.Option(..., help="Prediction folder (trainer predict --out)."),
    out: Path = typer.Option(..., help="Folder for the clouds: OUT/SCENE.ply."),
    data: Path | None = typer.Option(None, help="Dataset root, for its pair.txt (default: DEPTHS/SCENE/pair.txt)."),
    profile: str | None = profile_option("fuse"),
    config: Path | None = config_option(),
    force: bool = force_option("Fuse scenes whose PLY exists again."),
    device: str = device_option(),
    **settings: Any,
) -> None:
    """Fuse each scene's depth maps into one binary PLY (geometric-consistency filter, colours from images/)."""
    from common.options import select_device
    from trainer.predict import fuse_predictions

    with refuse_bad_input():
        check_output_dir(out)
        resolved = resolve(FuseSettings, "fuse", profile, config, settings)
        chosen, torch_device = resolved.settings, select_device(device)
        counts = fuse_predictions(
            depths, out, chosen.fusion_config(), data, chosen.scenes, force=force, device=torch_device
        )
        write_effective(out, "fuse", resolved)
    for scene, count in counts.items():
        typer.echo(f"{out / scene}.ply: " + ("exists, skipped" if count is None else f"{count} points"))


@app.command()
@with_settings(EvalSettings, "evaluate")
def evaluate(
    pred: Path = typer.Option(..., help="Prediction folder (trainer predict --out)."),
    data: Path = typer.Option(..., help="Dataset root: GT depth maps and, for synthetic data, GT clouds."),
    out: Path = typer.Option(..., help="Metrics file to write (JSON)."),
    config: Path | None = config_option(),
    **settings: Any,
) -> None:
    """Depth-map metrics (MAE, % within 0.8/1.6/3.2 intervals) and point-cloud metrics; table and JSON."""
    import json

    from common.data.io import write_text_atomic
    from trainer.evaluate import evaluate_predictions, table_rows
    from trainer.metrics import format_table

    with refuse_bad_input():
        check_output_file(out)
        resolved = resolve(EvalSettings, "evaluate", None, config, settings)
        report = evaluate_predictions(pred, data, resolved.settings, log=lambda note: typer.echo(note, err=True))
        rows = table_rows(report)
        if not rows:
            raise ValueError("nothing to evaluate: no GT depth maps and no fused clouds")
        report = {"pred": str(pred), "data": str(data), **report}
        write_text_atomic(out, json.dumps(report, indent=2, allow_nan=False) + "\n")
        write_effective(out, "evaluate", resolved)
    if report["depth"]:
        typer.echo(f"Depth maps: {report['depth']['note']}.\n")
    typer.echo(format_table(rows))
    typer.echo(f"\nwrote {out}")


@app.command("gt-cloud")
@with_settings(GtCloudSettings, "gt-cloud")
@with_settings(FuseSettings, "fuse", skip=("conf", "scenes"))
def gt_cloud(
    data: Path = data_option(
        "Dataset root with GT depth maps: generic (GTA-SfM as common.sources.gta_sfm converts it), dtu_train, blendedmvs."
    ),
    out: Path = typer.Option(
        ..., help="Folder for the GT clouds, OUT/SCENE.ply (binary PLY); give it to trainer evaluate --gt-clouds."
    ),
    profile: str | None = profile_option("fuse"),
    force: bool = force_option("Build scenes whose OUT/SCENE.ply exists again."),
    device: str = device_option(),
    **settings: Any,
) -> None:
    """Fuse each scene's GT depth maps into its GT point cloud, for trainer evaluate --gt-clouds OUT.

    Same geometric-consistency filter and settings as trainer fuse (preset, the profile's fuse table,
    threshold options); there is no confidence for GT, the GT validity mask takes its place. Every view with
    GT is a reference, its pair.txt sources with GT its sources. Finished scenes are skipped (--force: built
    again); each PLY is written atomically, so a rerun resumes. The dataset is never written to: a cloud it
    ships stays as it is, and trainer evaluate uses that one for its scene."""
    from common.options import select_device
    from trainer.evaluate import synthetic_gt_dir
    from trainer.gt_cloud import build_gt_clouds, gt_cloud_path

    with refuse_bad_input():
        check_output_dir(out)
        names = set(declared(GtCloudSettings))
        fusion = resolve(FuseSettings, "fuse", profile, None, {k: v for k, v in settings.items() if k not in names})
        views = resolve(GtCloudSettings, "gt-cloud", None, None, {k: v for k, v in settings.items() if k in names})
        config = replace(fusion.settings, conf=None).fusion_config()
        counts = build_gt_clouds(data, out, config, views.settings, force=force, device=select_device(device))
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
@with_settings(PrepareOptions, "prepare")
def prepare(
    images: Path = typer.Option(..., help="Folder of photos of one scene (.jpg, .jpeg, .png)."),
    out: Path = typer.Option(..., help="Dataset root to write the scene into (generic layout)."),
    scene: str | None = typer.Option(None, help="Scene name (default: the images folder's name)."),
    colmap_model: Path | None = typer.Option(None, help="Start from this COLMAP model of the photos (no SfM)."),
    config: Path | None = config_option(),
    quiet: bool = typer.Option(False, help="No progress bars."),
    **settings: Any,
) -> None:
    """Photos -> cameras, depth ranges and pairs by COLMAP structure from motion (CPU), as one scene of the
    generic layout (images/, cams/, pair.txt, sparse/, lists/). Rerunning redoes only what changed."""
    from trainer.prepare import prepare_scene

    with refuse_bad_input():
        resolved = resolve(PrepareOptions, "prepare", None, config, settings)
        report = prepare_scene(images, out, scene, resolved.settings, colmap_model, progress=not quiet)
        write_effective(report.scene_dir, "prepare", resolved)
    w, h = report.size
    typer.echo(
        f"{report.scene_dir}: {report.views} views at {w}x{h}, {report.points} sparse points"
        + (f", {len(report.left_out)} images left out" if report.left_out else "")
        + f" ({', '.join(report.steps_run) or 'nothing'} run, {report.seconds:.1f} s)"
    )


if __name__ == "__main__":
    app()
