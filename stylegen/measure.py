"""The render's self-measurement (:func:`measure_style`, :func:`measure_geometry`), written into the manifest's
``figures`` by ``stylegen render``: up to ``MEASURE_SAMPLES`` jobs, re-rendered four ways (original, RGB-WCT
floor, STM only, STM + GPM; :meth:`stylegen.render.Renderer.compare`):

- style: ratios d(output, style) / d(content, style) summed over (sample, view) pairs (lower = more style; 1 =
  no change): CIE Lab (OpenCV float Lab, L 0..100) channel mean (Euclidean) and covariance (Frobenius); a
  grey-level texture Gram of a fixed Gabor bank (Frobenius); the encoder's relu1_1 / relu2_1 Gram matrices,
  which are biased in favour of the STM (it matches statistics of the same features, random or not);
- geometry (the paper's Fig. 1(b)): RANSAC-verified SIFT inliers between the reference view and each source
  view, and COLMAP points triangulated with the known cameras, per mode; kept = mode / original, and the share
  of what the STM loses that the GPM wins back;
- distribution gap (paper Fig. 1a; :mod:`stylegen.gap`): MMD between the encoder embeddings of the labeled
  views (content, and each mode's output) and those of held-out style samples, style samples that styled none
  of the measured jobs (:func:`measure_gap`); the STM's purpose is MMD(styled, unlabeled) well below
  MMD(labeled, unlabeled).

:func:`verdicts` turns the figures into plain sentences (printed), saying so when a module does not do its job.
"""

from __future__ import annotations

import functools
import math
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from common.data.io import Camera, PairEntry, write_image
from common.errors import DataError
from stylegen.gap import median_bandwidth, mmd, view_embedding
from stylegen.render import MODES, Comparison, Renderer, evenly_spaced, uint8_views
from stylegen.sparse import SparseOptions, triangulate_scene
from stylegen.vgg import choose_encoder

MEASURE_SAMPLES = 8
CLEARLY_BELOW = 0.8  # a style ratio at or above this does not count as "clearly below 1"
MOST = 0.5  # the GPM must win back at least this share of the geometry the STM loses
LOSS = 0.9  # STM+GPM below this share of STM alone's count: the GPM itself loses geometry
GAP_SAMPLES = 32  # held-out style samples (reference images) the styled views are compared with
GAP_HALVED = 0.5  # the STM's goal: MMD(styled, unlabeled) at most this share of MMD(labeled, unlabeled)


def lab_statistics(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (3,) and covariance (3, 3) (over pixels, N - 1) of an RGB float image (H, W, 3) in [0, 1] in
    OpenCV's float CIE Lab (L 0..100, a and b about -127..127)."""
    lab = cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2Lab).reshape(-1, 3)
    mean = lab.mean(axis=0, dtype=np.float64)
    return mean, _second_moments(lab.T - mean[:, None]) * (lab.shape[0] / (lab.shape[0] - 1))


def _second_moments(features: np.ndarray) -> np.ndarray:
    """(C, C) float64 mean over N of outer products of (C, N) features. The product runs in torch (its
    thread setting), not numpy's BLAS, whose own thread pool spin-waits beside torch's on a busy CPU (a small
    Gram then takes about 100x its idle time)."""
    f = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float64))
    return (f @ f.T).numpy() / f.shape[1]


GABOR_RADIUS = 24  # the largest kernel's (wavelength 16 px, support 3 wavelengths)


