"""Renders compared by their own figures (`make gpm-forms`, `make level-sets`): the geometry each render's
manifest reports (SIFT inliers and COLMAP points kept, over the original views, for RGB-WCT, the STM and
STM+GPM), its MMD ratio to held-out style samples (lower = nearer the target styles), its AE's decoders (their
encoder, kind, where they started: universal or scratch, the steps per level, fit-ae's held-out PSNR per level), the STM's
shape and its SPN's held-out PSNR (fit-spn: the AE's reconstruction x -> SPN(x)), one row per render folder,
then the mean and spread per group of renders that share their STM levels, decoders, shape and GPM form (for
instance one group per form over fit-spn seeds). The plot draws each group's geometry kept, bars at the mean and a dot per render.

    python -m bench.render_compare RENDER_DIR [RENDER_DIR ...] --png docs/gpm-forms.png --table docs/results/gpm-forms.md

A render folder holds manifest.json (its ``figures``, settings and inputs); the AE and SPN files it names are
read for their settings and figures (:func:`common.runtime.checkpoints.load_torch_safely`,
:func:`stylegen.spn.load_spn`).
"""

from __future__ import annotations

import json
import os
import statistics
import textwrap
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (the backend is chosen first)

from bench.figure_files import folders_report_main  # noqa: E402
from common.data.io import write_text_atomic  # noqa: E402
from common.runtime.checkpoints import load_torch_safely  # noqa: E402
from evidence.plots import save_png  # noqa: E402
from stylegen.spn import load_spn  # noqa: E402

MODES = {"rgb": "RGB-WCT", "stm": "STM", "stm+gpm": "STM+GPM"}
GEOMETRY = {"sift_inliers": "SIFT inliers kept", "colmap_points": "COLMAP points kept"}


def render_record(folder: Path) -> dict:
    """One render's figures: its folder, levels, decoders, STM shape, GPM form, fit-spn seed and PSNR, geometry
    kept and MMD ratio per mode, and the sample count measured. Renders that record no shape ran the cascade.
    The decoders are named with their encoder (:func:`encoder_name`), so renders of two encoders never share a
    group."""
    manifest = json.loads((folder / "manifest.json").read_text())
    figures, config = manifest["figures"], manifest["config"]
    spn = load_spn(config["inputs"]["spn"], "cpu")
    ae = load_torch_safely(config["inputs"]["ae"], what="STM auto-encoder file")
    levels = [str(k) for k in figures["levels"]]
    return {
        "folder": str(folder),
        "levels": ",".join(levels),
        "decoders": f"{encoder_name(ae['encoder_info'])}: {ae.get('decoder_kind', 'upsample')} {ae['metrics']['init']}, "
        f"{ae['config']['steps_per_level']} steps",
        "shape": config["identity"].get("shape", "cascade"),
        "ae_psnr": " / ".join(f"{ae['metrics']['psnr_db'][k]:.1f}" for k in levels if k in ae["metrics"]["psnr_db"]),
        "form": spn.spn.form,
        "spn_seed": spn.config.get("seed"),
        "psnr": (spn.metrics.get("psnr_x_db"), spn.metrics.get("psnr_spn_db")),
        "gap": figures["gap"]["ratio"],
        "measured": len(figures.get("measured_samples", [])),
        **{g: figures["geometry"][g]["kept"] for g in GEOMETRY},
    }


def encoder_name(info: dict) -> str:
    """An AE's encoder (its ``encoder_info``), short: the weights file's stem, else its source ("random seed N")."""
    if info.get("path"):
        return Path(info["path"]).stem
    return f"random seed {info['seed']}" if info["source"] == "random" else str(info["source"])


def _group(records: list[dict]) -> dict[tuple[str, str, str, str], list[dict]]:
    groups: dict[tuple[str, str, str, str], list[dict]] = defaultdict(list)
    for r in records:
        groups[(r["levels"], r["decoders"], r["shape"], r["form"])].append(r)
    return dict(groups)


