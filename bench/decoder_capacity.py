"""What a level-2 decoder of VGG16-HED can reconstruct at best (`make decoder-capacity`): why the trained
decoders stop near 22 dB at relu2_1 (docs/method.md#universal-decoders).

    python -m bench.decoder_capacity --photos WHEEL [--corpus work/decoders/corpus] [--batches 8]
        [--tail-steps 2000] [--vgg-weights FILE]... [--table docs/results/decoder-capacity.md]

Every map but the trained tail is a least-squares 3x3 convolution (:func:`stylegen.decoder.least_squares_conv`) fit on ``--batches``
batches of the universal decoders' training corpus (:func:`stylegen.universal.build_corpus`, 6 crops of 128 px
a batch, seeded) and measured on held-out crops of its held-out photos and scenes (two batches each):

- relu1_1 -> RGB: the level-1 decoder's closed-form output conv;
- relu1_2 -> RGB: a linear read-out of the map the pool entering block 2 takes (exact for a wavelet decoder,
  which gets that map's Haar bands from the content, once its LL band is right);
- relu2_1 -> LL: conv2_1 + ReLU inverted by a linear map (+ ReLU): the relative error of the LL estimate;
- relu2_1 -> LL, the content's bands, inverse Haar, then the relu1_2 read-out: a closed-form wavelet level-2
  decoder, and its PSNR beside the shipped trained decoders' (upsample, wavelet) on the same crops (for the
  encoder they were trained for, VGG16-HED);
- the mirror tail trained (:func:`train_tail`): what a wavelet level-2 decoder makes of the exact relu1_2 (the
  map WCT2's default ``cat5`` unpooling hands its decoder), through the same layers it has after its inverse Haar,
  trained by Adam rather than fit linearly; and the same tail after the linear LL estimate
  (:func:`wavelet_decoder`). Which of the two steps loses the detail: conv1_2's ReLU or relu2_1.

``--vgg-weights`` (repeatable; default the converted VGG16-HED of `make weights`) measures other VGG16 files too,
for instance the ImageNet VGG16 of `make weights-imagenet`: whether HED's edge fine-tuning is what loses the detail.

PSNR in dB (peak 1) of the clamped reconstruction; relative error = MSE / mean square of the target.
"""

from __future__ import annotations

import argparse
import copy
import math
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from common.data.io import write_text_atomic
from common.errors import DataError
from common.runtime.seeding import derive_seed
from stylegen.decoder import (
    ENCODER_POOLING,
    CropSampler,
    Decoder,
    DecoderKind,
    least_squares_conv,
    reconstruction_psnr,
    warmup_cosine,
)
from stylegen.universal import PHOTOS_WHEEL, PURPOSE_CROPS, PURPOSE_EVAL, build_corpus, load_universal
from stylegen.vgg import Encoder, converted_vgg16_path, encoder_from_file
from stylegen.wavelet import haar_pool, haar_unpool

CROP, BATCH, HELD_BATCHES = 128, 6, 2
TAIL_STEPS, TAIL_LR = 2000, 1e-4  # the tail's Adam: at 1e-3 it leaves its least-squares start for worse (14 dB)


def first_block(encoder: Encoder, image: torch.Tensor) -> dict[str, torch.Tensor]:
    """relu1_1, relu1_2, its Haar LL and bands, and relu2_1 = ReLU(conv2_1(LL)) of ``image`` (B, 3, H, W)."""
    relu11 = encoder.block(image, 1)
    relu12 = encoder.features[3](encoder.features[2](relu11))  # conv1_2, ReLU (VGG16 and VGG19 alike)
    ll, bands = haar_pool(relu12)
    relu21 = encoder.features[6](encoder.features[5](ll))  # conv2_1, ReLU
    return {"relu1_1": relu11, "relu1_2": relu12, "ll": ll, "bands": bands, "relu2_1": relu21}


