"""`stylegen`: the offline style-augmentation stage (STM auto-encoder, sparse points, GPM, render)."""

from __future__ import annotations

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Offline style augmentation: fit the WCT auto-encoder and the SPN, render style shards.",
)


def _not_yet(name: str) -> None:
    typer.echo(f"stylegen {name}: not implemented yet", err=True)
    raise typer.Exit(2)


@app.command("fit-ae")
def fit_ae() -> None:
    """Train the WCT auto-encoder's decoders on the dataset's images (issue 4)."""
    _not_yet("fit-ae")


@app.command()
def sparse() -> None:
    """Triangulate sparse COLMAP points per scene with the known cameras (issue 4)."""
    _not_yet("sparse")


@app.command("fit-spn")
def fit_spn() -> None:
    """Train the spatial propagation network (issue 4)."""
    _not_yet("fit-spn")


@app.command()
def render() -> None:
    """Render style-augmented samples into HDF5 shards (issue 4)."""
    _not_yet("render")


if __name__ == "__main__":
    app()
