"""Shared fixtures: the embedded synthetic dataset (generated once per session), the CasMVSNet reference, and
``one_thread`` for the modules that ask for it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from common.runtime.threads import intra_op_threads
from common.sources.synth.config import config_for
from common.sources.synth.generate import generate
from tests.base import TEST_DATA


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The `test` profile of the generator (generic layout): tiny scenes every stage can run on. Read-only."""
    root = tmp_path_factory.mktemp("synth") / "generic"
    generate(root, config_for("test"), progress=False)
    return root


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """tests/data: copies of the official CasMVSNet reference (state-dict names, outputs fixture)."""
    return TEST_DATA


@pytest.fixture(scope="session")
def casmvsnet_fixture(reference_dir: Path) -> dict:
    """Official CasMVSNet weights, inputs and outputs (docs/formats.md#fixture)."""
    return torch.load(reference_dir / "casmvsnet-fixture.pt", weights_only=True)


@pytest.fixture
def one_thread():
    """In-process runs use one torch thread (as the subprocess runs do): on the shared 2-core machine two
    OpenMP threads beside other busy processes spin-wait and run several times slower. Restored after."""
    with intra_op_threads(1):
        yield
