"""STM decoders (one per VGG level) and their training (the core of ``stylegen fit-ae``); AE.pt, the file
they are kept in with their encoder, is :mod:`stylegen.autoencoder`.

A level-k decoder mirrors the encoder up to relu{k}_1: the same convolutions in reverse order with in/out
channels swapped, an upsampling where the encoder pools, ReLU after every conv but the last (linear,
RGB out, roughly [0, 1]: clamp at use). The upsampling is the decoder's *kind* (:data:`DECODER_KINDS`,
recorded in AE.pt; files without the field are "upsample"):

- "upsample": nearest-neighbour x2 (the WCT reference's);
- "unpool": max-unpooling with the encoder's pooling indices of the image being decoded (PhotoWCT, Li et
  al. 2018): each value goes back to where its 2x2 window's maximum was, the other three positions are 0
  and the convolutions after it fill them. It keeps edges where the content had them by design;
- "wavelet": WCT2-style (Yoo et al. 2019): the encoder pools with the Haar LL band (the window mean,
  :mod:`stylegen.wavelet`) instead of the maximum (:data:`ENCODER_POOLING`; the pretrained convolutions
  are kept as they are), and the decoder inverts the Haar transform from its estimate of LL and the
  image's own high-frequency bands (LH, HL, HH), so the detail the pool removed comes back exactly.

The skips (indices or bands) are the encoder's of the image decoded; at stylisation time the content
image's (:func:`content_skips`). Zero padding, as in the encoder. It is built of *stages*: stage j
(j >= 2) inverts encoder block j's entry, relu{j-1}_1 -> relu{j}_1 (mirror conv of conv{j}_1, upsample, the
mirrors of conv{j-1}_n .. conv{j-1}_2); stage 1 is the output conv (64 -> 3). So decoder k = stage k +
decoder k-1, with identical parameter names (``stages.{j}.*``), which is what warm starts use. The mirror
follows the encoder's family (VGG16 blocks 3-4 have 3 convolutions, VGG19's 4), recorded in AE.pt.

Training (Eq. 8, encoder frozen): loss = ||Dec(F(I)) - I||^2 + lambda ||F(Dec(F(I))) - F(I)||^2, both as
means, the feature term divided by the mean square of F(I) so that lambda means the same for any encoder
(pretrained and random VGGs have features of different scales). lambda = ``FEATURE_WEIGHT`` = 0.1 by
default: pixel fidelity first (the MVS geometry lives in the pixels). Plain Adam on the whole deep decoder
is badly conditioned (docs/method.md#random-encoder-experiment), so each level is trained as:

1. level 1: the output conv in closed form (least squares on relu1_1 features, ``fit_output_conv``);
2. level k >= 2, warm start: stages k-1 .. 1 copied from the trained decoder k-1; then
   a. ``"stage"`` phase (the first ``STAGE_FRACTION`` = 80% of the steps): only stage k trains, to regress
      relu{k-1}_1 from relu{k}_1 (relative feature MSE): shallow, cheap (low resolution, no full-size
      decoder or feature pass), well conditioned;
   b. ``"joint"`` phase: the whole decoder on the Eq. 8 loss, at ``JOINT_LR_FACTOR`` (0.1) times the lr:
      it fine-tunes a warm-started decoder (at the full lr it disturbs the copied stages);
   without a decoder k-1 to start from, the output conv is first fit in closed form (as in 3.) and all steps
   are joint, at the full lr. The fit sets the output's scale: a fresh decoder fed a pretrained VGG's
   features (caffe-scaled inputs: HED's relu2_1 has an RMS near 66, a random VGG's near 1) starts with
   outputs ~65x too large, and Adam at lr 1e-3 kills its ReLUs before it can bring them down;
3. the output conv refit in closed form to the pixel term given the rest (it is linear, so this is the
   exact optimum of the pixel term for the trained features).

Adam with a linear warm-up and cosine decay to lr / 100 in each phase, gradient norm clipped at 1.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from common.runtime.json_values import same_json
from common.runtime.seeding import seeded_generator
from stylegen.vgg import (
    CHANNELS,
    RGB_LEVEL,
    VGG_LEVELS,
    Encoder,
    Family,
    Pooling,
    PoolSkips,
    encoder_block_convs,
    feature_size,
)
from stylegen.wavelet import haar_unpool

DecoderKind = Literal["upsample", "unpool", "wavelet"]
DECODER_KINDS: tuple[DecoderKind, ...] = get_args(DecoderKind)
LEGACY_DECODER_KIND: DecoderKind = "upsample"  # the kind of AE.pt files that do not record one
# The encoder pooling each kind is trained and used with.
ENCODER_POOLING: dict[DecoderKind, Pooling] = {"upsample": "max", "unpool": "max", "wavelet": "haar"}
STAGE_FRACTION = 0.8
FEATURE_WEIGHT = 0.1
JOINT_LR_FACTOR = 0.1
LSQ_BATCHES = 8  # 2 left the fit noisy (0.6 dB below 8 or 32 batches on held-out photos)
LSQ_RIDGE = 1e-6  # relative to the mean diagonal of the normal equations

ImageBatches = Callable[[], torch.Tensor] | Iterable[torch.Tensor]
Log = Callable[[dict[str, Any]], None]


# ------------------------------------------------------------------------------------------- modules


def check_decoder_kind(kind: str) -> DecoderKind:
    """``kind`` if it is one of :data:`DECODER_KINDS`, else ValueError naming them."""
    if kind not in DECODER_KINDS:
        raise ValueError(f"decoder kind must be one of {DECODER_KINDS}, not {kind!r}")
    return kind  # type: ignore[return-value]


def max_unpool(x: torch.Tensor, indices: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Undo a 2x2 stride-2 max pool: (B, C, h, w) values to the (B, C, ``size``) map, each at the flat
    position ``indices`` (B, C, h, w) gives (:meth:`stylegen.vgg.Encoder.taps_and_skips`), 0
    elsewhere; channels_last."""
    return F.max_unpool2d(x, indices, 2, 2, output_size=size).contiguous(memory_format=torch.channels_last)


