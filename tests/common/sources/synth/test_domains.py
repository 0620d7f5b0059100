"""Tests of the generator's visual domains (common.sources.synth.domains): the same geometry, different imaging.

Geometry is compared file by file across domains; image statistics (CIE Lab mean, lightness contrast, a
noise estimate) are computed here from the written PNGs, independently of the renderer.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.data.io import read_image, read_ply
from common.errors import DataError
from common.sources.synth.config import PROFILES, SynthConfig
from common.sources.synth.domains import DOMAINS
from common.sources.synth.generate import generate
from common.sources.synth.scene import make_scene
from tests.base import REPO

TEST = PROFILES["test"]
NAMED = [name for name in DOMAINS if name != "mixed"]


@pytest.fixture(scope="module")
def by_domain(tmp_path_factory) -> dict[str, Path]:
    """The test profile generated in every domain (same seed)."""
    root = tmp_path_factory.mktemp("domains")
    outs = {}
    for name in DOMAINS:
        outs[name] = root / name
        generate(outs[name], dataclasses.replace(TEST, domain=name), progress=False)
    return outs


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for name, data in _files(root).items():
        h.update(name.encode() + b"\0" + data)
    return h.hexdigest()


def test_geometry_is_identical_across_domains(by_domain: dict[str, Path]) -> None:
    """Depths, masks, cams, pairs, lists and obs masks byte-identical; GT points at the same positions."""
    mixed = _files(by_domain["mixed"])
    appearance = [k for k in mixed if "/images/" in k or k.endswith("points.ply")]
    geometry = {k: v for k, v in mixed.items() if k not in appearance and k != "synth.json"}
    assert any(k.endswith(".pfm") for k in geometry) and any(k.endswith("pair.txt") for k in geometry)
    assert any(k.endswith("obs_mask.npz") for k in geometry) and any("/cams/" in k for k in geometry)
    record = json.loads(mixed["synth.json"])
    for name in NAMED:
        files = _files(by_domain[name])
        assert set(files) == set(mixed)
        assert {k: files[k] for k in geometry} == geometry, name
        assert all(files[k] != mixed[k] for k in appearance), name  # every image and GT colour changes
        for scene in range(TEST.scenes):
            ply = f"scene{scene:03d}/gt/points.ply"
            a, b = read_ply(by_domain["mixed"] / ply), read_ply(by_domain[name] / ply)
            np.testing.assert_array_equal(a.xyz, b.xyz)
        other = json.loads(files["synth.json"])
        assert other["rig"] == record["rig"]
        assert [s["objects"] for s in other["scenes"]] == [s["objects"] for s in record["scenes"]]
        assert [s["style"]["family"] for s in other["scenes"]] == [s["style"]["family"] for s in record["scenes"]]
        assert other["config"] == {**record["config"], "domain": name}
        assert (
            other["domain"] == json.loads(json.dumps(dataclasses.asdict(DOMAINS[name])))
            and other["domain"]["name"] == name
        )
    assert "domain" not in record and "domain" not in record["config"]  # mixed: recorded by absence


def test_objects_do_not_depend_on_the_domain() -> None:
    config = PROFILES["demo"]
    for index in range(config.scenes):
        mixed = make_scene(config, index)
        for name in NAMED:
            scene = make_scene(dataclasses.replace(config, domain=name), index)
            assert scene.primitives == mixed.primitives
            assert len(scene.style.palette) == len(mixed.style.palette)
            assert scene.style != mixed.style


def test_mixed_is_the_pre_domain_generator(tmp_path: Path) -> None:
    """``mixed`` (the default) writes exactly what the generator wrote before domains existed: digests of
    every file of two small datasets, taken from that generator (CPU, this project's pinned numpy/cv2)."""
    before = {
        "generic": "01a4cb2cd666db96c66674a51467ed59c77c72abf0c6d093b6d06fc8bb4a8b2e",
        "dtu": "38412bd1d30c59edc78cd78cef0d85a560af6f1e881b29157b370b35ea00a426",
    }
    config = SynthConfig(scenes=3, views=3, lights=2, width=64, height=32, seed=3)
    assert config.domain == "mixed"
    for layout, digest in before.items():
        generate(tmp_path / layout, dataclasses.replace(config, layout=layout), progress=False)
        assert _digest(tmp_path / layout) == digest, layout


STATISTICS = ("L mean", "a mean", "b mean", "L std", "detail DN")


def _image_statistics(image: np.ndarray) -> np.ndarray:
    """The STATISTICS of an RGB float image in [0, 1]: CIE Lab means (L 0-100), the lightness std (contrast)
    and the fine detail of the grey image in 8-bit units: Immerkaer's noise estimator (a difference kernel
    that cancels planar content), which counts texture detail with the sensor noise and drops with blur."""
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float64)
    grey = 255.0 * image.astype(np.float64).mean(axis=2)
    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
    noise = np.sqrt(np.pi / 2) * np.abs(cv2.filter2D(grey, -1, kernel)[1:-1, 1:-1]).mean() / 6.0
    return np.array([*lab.reshape(-1, 3).mean(axis=0), lab[..., 0].std(), noise])


