"""Every option of both CLIs with a declared range refuses a value just outside it, through the real command
line, naming the option and writing nothing (issue 13, item 5)."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import pytest
import torch
import typer
from typer.models import OptionInfo
from typer.testing import CliRunner

from stylegen.cli import app as stylegen_app
from trainer.cli import app as trainer_app
from trainer.config import FitConfig, validate


def _limited_options() -> list[tuple[str, typer.Typer, str, str, str]]:
    """(test id, app, command, flag, value just outside the range) for every option with a min or max."""
    cases = []
    for app in (stylegen_app, trainer_app):
        for info in app.registered_commands:
            command = info.name or info.callback.__name__.replace("_", "-")
            for name, parameter in inspect.signature(info.callback).parameters.items():
                option = parameter.default
                if not isinstance(option, OptionInfo):
                    continue
                flag = next((d for d in option.param_decls if d.startswith("--")), "--" + name.replace("_", "-"))
                flag = flag.split("/")[0]
                is_int = "int" in str(parameter.annotation)
                step = 1 if is_int else 0.5
                for bound, outside in ((option.min, -step), (option.max, step)):
                    if bound is not None:
                        value = bound + outside
                        shown = str(int(value)) if is_int else str(value)
                        cases.append((f"{command} {flag} {shown}", app, command, flag, shown))
    return cases


CASES = _limited_options()


def test_the_walk_finds_the_options_of_the_issue() -> None:
    ids = {case[0] for case in CASES}
    assert "fit-ae --steps-per-level 1" in ids
    assert "fit --num-views 1" in ids and "fit-spn --views 1" in ids and "render --alpha 1.5" in ids
    assert len(CASES) > 30


@pytest.mark.parametrize(("app", "command", "flag", "value"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_value_outside_the_range_is_refused_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, app: typer.Typer, command: str, flag: str, value: str
) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, [command, flag, value, "--out", str(tmp_path / "out")])
    assert result.exit_code in (1, 2), result.output
    assert flag in result.output and "Invalid value" in result.output, result.output
    assert list(tmp_path.iterdir()) == []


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