class MirrorStage(nn.Module):
    """Stage ``level`` of a decoder: relu{level}_1 features -> relu{level-1}_1 features (level >= 2),
    or, for level 1, relu1_1 features -> RGB (one linear conv). ``family``: the encoder's VGG family,
    whose block {level-1} convolutions this stage mirrors; ``kind``: how it undoes the pool (module
    docstring)."""

    def __init__(self, level: int, family: Family = "vgg19", kind: DecoderKind = "upsample") -> None:
        super().__init__()
        self.level = level
        self.kind = check_decoder_kind(kind)
        c_in, c_out = CHANNELS[level], CHANNELS[level - 1]
        self.first = nn.Conv2d(c_in, c_out, 3, padding=1)
        rest: list[nn.Module] = []
        if level > 1:
            for _ in range(encoder_block_convs(family)[level - 1] - 1):
                rest += [nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU(inplace=True)]
        self.rest = nn.Sequential(*rest)

    def forward(self, x: torch.Tensor, size: tuple[int, int], skip: torch.Tensor | None = None) -> torch.Tensor:
        """``x`` at this level's resolution; ``size`` (h, w) of the output (the level below's features);
        ``skip``: for "unpool" / "wavelet", the encoder's skip of the pool entering block ``level``
        (:meth:`stylegen.vgg.Encoder.taps_and_skips`)."""
        x = self.first(x)
        if self.level == 1:
            return x
        x = F.relu(x, inplace=True)
        if self.kind == "upsample":
            x = F.interpolate(x, size=size, mode="nearest")
        elif skip is None:
            raise ValueError(f"a {self.kind} decoder stage {self.level} needs the encoder's pooling skips")
        elif self.kind == "unpool":
            x = max_unpool(x, skip, size)
        else:
            x = haar_unpool(x, skip, size)
        return self.rest(x)


