"""`trainer`: label splits, semi-supervised CasMVSNet training, depth prediction, fusion, evaluation.

Each command imports its module lazily so `--help` stays fast.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Train CasMVSNet semi-supervised (SDA-MVS) and predict, fuse and evaluate depth.",
)


def _not_yet(name: str) -> None:
    typer.echo(f"trainer {name}: not implemented yet", err=True)
    raise typer.Exit(2)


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

    dataset = MVSDataset(data, list_name=list_name, layout=layout, load_depth=False)
    try:
        result = make_split(dataset.units(), dataset.fingerprint(), ratio, mode, seed, dataset=str(data))
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    write_split(out, result)
    typer.echo(
        f"{out}: {len(result.labeled)} labeled and {len(result.unlabeled)} unlabeled units "
        f"({mode}, ratio {ratio}, seed {seed}) of {len(dataset.scenes)} scenes in {data}"
    )


@app.command()
def fit() -> None:
    """Train CasMVSNet with the SDA-MVS objective (issue 3)."""
    _not_yet("fit")


@app.command()
def predict() -> None:
    """Predict depth and confidence maps (issue 5)."""
    _not_yet("predict")


@app.command()
def fuse() -> None:
    """Fuse depth maps into point clouds (issue 5)."""
    _not_yet("fuse")


@app.command()
def evaluate() -> None:
    """Evaluate depth maps and point clouds against ground truth (issue 5)."""
    _not_yet("evaluate")


if __name__ == "__main__":
    app()
