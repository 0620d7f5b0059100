"""The distribution gap (stylegen.gap): MMD against a per-pair loop, its behaviour, and `stylegen gap`."""

from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stylegen.cli import app
from stylegen.gap import dataset_gaps, halves_matrix, median_bandwidth, mmd, view_embedding
from stylegen.vgg import random_encoder


def _loop_mmd(a: np.ndarray, b: np.ndarray, sigma: float) -> float:
    """The biased MMD^2's definition, pair by pair, then its square root."""

    def k(x: np.ndarray, y: np.ndarray) -> float:
        return math.exp(-sum((float(p) - float(q)) ** 2 for p, q in zip(x, y, strict=True)) / (2 * sigma**2))

    kaa = sum(k(x, y) for x in a for y in a) / len(a) ** 2
    kbb = sum(k(x, y) for x in b for y in b) / len(b) ** 2
    kab = sum(k(x, y) for x in a for y in b) / (len(a) * len(b))
    return math.sqrt(max(kaa + kbb - 2 * kab, 0.0))


def test_mmd_and_bandwidth_match_a_per_pair_loop() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 5)), rng.normal(0.5, 1.3, size=(4, 5))
    pooled = np.concatenate([a, b])
    distances = [math.dist(pooled[i], pooled[j]) for i in range(11) for j in range(i + 1, 11)]
    sigma = statistics.median(distances)
    assert median_bandwidth(pooled) == pytest.approx(sigma, rel=1e-9)
    assert mmd(a, b) == pytest.approx(_loop_mmd(a, b, sigma), rel=1e-9)
    assert mmd(a, b, 0.7) == pytest.approx(_loop_mmd(a, b, 0.7), rel=1e-9)
    assert mmd(torch.from_numpy(a), b) == pytest.approx(mmd(a, b))
    assert mmd(a, b) == pytest.approx(mmd(b, a))


def test_identical_sets_give_zero_and_shifted_sets_clearly_more() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal(size=(100, 8))
    sigma = median_bandwidth(a)
    assert mmd(a, a.copy(), sigma) < 1e-6
    assert mmd(a, a[::-1], sigma) < 1e-6  # a set: the order does not matter
    same = mmd(a[:50], a[50:], sigma)  # two samples of one distribution
    shifted = [mmd(a, a + shift, sigma) for shift in (0.5, 1.0, 3.0)]
    assert shifted[0] > 2 * same and shifted == sorted(shifted) and shifted[-1] > 0.5
    with pytest.raises(ValueError, match="embeddings of different sizes"):
        mmd(a, rng.normal(size=(3, 4)))
    with pytest.raises(ValueError, match="all embeddings coincide"):
        median_bandwidth(np.ones((4, 3)))


def test_view_embedding_is_per_channel_mean_and_std_of_relu3_1_and_relu4_1() -> None:
    encoder = random_encoder(0)
    image = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    emb = view_embedding(encoder, image)
    assert emb.shape == (2, 2 * (256 + 512))
    r31 = encoder.encode(image, 3)
    torch.testing.assert_close(emb[:, :256], r31.mean((2, 3)))
    torch.testing.assert_close(emb[:, 256:512], r31.std((2, 3), correction=0))


def test_gap_command_writes_a_symmetric_matrix_and_a_heatmap(synth_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "gap"
    args = ["gap", "--data", synth_root, "--out", out, "--encoder", "random", "--size", "64x48", "--no-progress"]
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.stdout + result.stderr
    record = json.loads((out / "gap.json").read_text())
    matrix = np.array(record["mmd"])
    n = len(record["rows"])
    assert n >= 2 and record["rows"] == record["cols"] and matrix.shape == (n, n)
    np.testing.assert_allclose(matrix, matrix.T, atol=1e-6)
    np.testing.assert_allclose(np.diag(matrix), 0, atol=1e-5)
    assert matrix[~np.eye(n, dtype=bool)].min() > 0
    assert record["encoder"]["source"] == "random" and record["bandwidth"] > 0
    picture = cv2.imread(str(out / "gap.png"))
    assert picture is not None and picture.shape[0] > 28 * n and picture.shape[1] > 28 * n
    assert "RANDOM" in result.stdout
    assert record["halves"] is None and not (out / "datasets.png").exists()
    both = CliRunner().invoke(app, [str(a) for a in [*args[:-1], "--style-data", synth_root, "--out", out / "both"]])
    assert both.exit_code == 0, both.stdout + both.stderr
    halves = np.array(json.loads((out / "both" / "gap.json").read_text())["halves"]["mmd"])
    np.testing.assert_allclose(halves, halves.T, atol=1e-6)
    assert halves[0, 2] == pytest.approx(0, abs=1e-5) and halves[1, 3] == pytest.approx(0, abs=1e-5)  # same data
    assert cv2.imread(str(out / "both" / "datasets.png")) is not None
    bad = CliRunner().invoke(app, ["gap", "--data", str(tmp_path / "none"), "--out", str(out), "--encoder", "random"])
    assert bad.exit_code == 1 and "none" in bad.stderr and "Traceback" not in bad.stdout + bad.stderr


def test_dataset_gaps_compare_halves_of_even_and_odd_scenes() -> None:
    """A dataset whose scenes alternate between two looks has a large within-gap; two datasets of one look
    each, both mixing nothing, a large between-gap and small within-gaps (checked against hand-pooled sets)."""
    rng = np.random.default_rng(0)
    look = {"a": np.zeros(4), "b": np.full(4, 3.0)}
    scenes = lambda kind: {f"s{i}": look[kind] + rng.normal(0, 0.3, (5, 4)) for i in range(4)}  # noqa: E731
    a, b = scenes("a"), scenes("b")
    gaps = dataset_gaps(halves_matrix(a, b, 1.0))
    half = lambda d, k: np.concatenate([d[f"s{i}"] for i in (k, k + 2)])  # noqa: E731
    pairings = [mmd(half(a, i), half(b, j), 1.0) for i in (0, 1) for j in (0, 1)]
    assert gaps["between"] == pytest.approx(sum(pairings) / 4)
    assert gaps["within_rows"] == pytest.approx(
        mmd(np.concatenate([a["s0"], a["s2"]]), np.concatenate([a["s1"], a["s3"]]), 1.0)
    )
    assert gaps["between"] > 4 * max(gaps["within_rows"], gaps["within_cols"])
    matrix = halves_matrix(a, b, 1.0).mmd
    assert matrix.shape == (4, 4) and matrix[1, 2] == pytest.approx(mmd(half(a, 1), half(b, 0), 1.0))
    alternating = {name: (a if i % 2 else b)[name] for i, name in enumerate(sorted(a))}
    assert dataset_gaps(halves_matrix(alternating, b, 1.0))["within_rows"] > 4 * gaps["within_rows"]