class Decoder(nn.Module):
    """relu{level}_1 features (B, C, h, w) of a ``family`` encoder -> RGB (B, 3, H, W), roughly [0, 1]
    (unclamped). ``kind``: "upsample" or "unpool" (module docstring); the two have the same parameters."""

    def __init__(self, level: int, family: Family = "vgg19", kind: DecoderKind = "upsample") -> None:
        super().__init__()
        if level not in VGG_LEVELS:
            raise ValueError(f"decoders exist for levels 1..5, got {level}")
        self.level = level
        self.family = family
        self.kind = check_decoder_kind(kind)
        self.stages = nn.ModuleDict({str(j): MirrorStage(j, family, kind) for j in range(level, 0, -1)})
        self.to(memory_format=torch.channels_last)

    @property
    def output_conv(self) -> nn.Conv2d:
        return self.stages["1"].first

    @property
    def needs_skips(self) -> bool:
        """Whether decoding needs the encoder's pooling skips (blocks 2..level)."""
        return self.kind != "upsample" and self.level > 1

    def forward(self, features: torch.Tensor, size: tuple[int, int], skips: PoolSkips | None = None) -> torch.Tensor:
        """Decode to an image of ``size`` (H, W), the size of the image the features came from;
        ``skips``: the encoder's pooling skips of that image (blocks 2..level) when :attr:`needs_skips`."""
        return self.output_conv(self.penultimate(features, size, skips))

    def penultimate(
        self, features: torch.Tensor, size: tuple[int, int], skips: PoolSkips | None = None
    ) -> torch.Tensor:
        """The input of the output conv (stage 1): relu1_1-like features (B, 64, H, W)."""
        if self.needs_skips and (skips is None or any(j not in skips for j in range(2, self.level + 1))):
            have = "none" if skips is None else sorted(skips)
            raise ValueError(f"the level {self.level} {self.kind} decoder needs the encoder's pooling skips of "
                             f"blocks 2..{self.level} (got {have})")  # fmt: skip
        x = features.contiguous(memory_format=torch.channels_last)
        for j in range(self.level, 1, -1):
            x = self.stage(x, j, size, skips)
        return x

    def stage(self, x: torch.Tensor, level: int, size: tuple[int, int], skips: PoolSkips | None = None) -> torch.Tensor:
        """Stage ``level`` (2..this decoder's level) alone: relu{level}_1-like features -> relu{level-1}_1-like
        ones, for an image of ``size`` (H, W); ``skips`` as :meth:`forward`'s."""
        return self.stages[str(level)](x, feature_size(size, level - 1), None if skips is None else skips.get(level))


def check_pairing(encoder: Encoder, kind: DecoderKind) -> None:
    """ValueError unless ``encoder`` pools as decoders of ``kind`` need (:data:`ENCODER_POOLING`)."""
    if encoder.pooling != ENCODER_POOLING[kind]:
        raise ValueError(f"{kind} decoders need an encoder with {ENCODER_POOLING[kind]} pooling, "
                         f"this one pools with {encoder.pooling}")  # fmt: skip


def encode_for(
    encoder: Encoder, decoder: Decoder, image: torch.Tensor, levels: Iterable[int] | None = None
) -> tuple[dict[int, torch.Tensor], PoolSkips | None]:
    """The encoder's taps of ``image`` at ``levels`` (default the decoder's level) and, when ``decoder``
    needs them, the pooling skips (else None), from one pass."""
    wanted = (decoder.level,) if levels is None else levels
    if decoder.needs_skips:
        return encoder.taps_and_skips(image, (*wanted, decoder.level))
    return encoder.taps(image, wanted), None


def content_skips(encoder: Encoder, decoders: Mapping[int, Decoder], content: torch.Tensor) -> PoolSkips | None:
    """The pooling skips of ``content`` (B, 3, H, W) that ``decoders`` need (blocks 2.. their deepest
    level), None when none needs any. The STM decodes every level with the content's skips, so each
    level's output keeps the content's edges, not those of the level before's output."""
    deepest = max((d.level for d in decoders.values() if d.needs_skips), default=0)
    if deepest == 0:
        return None
    return encoder.taps_and_skips(content, (deepest,))[1]


def new_decoder(level: int, seed: int, family: Family = "vgg19", kind: DecoderKind = "upsample") -> Decoder:
    """A decoder with He-normal weights (drawn contiguous, seeded by (seed, "decoder", level)) and zero biases."""
    decoder = Decoder(level, family, kind)
    gen = seeded_generator(seed, "decoder", level)
    with torch.no_grad():
        for module in decoder.modules():
            if isinstance(module, nn.Conv2d):
                module.weight.copy_(nn.init.kaiming_normal_(torch.empty(module.weight.shape), generator=gen))
                module.bias.zero_()
    return decoder


