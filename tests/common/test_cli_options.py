"""The numeric bounds of both CLIs' options against numbers chosen here, through the real command line.

Each row of ``BOUNDS`` names a command's option, the values at the edge of what a run can sensibly use
(accepted: the command gets past its options and stops at the input this test leaves out, writing nothing)
and the nearest values it cannot use (refused before any work: exit 1 or 2, the message names the option,
nothing written). The numbers are written here by hand, with the reason where it is not plain, and are not
read from the options' declarations; the declarations are read only for their names, so that an option
given a range later cannot go without a row here.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
import typer
from typer.models import OptionInfo
from typer.testing import CliRunner

from stylegen.cli import app as stylegen_app
from trainer.cli import app as trainer_app
from trainer.config import FitConfig, validate

APPS = {"stylegen": stylegen_app, "trainer": trainer_app}


class Bound(NamedTuple):
    """One option's edge: values a run can use and the nearest it cannot (command-line text)."""

    app: str
    command: str
    flag: str
    accepted: tuple[str, ...]
    refused: tuple[str, ...]


BOUNDS = (
    Bound("stylegen", "fit-ae", "--steps-per-level", ("2",), ("1",)),
    Bound("stylegen", "fit-ae", "--crop", ("16",), ("15",)),  # VGG pools 4 times: 16 px keeps relu5_1 at 1 px
    Bound("stylegen", "fit-ae", "--batch", ("1",), ("0",)),
    Bound("stylegen", "fit-ae", "--max-images", ("0",), ("-1",)),  # 0: all images
    Bound("stylegen", "fit-ae", "--held-out", ("1",), ("0",)),  # the per-level PSNR needs a held-out image
    Bound("stylegen", "fit-ae", "--seed", ("0",), ("-1",)),
    Bound("stylegen", "fit-universal", "--steps-per-level", ("1",), ("0",)),
    Bound("stylegen", "fit-universal", "--crop", ("16",), ("15",)),  # as fit-ae's
    Bound("stylegen", "fit-universal", "--batch", ("1",), ("0",)),
    Bound("stylegen", "fit-universal", "--seed", ("0",), ("-1",)),
    Bound("stylegen", "sparse", "--light", ("0",), ("-1",)),
    Bound("stylegen", "sparse", "--max-image-size", ("-1", "32"), ("-2",)),  # -1: full size
    Bound("stylegen", "sparse", "--max-num-features", ("1",), ("0",)),
    Bound("stylegen", "sparse", "--min-angle-deg", ("0",), ("-0.5",)),
    Bound("stylegen", "sparse", "--seed", ("0",), ("-1",)),
    Bound("stylegen", "sparse", "--num-threads", ("-1", "1"), ("-2",)),  # -1: every core
    Bound("stylegen", "gap", "--light", ("0",), ("-1",)),
    Bound("stylegen", "fit-universal", "--evaluate-every", ("1",), ("0",)),
    Bound("stylegen", "fit-spn", "--steps", ("1",), ("0",)),
    Bound("stylegen", "fit-spn", "--crop", ("0",), ("-1",)),  # 0: whole images
    Bound("stylegen", "fit-spn", "--views", ("2",), ("1",)),  # the sparse term needs a source view
    Bound("stylegen", "fit-spn", "--sparse-weight", ("0",), ("-0.5",)),
    Bound("stylegen", "fit-spn", "--held-out", ("1",), ("0",)),
    Bound("stylegen", "fit-spn", "--cache-gb", ("0",), ("-0.5",)),
    Bound("stylegen", "fit-spn", "--seed", ("0",), ("-1",)),
    Bound("stylegen", "render", "--variants", ("1",), ("0",)),
    Bound("stylegen", "render", "--alpha", ("0", "1"), ("-0.1", "1.1")),  # a blend weight
    Bound("stylegen", "render", "--views", ("2",), ("1",)),
    Bound("stylegen", "render", "--seed", ("0",), ("-1",)),
    Bound("stylegen", "render", "--samples-per-shard", ("1",), ("0",)),
    Bound("stylegen", "render", "--workers", ("1",), ("0",)),
    Bound("stylegen", "render", "--threads", ("1",), ("0",)),
    Bound("stylegen", "render", "--preview", ("0",), ("-1",)),
    Bound("stylegen", "preview", "--samples", ("1",), ("0",)),
    Bound("stylegen", "preview", "--alpha", ("0", "1"), ("-0.1", "1.1")),
    Bound("stylegen", "preview", "--views", ("2",), ("1",)),
    Bound("stylegen", "preview", "--seed", ("0",), ("-1",)),
    Bound("trainer", "split", "--seed", ("0",), ("-1",)),
    Bound("trainer", "split", "--ratio", ("0.01", "0.99"), ("0", "1", "-0.1")),  # some labeled, some not
    Bound("trainer", "prepare", "--max-size", ("32",), ("31",)),  # one multiple of 32 at least
    Bound("trainer", "prepare", "--max-num-features", ("1",), ("0",)),
    Bound("trainer", "prepare", "--seed", ("0",), ("-1",)),
    Bound("trainer", "prepare", "--num-threads", ("-1", "1"), ("-2",)),
    Bound("trainer", "fit", "--num-views", ("2",), ("1",)),  # a reference and one source
    Bound("trainer", "fit", "--num-depths", ("2",), ("1",)),
    Bound("trainer", "fit", "--lr", ("1e-06",), ("0", "-0.001")),
    Bound("trainer", "fit", "--sup-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--photo-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--consis-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--style-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--pi-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--ssim-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--smooth-weight", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--epochs", ("1",), ("0",)),
    Bound("trainer", "fit", "--warmup-steps", ("0",), ("-1",)),
    Bound("trainer", "fit", "--warmup-factor", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--weight-decay", ("0",), ("-0.5",)),
    Bound("trainer", "fit", "--batch-size", ("1",), ("0",)),
    Bound("trainer", "fit", "--accumulate", ("1",), ("0",)),
    Bound("trainer", "fit", "--global-batch", ("1",), ("0",)),
    Bound("trainer", "fit", "--max-nonfinite", ("1",), ("0",)),
    Bound("trainer", "fit", "--max-steps", ("1",), ("0",)),
    Bound("trainer", "fit", "--checkpoint-every", ("0",), ("-1",)),  # 0: only the final checkpoint
    Bound("trainer", "fit", "--workers", ("0",), ("-1",)),  # 0: load in the main process
    Bound("trainer", "fit", "--threads", ("1",), ("0",)),
    Bound("trainer", "predict", "--views", ("2",), ("1",)),
    Bound("trainer", "predict", "--light", ("0",), ("-1",)),
    Bound("trainer", "fuse", "--conf", ("0", "0.99"), ("-0.1", "1", "1.1")),  # kept: confidence > conf
    Bound("trainer", "fuse", "--min-views", ("1",), ("0",)),
    Bound("trainer", "fuse", "--pixel-threshold", ("0.01",), ("0", "-0.5", "nan")),  # 0 px: nothing is consistent
    Bound("trainer", "fuse", "--depth-threshold", ("0.0001",), ("0", "-0.5")),
    Bound("trainer", "gt-cloud", "--min-views", ("1",), ("0",)),
    Bound("trainer", "gt-cloud", "--pixel-threshold", ("0.01",), ("0", "-0.5", "nan")),
    Bound("trainer", "gt-cloud", "--depth-threshold", ("0.0001",), ("0", "-0.5")),
    Bound("trainer", "evaluate", "--tau", ("0.01",), ("0", "-0.1")),
    Bound("trainer", "evaluate", "--spacing", ("0",), ("-0.1",)),  # 0: no thinning
    Bound("trainer", "evaluate", "--cap", ("0.1",), ("0", "-0.1")),  # 0: every distance an outlier
    Bound("trainer", "render-cloud", "--view", ("0",), ("-1",)),
    Bound("trainer", "render-cloud", "--point-radius", ("0",), ("-1",)),  # 0: one pixel per point
)


# Refused, but by a message that does not name the option (``error: fusion thresholds must be positive``):
# trainer/cli.py checks these in FusionConfig, not on the option. Strict: passes once the message names it.
def _cases(kind: str) -> list:
    """pytest params (app, command, flag, value) of every ``kind`` ("accepted" or "refused") value of BOUNDS."""
    cases = []
    for bound in BOUNDS:
        for value in getattr(bound, kind):
            cases.append(
                pytest.param(bound.app, bound.command, bound.flag, value, id=f"{bound.command} {bound.flag} {value}")
            )
    return cases


def _invoke(tmp_path: Path, app: str, command: str, flag: str, value: str) -> tuple[int, str]:
    """Exit code and the output as one line of words (the rich error box's borders and wrapping removed)."""
    result = CliRunner().invoke(APPS[app], [command, f"{flag}={value}", "--out", str(tmp_path / "out")])
    return result.exit_code, " ".join(result.output.replace("\u2502", " ").split())


@pytest.mark.parametrize(("app", "command", "flag", "value"), _cases("refused"))
def test_a_value_a_run_cannot_use_is_refused_naming_the_option(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, app: str, command: str, flag: str, value: str
) -> None:
    monkeypatch.chdir(tmp_path)
    code, text = _invoke(tmp_path, app, command, flag, value)
    assert code in (1, 2) and flag in text and ("Invalid value" in text or f"{flag} must" in text), text
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("app", "command", "flag", "value"), _cases("accepted"))
def test_a_value_at_the_edge_of_the_range_is_accepted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, app: str, command: str, flag: str, value: str
) -> None:
    """The option is taken: the command stops at the first input left out here (--data, --depths...)."""
    monkeypatch.chdir(tmp_path)
    code, text = _invoke(tmp_path, app, command, flag, value)
    assert code in (1, 2) and ("Missing option" in text or "is required" in text), text
    assert f"'{flag}'" not in text and f"{flag} must" not in text, text
    assert list(tmp_path.iterdir()) == []


