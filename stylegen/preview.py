"""Contact sheets of rendered samples: ``stylegen preview`` (:func:`run_preview`) and the sheets ``stylegen render
--preview N`` writes (:func:`write_previews`). Rows = views; columns content | style | STM only | STM+GPM
(:meth:`stylegen.render.Renderer.compare`)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from common.data.io import to_uint8, write_image
from stylegen.render import Comparison, Echo, RenderInputs, RenderOptions, evenly_spaced, open_renderer, uint8_views

PREVIEW_COLUMNS = ("content", "style", "STM only", "STM+GPM")


def _label(image: np.ndarray, text: str, origin: tuple[int, int], scale: float) -> None:
    """Draw ``text`` in white with a black outline onto uint8 RGB ``image`` (in place)."""
    for colour, thickness in (((0, 0, 0), 3), ((255, 255, 255), 1)):
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def contact_sheet(comparison: Comparison) -> np.ndarray:
    """uint8 RGB sheet: rows = views, columns content | style | STM only | STM+GPM, a header row of labels."""
    content = uint8_views(comparison.content)
    style = to_uint8(comparison.style.permute(1, 2, 0).numpy())
    stm, gpm = uint8_views(comparison.outputs["stm"]), uint8_views(comparison.outputs["stm+gpm"])
    h, w = style.shape[:2]
    scale = max(0.3, w / 640)
    header_h = int(round(30 * scale)) + 4
    sheet = np.full((header_h + h * len(content), 4 * w, 3), 32, np.uint8)
    for j, name in enumerate(PREVIEW_COLUMNS):
        _label(sheet, name, (j * w + 3, header_h - 6), scale)
    for i, view in enumerate(comparison.view_ids):
        top = header_h + i * h
        for j, image in enumerate((content[i], style, stm[i], gpm[i])):
            sheet[top : top + h, j * w : (j + 1) * w] = image
        _label(sheet, f"view {view}", (3, top + int(round(24 * scale))), scale)
    return sheet


def write_previews(comparisons: Sequence[Comparison], folder: Path) -> list[Path]:
    """One contact sheet PNG per comparison in ``folder``, named after the sample; returns the paths."""
    paths = []
    for c in comparisons:
        scene, ref, light = c.job.key
        safe = re.sub(r"[^\w.-]", "_", scene)
        path = Path(folder) / f"{safe}_{ref:08d}_l{light}_v{c.job.variant}.png"
        write_image(path, contact_sheet(c))
        paths.append(path)
    return paths


def run_preview(
    inputs: RenderInputs, options: RenderOptions, out: Path, samples: int = 4, echo: Echo = print
) -> list[Path]:
    """The ``stylegen preview`` command: contact sheets of ``samples`` evenly spaced jobs in ``out``."""
    renderer = open_renderer(inputs, options)
    paths = write_previews([renderer.compare(job) for job in evenly_spaced(renderer.jobs, samples)], Path(out))
    for path in paths:
        echo(f"preview: {path}")
    return paths
