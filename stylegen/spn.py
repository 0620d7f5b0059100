"""The geometry preserving module (GPM): a spatial propagation network (Liu et al. 2017) in pure PyTorch,
its training loss (SDA-MVS Eq. 10) and its checkpoint format.

Propagation (linear, 3-way), written for the left -> right scan over columns t, per channel and row i:

    h[i, t] = (1 - g1 - g2 - g3) * x[i, t] + g1 * h[i-1, t-1] + g2 * h[i, t-1] + g3 * h[i+1, t-1]

with the gates g1, g2, g3 read at (i, t). The other three directions are this scan on the flipped and/or
transposed image. In every direction g1 links to the previous line's neighbour at -1 along the axis across
the scan (the row above for horizontal scans, the column to the left for vertical scans), g2 to the
neighbour straight behind and g3 to the one at +1.

Gate conventions, applied by :func:`propagate` in this order:
1. Boundary: a gate whose neighbour lies outside the image is 0, and so leaves the ``1 - g1 - g2 - g3``
   term too; the first line of a scan (column 0 for left -> right) therefore gives ``h = x``.
2. Stability: where ``S = |g1| + |g2| + |g3| >= 1`` (S of the gates after step 1) the three gates are
   divided by S, so ``sum |g| <= 1`` everywhere. This is the official SPN's ``normalize_gate``, which also
   divides by the sum of absolute values; S is treated as a function of the gates (gradients flow through it).
The four directions' outputs are merged by their mean (Liu et al. merge by the element-wise maximum; why the mean
here: :class:`SPN`).

Guidance channels, 12 * C for a C-channel signal, in blocks of C: ``[LR g1 | LR g2 | LR g3 | RL g1 | ... |
TB g1 | ... | BT g3]`` (LR = left -> right, RL = right -> left, TB = top -> bottom, BT = bottom -> top).

Implementation: one custom autograd function (``_Propagate``) runs all four directions as a single scan
(each direction's signal and gates copied into a common max(H, W) x max(H, W) scan frame, N = 4*B*C lines
advanced together, three in-place ``addcmul_`` per step, no graph); the gate masking and normalisation are
fused into it. Its backward is the adjoint recurrence (a reverse scan with the transposed 3-way
connectivity) for dL/dh, from which the gradients of x, of the normalised gates and, through the
normalisation, of the raw gates are formed in bulk. Nothing full-size is allocated per step in either pass.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import torch
import torch.nn.functional as F
from torch import nn

from common.errors import DataError
from common.geometry import normalize_pixels
from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from common.runtime.json_values import canonical_json

DIRECTIONS = ("LR", "RL", "TB", "BT")
CHECKPOINT_FORMAT = "sda-mvs/spn"
CHECKPOINT_VERSION = 4  # 4: directions merged by the mean, detail gain 2; 3: max merge; older files are refused
# Least weight the input keeps in every scan step (bounded_gates); why 0.1: docs/method.md, "The GPM's merge, gain and gate bound".
MIN_INPUT_WEIGHT = 0.1
# Gain of the content's detail layer added to the stylised image, in training and in the render (SPN docstring).
DETAIL_GAIN = 2.0
# What the SPN propagates (:class:`SPN`): "detail" (ours, the default) or "paper" (the distorted image itself).
GPMForm = Literal["detail", "paper"]
GPM_FORMS: tuple[str, ...] = get_args(GPMForm)

# ---------------------------------------------------------------------------------------------- scan


def _scan_(h: torch.Tensor, gates: torch.Tensor) -> None:
    """The left -> right 3-way recurrence, in place, on scan-major tensors.

    h: (T, N, P), holding ``(1 - g1 - g2 - g3) * x`` on entry and the propagated signal on return; T scan
    steps, N independent lines, P positions along a line. gates: (T, 3, N, P), g1, g2, g3 stacked, used as
    given. Step 0 gets no contribution (h_{-1} = 0); neighbours beyond the ends of a line are 0.
    """
    h_all, h_lo, h_hi = h.unbind(0), h[:, :, 1:].unbind(0), h[:, :, :-1].unbind(0)
    g1_lo, g2, g3_hi = gates[:, 0, :, 1:].unbind(0), gates[:, 1].unbind(0), gates[:, 2, :, :-1].unbind(0)
    for t in range(1, h.shape[0]):
        h_all[t].addcmul_(g2[t], h_all[t - 1])
        h_lo[t].addcmul_(g1_lo[t], h_hi[t - 1])  # position i takes g1 * h[i-1] of the previous step
        h_hi[t].addcmul_(g3_hi[t], h_lo[t - 1])  # position i takes g3 * h[i+1]


def _adjoint_scan_(lam: torch.Tensor, gates: torch.Tensor) -> None:
    """The adjoint of :func:`_scan_`, in place: on entry dL/dh (direct), on return the total dL/dh.

    A right -> left scan with the transposed connectivity:
    lam_t = grad_t + g2_{t+1} lam_{t+1} + (g1_{t+1} lam_{t+1})[i+1] + (g3_{t+1} lam_{t+1})[i-1].
    """
    lam_all, lam_lo, lam_hi = lam.unbind(0), lam[:, :, 1:].unbind(0), lam[:, :, :-1].unbind(0)
    g1_lo, g2, g3_hi = gates[:, 0, :, 1:].unbind(0), gates[:, 1].unbind(0), gates[:, 2, :, :-1].unbind(0)
    for t in range(lam.shape[0] - 2, -1, -1):
        lam_all[t].addcmul_(g2[t + 1], lam_all[t + 1])
        lam_hi[t].addcmul_(g1_lo[t + 1], lam_lo[t + 1])
        lam_lo[t].addcmul_(g3_hi[t + 1], lam_hi[t + 1])


def _to_scan_frame(t: torch.Tensor, direction: str) -> torch.Tensor:
    """(..., H, W) -> (T, ..., P) with the scan running along T from index 0.

    Horizontal scans: T = columns, P = rows; vertical scans: T = rows, P = columns; RL and BT reversed."""
    t = t.movedim(-1, 0) if direction in ("LR", "RL") else t.movedim(-2, 0)
    return t.flip(0) if direction in ("RL", "BT") else t


def _from_scan_frame(t: torch.Tensor, direction: str) -> torch.Tensor:
    """Inverse of :func:`_to_scan_frame`: (T, ..., P) -> (..., H, W)."""
    if direction in ("RL", "BT"):
        t = t.flip(0)
    return t.movedim(0, -1) if direction in ("LR", "RL") else t.movedim(0, -2)


def _extent(direction: str, height: int, width: int) -> tuple[int, int]:
    """(steps, positions per line) of a direction's scan."""
    return (width, height) if direction in ("LR", "RL") else (height, width)