def _gabor_bank() -> np.ndarray:
    """(24, 49, 49) zero-mean Gabor kernels: wavelengths 4, 8, 16 px, 4 orientations, even and odd phase
    (sigma = wavelength / 2, support 3 wavelengths), each zero-padded to the largest support."""
    size = 2 * GABOR_RADIUS + 1
    bank = np.zeros((24, size, size))
    kernels = []
    for wavelength in (4.0, 8.0, 16.0):
        side = 2 * int(round(1.5 * wavelength)) + 1
        for theta in np.arange(4) * np.pi / 4:
            for phase in (0.0, np.pi / 2):
                k = cv2.getGaborKernel((side, side), wavelength / 2, theta, wavelength, 1.0, phase, cv2.CV_64F)
                kernels.append((k - k.mean()) / np.abs(k).sum())
    for out, k in zip(bank, kernels, strict=True):
        r = k.shape[0] // 2
        out[GABOR_RADIUS - r : GABOR_RADIUS + r + 1, GABOR_RADIUS - r : GABOR_RADIUS + r + 1] = k
    return bank


GABOR_BANK = _gabor_bank()


@functools.lru_cache(maxsize=4)
def _gabor_spectra(shape: tuple[int, int]) -> np.ndarray:
    """rfft2 of the bank's kernels, flipped (correlation as convolution) and centred on the origin, at ``shape``."""
    placed = np.zeros((len(GABOR_BANK), *shape))
    placed[:, : GABOR_BANK.shape[1], : GABOR_BANK.shape[2]] = GABOR_BANK[:, ::-1, ::-1]
    return np.fft.rfft2(np.roll(placed, (-GABOR_RADIUS, -GABOR_RADIUS), axis=(1, 2)))


def texture_gram(image: np.ndarray) -> np.ndarray:
    """(24, 24) Gram matrix (mean over pixels of outer products) of the responses (correlation, borders
    reflected as numpy's "symmetric" padding) of :data:`GABOR_BANK` to the grey level (Lab L / 100) of an RGB
    float image (H, W, 3). Position-free texture statistics that do not depend on the STM's encoder; computed
    by FFT on the padded image (the padding is as wide as the largest kernel, so nothing wraps around)."""
    lab = cv2.cvtColor(np.ascontiguousarray(image, dtype=np.float32), cv2.COLOR_RGB2Lab)
    grey = lab[..., 0].astype(np.float64) / 100.0
    h, w = grey.shape
    padded = np.pad(grey, GABOR_RADIUS, mode="symmetric")
    spectra = np.fft.rfft2(padded) * _gabor_spectra(padded.shape)
    responses = np.fft.irfft2(spectra, s=padded.shape)[
        :, GABOR_RADIUS : GABOR_RADIUS + h, GABOR_RADIUS : GABOR_RADIUS + w
    ]
    return _second_moments(responses.reshape(len(GABOR_BANK), -1))


def encoder_grams(encoder: torch.nn.Module, images: torch.Tensor) -> dict[int, np.ndarray]:
    """Gram matrices f f^T / N (uncentred, as Gatys et al.) of the encoder's relu1_1 and relu2_1 features of
    ``images`` (B, 3, H, W): {level: (B, C, C)}."""
    device = next(encoder.parameters()).device
    with torch.inference_mode():
        taps = encoder.taps(images.to(device), (1, 2))
    grams = {}
    for level, f in taps.items():
        flat = f.flatten(2).double()
        grams[level] = (flat @ flat.mT / flat.shape[-1]).cpu().numpy()
    return grams


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


