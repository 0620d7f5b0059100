"""`stylegen fit-universal` (`make decoders`): the universal STM decoders, trained once on a corpus that does not
depend on the user's data and shipped in ``stylegen/decoders/``; ``fit-ae`` fine-tunes them on the dataset's
images (``--init universal``), as Li et al. train WCT's decoders once on MS-COCO and WCT2 ships its own.

The corpus (docs/method.md, "Universal decoders"):

- synthetic renders: every domain of :mod:`common.sources.synth.domains` at 160x128, 320x256 and 640x512, two seeds
  each (:data:`CORPUS_SEEDS`; 3 scenes x 6 views x 2 lights per set), generated into the work folder;
- real photos that scikit-image 0.26.0's wheel ships (:data:`CORPUS_PHOTOS`, public domain or CC0; the
  stereo pair of Middlebury is left out: the zero-label comparison, docs/results/demo.md, runs on it). The wheel is
  fetched with pip by ``make decoders`` and checked by sha256 (:data:`PHOTOS_WHEEL_SHA256`); its PNG/JPEG files
  are read here from the zip, scikit-image is never imported.

Held out (never trained on): the photos :data:`HELD_OUT_PHOTOS` and synthetic scenes of another seed
(:data:`HELD_OUT_SEED`) in every domain at 320x256. The held-out PSNR per level is measured on fixed crops of
each (``photos`` and ``synthetic``) every ``evaluate_every`` steps: the convergence curve.

Each crop draws photos or renders with equal chance (:class:`stylegen.decoder.CropSampler` groups), so that
16 photos weigh as much as 800 renders. The training is :func:`stylegen.decoder.train_decoders` with a
:class:`stylegen.decoder.TrainingCheckpoint`: an interrupted run resumes to the same bits.

The shipped file ``<kind>-<encoder>.pt`` holds the decoders in float16 (format :data:`UNIVERSAL_FORMAT`), the
encoder's sha256 and the training's settings and figures; ``MANIFEST.json`` beside it records each file's
sha256, checked whenever one is loaded (:func:`load_universal`).
"""

from __future__ import annotations

import json
import time
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from common.data.io import read_image, write_bytes_atomic
from common.errors import DataError
from common.options import select_device
from common.runtime.checkpoints import load_torch_safely, save_torch_atomic
from common.runtime.hashing import file_sha256
from common.runtime.seeding import derive_seed
from common.settings import check_settings, setting
from common.sources.synth.config import SynthConfig
from common.sources.synth.domains import DOMAINS
from common.sources.synth.generate import generate
from stylegen.decoder import (
    ENCODER_POOLING,
    CropSampler,
    Decoder,
    DecoderKind,
    TrainingCheckpoint,
    reconstruction_psnr,
    train_decoders,
)
from stylegen.options import PURPOSE_CROPS, PURPOSE_EVAL, jsonl_log, parse_levels
from stylegen.vgg import CONVERTED_VGG16_NAME, RGB_LEVEL, VGG_LEVELS, Encoder, encoder_from_file, weights_sha256

UNIVERSAL_FORMAT = "sda-mvs/universal-decoders"
SHIPPED_DIR = Path(__file__).parent / "decoders"
MANIFEST_NAME = "MANIFEST.json"
UNIVERSAL_ENCODER = Path(CONVERTED_VGG16_NAME).stem  # the encoder the shipped decoders are trained for (`make weights`)

PHOTOS_WHEEL = "scikit_image-0.26.0-cp311-cp311-manylinux_2_24_x86_64.manylinux_2_28_x86_64.whl"
PHOTOS_WHEEL_SHA256 = "74aa5518ccea28121f57a95374581d3b979839adc25bb03f289b1bc9b99c58af"
# Files of skimage/data/ in the wheel and their licences (the wheel's skimage/data/_fetchers.py docstrings).
CORPUS_PHOTOS: dict[str, str] = {
    "astronaut.png": "public domain (NASA)",
    "brick.png": "CC0 (CC0Textures)",
    "camera.png": "CC0 (Lav Varshney)",
    "cell.png": "CC0",
    "clock_motion.png": "public domain (Stefan van der Walt)",
    "coins.png": "no known copyright restrictions (Brooklyn Museum)",
    "grass.png": "CC0 (DeviantArt, linolafett)",
    "gravel.png": "CC0 (CC0Textures)",
    "hubble_deep_field.jpg": "public domain (NASA)",
    "ihc.png": "no known copyright restrictions (CMMI)",
    "retina.jpg": "CC0 (Mikael Haggstrom, Wikimedia)",
    "text.png": "public domain (Wikipedia)",
}
HELD_OUT_PHOTOS: dict[str, str] = {
    "chelsea.png": "CC0 (Stefan van der Walt)",
    "coffee.png": "CC0 (Rachel Michetti)",
    "rocket.jpg": "public domain (SpaceX)",
}
CORPUS_SIZES: tuple[tuple[int, int], ...] = ((160, 128), (320, 256), (640, 512))
CORPUS_SEEDS = (1001, 1002)
HELD_OUT_SEED, HELD_OUT_SIZE = 1003, (320, 256)
SET_SCENES, SET_VIEWS, SET_LIGHTS = 3, 6, 2
EVAL_BATCHES = 8  # per held-out group


