"""The options every command of both tools spells the same way that are not settings (:mod:`common.settings`):
``--data``, ``--layout``, ``--device``, ``--size``, ``--profile`` and ``--force``. Each factory fixes the flag, its kind and its default, and checks the
value while the command line is parsed (exit 2 with the option named, before any work); a command only words
its help. Enum-like options are annotated with their ``Literal`` (typer lists and checks the values)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import typer

from common.options import DEVICE_NAMES, check_device_name, parse_size
from common.profiles import Command, profile_path, profiles_help, read_profile


def checked(check: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """A typer callback running ``check`` on a given value; its ValueError becomes typer's BadParameter."""

    def callback(value: Any) -> Any:
        if value is None:
            return value
        try:
            check(value)
        except ValueError as error:
            raise typer.BadParameter(str(error)) from None
        return value

    return callback


def data_option(text: str = "Dataset root (any supported layout).") -> Any:
    return typer.Option(..., "--data", help=text)


def layout_option(of: str = "--data") -> Any:
    """Annotate with :data:`common.options.Layout`."""
    return typer.Option("auto", "--layout", help=f"Layout of {of} (auto: detected).")


def device_option(text: str = "") -> Any:
    help_text = f"Torch device: {DEVICE_NAMES} (auto: CUDA when available, else the CPU).{' ' + text if text else ''}"
    return typer.Option("auto", "--device", help=help_text, callback=checked(check_device_name))


def size_option(text: str, default: str | None = None) -> Any:
    """An image size WxH (read later with :func:`common.options.parse_size`)."""
    return typer.Option(default, "--size", help=f"{text} WxH, multiples of 32.", callback=checked(parse_size))


def profile_option(command: Command) -> Any:
    """``--profile NAME``: default None (the command's built-in defaults); the profile must have ``[command]``."""

    def check(name: str) -> None:
        path = profile_path(name)
        if command not in read_profile(name):
            raise ValueError(f"profile {name!r} ({path}) has no [{command}] table")

    return typer.Option(None, "--profile", help=profiles_help(command), callback=checked(check))


def force_option(text: str) -> Any:
    return typer.Option(False, "--force", help=text)