def measure_style(comparisons: Sequence[Comparison], encoder: torch.nn.Module) -> dict[str, Any]:
    """Style ratios per mode, sum over (sample, view) of d(output, style) over the same sum of d(content, style):
    ``lab_mean`` (Euclidean), ``lab_cov`` (Frobenius), ``texture_gram`` (Frobenius, :func:`texture_gram`),
    ``encoder_gram_relu1_1`` / ``relu2_1`` (Frobenius, :func:`encoder_grams`; biased towards the STM).
    1 = as far from the style as the content, 0 = the style's statistics exactly."""
    names = ("lab_mean", "lab_cov", "texture_gram", "encoder_gram_relu1_1", "encoder_gram_relu2_1")
    sums = {mode: dict.fromkeys(names, 0.0) for mode in ("content", *MODES)}
    for c in comparisons:
        style_img = c.style.permute(1, 2, 0).numpy()
        s_mean, s_cov = lab_statistics(style_img)
        s_tex = texture_gram(style_img)
        s_gram = {k: g[0] for k, g in encoder_grams(encoder, c.style[None]).items()}
        for mode, images in (("content", c.content), *c.outputs.items()):
            grams = encoder_grams(encoder, images)
            for v in range(images.shape[0]):
                img = images[v].permute(1, 2, 0).numpy()
                mean, cov = lab_statistics(img)
                d = sums[mode]
                d["lab_mean"] += float(np.linalg.norm(mean - s_mean))
                d["lab_cov"] += float(np.linalg.norm(cov - s_cov))
                d["texture_gram"] += float(np.linalg.norm(texture_gram(img) - s_tex))
                d["encoder_gram_relu1_1"] += float(np.linalg.norm(grams[1][v] - s_gram[1]))
                d["encoder_gram_relu2_1"] += float(np.linalg.norm(grams[2][v] - s_gram[2]))
    return {mode: {n: _ratio(sums[mode][n], sums["content"][n]) for n in names} for mode in MODES}


