"""Command-line values every stage reads the same way: image sizes, torch devices, dataset layouts, scene lists,
and the one check of enum-like settings (:func:`check_choice`, for any ``Literal`` of strings)."""

from __future__ import annotations

import math
import re
import typing
from dataclasses import MISSING, field, fields
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import torch

# Layouts of a dataset root: auto (detected, :func:`common.data.layouts.detect_layout`) or one of
# common.data.layouts.LAYOUTS.
Layout = Literal["auto", "dtu_train", "generic", "blendedmvs"]
DEVICE_NAMES = "auto, cpu, cuda or cuda:N"


def check_choice(name: str, value: Any, choices: Any) -> Any:
    """``value`` when it is one of the ``Literal`` ``choices``; ValueError naming ``name`` and listing them."""
    allowed = typing.get_args(choices)
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(str, allowed))}, got {value!r}")
    return value


def parse_size(text: str) -> tuple[int, int]:
    """An image size ``"WxH"`` (pixels, e.g. ``"640x512"``) -> (W, H); ValueError for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"expected a size WIDTHxHEIGHT such as 640x512, got {text!r}")
    return int(m[1]), int(m[2])


def dataset_list_name(name: str) -> str | None:
    """The ``--list`` value for MVSDataset: "all" means every scene (None)."""
    return None if name == "all" else name


def check_device_name(name: str) -> str:
    """``name`` when it names a device: auto, cpu, cuda or cuda:N; ValueError otherwise (CUDA not looked for)."""
    if name not in ("auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", name):
        raise ValueError(f"device must be {DEVICE_NAMES}, got {name!r}")
    return name


def select_device(name: str) -> torch.device:
    """The device named: ``auto`` (CUDA when available, else the CPU), ``cpu`` or ``cuda[:i]``; ValueError for
    another name or for CUDA when torch sees none."""
    import torch  # imported late: torch is slow to import and --help is not

    if check_device_name(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name} asked for, but torch sees no CUDA device")
    return torch.device(name)


def bounded(default: Any = MISSING, *, min: float | None = None, max: float | None = None) -> Any:
    """A dataclass field with a range: the one declaration that :func:`check_bounds` checks and that
    :func:`bounds_of` hands to the field's command-line option (whose --help then states it)."""
    return field(default=default, metadata={"min": min, "max": max})


def bounds_of(cls: type, name: str) -> dict[str, float | None]:
    """``{"min": .., "max": ..}`` of field ``name`` of dataclass ``cls`` (None: unbounded), for ``typer.Option``."""
    (spec,) = [f for f in fields(cls) if f.name == name]
    return {"min": spec.metadata.get("min"), "max": spec.metadata.get("max")}


def bound_problem(value: Any, metadata: Any) -> str | None:
    """Why ``value`` lies outside the range a field's ``metadata`` declares, or None: ``min`` (excluded too
    when ``min_open`` is set) and ``max``; a bounded float must also be finite (NaN compares as inside any
    range). None, meaning "not set", passes."""
    low, high, low_open = metadata.get("min"), metadata.get("max"), metadata.get("min_open", False)
    if value is None or (low is None and high is None):
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return f"must be a finite number, got {value}"
    if low is not None and (value <= low if low_open else value < low):
        return f"must be {'>' if low_open else '>='} {low:g}, got {value}"
    if high is not None and value > high:
        return f"must be <= {high:g}, got {value}"
    return None


def check_bounds(settings: Any) -> None:
    """ValueError naming the first field of dataclass instance ``settings`` outside its declared range
    (:func:`bound_problem`)."""
    for spec in fields(settings):
        problem = bound_problem(getattr(settings, spec.name), spec.metadata)
        if problem is not None:
            raise ValueError(f"{spec.name} {problem}")


def check_positive(value: float) -> None:
    """ValueError unless ``value`` is a finite number > 0 (NaN passes any other comparison); for a typer
    callback (:func:`common.cli_options.checked`), which names the option."""
    if not 0 < value < math.inf:
        raise ValueError(f"must be a finite number > 0, got {value}")


def require_positive(**values: float | None) -> None:
    """:func:`check_positive` of each value given (not None), the ValueError naming it as its command-line
    option (``lr`` -> ``--lr``): for settings that may come from a profile as well as from the flag."""
    for name, value in values.items():
        if value is not None:
            try:
                check_positive(value)
            except ValueError as error:
                raise ValueError(f"--{name.replace('_', '-')} {error}") from None
