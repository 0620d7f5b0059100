"""What `make evidence` runs: the benchmark's datasets, the rows of each table (a `trainer fit` flag set each)
and the scale (image size, steps, global batch) a profile runs them at.

Datasets are named by role: ``source`` and ``target`` (the UDA table: train on the source, test on the target
domain) and ``ssl`` (the SSL table and the sweep: one mixed-domain dataset). At the demo scale they are built
by ``common.sources.synth`` with fixed seeds (:data:`SYNTH_DATASETS`), and every run is tested on all 8 scenes of a
held-out dataset of its test role's domain (:data:`SYNTH_TEST_DATASETS`); at paper scale the user names the
datasets and the runs are tested on their test list.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

DatasetRole = Literal["source", "target", "ssl"]
ShardKind = Literal["uda", "uda_rgb", "split", "split_rgb", "all"]
SplitMode = Literal["scenes", "views"]


@dataclass(frozen=True)
class SynthDataset:
    """One generated dataset: ``python -m common.sources.synth --profile demo --domain DOMAIN --seed SEED`` (8 scenes x
    16 views x 3 lights at 160x128; lists: 6 train, 1 val, 1 test scene)."""

    domain: str
    seed: int


# Different seeds give different scenes (the geometry is drawn from the same distribution in every domain).
SYNTH_DATASETS: dict[DatasetRole, SynthDataset] = {
    "source": SynthDataset("studio", 101),
    "target": SynthDataset("dusk", 102),
    "ssl": SynthDataset("mixed", 103),
}
# The test sets of the demo scale: per test role, a dataset of the same domain with other scenes, tested on all
# 8 (its lists are not used). Not the training dataset's one test scene, which made a run's figure that
# scene's (docs/method.md, "Evaluation protocol").
SYNTH_TEST_DATASETS: dict[DatasetRole, SynthDataset] = {
    "target": SynthDataset("dusk", 202),
    "ssl": SynthDataset("mixed", 203),
}
TEST_ALL_SCENES = "all"


@dataclass(frozen=True)
class SplitSpec:
    """A `trainer split` of the ssl dataset: ``ratio`` labeled, ``mode`` scenes (-S) or views (-V)."""

    mode: SplitMode
    ratio: float

    @property
    def name(self) -> str:
        """File stem of the split and its shards: ``views10``, ``scenes5``..."""
        return f"{self.mode}{round(self.ratio * 100)}"


@dataclass(frozen=True)
class Row:
    """One row of a table: what `trainer fit` trains on and with which terms.

    ``shards``: uda = the source rendered with the target's styles (render --labels all --style-data TARGET);
    uda_rgb = the same with ``--levels rgb`` (WCT on the pixels' colours, no auto-encoder: the floor every
    STM configuration must beat); split = the split's labeled units with
    its unlabeled units' styles; split_rgb = the same with ``--levels rgb``; all = every ssl sample with styles
    of the ssl dataset itself (the 100% point with L_style). ``style_images``: trainer fit's --style-images,
    a control that gives L_style other images than shards (unstyled copies, photometric jitter). ``fit_args``:
    further trainer fit flags (a diagnostic row's loss weight)."""

    name: str
    label: str
    data: DatasetRole
    test: DatasetRole
    labels: Literal["split", "none", "all"]
    terms: str
    unlabeled: DatasetRole | None = None
    split: SplitSpec | None = None
    shards: ShardKind | None = None
    style_images: Literal["unstyled", "jitter"] | None = None
    fit_args: tuple[str, ...] = ()

    @property
    def has_style(self) -> bool:
        return "style" in self.terms.split(",")


SEMI = "sup,photo,consis"
S10, V10 = SplitSpec("scenes", 0.1), SplitSpec("views", 0.1)
SWEEP_PERCENTS = (5, 10, 20, 50, 100)


def _sweep_row(percent: int) -> Row:
    if percent == 100:
        return Row("sda_100", "100% SDA-MVS", "ssl", "ssl", "all", "sup,style", shards="all")
    if percent == 10:
        return ROWS_BY_NAME["sda_10v"]
    spec = SplitSpec("views", percent / 100)
    return Row(
        f"sda_{percent}v", f"{percent}%-V SDA-MVS", "ssl", "ssl", "split", SEMI + ",style", split=spec, shards="split"
    )


_TABLE_ROWS = {
    "uda": (
        Row("source_only", "Source only", "source", "target", "all", "sup"),
        Row("pi_like", "Pi-like", "source", "target", "all", SEMI, unlabeled="target"),
        Row("pi_model", "Pi-model", "source", "target", "all", "sup,pi", unlabeled="target"),  # paper Eq. 1
        Row("sda_uda", "SDA-MVS", "source", "target", "all", SEMI + ",style", unlabeled="target", shards="uda"),
        Row(
            "sda_uda_rgb",
            "SDA-MVS, RGB-WCT styles",
            "source",
            "target",
            "all",
            SEMI + ",style",
            unlabeled="target",
            shards="uda_rgb",
        ),
        Row("target_oracle", "Target oracle", "target", "target", "all", "sup"),
    ),
    "ssl": (
        Row("photo0", "Photo only, 0%", "ssl", "ssl", "none", "photo"),
        Row("consis_10s", "10%-S consis", "ssl", "ssl", "split", SEMI, split=S10),
        Row("sda_10s", "10%-S SDA-MVS", "ssl", "ssl", "split", SEMI + ",style", split=S10, shards="split"),
        Row("consis_10v", "10%-V consis", "ssl", "ssl", "split", SEMI, split=V10),
        Row("sda_10v", "10%-V SDA-MVS", "ssl", "ssl", "split", SEMI + ",style", split=V10, shards="split"),
        Row("sup100", "100% supervised", "ssl", "ssl", "all", "sup"),
        # Controls of what the style adds (10%-V, the same seeds, split and steps as sda_10v): L_style on
        # the labeled images themselves (a second L_sup), on RGB-WCT styles, on photometric jitter; and
        # the semi-supervised row without L_consis.
        Row("ctl_unstyled_10v", "10%-V L_style on unstyled copies", "ssl", "ssl", "split", SEMI + ",style",
            split=V10, style_images="unstyled"),
        Row("ctl_rgb_10v", "10%-V L_style on RGB-WCT styles", "ssl", "ssl", "split", SEMI + ",style", split=V10,
            shards="split_rgb"),
        Row("ctl_jitter_10v", "10%-V L_style on photometric jitter", "ssl", "ssl", "split", SEMI + ",style",
            split=V10, style_images="jitter"),
        Row("sup_photo_10v", "10%-V sup + photo, no consis", "ssl", "ssl", "split", "sup,photo", split=V10),
        # A diagnostic of the loss balance: L_sup (scene units) starts ~500x L_photo; weighted 0.01 it is a few
        # times L_photo. One value, to tell whether the balance is why the consis rows trail photo only.
        Row("consis_10v_sup001", "10%-V consis, L_sup x 0.01", "ssl", "ssl", "split", SEMI, split=V10,
            fit_args=("--sup-weight", "0.01")),
    ),
}  # fmt: skip
ROWS_BY_NAME = {row.name: row for rows in _TABLE_ROWS.values() for row in rows}
TABLES: dict[str, tuple[Row, ...]] = {**_TABLE_ROWS, "sweep": tuple(_sweep_row(p) for p in SWEEP_PERCENTS)}
TABLE_TITLES = {
    "uda": "UDA: source (studio) -> target (dusk), tested on the target",
    "ssl": "SSL: mixed-domain dataset",
    "sweep": "Label-percentage sweep (SDA-MVS, views split)",
}

# SDA-MVS minus the rows it is compared with, per seed: (SDA-MVS row, other row): its row without L_style and, in
# the UDA table, the paper's Pi-model baseline (L_sup + L_pi, Eq. 1, on the same data).
PAIRS: dict[str, tuple[tuple[str, str], ...]] = {
    "uda": (("sda_uda", "pi_like"), ("sda_uda_rgb", "pi_like"), ("sda_uda", "pi_model")),
    "ssl": (
        ("sda_10s", "consis_10s"),
        ("sda_10v", "consis_10v"),
        ("sda_10v", "ctl_unstyled_10v"),
        ("sda_10v", "ctl_rgb_10v"),
        ("sda_10v", "ctl_jitter_10v"),
        ("consis_10v", "sup_photo_10v"),
        ("consis_10v_sup001", "consis_10v"),
    ),
    "sweep": (),
}
WITHOUT_STYLE = "SDA-MVS minus its row without L_style"
PAIRS_TEXT = {
    "uda": WITHOUT_STYLE + " (Pi-like) and minus the Pi-model",
    "ssl": WITHOUT_STYLE + ", minus its controls (L_style on other images), and consis minus its row without L_consis",
    "sweep": WITHOUT_STYLE,
}


def sweep_percent(row: Row) -> int:
    """The label percentage of a sweep row (100 for --labels all)."""
    return 100 if row.split is None else round(row.split.ratio * 100)


@dataclass(frozen=True)
class Scale:
    """How big each run is. ``None`` keeps the profile's value (size: fit's, render's and predict's size;
    steps: fit's --max-steps, else the profile's epochs). ``accumulate``: micro-batches per optimizer step."""

    size: tuple[int, int] | None
    steps: int | None
    accumulate: int = 1


# demo: 96x64 (the 160x128 data shrunk), 150 steps per run: sized so that both tables over 3 seeds, with each
# seed's style artefacts and the 8 test scenes, fit the 90 min budget on a 2-core machine with two runs at once
# (JOBS=2); why not more steps: docs/method.md, "Evaluation protocol"; the wall times: docs/results/speed.md.
# Paper-scale profiles keep their own size and epochs and train one process at the paper's global batch of 8
# (8 GPUs x batch 1): --accumulate 8, what their [fit] global_batch = 8 makes it on one process (trainer fit
# refuses the two when they disagree).
DEMO_SCALE = Scale((96, 64), 150)
PAPER_SCALE = Scale(None, None, accumulate=8)


def scale_for(profile: str, size: tuple[int, int] | None = None, steps: int | None = None) -> Scale:
    """The profile's scale, with ``size`` / ``steps`` given on the command line winning."""
    base = DEMO_SCALE if profile == "demo" else PAPER_SCALE
    return Scale(size or base.size, steps or base.steps, base.accumulate)