# ---------------------------------------------------------------------------------------------- data


def batch_stream(images: ImageBatches) -> Iterator[torch.Tensor]:
    """Endless batches from a callable (called each time) or an iterable (iterated again when exhausted)."""
    if callable(images):
        while True:
            yield images()
    while True:
        empty = True
        for batch in images:
            empty = False
            yield batch
        if empty:
            raise ValueError("the image iterable yielded no batch")


class CropSampler:
    """Random (batch, 3, h, w) crops, ``crop`` = (h, w), of float RGB images (H, W, 3) in [0, 1] (as
    ``common.data.io.read_image`` returns), image and offset drawn from a numpy Generator seeded by ``seed``.

    ``groups``: index lists partitioning ``images`` (e.g. photos and synthetic renders); each crop then draws
    its group uniformly first, so that a small group weighs as much as a large one. Without groups every
    image is equally likely. Calling it returns the next batch; :meth:`state` / :meth:`restore` save and set
    the generator's position, so that a resumed training draws the crops an uninterrupted one would."""

    def __init__(
        self,
        images: Sequence[np.ndarray],
        crop: tuple[int, int],
        batch: int,
        seed: int,
        groups: Sequence[Sequence[int]] | None = None,
    ) -> None:
        if not images:
            raise ValueError("CropSampler needs at least one image")
        h, w = crop
        small = [i for i, im in enumerate(images) if im.shape[0] < h or im.shape[1] < w]
        if small:
            raise ValueError(f"image {small[0]} of shape {images[small[0]].shape[:2]} is smaller than the crop {crop}")
        if groups is not None and (not groups or any(not g for g in groups)):
            raise ValueError("CropSampler groups must be non-empty lists of image indices")
        self.images, self.crop, self.batch = images, (h, w), batch
        self.groups = None if groups is None else [list(g) for g in groups]
        self.rng = np.random.default_rng(seed)

    def _pick(self) -> np.ndarray:
        if self.groups is None:
            return self.images[int(self.rng.integers(len(self.images)))]
        group = self.groups[int(self.rng.integers(len(self.groups)))]
        return self.images[group[int(self.rng.integers(len(group)))]]

    def __call__(self) -> torch.Tensor:
        h, w = self.crop
        out = np.empty((self.batch, h, w, 3), dtype=np.float32)
        for b in range(self.batch):
            im = self._pick()
            y, x = int(self.rng.integers(im.shape[0] - h + 1)), int(self.rng.integers(im.shape[1] - w + 1))
            out[b] = im[y : y + h, x : x + w, :3]
        return torch.from_numpy(out).permute(0, 3, 1, 2)

    def state(self) -> dict[str, Any]:
        """The generator's position (plain values)."""
        return self.rng.bit_generator.state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from a position :meth:`state` returned."""
        self.rng.bit_generator.state = dict(state)


# ------------------------------------------------------------------------------------------ training


def _relative_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return F.mse_loss(pred, target) / target.detach().square().mean().clamp_min(1e-12)


def warmup_cosine(steps: int) -> Callable[[int], float]:
    """lr factor at step i: linear warm-up over 5% of the steps (>= 1), then cosine from 1 to 0.01."""
    warm = max(1, steps // 20)

    def factor(i: int) -> float:
        if i < warm:
            return (i + 1) / warm
        t = (i - warm) / max(1, steps - warm)
        return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * t))

    return factor


def reconstruction_loss(
    encoder: Encoder, decoder: Decoder, image: torch.Tensor, feature_weight: float = FEATURE_WEIGHT
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 8 for a batch (B, 3, H, W): (total, pixel MSE, relative feature MSE); no feature pass if weight 0."""
    size = (image.shape[-2], image.shape[-1])
    with torch.no_grad():
        taps, skips = encode_for(encoder, decoder, image)
    target = taps[decoder.level]
    recon = decoder(target, size, skips)
    pixel = F.mse_loss(recon, image.contiguous(memory_format=torch.channels_last))
    if feature_weight == 0:
        return pixel, pixel.detach(), torch.zeros_like(pixel)
    feature = _relative_mse(encoder.encode(recon, decoder.level), target)
    return pixel + feature_weight * feature, pixel.detach(), feature.detach()


