"""Readers and writers for the MVS file formats: cam.txt, pair.txt, PFM, PLY, images; atomic writes.

Conventions
- Extrinsics are world -> camera, 4x4 ``[R|t; 0 0 0 1]``; intrinsics K are 3x3 with pixel centres at
  integer coordinates (OpenCV/MVSNet convention: the top-left pixel's centre is (0, 0)).
- Arrays returned by the readers are top-to-bottom, row-major (PFM's bottom-to-top storage is undone).
- Images are float32 RGB in [0, 1], shape (H, W, 3).
- Every malformed file raises :class:`common.errors.DataError` naming the file, the line and what was
  expected; nothing half-written is left behind by the writers (temp file + rename).
- A write that fails (disk full, read-only location, a file in the way) raises
  :class:`common.errors.OutputError` ("no space left on device while writing X"); the temporary file is
  removed and the final name keeps its old content (or stays absent). Writers whose libraries cannot report a
  failed write reliably encode in memory first and write the bytes themselves (cv2.imwrite returns True for a
  truncated JPEG on a full disk; torch.save and h5py fail with an unhelpful RuntimeError or a crash).
  No fsync: a completed write is not promised to survive a power cut, only never to appear half-written.
"""

from __future__ import annotations

import contextlib
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from common.errors import DataError, OutputError

DepthFormat = Literal["interval", "min_max"]


