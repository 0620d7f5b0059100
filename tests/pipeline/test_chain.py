"""pipeline.chain: the Step lists of `make all`, `make all LABELED=synthetic`, `make ablation`, `make
alpha-sweep`, `make gpm-forms`, `make level-sets` and `make stm-shapes` against command lines written out here
by hand (the stage order, every option, each product), and the zero-label chain's reading of the photos root
(its scenes, whether it has GT depth)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from common.sources.middlebury import SCENE, convert_middlebury
from pipeline.chain import (
    DECODER_KINDS,
    GPM_FORMS,
    STM_SHAPES,
    Inputs,
    ablation,
    alpha_sweep,
    gpm_forms,
    level_sets,
    ordinary,
    stm_shapes,
    zero_label,
)
from pipeline.ledger import Step
from stylegen.decoder import DECODER_KINDS as KINDS
from stylegen.spn import GPM_FORMS as SPN_FORMS
from stylegen.wct import STM_SHAPES as WCT_SHAPES
from tests.base import REPO

PY = ["py", "-m"]
STYLEGEN, TRAINER = [*PY, "stylegen.cli"], [*PY, "trainer.cli"]


def strings(steps: list[Step]) -> list[tuple]:
    """Each step as (name, argv, product, stdout) of plain strings."""
    return [(s.name, s.argv, str(s.product), None if s.stdout is None else str(s.stdout)) for s in steps]


def inputs(data: Path, work: Path, **overrides: object) -> Inputs:
    """The Makefile's defaults with every *_ARGS set, run by the interpreter ``py``."""
    extra = {
        "ae_args": ("--steps-per-level", "5"),
        "spn_args": ("--steps", "5"),
        "fit_args": ("--max-steps", "20"),
        "fuse_args": ("--min-views", "2"),
        "eval_args": ("--dtu-gt", "/g/MVS Data"),
    }
    return Inputs(data, work, launcher=("py",), **{**extra, **overrides})


def test_the_ordinary_chain_is_split_fit_ae_sparse_fit_spn_render_fit_predict_fuse_evaluate(tmp_path: Path):
    d, w, t = "/d", "/w", "/t"
    expected = [
        ("split", [*TRAINER, "split", "--data", d, "--out", "/w/split.json", "--ratio", "0.25", "--mode", "views",
                   "--seed", "3"], "/w/split.json", None),
        ("fit-ae", [*STYLEGEN, "fit-ae", "--data", d, "--out", "/w/ae.pt", "--profile", "dtu", "--seed", "3",
                    "--no-progress", "--steps-per-level", "5"], "/w/ae.pt", None),
        ("sparse", [*STYLEGEN, "sparse", "--data", d, "--out", "/w/sparse"], "/w/sparse", None),
        ("fit-spn", [*STYLEGEN, "fit-spn", "--data", d, "--ae", "/w/ae.pt", "--sparse", "/w/sparse", "--out",
                     "/w/spn.pt", "--profile", "dtu", "--seed", "3", "--no-progress", "--steps", "5"], "/w/spn.pt", None),
        ("render", [*STYLEGEN, "render", "--data", d, "--split", "/w/split.json", "--ae", "/w/ae.pt", "--spn",
                    "/w/spn.pt", "--out", "/w/shards", "--profile", "dtu", "--variants", "2", "--preview", "2",
                    "--seed", "3", "--no-progress"], "/w/shards/manifest.json", None),
        ("fit", [*TRAINER, "fit", "--data", d, "--out", "/w/run", "--profile", "dtu", "--seed", "3", "--split",
                 "/w/split.json", "--shards", "/w/shards", "--resume", "--max-steps", "20"], "/w/run/last.ckpt", None),
        ("predict", [*TRAINER, "predict", "--data", t, "--checkpoint", "/w/run", "--out", "/w/pred", "--profile",
                     "dtu"], "/w/pred", None),
        ("fuse", [*TRAINER, "fuse", "--data", t, "--depths", "/w/pred", "--out", "/w/pred", "--profile", "dtu",
                  "--min-views", "2"], "/w/pred", None),
        ("evaluate", [*TRAINER, "evaluate", "--pred", "/w/pred", "--data", t, "--out", "/w/metrics.json", "--dtu-gt",
                      "/g/MVS Data"], "/w/metrics.json", "/w/metrics.md"),
    ]  # fmt: skip
    chain = inputs(Path(d), Path(w), profile="dtu", seed=3, ratio=0.25, mode="views", variants=2, test_data=Path(t))
    assert strings(ordinary(chain)) == expected
    without_test_set = strings(ordinary(inputs(Path(d), Path(w), profile="dtu", seed=3, ratio=0.25, mode="views")))
    assert [step[1][step[1].index("--data") + 1] for step in without_test_set[-3:]] == [d, d, d]


