"""Pictures: projection against hand-computed pixels, the z-buffer on points sharing a ray, colour maps
against OpenCV's lookup table, error colours monotone in distance, and the render-cloud files and command."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from common.data.io import Camera, read_image, read_ply, write_ply
from common.errors import DataError
from trainer.cli import app
from trainer.pictures import (
    BACKGROUNDS,
    ERROR_COLORMAP,
    ERROR_LUT_RANGE,
    colorize,
    error_colours,
    legend_bar,
    point_errors,
    project_points,
    render_cloud_files,
    render_points,
    side_by_side,
)

K = np.array([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])
SIZE = (64, 48)  # (W, H)
RED, BLUE = (255, 0, 0), (0, 0, 255)


def _camera(rotation: np.ndarray = np.eye(3), translation=(0.0, 0.0, 0.0)) -> Camera:
    extrinsic = np.eye(4)
    extrinsic[:3, :3], extrinsic[:3, 3] = rotation, translation
    return Camera(extrinsic, K, 425.0, 2.5)


def _luma(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ [0.299, 0.587, 0.114]


def test_projection_matches_hand_computation():
    u, v, z = project_points(np.array([[1.0, 2.0, 10.0]]), _camera())
    assert (u[0], v[0], z[0]) == pytest.approx((100 * 0.1 + 32, 100 * 0.2 + 24, 10.0))  # (42, 44, 10)
    quarter_turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # world (x, y) -> camera (-y, x)
    u, v, z = project_points(np.array([[1.0, 2.0, 5.0]]), _camera(quarter_turn, (0.0, 0.0, 5.0)))
    assert (u[0], v[0], z[0]) == pytest.approx((100 * -2 / 10 + 32, 100 * 1 / 10 + 24, 10.0))  # (12, 34, 10)
    image = render_points(np.array([[1.0, 2.0, 5.0]]), np.array([RED]), _camera(quarter_turn, (0, 0, 5.0)), SIZE, 0)
    hit = np.argwhere((image != 255).any(axis=2))
    assert hit.tolist() == [[34, 12]] and tuple(image[34, 12]) == RED  # row v, column u


def test_pixel_centres_are_at_integer_coordinates():
    # camera points at u = 12.4 and 12.6 (v = 20) land in columns 12 and 13
    xyz = np.array([[(12.4 - 32) / 100 * 10, (20 - 24) / 100 * 10, 10.0], [(12.6 - 32) / 100 * 10, 0.4, 10.0]])
    image = render_points(xyz, np.array([RED, BLUE]), _camera(), SIZE, 0)
    assert tuple(image[20, 12]) == RED and tuple(image[28, 13]) == BLUE  # v = 100 * 0.04 + 24 = 28


@pytest.mark.parametrize("radius", [0, 1, 2])
def test_zbuffer_keeps_the_nearest_point_on_a_ray(radius):
    ray = np.array([0.1, -0.1, 1.0])  # both points on this ray from the camera centre
    near, far = 8.0 * ray, 20.0 * ray
    u, v, _ = project_points(near[None], _camera())
    col, row = int(np.rint(u[0])), int(np.rint(v[0]))
    for order in ([near, far], [far, near]):  # the drawing order must not matter
        colours = [RED, BLUE] if order[0] is near else [BLUE, RED]
        image = render_points(np.array(order), np.array(colours), _camera(), SIZE, radius, "black")
        footprint = image[row - radius : row + radius + 1, col - radius : col + radius + 1]
        assert (footprint == RED).all()  # the near point's square, the far one hidden behind it
        assert (image.reshape(-1, 3) != 0).any(axis=1).sum() == (2 * radius + 1) ** 2


def test_points_behind_the_camera_and_outside_are_not_drawn():
    xyz = np.array([[0.0, 0.0, -5.0], [100.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    image = render_points(xyz, None, _camera(), SIZE, 1)
    assert (image == 255).all()


def test_overlapping_splats_resolve_per_pixel():
    # two points one pixel apart at different depths: where their squares overlap, the nearer wins
    xyz = np.array([[0.0, 0.0, 10.0], [0.12, 0.0, 12.0]])  # u = 32 and u = 100 * 0.12 / 12 + 32 = 33
    image = render_points(xyz, np.array([BLUE, RED]), _camera(), SIZE, 1, "black")
    assert (image[23:26, 31:34] == BLUE).all()  # the near point's whole square
    assert (image[23:26, 34] == RED).all()  # the far point's column nobody nearer covers


def test_colorize_against_the_opencv_lookup_table():
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    values = np.array([[400.0, 500.0, 600.0], [700.0, np.nan, 450.0]])
    out = colorize(values, 400.0, 600.0, cv2.COLORMAP_TURBO, valid=values != 450.0)
    expected = [[lut[0], lut[128], lut[255]], [lut[255], (0, 0, 0), (0, 0, 0)]]  # 500 -> 127.5 -> 128, clipped
    np.testing.assert_array_equal(out, np.array(expected, dtype=np.uint8))
    with pytest.raises(ValueError, match="colour range needs high > low"):
        colorize(values, 1.0, 1.0)


def test_error_colours_brighten_monotonically_with_distance():
    first, last = ERROR_LUT_RANGE
    distances = np.linspace(0.0, 3.0, last - first + 1)  # one step per lookup entry
    colours = error_colours(distances, 3.0)
    assert (np.diff(_luma(colours)) > 0).all()
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], ERROR_COLORMAP)[:, 0, ::-1]
    assert tuple(colours[0]) == tuple(lut[first]) and tuple(colours[-1]) == tuple(lut[last])
    beyond = error_colours(np.array([3.0, 7.0, 1e9]), 3.0)
    assert (beyond == beyond[0]).all()  # saturated at max_error


def test_point_errors_against_brute_force():
    rng = np.random.default_rng(0)
    xyz, gt = rng.normal(size=(50, 3)), rng.normal(size=(80, 3))
    brute = np.linalg.norm(xyz[:, None] - gt[None], axis=2).min(axis=1)
    np.testing.assert_allclose(point_errors(xyz, gt), brute, rtol=1e-12)


def test_side_by_side_and_legend():
    a, b = np.zeros((10, 5, 3), np.uint8), np.zeros((7, 3, 3), np.uint8)
    out = side_by_side([a, b], gap=2)
    assert out.shape == (10, 5 + 2 + 3, 3)
    assert (out[:, 5:7] == 255).all() and (out[7:, 7:] == 255).all() and (out[:7, 7:] == 0).all()
    bar = legend_bar(64, 2.5, " mm")
    assert bar.shape == (28, 64, 3) and (np.diff(_luma(bar[0])) >= 0).all()


def test_render_cloud_files_colour_points_by_distance(tmp_path):
    gt = np.stack([np.linspace(-1, 1, 201), np.zeros(201), np.full(201, 10.0)], axis=1)  # a line at depth 10
    offsets = np.array([0.0, 0.05, 0.1, 0.2, 0.4])
    pred = np.stack([np.linspace(-0.5, 0.5, 5), offsets, np.full(5, 10.0)], axis=1)  # distance = offset
    write_ply(tmp_path / "gt.ply", gt, np.full((201, 3), 90, np.uint8))
    write_ply(tmp_path / "pred.ply", pred, np.full((5, 3), 200, np.uint8))
    result = render_cloud_files(tmp_path / "pred.ply", _camera(), SIZE, tmp_path / "r.png", tmp_path / "gt.ply", 0.4)
    assert result.max_error == 0.4 and result.median_error == pytest.approx(0.1, abs=1e-6)
    coloured = read_ply(result.error_ply)
    np.testing.assert_allclose(coloured.xyz, pred, rtol=1e-6)
    assert (np.diff(_luma(coloured.rgb)) > 0).all()  # farther from the GT, brighter
    assert read_image(result.render).shape == (48, 64, 3) and read_image(result.error_render).shape == (48, 64, 3)
    compare = read_image(result.comparison)
    assert compare.shape == (48 + 28, 3 * 64 + 2 * 4, 3)
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    with pytest.raises(DataError, match="empty.ply"):
        render_cloud_files(tmp_path / "empty.ply", _camera(), SIZE, tmp_path / "e.png")


def test_render_cloud_command_on_the_synthetic_data(synth_root, tmp_path):
    gt = synth_root / "scene000" / "gt" / "points.ply"
    out = tmp_path / "render.png"
    args = ["render-cloud", "--ply", str(gt), "--data", str(synth_root), "--scene", "scene000", "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--view", "2", "--error-vs", str(gt)])
    assert result.exit_code == 0, result.output
    image = (read_image(out) * 255).round()
    assert image.shape == (64, 64, 3)
    assert (image != BACKGROUNDS["white"]).any(axis=2).mean() > 0.9  # the GT cloud covers the view
    assert "median point error 0" in result.stdout and (tmp_path / "render_compare.png").is_file()
    bad = CliRunner().invoke(app, [*args, "--view", "9"])
    assert bad.exit_code == 1 and "not a reference view" in bad.stderr