def _fit(cin: int, cout: int, pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> nn.Conv2d:
    conv = nn.Conv2d(cin, cout, 3, padding=1)
    least_squares_conv(conv, pairs)
    return conv


def train_tail(
    encoder: Encoder,
    batches: Callable[[], torch.Tensor],
    start: nn.Conv2d,
    mid_start: nn.Conv2d,
    steps: int,
    lr: float = TAIL_LR,
) -> nn.Sequential:
    """The mirror tail of a level-2 decoder (a 64 -> 64 conv mirroring conv1_2, ReLU, the 64 -> 3 output conv)
    fed the exact relu1_2 of each image of ``batches()`` (B, 3, H, W) and trained on the pixel MSE: ``steps``
    Adam steps at ``lr`` (warm-up and cosine, :func:`stylegen.decoder.warmup_cosine`; gradient norm clipped at 1),
    starting from copies of ``mid_start`` (relu1_2 -> relu1_1) and ``start`` (relu1_1 -> RGB). In eval mode."""
    tail = nn.Sequential(copy.deepcopy(mid_start), nn.ReLU(), copy.deepcopy(start))
    optimiser = torch.optim.Adam(tail.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, warmup_cosine(steps))
    for _ in range(steps):
        image = batches()
        with torch.no_grad():
            relu12 = first_block(encoder, image)["relu1_2"]
        loss = F.mse_loss(tail(relu12), image)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(tail.parameters(), 1.0)
        optimiser.step()
        schedule.step()
    return tail.eval().requires_grad_(False)


def wavelet_decoder(family: str, to_ll: nn.Conv2d, tail: nn.Sequential) -> Decoder:
    """The level-2 wavelet :class:`stylegen.decoder.Decoder` of these parts: stage 2's first conv ``to_ll``
    (relu2_1 -> LL, then ReLU and the inverse Haar with the content's bands), its mirror of conv1_2 ``tail[0]``
    and the output conv ``tail[2]``."""
    decoder = Decoder(2, family, "wavelet")  # type: ignore[arg-type]
    decoder.stages["2"].first.load_state_dict(to_ll.state_dict())
    decoder.stages["2"].rest[0].load_state_dict(tail[0].state_dict())
    decoder.output_conv.load_state_dict(tail[2].state_dict())
    return decoder.eval().requires_grad_(False)


def _psnr(mse: float) -> float:
    return 10.0 * math.log10(1.0 / max(mse, 1e-20))


@torch.no_grad()
def measure(weights: Path, photos: Path, corpus_cache: Path, batches: int, tail_steps: int = TAIL_STEPS
            ) -> dict[str, dict[str, float | None]]:  # fmt: skip
    """The probes of the module docstring for the VGG file ``weights`` on the corpus of the scikit-image wheel
    ``photos`` and the renders in ``corpus_cache`` (generated there when missing): {held-out group: {probe: PSNR
    dB or relative error}}; the shipped decoders' rows are None for an encoder they were not trained for. The
    tail trains ``tail_steps`` steps on the crops that follow the least-squares fits' ``batches``."""
    encoder = encoder_from_file(weights)
    encoder.pooling = "haar"  # the LL band is the window mean: relu2_1 as the wavelet decoders see it
    corpus = build_corpus(photos, corpus_cache, progress=False)
    sampler = CropSampler(corpus.images, (CROP, CROP), BATCH, derive_seed(0, PURPOSE_CROPS, "capacity"), corpus.groups)
    train = [first_block(encoder, image) | {"image": image} for image in (sampler() for _ in range(batches))]
    to_rgb_1 = _fit(64, 3, [(t["relu1_1"], t["image"]) for t in train])
    to_rgb_2 = _fit(64, 3, [(t["relu1_2"], t["image"]) for t in train])
    to_ll = _fit(128, 64, [(t["relu2_1"], t["ll"]) for t in train])
    to_relu11 = _fit(64, 64, [(t["relu1_2"], t["relu1_1"]) for t in train])
    with torch.enable_grad():
        tail = train_tail(encoder, sampler, to_rgb_1, to_relu11, tail_steps)
    trained = wavelet_decoder(encoder.family, to_ll, tail)
    shipped = {kind: _shipped(encoder, kind) for kind in ("upsample", "wavelet")}
    results: dict[str, dict[str, float | None]] = {}
    for group, images in corpus.held_out.items():
        held = CropSampler(images, (CROP, CROP), BATCH, derive_seed(0, PURPOSE_EVAL, "capacity", group))
        batches_held = [held() for _ in range(HELD_BATCHES)]
        sums = dict.fromkeys(("relu1_1", "relu1_2", "ll", "closed", "tail"), 0.0)
        for image in batches_held:
            f = first_block(encoder, image)
            estimate = F.relu(to_ll(f["relu2_1"]))

            def mse(x: torch.Tensor, image: torch.Tensor = image) -> float:
                return float((x.clamp(0, 1) - image).square().mean())

            sums["relu1_1"] += mse(to_rgb_1(f["relu1_1"]))
            sums["relu1_2"] += mse(to_rgb_2(f["relu1_2"]))
            sums["ll"] += float((estimate - f["ll"]).square().mean() / f["ll"].square().mean())
            sums["closed"] += mse(to_rgb_2(haar_unpool(estimate, f["bands"], (image.shape[-2], image.shape[-1]))))
            sums["tail"] += mse(tail(f["relu1_2"]))
        results[group] = {k: v / HELD_BATCHES if k == "ll" else _psnr(v / HELD_BATCHES) for k, v in sums.items()}
        results[group]["tail_closed"] = reconstruction_psnr(encoder, {2: trained}, batches_held, "cpu")[2]
        for kind, decoder in shipped.items():
            encoder.pooling = ENCODER_POOLING[kind]
            results[group][kind] = (
                None if decoder is None else reconstruction_psnr(encoder, {2: decoder}, batches_held, "cpu")[2]
            )
        encoder.pooling = "haar"
    return results


def _shipped(encoder: Encoder, kind: DecoderKind) -> Decoder | None:
    """The shipped universal level-2 decoder of ``kind`` when it was trained for ``encoder``, else None."""
    try:
        return load_universal(encoder, kind, [2]).decoders[2]
    except DataError:
        return None


def page(results: dict[str, dict[str, dict[str, float | None]]], batches: int, tail_steps: int = TAIL_STEPS) -> str:
    """The markdown page of :func:`measure`'s figures, by encoder file name."""
    rows = [
        ("relu1_1 -> RGB, linear (the level-1 decoder's output conv)", "relu1_1", "dB"),
        ("relu1_2 -> RGB, linear (the exact pre-pool map read out)", "relu1_2", "dB"),
        ("relu2_1 -> LL of relu1_2, linear + ReLU: relative error", "ll", ""),
        ("closed-form wavelet level 2: LL estimate + content bands -> relu1_2 read-out", "closed", "dB"),
        (
            f"relu1_2 -> RGB, the mirror tail (conv1_2's mirror, ReLU, output conv) trained {tail_steps} steps",
            "tail",
            "dB",
        ),
        ("wavelet level 2: LL estimate + content bands -> that trained tail", "tail_closed", "dB"),
        ("shipped universal upsample decoder, level 2", "upsample", "dB"),
        ("shipped universal wavelet decoder, level 2", "wavelet", "dB"),
    ]
    columns = [(name, group) for name, by_group in results.items() for group in by_group]
    lines = [
        "# Level-2 decoder capacity (generated by `make decoder-capacity`: `python -m bench.decoder_capacity`)",
        "",
        f"Least-squares 3x3 convolutions fit on {batches} batches of {BATCH} crops ({CROP} px) of the universal "
        f"decoders' corpus; the mirror tail then trained by Adam (lr {TAIL_LR:g}, warm-up and cosine) on the pixel "
        f"MSE of the {tail_steps} batches that follow, from its least-squares start; measured on held-out crops. "
        "PSNR in dB (peak 1); the LL row is MSE over the mean square of LL.",
        "",
        "| map | " + " | ".join(f"{name}, held-out {group}" for name, group in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    for label, key, unit in rows:
        values = [results[name][group][key] for name, group in columns]
        cells = ["n/a" if v is None else f"{v:.3f}" if unit == "" else f"{v:.2f}" for v in values]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--photos", type=Path, required=True, help=f"The scikit-image wheel ({PHOTOS_WHEEL}).")
    parser.add_argument("--corpus", type=Path, default=Path("work/decoders/corpus"), help="The renders' cache.")
    parser.add_argument("--vgg-weights", type=Path, action="append", help="VGG16 files (default: VGG16-HED).")
    parser.add_argument("--batches", type=int, default=8, help="Training batches of the least-squares fits.")
    parser.add_argument("--tail-steps", type=int, default=TAIL_STEPS, help="Adam steps of the trained mirror tail.")
    parser.add_argument("--table", type=Path, default=Path("docs/results/decoder-capacity.md"), help="Page written.")
    args = parser.parse_args()
    files = args.vgg_weights or [converted_vgg16_path()]
    if args.tail_steps < 0:
        parser.error(f"--tail-steps must be >= 0, not {args.tail_steps}")
    results = {path.name: measure(path, args.photos, args.corpus, args.batches, args.tail_steps) for path in files}
    text = page(results, args.batches, args.tail_steps)
    write_text_atomic(args.table, text)
    print(text, end="")


if __name__ == "__main__":
    main()
