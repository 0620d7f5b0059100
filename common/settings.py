"""One settings system for every command of both tools.

A command's settings are one frozen dataclass whose fields are declared with :func:`setting`: the type (the
field's annotation), the default, the --help text, the limits (``min``/``max``/``min_open``), the choices (a
``Literal`` annotation), an optional text parser and an optional check. From that one declaration come:

- the command-line option (:func:`command_parameters`: flag ``--field-name`` unless declared, default None =
  not given, its --help states the default and what each packaged profile sets);
- the profile key (``common/profiles/NAME.toml``, table ``[command]``, key = field name) and the ``--config
  FILE`` key (a TOML file of top-level keys named like the fields);
- the reading of a value from any of them (:func:`coerce`: one coercer for TOML values and command-line text)
  and its checks (:func:`check_value`).

Precedence (:func:`resolve`): the dataclass's defaults < ``--profile NAME``'s ``[command]`` table < ``--config
FILE`` < options given on the command line. Every value is checked where it comes from, so a refusal names
its source: the flag, or the file and key. :func:`write_effective` writes the result (every value, and
where it came from) beside the command's output, as ``COMMAND.settings.json`` in an output folder or
``FILE.settings.json`` beside an output file.

Values: bool, int, float (ints accepted), str, :class:`pathlib.Path`, a ``Literal`` of strings, a size
``tuple[int, int]`` (``"WxH"`` or ``[W, H]``), ``tuple[X, ...]`` (``"a,b,c"`` or an array), dict (a TOML table,
config files only) and ``X | None``. A field's ``parse`` reads text (and arrays, joined by commas) its own way
(the STM levels: ``"5,4,rgb"``).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, TypeVar

from common.errors import DataError
from common.options import check_choice, parse_size
from common.profiles import PROFILE_DIR, Command, profile_path, profile_table, profile_values, read_toml, shown_value

S = TypeVar("S")
SETTINGS_SUFFIX = ".settings.json"


def setting(
    default: Any = MISSING,
    help: str = "",
    *,
    flag: str | None = None,
    panel: str | None = None,
    min: float | None = None,
    max: float | None = None,
    min_open: bool = False,
    cli: bool = True,
    parse: Callable[[str], Any] | None = None,
    check: Callable[[Any], Any] | None = None,
) -> Any:
    """A settings field: its default, --help text and panel, the flag (default ``--field-name``), its range
    (None: unbounded; ``min_open``: ``min`` itself excluded), ``cli=False`` for settings only files hold,
    ``parse`` for text read its own way and ``check`` (raises ValueError) for what the type and range do not
    say. Mutable defaults (dicts) are copied per instance."""
    metadata = {"help": help, "flag": flag, "panel": panel, "min": min, "max": max, "min_open": min_open,
                "cli": cli, "parse": parse, "check": check}  # fmt: skip
    if isinstance(default, dict):
        return field(default_factory=lambda: dict(default), metadata=metadata)
    return field(default=default, metadata=metadata)


def declared(cls: type) -> dict[str, dataclasses.Field]:
    """The fields of settings dataclass ``cls`` by name."""
    return {spec.name: spec for spec in fields(cls)}


def _meta(cls: type, name: str, key: str) -> Any:
    return declared(cls)[name].metadata.get(key)


def field_type(cls: type, name: str) -> Any:
    """Field ``name``'s annotation without ``None`` (``int | None`` -> int)."""
    hint = typing.get_type_hints(cls)[name]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        (hint,) = [arg for arg in typing.get_args(hint) if arg is not type(None)]
    return hint


def flag_of(cls: type, name: str) -> str:
    """The command-line flag of field ``name``: its declared one, else ``--field-name``."""
    return _meta(cls, name, "flag") or "--" + name.replace("_", "-")


def is_size(kind: Any) -> bool:
    return typing.get_origin(kind) is tuple and typing.get_args(kind) == (int, int)


# ------------------------------------------------------------------------------------------- values


