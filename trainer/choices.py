"""The enum-like settings of the trainer's commands, as ``Literal`` types in a module light enough for --help (the
CLI annotates its options with them; typer lists and checks the values, :func:`common.options.check_choice`
checks them elsewhere)."""

from __future__ import annotations

from typing import Literal

LabelMode = Literal["split", "none", "all"]  # trainer fit --labels
AmpMode = Literal["none", "bf16", "fp16"]  # mixed precision (bf16 on CUDA or the CPU, fp16 on CUDA only)
PassBatching = Literal["auto", "batched", "sequential"]  # trainer fit --pass-batching (trainer.objective)
CostVolume = Literal["auto", "eager", "cpu-kernel"]  # the variance cost volume's backend (trainer.cpu_kernels)
SupKind = Literal["smooth_l1", "l2"]  # the supervised depth loss (trainer.losses)
StyleImages = Literal["shards", "unstyled", "jitter"]  # what L_style's images are (trainer fit --style-images)
FusionMethod = Literal["normal", "dynamic"]  # trainer.fusion
FusePreset = Literal["casmvsnet", "mvsnet", "dynamic"]  # the keys of trainer.fusion.PRESETS
EvalProtocol = Literal["auto", "dtu", "tnt"]  # trainer evaluate --protocol
Background = Literal["white", "black"]  # trainer.pictures