def _stage_loss(encoder: Encoder, decoder: Decoder, image: torch.Tensor) -> torch.Tensor:
    """Relative MSE of stage ``level`` regressing relu{level-1}_1 from relu{level}_1."""
    k = decoder.level
    with torch.no_grad():
        taps, skips = encode_for(encoder, decoder, image, (k - 1, k))
    out = decoder.stages[str(k)](taps[k], (taps[k - 1].shape[-2], taps[k - 1].shape[-1]),
                                 None if skips is None else skips[k])  # fmt: skip
    return _relative_mse(out, taps[k - 1])


Evaluate = Callable[[int, "Decoder"], dict[str, float]]
# The operations of one level, in order (positions in a training checkpoint): the closed-form start (a level
# without one below), the stage phase, the joint phase, the final closed-form output conv.
OP_LSQ_INIT, OP_STAGE, OP_JOINT, OP_LSQ = 0, 1, 2, 3


@dataclass(frozen=True)
class TrainingCheckpoint:
    """Where :func:`train_decoders` keeps its progress so that an interrupted training resumes to the bits of an
    uninterrupted one: ``path`` (a torch file, written atomically) after every closed-form fit, at the end of
    every phase and every ``every`` optimiser steps. It holds the position (level, operation, steps done), the
    decoders so far, the optimiser and schedule of the running phase and the crop sampler's position (the
    sampler must be a :class:`CropSampler`). ``identity``: plain values naming what the training depends on;
    resuming from a file made for another identity is a ValueError naming the file."""

    path: Path
    identity: Mapping[str, Any]
    every: int = 100


_SAVED_KEYS = ("identity", "position", "decoders", "optimiser", "scheduler", "sampler")


class _Progress:
    """The saved position of a checkpointed training (none: a fresh start) and the saving of new ones."""

    def __init__(self, checkpoint: TrainingCheckpoint | None, sampler: CropSampler | None) -> None:
        self.checkpoint, self.sampler, self.saved = checkpoint, sampler, None
        if checkpoint is None:
            return
        if sampler is None:
            raise ValueError("a checkpointed decoder training needs its images as a CropSampler")
        if checkpoint.path.exists():
            saved = load_torch_safely(checkpoint.path, required_keys=_SAVED_KEYS, what="decoder training checkpoint")
            if not same_json(saved["identity"], dict(checkpoint.identity)):
                raise ValueError(
                    f"{checkpoint.path}: a checkpoint of another decoder training; delete it to start over"
                )
            self.saved = saved
            sampler.restore(saved["sampler"])

    @property
    def position(self) -> tuple[int, int, int]:
        return (-1, -1, 0) if self.saved is None else tuple(self.saved["position"])  # type: ignore[return-value]

    def steps_done(self, level: int, op: int) -> int:
        """Steps of operation ``op`` of ``level`` the saved run completed (a large number when it is past it)."""
        saved_level, saved_op, steps = self.position
        if (level, op) < (saved_level, saved_op):
            return 1 << 62
        return steps if (level, op) == (saved_level, saved_op) else 0

    def saved_state(self, key: str, level: int, op: int) -> Any:
        """The saved optimiser or schedule state when the saved run stopped inside ``op`` of ``level``."""
        return self.saved[key] if self.saved is not None and self.position[:2] == (level, op) else None

    def save(self, level: int, op: int, steps: int, decoders: Mapping[int, Decoder],
             optimiser: torch.optim.Optimizer | None = None, scheduler: Any = None) -> None:  # fmt: skip
        if self.checkpoint is None:
            return
        self.saved = {
            "identity": dict(self.checkpoint.identity),  # keys: _SAVED_KEYS
            "position": [level, op, steps],
            "decoders": {k: {n: t.detach().cpu().clone() for n, t in d.state_dict().items()} for k, d in decoders.items()},
            "optimiser": None if optimiser is None else optimiser.state_dict(),
            "scheduler": None if scheduler is None else scheduler.state_dict(),
            "sampler": self.sampler.state(),
        }  # fmt: skip
        save_torch_atomic(self.saved, self.checkpoint.path)


