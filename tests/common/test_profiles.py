"""common.profiles: every packaged profile's tables read by the command that owns them, and bad files refused
naming the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.data.layouts import LAYOUTS
from common.errors import DataError
from common.options import Layout, check_choice
from common.profiles import COMMANDS, profile_names, profile_values, read_profile
from common.settings import profile_settings, resolve
from stylegen.fit_ae import AESettings
from stylegen.fit_spn import SPNSettings
from stylegen.render import RenderOptions
from trainer.choices import FusePreset
from trainer.config import FitConfig, build_config
from trainer.fusion import PRESETS
from trainer.settings import FuseSettings, PredictSettings

# The settings dataclass of each profile table's command.
TABLE_SETTINGS = {"fit": FitConfig, "fit-ae": AESettings, "fit-spn": SPNSettings, "render": RenderOptions,
                  "predict": PredictSettings, "fuse": FuseSettings}  # fmt: skip


def test_the_packaged_profiles_and_their_tables() -> None:
    assert profile_names() == ["blendedmvs", "demo", "dtu", "gta", "tnt"]
    for name in ("blendedmvs", "demo", "dtu", "gta"):
        assert set(read_profile(name)) == set(COMMANDS), name
    assert set(read_profile("tnt")) == {"predict", "fuse"}


def test_every_table_is_valid_for_its_command() -> None:
    for name in profile_names():
        tables = read_profile(name)
        if "fit" in tables:
            build_config(name, cli={"data": "D", "out": "O"})
        for command in set(tables) - {"fit"}:
            resolve(TABLE_SETTINGS[command], command, name)


def test_profile_values_override_the_defaults_and_options_override_them() -> None:
    assert resolve(AESettings, "fit-ae", "demo").settings.levels == (2, 1)
    assert resolve(AESettings, "fit-ae", "demo", given={"crop": 64}).settings.crop == 64
    assert resolve(AESettings, "fit-ae").settings == AESettings()
    assert resolve(RenderOptions, "render", "demo").settings.size == (160, 128)
    assert resolve(RenderOptions, "render", "demo", given={"size": "64x32"}).settings.size == (64, 32)
    predict = resolve(PredictSettings, "predict", "demo").settings
    assert (predict.num_views, predict.size) == (5, (160, 128))


def test_the_gta_profile_is_native_640x480_with_3_training_and_5_test_views() -> None:
    config = build_config("gta", cli={"data": "D", "out": "O"})
    assert (config.layout, config.list_name, config.num_views, config.size) == ("generic", "train", 3, (640, 480))
    predict = resolve(PredictSettings, "predict", "gta").settings
    assert (predict.num_views, predict.size, predict.list_name) == (5, (640, 480), "test")
    assert resolve(RenderOptions, "render", "gta").settings.size == (640, 480)


def test_the_literals_match_what_they_name() -> None:
    assert set(Layout.__args__) == {"auto", *LAYOUTS}
    assert set(FusePreset.__args__) == set(PRESETS)
    with pytest.raises(ValueError, match="layout must be one of auto, dtu_train, generic, blendedmvs"):
        check_choice("layout", "dtu", Layout)


def test_help_values_come_from_the_files() -> None:
    assert profile_values("fit-ae", "steps_per_level") == "blendedmvs 2000, demo 40, dtu 2000, gta 2000"
    assert profile_values("predict", "size") == (
        "blendedmvs 768x576, demo 160x128, dtu 1152x864, gta 640x480, tnt 1920x1056"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[fit-ae]\nsteps = 3\n", r"\[fit-ae\] has an unknown key 'steps'"),
        ("[fit-ae]\ncrop = '96'\n", r"\[fit-ae\] crop: crop must be an integer, got '96'"),
        ("[fit-ae]\nlevels = [7]\n", r"\[fit-ae\] levels: levels: levels are"),
        ("[train]\nx = 1\n", r"'train' is not a command table"),
        ("[fit-ae\n", "not valid TOML"),
        ("[render]\nsize = [1, 2, 3]\n", r"\[render\] size: size must be a size WIDTHxHEIGHT"),
        ("[render]\nlayout = 'dtu'\n", r"\[render\] layout: layout must be one of auto"),
        ("[fit]\nnum_views = 'x'\n", r"\[fit\] num_views: num_views must be an integer"),
        ("[fit]\nlerning_rate = 1\n", r"\[fit\] has an unknown key 'lerning_rate'"),
    ],
)
def test_bad_profile_files_name_the_file_and_key(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "bad.toml").write_text(text)
    command = text.strip("[\n").split("]")[0]
    command = command if command in COMMANDS else "fit-ae"
    with pytest.raises(DataError, match=message) as error:
        profile_settings(TABLE_SETTINGS[command], command, "bad", tmp_path)
    assert "bad.toml" in str(error.value)


def test_a_missing_table_or_profile_is_refused() -> None:
    with pytest.raises(DataError, match=r"tnt\.toml.*has no \[fit\] table"):
        build_config("tnt", cli={"data": "D", "out": "O"})
    with pytest.raises(ValueError, match="no profile 'fast'; packaged: blendedmvs, demo, dtu, gta, tnt"):
        resolve(AESettings, "fit-ae", "fast")
