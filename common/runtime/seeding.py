"""Seeds derived from a run's seed: the one formula every random draw of the project is keyed by.

A derived seed is a pure function of the run's seed and JSON-able keys naming the draw (a purpose, a level,
a sample, an epoch, ...): sha256 over their JSON text, not Python's salted ``hash``, so every process, run
and machine agrees. The generators below are seeded with it; none of them touches a global RNG.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import torch


def derive_seed(seed: int, *keys: object) -> int:
    """A 63-bit seed, a pure function of ``seed`` and ``keys`` (JSON-able: str, int, float, bool, None, lists):
    the first 8 bytes of sha256(JSON [seed, *keys]), little-endian, shifted right by one."""
    digest = hashlib.sha256(json.dumps([seed, *keys]).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def seeded_generator(seed: int, *keys: object) -> torch.Generator:
    """A CPU torch.Generator seeded with :func:`derive_seed` (``seed``, ``keys``)."""
    return torch.Generator().manual_seed(derive_seed(seed, *keys))


def seeded_rng(seed: int, *keys: object) -> np.random.Generator:
    """A numpy Generator seeded with :func:`derive_seed` (``seed``, ``keys``)."""
    return np.random.default_rng(derive_seed(seed, *keys))