# --------------------------------------------------------------------------------------------- atomic


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    The temporary name keeps the suffix (OpenCV and h5py choose formats by it) and starts with a dot, so
    directory listings of finished outputs never see it. On error the temporary file is removed; an
    OSError (from the block, the folder's creation or the rename) becomes :class:`OutputError` naming ``path``.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(path, f"a file is in the way of folder {path.parent} while writing {path}") from None
    except OSError as error:
        raise OutputError.from_os_error(path, error) from error
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as error:
        raise OutputError.from_os_error(path, error) from error
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_bytes_atomic(path: str | Path, data: bytes | memoryview) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (OutputError on failure)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


# ------------------------------------------------------------------------------------------------ cam


@dataclass(frozen=True, eq=False)
class Camera:
    """One view's camera as stored in an MVSNet cam.txt.

    extrinsic: (4, 4) float64, world -> camera. intrinsic: (3, 3) float64, pixels.
    depth_min, depth_interval: the depth range's start and hypothesis spacing (scene units, mm on DTU).
    depth_num, depth_max: optional third and fourth fields. For the ``min_max`` variant of the file
    (``DEPTH_MIN DEPTH_MAX``) ``depth_interval`` is None and ``depth_max`` is set.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_interval: float | None
    depth_num: int | None = None
    depth_max: float | None = None

    def depth_end(self, num_depths: int, interval_scale: float = 1.0) -> float:
        """Last depth hypothesis: ``depth_max`` for min/max cams, else min + interval*scale*(num-1)."""
        if self.depth_interval is None:
            assert self.depth_max is not None
            return self.depth_max
        return self.depth_min + self.depth_interval * interval_scale * (num_depths - 1)

    def scaled(self, sx: float, sy: float, crop_x: float = 0.0, crop_y: float = 0.0) -> Camera:
        """The camera after resizing the image by (sx, sy) and then cropping (crop_x, crop_y) pixels off
        the top-left. Pixel centres stay at integer coordinates (u' = sx*u - crop_x), which is the MVSNet
        convention for its downsampled K."""
        k = self.intrinsic.copy()
        k[0, :] *= sx
        k[1, :] *= sy
        k[0, 2] -= crop_x
        k[1, 2] -= crop_y
        return Camera(self.extrinsic, k, self.depth_min, self.depth_interval, self.depth_num, self.depth_max)

    @property
    def projection(self) -> np.ndarray:
        """(4, 4) ``[K 0; 0 1] @ extrinsic``: world -> pixels (u*z, v*z, z, 1)."""
        k4 = np.eye(4)
        k4[:3, :3] = self.intrinsic
        return k4 @ self.extrinsic

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, (3,): the point E maps to the origin, ``-R^-1 t``.

        Solved exactly rather than ``-R^T t``: cam files hold rotations orthonormal only to their printed
        precision (DTU: 6 digits, a centre error of 1e-4 mm with R^T)."""
        r, t = self.extrinsic[:3, :3], self.extrinsic[:3, 3]
        return -np.linalg.solve(r, t)


_NUMBER = re.compile(r"^[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$|^[-+]?(inf|nan)$", re.IGNORECASE)
_INTEGER = re.compile(r"^[-+]?[0-9]+$")
_COUNT = re.compile(r"^[0-9]+$")  # ASCII digits only: str.isdigit() also accepts '²', which int() rejects


def _numbers(path: Path, lineno: int, line: str, count: int | None, what: str) -> list[float]:
    tokens = line.split()
    if (count is not None and len(tokens) != count) or not all(_NUMBER.match(t) for t in tokens):
        want = f"{count} numbers" if count is not None else "numbers"
        raise DataError(path, f"expected {want} ({what}), found {line.strip()!r}", lineno)
    return [float(t) for t in tokens]


def _matrix_block(
    path: Path, lines: list[str], header: str, rows: int, cols: int, search_from: int = 0
) -> tuple[np.ndarray, int, int]:
    """Find the ``header`` line at or after index ``search_from`` and read the ``rows`` x ``cols`` numbers
    below it. Returns (matrix, 1-based line number of its first row, index of the line after the block)."""
    try:
        start = next(i for i in range(search_from, len(lines)) if lines[i].strip().lower() == header)
    except StopIteration:
        raise DataError(
            path,
            f"no {header!r} line from here on; expected an MVSNet cam file (extrinsic 4x4, intrinsic 3x3, depth line)",
            search_from + 1,
        ) from None
    values: list[list[float]] = []
    i = start + 1
    while i < len(lines) and lines[i].strip() and len(values) < rows:
        values.append(_numbers(path, i + 1, lines[i], cols, f"row {len(values) + 1} of the {header} block"))
        i += 1
    if len(values) != rows:
        raise DataError(
            path, f"expected {rows} rows of {cols} numbers in the {header} block, found {len(values)}", i + 1
        )
    m = np.array(values, dtype=np.float64)
    first_row = start + 2
    bad_rows = np.flatnonzero(~np.isfinite(m).all(axis=1))
    if len(bad_rows):
        raise DataError(path, f"the {header} matrix has non-finite entries", first_row + int(bad_rows[0]))
    return m, first_row, i


def read_cam(path: str | Path, depth_format: DepthFormat = "interval", check_depth: bool = False) -> Camera:
    """Read an MVSNet cam.txt (extrinsic world->camera 4x4, intrinsic 3x3, depth line).

    ``depth_format`` says what the second depth field is: ``"interval"`` (DTU, MVSNet, BlendedMVS,
    colmap2mvsnet; the default) or ``"min_max"`` (PatchmatchNet's converter writes ``DEPTH_MIN DEPTH_MAX``).
    A two-field line whose "interval" exceeds its minimum looks like the min/max variant: that is warned
    about, never silently reinterpreted. Depth fields must be finite. ``check_depth``: the depth range must
    also make sense (:func:`depth_range_problem`), else DataError naming the file and the depth line. It is
    off by default because a pose with an unusable range still serves as a source view (BlendedMVS quirk).

    The camera must be one: a proper rotation (:func:`rotation_problem`: orthonormal, determinant +1), K of
    the form ``[fx s cx; 0 fy cy; 0 0 1]`` with positive focal lengths (:func:`intrinsic_problem`), and
    nothing but whitespace after the depth line; each refusal names the file and the line. The principal
    point needs the image size, so :mod:`common.data.scene_checks` checks it (:func:`principal_point_problem`).
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read cam file: {e}") from None
    extrinsic, e_line, after_e = _matrix_block(path, lines, "extrinsic", 4, 4)
    intrinsic, k_line, i = _matrix_block(path, lines, "intrinsic", 3, 3, search_from=after_e)
    if not np.allclose(extrinsic[3], [0, 0, 0, 1], atol=1e-6):
        raise DataError(path, f"extrinsic last row must be 0 0 0 1, found {extrinsic[3].tolist()}", e_line + 3)
    problem = rotation_problem(extrinsic[:3, :3])
    if problem is not None:
        raise DataError(path, f"extrinsic {problem}", e_line)
    if abs(np.linalg.det(intrinsic)) < 1e-9:
        raise DataError(path, "intrinsic matrix K is singular", k_line)
    found = intrinsic_problem(intrinsic)
    if found is not None:
        raise DataError(path, found[1], k_line + found[0])
    depth_lines = [(j, ln) for j, ln in enumerate(lines[i:], start=i) if ln.strip()]
    if not depth_lines:
        raise DataError(path, "missing depth line 'DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]'", i + 1)
    j, line = depth_lines[0]
    if len(depth_lines) > 1:
        extra, text = depth_lines[1]
        raise DataError(path, f"text after the depth line (line {j + 1}): {text.strip()[:60]!r}", extra + 1)
    fields = _numbers(path, j + 1, line, None, "DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]")
    if not 2 <= len(fields) <= 4 or not np.isfinite(fields).all():
        raise DataError(path, f"expected 2 to 4 finite depth fields, found {line.strip()!r}", j + 1)
    if depth_format == "min_max":
        if len(fields) != 2:
            raise DataError(path, f"min_max cam files hold exactly 'DEPTH_MIN DEPTH_MAX', found {line!r}", j + 1)
        cam = Camera(extrinsic, intrinsic, fields[0], None, None, fields[1])
    else:
        if len(fields) == 2 and fields[1] > abs(fields[0]) > 0:
            warnings.warn(
                f"{path}:{j + 1}: depth interval {fields[1]} exceeds depth min {fields[0]}; if this file holds "
                "'DEPTH_MIN DEPTH_MAX', read it with depth_format='min_max'",
                stacklevel=2,
            )
        num = int(fields[2]) if len(fields) >= 3 else None
        if len(fields) >= 3 and (fields[2] != num or num < 1):
            raise DataError(path, f"DEPTH_NUM must be a positive integer, found {fields[2]}", j + 1)
        cam = Camera(extrinsic, intrinsic, fields[0], fields[1], num, fields[3] if len(fields) == 4 else None)
    problem = depth_range_problem(cam) if check_depth else None
    if problem is not None:
        raise DataError(path, problem, j + 1)
    return cam


def depth_range_problem(cam: Camera) -> str | None:
    """Why a camera's depth range cannot give hypotheses (DEPTH_MIN <= 0, DEPTH_INTERVAL <= 0, DEPTH_MAX <=
    DEPTH_MIN: whenever DEPTH_MAX is given, also on a 4-field interval line), or None."""
    if cam.depth_min <= 0:
        return f"DEPTH_MIN must be positive (a depth in front of the camera), found {cam.depth_min}"
    if cam.depth_interval is not None and cam.depth_interval <= 0:
        return f"DEPTH_INTERVAL must be positive, found {cam.depth_interval}"
    if cam.depth_max is not None and cam.depth_max <= cam.depth_min:
        return f"DEPTH_MAX {cam.depth_max} must exceed DEPTH_MIN {cam.depth_min}"
    return None


ROTATION_TOLERANCE = 1e-2  # R R^T = I to within this: cam files print rotations to about 6 digits


def rotation_problem(rotation: np.ndarray, tolerance: float = ROTATION_TOLERANCE) -> str | None:
    """Why a 3x3 matrix is not a proper rotation, or None. Orthonormal to ``tolerance`` (``R R^T = I``; the
    default suits printed cam files, stored floats can be held to less) and determinant +1: an orthonormal matrix of determinant -1 is a reflection, a flipped axis
    (a converter's bug), that no camera has."""
    rotation = np.asarray(rotation, dtype=np.float64)
    det = float(np.linalg.det(rotation))
    if abs(det) < 1e-6 or not np.allclose(rotation @ rotation.T, np.eye(3), atol=tolerance):
        return "rotation (first 3 rows, 3 columns) is singular or not orthonormal"
    if det < 0:
        return f"rotation (first 3 rows, 3 columns) has determinant {det:.4f}: a reflection (a flipped axis), not a rotation"
    return None


def intrinsic_problem(intrinsic: np.ndarray) -> tuple[int, str] | None:
    """(row 0..2, why) when K is not of the form ``[fx s cx; 0 fy cy; 0 0 1]`` with fx, fy > 0, else None.
    The zeros and the 1 are checked to 1e-6 (files print them exactly); the skew s may be any number."""
    k = np.asarray(intrinsic, dtype=np.float64)
    if k[0, 0] <= 0:
        return 0, f"focal length fx (K[0][0]) must be positive, found {k[0, 0]}"
    if abs(k[1, 0]) > 1e-6 or k[1, 1] <= 0:
        return 1, f"intrinsic row 2 must be '0 fy cy' with fy > 0, found {k[1].tolist()}"
    if not np.allclose(k[2], [0, 0, 1], rtol=0, atol=1e-6):
        return 2, f"intrinsic last row must be 0 0 1, found {k[2].tolist()}"
    return None


class PrincipalPointWarning(UserWarning):
    """A cam's principal point lies outside its image (by less than the image's size): an off-axis crop of a
    larger photo has one, so it is read, with this warning."""


def principal_point_problem(intrinsic: np.ndarray, size: tuple[int, int]) -> tuple[int, str, bool] | None:
    """(row of K: 0 for cx, 1 for cy; why; refused) when the principal point of K lies outside the image of
    ``size`` (W, H) in K's pixels (centres at integers: the image spans -0.5 .. W - 0.5), else None.
    Outside by less than the image's size: a warning (:class:`PrincipalPointWarning`; off-axis crops);
    farther: refused, a K for another image size (a missed rescale) or another image."""
    for row, (centre, extent, name) in enumerate(zip(intrinsic[:2, 2], size, ("cx", "cy"), strict=True)):
        centre = float(centre)
        beyond = max(-0.5 - centre, centre - (extent - 0.5), 0.0)
        if beyond > 0:
            refused = beyond > extent
            what = "is K for another image size?" if refused else "read as an off-axis crop"
            why = (
                f"principal point {name} = {centre:g} lies {beyond:g} px outside the {size[0]}x{size[1]} image ({what})"
            )
            return row, why, refused
    return None


def camera_problem(
    extrinsic: np.ndarray, intrinsic: np.ndarray, size: tuple[int, int], tolerance: float = ROTATION_TOLERANCE
) -> str | None:
    """The first reason a world -> camera ``extrinsic`` and K for images of ``size`` (W, H) are refused, or
    None: for converters that make cams (no file lines to name). The rotation (:func:`rotation_problem`,
    ``tolerance``), K's form (:func:`intrinsic_problem`), a principal point far outside the image
    (:func:`principal_point_problem`; just outside passes, the dataset's reader warns when it opens)."""
    problem = rotation_problem(extrinsic[:3, :3], tolerance)
    found, centre = intrinsic_problem(intrinsic), principal_point_problem(intrinsic, size)
    if problem is None and found is not None:
        problem = found[1]
    if problem is None and centre is not None and centre[2]:
        problem = centre[1]
    return problem


def cam_matrix_line(path: str | Path, header: str, row: int) -> int:
    """The 1-based line of row ``row`` (0-based) of block ``header`` ("extrinsic" or "intrinsic") of a cam file
    that :func:`read_cam` has read, for messages about a value there."""
    path = Path(path)
    lines = path.read_text().splitlines()
    _, first_row, _ = _matrix_block(path, lines, "extrinsic", 4, 4)
    if header == "intrinsic":
        _, first_row, _ = _matrix_block(path, lines, header, 3, 3, search_from=first_row + 3)
    return first_row + row


def write_cam(path: str | Path, cam: Camera) -> None:
    """Write an MVSNet cam.txt (atomically). min/max cams are written as ``DEPTH_MIN DEPTH_MAX``.

    A ``depth_max`` without ``depth_num`` has no place in the interval line: ValueError, not a silent drop."""
    if cam.depth_interval is not None and cam.depth_max is not None and cam.depth_num is None:
        raise ValueError("cam.txt can hold DEPTH_MAX only after DEPTH_NUM; set depth_num or drop depth_max")
    rows = ["extrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in r) for r in cam.extrinsic]
    rows += ["", "intrinsic"]
    rows += [" ".join(f"{v:.10g}" for v in r) for r in cam.intrinsic]
    if cam.depth_interval is None:
        depth = [cam.depth_min, cam.depth_max]
    else:
        depth = [cam.depth_min, cam.depth_interval]
        if cam.depth_num is not None:
            depth.append(cam.depth_num)
        if cam.depth_max is not None:
            depth.append(cam.depth_max)
    rows += ["", " ".join(f"{v:.10g}" for v in depth), ""]
    write_text_atomic(path, "\n".join(rows))


# ----------------------------------------------------------------------------------------------- pair


@dataclass(frozen=True)
class PairEntry:
    """One view's entry in pair.txt: reference id, source ids best first, and their scores."""

    ref: int
    sources: tuple[int, ...]
    scores: tuple[float, ...]


def read_pair(
    path: str | Path, num_views: int | None = None, skip_bad: bool = False, require_sources: bool = False
) -> list[PairEntry]:
    """Read pair.txt. Entries keep the file's order.

    Layout problems (header, counts, non-numbers) always raise DataError naming file and line. Content
    problems of one entry raise too, unless ``skip_bad``: then the entry is dropped with a warning naming
    file and line (the message a DataError would have had) and the good entries are returned. Content
    problems: a reference id seen before, an id that names no view (``0 <= id < TOTAL_VIEWS``, or
    ``< num_views`` when given), the view among its own sources, a source listed twice, a non-finite score,
    and, with ``require_sources``, no source view. Without it an entry with no source is kept (CasMVSNet's
    loaders, and ours, skip such a view as a reference) with a warning naming file and line.
    """
    path = Path(path)
    try:
        lines = [(i + 1, ln) for i, ln in enumerate(path.read_text().splitlines()) if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read pair file: {e}") from None
    if not lines:
        raise DataError(path, "empty pair file; expected TOTAL_VIEWS on the first line", 1)
    lineno, first = lines[0]
    if not _COUNT.match(first.strip()):
        raise DataError(path, f"expected the number of views, found {first.strip()!r}", lineno)
    total = int(first)
    limit = total if num_views is None else num_views
    if len(lines) - 1 != 2 * total:
        raise DataError(
            path,
            f"header says {total} views, so {2 * total} lines (ref id, sources) should follow; found {len(lines) - 1}",
            lineno,
        )
    entries: list[PairEntry] = []
    seen: dict[int, int] = {}  # reference id -> line of its first entry
    for k in range(total):
        (ln_ref, ref_line), (ln_src, src_line) = lines[1 + 2 * k], lines[2 + 2 * k]
        entry = _pair_entry(path, ln_ref, ref_line, ln_src, src_line)
        problem = _pair_entry_problem(path, entry, ln_ref, ln_src, limit, seen, require_sources)
        seen.setdefault(entry.ref, ln_ref)
        if problem is None:
            entries.append(entry)
        elif skip_bad:
            warnings.warn(f"{problem}; entry dropped", stacklevel=2)
        else:
            raise problem
    return entries


def _pair_entry(path: Path, ln_ref: int, ref_line: str, ln_src: int, src_line: str) -> PairEntry:
    """Parse one entry's two lines; DataError for a layout problem."""
    if not _COUNT.match(ref_line.strip()):
        raise DataError(path, f"expected a reference view id, found {ref_line.strip()!r}", ln_ref)
    tokens = src_line.split()
    if not tokens or not _COUNT.match(tokens[0]):
        raise DataError(path, f"expected 'N id score ...', found {src_line.strip()!r}", ln_src)
    n = int(tokens[0])
    if len(tokens) != 1 + 2 * n:
        raise DataError(
            path, f"says {n} source views, so {2 * n} numbers should follow; found {len(tokens) - 1}", ln_src
        )
    if not all(_INTEGER.match(t) for t in tokens[1::2]) or not all(_NUMBER.match(t) for t in tokens[2::2]):
        raise DataError(path, f"expected integer ids and numeric scores, found {src_line.strip()!r}", ln_src)
    return PairEntry(int(ref_line), tuple(int(t) for t in tokens[1::2]), tuple(float(t) for t in tokens[2::2]))


def _pair_entry_problem(
    path: Path, entry: PairEntry, ln_ref: int, ln_src: int, limit: int, seen: dict[int, int], require_sources: bool
) -> DataError | None:
    """The first content problem of a parsed entry (see :func:`read_pair`), None if it has none."""
    if entry.ref >= limit:
        return DataError(path, f"view {entry.ref} does not exist (there are {limit} views)", ln_ref)
    if entry.ref in seen:
        return DataError(path, f"view {entry.ref} has a second entry (the first is at line {seen[entry.ref]})", ln_ref)
    bad = [s for s in entry.sources if not 0 <= s < limit]
    if bad:
        return DataError(path, f"source view {bad[0]} does not exist (there are {limit} views)", ln_src)
    if not entry.sources:
        if require_sources:
            return DataError(path, f"view {entry.ref} has no source views", ln_src)
        warnings.warn(f"{path}:{ln_src}: view {entry.ref} has no source views; it is no reference view", stacklevel=3)
    if entry.ref in entry.sources:
        return DataError(path, f"view {entry.ref} is listed among its own source views", ln_src)
    twice = sorted({s for s in entry.sources if entry.sources.count(s) > 1})
    if twice:
        return DataError(path, f"source view {twice[0]} is listed twice for view {entry.ref}", ln_src)
    if not np.isfinite(entry.scores).all():
        return DataError(path, f"view {entry.ref} has a non-finite source score", ln_src)
    return None


def write_pair(path: str | Path, entries: Sequence[PairEntry]) -> None:
    """Write pair.txt (atomically)."""
    rows = [str(len(entries))]
    for e in entries:
        rows.append(str(e.ref))
        rows.append(
            " ".join([str(len(e.sources))] + [f"{s} {c:.6g}" for s, c in zip(e.sources, e.scores, strict=True)])
        )
    write_text_atomic(path, "\n".join(rows) + "\n")


# ------------------------------------------------------------------------------------------------ PFM


def read_pfm_header(path: str | Path) -> tuple[int, int, int]:
    """(H, W, channels) from a PFM header, reading its first lines only (a cheap size check)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header, dims = f.readline().strip(), f.readline().split()
    except OSError as e:
        raise DataError(path, f"cannot read PFM file: {e}") from None
    if header not in (b"PF", b"Pf"):
        raise DataError(path, f"expected 'PF' or 'Pf' header, found {header[:20]!r}", 1)
    if len(dims) != 2 or not all(d.isdigit() for d in dims):
        raise DataError(path, f"expected 'WIDTH HEIGHT' (positive integers), found {b' '.join(dims)!r}", 2)
    return int(dims[1]), int(dims[0]), 3 if header == b"PF" else 1


def read_pfm(
    path: str | Path, expected_shape: tuple[int, int] | None = None, channels: int | None = None
) -> np.ndarray:
    """Read a PFM file: (H, W) for ``Pf``, (H, W, 3) for ``PF``, float32, top row first.

    ``expected_shape`` (H, W) and ``channels`` (1 for a depth map), when given, must match; a mismatch is a
    DataError naming this PFM (checked from the header, before the data is read).
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            header = f.readline().strip()
            dims = f.readline().split()
            scale_line = f.readline().strip()
            data = f.read()
    except OSError as e:
        raise DataError(path, f"cannot read PFM file: {e}") from None
    if header not in (b"PF", b"Pf"):
        raise DataError(path, f"expected 'PF' or 'Pf' header, found {header[:20]!r}", 1)
    stored = 3 if header == b"PF" else 1
    if len(dims) != 2 or not all(d.isdigit() for d in dims) or 0 in (int(dims[0]), int(dims[1])):
        raise DataError(path, f"expected 'WIDTH HEIGHT' (positive integers), found {b' '.join(dims)!r}", 2)
    width, height = int(dims[0]), int(dims[1])
    if channels is not None and channels != stored:
        found = "3 channels (PF)" if header == b"PF" else "1 channel (Pf)"
        raise DataError(path, f"has {found}; expected {channels} (a depth map is a 1-channel 'Pf' file)", 1)
    if expected_shape is not None and (height, width) != tuple(expected_shape):
        raise DataError(path, f"is {height}x{width} (HxW) but its image is {expected_shape[0]}x{expected_shape[1]}")
    try:
        scale = float(scale_line)
    except ValueError:
        raise DataError(path, f"expected a scale (negative = little endian), found {scale_line!r}", 3) from None
    if scale == 0 or not np.isfinite(scale):
        raise DataError(path, f"scale must be non-zero and finite, found {scale}", 3)
    expected = width * height * stored * 4
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "too long"
        raise DataError(path, f"{what}: {width}x{height}x{stored} float32 needs {expected} bytes, found {len(data)}")
    dtype = "<f4" if scale < 0 else ">f4"
    arr = np.frombuffer(data, dtype=dtype).reshape(height, width, stored)[::-1]
    arr = arr[..., 0] if stored == 1 else arr
    return np.ascontiguousarray(arr, dtype=np.float32)


def write_pfm(path: str | Path, array: np.ndarray, little_endian: bool = True) -> None:
    """Write (H, W) or (H, W, 3) float data as PFM (rows bottom to top), atomically."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if not (array.ndim == 2 or (array.ndim == 3 and array.shape[2] == 3)):
        raise ValueError(f"PFM holds (H, W) or (H, W, 3) arrays, got shape {array.shape}")
    header = b"PF" if array.ndim == 3 else b"Pf"
    h, w = array.shape[:2]
    data = np.ascontiguousarray(array[::-1], dtype="<f4" if little_endian else ">f4")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header + b"\n" + f"{w} {h}\n".encode() + (b"-1\n" if little_endian else b"1\n"))
        f.write(data.tobytes())


# ------------------------------------------------------------------------------------------------ PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


_PLY_END_HEADER = re.compile(rb"^end_header[ \t\r]*\n", re.MULTILINE)


@dataclass
class PointCloud:
    """Points (N, 3) float32 in world units and optional colours (N, 3) uint8 RGB."""

    xyz: np.ndarray
    rgb: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY with float32 x, y, z and (if given) uchar red, green, blue."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
        if len(rgb) != len(xyz):
            raise ValueError(f"{len(xyz)} points but {len(rgb)} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(xyz), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = xyz.T
    if rgb is not None:
        vertices["red"], vertices["green"], vertices["blue"] = rgb.T
    props = "".join(f"property {'float' if t == '<f4' else 'uchar'} {n}\n" for n, t in fields)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\n{props}end_header\n"
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())


def read_ply(path: str | Path) -> PointCloud:
    """Read the vertex element of a PLY (binary little/big endian or ASCII): x, y, z and, when present,
    red, green, blue. Elements before ``vertex`` must have fixed-size properties (as in every MVS cloud)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataError(path, f"cannot read PLY file: {e}") from None
    end = _PLY_END_HEADER.search(raw)
    if not raw.startswith(b"ply") or end is None:
        raise DataError(path, "not a PLY file (expected 'ply' ... an 'end_header' line)", 1)
    body_start = end.end()
    header_lines = raw[: end.start()].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for lineno, line in enumerate(header_lines, start=1):
        tok = line.split()
        if not tok or tok[0] in ("ply", "comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3 and _COUNT.match(tok[2]):
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements and len(tok) == 3 and tok[1] in _PLY_TYPES:
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        elif tok[0] == "property" and elements and len(tok) == 5 and tok[1] == "list":
            elements[-1][2].append((tok[-1], "list"))
        else:
            raise DataError(path, f"unsupported PLY header line {line!r}", lineno)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DataError(path, f"unsupported PLY format {fmt!r}")
    if not any(name == "vertex" for name, _, _ in elements):
        raise DataError(path, "has no vertex element")
    offset = body_start
    for name, count, props in elements:
        if name == "vertex":
            break
        if any(t == "list" for _, t in props):
            raise DataError(path, f"element {name!r} with list properties comes before 'vertex'")
        if fmt == "ascii":
            raise DataError(path, "ASCII PLY with elements before 'vertex' is not supported")
        offset += count * int(sum(np.dtype(t).itemsize for _, t in props))
    _, count, props = next(e for e in elements if e[0] == "vertex")
    names = [n for n, _ in props]
    if any(t == "list" for _, t in props) or not {"x", "y", "z"} <= set(names):
        raise DataError(path, f"vertex element needs scalar x, y, z properties, found {names}")
    if fmt == "ascii":
        text = raw[body_start:].decode("ascii", errors="replace").split("\n")
        rows = [ln.split()[: len(props)] for ln in text[:count]]
        if len(rows) != count or any(len(r) != len(props) for r in rows):
            raise DataError(path, f"expected {count} ASCII vertex rows of {len(props)} numbers")
        try:
            table = np.array(rows, dtype=np.float64).reshape(count, len(props))
        except ValueError:
            raise DataError(path, f"expected {count} ASCII vertex rows of {len(props)} numbers") from None
        cols = {n: table[:, k] for k, n in enumerate(names)}
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, order + t) for n, t in props])
        if len(raw) - offset < count * dtype.itemsize:
            raise DataError(path, f"truncated: {count} vertices need {count * dtype.itemsize} bytes")
        table = np.frombuffer(raw, dtype=dtype, count=count, offset=offset)
        cols = {n: table[n] for n in names}
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
    rgb = None
    for keys in (("red", "green", "blue"), ("r", "g", "b")):
        if set(keys) <= set(names):
            rgb = np.stack([cols[k] for k in keys], axis=1).astype(np.uint8)
            break
    return PointCloud(xyz, rgb)


# --------------------------------------------------------------------------------------------- images


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as float32 RGB in [0, 1], shape (H, W, 3) (grey images are replicated)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(path, "cannot read image (missing, empty or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def read_mask(path: str | Path, threshold: int = 10) -> np.ndarray:
    """Read a grey mask image; True where the value exceeds ``threshold`` (DTU: depth_visual > 10)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DataError(path, "cannot read mask image (missing, empty or not an image)")
    return img > threshold


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float [0, 1] -> uint8 (rounded, clipped); uint8 passes through."""
    if image.dtype == np.uint8:
        return image
    return np.clip(np.rint(np.asarray(image, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an RGB (H, W, 3) or grey (H, W) image, float in [0, 1] or uint8, atomically; the format is
    the suffix's (encoded in memory, then written: a full disk is an OutputError, never a truncated file)."""
    img = to_uint8(image)
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"write_image takes (H, W, 3) RGB or (H, W) grey images, got shape {img.shape}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    path = Path(path)
    try:
        ok, encoded = cv2.imencode(path.suffix, img)
    except cv2.error:
        ok = False
    if not ok:
        raise OutputError(path, f"cannot encode an image as {path.suffix or '(no suffix)'} for {path}")
    write_bytes_atomic(path, encoded.data)