def _write_frames(frames: torch.Tensor, images: Sequence[torch.Tensor], dim: int) -> None:
    """Fill each direction's scan frame ``frames.select(dim, d)`` (size, ..., size) with that direction's
    image-layout tensor (..., H, W), top-left aligned, and zeros elsewhere."""
    height, width = images[0].shape[-2:]
    for d, direction in enumerate(DIRECTIONS):
        steps, lines = _extent(direction, height, width)
        frame = frames.select(dim, d)
        frame[:steps, ..., :lines] = _to_scan_frame(images[d], direction)
        frame[steps:] = 0
        frame[:steps, ..., lines:] = 0


def _read_frames(frames: torch.Tensor, dim: int, height: int, width: int) -> list[torch.Tensor]:
    """Inverse of :func:`_write_frames`: each direction's frame back in image layout (..., H, W)."""
    out = []
    for d, direction in enumerate(DIRECTIONS):
        steps, lines = _extent(direction, height, width)
        out.append(_from_scan_frame(frames.select(dim, d)[:steps, ..., :lines], direction))
    return out


def _zero_boundary_gates_(frames: torch.Tensor, height: int, width: int) -> None:
    """Zero, in place, the gates whose neighbour lies outside the image (module doc, step 1) in scan frames
    (size, 3, 4, ..., size): the first step, g1 at position 0, g3 at each direction's last position."""
    frames[0] = 0
    frames[:, 0, ..., 0] = 0
    for d, direction in enumerate(DIRECTIONS):
        frames[:, 2, d, ..., _extent(direction, height, width)[1] - 1] = 0