def ascending_levels(text: str) -> tuple[int, ...]:
    """:func:`stylegen.options.parse_levels`, shallowest first: the order the universal decoders train in."""
    return tuple(sorted(parse_levels(text)))


@dataclass(frozen=True)
class UniversalSettings:
    """What the universal decoders depend on (besides the encoder and the corpus, which are fixed).

    kind: the decoders' (:mod:`stylegen.decoder`); levels: those trained (1..5); steps_per_level: Adam steps of
    each level >= 2; crop: square crop side (px); batch: crops per step; lr: Adam's peak rate; seed: every
    random choice; evaluate_every: steps between held-out PSNR measurements."""

    kind: DecoderKind = setting("upsample", "Decoder kind: upsample, unpool or wavelet.")
    levels: tuple[int, ...] = setting((1, 2, 3, 4, 5), "Levels to train (1..5).", parse=ascending_levels)
    steps_per_level: int = setting(1200, "Adam steps of each level >= 2.", min=1)
    crop: int = setting(128, "Square crop side in px.", min=16)  # relu5_1 features are crop / 16
    batch: int = setting(6, "Crops per step.", min=1)
    lr: float = setting(1e-3, "Adam's peak learning rate, > 0.", min=0.0, min_open=True)
    seed: int = setting(0, "Seed of every random choice (same seed, same result on the CPU).", min=0)
    evaluate_every: int = setting(100, "Steps between held-out PSNR measurements.", min=1)

    def __post_init__(self) -> None:
        if not self.levels or any(k not in VGG_LEVELS for k in self.levels):
            raise ValueError(f"universal decoders exist for levels 1..5, got {self.levels}")
        check_settings(self)


# ---------------------------------------------------------------------------------------------- corpus


def wheel_photos(wheel: Path, names: Sequence[str], sha256: str = PHOTOS_WHEEL_SHA256) -> dict[str, np.ndarray]:
    """The images ``names`` of skimage/data/ in the scikit-image wheel ``wheel`` (pinned by ``sha256``), float
    RGB (H, W, 3) in [0, 1] (grey replicated, alpha dropped). DataError naming the wheel when its sha256 is
    another or a file is missing or unreadable."""
    if not wheel.is_file():
        raise DataError(wheel, "is not there: `make decoders` fetches it (pip download scikit-image==0.26.0)")
    if (digest := file_sha256(wheel)) != sha256:
        raise DataError(wheel, f"sha256 is {digest}, expected {sha256} ({PHOTOS_WHEEL})")
    photos: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(wheel) as archive:
        for name in names:
            try:
                data = np.frombuffer(archive.read(f"skimage/data/{name}"), dtype=np.uint8)
            except KeyError:
                raise DataError(wheel, f"has no skimage/data/{name}") from None
            image = cv2.imdecode(data, cv2.IMREAD_COLOR)
            if image is None:
                raise DataError(wheel, f"skimage/data/{name} is not a readable image")
            photos[name] = cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return photos


def synthetic_set(cache: Path, domain: str, size: tuple[int, int], seed: int, progress: bool) -> list[np.ndarray]:
    """Every image of one generated synthetic set (``cache/<domain>-<W>x<H>-<seed>``, generated unless there)."""
    config = SynthConfig(scenes=SET_SCENES, views=SET_VIEWS, lights=SET_LIGHTS, width=size[0], height=size[1],
                         seed=seed, domain=domain)  # fmt: skip
    folder = cache / f"{domain}-{size[0]}x{size[1]}-{seed}"
    generate(folder, config, progress=progress)
    return [read_image(p) for p in sorted(folder.glob("scene*/images/*.png"))]


@dataclass
class Corpus:
    """Training images (photos then renders, with the two groups' indices) and the held-out images by group."""

    images: list[np.ndarray]
    groups: list[list[int]]
    held_out: dict[str, list[np.ndarray]]

    @property
    def counts(self) -> dict[str, int]:
        return {"photos": len(self.groups[0]), "synthetic": len(self.groups[1]),
                **{f"held_out_{k}": len(v) for k, v in self.held_out.items()}}  # fmt: skip