def photos_root(tmp_path: Path, depths: bool) -> Path:
    """A photos root as `trainer prepare` leaves it: scene folders with pair.txt (and depths/ with GT)."""
    root = tmp_path / "photos"
    for scene in ("yard", "hall"):
        (root / scene).mkdir(parents=True)
        (root / scene / "pair.txt").write_text("0\n")
        if depths:
            (root / scene / "depths").mkdir()
    (root / "lists").mkdir()  # not a scene: no pair.txt
    return root


def test_the_zero_label_chain_generates_its_source_at_the_photos_size_and_tests_on_the_photos(tmp_path: Path):
    p, w, syn = str(photos_root(tmp_path, depths=True)), tmp_path / "w", str(tmp_path / "w" / "synthetic")
    ae, sparse, spn, shards, run, pred = (str(w / n) for n in ("ae.pt", "sparse", "spn.pt", "shards", "run", "pred"))
    expected = [
        ("size", [*PY, "common.sources.fitting_size", p], f"{w}/size.txt", f"{w}/size.txt"),
        ("synth", [*PY, "common.sources.synth", "--profile", "demo", "--scenes", "2", "--size", "160x96", "--seed",
                   "1", "--out", syn, "--quiet"], f"{syn}/synth.json", None),
        ("fit-ae", [*STYLEGEN, "fit-ae", "--data", syn, "--data", p, "--out", ae, "--profile", "demo", "--seed", "1",
                    "--no-progress", "--steps-per-level", "5"], ae, None),
        ("sparse", [*STYLEGEN, "sparse", "--data", p, "--out", sparse], sparse, None),
        ("sparse-synthetic", [*STYLEGEN, "sparse", "--data", syn, "--out", sparse], sparse, None),
        ("fit-spn", [*STYLEGEN, "fit-spn", "--data", syn, "--data", p, "--ae", ae, "--sparse", sparse, "--out", spn,
                     "--profile", "demo", "--seed", "1", "--no-progress", "--size", "160x96", "--steps", "5"], spn, None),
        ("render", [*STYLEGEN, "render", "--data", syn, "--labels", "all", "--style-data", p, "--ae", ae, "--spn", spn,
                    "--out", shards, "--profile", "demo", "--variants", "1", "--size", "160x96", "--preview", "2",
                    "--seed", "1", "--no-progress"], f"{shards}/manifest.json", None),
        ("fit", [*TRAINER, "fit", "--data", syn, "--out", run, "--profile", "demo", "--seed", "1", "--labels", "all",
                 "--unlabeled-data", p, "--shards", shards, "--size", "160x96", "--resume", "--max-steps", "20"],
         f"{run}/last.ckpt", None),
        ("predict", [*TRAINER, "predict", "--data", p, "--checkpoint", run, "--out", pred, "--profile", "demo",
                     "--size", "160x96"], pred, None),
        ("fuse", [*TRAINER, "fuse", "--data", p, "--depths", pred, "--out", pred, "--profile", "demo", "--min-views",
                  "2"], pred, None),
        ("evaluate", [*TRAINER, "evaluate", "--pred", pred, "--data", p, "--out", f"{w}/metrics.json", "--dtu-gt",
                      "/g/MVS Data"], f"{w}/metrics.json", f"{w}/metrics.md"),
        ("render-cloud-hall", [*TRAINER, "render-cloud", "--ply", f"{pred}/hall.ply", "--data", p, "--scene", "hall",
                               "--out", f"{pred}/hall.png"], f"{pred}/hall.png", None),
        ("render-cloud-yard", [*TRAINER, "render-cloud", "--ply", f"{pred}/yard.ply", "--data", p, "--scene", "yard",
                               "--out", f"{pred}/yard.png"], f"{pred}/yard.png", None),
    ]  # fmt: skip
    synthetic = ("--profile", "demo", "--scenes", "2")
    chain = inputs(Path(p), w, seed=1, labeled="synthetic", synth_args=synthetic, test_data=tmp_path / "ignored")
    assert strings(zero_label(chain, "160x96")) == expected
    shutil.rmtree(Path(p) / "hall" / "depths")
    shutil.rmtree(Path(p) / "yard" / "depths")  # photos without GT depth: drawn, not evaluated
    assert [s.name for s in zero_label(chain, "160x96")] == [e[0] for e in expected if e[0] != "evaluate"]