@dataclass(frozen=True)
class _Settings:
    lr: float
    device: torch.device
    log: Log | None
    progress: bool
    feature_weight: float
    evaluate: Evaluate | None
    evaluate_every: int


@dataclass(frozen=True)
class _Phase:
    name: str
    op: int
    params: list[nn.Parameter]
    loss_fn: Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, float]]]
    steps: int
    lr: float


def _run_phase(
    decoder: Decoder,
    phase: _Phase,
    stream: Iterator[torch.Tensor],
    cfg: _Settings,
    progress: _Progress,
    decoders: Mapping[int, Decoder],
) -> None:
    """``phase.steps`` Adam steps on its params from its lr (warm-up + cosine schedule, grad norm clipped at 1),
    from where a saved run stopped; checkpointed and evaluated as ``cfg`` and ``progress`` say."""
    level = decoder.level
    start = min(progress.steps_done(level, phase.op), phase.steps)
    if start == phase.steps:
        return
    optimiser = torch.optim.Adam(phase.params, lr=phase.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, warmup_cosine(phase.steps))
    if (state := progress.saved_state("optimiser", level, phase.op)) is not None:
        optimiser.load_state_dict(state)
        scheduler.load_state_dict(progress.saved_state("scheduler", level, phase.op))
    every = progress.checkpoint.every if progress.checkpoint is not None else 0
    bar = tqdm(range(start, phase.steps), desc=f"level {level} {phase.name}", disable=not cfg.progress, leave=False)
    for step in bar:
        loss, parts = phase.loss_fn(next(stream).to(cfg.device))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(phase.params, 1.0)
        optimiser.step()
        if cfg.log is not None:
            cfg.log({"level": level, "phase": phase.name, "step": step, "steps": phase.steps, "loss": loss.item(),
                     "lr": scheduler.get_last_lr()[0], **parts})  # fmt: skip
        scheduler.step()
        done = step + 1
        if cfg.evaluate is not None and cfg.evaluate_every and (done % cfg.evaluate_every == 0 or done == phase.steps):
            _evaluate(decoder, cfg, phase.name, done)
        if every and (done % every == 0 or done == phase.steps):
            progress.save(level, phase.op, done, decoders, optimiser, scheduler)


def _evaluate(decoder: Decoder, cfg: _Settings, phase: str, step: int) -> None:
    """Log ``cfg.evaluate``'s figures for ``decoder`` (left in train mode)."""
    decoder.eval()
    figures = cfg.evaluate(decoder.level, decoder) if cfg.evaluate is not None else {}
    decoder.train()
    if cfg.log is not None:
        cfg.log({"level": decoder.level, "phase": phase, "step": step, "event": "eval", **figures})


@torch.no_grad()
def least_squares_conv(conv: nn.Conv2d, pairs: Iterable[tuple[torch.Tensor, torch.Tensor]]) -> float:
    """Set the 3x3 zero-padded ``conv`` (weights and bias) to the least-squares map from each pair's input
    activations (B, C_in, H, W) to its target (B, C_out, H, W); returns the fit's mean square residual.
    Normal equations: per-image products in float32 (fast), accumulated and solved in float64 with a tiny ridge
    (``LSQ_RIDGE`` times their mean diagonal)."""
    dim = conv.in_channels * 9 + 1
    device = conv.weight.device
    gram = torch.zeros(dim, dim, dtype=torch.float64, device=device)
    rhs = torch.zeros(dim, conv.out_channels, dtype=torch.float64, device=device)
    count, sq = 0, 0.0
    for acts, targets in pairs:
        for a, y in zip(acts, targets, strict=True):  # one image at a time keeps the patch matrix small
            patches = F.unfold(a.unsqueeze(0), 3, padding=1)[0]  # (C_in*9, HW), ordered (c, ky, kx) like weights
            xt = torch.cat([patches, torch.ones_like(patches[:1])], dim=0)
            t = y.reshape(conv.out_channels, -1)
            gram += (xt @ xt.mT).double()
            rhs += (xt @ t.mT).double()
            sq += float(t.double().square().sum())
            count += t.shape[1]
    ridge = LSQ_RIDGE * gram.diagonal().mean()
    solution = torch.linalg.solve(gram + ridge * torch.eye(dim, dtype=gram.dtype, device=device), rhs)
    conv.weight.copy_(solution[:-1].mT.reshape(conv.weight.shape).float())
    conv.bias.copy_(solution[-1].float())
    # Residual from the normal equations: (|t|^2 - 2 s^T r + s^T G s) / (C_out N).
    sse = sq - 2 * float((solution * rhs).sum()) + float((solution * (gram @ solution)).sum())
    return max(sse, 0.0) / (conv.out_channels * count)