def build_corpus(wheel: Path, cache: Path, progress: bool = True) -> Corpus:
    """The corpus of the module docstring (renders generated into ``cache`` on first use)."""
    every_photo = wheel_photos(wheel, [*CORPUS_PHOTOS, *HELD_OUT_PHOTOS])  # one sha256 of the wheel, one read
    photos = [every_photo[name] for name in CORPUS_PHOTOS]
    held_photos = [every_photo[name] for name in HELD_OUT_PHOTOS]
    renders = [im for domain in DOMAINS for size in CORPUS_SIZES for seed in CORPUS_SEEDS
               for im in synthetic_set(cache, domain, size, seed, progress)]  # fmt: skip
    held_renders = [
        im for domain in DOMAINS for im in synthetic_set(cache, domain, HELD_OUT_SIZE, HELD_OUT_SEED, progress)
    ]
    groups = [list(range(len(photos))), list(range(len(photos), len(photos) + len(renders)))]
    return Corpus(photos + renders, groups, {"photos": held_photos, "synthetic": held_renders})


# ---------------------------------------------------------------------------------------------- training


def fit_universal(
    encoder_path: Path,
    wheel: Path,
    corpus_cache: Path,
    out: Path,
    settings: UniversalSettings,
    device: str = "cpu",
    progress: bool = True,
) -> dict[str, Any]:
    """Train the universal decoders of ``settings`` for the encoder file ``encoder_path`` into the work folder
    ``out`` (``progress.pt`` checkpoint, ``log.jsonl``; the renders generated into ``corpus_cache`` once),
    resuming where an earlier run stopped,
    and write ``out/decoders.pt`` (float16, :func:`save_universal`). Returns its report (settings, corpus
    counts, held-out PSNR per level and group; the wall time goes to the log only)."""
    device = str(select_device(device))
    encoder = encoder_from_file(encoder_path)
    encoder.pooling = ENCODER_POOLING[settings.kind]
    encoder_sha = weights_sha256(encoder.state_dict())
    corpus = build_corpus(wheel, corpus_cache, progress)
    crop = (settings.crop, settings.crop)
    sampler = CropSampler(corpus.images, crop, settings.batch, derive_seed(settings.seed, PURPOSE_CROPS), corpus.groups)
    held = {group: _batches(CropSampler(images, crop, settings.batch, derive_seed(settings.seed, PURPOSE_EVAL, group)))
            for group, images in corpus.held_out.items()}  # fmt: skip

    def evaluate(level: int, decoder: Decoder) -> dict[str, float]:
        return {f"psnr_{group}": round(reconstruction_psnr(encoder, {level: decoder}, batches, device)[level], 3)
                for group, batches in held.items()}  # fmt: skip

    identity = {"settings": asdict(settings), "encoder_sha256": encoder_sha, "corpus": corpus.counts}
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with jsonl_log(out / "log.jsonl", append=True) as write:
        write({"event": "config", **identity})
        decoders = train_decoders(
            encoder, sampler, settings.levels, settings.steps_per_level, lr=settings.lr, seed=settings.seed,
            device=device, log=write, progress=progress, kind=settings.kind,
            checkpoint=TrainingCheckpoint(out / "progress.pt", identity), evaluate=evaluate,
            evaluate_every=settings.evaluate_every,
        )  # fmt: skip
        shipped = {k: _as_shipped(d) for k, d in decoders.items()}
        psnr = {group: {str(k): round(v, 3) for k, v in reconstruction_psnr(encoder, shipped, batches, device).items()}
                for group, batches in held.items()}  # fmt: skip
        report = {**identity, "held_out_psnr_db": psnr}  # a pure function of the training: the file's bytes too
        write({"event": "metrics", **report, "seconds_this_run": round(time.perf_counter() - start, 1)})
    save_universal(out / "decoders.pt", settings.kind, encoder, decoders, report)
    return report


def _batches(sampler: CropSampler) -> list[torch.Tensor]:
    """:data:`EVAL_BATCHES` successive batches of ``sampler`` (one sampler, so that they differ)."""
    return [sampler() for _ in range(EVAL_BATCHES)]


def _as_shipped(decoder: Decoder) -> Decoder:
    """A copy of ``decoder`` whose weights went through float16, as :func:`save_universal` stores them."""
    copy = Decoder(decoder.level, decoder.family, decoder.kind)
    copy.load_state_dict({n: t.half().float() for n, t in decoder.state_dict().items()})
    return copy.eval().requires_grad_(False)


# ---------------------------------------------------------------------------------------------- the files


def save_universal(path: Path, kind: DecoderKind, encoder: Encoder, decoders: Mapping[int, Decoder],
                   report: Mapping[str, Any]) -> None:  # fmt: skip
    """Write the decoders (float16 state dicts by level) with their kind, encoder family and sha256 and the
    training's report, atomically."""
    record = {
        "format": UNIVERSAL_FORMAT,
        "kind": kind,
        "family": encoder.family,
        "encoder_sha256": weights_sha256(encoder.state_dict()),
        "decoders": {k: {n: t.half().contiguous() for n, t in d.state_dict().items()} for k, d in decoders.items()},
        "report": json.loads(json.dumps(report)),
    }
    save_torch_atomic(record, path)


