"""Shared fixtures: the embedded synthetic dataset, generated once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.synth import config_for, generate


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The `test` profile of the generator (generic layout): tiny scenes every stage can run on. Read-only."""
    root = tmp_path_factory.mktemp("synth") / "generic"
    generate(root, config_for("test"), progress=False)
    return root