def coerce(cls: type, name: str, value: Any, called: str | None = None) -> Any:
    """``value`` (from TOML or command-line text) as field ``name``'s type, then checked (:func:`check_value`);
    ValueError saying what was expected, naming ``called`` (default ``name``)."""
    called = called or name
    return check_value(cls, name, _typed(cls, name, value, called), called)


def _typed(cls: type, name: str, value: Any, called: str) -> Any:
    if value is None:
        return None
    kind, parse = field_type(cls, name), _meta(cls, name, "parse")
    if parse is not None and isinstance(value, (str, list, int)) and not isinstance(value, bool):
        text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
        try:
            return parse(text)
        except ValueError as error:
            raise ValueError(f"{called}: {error}") from None
    typed = _as_type(kind, value)
    if typed is not None:
        return typed
    raise ValueError(f"{called} must be {_wanted(kind)}, got {value!r}")


def _as_type(kind: Any, value: Any) -> Any:
    """``value`` as ``kind``, or None when it is not one (see the module doc)."""
    origin = typing.get_origin(kind)
    if origin is Literal or kind in (str, Path):
        return None if not isinstance(value, (str, Path)) else kind(value) if kind is Path else str(value)
    if kind is bool:
        return value if isinstance(value, bool) else None
    if kind is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else None
    if kind is float:
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    if origin is dict:
        return dict(value) if isinstance(value, dict) else None
    if is_size(kind):
        try:
            items = parse_size(value) if isinstance(value, str) else value
        except ValueError:
            return None
        ok = isinstance(items, (list, tuple)) and len(items) == 2 and all(type(v) is int for v in items)
        return tuple(items) if ok else None
    if origin is tuple:
        (item,) = [arg for arg in typing.get_args(kind) if arg is not Ellipsis]
        items = [v.strip() for v in value.split(",") if v.strip()] if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)) or not items:
            return None
        converted = [_item(item, v) for v in items]
        return None if any(v is None for v in converted) else tuple(converted)
    raise TypeError(f"settings of type {kind} are not supported")


def _item(kind: Any, value: Any) -> Any:
    """One element of a tuple setting; text ("3", "0.5") is read as a number where a number is wanted."""
    if isinstance(value, str) and kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            return None
    return _as_type(kind, value)


def _wanted(kind: Any) -> str:
    if typing.get_origin(kind) is Literal:
        return "one of " + ", ".join(typing.get_args(kind))
    simple = {bool: "true/false", int: "an integer", float: "a number", str: "a string", Path: "a path"}
    if kind in simple:
        return simple[kind]
    if typing.get_origin(kind) is dict:
        return "a table"
    return "a size WIDTHxHEIGHT such as 640x512 (or [W, H])" if is_size(kind) else "a comma-separated list or an array"


def check_value(cls: type, name: str, value: Any, called: str | None = None) -> Any:
    """``value`` when field ``name`` allows it (None, "not set", passes): a listed choice, the declared range
    (a bounded float must also be finite), the field's ``check``. ValueError naming ``called``."""
    called = called or name
    if value is None:
        return None
    kind, spec = field_type(cls, name), declared(cls)[name]
    problem = bound_problem(value, spec.metadata)
    if problem is not None:
        raise ValueError(f"{called} {problem}")
    if typing.get_origin(kind) is Literal:
        return check_choice(called, value, kind)
    check = spec.metadata.get("check")
    if check is not None:
        try:
            check(value)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{called}: {error}") from None
    return value


def bound_problem(value: Any, metadata: Mapping[str, Any]) -> str | None:
    """Why ``value`` lies outside the range ``metadata`` declares, or None: ``min`` (excluded too when
    ``min_open``) and ``max``; a bounded float must be finite (NaN compares as inside any range)."""
    low, high, low_open = metadata.get("min"), metadata.get("max"), metadata.get("min_open", False)
    if value is None or (low is None and high is None) or not isinstance(value, (int, float)):
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return f"must be a finite number, got {value}"
    if low is not None and (value < low or (low_open and value == low)):
        return f"must be {'>' if low_open else '>='} {low:g}, got {value}"
    if high is not None and value > high:
        return f"must be <= {high:g}, got {value}"
    return None