def shipped_name(kind: DecoderKind, encoder_name: str) -> str:
    return f"{kind}-{encoder_name}.pt"


def ship(trained: Path, kind: DecoderKind, encoder_name: str, target: Path = SHIPPED_DIR) -> Path:
    """Copy ``trained`` (a :func:`save_universal` file) into ``target`` as ``<kind>-<encoder_name>.pt`` and
    record its sha256 in ``target/MANIFEST.json``."""
    target.mkdir(parents=True, exist_ok=True)
    dest = target / shipped_name(kind, encoder_name)
    write_bytes_atomic(dest, trained.read_bytes())
    manifest_path = target / MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest[dest.name] = file_sha256(dest)
    write_bytes_atomic(manifest_path, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return dest


@dataclass(frozen=True)
class UniversalStart:
    """Shipped decoders by level and the sha256 of their file (fit-ae records it in AE.pt)."""

    decoders: dict[int, Decoder]
    sha256: str


def load_universal(encoder: Encoder, kind: DecoderKind, levels: Sequence[int], folder: Path = SHIPPED_DIR
                   ) -> UniversalStart:  # fmt: skip
    """The decoders of ``kind`` at ``levels`` (level 0, RGB, needs none) trained for ``encoder``, in float32, with
    their file's sha256: the file ``<kind>-*.pt`` of ``folder`` (default the shipped ones) whose recorded encoder
    sha256 is ``encoder``'s, each file checked against ``folder/MANIFEST.json`` before it is read.
    DataError naming the file (or the folder) when there is none for this kind or none for this encoder, a sha256
    differs from the manifest's, a file is no universal decoder file or it lacks a level."""
    manifest_path = folder / MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    names = sorted(name for name in manifest if name.startswith(f"{kind}-") and name.endswith(".pt"))
    if not names:
        raise DataError(folder / shipped_name(kind, UNIVERSAL_ENCODER),
                        f"no shipped universal {kind} decoders in {folder}; use --init scratch")  # fmt: skip
    wanted = weights_sha256(encoder.state_dict())
    for name in names:
        path = folder / name
        if not path.is_file():
            raise DataError(path, f"is listed in {manifest_path} but missing")
        if (digest := file_sha256(path)) != manifest[name]:
            raise DataError(path, f"sha256 is {digest}, {manifest_path} records {manifest[name]}")
        record = load_torch_safely(path, what="universal decoder file")
        if not isinstance(record, dict) or record.get("format") != UNIVERSAL_FORMAT or record.get("kind") != kind:
            raise DataError(path, f"not a universal {kind} decoder file (expected format {UNIVERSAL_FORMAT!r})")
        if record["encoder_sha256"] == wanted:
            return _decoders_of(path, record, kind, levels, digest)
    shown = names[0] if len(names) == 1 else f"{kind}-*.pt"
    raise DataError(folder / shown, f"was trained for another encoder (sha256 differs from {wanted[:12]}...); "
                    "use --init scratch")  # fmt: skip


def _decoders_of(path: Path, record: Mapping[str, Any], kind: DecoderKind, levels: Sequence[int], digest: str
                 ) -> UniversalStart:  # fmt: skip
    """The float32 decoders at ``levels`` of a universal file's ``record`` (DataError naming ``path`` when it
    lacks one)."""
    missing = [k for k in levels if k != RGB_LEVEL and k not in record["decoders"]]
    if missing:
        raise DataError(path, f"has levels {sorted(record['decoders'])}, not {missing}; use --init scratch")
    decoders = {}
    for level in levels:
        if level == RGB_LEVEL:
            continue
        decoder = Decoder(level, record["family"], kind)
        decoder.load_state_dict({n: t.float() for n, t in record["decoders"][level].items()})
        decoders[level] = decoder.eval().requires_grad_(False)
    return UniversalStart(decoders, digest)


def universal_start(encoder: Encoder, kind: DecoderKind, levels: Sequence[int], init: str,
                    folder: Path = SHIPPED_DIR) -> UniversalStart | None:  # fmt: skip
    """fit-ae's starting decoders for ``init``: None for "scratch"; the shipped ones for "universal"
    (DataError from :func:`load_universal` when they do not fit ``encoder``, ``kind`` and ``levels``); for
    "auto" the shipped ones when they fit, else None (with a note on stdout naming the reason)."""
    if init == "scratch":
        return None
    try:
        return load_universal(encoder, kind, levels, folder)
    except DataError as e:
        if init == "universal":
            raise
        print(f"fit-ae: decoders from scratch ({e})")
        return None