def _mean_sd(values: list[float]) -> str:
    spread = f" +- {statistics.stdev(values):.2f}" if len(values) > 1 else ""
    return f"{statistics.fmean(values):.2f}{spread}"


def _relative(path: Path, page: Path) -> str:
    """``path`` as a link from the markdown file ``page``."""
    return Path(os.path.relpath(path.resolve(), page.resolve().parent)).as_posix()


def _f(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def report(render_dirs: list[Path], png: Path, table: Path) -> None:
    """Write the table (markdown) and the plot (PNG) of ``render_dirs``."""
    records = [render_record(folder) for folder in render_dirs]
    groups = _group(records)
    width_each = max(5.0, 1.4 * len(groups))
    figure, axes = plt.subplots(1, len(GEOMETRY), figsize=(width_each * len(GEOMETRY), 4.2), squeeze=False)
    width = 0.8 / len(MODES)
    for ax, (geometry, title) in zip(axes[0], GEOMETRY.items(), strict=True):
        for m, (mode, name) in enumerate(MODES.items()):
            for g, members in enumerate(groups.values()):
                values = [r[geometry][mode] for r in members]
                x = g + (m - 1) * width
                ax.bar(x, statistics.fmean(values), width, color=f"C{m}", label=name if g == 0 else None)
                ax.plot([x] * len(values), values, "k.", markersize=4)
        ax.set_xticks(
            range(len(groups)), ["\n".join(textwrap.fill(part, 16) for part in key) for key in groups], fontsize=7
        )
        ax.set_ylabel(title)
        top = max(r[geometry][mode] for r in records for mode in MODES)  # a styled view may match more than 1.0
        ax.set_ylim(0, max(1.05, 1.05 * top))
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    figure.suptitle(
        "Geometry kept by the render (STM levels, encoder and decoders, shape, GPM form; a dot per render)", fontsize=10
    )
    figure.tight_layout()
    save_png(figure, png, dpi=100)

    lines = [
        f"# Renders compared (generated: `python -m bench.render_compare`; plot [{png.name}]({_relative(png, table)}))",
        "",
        "Each render's own figures (manifest.json): geometry kept over the original views, MMD ratio to held-out",
        "style samples (lower = nearer the target); its decoders (where they started, fit-ae's steps per level and",
        "held-out PSNR at each level the render uses) and its SPN's held-out PSNR (fit-spn: x -> SPN(x)).",
        "",
        "| STM levels; decoders; shape; GPM form | renders | SIFT kept RGB-WCT / STM / STM+GPM "
        "| COLMAP kept RGB-WCT / STM / STM+GPM | MMD ratio RGB-WCT / STM / STM+GPM |",
        "|---|---|---|---|---|",
    ]
    for key, members in groups.items():
        cells = [" / ".join(_mean_sd([r[k][mode] for r in members]) for mode in MODES) for k in (*GEOMETRY, "gap")]
        lines.append(f"| {'; '.join(key)} | {len(members)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| render | levels | decoders | fit-ae PSNR per level (dB) | shape | form | fit-spn seed | SPN PSNR x -> SPN(x) (dB) "
        "| samples measured | SIFT kept STM / STM+GPM | COLMAP kept STM / STM+GPM | MMD ratio STM+GPM |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        geometry = [f"{r[g]['stm']:.2f} / {r[g]['stm+gpm']:.2f}" for g in GEOMETRY]
        lines.append(
            f"| `{r['folder']}` | {r['levels']} | {r['decoders']} | {r['ae_psnr']} | {r['shape']} | {r['form']} | {r['spn_seed']} "
            f"| {_f(r['psnr'][0])} -> {_f(r['psnr'][1])} | {r['measured']} | {geometry[0]} | {geometry[1]} "
            f"| {r['gap']['stm+gpm']:.2f} |"
        )
    lines.append("")
    write_text_atomic(table, "\n".join(lines))


def main() -> None:
    folders_report_main(
        __doc__,
        report,
        "render output folders (manifest.json inside)",
        Path("docs/render-compare.png"),
        Path("docs/results/render-compare.md"),
    )


if __name__ == "__main__":
    main()
