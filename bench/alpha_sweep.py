"""Style strength against geometry (`make alpha-sweep`): the render's own figures (manifest ``figures``) of renders
that differ only in ``--alpha``, drawn as geometry kept (SIFT inliers, COLMAP points) against the MMD ratio
(styled / labeled distance to held-out style samples: lower = nearer the target), one curve per mode (STM+GPM,
STM, RGB-WCT), each point labelled with its alpha. A mode is the better augmentation where its curve lies above
another's at equal gap; the table gives each mode's geometry interpolated at the gaps the other reaches.

    python -m bench.alpha_sweep RENDER_DIR [RENDER_DIR ...] --png docs/alpha-sweep.png --table docs/results/alpha-sweep.md
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (the backend is chosen first)

from bench.figure_files import folders_report_main  # noqa: E402
from common.data.io import write_text_atomic  # noqa: E402
from evidence.plots import save_png  # noqa: E402

MODES = {"stm+gpm": "STM+GPM", "stm": "STM", "rgb": "RGB-WCT"}
GEOMETRY = {"sift_inliers": "SIFT inliers kept", "colmap_points": "COLMAP points kept"}


def sweep_points(render_dirs: list[Path]) -> list[dict]:
    """One record per render folder: alpha (its render-config.json), MMD ratio and geometry kept per mode."""
    points = []
    for folder in render_dirs:
        figures = json.loads((folder / "manifest.json").read_text())["figures"]
        config = json.loads((folder / "render-config.json").read_text())
        alpha = _find(config, "alpha")
        points.append({"alpha": float(alpha), "folder": str(folder), "gap": figures["gap"]["ratio"],
                       **{g: figures["geometry"][g]["kept"] for g in GEOMETRY}})  # fmt: skip
    return sorted(points, key=lambda p: p["alpha"])


def _find(record: object, key: str) -> object:
    """The first value of ``key`` in a nested dict (render-config.json nests the options)."""
    if isinstance(record, dict):
        if key in record:
            return record[key]
        for value in record.values():
            if (found := _find(value, key)) is not None:
                return found
    return None


def at_gap(points: list[dict], mode: str, geometry: str, gap: float) -> float | None:
    """``mode``'s geometry kept linearly interpolated at MMD ratio ``gap``; None outside the gaps it reaches."""
    xs = np.array([p["gap"][mode] for p in points])
    ys = np.array([p[geometry][mode] for p in points])
    order = np.argsort(xs)
    xs, ys = xs[order], ys[order]
    if not xs[0] <= gap <= xs[-1]:
        return None
    return float(np.interp(gap, xs, ys))


def report(render_dirs: list[Path], png: Path, table: Path) -> None:
    points = sweep_points(render_dirs)
    figure, axes = plt.subplots(1, len(GEOMETRY), figsize=(5 * len(GEOMETRY), 3.8), squeeze=False)
    for ax, (geometry, title) in zip(axes[0], GEOMETRY.items(), strict=True):
        for mode, name in MODES.items():
            xs = [p["gap"][mode] for p in points]
            ys = [p[geometry][mode] for p in points]
            ax.plot(xs, ys, "o-", label=name)
            for p, x, y in zip(points, xs, ys, strict=True):
                ax.annotate(f"{p['alpha']:g}", (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
        ax.set_xlabel("MMD ratio to the target styles (lower = nearer)")
        ax.set_ylabel(title)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    figure.suptitle("Style strength alpha (labels) against geometry kept", fontsize=10)
    figure.tight_layout()
    save_png(figure, png, dpi=100)
    lines = [f"# Style strength against geometry (generated: `python -m bench.alpha_sweep`; plot [{png.name}](../{png.name}))",
             "", "| alpha | mode | MMD ratio | SIFT kept | COLMAP kept |", "|---|---|---|---|---|"]  # fmt: skip
    for p in points:
        for mode, name in MODES.items():
            lines.append(f"| {p['alpha']:g} | {name} | {p['gap'][mode]:.2f} | {p['sift_inliers'][mode]:.2f} | "
                         f"{p['colmap_points'][mode]:.2f} |")  # fmt: skip
    lines += ["", "At equal gap (each RGB-WCT point's MMD ratio; STM+GPM interpolated between its own alphas):", "",
              "| RGB-WCT alpha | MMD ratio | SIFT kept: RGB-WCT / STM+GPM | COLMAP kept: RGB-WCT / STM+GPM |",
              "|---|---|---|---|"]  # fmt: skip
    for p in points:
        gap = p["gap"]["rgb"]
        stm = {g: at_gap(points, "stm+gpm", g, gap) for g in GEOMETRY}
        cells = [f"{p[g]['rgb']:.2f} / " + ("outside" if stm[g] is None else f"{stm[g]:.2f}") for g in GEOMETRY]
        lines.append(f"| {p['alpha']:g} | {gap:.2f} | {cells[0]} | {cells[1]} |")
    lines += ["", "Renders: " + ", ".join(f"`{p['folder']}`" for p in points), ""]
    write_text_atomic(table, "\n".join(lines))


def main() -> None:
    folders_report_main(
        __doc__,
        report,
        "render output folders (manifest.json inside)",
        Path("docs/alpha-sweep.png"),
        Path("docs/results/alpha-sweep.md"),
    )


if __name__ == "__main__":
    main()