def check_settings(settings: Any) -> None:
    """ValueError for a field of settings dataclass instance ``settings`` that :func:`check_value` refuses
    (for ``__post_init__``: values set in code are checked as values read from files are)."""
    for name in declared(type(settings)):
        check_value(type(settings), name, getattr(settings, name))


def settings_record(settings: Any) -> dict[str, Any]:
    """The settings as JSON values (tuples as lists, paths as text)."""
    return {name: _plain(getattr(settings, name)) for name in declared(type(settings))}


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return str(value) if isinstance(value, Path) else value


# -------------------------------------------------------------------------------------------- sources


def read_config_file(cls: type, path: str | Path) -> dict[str, Any]:
    """The settings of a ``--config`` TOML file (top-level keys named like ``cls``'s fields), typed and
    checked; DataError naming the file (and the key) for bad TOML, unknown keys and bad values."""
    path = Path(path)
    raw = read_toml(path, "config file")
    known = declared(cls)
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise DataError(path, f"unknown setting(s) {unknown}; known: {sorted(known)}")
    try:
        return {name: coerce(cls, name, value) for name, value in raw.items()}
    except ValueError as error:
        raise DataError(path, str(error)) from None


def profile_settings(cls: type, command: Command, profile: str, directory: Path = PROFILE_DIR) -> dict[str, Any]:
    """Profile ``profile``'s ``[command]`` table (a packaged one, or one in ``directory``), typed and checked as
    ``cls``'s fields; DataError naming the file, table and key for anything refused
    (:func:`common.profiles.profile_table`)."""

    def convert(key: str, value: Any) -> Any:
        if key not in declared(cls):
            raise KeyError(key)
        return coerce(cls, key, value)

    return profile_table(profile, command, convert, directory)


@dataclass(frozen=True)
class Resolved:
    """Settings and, per field, where its value came from: "default", "profile PATH [command]", "config
    FILE" or "command line"."""

    settings: Any
    sources: dict[str, str]


def resolve(
    cls: type[S],
    command: Command | str,
    profile: str | None = None,
    config_file: str | Path | None = None,
    given: Mapping[str, Any] | None = None,
) -> Resolved:
    """``cls``'s defaults < profile ``profile``'s ``[command]`` table < ``config_file`` < ``given`` (the
    command line: None values are not given; text or typed values, each coerced and checked naming its
    flag). Values from files are checked naming the file and key. Raises what ``cls`` raises for an
    inconsistent whole (its ``__post_init__``)."""
    values: dict[str, Any] = {}
    sources = {name: "default" for name in declared(cls)}
    if profile is not None:
        table = profile_settings(cls, command, profile)  # type: ignore[arg-type]
        values.update(table)
        sources.update({name: f"profile {profile_path(profile)} [{command}]" for name in table})
    if config_file is not None:
        from_file = read_config_file(cls, config_file)
        values.update(from_file)
        sources.update({name: f"config {config_file}" for name in from_file})
    for name, value in (given or {}).items():
        if value is not None:
            values[name] = coerce(cls, name, value, flag_of(cls, name))
            sources[name] = "command line"
    return Resolved(dataclasses.replace(cls(), **values), sources)


def source_of(resolved: Resolved, cls: type, name: str) -> str:
    """How a refusal names setting ``name``: the file and key it came from, else its flag."""
    source = resolved.sources[name]
    if source.startswith("profile "):
        return f"{source.removeprefix('profile ')} {name}"
    if source.startswith("config "):
        return f"{source.removeprefix('config ')} {name}"
    return flag_of(cls, name)


