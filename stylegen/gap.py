"""The distribution gap among scenes (paper Fig. 1a; supplementary "Distribution Distance among Scenes").

Each view (one image per view, at one light) goes through the pretrained encoder to a feature embedding;
a scene is the set of its views' embeddings; the distance between two scenes is the MMD of those sets.

- Embedding (:func:`view_embedding`): per-channel mean and standard deviation over the image of relu3_1
  and relu4_1 (:data:`EMBED_LEVELS`), concatenated: 2 x (256 + 512) = 1536 numbers, in the encoder's own
  activation units. These first and second moments are what WCT matches, so the embedding sees what the
  STM changes (colour, contrast, texture) and is blind to layout.
- Kernel: Gaussian, k(x, y) = exp(-|x - y|^2 / (2 sigma^2)), with sigma by the median heuristic: the median
  Euclidean distance over all pairs of distinct embeddings of the whole comparison (:func:`median_bandwidth`).
- Estimator (:func:`mmd`): the biased (V-statistic) MMD^2 = mean k(a, a') + mean k(b, b') - 2 mean k(a, b)
  over all pairs, diagonal terms included; reported as its square root. That is exactly the RKHS distance
  between the two sets' empirical kernel mean embeddings: >= 0, 0 for identical sets, symmetric, a metric
  (triangle inequality), and defined for scenes of a single view (the unbiased estimator needs two and can be
  negative). In [0, sqrt(2)].

With a second dataset, :func:`dataset_gaps` also compares the datasets as wholes (is there a domain gap at
all?): the MMD between the even and the odd scenes of each, beside the mean MMD between a half of one and a
half of the other (sets of the same size in every figure); OUT/datasets.png pictures the 4 x 4 matrix of
the halves (:func:`halves_matrix`).

``stylegen gap`` (:func:`run_gap`) writes OUT/gap.json (the scene-by-scene matrix and all of the above),
OUT/gap.png (a heatmap with scene labels and a colour bar) and, with a second dataset, OUT/datasets.png,
atomically.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from common.data.datasets import MVSDataset
from common.data.io import read_image, write_image, write_text_atomic
from common.options import Layout
from common.settings import setting
from stylegen.vgg import Encoder, EncoderInfo

EMBED_LEVELS = (3, 4)
GAP_JSON, GAP_PNG, DATASETS_PNG = "gap.json", "gap.png", "datasets.png"


# ----------------------------------------------------------------------------------------------- MMD


def _as_matrix(x: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty (n, d) set of embeddings, got shape {a.shape}")
    return a


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d2, 0.0)


def median_bandwidth(embeddings: np.ndarray | torch.Tensor) -> float:
    """The median heuristic's sigma: the median Euclidean distance over all pairs i < j of the (N, d)
    embeddings. ValueError for fewer than two embeddings or when all coincide (no scale to take)."""
    x = _as_matrix(embeddings, "embeddings")
    if len(x) < 2:
        raise ValueError("the median heuristic needs at least two embeddings")
    upper = np.triu_indices(len(x), k=1)
    sigma = float(np.median(np.sqrt(_squared_distances(x, x)[upper])))
    if not sigma > 0:
        raise ValueError("all embeddings coincide: the median heuristic gives no bandwidth")
    return sigma


def mmd(a: np.ndarray | torch.Tensor, b: np.ndarray | torch.Tensor, bandwidth: float | None = None) -> float:
    """MMD between the sets ``a`` (n, d) and ``b`` (m, d): sqrt of the biased MMD^2 with a Gaussian kernel of
    ``bandwidth`` sigma (default: :func:`median_bandwidth` of a and b together). Module docstring."""
    x, y = _as_matrix(a, "a"), _as_matrix(b, "b")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"embeddings of different sizes: {x.shape[1]} and {y.shape[1]}")
    sigma = median_bandwidth(np.concatenate([x, y])) if bandwidth is None else float(bandwidth)
    if not sigma > 0:
        raise ValueError(f"bandwidth must be > 0, got {bandwidth}")

    def mean_kernel(p: np.ndarray, q: np.ndarray) -> float:
        return float(np.exp(-_squared_distances(p, q) / (2.0 * sigma**2)).mean())

    return float(np.sqrt(max(mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y), 0.0)))


# ------------------------------------------------------------------------------------------ embedding


@torch.no_grad()
def view_embedding(encoder: Encoder, image: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB in [0, 1] -> (B, 1536): per-channel mean then std of relu3_1, then of relu4_1."""
    taps = encoder.taps(image, EMBED_LEVELS)
    parts = []
    for level in EMBED_LEVELS:
        flat = taps[level].flatten(2).float()
        parts += [flat.mean(-1), flat.std(-1, correction=0)]
    return torch.cat(parts, dim=1)


@dataclass(frozen=True)
class GapSettings:
    """`stylegen gap`'s settings: which views are embedded (scene lists of the two roots, the light), the size
    they are resized to first (None: their own) and the layout both roots are read with."""

    list_name: str = setting("all", "Scene list of --data ('all': every scene).", flag="--list")
    style_list: str = setting("all", "Scene list of --style-data ('all': every scene).")
    light: int = setting(0, "The light of each view's image.", min=0)
    size: tuple[int, int] | None = setting(None, "Resize views to WxH first (default: their own size).")
    layout: Layout = setting("auto", "Layout of both roots (auto: detected).")