def test_the_ablation_rows_are_the_chains_fit_with_other_flags_then_its_test_steps(tmp_path: Path):
    d, row = "/d", "/w/ablation/consis10"
    expected = [
        ("ablation-consis10-fit", [*TRAINER, "fit", "--data", d, "--out", f"{row}/run", "--profile", "demo", "--seed",
                                   "0", "--split", "/w/split.json", "--terms", "sup,photo,consis", "--resume",
                                   "--max-steps", "20"], f"{row}/run/last.ckpt", None),
        ("ablation-consis10-predict", [*TRAINER, "predict", "--data", d, "--checkpoint", f"{row}/run", "--out",
                                       f"{row}/pred", "--profile", "demo"], f"{row}/pred", None),
        ("ablation-consis10-fuse", [*TRAINER, "fuse", "--data", d, "--depths", f"{row}/pred", "--out", f"{row}/pred",
                                    "--profile", "demo", "--min-views", "2"], f"{row}/pred", None),
        ("ablation-consis10-evaluate", [*TRAINER, "evaluate", "--pred", f"{row}/pred", "--data", d, "--out",
                                        f"{row}/metrics.json", "--dtu-gt", "/g/MVS Data"], f"{row}/metrics.json",
         f"{row}/metrics.md"),
    ]  # fmt: skip
    chain = inputs(Path(d), Path("/w"))
    assert strings(ablation(chain, ["consis10"])) == expected
    flags = {
        s.name: s.argv[s.argv.index("--seed") + 2 : s.argv.index("--resume")]
        for s in ablation(chain)
        if "fit" in s.name
    }
    assert flags == {
        "ablation-photo0-fit": ["--labels", "none", "--terms", "photo"],
        "ablation-consis10-fit": ["--split", "/w/split.json", "--terms", "sup,photo,consis"],
        "ablation-sup100-fit": ["--labels", "all"],
    }
    with pytest.raises(KeyError):
        ablation(chain, ["sup50"])


def test_the_alpha_sweep_renders_the_chains_style_artefacts_again_at_each_strength():
    chain = inputs(Path("/d"), Path("/w"))
    steps = alpha_sweep(chain, ["0.2", "0.50"])
    assert steps[:5] == ordinary(chain)[:5]
    assert strings(steps[5:]) == [
        (f"render-alpha-{a}", [*STYLEGEN, "render", "--data", "/d", "--split", "/w/split.json", "--ae", "/w/ae.pt",
                               "--spn", "/w/spn.pt", "--out", f"/w/alpha-{a}", "--profile", "demo", "--variants", "1",
                               "--alpha", a, "--seed", "0", "--no-progress"], f"/w/alpha-{a}/manifest.json", None)
        for a in ("0.2", "0.50")
    ]  # fmt: skip