def test_every_option_with_a_declared_range_has_a_row() -> None:
    """The declarations give the names only (not the numbers): a newly bounded option needs a row above."""
    declared = set()
    for name, app in APPS.items():
        for info in app.registered_commands:
            command = info.name or info.callback.__name__.replace("_", "-")
            for parameter in inspect.signature(info.callback).parameters.values():
                option = parameter.default
                if isinstance(option, OptionInfo) and (option.min is not None or option.max is not None):
                    flag = next((d for d in option.param_decls if d.startswith("--")), None)
                    declared.add((name, command, (flag or "--" + parameter.name.replace("_", "-")).split("/")[0]))
    assert declared <= {(b.app, b.command, b.flag) for b in BOUNDS}


@pytest.mark.parametrize(
    ("app", "args", "named"),
    [
        (
            stylegen_app,
            ["fit-ae", "--layout", "dtu"],
            "'dtu' is not one of 'auto', 'dtu_train', 'generic', 'blendedmvs'",
        ),
        (stylegen_app, ["render", "--device", "gpu"], "device must be auto, cpu, cuda or cuda:N"),
        (trainer_app, ["fit", "--amp", "fp8"], "'fp8' is not one of 'none', 'bf16', 'fp16'"),
        (trainer_app, ["fit", "--device", "cuda:x"], "device must be auto"),
        (trainer_app, ["fuse", "--preset", "fast"], "'fast' is not one of 'casmvsnet', 'mvsnet', 'dynamic'"),
        (trainer_app, ["predict", "--profile", "nope"], "no profile 'nope'"),
        (trainer_app, ["fit", "--profile", "tnt"], "has no [fit] table"),
        (trainer_app, ["split", "--mode", "pixels"], "'pixels' is not one of 'scenes', 'views'"),
        (trainer_app, ["evaluate", "--protocol", "eth3d"], "'eth3d' is not one of 'auto', 'dtu', 'tnt'"),
        (trainer_app, ["predict", "--size", "64"], "WIDTHxHEIGHT"),
    ],
)
def test_choices_devices_sizes_and_profiles_are_checked_on_the_command_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, app: typer.Typer, args: list[str], named: str
) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "out")])
    text = " ".join(result.output.replace("\u2502", " ").split())
    assert result.exit_code == 2 and named in text and args[1] in text, result.output
    assert list(tmp_path.iterdir()) == []


def test_cuda_n_is_accepted_as_a_device_name() -> None:
    from common.options import check_device_name

    assert check_device_name("cuda:1") == "cuda:1"


def test_amp_bf16_is_accepted_on_the_cpu_and_fp16_refused() -> None:
    """--amp bf16 trains on the CPU (torch.autocast on the CPU); fp16 needs CUDA's GradScaler and kernels."""
    validate(dataclasses.replace(FitConfig(), amp="bf16", device="cpu", data="DATA", out="OUT"))
    with pytest.raises(ValueError, match=r"amp fp16 runs on CUDA only \(device: cpu\); use --amp bf16 or none"):
        validate(dataclasses.replace(FitConfig(), amp="fp16", device="cpu", data="DATA", out="OUT"))
    if not torch.cuda.is_available():  # --device auto resolves to the CPU here
        with pytest.raises(ValueError, match="amp fp16 runs on CUDA only"):
            validate(dataclasses.replace(FitConfig(), amp="fp16", device="auto", data="DATA", out="OUT"))
