"""The SDA-MVS objective (paper Eq. 2, 5, 6, 12, 13) and the Pi-model baseline's term (Eq. 1): each term is one
function of model outputs and targets.

Model outputs follow :mod:`trainer.model`: ``outputs[stage]`` for stage in "stage1".."stage3" holds "depth"
(B, H_s, W_s) in scene units and "log_prob_volume" (B, D_s, H_s, W_s), the log-softmax over depth of the
stage's logits. Images are float in [0, 1]; cameras are world->camera extrinsics E (B, 4, 4) and intrinsics
K (B, 3, 3) at the image's own resolution, pixel centres at integer coordinates (see :mod:`common.geometry`).

Reductions: every term is a scalar; the masked ones (L_sup, L_style, L_photo) are means over the batch's
pooled valid pixels (a batch is one big image, so an image with more valid pixels weighs more), L_consis a
mean over all pixels of the batch, L_pi too. A masked term with no valid pixel is 0 (not NaN) and keeps the graph,
with a zero gradient.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.nn.functional as F

from common.geometry import warp_by_depth
from trainer.choices import SupKind
from trainer.model import STAGES

CASMVSNET_STAGE_WEIGHTS = (0.5, 1.0, 2.0)  # the official cas_mvsnet_loss dlossw for stages 1..3
SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2  # SSIM constants for images in [0, 1]
SDA_TERMS = ("sup", "photo", "consis", "style")  # Eq. 13's, what a run trains by default
TERM_NAMES = (*SDA_TERMS, "pi")  # and the Pi-model baseline's L_pi (Eq. 1), only when asked for


# ------------------------------------------------------------------------------------------- supervised


def mean_of_selected(values: torch.Tensor) -> torch.Tensor:
    """Mean of the 1-D selection ``values`` (e.g. ``per_pixel[valid]``), pooled over the batch: its sum over
    its count clamped to 1, so an empty selection gives 0 that still depends on its source (graph kept,
    zero gradient). Selecting before any arithmetic keeps non-finite values at invalid pixels out."""
    return values.sum() / max(values.numel(), 1)


def depth_error(est: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, kind: SupKind) -> torch.Tensor:
    """Masked regression error of one depth map: est, gt, mask (B, H, W); pixels with mask > 0.5 count.

    ``"smooth_l1"``: F.smooth_l1_loss (beta 1, in scene units) averaged over valid pixels, as the official
    CasMVSNet; ``"l2"``: squared error averaged over valid pixels (paper Eq. 2), in scene units squared.
    """
    if est.shape != gt.shape or est.shape != mask.shape:
        raise ValueError(f"depth {tuple(est.shape)}, GT {tuple(gt.shape)} and mask {tuple(mask.shape)} differ")
    valid = mask > 0.5
    if kind == "smooth_l1":
        per_pixel = F.smooth_l1_loss(est[valid], gt[valid], reduction="none")
    elif kind == "l2":
        per_pixel = F.mse_loss(est[valid], gt[valid], reduction="none")
    else:
        raise ValueError(f"unknown depth loss kind {kind!r} (expected 'smooth_l1' or 'l2')")
    return mean_of_selected(per_pixel)


def supervised_loss(
    outputs: dict,
    depth_gt: dict[str, torch.Tensor],
    mask: dict[str, torch.Tensor],
    weights: tuple[float, ...] = CASMVSNET_STAGE_WEIGHTS,
    kind: SupKind = "smooth_l1",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_sup: the weighted sum over the three stages of :func:`depth_error` of ``outputs[stage]["depth"]``
    against ``depth_gt[stage]`` on ``mask[stage] > 0.5`` (all (B, H_s, W_s)).

    The default is the backbone's recipe, the official CasMVSNet loss: smooth-L1 per stage (mean over the
    batch's valid pixels) with stage weights 0.5 / 1 / 2. ``kind="l2"`` is the paper's Eq. 2 (mean squared
    error over valid pixels) with the same stage weights; Eq. 2 itself names one depth map, so
    ``weights=(0, 0, 1)`` gives it on the final stage alone. The dataset's mask is 1 where GT > 0 (and its
    mask file says valid), the paper's indicator. Returns (total, {stage: unweighted stage error}).
    """
    if len(weights) != len(STAGES):
        raise ValueError(f"expected {len(STAGES)} stage weights, got {weights}")
    per_stage = {stage: depth_error(outputs[stage]["depth"], depth_gt[stage], mask[stage], kind) for stage in STAGES}
    total = sum(weight * per_stage[stage] for stage, weight in zip(STAGES, weights, strict=True))
    return total, per_stage