def test_the_steps_depend_on_the_profile_and_the_files_they_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """fit-ae, fit-spn, render, fit, predict and fuse read --profile's table: its file is what they depend on
    besides their command line (pipeline.ledger runs them again when it changes); the others read no profile.
    Each style step also depends on the earlier products it reads (fit-spn the AE, render the AE and the SPN,
    fit the shards' manifest) and fit-ae on the weights of `make weights` and the shipped decoders' manifest."""
    weights = tmp_path / "weights"
    weights.mkdir()
    (weights / "b.pth").write_bytes(b"b")
    (weights / "a.pth").write_bytes(b"a")
    (weights / "notes.txt").write_text("not weights")
    monkeypatch.setenv("SDA_MVS_WEIGHTS", str(weights))
    steps = {s.name: s for s in ordinary(inputs(Path("/d"), Path("/w"), profile="dtu"))}
    profile = REPO / "common" / "profiles" / "dtu.toml"
    manifest = REPO / "stylegen" / "decoders" / "MANIFEST.json"
    assert manifest.is_file()
    assert {name: s.depends for name, s in steps.items() if s.depends} == {
        "fit-ae": (profile, weights / "a.pth", weights / "b.pth", manifest),
        "fit-spn": (profile, Path("/w/ae.pt")),
        "render": (profile, Path("/w/ae.pt"), Path("/w/spn.pt")),
        "fit": (profile, Path("/w/shards/manifest.json")),
        "predict": (profile,),
        "fuse": (profile,),
    }


def test_gpm_forms_fit_and_render_each_form_and_seed_with_the_chains_render_seed():
    chain = inputs(Path("/d"), Path("/w"), seed=1)
    steps = gpm_forms(chain, [0, 1])
    assert steps[:5] == ordinary(chain)[:5]
    expected = []
    for form, seed in (("detail", 0), ("paper", 0), ("paper", 1)):  # detail at the chain's seed 1 is its own
        folder = f"/w/gpm/{form}-{seed}"
        expected += [
            (f"fit-spn-{form}-{seed}", [*STYLEGEN, "fit-spn", "--data", "/d", "--ae", "/w/ae.pt", "--sparse", "/w/sparse",
                                        "--out", f"{folder}/spn.pt", "--profile", "demo", "--seed", str(seed),
                                        "--no-progress", "--steps", "5", "--form", form], f"{folder}/spn.pt", None),
            (f"render-{form}-{seed}", [*STYLEGEN, "render", "--data", "/d", "--split", "/w/split.json", "--ae", "/w/ae.pt",
                                       "--spn", f"{folder}/spn.pt", "--out", f"{folder}/shards", "--profile", "demo",
                                       "--variants", "1", "--seed", "1", "--no-progress"], f"{folder}/shards/manifest.json",
             None),
        ]  # fmt: skip
    assert strings(steps[5:]) == expected
    assert GPM_FORMS == SPN_FORMS  # the package's copy of stylegen's forms


def test_level_sets_fit_and_render_each_set():
    chain = inputs(Path("/d"), Path("/w"), ae_args=("--levels", "3,2,1"))
    steps = level_sets(chain, ["3,2,1", "2"])
    assert steps[:3] == ordinary(chain)[:3]  # split, fit-ae, sparse
    assert strings(steps[3:]) == [
        step
        for levels, name in (("3,2,1", "3-2-1"), ("2", "2"))
        for step in (
            (f"fit-spn-levels-{name}", [*STYLEGEN, "fit-spn", "--data", "/d", "--ae", "/w/ae.pt", "--sparse", "/w/sparse",
                                        "--out", f"/w/levels/{name}/spn.pt", "--profile", "demo", "--seed", "0",
                                        "--no-progress", "--steps", "5", "--levels", levels],
             f"/w/levels/{name}/spn.pt", None),
            (f"render-levels-{name}", [*STYLEGEN, "render", "--data", "/d", "--split", "/w/split.json", "--ae",
                                       "/w/ae.pt", "--spn", f"/w/levels/{name}/spn.pt", "--out",
                                       f"/w/levels/{name}/shards", "--profile", "demo", "--variants", "1", "--levels",
                                       levels, "--seed", "0", "--no-progress"], f"/w/levels/{name}/shards/manifest.json",
             None),
        )
    ]  # fmt: skip


