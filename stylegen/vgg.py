"""The STM encoder: VGG19 ``features`` cut at relu5_1, with taps at relu1_1 .. relu5_1.

Levels: 1..5 name relu{k}_1 (64/128/256/512/512 channels, strides 1/2/4/8/16); level 0 (``RGB_LEVEL``) is
the image itself (3 channels, stride 1), the "WCT on raw RGB" floor (docs/method.md#rgb-wct-floor), which needs
no network.

The module indices equal torchvision's ``vgg19().features`` (conv ``features.{i}.weight/bias`` for
i = 0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28), so torchvision's ``vgg19-dcbb9e9d.pth`` loads directly;
its layers past relu5_1 (``features.30`` on) and its classifier are ignored.

Input is RGB in [0, 1], (B, 3, H, W); the ImageNet mean/std normalisation happens inside the encoder, as
torchvision's weights expect. Padding is zero padding, as in torchvision's VGG: those weights were trained
with it (reflection padding, as in the Caffe-converted WCT reference, would shift the border statistics they
expect), and zero padding is fused into the convolution (no padded copy of every activation), which matters
for speed. Pooling floors odd sizes: level k's features are (H >> (k-1), W >> (k-1)).

No weights are ever fetched over the network: a given file, else the torch hub cache, else a seeded random
encoder (He/Kaiming-normal init, zero bias, so activations keep their scale through the 13 convolutions),
announced by a warning. :class:`EncoderInfo` records which, for AE.pt.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from common.errors import DataError

RGB_LEVEL = 0
VGG_LEVELS = (1, 2, 3, 4, 5)
CHANNELS = {0: 3, 1: 64, 2: 128, 3: 256, 4: 512, 5: 512}
# Convolutions per VGG19 block (block k starts with conv{k}_1, whose ReLU is the level-k tap).
BLOCK_CONVS = {1: 2, 2: 2, 3: 4, 4: 4, 5: 1}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

EncoderSource = Literal["file", "hub", "random"]


def _vgg19_layers() -> tuple[list[nn.Module], dict[int, int]]:
    """torchvision's ``vgg19().features[:30]`` layer list and level -> index of its relu{k}_1."""
    layers: list[nn.Module] = []
    taps: dict[int, int] = {}
    c_in = 3
    for block in VGG_LEVELS:
        if block > 1:
            layers.append(nn.MaxPool2d(2, 2))
        c_out = CHANNELS[block]
        for i in range(BLOCK_CONVS[block]):
            layers += [nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True)]
            if i == 0:
                taps[block] = len(layers) - 1
            c_in = c_out
    return layers, taps


def feature_size(size: tuple[int, int], level: int) -> tuple[int, int]:
    """Spatial size (h, w) of level ``level``'s features for an (H, W) image (max pooling floors)."""
    shift = max(level - 1, 0)
    return size[0] >> shift, size[1] >> shift