class _Propagate(torch.autograd.Function):
    """All four directions' propagation as one scan, with the gate masking and normalisation fused in.

    Forward: x (B, C, H, W), raw gates (B, 12*C, H, W) -> (4, B, C, H, W). Each direction's signal and
    gates are copied into a zero-padded scan frame of max(H, W) steps by max(H, W) positions, so the four
    scans run as one; the padding lies behind the last step or beyond a zero boundary gate and changes
    nothing. Scan-major layouts: signal (T, 4, B, C, P), gates (T, 3, 4, B, C, P), i.e. N = 4*B*C lines.
    Backward: the adjoint scan, then the gradients of the normalised gates, of the raw gates through the
    normalisation, and of x, written straight back into image layout.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        size, n = max(h, w), 4 * b * c
        x_s = x.new_empty(size, 4, b, c, size)
        _write_frames(x_s, [x] * 4, dim=1)
        g_s = x.new_empty(size, 3, 4, b, c, size)
        _write_frames(g_s, gates.reshape(b, 4, 3, c, h, w).permute(1, 2, 0, 3, 4, 5), dim=2)
        _zero_boundary_gates_(g_s, h, w)
        x_s, g_s = x_s.view(size, n, size), g_s.view(size, 3, n, size)
        scale = g_s.abs().sum(dim=1).clamp_(min=1)  # S where S >= 1, else 1
        g_s.div_(scale.unsqueeze(1))
        out = x_s - g_s.sum(dim=1) * x_s
        _scan_(out, g_s)
        ctx.save_for_backward(x_s, g_s, scale, out)
        ctx.shape = (b, c, h, w)
        return torch.stack(_read_frames(out.view(size, 4, b, c, size), 1, h, w))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        x_s, g_s, scale, out = ctx.saved_tensors
        b, c, h, w = ctx.shape
        size, n = x_s.shape[0], x_s.shape[1]
        lam = x_s.new_empty(size, 4, b, c, size)
        _write_frames(lam, grad_out, dim=1)
        lam = lam.view(size, n, size)
        _adjoint_scan_(lam, g_s)
        need_x, need_gates = ctx.needs_input_grad
        grad_x = grad_gates = None
        if need_x:
            grad_x_s = (lam - lam * g_s.sum(dim=1)).view(size, 4, b, c, size)
            grad_x = torch.stack(_read_frames(grad_x_s, 1, h, w)).sum(dim=0)
        if need_gates:
            # normalised gates: d h_t / d g_k = (neighbour k of h_{t-1}) - x_t, a neighbour outside counting 0
            grad_g = (-(lam * x_s)).unsqueeze(1).repeat(1, 3, 1, 1)
            lam_next, h_prev = lam[1:], out[:-1]
            grad_g[1:, 0, :, 1:].addcmul_(lam_next[:, :, 1:], h_prev[:, :, :-1])
            grad_g[1:, 1].addcmul_(lam_next, h_prev)
            grad_g[1:, 2, :, :-1].addcmul_(lam_next[:, :, :-1], h_prev[:, :, 1:])
            # raw gates, where S > 1: dL/dg_j = (dL/dge_j - sign(g_j) * sum_k dL/dge_k * ge_k) / S
            dot = (grad_g * g_s).sum(dim=1, keepdim=True)
            grad_g.sub_(g_s.sign() * dot * (scale > 1).unsqueeze(1)).div_(scale.unsqueeze(1))
            grad_g = grad_g.view(size, 3, 4, b, c, size)
            _zero_boundary_gates_(grad_g, h, w)  # the masked gates had no effect
            grad_gates = g_s.new_empty(b, 4, 3, c, h, w)
            for d, frame in enumerate(_read_frames(grad_g, 2, h, w)):
                grad_gates[:, d] = frame.transpose(0, 1)  # (3, B, C, H, W) -> (B, 3, C, H, W)
            grad_gates = grad_gates.view(b, 12 * c, h, w)
        return grad_x, grad_gates


def propagate_directions(x: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
    """Each direction's 3-way spatial propagation of ``x`` (B, C, H, W) with ``gates`` (B, 12*C, H, W).

    Gates are raw (e.g. tanh outputs); boundary masking and the stability normalisation are applied here
    (module doc). Returns (4, B, C, H, W), directions in :data:`DIRECTIONS` order.
    """
    b, c, h, w = x.shape
    if gates.shape != (b, 12 * c, h, w):
        raise ValueError(
            f"gates must be (B, 12*C, H, W) = {(b, 12 * c, h, w)} for x {tuple(x.shape)}, got {tuple(gates.shape)}"
        )
    return _Propagate.apply(x, gates.to(x.dtype))


def propagate(x: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
    """The GPM's propagation: :func:`propagate_directions` merged by their mean, (B, C, H, W)."""
    return propagate_directions(x, gates).mean(dim=0)