def test_level_sets_of_other_seeds_go_to_their_own_folders():
    steps = level_sets(inputs(Path("/d"), Path("/w")), ["2,1"], [0, 4])
    assert [s.name for s in steps[3:]] == ["fit-spn-levels-2-1", "render-levels-2-1", "fit-spn-levels-2-1-seed4",
                                           "render-levels-2-1-seed4"]  # fmt: skip
    fit, render = steps[5:]
    assert fit.argv[fit.argv.index("--seed") + 1] == "4" and render.argv[render.argv.index("--seed") + 1] == "4"
    assert str(render.product) == "/w/levels/2-1-seed4/shards/manifest.json"


def test_stm_shapes_fit_an_ae_per_kind_then_an_spn_and_a_render_per_shape_and_seed():
    chain = inputs(Path("/d"), Path("/w"))
    steps = stm_shapes(chain, ["wavelet"], [0, 2])
    first = ordinary(chain)
    assert steps[:2] == [first[0], first[2]]  # split, sparse
    assert strings(steps[2:3]) == [
        ("fit-ae-wavelet", [*STYLEGEN, "fit-ae", "--data", "/d", "--out", "/w/shapes/wavelet/ae.pt", "--profile", "demo",
                            "--seed", "0", "--no-progress", "--steps-per-level", "5", "--decoder", "wavelet"],
         "/w/shapes/wavelet/ae.pt", None),
    ]  # fmt: skip
    expected = []
    for shape in STM_SHAPES:
        for seed in ("0", "2"):
            folder = f"/w/shapes/wavelet-{shape}-{seed}"
            expected += [
                (f"fit-spn-wavelet-{shape}-{seed}", [*STYLEGEN, "fit-spn", "--data", "/d", "--ae", "/w/shapes/wavelet/ae.pt",
                                                     "--sparse", "/w/sparse", "--out", f"{folder}/spn.pt", "--profile",
                                                     "demo", "--seed", seed, "--no-progress", "--steps", "5", "--shape",
                                                     shape], f"{folder}/spn.pt", None),
                (f"render-wavelet-{shape}-{seed}", [*STYLEGEN, "render", "--data", "/d", "--split", "/w/split.json", "--ae",
                                                    "/w/shapes/wavelet/ae.pt", "--spn", f"{folder}/spn.pt", "--out",
                                                    f"{folder}/shards", "--profile", "demo", "--variants", "1", "--seed",
                                                    seed, "--no-progress"], f"{folder}/shards/manifest.json", None),
            ]  # fmt: skip
    assert strings(steps[3:]) == expected
    assert (STM_SHAPES, DECODER_KINDS) == (WCT_SHAPES, KINDS)  # the package's copies of stylegen's


def test_the_zero_label_chain_on_a_real_photos_root_draws_and_evaluates_its_scene(tmp_path: Path):
    """The Middlebury pair as common.sources.middlebury writes it: its one scene gets a drawing, and its GT depth
    an evaluate step (on the photos)."""
    convert_middlebury(tmp_path / "mc", (96, 64))
    steps = zero_label(Inputs(tmp_path / "mc", tmp_path / "w", labeled="synthetic"), "96x64")
    assert [s.name for s in steps[-2:]] == ["evaluate", f"render-cloud-{SCENE}"]
    assert steps[-2].argv[steps[-2].argv.index("--data") + 1] == str(tmp_path / "mc")