def sift_inliers(image_a: np.ndarray, image_b: np.ndarray, ratio: float = 0.75, threshold_px: float = 1.0) -> int:
    """RANSAC-verified SIFT matches between two uint8 RGB images (H, W, 3): Lowe's ratio test, then a
    fundamental matrix by RANSAC (``threshold_px``, confidence 0.999, OpenCV RNG seeded 0); 0 below 8 matches."""
    sift = cv2.SIFT_create()
    found = [sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in (image_a, image_b)]
    (kp_a, des_a), (kp_b, des_b) = found
    if des_a is None or des_b is None or len(kp_a) < 2 or len(kp_b) < 2:
        return 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(des_a, des_b, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < 8:
        return 0
    pts_a = np.float32([kp_a[m.queryIdx].pt for m in good])
    pts_b = np.float32([kp_b[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(pts_a, pts_b, cv2.FM_RANSAC, threshold_px, 0.999)
    return 0 if mask is None else int(mask.sum())


def colmap_points(
    image_sets: Sequence[Sequence[np.ndarray]], cameras: Sequence[Sequence[Camera]], workdir: Path | None = None
) -> int:
    """Points COLMAP triangulates (known cameras) from several samples' views at once: each set of uint8
    images with its cameras is matched only within itself (pair-guided, view 0 with the others); two-view
    tracks kept. One COLMAP run (:func:`stylegen.sparse.triangulate_scene`), single-threaded and seeded."""
    with tempfile.TemporaryDirectory(prefix="measure-", dir=workdir) as tmp:
        images, cams, pairs = {}, {}, []
        for s, (views, views_cams) in enumerate(zip(image_sets, cameras, strict=True)):
            ids = [s * 1000 + v for v in range(len(views))]
            for vid, image, cam in zip(ids, views, views_cams, strict=True):
                path = Path(tmp) / f"{vid:08d}.png"
                write_image(path, image)
                images[vid], cams[vid] = path, cam
            pairs.append(PairEntry(ids[0], tuple(ids[1:]), tuple(1.0 for _ in ids[1:])))
        options = SparseOptions(pair_guided=True, ignore_two_view_tracks=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "nothing triangulated" is a figure here, not a warning
            return triangulate_scene(images, cams, Path(tmp), pairs, options, scene="measure").num_points


def measure_geometry(
    comparisons: Sequence[Comparison], colmap: bool = True, workdir: Path | None = None
) -> dict[str, Any]:
    """Cross-view geometry per mode (and the original): ``sift_inliers`` summed over samples and (reference,
    source) view pairs; ``colmap_points`` (if ``colmap``); for each, ``kept`` = mode / original and
    ``gpm_recovered`` = (STM+GPM - STM) / (original - STM), the share of what the STM loses that the GPM keeps
    (None when the STM loses nothing)."""
    sets = {"original": [uint8_views(c.content) for c in comparisons]}
    sets.update({mode: [uint8_views(c.outputs[mode]) for c in comparisons] for mode in MODES})
    counts: dict[str, dict[str, int]] = {"sift_inliers": {}}
    for mode, samples in sets.items():
        counts["sift_inliers"][mode] = sum(
            sift_inliers(views[0], views[v]) for views in samples for v in range(1, len(views))
        )
    if colmap:
        cameras = [c.cameras for c in comparisons]
        counts["colmap_points"] = {mode: colmap_points(samples, cameras, workdir) for mode, samples in sets.items()}
    figures: dict[str, Any] = {}
    for name, per_mode in counts.items():
        orig, stm, gpm = per_mode["original"], per_mode["stm"], per_mode["stm+gpm"]
        figures[name] = {
            "counts": per_mode,
            "kept": {mode: _ratio(per_mode[mode], orig) for mode in MODES},
            "gpm_recovered": _ratio(gpm - stm, orig - stm) if orig > stm else None,
        }
    return figures


def measure_gap(renderer: Renderer, comparisons: Sequence[Comparison]) -> dict[str, Any] | None:
    """MMD (:func:`stylegen.gap.mmd`, one median-heuristic bandwidth over every embedding involved) between the
    measured samples' views, as they are (``labeled``) and as each mode renders them, and the reference images
    of up to ``GAP_SAMPLES`` evenly spaced held-out style samples (none of them styled a measured job), all at
    the render size, embedded (:func:`stylegen.gap.view_embedding`) by the pretrained encoder that
    ``--encoder auto`` finds (the same for every AE, so runs compare), else by the AE's own. None when every
    style sample was used by the measured jobs. ``ratio``: each mode's MMD over the labeled one."""
    used = {c.job.style for c in comparisons}
    held_out = evenly_spaced([k for k in renderer.styles if k not in used], GAP_SAMPLES)
    if not held_out:
        return None
    try:
        encoder, info = choose_encoder("auto", None, 0)
        encoder = encoder.to(renderer.device)
    except DataError:  # no pretrained weights on this machine
        encoder, info = renderer.ae.encoder, renderer.ae.encoder_info

    def embed(images: torch.Tensor) -> np.ndarray:
        return view_embedding(encoder, images.to(renderer.device)).double().cpu().numpy()

    unlabeled = np.concatenate([embed(renderer.style_image(k)) for k in held_out])
    sets = {"labeled": np.concatenate([embed(c.content) for c in comparisons])}
    sets.update({mode: np.concatenate([embed(c.outputs[mode]) for c in comparisons]) for mode in MODES})
    sigma = median_bandwidth(np.concatenate([unlabeled, *sets.values()]))
    gaps = {name: mmd(x, unlabeled, sigma) for name, x in sets.items()}
    return {
        "mmd_to_unlabeled": gaps,
        "ratio": {mode: _ratio(gaps[mode], gaps["labeled"]) for mode in MODES},
        "held_out_style_samples": len(held_out),
        "bandwidth": sigma,
        "encoder": {"family": info.family, "source": info.source, "sha256": info.sha256},
    }


def measure_all(renderer: Renderer, comparisons: Sequence[Comparison], colmap: bool = True) -> dict[str, Any]:
    """The manifest's self-measurement figures (style, geometry, what was measured) and their verdicts."""
    figures: dict[str, Any] = {
        "measured_samples": [c.job.name for c in comparisons],
        "levels": list(renderer.levels),
        "encoder": renderer.ae.encoder_info.source,
        "style": measure_style(comparisons, renderer.ae.encoder),
        "geometry": measure_geometry(comparisons, colmap),
        "gap": measure_gap(renderer, comparisons),
    }
    figures["verdicts"] = verdicts(figures)
    return figures


def _fmt(x: float | None) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def verdicts(figures: dict[str, Any]) -> list[str]:
    """Plain sentences on whether the STM moves the style (ratios clearly below 1, i.e. < ``CLEARLY_BELOW``),
    beside the RGB-WCT floor, whether the GPM keeps most (>= ``MOST``) of the geometry the STM loses, or
    itself loses some (STM+GPM below ``LOSS`` times STM alone), and whether the styled views are at most
    ``GAP_HALVED`` of the labeled views' distance from the unlabeled ones, and nearer than RGB-WCT's."""
    style, lines = figures["style"], []
    random = " (random encoder)" if figures.get("encoder") == "random" else ""
    for key, what in (("lab_cov", "colour (Lab covariance)"), ("texture_gram", "texture (Gabor Gram)")):
        stm, gpm, rgb = style["stm"][key], style["stm+gpm"][key], style["rgb"][key]
        ok = stm is not None and stm < CLEARLY_BELOW
        lines.append(
            f"STM{random} {what}: ratio {_fmt(stm)} (STM+GPM {_fmt(gpm)}, RGB-WCT floor {_fmt(rgb)}): "
            + (
                "moves it toward the style"
                if ok
                else f"does NOT clearly move it toward the style (not < {CLEARLY_BELOW})"
            )
        )
    for name, what in (("sift_inliers", "SIFT inliers"), ("colmap_points", "COLMAP points")):
        if name not in figures["geometry"]:
            continue
        g = figures["geometry"][name]
        counts, kept, recovered = g["counts"], g["kept"], g["gpm_recovered"]
        head = (f"geometry, {what}: original {counts['original']}, RGB-WCT {counts['rgb']} (kept {_fmt(kept['rgb'])}), "
                f"STM {counts['stm']} (kept {_fmt(kept['stm'])}), STM+GPM {counts['stm+gpm']} (kept {_fmt(kept['stm+gpm'])})")  # fmt: skip
        if counts["original"] == 0:
            tail = "nothing to compare (no matches on the originals)"
        elif counts["stm+gpm"] < LOSS * counts["stm"]:
            tail = f"the GPM LOSES geometry the STM alone kept ({counts['stm+gpm']} vs {counts['stm']}): it harms"
        elif recovered is None:
            tail = "the STM loses nothing here"
        elif recovered >= MOST:
            tail = f"the GPM keeps {recovered:.0%} of what the STM loses"
        else:
            tail = f"the GPM does NOT keep most of what the STM loses (recovers {recovered:.0%}, needs >= {MOST:.0%})"
        lines.append(f"{head}: {tail}")
    if (gap := figures.get("gap")) is not None:
        d, ratio = gap["mmd_to_unlabeled"], gap["ratio"]
        random = " (random encoder)" if gap["encoder"]["source"] == "random" else ""
        head = (f"gap{random}, MMD to {gap['held_out_style_samples']} held-out style samples: labeled {d['labeled']:.3f}, "
                f"RGB-WCT {d['rgb']:.3f} ({_fmt(ratio['rgb'])}x), STM {d['stm']:.3f} ({_fmt(ratio['stm'])}x), "
                f"STM+GPM {d['stm+gpm']:.3f} ({_fmt(ratio['stm+gpm'])}x)")  # fmt: skip
        best = ratio["stm+gpm"]
        if best is None:
            tail = "nothing to compare (the labeled views are the unlabeled ones)"
        elif best <= GAP_HALVED and d["stm+gpm"] < d["rgb"]:
            tail = f"the STM closes the gap (to at most {GAP_HALVED:.0%}, nearer than RGB-WCT)"
        elif best <= GAP_HALVED:
            tail = f"the STM halves the gap, but RGB-WCT closes it further ({_fmt(ratio['rgb'])}x)"
        else:
            tail = f"the STM does NOT halve the gap (needs <= {GAP_HALVED:.0%} of labeled)"
        lines.append(f"{head}: {tail}")
    return lines