@dataclass(frozen=True)
class SceneViews:
    """The image files of a dataset's scenes, one per view at the chosen light, in view order."""

    root: Path
    images: dict[str, list[Path]]


def reference_images(root: Path, list_name: str | None, light: int, layout: str = "auto") -> SceneViews:
    """Every view of every scene of ``root``'s list (None: all scenes) that is some sample's reference,
    at ``light``. DataError for bad data (naming the file), before any encoding."""
    dataset = MVSDataset(root, list_name=list_name, layout=layout, num_views=2, lights=light, load_depth=False)
    images: dict[str, list[Path]] = {}
    for scene in dataset.scenes:
        refs = sorted({ref for s, ref, _, _ in dataset.keys if s == scene})
        images[scene] = [dataset.image_path(scene, ref, light) for ref in refs]
    return SceneViews(Path(root), images)


def embed_scenes(
    encoder: Encoder,
    views: SceneViews,
    size: tuple[int, int] | None,
    device: torch.device,
    progress: bool = False,
) -> dict[str, np.ndarray]:
    """Scene -> (views, 1536) float64 embeddings; images resized to ``size`` (W, H) with area filtering
    when given, else at their own size."""
    encoder = encoder.to(device)
    todo = [(scene, path) for scene, paths in views.images.items() for path in paths]
    rows: dict[str, list[np.ndarray]] = {scene: [] for scene in views.images}
    for scene, path in tqdm(todo, desc=f"embedding {views.root.name}", disable=not progress, leave=False):
        image = read_image(path)
        if size is not None:
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].to(device)
        rows[scene].append(view_embedding(encoder, tensor)[0].double().cpu().numpy())
    return {scene: np.stack(vectors) for scene, vectors in rows.items()}


# --------------------------------------------------------------------------------------------- matrix


@dataclass(frozen=True)
class GapMatrix:
    """MMD between every row scene and every column scene, and the bandwidth used for all of them."""

    rows: list[str]
    cols: list[str]
    mmd: np.ndarray  # (len(rows), len(cols))
    bandwidth: float


def gap_matrix(rows: Mapping[str, np.ndarray], cols: Mapping[str, np.ndarray]) -> GapMatrix:
    """:func:`mmd` of every pair, with one median-heuristic bandwidth over all embeddings of both sides
    (each distinct set counted once when ``rows`` is ``cols``)."""
    pooled = list(rows.values()) + ([] if cols is rows else list(cols.values()))
    sigma = median_bandwidth(np.concatenate(pooled))
    matrix = np.array([[mmd(a, b, sigma) for b in cols.values()] for a in rows.values()])
    return GapMatrix(list(rows), list(cols), matrix, sigma)


