"""common.settings: one declaration per setting gives the option, the profile key and the --config key; one
coercer; the precedence defaults < profile < --config < command line, each refusal naming its source; the
effective settings written beside the output; and every command's options built from its dataclass."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import pytest
import typer
from typer.testing import CliRunner

from common.errors import DataError
from common.settings import (
    check_settings,
    coerce,
    read_config_file,
    resolve,
    setting,
    with_settings,
    write_effective,
)
from stylegen.cli import app as stylegen_app
from stylegen.fit_ae import AESettings
from trainer.cli import app as trainer_app


def check_even(value: int) -> None:
    if value % 2:
        raise ValueError("odd")


def comma_ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(","))


@dataclass(frozen=True)
class Toy:
    """A settings dataclass with one field of each kind the system reads."""

    steps: int = setting(10, "Steps.", min=1)
    lr: float = setting(0.5, "Rate, > 0.", min=0.0, min_open=True)
    mode: Literal["fast", "slow"] = setting("fast", "Mode.")
    size: tuple[int, int] | None = setting(None, "Size WxH.")
    weights: tuple[float, ...] = setting((1.0, 2.0), "Weights.")
    names: tuple[str, ...] | None = setting(None, "Names.")
    root: Path | None = setting(None, "A folder.")
    quiet: bool = setting(False, "Quiet.")
    levels: tuple[int, ...] = setting((2, 1), "Levels.", flag="--lv", parse=comma_ints)
    even: int = setting(2, "An even number.", check=check_even)

    def __post_init__(self) -> None:
        check_settings(self)


@pytest.mark.parametrize(
    ("name", "text", "value"),
    [
        ("steps", 3, 3),
        ("lr", 1, 1.0),  # an int where a float is wanted
        ("size", "64x32", (64, 32)),
        ("size", [64, 32], (64, 32)),
        ("weights", "0.5,1,2", (0.5, 1.0, 2.0)),
        ("weights", [0, 1], (0.0, 1.0)),
        ("names", "a, b", ("a", "b")),
        ("root", "/x/y", Path("/x/y")),
        ("levels", "3,2", (3, 2)),
        ("levels", [3, 2], (3, 2)),  # a TOML array read by the field's parser
    ],
)
def test_one_coercer_reads_command_line_text_and_toml_values_alike(name: str, text: Any, value: Any) -> None:
    assert coerce(Toy, name, text) == value


@pytest.mark.parametrize(
    ("name", "value", "says"),
    [
        ("steps", 0, "--steps must be >= 1, got 0"),
        ("steps", "3", "--steps must be an integer, got '3'"),
        ("lr", 0.0, "--lr must be > 0, got 0.0"),
        ("lr", float("nan"), "--lr must be a finite number, got nan"),
        ("mode", "medium", "--mode must be one of fast, slow, got 'medium'"),
        ("size", "64", "--size must be a size WIDTHxHEIGHT such as 640x512 (or [W, H]), got '64'"),
        ("quiet", "yes", "--quiet must be true/false, got 'yes'"),
        ("even", 3, "--even: odd"),
    ],
)
def test_a_refused_value_names_what_was_wanted(name: str, value: Any, says: str) -> None:
    with pytest.raises(ValueError) as error:
        coerce(Toy, name, value, "--" + name)
    assert str(error.value) == says


def test_precedence_defaults_profile_config_command_line_and_the_sources_recorded(tmp_path: Path) -> None:
    config = tmp_path / "run.toml"
    config.write_text("steps = 30\nmode = 'slow'\n")
    resolved = resolve(Toy, "toy", config_file=config, given={"steps": 7, "lr": None})
    assert (resolved.settings.steps, resolved.settings.mode, resolved.settings.lr) == (7, "slow", 0.5)
    assert resolved.sources["steps"] == "command line"
    assert resolved.sources["mode"] == f"config {config}"
    assert resolved.sources["lr"] == "default"
    # a packaged profile sits under --config and the command line
    ae = resolve(AESettings, "fit-ae", "demo", given={"crop": 48})
    assert ae.settings.crop == 48 and ae.settings.steps_per_level == 40
    assert ae.sources["steps_per_level"].startswith("profile ") and ae.sources["steps_per_level"].endswith("[fit-ae]")


def test_config_files_refuse_unknown_keys_and_bad_values_naming_the_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("stepz = 3\n")
    with pytest.raises(DataError, match=r"unknown setting\(s\) \['stepz'\]") as error:
        read_config_file(Toy, bad)
    assert error.value.path == bad
    bad.write_text("steps = 0\n")
    with pytest.raises(DataError, match="steps must be >= 1, got 0"):
        resolve(Toy, "toy", config_file=bad)


def test_the_effective_settings_go_beside_the_output_with_their_sources(tmp_path: Path) -> None:
    resolved = resolve(Toy, "toy", given={"size": "64x32", "root": "/r"})
    folder = tmp_path / "out"
    folder.mkdir()
    written = write_effective(folder, "toy", resolved)
    assert written == folder / "toy.settings.json"
    record = json.loads(written.read_text())
    assert record["settings"]["size"] == [64, 32] and record["settings"]["root"] == "/r"
    assert record["sources"]["size"] == "command line" and record["sources"]["steps"] == "default"
    output = tmp_path / "ae.pt"
    output.write_bytes(b"x")
    assert write_effective(output, "toy", resolved) == tmp_path / "ae.pt.settings.json"


def test_a_command_gets_one_option_per_field_that_reads_like_the_files(tmp_path: Path) -> None:
    app = typer.Typer()
    seen: dict[str, Any] = {}

    @app.command()
    @with_settings(Toy, "toy")
    def run(config: Path | None = typer.Option(None, "--config"), **settings: Any) -> None:
        seen["toy"] = resolve(Toy, "toy", config_file=config, given=settings).settings

    (tmp_path / "c.toml").write_text("steps = 30\nquiet = true\n")
    result = CliRunner().invoke(app, ["--config", str(tmp_path / "c.toml"), "--lv", "4,3", "--size", "96x64"])
    assert result.exit_code == 0, result.output
    assert seen["toy"] == Toy(steps=30, quiet=True, levels=(4, 3), size=(96, 64))
    assert CliRunner().invoke(app, ["--steps", "0"]).exit_code == 2  # ranged numbers: typer refuses at parse
    assert "--no-quiet" in CliRunner().invoke(app, ["--help"]).output


COMMANDS = {
    trainer_app: ("split", "fit", "predict", "fuse", "evaluate", "gt-cloud", "prepare"),
    stylegen_app: ("fit-ae", "sparse", "fit-spn", "render", "preview", "gap", "fit-universal"),
}


@pytest.mark.parametrize(("app", "command"), [(app, c) for app, names in COMMANDS.items() for c in names])
def test_every_command_takes_a_config_file_or_its_profile(app: typer.Typer, command: str) -> None:
    text = CliRunner().invoke(app, [command, "--help"], terminal_width=200).output
    assert "--config" in text or "--profile" in text, command