@torch.no_grad()
def fit_output_conv(
    encoder: Encoder, decoder: Decoder, stream: Iterator[torch.Tensor], batches: int, device: torch.device
) -> float:
    """Set the output conv (64 -> 3) to the least-squares fit (:func:`least_squares_conv`) of the images from its
    input activations over ``batches`` batches; returns the fit's MSE. The exact optimum of the pixel term
    given the rest of the decoder."""

    def pairs() -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        for _ in range(batches):
            image = next(stream).to(device)
            taps, skips = encode_for(encoder, decoder, image)
            yield decoder.penultimate(taps[decoder.level], (image.shape[-2], image.shape[-1]), skips), image

    return least_squares_conv(decoder.output_conv, pairs())


def train_decoders(
    encoder: Encoder,
    images: ImageBatches,
    levels: Iterable[int],
    steps_per_level: int | Mapping[int, int],
    lr: float = 1e-3,
    seed: int = 0,
    device: torch.device | str = "cpu",
    log: Log | None = None,
    progress: bool = False,
    feature_weight: float = FEATURE_WEIGHT,
    kind: DecoderKind = "upsample",
    init: Mapping[int, Decoder] | None = None,
    checkpoint: TrainingCheckpoint | None = None,
    evaluate: Evaluate | None = None,
    evaluate_every: int = 0,
) -> dict[int, Decoder]:
    """Train one decoder per level in ``levels`` (level 0, RGB, needs none and is skipped), lowest first
    so each warm-starts from the one below (see the module docstring for the schedule).

    ``images``: batches (B, 3, h, w) float RGB in [0, 1], a callable or an iterable (e.g.
    :class:`CropSampler`); ``steps_per_level``: optimiser steps for each level >= 2 (level 1 is closed
    form); ``log`` receives one dict per step (level, phase, step, steps, loss, lr, ...) and one per
    closed-form fit (phase "lsq"; "lsq-init" before a level trained without the one below; mse); ``kind``:
    the decoders' (module docstring; ``encoder`` must pool as it needs, :func:`check_pairing`).
    ``init``: trained decoders (e.g. the shipped universal ones) to fine-tune instead: a level found there
    starts from its weights and all its steps are joint, at ``JOINT_LR_FACTOR`` times ``lr``.
    ``checkpoint``: save progress there and resume from it (:class:`TrainingCheckpoint`). ``evaluate``:
    called as (level, decoder in eval mode) every ``evaluate_every`` steps of a phase and at its end; its
    figures are logged with ``"event": "eval"``. Returns {level: decoder} in eval mode on ``device``.
    """
    check_pairing(encoder, kind)
    cfg = _Settings(lr, torch.device(device), log, progress, feature_weight, evaluate, evaluate_every)
    encoder = encoder.to(cfg.device)
    saved = _Progress(checkpoint, images if isinstance(images, CropSampler) else None)
    stream = batch_stream(images)
    decoders: dict[int, Decoder] = {}
    for level in sorted(set(levels) - {RGB_LEVEL}):
        steps = steps_per_level[level] if isinstance(steps_per_level, Mapping) else steps_per_level
        decoder = new_decoder(level, seed, encoder.family, kind).to(cfg.device)
        start = (init or {}).get(level)
        if saved.saved is not None and level in saved.saved["decoders"]:
            decoder.load_state_dict(saved.saved["decoders"][level])
            start = None
        elif start is not None:
            decoder.load_state_dict(start.state_dict())
        decoders[level] = decoder
        _train_level(encoder, decoder, decoders.get(level - 1), level in (init or {}), stream, steps, cfg, saved,
                     decoders)  # fmt: skip
    return decoders


