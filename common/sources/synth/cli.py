"""The generator's command line, ``python -m common.sources.synth``: a profile plus explicit overrides.

Bad options exit with status 2 and one ``error:`` line (:func:`common.errors.refuse_bad_input`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from common.errors import refuse_bad_input
from common.options import parse_size
from common.sources.synth.config import PROFILES, config_for
from common.sources.synth.domains import DOMAINS
from common.sources.synth.generate import generate

app = typer.Typer(add_completion=False, help="Generate synthetic DTU-like multi-view scenes with exact GT.")

DOMAIN_HELP = "Domains (--domain; the same seed gives the same geometry in every domain):\n\n" + "\n".join(
    f"{name}: {domain.summary}" for name, domain in DOMAINS.items()
)


def _profile_help() -> str:
    return "; ".join(
        f"{name}: {c.scenes} scenes x {c.views} views x {c.lights} lights at {c.width}x{c.height}"
        for name, c in PROFILES.items()
    )


@app.command(epilog=DOMAIN_HELP)
def main(
    out: Path = typer.Option(..., help="Output folder (created; re-running with the same config is a no-op)."),
    profile: str = typer.Option("demo", help=f"Preset sizes: {_profile_help()}."),
    scenes: int | None = typer.Option(None, help="Number of scenes, >= 3 (default: the profile's)."),
    views: int | None = typer.Option(None, help="Cameras of the rig, 2..49 (default: the profile's)."),
    lights: int | None = typer.Option(None, help="Lighting conditions per view (default: the profile's)."),
    size: str | None = typer.Option(None, help="Image size WxH, multiples of 32 (default: the profile's)."),
    seed: int | None = typer.Option(None, help="Seed of every random choice (default: 0)."),
    layout: str | None = typer.Option(
        None,
        help="'generic' (per-scene folders), 'dtu' (DTU training layout) or 'blendedmvs' (the BlendedMVS low-res"
        " layout; one light) (default: generic).",
    ),  # fmt: skip
    domain: str | None = typer.Option(
        None,
        help="How the scenes are imaged (lights, cast, tone, noise, blur, palette; not the geometry): "
        f"{', '.join(DOMAINS)} (default: mixed). See the list below.",
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Generate synthetic DTU-like scenes (textured ground, backdrop and objects; exact depth, masks, cams,
    pairs, GT points and observation masks). Explicit options override the profile."""
    try:
        width, height = parse_size(size) if size is not None else (None, None)
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--size") from None
    with refuse_bad_input(exit_code=2):
        config = config_for(profile, scenes=scenes, views=views, lights=lights, width=width, height=height,
                            seed=seed, layout=layout, domain=domain)  # fmt: skip
        generate(out, config, progress=not quiet)
