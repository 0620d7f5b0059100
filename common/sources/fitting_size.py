"""The input size (W, H) that fits a dataset's photos: each side rounded to the nearest multiple of 32 (the
network's and ``common.sources.synth --size``'s constraint; halves round up, at least 32). The zero-label chain
(``make all LABELED=synthetic``) generates its synthetic source at this size and runs every stage at it, so
both domains share one resolution; the photos are resized to it by the loaders (K scaled per axis).

``python -m common.sources.fitting_size ROOT`` prints ``WxH``; on stderr, the photos' own size it was rounded from.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

from common.data.datasets import MVSDataset
from common.data.scene_checks import SIZE_MULTIPLE
from common.errors import DataError


def nearest_multiple(n: int) -> int:
    """``n`` rounded to the nearest multiple of 32 (halves up), at least 32."""
    return max(SIZE_MULTIPLE, (n + SIZE_MULTIPLE // 2) // SIZE_MULTIPLE * SIZE_MULTIPLE)


def photo_size(root: str | Path) -> tuple[int, int]:
    """(W, H) of the dataset's images: the size most of its scenes have (as the dataset read it when opened)."""
    dataset = MVSDataset(root, list_name=None, num_views=2, load_depth=False, size=(SIZE_MULTIPLE, SIZE_MULTIPLE))
    sizes = Counter(dataset.native_size(scene) for scene in dataset.scenes)
    if not sizes:
        raise DataError(Path(root), "has no scene with images")
    return sizes.most_common(1)[0][0]


def rounded(size: tuple[int, int]) -> tuple[int, int]:
    """(W, H) with each side rounded by :func:`nearest_multiple`."""
    return nearest_multiple(size[0]), nearest_multiple(size[1])


def fitting_size(root: str | Path) -> tuple[int, int]:
    """:func:`photo_size`, :func:`rounded`."""
    return rounded(photo_size(root))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m common.sources.fitting_size ROOT  (prints WxH, multiples of 32 nearest the photos')")
    try:
        (w0, h0) = photo_size(sys.argv[1])
        w, h = rounded((w0, h0))
    except DataError as e:
        sys.exit(str(e))
    print(f"{sys.argv[1]}: photos are {w0}x{h0}; nearest multiples of {SIZE_MULTIPLE}: {w}x{h}", file=sys.stderr)
    print(f"{w}x{h}")
