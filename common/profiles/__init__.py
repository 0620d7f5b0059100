"""Profiles: one TOML file per dataset setting (``common/profiles/NAME.toml``: demo, dtu, blendedmvs, tnt) with one
table per command that reads it: ``[fit]``, ``[fit-ae]``, ``[fit-spn]``, ``[render]``, ``[predict]``, ``[fuse]``.

A table's keys are the command's setting names, the fields of its settings dataclass (underscores:
``steps_per_level = 40``; :mod:`common.settings`); sizes are ``[W, H]`` (or ``"WxH"``), lists of numbers TOML
arrays. A command given ``--profile NAME`` takes its table's values over its defaults; ``--config FILE`` and
the command line win over them. A profile holds only the tables that make sense for it (tnt: test time only);
asking a command for a table the profile lacks is an error. Every check names the file and the key: unknown
tables (here), unknown keys and values of the wrong type or out of range (:func:`profile_table` with the
command's reading of its fields).
"""

from __future__ import annotations

import tomllib
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from common.errors import DataError

PROFILE_DIR = Path(__file__).parent
Command = Literal["fit", "fit-ae", "fit-spn", "render", "predict", "fuse"]
COMMANDS: tuple[str, ...] = typing.get_args(Command)


def profile_names(directory: Path = PROFILE_DIR) -> list[str]:
    """The packaged profiles, sorted."""
    return sorted(p.stem for p in directory.glob("*.toml"))


def profile_path(name: str, directory: Path = PROFILE_DIR) -> Path:
    """``DIRECTORY/NAME.toml``; ValueError listing the profiles when there is none."""
    path = directory / f"{name}.toml"
    if not path.is_file():
        raise ValueError(f"no profile {name!r}; packaged: {', '.join(profile_names(directory))}")
    return path


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """A TOML file's content; DataError naming the file (and ``what`` it should be) if unreadable or not TOML."""
    try:
        return tomllib.loads(path.read_text())
    except OSError as error:
        raise DataError(path, f"cannot read {what}: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise DataError(path, f"not valid TOML: {error}") from None


def _read(path: Path) -> dict[str, Any]:
    raw = read_toml(path, "profile")
    for table, body in raw.items():
        if table not in COMMANDS or not isinstance(body, dict):
            raise DataError(path, f"{table!r} is not a command table; a profile holds tables of {', '.join(COMMANDS)}")
    return raw


def read_profile(name: str, directory: Path = PROFILE_DIR) -> dict[str, dict[str, Any]]:
    """Every table of profile ``name`` as TOML gives it (table names checked); DataError naming the file."""
    return {table: dict(body) for table, body in _read(profile_path(name, directory)).items()}


Converter = Callable[[str, Any], Any]


def profile_table(name: str, command: Command, convert: Converter, directory: Path = PROFILE_DIR) -> dict[str, Any]:
    """Table ``[command]`` of profile ``name``, each value converted by ``convert(key, value)``, which raises
    KeyError for an unknown key, ValueError or TypeError for a bad value (:func:`common.settings.profile_settings`
    reads a table as a settings dataclass's fields). DataError naming the file, table and key for anything
    refused."""
    path = profile_path(name, directory)
    tables = read_profile(name, directory)
    if command not in tables:
        raise DataError(path, f"has no [{command}] table (it has {', '.join(f'[{t}]' for t in tables) or 'none'})")
    settings = {}
    for key, value in tables[command].items():
        try:
            settings[key] = convert(key, value)
        except KeyError:
            raise DataError(path, f"[{command}] has an unknown key {key!r}") from None
        except (TypeError, ValueError) as error:
            raise DataError(path, f"[{command}] {key}: {error}") from None
    return settings


def profile_values(command: Command, key: str) -> str:
    """What the packaged profiles set ``[command] key`` to, for --help: ``"demo 40, dtu 2000"`` (profiles that
    do not set it left out; sizes ``[W, H]`` as WxH, other arrays joined by commas)."""
    return ", ".join(
        f"{name} {shown_value(key, tables[command][key])}"
        for name in profile_names()
        if key in (tables := read_profile(name)).get(command, {})
    )


def shown_value(key: str, value: Any) -> str:
    """A setting as --help shows it: sizes (key ``size``) as WxH, arrays joined by commas, floats by %g."""
    if isinstance(value, (list, tuple)):
        return ("x" if key == "size" else ",").join(shown_value("", v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def profiles_help(command: Command) -> str:
    """The --profile help text of ``command``: the profiles that have its table."""
    names = [n for n in profile_names() if command in read_profile(n)]
    return f"Defaults from a packaged profile, common/profiles/NAME.toml \\[{command}]: {', '.join(names)}."