def write_effective(output: Path, command: str, resolved: Resolved) -> Path:
    """Write the effective settings of ``command`` (every value and its source) beside its output, atomically:
    an output folder gets ``COMMAND.settings.json`` in it (commands may share a folder: predict and fuse),
    an output file ``FILE.settings.json`` beside it. Returns the file written. Call it once the output is
    complete, so that a failed run leaves none."""
    from common.data.io import write_text_atomic

    output = Path(output)
    name = f"{command}{SETTINGS_SUFFIX}"
    target = output / name if output.is_dir() else output.with_name(output.name + SETTINGS_SUFFIX)
    record = {"command": command, "settings": settings_record(resolved.settings), "sources": resolved.sources}
    text = json.dumps(record, indent=1) + "\n"
    if not (target.is_file() and target.read_text() == text):  # a rerun that does nothing writes nothing
        write_text_atomic(target, text)
    return target


# ------------------------------------------------------------------------------------- command line


def command_parameters(cls: type, command: Command | str, skip: tuple[str, ...] = ()) -> list[inspect.Parameter]:
    """One typer option per field of ``cls`` (but ``skip`` and ``cli=False`` fields), keyword-only, default
    None (= not given, so profiles and files can set it). Its --help: the declared text, the default and
    what the packaged profiles set. Enum-like fields list their choices, ranged numbers state their range, and
    every value is checked by :func:`coerce` as it is read (exit 2, naming the flag)."""
    import typer  # the CLI's dependency; this module's other functions need none

    defaults = cls()
    parameters = []
    for name, spec in declared(cls).items():
        if name in skip or not spec.metadata.get("cli", True):
            continue
        kind, flag = field_type(cls, name), flag_of(cls, name)
        literal = typing.get_origin(kind) is Literal
        annotation = kind if literal else {bool: bool, int: int, float: float}.get(kind, str)
        default = getattr(defaults, name)
        text = spec.metadata["help"] + ("" if default is None else f" (default {shown_value(name, default)})")
        in_profiles = profile_values(command, name) if command in typing.get_args(Command) else ""
        text += f" (profiles: {in_profiles})" if in_profiles else ""
        ranged = kind in (int, float) and not spec.metadata["min_open"] and spec.metadata.get("parse") is None
        limits = {"min": spec.metadata["min"], "max": spec.metadata["max"]} if ranged else {}
        declared_flag = f"{flag}/--no-{flag[2:]}" if kind is bool else flag
        option = typer.Option(
            None,
            declared_flag,
            help=text,
            rich_help_panel=spec.metadata["panel"],
            show_default=False,
            callback=_parse_checker(cls, name, flag),
            **limits,
        )
        parameters.append(
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation | None)
        )
    return parameters


def _parse_checker(cls: type, name: str, flag: str) -> Callable[[Any], Any]:
    """A typer callback: :func:`coerce` of the given value, so that a bad one is refused while the command line
    is read (exit 2, naming the flag), before a missing option or any work; the value is passed on as given."""
    import typer

    def callback(value: Any) -> Any:
        if value is not None:
            try:
                coerce(cls, name, value, flag)
            except ValueError as error:
                raise typer.BadParameter(str(error)) from None
        return value

    return callback


def with_settings(cls: type, command: Command | str, skip: tuple[str, ...] = ()) -> Callable:
    """Decorator: replace the ``**settings`` parameter of a typer command with :func:`command_parameters`
    (the function then receives them as keyword arguments, None for those not given)."""

    def decorate(function: Callable) -> Callable:
        own = [p for p in inspect.signature(function).parameters.values() if p.kind is not p.VAR_KEYWORD]
        function.__signature__ = inspect.Signature(own + command_parameters(cls, command, skip))  # type: ignore[attr-defined]
        return function

    return decorate


def config_option() -> Any:
    """``--config FILE``: a TOML file of settings, keys named like the options (underscores)."""
    import typer

    return typer.Option(None, "--config", help="TOML file of settings (keys as the options, with underscores).")
