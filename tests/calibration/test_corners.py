"""Saddle-point corner refinement against exact renders (true corners known analytically)."""

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.boards import CharucoBoard, Chessboard
from calibration.corners import refine_saddle
from kinematics.validation import MarkerlabError, ShapeError
from synthetic_images.exact import board_corners as true_corners
from synthetic_images.exact import board_view as view
from synthetic_images.exact import render_board as render

# lengths chosen so that square, marker gap and marker bits share a 5 mm module (exact lookup)
CHARUCO = CharucoBoard((7, 5), 0.04, 0.03, "DICT_4X4_50")
CHESS = Chessboard((7, 4), 0.04)  # 8 x 5 squares: its colouring fixes the corner order


def _rms(detection, truth):
    e = detection.image_points - truth[detection.ids]
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


@pytest.mark.parametrize(("px_per_square", "tilt_deg"),
                         [(20, 30), (20, 45), (27, 30), (27, 60), (40, 45), (80, 60)])
def test_charuco_corners_beat_opencv(px_per_square, tilt_deg):
    board = CHARUCO if px_per_square < 80 else CharucoBoard((4, 3), 0.04, 0.03, "DICT_4X4_50")
    rng = np.random.default_rng(px_per_square * 100 + tilt_deg)
    H, *_ = view(board, px_per_square=px_per_square, tilt_deg=tilt_deg,
                 tilt_axis_deg=float(rng.uniform(0, 180)), roll_deg=float(rng.uniform(-30, 30)))
    image = render(board, H, (960, 540), blur_sigma=0.5, noise_sigma=2.0, rng=rng)
    truth = true_corners(board, H)
    ours = board.detect(image)
    opencv = board.detect(image, refine="none")  # CharucoDetector's own cornerSubPix
    assert len(ours) >= 0.5 * len(board.object_points)
    np.testing.assert_array_equal(ours.ids, opencv.ids)
    rms_ours, rms_cv = _rms(ours, truth), _rms(opencv, truth)
    assert rms_ours <= 0.05, (rms_ours, rms_cv)  # the accuracy target, pixels
    assert rms_ours < 0.8 * rms_cv, (rms_ours, rms_cv)


@pytest.mark.parametrize(("px_per_square", "tilt_deg"), [(20, 45), (40, 30), (60, 60)])
def test_chessboard_corners_beat_opencv(px_per_square, tilt_deg):
    rng = np.random.default_rng(px_per_square + tilt_deg)
    H, *_ = view(CHESS, px_per_square=px_per_square, tilt_deg=tilt_deg, tilt_axis_deg=35.0,
                 roll_deg=12.0)
    image = render(CHESS, H, (960, 540), blur_sigma=0.5, noise_sigma=2.0, rng=rng)
    truth = true_corners(CHESS, H)
    ours = CHESS.detect(image)
    opencv = CHESS.detect(image, refine="opencv")
    assert len(ours) == len(CHESS.object_points)
    assert _rms(ours, truth) <= 0.05  # pixels
    assert _rms(ours, truth) < _rms(opencv, truth)


@settings(max_examples=15, deadline=None)
@given(dx=st.floats(-0.5, 0.5), dy=st.floats(-0.5, 0.5), roll=st.floats(0, 90),
       tilt=st.floats(0, 50))
def test_single_corner_any_subpixel_phase(dx, dy, roll, tilt):
    """A lone X-junction at an arbitrary sub-pixel position and angle is found to 0.05 px."""
    board = Chessboard((2, 2), 0.04)
    H, *_ = view(board, px_per_square=30, tilt_deg=tilt, roll_deg=roll, size=(120, 120),
                 center_offset=(dx, dy))
    image = render(board, H, (120, 120), supersample=8, blur_sigma=0.7)
    truth = true_corners(board, H)
    start = truth + np.array([[0.8, -0.6], [-0.7, 0.5], [0.4, 0.9], [-0.9, -0.3]])
    refined, ok = refine_saddle(image, start, 6.0)
    assert ok.all()
    np.testing.assert_allclose(refined, truth, atol=0.05)  # pixels: the accuracy target


def test_nan_corners_stay_nan_and_not_ok():
    board = Chessboard((2, 2), 0.04)
    H, *_ = view(board, px_per_square=30, tilt_deg=0, size=(120, 120))
    image = render(board, H, (120, 120))
    start = true_corners(board, H)
    start[1] = np.nan
    refined, ok = refine_saddle(image, start, 5.0)
    assert np.isnan(refined[1]).all() and not ok[1]
    assert ok[[0, 2, 3]].all()