# ------------------------------------------------------------------------------------------- network


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1), nn.ReLU(inplace=True))


def bounded_gates(raw: torch.Tensor, min_input_weight: float) -> torch.Tensor:
    """Map unbounded head outputs a (B, 12*C, H, W) to gates with ``sum |g| < 1 - min_input_weight`` per
    direction, channel and pixel: ``g_k = (1 - m) * a_k / (1 + |a_1| + |a_2| + |a_3|)``.

    The input x therefore always keeps a weight ``1 - g1 - g2 - g3 > m`` (and :func:`propagate`'s stability
    normalisation never fires), which bounds how far a value is carried along a scan (about 1 / m pixels for
    same-sign gates) instead of letting the scan become pure propagation (input weight 0: the streaks of
    saturated tanh gates). Softsign-like: the gradient decays polynomially, not exponentially as tanh's, so
    large outputs can still be pulled back; a = 0 gives g = 0.
    """
    b, c12, h, w = raw.shape
    a = raw.reshape(b, 4, 3, c12 // 12, h, w)
    scale = (1.0 - min_input_weight) / (1.0 + a.abs().sum(dim=2, keepdim=True))
    return (a * scale).reshape(b, c12, h, w)


class GuidanceNet(nn.Module):
    """CNN encoder-decoder on the guide image (B, 3, H, W) in [0, 1] -> gates (B, 12*C, H, W) with
    ``sum |g| < 1 - min_input_weight`` per direction (:func:`bounded_gates`).

    The guide is centred (minus 0.5) on entry. Three stride-2 levels (1/2, 1/4, 1/8) with skip connections;
    each decoder level is bilinearly upsampled (align_corners=False) to its skip's exact size, so any H, W >= 1
    works (no multiple-of-8 constraint). The gate head starts at zero weights and bias: an untrained network
    outputs zero gates.
    """

    def __init__(self, channels: int = 3, width: int = 16, min_input_weight: float = MIN_INPUT_WEIGHT) -> None:
        super().__init__()
        if not 0.0 < min_input_weight <= 1.0:
            raise ValueError(f"min_input_weight must be in (0, 1], got {min_input_weight}")
        self.min_input_weight = min_input_weight
        w = width
        self.enc0 = _conv(3, w)
        self.enc1 = nn.Sequential(_conv(w, 2 * w, stride=2), _conv(2 * w, 2 * w))
        self.enc2 = nn.Sequential(_conv(2 * w, 4 * w, stride=2), _conv(4 * w, 4 * w))
        self.enc3 = nn.Sequential(_conv(4 * w, 4 * w, stride=2), _conv(4 * w, 4 * w))
        self.dec2 = _conv(8 * w, 4 * w)
        self.dec1 = _conv(6 * w, 2 * w)
        self.dec0 = _conv(3 * w, w)
        self.head = nn.Conv2d(w, 12 * channels, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @staticmethod
    def _up_cat(coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(coarse, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return torch.cat((up, skip), dim=1)

    def forward(self, guide: torch.Tensor) -> torch.Tensor:
        e0 = self.enc0(guide - 0.5)
        e1 = self.enc1(e0)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(self._up_cat(e3, e2))
        d1 = self.dec1(self._up_cat(d2, e1))
        d0 = self.dec0(self._up_cat(d1, e0))
        return bounded_gates(self.head(d0), self.min_input_weight)


COLOUR_EPS = 1e-6  # eigenvalue floor of the colour covariances (RGB in [0, 1]: variances ~1e-2)


@torch.no_grad()
def colour_map(
    image: torch.Tensor, reference: torch.Tensor, eps: float = COLOUR_EPS
) -> tuple[torch.Tensor, torch.Tensor]:
    """The affine colour map (A (B, 3, 3), b (B, 3, 1)) that gives ``image`` (B, 3, H, W) the RGB mean and
    covariance (over pixels) of ``reference`` (B, 3, H', W'): ``A = Cr^1/2 Ci^-1/2`` (symmetric roots,
    eigenvalues floored at ``eps``), ``b = mr - A mi``. float64, no gradient (:func:`match_colour` applies
    it as a constant)."""
    flat_i, flat_r = image.flatten(2).double(), reference.flatten(2).double()
    mean_i, mean_r = flat_i.mean(dim=2, keepdim=True), flat_r.mean(dim=2, keepdim=True)

    def power(flat: torch.Tensor, mean: torch.Tensor, exponent: float) -> torch.Tensor:
        centred = flat - mean
        d, e = torch.linalg.eigh(centred @ centred.mT / flat.shape[2])
        return (e * d.clamp_min(eps).pow(exponent).unsqueeze(-2)) @ e.mT

    a = power(flat_r, mean_r, 0.5) @ power(flat_i, mean_i, -0.5)
    return a, mean_r - a @ mean_i


def match_colour(image: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``image`` (B, 3, H, W) through :func:`colour_map` towards ``reference``: the same RGB mean and
    covariance as the reference, per batch element; the gradient flows to ``image`` through the map (not
    through the map's estimation)."""
    a, b = colour_map(image, reference)
    out = torch.baddbmm(b.to(image.dtype), a.to(image.dtype), image.flatten(2))
    return out.view_as(image)


LUMA = (0.299, 0.587, 0.114)  # Rec. 601 weights of R, G, B in the grey level


def grey_level(image: torch.Tensor) -> torch.Tensor:
    """The Rec. 601 grey level (B, 1, H, W) of an RGB image (B, 3, H, W)."""
    weights = image.new_tensor(LUMA).view(1, 3, 1, 1)
    return (image * weights).sum(dim=1, keepdim=True)


class SPN(nn.Module):
    """The GPM: ``forward(x (B, 3, H, W) stylised image, guide (B, 3, H, W) content image) -> (B, 3, H, W)``,
    RGB in [0, 1], the output not clipped. ``form="detail"`` (the default, ours):

        g = grey_level(guide);   y = match_colour(x + k * (g - propagate(g, gates(guide))), x)

    ``form="paper"``, the paper's GPM section ("the distorted image Dec(F(I)) is fed to the propagation
    module"): ``y = propagate(x, gates(guide))``, the three colour channels each with their own gates; kept to
    measure ours against (docs/method.md, "Geometry preserving module").

    The SPN propagates the content's grey level with gates from the content (a base layer that may follow the
    content's edges); ``g - propagate(g)`` is the content's structure (detail layer), added to every channel of
    the stylised image with the gain ``k = detail_gain``; the result is then given back the stylised image's
    colour mean and covariance (:func:`match_colour`), so the style's colours stay. Why not the propagation of
    x itself: a propagation is a combination of its input's values, so on x it can only smooth the stylised
    image and never bring back structure the STM lost. The four directions are merged by their mean (Liu et
    al.: the maximum), under which Eq. 10 spreads the gates over the three neighbours instead of driving one
    diagonal to the bound. k is chosen by the render's figures, not by Eq. 10, which fits the detail to what
    the auto-encoder's reconstruction lacks rather than to the STM's output; training uses the same k. Both are
    our decisions where the paper is silent; the figures that chose them: docs/method.md, "The GPM's merge,
    gain and gate bound".

    Untrained (zero gate head) either form is the identity on x up to float rounding. ``width`` (the guidance
    network's base width), ``min_input_weight`` (:func:`bounded_gates`: about 1 / m pixels of reach),
    ``detail_gain`` (k; the detail form's only) and ``form`` are the constructor arguments a checkpoint stores
    (:attr:`hparams`; a file without ``form`` is the detail form).
    """

    def __init__(
        self,
        width: int = 16,
        min_input_weight: float = MIN_INPUT_WEIGHT,
        detail_gain: float = DETAIL_GAIN,
        form: GPMForm = "detail",
    ) -> None:
        super().__init__()
        if detail_gain <= 0:
            raise ValueError(f"detail_gain must be > 0, got {detail_gain}")
        if form not in GPM_FORMS:
            raise ValueError(f"form must be one of {', '.join(GPM_FORMS)}, got {form!r}")
        self.hparams = {"width": width, "min_input_weight": min_input_weight, "detail_gain": detail_gain, "form": form}
        self.detail_gain, self.form = detail_gain, form
        self.guidance = GuidanceNet(1 if form == "detail" else 3, width, min_input_weight)

    def detail(self, guide: torch.Tensor) -> torch.Tensor:
        """The content's detail layer (B, 1, H, W): grey level minus its propagation."""
        grey = grey_level(guide)
        return grey - propagate(grey, self.guidance(guide))

    def forward(self, x: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"x must be (B, 3, H, W), got {tuple(x.shape)}")
        if guide.shape != x.shape:
            raise ValueError(f"guide must be (B, 3, H, W) = {tuple(x.shape)}, got {tuple(guide.shape)}")
        if self.form == "paper":
            return propagate(x, self.guidance(guide))
        return match_colour(x + self.detail_gain * self.detail(guide), x)


# ---------------------------------------------------------------------------------------------- loss


@dataclass(frozen=True)
class SparseCorrespondences:
    """Sparse matches of one sample (COLMAP points seen in the reference view 0 and a source view).

    ``ref_uv[k]`` and ``src_uv[k]``: float32 (P_k, 2) pixel coordinates (u = column, v = row; pixel centres
    at integer coordinates) of the same P_k points in view 0 and in source view k + 1, already scaled to the
    image size in use. P_k may be 0.
    """

    ref_uv: tuple[torch.Tensor, ...]
    src_uv: tuple[torch.Tensor, ...]

    def __post_init__(self) -> None:
        if len(self.ref_uv) != len(self.src_uv):
            raise ValueError(f"{len(self.ref_uv)} reference but {len(self.src_uv)} source point sets")
        for k, (ref, src) in enumerate(zip(self.ref_uv, self.src_uv, strict=True)):
            if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape != src.shape:
                raise ValueError(
                    f"source view {k + 1}: need two (P, 2) tensors, got {tuple(ref.shape)} and {tuple(src.shape)}"
                )

    @property
    def num_points(self) -> int:
        return sum(len(ref) for ref in self.ref_uv)

    def to(self, device: torch.device | str) -> SparseCorrespondences:
        return SparseCorrespondences(tuple(r.to(device) for r in self.ref_uv), tuple(s.to(device) for s in self.src_uv))


@dataclass(frozen=True)
class SPNLossParts:
    """The loss's parts as plain numbers for logging.

    dense: mean over views of the per-pixel squared L2 error (summed over channels). sparse: the cross-view
    term (0 when no point was usable). num_points: points used; has_sparse: whether the sparse term counted.
    """

    dense: float
    sparse: float
    num_points: int

    @property
    def has_sparse(self) -> bool:
        return self.num_points > 0


def sample_pixels(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``image`` (C, H, W) at pixels ``uv`` (P, 2) as (u, v) -> (P, C).

    Pixel centres at integer coordinates, grid_sample with align_corners=True; positions up to half a pixel
    beyond the outer centres take the border value.
    """
    c, h, w = image.shape
    grid = normalize_pixels(uv.to(image.dtype), h, w).reshape(1, 1, -1, 2)
    out = F.grid_sample(image.unsqueeze(0), grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(c, -1).t()


def _inside(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(P,) bool: the point lies on the image, i.e. within half a pixel of the outer pixel centres."""
    u, v = uv[:, 0], uv[:, 1]
    return (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5) & torch.isfinite(uv).all(dim=1)


def sparse_consistency(
    filtered: torch.Tensor, images: torch.Tensor, matches: SparseCorrespondences
) -> tuple[torch.Tensor, int]:
    """Sum over source views v and their points j of ``||I_0(p_j^0) - filtered_v(p_j^v)||^2`` divided by the
    number of points used, and that number. filtered, images: (N, 3, H, W), view 0 the reference.

    Points off either image (see :func:`sample_pixels`) are left out; with none left the term is 0.
    """
    n, _, h, w = images.shape
    if len(matches.ref_uv) != n - 1:
        raise ValueError(f"{n} views need correspondences for {n - 1} source views, got {len(matches.ref_uv)}")
    total = filtered.new_zeros(())
    count = 0
    for v, (ref_uv, src_uv) in enumerate(zip(matches.ref_uv, matches.src_uv, strict=True), start=1):
        ref_uv, src_uv = ref_uv.to(images.device), src_uv.to(images.device)
        keep = _inside(ref_uv, h, w) & _inside(src_uv, h, w)
        if not keep.any():
            continue
        ref_uv, src_uv = ref_uv[keep], src_uv[keep]
        target = sample_pixels(images[0], ref_uv)
        total = total + (sample_pixels(filtered[v], src_uv) - target).square().sum()
        count += len(ref_uv)
    return (total / count if count else total), count


def spn_loss(
    spn: SPN,
    distorted: torch.Tensor,
    images: torch.Tensor,
    matches: SparseCorrespondences,
    sparse_weight: float = 1.0,
) -> tuple[torch.Tensor, SPNLossParts]:
    """SDA-MVS Eq. 10 for one sample's N views: ``dense + sparse_weight * sparse``.

    distorted: (N, 3, H, W) the auto-encoder's reconstructions ``Dec(F(I))``; images: (N, 3, H, W) the
    originals, the guide and the target (view 0 the reference). dense = mean over views and pixels of the
    squared L2 pixel error (summed over RGB); sparse: :func:`sparse_consistency` on the filtered views, one
    normalisation by the number of points over all source views (our reading of the paper's 1/|P_sparse|).
    Without usable points the loss is the dense term alone (``parts.has_sparse`` is False).
    """
    if distorted.shape != images.shape:
        raise ValueError(f"distorted {tuple(distorted.shape)} and images {tuple(images.shape)} differ")
    filtered = spn(distorted, images)
    dense = (filtered - images).square().sum(dim=1).mean()
    sparse, count = sparse_consistency(filtered, images, matches)
    loss = dense + sparse_weight * sparse if count else dense
    return loss, SPNLossParts(float(dense.detach()), float(sparse.detach()), count)


# ---------------------------------------------------------------------------------------- checkpoint


@dataclass(frozen=True)
class SPNCheckpoint:
    """A loaded SPN (in eval mode, on the requested device) with what was stored beside it."""

    spn: SPN
    ae_id: str
    config: dict[str, Any]
    metrics: dict[str, Any]


def save_spn(path: str | Path, spn: SPN, ae_id: str, config: Mapping[str, Any], metrics: Mapping[str, Any]) -> None:
    """Write an SPN checkpoint atomically: format tag, version, the auto-encoder id it was trained with,
    the SPN's constructor arguments, the caller's config and metrics (plain JSON-like values: loadable with
    ``weights_only=True``), and the weights (moved to CPU)."""
    try:
        json.dumps({"config": config, "metrics": metrics})
    except (TypeError, ValueError) as e:
        raise ValueError(f"config and metrics must hold plain str/int/float/bool/None/list/dict values: {e}") from None
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "ae_id": str(ae_id),
        "model": dict(spn.hparams),
        "config": canonical_json(config),
        "metrics": canonical_json(metrics),
        "state_dict": {k: v.detach().cpu() for k, v in spn.state_dict().items()},
    }
    save_torch_atomic(payload, path)


def _field(path: Path, payload: Mapping[str, Any], key: str, kind: type) -> Any:
    if not isinstance(payload.get(key), kind):
        raise DataError(path, f"SPN checkpoint field {key!r} is missing or not a {kind.__name__}")
    return payload[key]


def load_spn(path: str | Path, device: torch.device | str, expected_ae_id: str | None = None) -> SPNCheckpoint:
    """Read a checkpoint written by :func:`save_spn` (``torch.load(weights_only=True)``).

    Raises DataError naming the file when it is unreadable, not an SPN checkpoint, of another version, its
    weights do not fit the stored architecture, or (``expected_ae_id`` given) it was trained on another
    auto-encoder.
    """
    path = Path(path)
    payload = load_torch_safely(path, what="SPN checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise DataError(path, f"not an SPN checkpoint (expected format tag {CHECKPOINT_FORMAT!r})")
    version = _field(path, payload, "version", int)
    if version != CHECKPOINT_VERSION:
        raise DataError(
            path, f"SPN checkpoint version {version}, this code reads version {CHECKPOINT_VERSION}; run fit-spn again"
        )
    ae_id = _field(path, payload, "ae_id", str)
    if expected_ae_id is not None and ae_id != expected_ae_id:
        raise DataError(
            path, f"SPN was trained on auto-encoder {ae_id!r}, but the auto-encoder in use is {expected_ae_id!r}"
        )
    model = _field(path, payload, "model", dict)
    try:
        spn = SPN(**model)
        spn.load_state_dict(_field(path, payload, "state_dict", dict))
    except (TypeError, RuntimeError) as e:
        raise DataError(path, f"SPN weights do not match the stored architecture {model}: {e}") from None
    spn.to(device).eval()
    return SPNCheckpoint(spn, ae_id, _field(path, payload, "config", dict), _field(path, payload, "metrics", dict))
