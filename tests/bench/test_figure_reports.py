"""bench.alpha_sweep, bench.decoder_curve and bench.render_compare on hand-made run folders (real files, run as `make` runs them: a
child process from the repository root, since bench is not an installed package): the tables carry the
folders' figures, the equal-gap interpolation, the last-fifth gain and the group means computed here by hand,
and a PNG."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

from stylegen.spn import SPN, save_spn
from tests.base import REPO


def _run(*args: str | Path) -> None:
    subprocess.run([sys.executable, *map(str, args)], cwd=REPO, check=True, capture_output=True)


def _render(
    folder: Path, alpha: float, gap: dict[str, float], sift: dict[str, float], colmap: dict[str, float]
) -> Path:
    folder.mkdir(parents=True)
    (folder / "render-config.json").write_text(json.dumps({"alpha": alpha, "levels": [2, 1]}))
    figures = {"gap": {"ratio": gap}, "geometry": {"sift_inliers": {"kept": sift}, "colmap_points": {"kept": colmap}}}
    (folder / "manifest.json").write_text(json.dumps({"figures": figures}))
    return folder


def test_alpha_sweep_table_interpolates_stm_gpm_at_rgb_wcts_gap(tmp_path: Path) -> None:
    weak = _render(tmp_path / "a", 0.5, {"rgb": 0.9, "stm": 0.7, "stm+gpm": 0.8},
                   {"rgb": 0.95, "stm": 0.6, "stm+gpm": 0.9}, {"rgb": 0.9, "stm": 0.8, "stm+gpm": 0.85})  # fmt: skip
    full = _render(tmp_path / "b", 1.0, {"rgb": 0.7, "stm": 0.3, "stm+gpm": 0.4},
                   {"rgb": 0.7, "stm": 0.4, "stm+gpm": 0.6}, {"rgb": 0.8, "stm": 0.5, "stm+gpm": 0.7})  # fmt: skip
    png, table = tmp_path / "sweep.png", tmp_path / "sweep.md"
    _run("-m", "bench.alpha_sweep", full, weak, "--png", png, "--table", table)
    text = table.read_text()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| 0.5 | STM+GPM | 0.80 | 0.90 | 0.85 |" in text and "| 1 | RGB-WCT | 0.70 | 0.70 | 0.80 |" in text
    # RGB-WCT at alpha 1 reaches 0.7: STM+GPM's points are (0.4, 0.6) and (0.8, 0.9) for SIFT -> 0.825 there;
    # for COLMAP (0.4, 0.7) and (0.8, 0.85) -> 0.8125. At RGB-WCT's 0.9 STM+GPM has no point: outside.
    assert "| 1 | 0.70 | 0.70 / 0.82 | 0.80 / 0.81 |" in text
    assert "| 0.5 | 0.90 | 0.95 / outside | 0.90 / outside |" in text


def test_decoder_curve_table_has_the_last_eval_and_the_last_fifth_gain(tmp_path: Path) -> None:
    folder = tmp_path / "upsample"
    folder.mkdir()
    records = [{"event": "config", "settings": {"kind": "upsample"}, "corpus": {"photos": 2}},
               {"level": 2, "phase": "stage", "step": 0, "steps": 8, "loss": 1.0}]  # fmt: skip
    for step, photos in ((2, 10.0), (4, 12.0), (6, 13.0), (8, 14.0)):
        records.append({"level": 2, "phase": "stage", "step": step, "event": "eval", "psnr_photos": photos,
                        "psnr_synthetic": photos - 1})  # fmt: skip
    records.append({"level": 2, "phase": "stage", "step": 6, "event": "eval", "psnr_photos": 13.5,
                    "psnr_synthetic": 12.5})  # a resumed run logged step 6 again: the last record wins  # fmt: skip
    for step, photos in ((1, 14.5), (2, 15.0)):
        records.append({"level": 2, "phase": "joint", "step": step, "event": "eval", "psnr_photos": photos,
                        "psnr_synthetic": photos - 1})  # fmt: skip
    records.append(
        {"level": 2, "phase": "lsq", "step": 10, "event": "eval", "psnr_photos": 15.2, "psnr_synthetic": 14.2}
    )
    (folder / "log.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    png, table = tmp_path / "curve.png", tmp_path / "curve.md"
    _run("-m", "bench.decoder_curve", folder, "--png", png, "--table", table)
    # x: stage steps 2..8, joint steps 8 + 1, 8 + 2, then the closed-form fit at 10. 80% of 10 = 8: PSNR 14.0
    # there, 15.2 at the end: gain +1.20 (photos) and +1.20 (synthetic).
    assert "| upsample | 2 | 15.20 | 14.20 | +1.20 / +1.20 |" in table.read_text()
    assert png.stat().st_size > 0


def test_render_compare_groups_renders_by_levels_encoder_decoders_shape_and_form(tmp_path: Path) -> None:
    """Two cascade renders with the detail GPM (fit-spn seeds 0, 1) and one progressive with the paper's, on one
    wavelet AE file, and one cascade render of an AE with another encoder: a group per encoder, shape and form, its
    mean and sample std by hand, and a row per render with the AE's and the SPN's figures."""
    ae, other = tmp_path / "ae.pt", tmp_path / "other.pt"
    for path, info in (
        (ae, {"source": "file", "path": "w/vgg16-a.pth", "seed": 0}),
        (other, {"source": "random", "seed": 3}),
    ):
        torch.save({"metrics": {"init": "universal", "psnr_db": {"1": 33.0, "2": 20.25}}, "decoder_kind": "wavelet",
                    "config": {"steps_per_level": 40}, "encoder_info": info}, path)  # fmt: skip
    folders = []
    for name, form, seed, sift in (("d0", "detail", 0, 0.6), ("d1", "detail", 1, 0.7), ("p0", "paper", 0, 0.5),
                                   ("r0", "detail", 0, 0.3)):  # fmt: skip
        spn = tmp_path / f"{name}.pt"
        save_spn(spn, SPN(width=4, form=form), "0" * 64, {"seed": seed}, {"psnr_x_db": 20.0, "psnr_spn_db": 21.0})
        folder = _render(tmp_path / name, 1.0, {"rgb": 0.7, "stm": 0.4, "stm+gpm": 0.45},
                         {"rgb": 0.75, "stm": 0.55, "stm+gpm": sift}, {"rgb": 0.8, "stm": 0.8, "stm+gpm": 0.9})  # fmt: skip
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["figures"] |= {"levels": [2, 1], "measured_samples": ["a", "b"]}
        identity = {"shape": "progressive"} if form == "paper" else {}  # a cascade render records no shape
        manifest["config"] = {
            "identity": identity,
            "inputs": {"ae": str(other if name == "r0" else ae), "spn": str(spn)},
        }
        (folder / "manifest.json").write_text(json.dumps(manifest))
        folders.append(folder)
    png, table = tmp_path / "forms.png", tmp_path / "forms.md"
    _run("-m", "bench.render_compare", *folders, "--png", png, "--table", table)
    text = table.read_text()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # detail: SIFT kept STM+GPM 0.6 and 0.7 -> mean 0.65, sample std 0.0707
    group = "| 2,1; vgg16-a: wavelet universal, 40 steps; cascade; detail | 2 |"
    assert f"{group} 0.75 +- 0.00 / 0.55 +- 0.00 / 0.65 +- 0.07 |" in text
    group = "| 2,1; vgg16-a: wavelet universal, 40 steps; progressive; paper | 1 |"
    assert f"{group} 0.75 / 0.55 / 0.50 | 0.80 / 0.80 / 0.90 | 0.70 / 0.40 / 0.45 |" in text
    group = "| 2,1; random seed 3: wavelet universal, 40 steps; cascade; detail | 1 |"  # another encoder: its own
    assert f"{group} 0.75 / 0.55 / 0.30 |" in text
    row = (
        f"| `{folders[2]}` | 2,1 | vgg16-a: wavelet universal, 40 steps | 20.2 / 33.0 | progressive | paper | 0 "
        "| 20.00 -> 21.00 | 2 | 0.55 / 0.50 |"
    )
    assert row in text