def _train_level(
    encoder: Encoder,
    decoder: Decoder,
    below: Decoder | None,
    fine_tune: bool,
    stream: Iterator[torch.Tensor],
    steps: int,
    cfg: _Settings,
    progress: _Progress,
    decoders: Mapping[int, Decoder],
) -> Decoder:
    """One level's schedule (module docstring): warm start (or fine-tuning a trained decoder), stage phase,
    joint phase, output-conv fit, each skipped or resumed as far as a saved run got."""
    level = decoder.level
    decoder.train()
    resumed = progress.steps_done(level, OP_LSQ_INIT) > 0  # any saved position inside this level is past its start
    if level > 1:
        stage_steps, joint_lr = 0, cfg.lr
        if fine_tune:
            joint_lr = cfg.lr * JOINT_LR_FACTOR
        elif below is not None:
            if not resumed:
                decoder.load_state_dict(below.state_dict(), strict=False)
            stage_steps, joint_lr = int(round(steps * STAGE_FRACTION)), cfg.lr * JOINT_LR_FACTOR
            stage = _Phase("stage", OP_STAGE, list(decoder.stages[str(level)].parameters()),
                           lambda im: (_stage_loss(encoder, decoder, im), {}), stage_steps, cfg.lr)  # fmt: skip
            _run_phase(decoder, stage, stream, cfg, progress, decoders)
        elif progress.steps_done(level, OP_LSQ_INIT) == 0:
            _fit_and_log_output_conv(encoder, decoder, stream, cfg, "lsq-init")
            progress.save(level, OP_LSQ_INIT, 1, decoders)
            decoder.train()

        def joint(im: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
            total, pixel, feature = reconstruction_loss(encoder, decoder, im, cfg.feature_weight)
            return total, {"pixel": pixel.item(), "feature": feature.item()}

        phase = _Phase("joint", OP_JOINT, list(decoder.parameters()), joint, steps - stage_steps, joint_lr)
        _run_phase(decoder, phase, stream, cfg, progress, decoders)
    if progress.steps_done(level, OP_LSQ) == 0:
        _fit_and_log_output_conv(encoder, decoder, stream, cfg, "lsq")
        progress.save(level, OP_LSQ, 1, decoders)
        if cfg.evaluate is not None:
            _evaluate(decoder, cfg, "lsq", steps)
    return decoder.eval().requires_grad_(False)


def _fit_and_log_output_conv(
    encoder: Encoder, decoder: Decoder, stream: Iterator[torch.Tensor], cfg: _Settings, phase: str
) -> None:
    """:func:`fit_output_conv` in eval mode (the decoder is left in it), logged as ``phase``."""
    decoder.eval()
    mse = fit_output_conv(encoder, decoder, stream, LSQ_BATCHES, cfg.device)
    if cfg.log is not None:
        cfg.log({"level": decoder.level, "phase": phase, "mse": mse})


@torch.no_grad()
def reconstruction_psnr(
    encoder: Encoder, decoders: Mapping[int, Decoder], images: Iterable[torch.Tensor], device: torch.device | str
) -> dict[int, float]:
    """PSNR (dB, peak 1) of clamp(Dec_k(F_k(I))) against I over all ``images`` batches, per level."""
    sums = dict.fromkeys(decoders, 0.0)
    count = 0
    for image in images:
        image = image.to(device)
        size = (image.shape[-2], image.shape[-1])
        if any(d.needs_skips for d in decoders.values()):
            taps, skips = encoder.taps_and_skips(image, decoders)
        else:
            taps, skips = encoder.taps(image, decoders), None
        for level, decoder in decoders.items():
            sums[level] += float((decoder(taps[level], size, skips).clamp(0, 1) - image).square().sum())
        count += image.numel()
    if count == 0:
        raise ValueError("reconstruction_psnr got no images")
    return {level: 10.0 * math.log10(count / max(s, 1e-20)) for level, s in sums.items()}