def _half_statistics(root: Path, scenes: list[int]) -> np.ndarray:
    images = sorted(p for s in scenes for p in (root / f"scene{s:03d}" / "images").glob("*.png"))
    assert images
    return np.mean([_image_statistics(read_image(p)) for p in images], axis=0)


def test_domains_differ_in_image_statistics(by_domain: dict[str, Path], capsys) -> None:
    """Every two named domains differ in some statistic by more than 3x its spread between two halves
    (scenes 0-1 and 2-3) of either domain; and each domain's look shows in the statistic it is about."""
    halves = {
        name: (_half_statistics(root, [0, 1]), _half_statistics(root, [2, 3])) for name, root in by_domain.items()
    }
    means = {name: (a + b) / 2 for name, (a, b) in halves.items()}
    spread = {name: np.abs(a - b) for name, (a, b) in halves.items()}
    with capsys.disabled():
        print(
            "\ndomain   " + "".join(f"{s:>18}" for s in STATISTICS) + "   (mean over the images, half-to-half spread)"
        )
        for name, m in means.items():
            print(f"{name:<9}" + "".join(f"{v:10.2f} ({d:5.2f})" for v, d in zip(m, spread[name], strict=True)))
    for i, x in enumerate(NAMED):
        for y in NAMED[i + 1 :]:
            ratio = np.abs(means[x] - means[y]) / np.maximum(np.maximum(spread[x], spread[y]), 1e-6)
            best = int(np.argmax(ratio))
            with capsys.disabled():
                print(f"{x} vs {y}: {STATISTICS[best]} differs by {ratio[best]:.1f}x the within-domain spread")
            assert ratio[best] > 3.0, (x, y, dict(zip(STATISTICS, ratio.round(2), strict=True)))
    light, _, yellow, contrast, detail = (dict(zip(DOMAINS, v, strict=True)) for v in zip(*means.values(), strict=True))
    assert light["dusk"] < 0.5 * min(light["overcast"], light["studio"])  # dark
    assert yellow["dusk"] > 10.0 and yellow["overcast"] < -10.0  # warm cast; cool cast
    assert contrast["overcast"] < 0.5 * min(contrast["studio"], contrast["dusk"])  # flat
    assert detail["overcast"] < 0.5 * min(detail["studio"], detail["dusk"])  # blurred


# ------------------------------------------------------------------------------ records, reruns, CLI


def test_rerun_with_another_domain_is_refused(tmp_path: Path) -> None:
    tiny = SynthConfig(scenes=3, views=2, lights=1, width=32, height=32, seed=2)
    mixed, dusk = tmp_path / "mixed", tmp_path / "dusk"
    generate(mixed, tiny, progress=False)
    generate(dusk, dataclasses.replace(tiny, domain="dusk"), progress=False)
    files = _files(dusk)
    generate(dusk, dataclasses.replace(tiny, domain="dusk"), progress=False)  # same domain: a no-op
    assert _files(dusk) == files
    with pytest.raises(DataError, match="domain: 'mixed' there, 'studio' requested"):
        generate(mixed, dataclasses.replace(tiny, domain="studio"), progress=False)
    with pytest.raises(DataError, match="domain: 'dusk' there, 'mixed' requested"):
        generate(dusk, tiny, progress=False)
    record = json.loads((dusk / "synth.json").read_text())
    record["domain"]["noise"] = [0.0, 0.0]  # made by a generator with other dusk parameters
    (dusk / "synth.json").write_text(json.dumps(record))
    with pytest.raises(DataError, match="domain 'dusk' made with other parameters"):
        generate(dusk, dataclasses.replace(tiny, domain="dusk"), progress=False)


def test_unknown_domain_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown domain 'foggy'; expected one of mixed, studio, dusk, overcast"):
        SynthConfig(domain="foggy")
    args = [sys.executable, "-m", "common.sources.synth", "--out", str(tmp_path / "x"), "--domain", "foggy", "--quiet"]
    run = subprocess.run(args, capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 2 and "unknown domain 'foggy'" in run.stderr
    assert not (tmp_path / "x").exists()


def test_help_lists_every_domain() -> None:
    env = {**os.environ, "COLUMNS": "200"}
    run = subprocess.run([sys.executable, "-m", "common.sources.synth", "--help"], capture_output=True, text=True,
                         cwd=REPO, env=env)  # fmt: skip
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    for name, domain in DOMAINS.items():
        assert any(line.strip() == f"{name}: {domain.summary}" for line in lines), name
