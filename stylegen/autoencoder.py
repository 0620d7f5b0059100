"""AE.pt: the STM auto-encoder file (the frozen VGG encoder's record, the decoders by level, their kind,
config and metrics) that ``stylegen fit-ae`` writes and ``fit-spn`` / ``render`` read; its ``ae_id``
identifies the auto-encoder for the SPNs trained on it. Written atomically, read with ``weights_only``."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from common.errors import DataError
from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from stylegen.decoder import ENCODER_POOLING, LEGACY_DECODER_KIND, Decoder, DecoderKind, check_decoder_kind
from stylegen.vgg import (
    VGG_LEVELS,
    Encoder,
    EncoderInfo,
    default_weights,
    encoder_from_file,
    load_state,
    random_encoder,
    weights_sha256,
)

AE_FORMAT = "sda-mvs/stm-autoencoder"
AE_VERSION = 2  # 2: the encoder record names its VGG family and input normalisation


@dataclass
class AutoEncoder:
    """A loaded AE.pt: the frozen encoder, the decoders by level, and what was recorded with them.

    ``levels`` are the decoders' levels; level 0 (RGB WCT) needs no decoder and is always available.
    ``ae_id`` (sha256 of encoder and decoder weights) identifies the AE for SPNs trained on it.
    """

    encoder: Encoder
    encoder_info: EncoderInfo
    decoders: dict[int, Decoder]
    ae_id: str
    config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def levels(self) -> tuple[int, ...]:
        return tuple(sorted(self.decoders))

    @property
    def decoder_kind(self) -> DecoderKind:
        return decoders_kind(self.decoders)


def decoders_kind(decoders: Mapping[int, Decoder]) -> DecoderKind:
    """The one kind of ``decoders`` ("upsample" when there are none); ValueError if they mix kinds."""
    kinds = sorted({d.kind for d in decoders.values()})
    if len(kinds) > 1:
        raise ValueError(f"decoders of one auto-encoder must be of one kind, got {kinds}")
    return kinds[0] if kinds else LEGACY_DECODER_KIND


def autoencoder_id(encoder_sha256: str, decoders: Mapping[int, Decoder]) -> str:
    """sha256 over the encoder's weight hash, each decoder's (level order) and the decoders' kind; the
    "upsample" kind adds nothing, so files written before decoders had kinds keep their id."""
    parts = [encoder_sha256] + [f"{k}:{weights_sha256(decoders[k].state_dict())}" for k in sorted(decoders)]
    kind = decoders_kind(decoders)
    if kind != LEGACY_DECODER_KIND:
        parts.append(f"kind:{kind}")
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


def _check_plain(value: Any, where: str) -> None:
    """AE.pt's config/metrics must load under weights_only: str/int/float/bool/None, lists and dicts."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str | int):
                raise TypeError(f"{where}: key {k!r} must be str or int")
            _check_plain(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    elif not isinstance(value, str | int | float | bool | type(None)):
        raise TypeError(f"{where}: {type(value).__name__} is not a plain value (str/int/float/bool/None)")


def save_autoencoder(
    path: str | Path,
    encoder_info: EncoderInfo,
    decoders: Mapping[int, Decoder],
    config: Mapping[str, Any],
    metrics: Mapping[str, Any],
) -> str:
    """Write AE.pt atomically; returns its ``ae_id``.

    A plain dict: format, version, encoder info, the encoder's state when it is random (rebuilt from the
    seed here and checked against ``encoder_info.sha256``; pretrained weights are found again at load time
    and checked by sha256), decoder state dicts by level, levels, the decoders' kind (one for all),
    config, metrics, ae_id.
    """
    _check_plain(dict(config), "config")
    _check_plain(dict(metrics), "metrics")
    record: dict[str, Any] = {
        "format": AE_FORMAT,
        "version": AE_VERSION,
        "encoder_info": encoder_info.to_dict(),
        "levels": sorted(decoders),
        "decoder_kind": decoders_kind(decoders),
        "decoders": {k: {n: t.detach().cpu().contiguous() for n, t in d.state_dict().items()} for k, d in decoders.items()},
        "config": dict(config),
        "metrics": dict(metrics),
        "ae_id": autoencoder_id(encoder_info.sha256, decoders),
    }  # fmt: skip
    if encoder_info.source == "random":
        state = random_encoder(encoder_info.seed, encoder_info.family).state_dict()
        if weights_sha256(state) != encoder_info.sha256:
            raise ValueError(f"encoder_info says random seed {encoder_info.seed}, but its sha256 does not match")
        record["encoder_state"] = {n: t.contiguous() for n, t in state.items()}
    save_torch_atomic(record, path)
    return record["ae_id"]


def _pretrained_encoder(path: Path, info: EncoderInfo, vgg_weights: Path | None) -> Encoder:
    """The recorded pretrained encoder, from ``vgg_weights``, else the recorded path, else the family's
    default place (:func:`stylegen.vgg.default_weights`); its sha256 and normalisation must match."""
    recorded = Path(info.path) if info.path else None
    candidates = [p for p in (vgg_weights, recorded, default_weights(info.family)) if p is not None and p.exists()]
    if not candidates:
        raise DataError(path, f"its encoder weights {info.path} are not there (nor {info.family}'s default place)")
    encoder = encoder_from_file(candidates[0])
    if weights_sha256(encoder.state_dict()) != info.sha256:
        raise DataError(path, f"encoder weights {candidates[0]} differ from those the decoders were trained with")
    if encoder.normalisation.name != info.normalisation:
        raise DataError(path, f"encoder weights {candidates[0]} expect {encoder.normalisation.name} input "
                        f"normalisation, the decoders were trained with {info.normalisation}")  # fmt: skip
    return encoder


def load_autoencoder(
    path: str | Path, device: torch.device | str = "cpu", vgg_weights: Path | None = None
) -> AutoEncoder:
    """Read AE.pt (see :func:`save_autoencoder`) onto ``device``. A pretrained encoder is loaded from
    ``vgg_weights``, else the recorded path, else its family's default place, and must match the recorded
    sha256 and normalisation, and pools as the decoders' kind needs (:data:`ENCODER_POOLING`). A file
    without ``decoder_kind`` (written before decoders had kinds) holds "upsample" decoders. DataError names
    the file if it is unreadable, of another format/version, of an unknown decoder kind, or inconsistent."""
    path = Path(path)
    record = load_torch_safely(path, what="STM auto-encoder file")
    if not isinstance(record, dict) or record.get("format") != AE_FORMAT:
        raise DataError(path, f"not an STM auto-encoder file (expected format {AE_FORMAT!r})")
    if record.get("version") != AE_VERSION:
        raise DataError(path, f"auto-encoder file version {record.get('version')!r}, this code reads {AE_VERSION}")
    try:
        info = EncoderInfo.from_dict(record["encoder_info"])
        levels, states, ae_id = list(record["levels"]), record["decoders"], str(record["ae_id"])
        config, metrics = dict(record["config"]), dict(record["metrics"])
        kind = check_decoder_kind(record.get("decoder_kind", LEGACY_DECODER_KIND))
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(path, f"auto-encoder file lacks or garbles a field: {e!r}") from None
    if info.source == "random":
        if "encoder_state" not in record:
            raise DataError(path, "random encoder recorded without its weights (encoder_state)")
        encoder = Encoder(info.family, info.normalisation)
        load_state(encoder, record["encoder_state"], path)
        if weights_sha256(encoder.state_dict()) != info.sha256:
            raise DataError(path, "stored encoder weights do not match their recorded sha256")
    else:
        encoder = _pretrained_encoder(path, info, vgg_weights)
    decoders: dict[int, Decoder] = {}
    for level in levels:
        if level not in VGG_LEVELS or level not in states:
            raise DataError(path, f"level {level!r} has no decoder weights or is not a VGG level (1..5)")
        decoder = Decoder(level, info.family, kind)
        try:
            decoder.load_state_dict(states[level])
        except RuntimeError as e:
            raise DataError(path, f"decoder for level {level} does not fit: {e}") from None
        decoders[level] = decoder.requires_grad_(False).eval().to(device)
    if autoencoder_id(info.sha256, decoders) != ae_id:
        raise DataError(path, "weights do not match the recorded ae_id (corrupt or edited file)")
    encoder.pooling = ENCODER_POOLING[kind]
    return AutoEncoder(encoder.to(device), info, decoders, ae_id, config, metrics)
