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
    """Draw labeled/unlabeled samples and write one split file that stylegen and trainer both read."""
    _not_yet("split")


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