def style_loss(
    style_outputs: dict,
    depth_gt: dict[str, torch.Tensor],
    mask: dict[str, torch.Tensor],
    weights: tuple[float, ...] = CASMVSNET_STAGE_WEIGHTS,
    kind: SupKind = "smooth_l1",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_style (Eq. 12): :func:`supervised_loss` of the network's outputs on a style-augmented sample S^g
    (images replaced by their style-transferred versions, cameras unchanged) against the GT depth and mask of
    the labeled sample it came from. Same shapes, units, options and return value as supervised_loss."""
    return supervised_loss(style_outputs, depth_gt, mask, weights=weights, kind=kind)


# ------------------------------------------------------------------------------------------ photometric


class ViewCameras(NamedTuple):
    """Cameras of a sample split into the reference and its sources, at one stage's resolution."""

    ref_intrinsic: torch.Tensor  # (B, 3, 3)
    ref_extrinsic: torch.Tensor  # (B, 4, 4) world -> camera
    src_intrinsics: torch.Tensor  # (B, V-1, 3, 3)
    src_extrinsics: torch.Tensor  # (B, V-1, 4, 4) world -> camera


def split_cameras(proj_matrices: torch.Tensor) -> ViewCameras:
    """One stage of the dataset's ``proj_matrices`` (B, V, 2, 4, 4) (``[:, :, 0]`` extrinsic, ``[:, :, 1, :3, :3]``
    K at that stage's size; view 0 the reference) -> :class:`ViewCameras`, in the argument order of
    :func:`photometric_loss`."""
    if proj_matrices.dim() != 5 or proj_matrices.shape[2:] != (2, 4, 4) or proj_matrices.shape[1] < 2:
        raise ValueError(f"expected proj_matrices (B, V >= 2, 2, 4, 4), got {tuple(proj_matrices.shape)}")
    extrinsics, intrinsics = proj_matrices[:, :, 0], proj_matrices[:, :, 1, :3, :3]
    return ViewCameras(intrinsics[:, 0], extrinsics[:, 0], intrinsics[:, 1:], extrinsics[:, 1:])


def ssim_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM dissimilarity ``clamp((1 - SSIM) / 2, 0, 1)`` of images (B, C, H, W) in [0, 1], from
    3x3 box-window means, variances and covariance (reflection-padded), averaged over channels -> (B, H, W).
    The form of the self-supervised depth / MVS literature (Monodepth, Unsup_MVS successors)."""

    def window_mean(t: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(F.pad(t, (1, 1, 1, 1), mode="reflect"), 3, stride=1)

    mu_x, mu_y = window_mean(x), window_mean(y)
    var_x = window_mean(x * x) - mu_x * mu_x
    var_y = window_mean(y * y) - mu_y * mu_y
    cov = window_mean(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * cov + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (var_x + var_y + SSIM_C2)
    return ((1 - numerator / denominator) / 2).clamp(0, 1).mean(1)


def erode3x3(valid: torch.Tensor) -> torch.Tensor:
    """Bool (B, H, W) -> pixels whose 3x3 neighbourhood inside the image is all valid."""
    return -F.max_pool2d(-valid.unsqueeze(1).float(), 3, stride=1, padding=1).squeeze(1) > 0.5


def edge_aware_smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """First-order edge-aware smoothness of depth (B, H, W) guided by image (B, C, H, W), scale-free.

    The depth is divided by its per-sample mean; then mean over pixels of ``|dx d| exp(-|dx I|)`` plus the
    same in y, d* and I differenced between horizontal (vertical) neighbours, ``|dx I|`` averaged over
    channels (Monodepth's weighting, alpha 1). Dimensionless scalar.
    """
    normalised = depth / depth.mean(dim=(1, 2), keepdim=True)
    grad_x = (normalised[:, :, 1:] - normalised[:, :, :-1]).abs()
    grad_y = (normalised[:, 1:] - normalised[:, :-1]).abs()
    image_x = (image[..., 1:] - image[..., :-1]).abs().mean(1)
    image_y = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1)
    return (grad_x * torch.exp(-image_x)).mean() + (grad_y * torch.exp(-image_y)).mean()


def photometric_loss(
    ref_image: torch.Tensor,
    src_images: torch.Tensor,
    depth: torch.Tensor,
    ref_intrinsic: torch.Tensor,
    ref_extrinsic: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    ssim_weight: float = 0.0,
    smooth_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_photo (paper Eq. 5) of a predicted reference depth, with optional SSIM and smoothness extras.

    ref_image (B, 3, H, W) and src_images (B, V-1, 3, Hs, Ws) in [0, 1]; depth (B, H, W) predicted, in scene
    units, at the reference image's size (stage 3 at full size, or an earlier stage with the images resized
    to it); ref K (B, 3, 3) / E (B, 4, 4) and src K (B, V-1, 3, 3) / E (B, V-1, 4, 4) at their images' sizes
    (:func:`split_cameras` of that stage's proj_matrices). For each source v, I_v is warped into the reference
    through the depth (:func:`common.geometry.warp_by_depth`); over the pixels whose 3D point projects inside
    source v (in front of it),

    - "l2": the squared Euclidean norm of the RGB difference, ``sum_c (I_v->1 - I_1)^2`` (Eq. 5's
      ``||.||_2^2`` of the colour vector: summed, not averaged, over the 3 channels), averaged over those
      pixels (pooled over the batch) and summed over the sources, as Eq. 5. Range [0, 3 (V-1)].
    - "ssim" (only when ssim_weight > 0): :func:`ssim_distance` of warped and reference, averaged over the
      pixels whose whole 3x3 window is valid, summed over the sources.
    - "smooth" (only when smooth_weight > 0): :func:`edge_aware_smoothness` of depth on the reference image.

    Returns (l2 + ssim_weight * ssim + smooth_weight * smooth, {part name: unweighted value}). Differentiable
    in depth (and the images); both extras default off, the paper's "no extra extensions".
    """
    b, _, h, w = ref_image.shape
    if depth.shape != (b, h, w):
        raise ValueError(f"depth {tuple(depth.shape)} does not match the reference image {tuple(ref_image.shape)}")
    num_src = src_images.shape[1]
    if src_intrinsics.shape[:2] != (b, num_src) or src_extrinsics.shape[:2] != (b, num_src):
        raise ValueError(f"{num_src} source images but source cameras {tuple(src_intrinsics.shape)}")
    l2 = depth.new_zeros(())
    ssim = depth.new_zeros(())
    for v in range(num_src):
        warped, valid = warp_by_depth(
            src_images[:, v], depth, ref_intrinsic, ref_extrinsic, src_intrinsics[:, v], src_extrinsics[:, v]
        )
        l2 = l2 + mean_of_selected((warped - ref_image).square().sum(1)[valid])
        if ssim_weight > 0:
            ssim = ssim + mean_of_selected(ssim_distance(warped, ref_image)[erode3x3(valid)])
    parts = {"l2": l2}
    total = l2
    if ssim_weight > 0:
        parts["ssim"] = ssim
        total = total + ssim_weight * ssim
    if smooth_weight > 0:
        parts["smooth"] = edge_aware_smoothness(depth, ref_image)
        total = total + smooth_weight * parts["smooth"]
    return total, parts


# ------------------------------------------------------------------------------------------ consistency


def stage1_log_probs(outputs: dict) -> torch.Tensor:
    """``outputs["stage1"]["log_prob_volume"]`` (B, D, H, W), or a KeyError saying what is missing."""
    try:
        return outputs["stage1"]["log_prob_volume"]
    except KeyError as error:
        raise KeyError(
            "consistency_loss needs outputs['stage1']['log_prob_volume'] (log-softmax over depth)"
        ) from error


def consistency_loss(clean_outputs: dict, augmented_outputs: dict, detach_clean: bool = True) -> torch.Tensor:
    """L_consis (Eq. 6): mean over pixels (and the batch) of KL(PV || PV_aug), nats.

    PV and PV_aug are the stage-1 probability volumes (B, D, H, W) of the clean and the photometrically
    augmented sample (stage 1 only: its hypotheses are the same fixed planes for both, later stages' move),
    each pixel's D hypotheses one distribution. Computed from the log-probabilities
    ``outputs["stage1"]["log_prob_volume"]`` as ``sum_d p (log p - log q)``, p = exp(log p): no log of a
    zero probability, finite for one-hot-like volumes. The clean prediction is the target: with
    ``detach_clean`` (default, as VAT) no gradient flows into it; ``detach_clean=False`` lets it flow.
    """
    log_p, log_q = stage1_log_probs(clean_outputs), stage1_log_probs(augmented_outputs)
    if log_p.shape != log_q.shape:
        raise ValueError(f"stage-1 volumes differ: clean {tuple(log_p.shape)}, augmented {tuple(log_q.shape)}")
    if detach_clean:
        log_p = log_p.detach()
    return (log_p.exp() * (log_p - log_q)).sum(1).mean()


# --------------------------------------------------------------------------------------------- Pi-model


def pi_model_loss(first_outputs: dict, second_outputs: dict) -> torch.Tensor:
    """L_pi (Eq. 1, the Pi-model's consistency): mean over pixels (and the batch) of the squared difference of
    the final-stage depths ``outputs["stage3"]["depth"]`` (B, H, W) of two passes over the same unlabeled
    sample, each on its own random augmentation; scene units squared.

    Eq. 1 is ``|| p(y | perturb(x); theta) - p(y | x; theta) ||^2`` for the model's prediction y: here the
    depth map the model outputs (its last stage's, what predict writes). Both passes are augmented, as in
    the Pi-model (two stochastic passes), and the gradient flows through both: Eq. 1 has the same theta on
    either side and no stop-gradient (L_consis, by contrast, detaches its clean target as VAT does).
    """
    first, second = (outputs[STAGES[-1]]["depth"] for outputs in (first_outputs, second_outputs))
    if first.shape != second.shape:
        raise ValueError(f"the two passes' depths differ in shape: {tuple(first.shape)}, {tuple(second.shape)}")
    return (first - second).square().mean()


# ---------------------------------------------------------------------------------------------- overall


@dataclass(frozen=True)
class LossWeights:
    """Weights of Eq. 13, L = sup L_sup + photo L_photo + consis L_consis + style L_style; the paper's
    lambda1 = consis = 0.1 and lambda2 = style = 1.0, the others 1; and pi, L_pi's (Eq. 1 as it stands: 1)."""

    sup: float = 1.0
    photo: float = 1.0
    consis: float = 0.1
    style: float = 1.0
    pi: float = 1.0


@dataclass(frozen=True)
class Terms:
    """Which loss terms a run uses (a row of the paper's ablation), e.g. ``parse_terms("sup,photo,consis")``;
    ``parse_terms("sup,pi")`` is the Pi-model baseline."""

    sup: bool = False
    photo: bool = False
    consis: bool = False
    style: bool = False
    pi: bool = False

    def names(self) -> tuple[str, ...]:
        """The enabled term names, in the order of :data:`TERM_NAMES`."""
        return tuple(f.name for f in fields(self) if getattr(self, f.name))

    def __str__(self) -> str:
        """Comma-separated enabled names, the text :func:`parse_terms` reads back."""
        return ",".join(self.names())


def parse_terms(text: str) -> Terms:
    """Comma-separated term names (any of :data:`TERM_NAMES`; spaces ignored) -> :class:`Terms`.
    ValueError for an unknown name or no name at all."""
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in TERM_NAMES]
    if unknown:
        raise ValueError(f"unknown loss term(s) {', '.join(unknown)} (expected some of {', '.join(TERM_NAMES)})")
    if not names:
        raise ValueError(f"no loss term given (expected some of {', '.join(TERM_NAMES)})")
    return Terms(**dict.fromkeys(names, True))


def total_loss(terms: dict[str, torch.Tensor], weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Eq. 13: the weighted sum of the scalar terms present in ``terms`` (keys among :data:`TERM_NAMES`,
    weights from ``weights``); a term switched off is simply absent. ValueError for an unknown key or an
    empty dict."""
    unknown = [name for name in terms if name not in TERM_NAMES]
    if unknown:
        raise ValueError(f"unknown loss term(s) {', '.join(unknown)} (expected some of {', '.join(TERM_NAMES)})")
    if not terms:
        raise ValueError("total_loss needs at least one term")
    return sum(getattr(weights, name) * value for name, value in terms.items())
