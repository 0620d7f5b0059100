"""The stage chains, declared once: each stage's command line (:class:`Commands`) and the chains of `make all`,
`make all LABELED=synthetic`, `make ablation`, `make alpha-sweep`, `make gpm-forms`, `make level-sets` and
`make stm-shapes` built from them (:func:`ordinary`, :func:`zero_label`, :func:`ablation`, :func:`alpha_sweep`,
:func:`gpm_forms`, :func:`level_sets`, :func:`stm_shapes`), as ordered :class:`~pipeline.ledger.Step` lists.
`make evidence` (:mod:`evidence.runs`) builds its steps from the same :class:`Commands`.

Every step is a ``python -m MODULE`` subprocess (stylegen.cli, trainer.cli, common.sources.*): the package
imports neither stylegen nor trainer. Each stage gets ``--profile`` and paths; its settings come from the
profile's table (common/profiles/PROFILE.toml), and the ``*_args`` of :class:`Inputs` are appended to the
commands they name (the Makefile's AE_ARGS, SPN_ARGS, FIT_ARGS, FUSE_ARGS, EVAL_ARGS, SYNTH_ARGS).

Layout under WORK::

    steps.json, logs/NAME.log       the ledger (pipeline.ledger) and each step's output
    split.json                      trainer split (labeled data)
    ae.pt, spn.pt, sparse/          the STM, the GPM and COLMAP's sparse points
    shards/                         stylegen render (shards/manifest.json marks it done)
    run/ pred/ metrics.json         trainer fit, predict + fuse (pred/SCENE.ply), evaluate
    metrics.md                      the table trainer evaluate printed
    size.txt, synthetic/            zero labels: the photos' fitting size, the generated labeled source
    ablation/ROW/{run,pred,metrics.json,metrics.md}   make ablation's rows
    alpha-A/                        make alpha-sweep's render at style strength A
    gpm/FORM-S/{spn.pt,shards/}     make gpm-forms: fit-spn --form FORM --seed S and its render
    levels/L/{spn.pt,shards/}       make level-sets: fit-spn and render of the STM level set L (e.g. 3-2-1)
    shapes/K/ae.pt, shapes/K-S-R/{spn.pt,shards/}   make stm-shapes: fit-ae --decoder K; fit-spn --shape S and
                                    render, both seeded R
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

from common.profiles import profile_path
from common.runtime.environment import weights_dir
from pipeline.ledger import Step

STYLEGEN, TRAINER = "stylegen.cli", "trainer.cli"
# The shipped universal decoders' manifest, by path (the package does not import stylegen): fit-ae starts from them.
SHIPPED_DECODERS = Path(__file__).resolve().parents[1] / "stylegen" / "decoders" / "MANIFEST.json"
Arg = str | Path | int | float
Args = Sequence[Arg]
ABLATION_ROWS = ("photo0", "consis10", "sup100")


@dataclass(frozen=True)
class Commands:
    """The command line of each stage as a :class:`Step` named after the stage (a chain that runs a stage twice
    renames one: ``step._replace(name=...)``), with its argv and the product that marks it done; every stylegen
    / trainer command gets ``--profile profile``. Every command runs as ``LAUNCHER -m
    MODULE ...``: ``launcher`` is the interpreter, or a wrapper in front of it (bench.paper_check puts
    bench.stage_meter there). ``extra`` and ``options`` go where each method's doc says: the command lines
    recorded in existing ledgers (evidence folders') depend on these orders."""

    profile: str
    launcher: tuple[str, ...] = (sys.executable,)

    def _argv(self, module: str, *args: Arg) -> list[str]:
        return [*self.launcher, "-m", module, *map(str, args)]

    def synth(self, out: Path, options: Args) -> Step:
        """``common.sources.synth OPTIONS --out OUT --quiet``: a generated dataset (OUT/synth.json)."""
        return Step("synth", self._argv("common.sources.synth", *options, "--out", out, "--quiet"), out / "synth.json")

    def fitting_size(self, data: Path, out: Path) -> Step:
        """``common.sources.fitting_size DATA``: the photos' size rounded to multiples of 32, WxH, kept in OUT."""
        return Step("size", self._argv("common.sources.fitting_size", data), out, stdout=out)

    def split(self, data: Path, out: Path, ratio: float, mode: str, seed: int) -> Step:
        """``trainer split --data DATA --out OUT --ratio R --mode M --seed S``: the label split file OUT."""
        args = ["--data", data, "--out", out, "--ratio", ratio, "--mode", mode, "--seed", seed]
        return Step("split", self._argv(TRAINER, "split", *args), out)

    def fit_ae(self, roots: Sequence[Path], out: Path, seed: int, extra: Args = ()) -> Step:
        """``stylegen fit-ae --data ROOT... --out OUT --profile P --seed S --no-progress EXTRA``: AE.pt."""
        argv = self._argv(STYLEGEN, "fit-ae", *_roots(roots), "--out", out, *self._seeded(seed), *extra)
        return self._profiled(Step("fit-ae", argv, out), *pretrained_files())

    def sparse(self, data: Path, out: Path) -> Step:
        """``stylegen sparse --data DATA --out OUT``: DATA's sparse points, a file per scene in the folder OUT."""
        return Step("sparse", self._argv(STYLEGEN, "sparse", "--data", data, "--out", out), out)

    def fit_spn(self, roots: Sequence[Path], ae: Path, sparse: Path, out: Path, seed: int, extra: Args = ()) -> Step:
        """``stylegen fit-spn --data ROOT... --ae AE --sparse SPARSE --out OUT --profile P --seed S --no-progress
        EXTRA``: SPN.pt."""
        args = [*_roots(roots), "--ae", ae, "--sparse", sparse, "--out", out, *self._seeded(seed), *extra]
        return self._profiled(Step("fit-spn", self._argv(STYLEGEN, "fit-spn", *args), out), ae)

    def render(self, data: Path, which: Args, models: tuple[Path, Path], out: Path, seed: int, options: Args) -> Step:
        """``stylegen render --data DATA WHICH --ae AE --spn SPN --out OUT --profile P OPTIONS --seed S
        --no-progress`` (WHICH: the samples and their styles, ``--split F`` or ``--labels all --style-data R``;
        ``models``: AE, SPN): the shards folder OUT, done once OUT/manifest.json exists."""
        ae, spn = models
        args = ["--data", data, *which, "--ae", ae, "--spn", spn, "--out", out, "--profile", self.profile, *options]
        argv = self._argv(STYLEGEN, "render", *args, "--seed", seed, "--no-progress")
        return self._profiled(Step("render", argv, out / "manifest.json"), ae, spn)

    def fit(self, data: Path, out: Path, seed: int, flags: Args, extra: Args = (), layout: str | None = None) -> Step:
        """``trainer fit --data DATA --out OUT --profile P [--layout L] --seed S FLAGS --resume EXTRA`` (FLAGS:
        what it trains on and with which terms): the run folder OUT, done once OUT/last.ckpt exists."""
        layouts = [] if layout is None else ["--layout", layout]
        args = ["--data", data, "--out", out, "--profile", self.profile, *layouts, "--seed", seed, *flags]
        shards = [Path(flags[i + 1]) / "manifest.json" for i, flag in enumerate(flags[:-1]) if flag == "--shards"]
        step = Step("fit", self._argv(TRAINER, "fit", *args, "--resume", *extra), out / "last.ckpt")
        return self._profiled(step, *shards)

    def predict(self, data: Path, run: Path, out: Path, extra: Args = ()) -> Step:
        """``trainer predict --data DATA --checkpoint RUN --out OUT --profile P EXTRA``: the depth maps in OUT."""
        args = ["--data", data, "--checkpoint", run, "--out", out, "--profile", self.profile, *extra]
        return self._profiled(Step("predict", self._argv(TRAINER, "predict", *args), out))

    def fuse(self, data: Path, pred: Path, extra: Args = ()) -> Step:
        """``trainer fuse --data DATA --depths PRED --out PRED --profile P EXTRA``: PRED/SCENE.ply."""
        args = ["--data", data, "--depths", pred, "--out", pred, "--profile", self.profile, *extra]
        return self._profiled(Step("fuse", self._argv(TRAINER, "fuse", *args), pred))

    def evaluate(self, pred: Path, data: Path, out: Path, extra: Args = (), table: Path | None = None) -> Step:
        """``trainer evaluate --pred PRED --data DATA --out OUT EXTRA``: the metrics file OUT; with ``table``,
        the table it prints is kept there."""
        argv = self._argv(TRAINER, "evaluate", "--pred", pred, "--data", data, "--out", out, *extra)
        return Step("evaluate", argv, out, stdout=table)

    def render_cloud(self, ply: Path, data: Path, scene: str, out: Path) -> Step:
        """``trainer render-cloud --ply PLY --data DATA --scene SCENE --out OUT``: the PNG OUT of the fused cloud
        from SCENE's first camera."""
        argv = self._argv(TRAINER, "render-cloud", "--ply", ply, "--data", data, "--scene", scene, "--out", out)
        return Step(f"render-cloud-{scene}", argv, out)

    def _profiled(self, step: Step, *reads: Path) -> Step:
        """``step``, which reads the profile's table and the files ``reads`` (the products of earlier steps it
        takes, the pretrained files it may start from): they are its :attr:`Step.depends`, so an edited profile
        or a remade input runs it again (pipeline.ledger), and the command decides whether its output stands."""
        return step._replace(depends=(profile_path(self.profile), *map(Path, reads)))

    def _seeded(self, seed: int) -> list[Arg]:
        """The trained style models' (fit-ae, fit-spn) shared options."""
        return ["--profile", self.profile, "--seed", seed, "--no-progress"]


def pretrained_files() -> list[Path]:
    """What fit-ae may start from besides its command line, where present: the converted weights of ``make
    weights`` (``*.pth`` of :func:`common.runtime.environment.weights_dir`; ``--encoder auto`` takes one) and the
    shipped universal decoders' manifest. A new default encoder or new shipped decoders thus train the AE again."""
    return [*sorted(weights_dir().glob("*.pth")), *([SHIPPED_DECODERS] if SHIPPED_DECODERS.is_file() else [])]


def _roots(roots: Sequence[Path]) -> list[Arg]:
    """``--data ROOT`` for each root."""
    return [arg for root in roots for arg in ("--data", root)]


@dataclass(frozen=True)
class Inputs:
    """What a chain is run on and with (the Makefile's variables of the same names): the dataset ``data``,
    the output folder ``work``, the ``profile``, the ``seed`` of every seeded stage, the label split
    (``ratio``, ``mode``), the style copies per labeled sample (``variants``), ``labeled`` (None: ``data``
    has its labels; "synthetic": ``data`` holds unlabeled photos and the labeled source is generated with
    ``synth_args``), the test set of predict / fuse / evaluate (``test_data``, default ``data``; the photos
    with ``labeled``), options appended to a stage's command (``*_args``) and the ``launcher`` of every
    command (:class:`Commands`)."""

    data: Path
    work: Path
    profile: str = "demo"
    seed: int = 0
    ratio: float = 0.1
    mode: Literal["scenes", "views"] = "scenes"
    variants: int = 1
    labeled: Literal["synthetic"] | None = None
    test_data: Path | None = None
    synth_args: tuple[str, ...] = ("--profile", "demo")
    ae_args: tuple[str, ...] = ()
    spn_args: tuple[str, ...] = ()
    fit_args: tuple[str, ...] = ()
    fuse_args: tuple[str, ...] = ()
    eval_args: tuple[str, ...] = ()
    launcher: tuple[str, ...] = (sys.executable,)

    @property
    def commands(self) -> Commands:
        return Commands(self.profile, self.launcher)

    @property
    def test(self) -> Path:
        """Where predict, fuse and evaluate run: the photos with ``labeled``, else ``test_data`` or ``data``."""
        return self.data if self.labeled is not None or self.test_data is None else self.test_data


class Layout(NamedTuple):
    """The chain's files and folders under WORK (see the module doc)."""

    split: Path
    ae: Path
    sparse: Path
    spn: Path
    shards: Path
    run: Path
    synthetic: Path
    size: Path


def layout(work: Path) -> Layout:
    """:class:`Layout` under ``work``."""
    names = ("split.json", "ae.pt", "sparse", "spn.pt", "shards", "run", "synthetic", "size.txt")
    return Layout(*(work / name for name in names))


def styled(inputs: Inputs) -> list[Step]:
    """The style artefacts of labeled data: split, fit-ae, sparse, fit-spn, and render of the split's labeled
    samples with its unlabeled samples' styles (WORK/shards)."""
    c, at, data, seed = inputs.commands, layout(inputs.work), inputs.data, inputs.seed
    options = ["--variants", inputs.variants, "--preview", 2]
    return [
        c.split(data, at.split, inputs.ratio, inputs.mode, seed),
        c.fit_ae([data], at.ae, seed, inputs.ae_args),
        c.sparse(data, at.sparse),
        c.fit_spn([data], at.ae, at.sparse, at.spn, seed, inputs.spn_args),
        c.render(data, ["--split", at.split], (at.ae, at.spn), at.shards, seed, options),
    ]


def tested(inputs: Inputs, fit: Step, folder: Path, predict_args: Args = (), evaluate: bool = True) -> list[Step]:
    """``fit`` (whose run folder is ``folder/run``), then predict (with ``predict_args``) and fuse of that run on
    the test data into ``folder/pred`` and, with ``evaluate``, evaluate into ``folder/metrics.json`` (its table
    ``folder/metrics.md``)."""
    c, test, pred = inputs.commands, inputs.test, folder / "pred"
    steps = [fit, c.predict(test, folder / "run", pred, predict_args), c.fuse(test, pred, inputs.fuse_args)]
    if evaluate:
        steps.append(c.evaluate(pred, test, folder / "metrics.json", inputs.eval_args, folder / "metrics.md"))
    return steps


def ordinary(inputs: Inputs) -> list[Step]:
    """`make all` on labeled data: :func:`styled`, then fit with L_sup on the split's labeled samples, L_photo
    + L_consis on its unlabeled ones and L_style on the shards, and :func:`tested`."""
    at = layout(inputs.work)
    flags = ["--split", at.split, "--shards", at.shards]
    fit = inputs.commands.fit(inputs.data, at.run, inputs.seed, flags, inputs.fit_args)
    return [*styled(inputs), *tested(inputs, fit, inputs.work)]


def photo_size(inputs: Inputs) -> Step:
    """The zero-label chain's first step: the photos' fitting size (WORK/size.txt), which the others are built
    with (:func:`zero_label`)."""
    return inputs.commands.fitting_size(inputs.data, layout(inputs.work).size)


def zero_label(inputs: Inputs, size: str) -> list[Step]:
    """`make all LABELED=synthetic`: ``data`` holds photos without labels (GT depth, where a scene has it, is
    only evaluated). :func:`photo_size`'s result ``size`` (WxH) is the size every stage runs at; the labeled
    source WORK/synthetic is generated at it (``synth_args``). fit-ae and fit-spn train on both roots with
    the sparse points of both; render styles the synthetic samples after the photos; fit trains L_sup on the
    synthetic scenes and L_photo + L_consis + L_style on the photos; predict, fuse and render-cloud
    (PRED/SCENE.png, per scene with a pair.txt) run on the photos, evaluate only where a scene has GT depth
    (SCENE/depths/)."""
    c, at, photos, seed = inputs.commands, layout(inputs.work), inputs.data, inputs.seed
    at_size, pred, roots = ["--size", size], inputs.work / "pred", [at.synthetic, photos]
    styles = ["--labels", "all", "--style-data", photos]
    render_options = ["--variants", inputs.variants, *at_size, "--preview", 2]
    fit_flags = ["--labels", "all", "--unlabeled-data", photos, "--shards", at.shards, *at_size]
    fit = c.fit(at.synthetic, at.run, seed, fit_flags, inputs.fit_args)
    scenes = sorted(pair.parent.name for pair in photos.glob("*/pair.txt"))
    return [
        photo_size(inputs),
        c.synth(at.synthetic, [*inputs.synth_args, *at_size, "--seed", seed]),
        c.fit_ae(roots, at.ae, seed, inputs.ae_args),
        c.sparse(photos, at.sparse),
        c.sparse(at.synthetic, at.sparse)._replace(name="sparse-synthetic"),
        c.fit_spn(roots, at.ae, at.sparse, at.spn, seed, [*at_size, *inputs.spn_args]),
        c.render(at.synthetic, styles, (at.ae, at.spn), at.shards, seed, render_options),
        *tested(inputs, fit, inputs.work, at_size, evaluate=any(photos.glob("*/depths"))),
        *(c.render_cloud(pred / f"{scene}.ply", photos, scene, pred / f"{scene}.png") for scene in scenes),
    ]


def ablation(inputs: Inputs, rows: Sequence[str] = ABLATION_ROWS) -> list[Step]:
    """The paper's ablation rows beside :func:`ordinary`'s run (same data, profile, seed, split, fit and fuse
    options and test set), each trained, predicted, fused and evaluated under WORK/ablation/ROW (steps named
    ``ablation-ROW-STAGE``): photo0 (0% labels, L_photo only), consis10 (the split without the style term),
    sup100 (100% supervised)."""
    flags = {
        "photo0": ["--labels", "none", "--terms", "photo"],
        "consis10": ["--split", layout(inputs.work).split, "--terms", "sup,photo,consis"],
        "sup100": ["--labels", "all"],
    }
    steps = []
    for row in rows:
        folder = inputs.work / "ablation" / row
        fit = inputs.commands.fit(inputs.data, folder / "run", inputs.seed, flags[row], inputs.fit_args)
        steps += [step._replace(name=f"ablation-{row}-{step.name}") for step in tested(inputs, fit, folder)]
    return steps


def alpha_sweep(inputs: Inputs, alphas: Sequence[str]) -> list[Step]:
    """:func:`styled`, then its render again at each style strength A of ``alphas`` (``--alpha A``, the same AE,
    SPN and seed, no previews) into WORK/alpha-A (A as given), steps named ``render-alpha-A``."""
    c, at, seed = inputs.commands, layout(inputs.work), inputs.seed
    renders = [
        c.render(inputs.data, ["--split", at.split], (at.ae, at.spn), inputs.work / f"alpha-{alpha}", seed,
                 ["--variants", inputs.variants, "--alpha", alpha])._replace(name=f"render-alpha-{alpha}")
        for alpha in alphas
    ]  # fmt: skip
    return [*styled(inputs), *renders]


GPM_FORMS = ("detail", "paper")  # stylegen.spn.GPM_FORMS (this package imports neither stylegen nor trainer)


def gpm_forms(inputs: Inputs, spn_seeds: Sequence[int]) -> list[Step]:
    """:func:`styled`, then for each GPM form F (ours, "detail", and the paper's) and fit-spn seed S of
    ``spn_seeds``: ``fit-spn --form F --seed S`` on the same AE and sparse points into WORK/gpm/F-S/spn.pt and
    its render of the split's labeled samples into WORK/gpm/F-S/shards, with the render seed of ``inputs`` (the
    same styles and STM output for every SPN: the figures differ by the GPM alone). Steps ``fit-spn-F-S``,
    ``render-F-S``; F = detail at ``inputs.seed`` is :func:`styled`'s own SPN and render, not run twice."""
    steps = styled(inputs)
    for form in GPM_FORMS:
        for spn_seed in spn_seeds:
            if form != "detail" or spn_seed != inputs.seed:
                name = f"{form}-{spn_seed}"
                steps += _spn_and_render(inputs, inputs.work / "gpm" / name, name, spn_seed, ["--form", form], [])
    return steps


def level_sets(inputs: Inputs, sets: Sequence[str], seeds: Sequence[int] | None = None) -> list[Step]:
    """:func:`styled`'s split, fit-ae and sparse (not its SPN and render), then for each STM level set L of
    ``sets`` ("3,2,1"; each a subset of the AE's levels, which ``ae_args`` set) and seed R of ``seeds`` (default
    the seed of ``inputs``): ``fit-spn --levels L --seed R`` into WORK/levels/NAME/spn.pt and ``render --levels L
    --seed R`` of the split's labeled samples into WORK/levels/NAME/shards, NAME being L with dashes, followed
    by ``-seedR`` unless R is the seed of ``inputs``. Steps ``fit-spn-levels-NAME``, ``render-levels-NAME``."""
    steps = styled(inputs)[:3]
    for levels in sets:
        for seed in (inputs.seed,) if seeds is None else seeds:
            name = levels.replace(",", "-") + ("" if seed == inputs.seed else f"-seed{seed}")
            option = ["--levels", levels]
            folder = inputs.work / "levels" / name
            steps += _spn_and_render(inputs, folder, f"levels-{name}", seed, option, option, render_seed=seed)
    return steps


STM_SHAPES = ("cascade", "progressive")  # stylegen.wct.STM_SHAPES
DECODER_KINDS = ("upsample", "unpool", "wavelet")  # stylegen.decoder.DECODER_KINDS


def stm_shapes(inputs: Inputs, kinds: Sequence[str], seeds: Sequence[int]) -> list[Step]:
    """:func:`styled`'s split and sparse points, then for each decoder kind K of ``kinds``: ``fit-ae --decoder K``
    (``ae_args`` first, the seed of ``inputs``) into WORK/shapes/K/ae.pt, and for each STM shape S (cascade,
    progressive) and seed R of ``seeds``: ``fit-spn --shape S --seed R`` on that AE into
    WORK/shapes/K-S-R/spn.pt and its render with ``--seed R`` (the same styles for every K and S at one R) into
    WORK/shapes/K-S-R/shards. Steps ``fit-ae-K``, ``fit-spn-K-S-R``, ``render-K-S-R``."""
    c = inputs.commands
    split, _, sparse, *_ = styled(inputs)
    steps = [split, sparse]
    for kind in kinds:
        ae = inputs.work / "shapes" / kind / "ae.pt"
        steps.append(
            c.fit_ae([inputs.data], ae, inputs.seed, [*inputs.ae_args, "--decoder", kind])._replace(
                name=f"fit-ae-{kind}"
            )
        )
        for shape in STM_SHAPES:
            for seed in seeds:
                name = f"{kind}-{shape}-{seed}"
                folder = inputs.work / "shapes" / name
                steps += _spn_and_render(inputs, folder, name, seed, ["--shape", shape], [], ae=ae, render_seed=seed)
    return steps


def _spn_and_render(
    inputs: Inputs,
    folder: Path,
    name: str,
    spn_seed: int,
    spn_options: Args,
    render_options: Args,
    ae: Path | None = None,
    render_seed: int | None = None,
) -> list[Step]:
    """``fit-spn`` of ``ae`` (default :func:`styled`'s AE) and :func:`styled`'s sparse points (seed ``spn_seed``,
    ``inputs.spn_args`` then ``spn_options``) into FOLDER/spn.pt, and its render of the split's labeled samples
    (seed ``render_seed``, default the seed of ``inputs``; ``render_options``) into FOLDER/shards: steps
    ``fit-spn-NAME`` and ``render-NAME``."""
    c, at = inputs.commands, layout(inputs.work)
    ae = at.ae if ae is None else ae
    spn = folder / "spn.pt"
    fit = c.fit_spn([inputs.data], ae, at.sparse, spn, spn_seed, [*inputs.spn_args, *spn_options])
    render = c.render(inputs.data, ["--split", at.split], (ae, spn), folder / "shards",
                      inputs.seed if render_seed is None else render_seed,
                      ["--variants", inputs.variants, *render_options])  # fmt: skip
    return [fit._replace(name=f"fit-spn-{name}"), render._replace(name=f"render-{name}")]