def test_flat_image_is_not_a_saddle():
    refined, ok = refine_saddle(np.full((50, 50), 128, np.uint8), [[25.0, 25.0]], 5.0)
    assert not ok[0]
    np.testing.assert_array_equal(refined, [[25.0, 25.0]])  # the start is kept


def test_parallelogram_window_follows_strong_tilt():
    """Axes from the board's local homography: a 70-degree tilt still converges."""
    H, *_ = view(CHESS, px_per_square=40, tilt_deg=70, tilt_axis_deg=0)
    image = render(CHESS, H, (960, 540), blur_sigma=0.5)
    truth = true_corners(CHESS, H)
    # board x axis 0.35 square, board y axis foreshortened by cos(70 deg)
    xy = np.asarray(CHESS.object_points)[:, :2]
    eps = 1e-6
    from synthetic_images.exact import project_board as project
    ax = (project(H, xy + [eps, 0]) - project(H, xy)) / eps * 0.35 * CHESS.square_length
    ay = (project(H, xy + [0, eps]) - project(H, xy)) / eps * 0.35 * CHESS.square_length
    axes = np.stack([ax, ay], axis=-1)
    refined, ok = refine_saddle(image, truth + 0.7, axes)
    assert ok.all()
    err = np.linalg.norm(refined - truth, axis=1)
    assert math.sqrt(np.mean(err ** 2)) < 0.05  # pixels


def test_bad_inputs():
    img = np.zeros((20, 20), np.uint8)
    with pytest.raises(ShapeError, match=r"corners.*\(K, 2\)"):
        refine_saddle(img, np.zeros((3, 3)), 3.0)
    with pytest.raises(MarkerlabError, match="one window per corner"):
        refine_saddle(img, np.zeros((3, 2)), np.ones((2, 2, 2)))
    with pytest.raises(MarkerlabError, match=r"shape \(H, W\)"):
        refine_saddle(np.zeros((2, 20, 20, 3), np.uint8), np.zeros((3, 2)), 3.0)


def _unevenly_lit(board, H, size, ink_slope, paper_slope, rng):
    """An exact render whose ink and paper levels are planes (grey levels per pixel from the
    image centre), blurred and noisy: lighting or toner that is not even."""
    base = render(board, H, size).astype(np.float64)
    f = (base - 20.0) / 210.0                      # 0 on ink, 1 on paper (render's levels)
    y, x = np.mgrid[0:size[1], 0:size[0]] - np.array([size[1], size[0]])[:, None, None] / 2
    ink = 45.0 + ink_slope[0] * x + ink_slope[1] * y
    paper = 215.0 + paper_slope[0] * x + paper_slope[1] * y
    img = cv2.GaussianBlur(ink + (paper - ink) * f, (0, 0), 0.8) + rng.normal(0, 1.5, f.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("board", [CHESS, CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250")],
                         ids=["chessboard", "charuco"])
def test_uneven_lighting_does_not_split_the_two_corner_colourings(board):
    """A brightness slope moves the plain saddle point one way at corners with ink on one
    diagonal and the other way at the others; the pooled level slopes take it out."""
    rng = np.random.default_rng(4)
    px = 40 if isinstance(board, Chessboard) else 48
    H, *_ = view(board, px_per_square=px, tilt_deg=20, tilt_axis_deg=30, roll_deg=10,
                 size=(640, 480))
    image = _unevenly_lit(board, H, (640, 480), (0.06, 0.03), (0.06, 0.03), rng)
    truth = true_corners(board, H)
    start = board.detect(image, refine="none" if isinstance(board, CharucoBoard) else "opencv")
    ours = board.detect(image)
    xy = np.round(np.asarray(board.object_points)[:, :2] / board.square_length).astype(int)
    colour = xy.sum(axis=1) % 2

    def split(ids, pts):  # mean error at one colouring minus the other's, pixels
        e = pts - truth[ids]
        return np.linalg.norm(e[colour[ids] == 1].mean(0) - e[colour[ids] == 0].mean(0))

    axes = board.window_axes(start.object_points, start.image_points)
    plain, ok = refine_saddle(image, start.image_points, axes, even_levels=False)
    assert ok.all()
    assert split(start.ids, plain) > 0.03  # the plain fit's bias: 0.037 (ChArUco), 0.069 px
    assert split(ours.ids, ours.image_points) < 0.015  # 0.006-0.007 px
    assert _rms(ours, truth) <= 0.025, _rms(ours, truth)  # as on evenly lit renders
