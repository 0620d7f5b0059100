"""common.data.io: round trips and corruptions of every format, on real files in tmp_path."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.data.io import (
    Camera,
    PairEntry,
    atomic_path,
    camera_problem,
    depth_range_problem,
    intrinsic_problem,
    principal_point_problem,
    read_cam,
    read_image,
    read_mask,
    read_pair,
    read_pfm,
    read_pfm_header,
    read_ply,
    rotation_problem,
    to_uint8,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
    write_ply,
    write_text_atomic,
)
from common.errors import DataError, OutputError

# ------------------------------------------------------------------------------------------------ cam

# A DTU-like camera; the standard file layout puts E rows on lines 2-5, K rows on 8-10, depth on line 12.
EXTRINSIC = np.array(
    [
        [0.970263, 0.00747983, 0.241939, -191.02],
        [-0.0147429, 0.999493, 0.0282234, 3.28832],
        [-0.241605, -0.030951, 0.969881, 22.5401],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
INTRINSIC = np.array([[361.54125, 0.0, 82.900625], [0.0, 360.3975, 66.383875], [0.0, 0.0, 1.0]])


def cam_lines(depth: str = "425.0 2.5") -> list[str]:
    rows = ["extrinsic"] + [" ".join(repr(float(v)) for v in r) for r in EXTRINSIC]
    rows += ["", "intrinsic"] + [" ".join(repr(float(v)) for v in r) for r in INTRINSIC]
    return rows + ["", depth]


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def cam_error(tmp_path: Path, lines: list[str], depth_format: str = "interval", check_depth: bool = False) -> DataError:
    path = write_lines(tmp_path / "cam.txt", lines)
    with pytest.raises(DataError) as info:
        read_cam(path, depth_format=depth_format, check_depth=check_depth)
    assert str(info.value).startswith(f"{path}")
    return info.value


@pytest.mark.parametrize(
    "depth_num, depth_max",
    [(None, None), (192, None), (192, 931.15)],
    ids=["2 fields", "3 fields", "4 fields"],
)
def test_cam_round_trip_interval(tmp_path: Path, depth_num: int | None, depth_max: float | None) -> None:
    cam = Camera(EXTRINSIC, INTRINSIC, 425.0, 2.5, depth_num, depth_max)
    write_cam(tmp_path / "c.txt", cam)
    fields = (tmp_path / "c.txt").read_text().splitlines()[11].split()
    assert len(fields) == 2 + (depth_num is not None) + (depth_max is not None)
    back = read_cam(tmp_path / "c.txt")
    np.testing.assert_allclose(back.extrinsic, EXTRINSIC, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(back.intrinsic, INTRINSIC, rtol=1e-9)
    assert (back.depth_min, back.depth_interval, back.depth_num, back.depth_max) == (425.0, 2.5, depth_num, depth_max)


def test_cam_round_trip_min_max(tmp_path: Path) -> None:
    cam = Camera(EXTRINSIC, INTRINSIC, 425.0, None, None, 935.0)
    write_cam(tmp_path / "c.txt", cam)
    assert (tmp_path / "c.txt").read_text().splitlines()[11].split() == ["425", "935"]
    back = read_cam(tmp_path / "c.txt", depth_format="min_max")
    assert (back.depth_min, back.depth_interval, back.depth_max) == (425.0, None, 935.0)
    assert back.depth_end(192) == 935.0


def test_cam_reads_the_reference_layout_by_hand(tmp_path: Path) -> None:
    """A cam file as DTU ships it (trailing spaces, no final newline) reads the documented values."""
    text = "extrinsic\n1 0 0 0 \n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n2 0 3\n0 4 5\n0 0 1\n\n425.0 2.5"
    (tmp_path / "c.txt").write_text(text)
    cam = read_cam(tmp_path / "c.txt")
    np.testing.assert_array_equal(cam.extrinsic, np.eye(4))
    np.testing.assert_array_equal(cam.intrinsic, [[2, 0, 3], [0, 4, 5], [0, 0, 1]])
    assert (cam.depth_min, cam.depth_interval, cam.depth_num, cam.depth_max) == (425.0, 2.5, None, None)


def test_cam_warns_when_interval_looks_like_max(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "cam.txt", cam_lines("425.0 935.0"))
    with pytest.warns(UserWarning, match="depth_format='min_max'") as record:
        cam = read_cam(path)
    assert f"{path}:12:" in str(record[0].message)
    assert cam.depth_interval == 935.0  # warned about, never reinterpreted
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_cam(write_lines(tmp_path / "dtu.txt", cam_lines("425.0 2.5")))
        read_cam(path, depth_format="min_max")


def test_cam_three_row_extrinsic(tmp_path: Path) -> None:
    lines = cam_lines()
    del lines[4]
    e = cam_error(tmp_path, lines)
    assert e.line == 5 and ":5:" in str(e)
    assert "expected 4 rows of 4 numbers in the extrinsic block, found 3" in str(e)


def test_cam_non_numeric_entry(tmp_path: Path) -> None:
    lines = cam_lines()
    lines[2] = "0.1 0.9 abc 3.2"
    e = cam_error(tmp_path, lines)
    assert e.line == 3 and ":3:" in str(e)
    assert "expected 4 numbers (row 2 of the extrinsic block)" in str(e) and "abc" in str(e)


def test_cam_wrong_count_in_intrinsic_row(tmp_path: Path) -> None:
    lines = cam_lines()
    lines[8] = "0 360.3975"
    e = cam_error(tmp_path, lines)
    assert e.line == 9 and "expected 3 numbers (row 2 of the intrinsic block)" in str(e)


@pytest.mark.parametrize("bad", ["nan", "inf", "-Inf"])
def test_cam_non_finite_matrix(tmp_path: Path, bad: str) -> None:
    lines = cam_lines()
    lines[3] = f"-0.241605 -0.030951 {bad} 22.5401"
    e = cam_error(tmp_path, lines)
    assert e.line == 4 and "the extrinsic matrix has non-finite entries" in str(e)


def test_cam_bad_last_extrinsic_row(tmp_path: Path) -> None:
    lines = cam_lines()
    lines[4] = "0 0 1 1"
    e = cam_error(tmp_path, lines)
    assert e.line == 5 and "extrinsic last row must be 0 0 0 1" in str(e)


def test_cam_singular_rotation(tmp_path: Path) -> None:
    lines = cam_lines()
    lines[1:4] = ["1 0 0 0", "1 0 0 0", "0 0 1 0"]
    e = cam_error(tmp_path, lines)
    assert e.line == 2 and "rotation" in str(e) and "singular or not orthonormal" in str(e)


def test_cam_singular_intrinsic(tmp_path: Path) -> None:
    lines = cam_lines()
    lines[7:10] = ["361.5 0 82.9", "0 0 66.4", "0 0 1"]
    e = cam_error(tmp_path, lines)
    assert e.line == 8 and "intrinsic matrix K is singular" in str(e)


def test_cam_reflection_is_refused_naming_the_rotation(tmp_path: Path) -> None:
    """A flipped axis (det -1, still orthonormal), as a buggy converter writes it."""
    lines = cam_lines()
    lines[2] = " ".join(repr(-float(v)) for v in EXTRINSIC[1, :3]) + f" {float(EXTRINSIC[1, 3])!r}"
    e = cam_error(tmp_path, lines)
    assert e.line == 2 and "determinant -1.0000: a reflection (a flipped axis)" in str(e)


@pytest.mark.parametrize(
    "row, text, line, expected",
    [
        (7, "-361.54125 0 82.900625", 8, "focal length fx (K[0][0]) must be positive, found -361.54125"),
        (8, "0 -360.3975 66.383875", 9, "intrinsic row 2 must be '0 fy cy' with fy > 0"),
        (8, "0.5 360.3975 66.383875", 9, "intrinsic row 2 must be '0 fy cy'"),
        (9, "0 0 2", 10, "intrinsic last row must be 0 0 1, found [0.0, 0.0, 2.0]"),
        (9, "0.001 0 1", 10, "intrinsic last row must be 0 0 1"),
    ],
)
def test_cam_intrinsic_must_be_a_pinhole_k(tmp_path: Path, row: int, text: str, line: int, expected: str) -> None:
    lines = cam_lines()
    lines[row] = text
    e = cam_error(tmp_path, lines)
    assert e.line == line and expected in str(e)


def test_cam_skew_and_an_off_centre_principal_point_are_read(tmp_path: Path) -> None:
    """K's skew may be any number; cx, cy anywhere (the image size is the scene checks' to know)."""
    lines = cam_lines()
    lines[7] = "361.54125 0.75 150.5"
    assert read_cam(write_lines(tmp_path / "cam.txt", lines)).intrinsic[0, 1] == 0.75


def test_cam_text_after_the_depth_line_is_refused_whitespace_is_not(tmp_path: Path) -> None:
    e = cam_error(tmp_path, [*cam_lines(), "", "192 extra"])
    assert e.line == 14 and "text after the depth line (line 12): '192 extra'" in str(e)
    read_cam(write_lines(tmp_path / "spaces.txt", [*cam_lines(), "   ", "", "\t"]))


# The published conventions, each read as is: DTU (a MVSNet training cam, K at 160x128: EXTRINSIC and
# INTRINSIC above), BlendedMVS (768x576, K centred at (383.5, 287.5), 4 depth fields; values in its format
# and precision, not one released file), a COLMAP-derived cam (colmap2mvsnet's file: the principal point
# far off centre, as a cropped or decentred sensor gives, pixel centres at integers).
BLENDEDMVS = [
    "extrinsic",
    "-0.951916 0.303618 -0.040997 -15.4539",
    "-0.270396 -0.898233 -0.346532 42.5054",
    "-0.141028 -0.317818 0.937603 11.8698",
    "0.0 0.0 0.0 1.0",
    "",
    "intrinsic",
    "596.886 0.0 383.5",
    "0.0 596.886 287.5",
    "0.0 0.0 1.0",
    "",
    "60.1226 0.403532 192 137.599",
]
COLMAP = [
    "extrinsic",
    "0.999848 0.0 0.0174524 -0.52",
    "0.0 1.0 0.0 0.13",
    "-0.0174524 0.0 0.999848 4.2",
    "0 0 0 1",
    "",
    "intrinsic",
    "1158.4 0 1210.7",
    "0 1161.9 380.2",
    "0 0 1",
    "",
    "1.25 0.021 192 5.3",
]


@pytest.mark.parametrize(
    "lines, size", [(cam_lines(), (160, 128)), (BLENDEDMVS, (768, 576)), (COLMAP, (1920, 1080))],
    ids=["dtu", "blendedmvs", "colmap-off-centre"],
)  # fmt: skip
def test_published_cams_are_read_and_pass_every_check(tmp_path: Path, lines: list[str], size: tuple[int, int]) -> None:
    cam = read_cam(write_lines(tmp_path / "cam.txt", lines), check_depth=True)
    assert principal_point_problem(cam.intrinsic, size) is None
    assert camera_problem(cam.extrinsic, cam.intrinsic, size) is None


def test_the_official_casmvsnet_fixture_cams_pass_every_check(casmvsnet_fixture: dict) -> None:
    height, width = casmvsnet_fixture["imgs"].shape[-2:]
    for views in casmvsnet_fixture["proj_matrices"]["stage3"].double().numpy():
        for matrices in views:
            assert camera_problem(matrices[0], matrices[1, :3, :3], (width, height)) is None


def test_rotation_problem_tells_a_reflection_from_a_non_rotation() -> None:
    flip = np.diag([1.0, -1.0, 1.0])
    assert rotation_problem(EXTRINSIC[:3, :3]) is None
    assert "a reflection" in rotation_problem(EXTRINSIC[:3, :3] @ flip)
    assert "singular or not orthonormal" in rotation_problem(EXTRINSIC[:3, :3] * 1.1)
    assert rotation_problem(EXTRINSIC[:3, :3], tolerance=1e-9) is not None  # printed to 6 digits only
    assert intrinsic_problem(INTRINSIC) is None


@pytest.mark.parametrize(
    "cx, cy, expected",
    [
        (82.9, 66.38, None),
        (-0.5, 127.5, None),  # the image's edges (pixel centres at integers)
        (170.0, 66.0, (0, "principal point cx = 170 lies 10.5 px outside the 160x128 image", False)),
        (80.0, -20.0, (1, "principal point cy = -20 lies 19.5 px outside the 160x128 image", False)),
        (331.6, 66.0, (0, "principal point cx = 331.6 lies", True)),  # K at 4x the image: a missed rescale
    ],
)
def test_principal_point_inside_warned_just_outside_refused_far_outside(
    cx: float, cy: float, expected: tuple | None
) -> None:
    k = np.array([[361.5, 0, cx], [0, 360.4, cy], [0, 0, 1]])
    found = principal_point_problem(k, (160, 128))
    if expected is None:
        assert found is None
    else:
        assert found[0] == expected[0] and found[1].startswith(expected[1]) and found[2] is expected[2], found


def test_cam_missing_depth_line(tmp_path: Path) -> None:
    e = cam_error(tmp_path, cam_lines()[:10])
    assert e.line == 11 and "missing depth line 'DEPTH_MIN DEPTH_INTERVAL" in str(e)


@pytest.mark.parametrize(
    "depth, expected",
    [
        ("425.0", "expected 2 to 4 finite depth fields"),
        ("425.0 2.5 192 931 7", "expected 2 to 4 finite depth fields"),
        ("425.0 nan", "expected 2 to 4 finite depth fields"),
        ("425.0 2.5 19.5", "DEPTH_NUM must be a positive integer"),
        ("425.0 2.5 0", "DEPTH_NUM must be a positive integer"),
        ("425.0 two", "expected numbers (DEPTH_MIN DEPTH_INTERVAL"),
    ],
)
def test_cam_bad_depth_line(tmp_path: Path, depth: str, expected: str) -> None:
    e = cam_error(tmp_path, cam_lines(depth))
    assert e.line == 12 and expected in str(e)


@pytest.mark.parametrize(
    "depth, depth_format, expected",
    [
        ("425.0 -2.5", "interval", "DEPTH_INTERVAL must be positive, found -2.5"),
        ("425.0 0", "interval", "DEPTH_INTERVAL must be positive, found 0.0"),
        ("948.9778 2.43 192 457", "interval", "DEPTH_MAX 457.0 must exceed DEPTH_MIN 948.9778"),
        ("425.0 2.5 192 425.0", "interval", "DEPTH_MAX 425.0 must exceed DEPTH_MIN 425.0"),
        ("-425.0 2.5", "interval", "DEPTH_MIN must be positive"),
        ("0 2.5 192", "interval", "DEPTH_MIN must be positive"),
        ("425.0 2.5 192 inf", "interval", "expected 2 to 4 finite depth fields"),
        ("935.0 425.0", "min_max", "DEPTH_MAX 425.0 must exceed DEPTH_MIN 935.0"),
        ("-1 425.0", "min_max", "DEPTH_MIN must be positive"),
    ],
)
def test_cam_depth_range_must_make_sense(tmp_path: Path, depth: str, depth_format: str, expected: str) -> None:
    e = cam_error(tmp_path, cam_lines(depth), depth_format=depth_format, check_depth=True)
    assert e.line == 12 and expected in str(e) and e.path == tmp_path / "cam.txt"
    if "finite" not in expected:  # without check_depth the pose is read (it can still serve as a source)
        cam = read_cam(tmp_path / "cam.txt", depth_format=depth_format)
        assert expected in (depth_range_problem(cam) or "")


def test_cam_min_max_needs_two_fields(tmp_path: Path) -> None:
    e = cam_error(tmp_path, cam_lines("425.0 2.5 192"), depth_format="min_max")
    assert e.line == 12 and "DEPTH_MIN DEPTH_MAX" in str(e)


def test_cam_missing_intrinsic(tmp_path: Path) -> None:
    lines = cam_lines()
    lines[6] = "intrinsics"
    e = cam_error(tmp_path, lines)
    assert e.line == 6 and "no 'intrinsic' line" in str(e) and "intrinsic 3x3" in str(e)


def test_cam_missing_extrinsic(tmp_path: Path) -> None:
    e = cam_error(tmp_path, cam_lines()[5:])
    assert e.line == 1 and "no 'extrinsic' line" in str(e)


def test_cam_unreadable(tmp_path: Path) -> None:
    (tmp_path / "cam.txt").write_bytes(b"\xff\xfe\x00extrinsic")
    with pytest.raises(DataError, match="cannot read cam file"):
        read_cam(tmp_path / "cam.txt")
    with pytest.raises(DataError, match="cannot read cam file"):
        read_cam(tmp_path / "missing.txt")


def test_write_cam_refuses_max_without_num(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="DEPTH_MAX only after DEPTH_NUM"):
        write_cam(tmp_path / "c.txt", Camera(EXTRINSIC, INTRINSIC, 425.0, 2.5, None, 931.0))
    assert not list(tmp_path.iterdir())


def test_camera_scaled() -> None:
    cam = Camera(EXTRINSIC, INTRINSIC, 425.0, 2.5)
    s = cam.scaled(0.5, 0.25, crop_x=3.0, crop_y=2.0)
    fx, fy, cx, cy = 361.54125, 360.3975, 82.900625, 66.383875
    expected = [[fx * 0.5, 0.0, cx * 0.5 - 3.0], [0.0, fy * 0.25, cy * 0.25 - 2.0], [0.0, 0.0, 1.0]]
    np.testing.assert_allclose(s.intrinsic, expected, rtol=1e-15)
    np.testing.assert_array_equal(s.extrinsic, EXTRINSIC)
    np.testing.assert_array_equal(cam.intrinsic, INTRINSIC)  # the original is untouched
    assert (s.depth_min, s.depth_interval) == (425.0, 2.5)


def test_camera_projection_and_center() -> None:
    cam = Camera(EXTRINSIC, INTRINSIC, 425.0, 2.5)
    world = np.array([10.0, -20.0, 600.0])
    cam_pt = EXTRINSIC[:3, :3] @ world + EXTRINSIC[:3, 3]
    u = INTRINSIC[0, 0] * cam_pt[0] / cam_pt[2] + INTRINSIC[0, 2]
    v = INTRINSIC[1, 1] * cam_pt[1] / cam_pt[2] + INTRINSIC[1, 2]
    p = cam.projection @ np.append(world, 1.0)
    np.testing.assert_allclose([p[0] / p[2], p[1] / p[2], p[2], p[3]], [u, v, cam_pt[2], 1.0], rtol=1e-12)
    # The centre maps to the camera-frame origin.
    np.testing.assert_allclose(EXTRINSIC @ np.append(cam.center, 1.0), [0, 0, 0, 1], atol=1e-9)


def test_camera_depth_end() -> None:
    cam = Camera(EXTRINSIC, INTRINSIC, 425.0, 2.5)
    assert cam.depth_end(192, interval_scale=1.06) == pytest.approx(425.0 + 2.5 * 1.06 * 191)  # 931.15
    assert cam.depth_end(192) == pytest.approx(902.5)
    assert Camera(EXTRINSIC, INTRINSIC, 425.0, None, None, 935.0).depth_end(48) == 935.0


# ----------------------------------------------------------------------------------------------- pair


def test_pair_round_trip(tmp_path: Path) -> None:
    entries = [
        PairEntry(0, (1, 2), (1024.5, 3.25)),
        PairEntry(1, (2,), (7.0,)),
        PairEntry(2, (0,), (0.125,)),
    ]
    write_pair(tmp_path / "pair.txt", entries)
    assert (tmp_path / "pair.txt").read_text() == "3\n0\n2 1 1024.5 2 3.25\n1\n1 2 7\n2\n1 0 0.125\n"
    assert read_pair(tmp_path / "pair.txt") == entries
    assert read_pair(tmp_path / "pair.txt", num_views=3) == entries


def pair_error(tmp_path: Path, text: str, num_views: int | None = None, require_sources: bool = False) -> DataError:
    path = tmp_path / "pair.txt"
    path.write_text(text)
    with pytest.raises(DataError) as info:  # never a bare IndexError / ValueError
        read_pair(path, num_views=num_views, require_sources=require_sources)
    assert str(info.value).startswith(f"{path}")
    return info.value


def test_pair_header_disagrees_with_entries(tmp_path: Path) -> None:
    e = pair_error(tmp_path, "3\n0\n1 1 2.0\n1\n1 0 2.0\n")
    assert e.line == 1 and "header says 3 views, so 6 lines" in str(e) and "found 4" in str(e)


def test_pair_count_disagrees_with_tokens(tmp_path: Path) -> None:
    e = pair_error(tmp_path, "2\n0\n2 1 2.0\n1\n1 0 2.0\n")
    assert e.line == 3 and "says 2 source views, so 4 numbers should follow; found 2" in str(e)


def test_pair_source_view_does_not_exist(tmp_path: Path) -> None:
    e = pair_error(tmp_path, "2\n0\n1 5 2.0\n1\n1 0 2.0\n")
    assert e.line == 3 and "source view 5 does not exist (there are 2 views)" in str(e)
    e = pair_error(tmp_path, "2\n0\n1 -1 2.0\n1\n1 0 2.0\n")
    assert e.line == 3 and "source view -1 does not exist" in str(e)


def test_pair_views_beyond_num_views(tmp_path: Path) -> None:
    text = "3\n0\n1 2 2.0\n1\n1 0 2.0\n2\n1 0 1.0\n"
    assert len(read_pair(write_lines(tmp_path / "ok.txt", text.splitlines()))) == 3
    e = pair_error(tmp_path, text, num_views=2)
    assert e.line == 3 and "source view 2 does not exist (there are 2 views)" in str(e)
    e = pair_error(tmp_path, "3\n0\n1 1 2.0\n1\n1 0 2.0\n2\n1 0 1.0\n", num_views=2)
    assert e.line == 6 and "view 2 does not exist (there are 2 views)" in str(e)


PAIR_CONTENT_PROBLEMS = [
    ("3\n0\n1 1 2.0\n0\n1 2 2.0\n2\n1 0 1.0\n", 4, "view 0 has a second entry (the first is at line 2)"),
    ("3\n0\n2 1 2.0 0 1.0\n1\n1 0 2.0\n2\n1 0 1.0\n", 3, "view 0 is listed among its own source views"),
    ("3\n0\n2 1 2.0 1 1.0\n1\n1 0 2.0\n2\n1 0 1.0\n", 3, "source view 1 is listed twice for view 0"),
    ("3\n0\n1 1 nan\n1\n1 0 2.0\n2\n1 0 1.0\n", 3, "view 0 has a non-finite source score"),
    ("3\n0\n1 7 2.0\n1\n1 0 2.0\n2\n1 0 1.0\n", 3, "source view 7 does not exist"),
]


@pytest.mark.parametrize("text, line, expected", PAIR_CONTENT_PROBLEMS)
def test_pair_content_problems(tmp_path: Path, text: str, line: int, expected: str) -> None:
    e = pair_error(tmp_path, text)
    assert e.line == line and expected in str(e)


@pytest.mark.parametrize("text, line, expected", PAIR_CONTENT_PROBLEMS)
def test_pair_skip_bad_drops_the_entry_with_a_warning(tmp_path: Path, text: str, line: int, expected: str) -> None:
    path = tmp_path / "pair.txt"
    path.write_text(text)
    with pytest.warns(UserWarning) as caught:
        entries = read_pair(path, skip_bad=True)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert message.startswith(f"{path}:{line}: ") and expected in message and message.endswith("; entry dropped")
    assert len(entries) == 2 and all(e.sources and e.ref not in e.sources for e in entries)


def test_pair_entry_without_sources(tmp_path: Path) -> None:
    """Kept with a warning by default (datasets skip such a reference); a content problem when required."""
    path = tmp_path / "pair.txt"
    path.write_text("3\n0\n1 1 2.0\n1\n0\n2\n1 0 1.0\n")
    with pytest.warns(UserWarning, match=rf"^{path}:5: view 1 has no source views; it is no reference view$"):
        assert read_pair(path)[1] == PairEntry(1, (), ())
    e = pair_error(tmp_path, path.read_text(), require_sources=True)
    assert e.line == 5 and "view 1 has no source views" in str(e)
    with pytest.warns(UserWarning, match=rf"^{path}:5: view 1 has no source views; entry dropped$"):
        assert [e.ref for e in read_pair(path, skip_bad=True, require_sources=True)] == [0, 2]


def test_pair_skip_bad_keeps_layout_errors(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "pair.txt", ["3", "0", "1 1 2.0"])
    with pytest.raises(DataError, match="header says 3 views"):
        read_pair(path, skip_bad=True)


@pytest.mark.parametrize(
    "text, line, expected",
    [
        ("", 1, "empty pair file"),
        ("two\n0\n1 1 2.0\n1\n1 0 2.0\n", 1, "expected the number of views"),
        ("\u00b2\n0\n1 1 2.0\n1\n1 0 2.0\n", 1, "expected the number of views"),  # '²'.isdigit() is True
        ("2\nx\n1 1 2.0\n1\n1 0 2.0\n", 2, "expected a reference view id"),
        ("2\n0\nten 1 2.0\n1\n1 0 2.0\n", 3, "expected 'N id score ...'"),
        ("2\n0\n1 one 2.0\n1\n1 0 2.0\n", 3, "expected integer ids and numeric scores"),
        ("2\n0\n1 1.5 2.0\n1\n1 0 2.0\n", 3, "expected integer ids and numeric scores"),
        ("2\n0\n1 1 high\n1\n1 0 2.0\n", 3, "expected integer ids and numeric scores"),
        ("2\n0\n1 1_0 2.0\n1\n1 0 2.0\n", 3, "expected integer ids and numeric scores"),  # int('1_0') == 10
    ],
)
def test_pair_non_numeric_tokens(tmp_path: Path, text: str, line: int, expected: str) -> None:
    e = pair_error(tmp_path, text)
    assert e.line == line and expected in str(e)


# ------------------------------------------------------------------------------------------------ PFM


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (5, 7, 3)])
def test_pfm_round_trip(tmp_path: Path, shape: tuple[int, ...], little_endian: bool) -> None:
    data = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    data[0, 0] = np.nan  # PFM depth maps may hold NaN/inf; they pass through
    write_pfm(tmp_path / "d.pfm", data, little_endian=little_endian)
    header = (tmp_path / "d.pfm").read_bytes()[:16].split(b"\n")
    assert header[:3] == [b"PF" if len(shape) == 3 else b"Pf", b"7 5", b"-1" if little_endian else b"1"]
    back = read_pfm(tmp_path / "d.pfm", expected_shape=(5, 7))
    assert back.dtype == np.float32 and back.shape == shape and back.flags.c_contiguous
    np.testing.assert_array_equal(back, data)


@pytest.mark.parametrize("scale, dtype", [(b"-1.0", "<f4"), (b"1.0", ">f4")])
def test_pfm_rows_are_stored_bottom_to_top(tmp_path: Path, scale: bytes, dtype: str) -> None:
    top_to_bottom = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]], dtype=np.float32)  # 3 rows, 2 columns
    stored = b"".join(struct.pack(dtype[0] + "ff", *row) for row in top_to_bottom[::-1])  # last row first
    (tmp_path / "hand.pfm").write_bytes(b"Pf\n2 3\n" + scale + b"\n" + stored)
    np.testing.assert_array_equal(read_pfm(tmp_path / "hand.pfm"), top_to_bottom)
    write_pfm(tmp_path / "ours.pfm", top_to_bottom, little_endian=dtype == "<f4")
    assert (tmp_path / "ours.pfm").read_bytes().endswith(stored)


def test_pfm_three_channel_layout_by_hand(tmp_path: Path) -> None:
    # Two pixels in one row, channels interleaved: (r, g, b) per pixel.
    (tmp_path / "rgb.pfm").write_bytes(b"PF\n2 1\n-1\n" + struct.pack("<6f", 1, 2, 3, 4, 5, 6))
    np.testing.assert_array_equal(read_pfm(tmp_path / "rgb.pfm"), [[[1, 2, 3], [4, 5, 6]]])


def pfm_error(tmp_path: Path, raw: bytes, expected_shape: tuple[int, int] | None = None) -> DataError:
    path = tmp_path / "bad.pfm"
    path.write_bytes(raw)
    with pytest.raises(DataError) as info:
        read_pfm(path, expected_shape=expected_shape)
    assert str(info.value).startswith(f"{path}")
    return info.value


PFM_BODY = struct.pack("<6f", *range(6))


@pytest.mark.parametrize(
    "raw, line, expected",
    [
        (b"Pf\n2 3\n-1\n" + PFM_BODY[:-4], None, "truncated: 2x3x1 float32 needs 24 bytes, found 20"),
        (b"Pf\n2 3\n-1\n" + PFM_BODY + b"\0\0\0\0", None, "too long: 2x3x1 float32 needs 24 bytes, found 28"),
        (b"PF\n2 3\n-1\n" + PFM_BODY, None, "truncated: 2x3x3 float32"),
        (b"P6\n2 3\n-1\n" + PFM_BODY, 1, "expected 'PF' or 'Pf' header"),
        (b"", 1, "expected 'PF' or 'Pf' header"),
        (b"Pf\n2 x\n-1\n" + PFM_BODY, 2, "expected 'WIDTH HEIGHT'"),
        (b"Pf\n6\n-1\n" + PFM_BODY, 2, "expected 'WIDTH HEIGHT'"),
        (b"Pf\n0 3\n-1\n", 2, "expected 'WIDTH HEIGHT' (positive integers)"),
        (b"Pf\n-2 3\n-1\n" + PFM_BODY, 2, "expected 'WIDTH HEIGHT'"),
        (b"Pf\n2 3\n0\n" + PFM_BODY, 3, "scale must be non-zero and finite"),
        (b"Pf\n2 3\nnan\n" + PFM_BODY, 3, "scale must be non-zero and finite"),
        (b"Pf\n2 3\nbig\n" + PFM_BODY, 3, "expected a scale"),
    ],
)
def test_pfm_corruptions(tmp_path: Path, raw: bytes, line: int | None, expected: str) -> None:
    e = pfm_error(tmp_path, raw)
    assert e.line == line and expected in str(e)


def test_pfm_expected_shape_mismatch(tmp_path: Path) -> None:
    e = pfm_error(tmp_path, b"Pf\n2 3\n-1\n" + PFM_BODY, expected_shape=(4, 2))
    assert "is 3x2 (HxW) but its image is 4x2" in str(e)


def test_pfm_missing_file_and_bad_write_shape(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot read PFM file"):
        read_pfm(tmp_path / "missing.pfm")
    with pytest.raises(ValueError, match=r"\(H, W\) or \(H, W, 3\)"):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 3, 2)))
    assert not (tmp_path / "x.pfm").exists()


# ------------------------------------------------------------------------------------------------ PLY


@pytest.mark.parametrize("with_colour", [True, False])
def test_ply_round_trip(tmp_path: Path, with_colour: bool) -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32) * 100
    rgb = rng.integers(0, 256, size=(50, 3), dtype=np.uint8) if with_colour else None
    write_ply(tmp_path / "c.ply", xyz, rgb)
    cloud = read_ply(tmp_path / "c.ply")
    assert len(cloud) == 50 and cloud.xyz.dtype == np.float32
    np.testing.assert_array_equal(cloud.xyz, xyz)
    if with_colour:
        np.testing.assert_array_equal(cloud.rgb, rgb)
    else:
        assert cloud.rgb is None


def test_ply_zero_points(tmp_path: Path) -> None:
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    cloud = read_ply(tmp_path / "empty.ply")
    assert len(cloud) == 0 and cloud.xyz.shape == (0, 3) and cloud.rgb.shape == (0, 3)
    ascii_text = (
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    (tmp_path / "empty_ascii.ply").write_text(ascii_text)
    cloud = read_ply(tmp_path / "empty_ascii.ply")
    assert len(cloud) == 0 and cloud.xyz.shape == (0, 3) and cloud.rgb is None


ASCII_PLY = """ply
format ascii 1.0
comment written by hand
element vertex 3
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
element face 1
property list uchar int vertex_indices
end_header
1.5 -2 3e2 255 0 7
0 0 0 1 2 3
-1.25 4 .5 10 20 30
3 0 1 2
"""


def test_ply_ascii_by_hand(tmp_path: Path) -> None:
    (tmp_path / "a.ply").write_text(ASCII_PLY)
    cloud = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(cloud.xyz, [[1.5, -2, 300], [0, 0, 0], [-1.25, 4, 0.5]])
    np.testing.assert_array_equal(cloud.rgb, [[255, 0, 7], [1, 2, 3], [10, 20, 30]])


def test_ply_ascii_short_row(tmp_path: Path) -> None:
    (tmp_path / "a.ply").write_text(ASCII_PLY.replace("0 0 0 1 2 3", "0 0 0 1 2"))
    with pytest.raises(DataError, match="expected 3 ASCII vertex rows of 6 numbers"):
        read_ply(tmp_path / "a.ply")
    (tmp_path / "a.ply").write_text(ASCII_PLY.replace("0 0 0 1 2 3", "0 zero 0 1 2 3"))
    with pytest.raises(DataError, match="expected 3 ASCII vertex rows of 6 numbers"):
        read_ply(tmp_path / "a.ply")


def test_ply_big_endian_by_hand(tmp_path: Path) -> None:
    header = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar r\nproperty uchar g\nproperty uchar b\nend_header\n"
    )
    body = struct.pack(">dddBBB", 1.0, 2.0, -3.5, 9, 8, 7) + struct.pack(">dddBBB", 1e3, 0.25, 6.0, 0, 128, 255)
    (tmp_path / "be.ply").write_bytes(header.encode() + body)
    cloud = read_ply(tmp_path / "be.ply")
    np.testing.assert_array_equal(cloud.xyz, [[1, 2, -3.5], [1000, 0.25, 6]])
    np.testing.assert_array_equal(cloud.rgb, [[9, 8, 7], [0, 128, 255]])


def binary_ply(vertices: np.ndarray, before: str = "", after: str = "") -> bytes:
    """Little-endian PLY with float x, y, z vertices; ``before``/``after`` add header lines for other elements."""
    head = "ply\nformat binary_little_endian 1.0\n" + before
    head += f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
    return (head + after + "end_header\n").encode() + np.asarray(vertices, "<f4").tobytes()


def test_ply_face_element_after_vertex(tmp_path: Path) -> None:
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    faces = struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B3i", 3, 1, 2, 3)
    raw = binary_ply(xyz, after="element face 2\nproperty list uchar int vertex_indices\n") + faces
    (tmp_path / "mesh.ply").write_bytes(raw)
    cloud = read_ply(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(cloud.xyz, xyz)
    assert cloud.rgb is None


def test_ply_fixed_size_element_before_vertex(tmp_path: Path) -> None:
    xyz = np.arange(6, dtype=np.float32).reshape(2, 3)
    before = "element camera 1\nproperty float view_px\nproperty int view_py\n"
    raw = binary_ply(xyz, before=before)
    head, body = raw.split(b"end_header\n")
    (tmp_path / "c.ply").write_bytes(head + b"end_header\n" + struct.pack("<fi", 9.0, 7) + body)
    np.testing.assert_array_equal(read_ply(tmp_path / "c.ply").xyz, xyz)


@pytest.mark.parametrize(
    "raw, expected",
    [
        (binary_ply(np.zeros((4, 3)))[:-5], "truncated: 4 vertices need 48 bytes"),
        (b"ply\nformat binary_little_endian 1.0\nelement face 0\nend_header\n", "has no vertex element"),
        (b"PLY\nend_header\n", "not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nend_header", "not a PLY file"),  # no newline after end_header
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty\nend_header\n", "unsupported PLY header line"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty list\nend_header\n", "unsupported PLY header line"),
        (b"ply\nformat ascii 1.0\nelement vertex \xc2\xb2\nend_header\n", "unsupported PLY header line"),
        (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "unsupported PLY header line"),
        (b"ply\nformat binary_middle 1.0\nelement vertex 0\nend_header\n", "unsupported PLY format"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n", "needs scalar x, y, z"),
        (
            binary_ply(np.zeros((1, 3)), before="element cam 1\nproperty list uchar int ids\n"),
            "with list properties comes before 'vertex'",
        ),
    ],
)
def test_ply_corruptions(tmp_path: Path, raw: bytes, expected: str) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(raw)
    with pytest.raises(DataError) as info:
        read_ply(path)
    assert str(info.value).startswith(f"{path}") and expected in str(info.value)


def test_ply_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot read PLY file"):
        read_ply(tmp_path / "missing.ply")


# --------------------------------------------------------------------------------------------- images


def test_image_round_trip_is_exact_for_uint8(tmp_path: Path) -> None:
    rgb = np.random.default_rng(2).integers(0, 256, size=(6, 9, 3), dtype=np.uint8)
    write_image(tmp_path / "x.png", rgb)
    back = read_image(tmp_path / "x.png")
    assert back.dtype == np.float32 and back.shape == (6, 9, 3) and back.min() >= 0 and back.max() <= 1
    np.testing.assert_array_equal(to_uint8(back), rgb)
    # Channel order: the file is BGR on disk, so OpenCV reading it raw sees the channels reversed.
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "x.png"))[..., ::-1], rgb)
    write_image(tmp_path / "y.png", back)  # float [0, 1] writes back to the same bytes
    np.testing.assert_array_equal(to_uint8(read_image(tmp_path / "y.png")), rgb)


def test_grey_image_and_mask(tmp_path: Path) -> None:
    grey = np.array([[0, 10, 11], [200, 255, 5]], dtype=np.uint8)
    write_image(tmp_path / "m.png", grey)
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), grey > 10)
    np.testing.assert_array_equal(to_uint8(read_image(tmp_path / "m.png")), np.repeat(grey[..., None], 3, axis=2))


def test_to_uint8_rounds_and_clips() -> None:
    np.testing.assert_array_equal(
        to_uint8(np.array([-0.5, 0.0, 0.5 / 255, 0.6 / 255, 1.0, 7.0])), [0, 0, 0, 1, 255, 255]
    )


def test_unreadable_image(tmp_path: Path) -> None:
    (tmp_path / "fake.png").write_text("not an image")
    for name in ("fake.png", "missing.png"):
        with pytest.raises(DataError, match="cannot read image") as info:
            read_image(tmp_path / name)
        assert str(info.value).startswith(str(tmp_path / name))
    with pytest.raises(DataError, match="cannot read mask image"):
        read_mask(tmp_path / "fake.png")


def test_write_image_unknown_format_is_an_output_error(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match=r"cannot encode an image as \.xyz for .*x\.xyz"):
        write_image(tmp_path / "x.xyz", np.zeros((4, 4, 3), np.uint8))
    assert not list(tmp_path.iterdir())


def test_atomic_path_turns_os_errors_into_output_errors(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(
        OutputError, match=rf"^a file is in the way of folder {tmp_path}/file while writing {tmp_path}/file/a\.txt$"
    ):
        write_text_atomic(tmp_path / "file" / "a.txt", "y")
    (tmp_path / "folder.txt").mkdir()
    with pytest.raises(OutputError, match=rf"^is a directory while writing {tmp_path}/folder\.txt$"):
        write_text_atomic(tmp_path / "folder.txt", "y")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "folder.txt"]


def test_write_image_refuses_bad_shape(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="got shape"):
        write_image(tmp_path / "x.png", np.zeros((4, 4, 4), np.uint8))
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------------------------- atomic


def test_atomic_path_on_exception_keeps_destination_and_leaves_no_temp(tmp_path: Path) -> None:
    dest = tmp_path / "out" / "result.txt"
    write_text_atomic(dest, "old")
    with pytest.raises(RuntimeError, match="boom"), atomic_path(dest) as tmp:
        assert tmp.parent == dest.parent and tmp.suffix == ".txt" and tmp.name.startswith(".")
        tmp.write_text("half-written")
        raise RuntimeError("boom")
    assert dest.read_text() == "old"
    assert [p.name for p in dest.parent.iterdir()] == ["result.txt"]


def test_atomic_path_creates_nothing_on_exception(tmp_path: Path) -> None:
    dest = tmp_path / "new.pfm"
    with pytest.raises(RuntimeError), atomic_path(dest) as tmp:
        tmp.write_bytes(b"x")
        raise RuntimeError("fail")
    assert not list(tmp_path.iterdir())


def test_atomic_path_replaces_on_success(tmp_path: Path) -> None:
    dest = tmp_path / "result.txt"
    dest.write_text("old")
    write_text_atomic(dest, "new")
    assert dest.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["result.txt"]


def test_pfm_header_reads_size_without_data(tmp_path):
    write_pfm(tmp_path / "a.pfm", np.zeros((5, 7, 3), np.float32))
    (tmp_path / "b.pfm").write_bytes(b"Pf\n7 5\n-1\n")  # header only: the data is not read
    assert read_pfm_header(tmp_path / "a.pfm") == (5, 7, 3)
    assert read_pfm_header(tmp_path / "b.pfm") == (5, 7, 1)
    (tmp_path / "c.pfm").write_bytes(b"P6\n7 5\n")
    with pytest.raises(DataError, match=r"c\.pfm:1: expected 'PF' or 'Pf'"):
        read_pfm_header(tmp_path / "c.pfm")