def halves(scenes: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The views of the even-numbered and of the odd-numbered scenes (in sorted name order), pooled."""
    names = sorted(scenes)
    if len(names) < 2:
        raise ValueError("two halves need at least two scenes")
    return tuple(np.concatenate([scenes[n] for n in part]) for part in (names[0::2], names[1::2]))  # type: ignore[return-value]


def halves_matrix(
    rows: Mapping[str, np.ndarray],
    cols: Mapping[str, np.ndarray],
    sigma: float,
    names: tuple[str, str] = ("rows", "cols"),
) -> GapMatrix:
    """MMD (bandwidth ``sigma``) between every pair of the four :func:`halves`: rows even, rows odd, cols
    even, cols odd, labelled with ``names`` (a symmetric 4 x 4 matrix, zero diagonal; its picture is the
    datasets' gap at a glance)."""
    parts = (*halves(rows), *halves(cols))
    labels = [f"{name} {half}" for name in names for half in ("even", "odd")]
    return GapMatrix(labels, labels, np.array([[mmd(a, b, sigma) for b in parts] for a in parts]), sigma)


def dataset_gaps(halves_gap: GapMatrix) -> dict[str, float]:
    """Is there a gap between two datasets? From their :func:`halves_matrix`: the MMD between the two halves
    of each (``within_rows``, ``within_cols``) beside ``between``, the mean MMD between a half of the rows'
    dataset and a half of the columns' over the four pairings, so that every figure compares sets of the same
    size (the biased MMD of smaller sets sits higher). A domain gap shows as ``between`` clearly above both
    ``within`` figures."""
    matrix = halves_gap.mmd
    return {
        "between": float(matrix[:2, 2:].mean()),
        "within_rows": float(matrix[0, 1]),
        "within_cols": float(matrix[2, 3]),
    }


def _text_size(text: str, scale: float) -> tuple[int, int]:
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    return w, h + base


def heatmap(gap: GapMatrix, title: str, cell: int = 28) -> np.ndarray:
    """An RGB uint8 picture of the matrix: viridis cells (rows down, columns across), scene labels on the
    left and (rotated) on top, a colour bar from 0 to the matrix's maximum on the right, and a title."""
    scale = 0.4
    label_w = max(_text_size(s, scale)[0] for s in gap.rows) + 8
    label_h = max(_text_size(s, scale)[0] for s in gap.cols) + 8
    title_h = _text_size(title, 0.45)[1] + 10
    n_rows, n_cols = gap.mmd.shape
    bar_x = label_w + n_cols * cell + 16
    width = max(bar_x + 16 + _text_size("0.0000", scale)[0] + 12, _text_size(title, 0.45)[0] + 12)
    height = title_h + label_h + max(n_rows * cell, 120) + 8
    canvas = np.full((height, width, 3), 255, np.uint8)
    top = title_h + label_h
    cv2.putText(canvas, title, (6, title_h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    peak = float(gap.mmd.max()) or 1.0
    levels = np.clip(np.rint(gap.mmd / peak * 255), 0, 255).astype(np.uint8)
    colours = cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    for i in range(n_rows):
        for j in range(n_cols):
            y, x = top + i * cell, label_w + j * cell
            canvas[y : y + cell - 1, x : x + cell - 1] = colours[i, j]
    for i, name in enumerate(gap.rows):
        y = top + i * cell + (cell + _text_size(name, scale)[1]) // 2 - 2
        cv2.putText(canvas, name, (4, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    for j, name in enumerate(gap.cols):  # drawn horizontally in a strip, then turned to read bottom-up
        w, h = _text_size(name, scale)
        strip = np.full((h + 2, label_h), 255, np.uint8)
        cv2.putText(strip, name, (4, h - 3), cv2.FONT_HERSHEY_SIMPLEX, scale, 0, 1, cv2.LINE_AA)
        turned = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
        x = label_w + j * cell + (cell - turned.shape[1]) // 2
        canvas[title_h : title_h + label_h, x : x + turned.shape[1]] = np.minimum(
            canvas[title_h : title_h + label_h, x : x + turned.shape[1]], turned[..., None]
        )
    bar_h = max(n_rows * cell, 120)
    ramp = np.linspace(255, 0, bar_h).astype(np.uint8)[:, None].repeat(12, 1)
    canvas[top : top + bar_h, bar_x : bar_x + 12] = cv2.cvtColor(
        cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB
    )
    for value, y in ((peak, top + 8), (peak / 2, top + bar_h // 2 + 4), (0.0, top + bar_h - 1)):
        cv2.putText(canvas, f"{value:.4f}", (bar_x + 16, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def run_gap(
    encoder: Encoder,
    info: EncoderInfo,
    data: SceneViews,
    style: SceneViews | None,
    out: Path,
    size: tuple[int, int] | None,
    device: torch.device,
    progress: bool = False,
    echo: Callable[[str], object] = print,
) -> GapMatrix:
    """Embed the views, compute the matrix (rows: ``data``'s scenes; columns: ``style``'s, or ``data``'s
    again), write OUT/gap.json, OUT/gap.png (and OUT/datasets.png with ``style``) atomically, and return the
    matrix."""
    if info.source == "random":
        echo("warning: a RANDOM encoder: the gap it measures is not the paper's (ImageNet-pretrained VGG)")
    rows = embed_scenes(encoder, data, size, device, progress)
    cols = rows if style is None else embed_scenes(encoder, style, size, device, progress)
    gap = gap_matrix(rows, cols)
    by_halves = None if style is None else halves_matrix(rows, cols, gap.bandwidth, (data.root.name, style.root.name))
    datasets = None if by_halves is None else dataset_gaps(by_halves)
    record = {
        "rows": gap.rows,
        "cols": gap.cols,
        "mmd": gap.mmd.round(6).tolist(),
        "data": str(data.root),
        "style_data": str((style or data).root),
        "views": {"rows": {s: len(v) for s, v in rows.items()}, "cols": {s: len(v) for s, v in cols.items()}},
        "bandwidth": gap.bandwidth,
        "datasets": datasets,
        "halves": None if by_halves is None else {"names": by_halves.rows, "mmd": by_halves.mmd.round(6).tolist()},
        "embedding": "per-channel mean and std of relu3_1 and relu4_1 (1536 values)",
        "kernel": "gaussian exp(-|x-y|^2 / (2 sigma^2)), sigma = median pairwise distance of all embeddings",
        "estimator": "sqrt of the biased (V-statistic) MMD^2",
        "size": None if size is None else list(size),
        "encoder": info.to_dict(),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / GAP_JSON, json.dumps(record, indent=1) + "\n")
    write_image(
        out / GAP_PNG, heatmap(gap, f"MMD between scenes ({info.family} {info.source}, sigma {gap.bandwidth:.3g})")
    )
    if by_halves is not None:
        write_image(out / DATASETS_PNG, heatmap(by_halves, "MMD between halves of scenes"))
    if datasets is not None:
        echo(f"datasets, halves of even or odd scenes: MMD between {data.root} and {style.root} "
             f"{datasets['between']:.4f}; within {data.root} {datasets['within_rows']:.4f}, "
             f"{style.root} {datasets['within_cols']:.4f}")  # fmt: skip
    return gap