class Encoder(nn.Module):
    """Frozen VGG19 up to relu5_1. ``encode`` gives one level, ``taps`` several from one pass.

    Parameters never require grad and the module stays in eval mode, but gradients do flow to the input
    (the decoders' feature loss needs them). Activations are kept channels_last (faster convolutions on
    CPU with oneDNN, and on CUDA); results are ordinary (B, C, h, w) tensors.
    """

    def __init__(self) -> None:
        super().__init__()
        layers, self.tap_index = _vgg19_layers()
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.to(memory_format=torch.channels_last)
        self.eval()

    def train(self, mode: bool = True) -> Encoder:
        """The encoder is frozen: it always stays in eval mode."""
        return super().train(False)

    def taps(self, image: torch.Tensor, levels: Iterable[int]) -> dict[int, torch.Tensor]:
        """Features of ``image`` (B, 3, H, W) RGB in [0, 1] at each of ``levels`` (0..5), in one pass.

        Level 0 is the image itself. Deeper layers than the deepest level asked for are not run.
        """
        wanted = sorted(set(levels))
        bad = [k for k in wanted if k not in CHANNELS]
        if bad:
            raise ValueError(f"encoder levels are 0..5, got {bad}")
        out: dict[int, torch.Tensor] = {}
        if RGB_LEVEL in wanted:
            out[RGB_LEVEL] = image
        deep = [k for k in wanted if k != RGB_LEVEL]
        if not deep:
            return out
        stops = {self.tap_index[k]: k for k in deep}
        x = ((image - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        for i, layer in enumerate(self.features[: max(stops) + 1]):
            x = layer(x)
            if i in stops:
                out[stops[i]] = x
        return out

    def encode(self, image: torch.Tensor, level: int) -> torch.Tensor:
        """Features of ``image`` (B, 3, H, W) in [0, 1] at ``level``: (B, CHANNELS[level], h, w)."""
        return self.taps(image, (level,))[level]

    def forward(self, image: torch.Tensor, level: int) -> torch.Tensor:
        return self.encode(image, level)


@dataclass(frozen=True)
class EncoderInfo:
    """Where the encoder's weights came from: ``source`` "file" / "hub" / "random", the weights file
    (None for random), the seed (used only when random), and the sha256 of the weights
    (:func:`weights_sha256` of the encoder's state dict)."""

    source: EncoderSource
    path: str | None
    seed: int
    sha256: str

    def to_dict(self) -> dict[str, str | int | None]:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping[str, object]) -> EncoderInfo:
        return EncoderInfo(
            source=str(d["source"]),  # type: ignore[arg-type]
            path=None if d["path"] is None else str(d["path"]),
            seed=int(d["seed"]),  # type: ignore[call-overload]
            sha256=str(d["sha256"]),
        )


def weights_sha256(state: Mapping[str, torch.Tensor]) -> str:
    """sha256 over a state dict: names, dtypes, shapes and bytes, in sorted key order (device-agnostic)."""
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().to("cpu").contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def hub_vgg19_weights() -> Path | None:
    """The first ``vgg19-*.pth`` in the torch hub cache (``torch.hub.get_dir()/checkpoints``), if any."""
    found = sorted((Path(torch.hub.get_dir()) / "checkpoints").glob("vgg19-*.pth"))
    return found[0] if found else None


def _read_state(path: Path) -> Mapping[str, torch.Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for unreadable / non-torch files
        raise DataError(path, f"cannot read VGG19 weights: {e}") from None
    if not isinstance(state, Mapping):
        raise DataError(path, f"expected a state dict (torchvision vgg19 format), found {type(state).__name__}")
    return state


def load_state(encoder: Encoder, state: Mapping[str, torch.Tensor], path: Path) -> None:
    """Copy the ``features.{i}`` tensors of ``state`` into ``encoder``; extra keys are ignored.

    Raises DataError naming ``path`` and the first missing / wrong-shaped / non-float key.
    """
    own = encoder.state_dict()
    for key, target in own.items():
        if key not in state:
            raise DataError(path, f"missing key {key!r}: expected torchvision's vgg19 state dict (features.*)")
        value = state[key]
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            raise DataError(path, f"key {key!r} is not a float tensor")
        if tuple(value.shape) != tuple(target.shape):
            raise DataError(path, f"key {key!r} has shape {tuple(value.shape)}, expected {tuple(target.shape)}")
    encoder.load_state_dict({key: state[key].float() for key in own})


def random_encoder(seed: int) -> Encoder:
    """A VGG19-shaped encoder with He-normal (fan_in, ReLU gain) weights from ``seed`` and zero biases."""
    encoder = Encoder()
    gen = torch.Generator().manual_seed(seed)
    for module in encoder.features:
        if isinstance(module, nn.Conv2d):
            # Drawn into a contiguous tensor, so the values do not depend on the parameters' memory format.
            weight = nn.init.kaiming_normal_(torch.empty(module.weight.shape), nonlinearity="relu", generator=gen)
            module.weight.copy_(weight)
            nn.init.zeros_(module.bias)
    return encoder


def load_encoder(vgg_weights: Path | None, seed: int) -> tuple[Encoder, EncoderInfo]:
    """The encoder (on CPU) and its provenance.

    ``vgg_weights`` given: load that torchvision-format file (DataError if unreadable or of the wrong
    keys/shapes). Otherwise the torch hub cache's ``vgg19-*.pth`` if there is one (never a download).
    Otherwise a random encoder from ``seed``, with a warning saying so.
    """
    path, source = (Path(vgg_weights), "file") if vgg_weights is not None else (hub_vgg19_weights(), "hub")
    if path is None:
        warnings.warn(
            f"no VGG19 weights given and none in the torch hub cache ({torch.hub.get_dir()}/checkpoints/"
            f"vgg19-*.pth): using a RANDOM encoder (He-normal, seed {seed}). Style transfer quality with random "
            "features is much lower; put torchvision's vgg19-dcbb9e9d.pth there or pass the file.",
            UserWarning,
            stacklevel=2,
        )
        encoder = random_encoder(seed)
        return encoder, EncoderInfo("random", None, seed, weights_sha256(encoder.state_dict()))
    encoder = Encoder()
    load_state(encoder, _read_state(path), path)
    return encoder, EncoderInfo(source, str(path), seed, weights_sha256(encoder.state_dict()))  # type: ignore[arg-type]
