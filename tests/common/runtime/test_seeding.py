"""common.runtime.seeding: the one seed derivation (sha256 over JSON), the same in every process and run."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import torch

from common.runtime.seeding import derive_seed, seeded_generator, seeded_rng
from tests.base import REPO


def test_derived_seed_is_the_pinned_sha256_value():
    """The formula is part of every recorded run: a change here changes every shuffle and style draw."""
    assert derive_seed(0, "style", 3, 17) == 764751986306226199


def test_derived_seed_is_the_same_in_another_process():
    """Not Python's salted hash: a fresh interpreter (another PYTHONHASHSEED) derives the same seed."""
    code = "from common.runtime.seeding import derive_seed; print(derive_seed(5, 'held-out', 'scan1', 2))"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True,
        env={"PYTHONHASHSEED": "123", "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert int(out.stdout) == derive_seed(5, "held-out", "scan1", 2)


def test_derived_seeds_are_63_bit_and_differ_by_seed_and_keys():
    seeds = {derive_seed(s, *keys) for s in range(3) for keys in [(), ("init",), ("decoder", 1), ("decoder", 2)]}
    assert len(seeds) == 12 and all(0 <= s < 2**63 for s in seeds)
    assert derive_seed(0, "decoder", 1) != derive_seed(0, ["decoder", 1])  # keys keep their structure


def test_generators_are_seeded_with_the_derived_seed():
    expected = torch.randperm(10, generator=torch.Generator().manual_seed(derive_seed(1, "a", 2)))
    assert torch.equal(torch.randperm(10, generator=seeded_generator(1, "a", 2)), expected)
    np.testing.assert_array_equal(
        seeded_rng(1, "a", 2).permutation(10), np.random.default_rng(derive_seed(1, "a", 2)).permutation(10)
    )
