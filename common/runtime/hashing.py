"""The one file hash: the hex sha256 of a file's bytes (shard manifests, checkpoints, weights, pinned wheels)."""

from __future__ import annotations

import hashlib
from pathlib import Path


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of the bytes of the file at ``path``, read block by block (OSError when it cannot be read)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
