"""Boards: definitions, detection on exact renders and real photos, mismatch diagnosis."""

import csv
import tomllib

import cv2
import numpy as np
import pytest

from calibration.boards import (
    BoardDetection,
    BoardError,
    CharucoBoard,
    Chessboard,
    diagnose_board,
)
from synthetic_images.exact import board_corners as true_corners
from synthetic_images.exact import board_view as view
from synthetic_images.exact import render_board as render
from tests.data import shared_data

BOARD = CharucoBoard((5, 4), 0.04, 0.03, "DICT_4X4_50")  # 4 rows: legacy layout differs


def _render(board, *, px=40, tilt=20, roll=8.0, printed=None, size=(640, 480), noise=1.0):
    printed = board if printed is None else printed
    H, *_ = view(printed, px_per_square=px, tilt_deg=tilt, tilt_axis_deg=30, roll_deg=roll, size=size)
    image = render(printed, H, size, blur_sigma=0.5, noise_sigma=noise,
                   rng=np.random.default_rng(3))
    return image, true_corners(printed, H)


# ---------------------------------------------------------------------------- definitions
def test_charuco_object_points_are_opencvs():
    cv_board = cv2.aruco.CharucoBoard((5, 4), 0.04, 0.03,
                                      cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    np.testing.assert_array_equal(BOARD.object_points, cv_board.getChessboardCorners())
    assert BOARD.object_points.shape == (12, 3)
    np.testing.assert_allclose(BOARD.object_points[0], [0.04, 0.04, 0.0])  # first inner corner
    np.testing.assert_allclose(BOARD.object_points[1], [0.08, 0.04, 0.0])  # ids run along x
    assert not BOARD.object_points.flags.writeable


def test_chessboard_object_points():
    b = Chessboard((9, 6), 0.025)
    assert b.object_points.shape == (54, 3)
    np.testing.assert_allclose(b.object_points[10], [0.025, 0.025, 0.0])
    assert b.squares == (10, 7)


def test_dictionary_by_name_or_constant():
    a = CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250")
    b = CharucoBoard((5, 7), 0.04, 0.02, cv2.aruco.DICT_6X6_250)
    c = CharucoBoard((5, 7), 0.04, 0.02, "6x6_250")
    assert a == b == c and a.dictionary == "DICT_6X6_250"


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"squares": (5,), "square_length": 0.04, "marker_length": 0.03}, "pair of integers"),
    ({"squares": (1, 7), "square_length": 0.04, "marker_length": 0.03}, "at least 2 squares"),
    ({"squares": (5, 7), "square_length": 0.03, "marker_length": 0.04}, "less than"),
    ({"squares": (5, 7), "square_length": 40, "marker_length": 30}, "millimetres"),
    ({"squares": (5, 7), "square_length": -0.04, "marker_length": 0.03}, "positive"),
    ({"squares": (5, 7), "square_length": 0.04, "marker_length": 0.03, "dictionary": "DICT_9X9_1"},
     "predefined dictionaries"),
    ({"squares": (12, 12), "square_length": 0.04, "marker_length": 0.03, "dictionary": "DICT_4X4_50"},
     "needs 72 markers"),
])
def test_charuco_validation(kwargs, match):
    with pytest.raises(BoardError, match=match):
        CharucoBoard(**kwargs)


def test_chessboard_validation():
    with pytest.raises(BoardError, match="inner corners"):
        Chessboard((9.0, 6), 0.025)
    with pytest.raises(BoardError, match="at least 2"):
        Chessboard((1, 6), 0.025)


# ---------------------------------------------------------------------------- detection
def test_detect_render_ids_and_points():
    image, truth = _render(BOARD)
    det = BOARD.detect(image)
    assert len(det) == 12
    np.testing.assert_array_equal(det.ids, np.arange(12))
    np.testing.assert_array_equal(det.object_points, BOARD.object_points)
    np.testing.assert_allclose(det.image_points, truth, atol=0.1)  # px; exact render
    assert len(det.marker_ids) == BOARD.n_markers


def test_small_slanted_board_markers_found_again_from_the_layout():
    """A floor board at 60 deg, 24 px squares in a 640 x 480 image: OpenCV's first pass finds
    a few markers (2 corners); looking again where the board layout puts the missed markers
    finds most of the 54 corners, each where the truth is."""
    floor = CharucoBoard((10, 7), 0.12, 0.09, "DICT_5X5_100")
    H, *_ = view(floor, px_per_square=24, tilt_deg=60, roll_deg=5, size=(640, 480))
    image = render(floor, H, (640, 480), blur_sigma=0.6, noise_sigma=2.0, rng=np.random.default_rng(3))
    first = cv2.aruco.CharucoDetector(floor.cv_board).detectBoard(image)[1]
    assert first is None or len(first) < 10
    det = floor.detect(image)
    assert len(det) >= 40
    np.testing.assert_allclose(det.image_points, true_corners(floor, H)[det.ids], atol=0.1)


def test_a_tag_not_on_the_board_is_dropped():
    """A tag of the board's dictionary but not on the board (id 190 of DICT_5X5_250, beside a
    5 x 7 board of 17 markers) while OpenCV's second pass adds missed markers: once an
    IndexError in the marker lookup; now the tag is dropped and the board found whole."""
    board = CharucoBoard((5, 7), 0.04, 0.03, "DICT_5X5_250")
    H, *_ = view(board, px_per_square=24, tilt_deg=40, size=(640, 480))
    image = render(board, H, (640, 480), blur_sigma=0.8)
    image[10:52, 10:52] = cv2.aruco.generateImageMarker(board.cv_dictionary, 190, 42)
    opencv = cv2.aruco.ArucoDetector(board.cv_dictionary)
    first = opencv.detectMarkers(image)[1].ravel()
    assert 190 in first and len(first) - 1 < board.n_markers   # the second pass has work to do
    det = board.detect(image)
    assert sorted(det.marker_ids.tolist()) == list(range(board.n_markers))
    assert len(det) == len(board.object_points)
    np.testing.assert_allclose(det.image_points, true_corners(board, H)[det.ids], atol=0.15)
    on_board, index = board.marker_index([3, 190, 16])
    assert on_board.tolist() == [True, False, True] and index.tolist() == [3, 0, 16]


def test_detect_colour_image_same_as_grey():
    image, _ = _render(BOARD)
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    np.testing.assert_allclose(BOARD.detect(bgr).image_points, BOARD.detect(image).image_points)


def test_no_board_gives_empty_detection():
    blank = np.full((240, 320), 200, np.uint8)
    for board in (BOARD, Chessboard((7, 4), 0.04)):
        det = board.detect(blank)
        assert len(det) == 0 and det.object_points.shape == (0, 3) and det.image_points.shape == (0, 2)


def test_inverted_print_detected_only_as_inverted():
    inv = BOARD.replace(inverted=True)
    image, truth = _render(inv)
    assert len(BOARD.detect(image)) == 0
    det = inv.detect(image)
    assert len(det) == 12
    np.testing.assert_allclose(det.image_points, truth[det.ids], atol=0.1)


def test_legacy_layout_needs_legacy_flag():
    legacy = BOARD.replace(legacy=True)
    image, truth = _render(legacy)
    assert len(BOARD.detect(image)) < 4
    det = legacy.detect(image)
    assert len(det) == 12
    np.testing.assert_allclose(det.image_points, truth[det.ids], atol=0.1)


@pytest.mark.parametrize("roll", [0.0, 90.0, 180.0, 270.0])
def test_chessboard_order_is_canonical_at_any_roll(roll):
    board = Chessboard((7, 4), 0.04)  # 8 x 5 squares: the colouring tells the ends apart
    image, truth = _render(board, roll=roll + 5.0)
    det = board.detect(image)
    assert len(det) == 28
    np.testing.assert_allclose(det.image_points, truth, atol=0.1)  # px; ids follow the board


def test_boards_pickle_after_use():
    import pickle
    image, _ = _render(BOARD)
    BOARD.detect(image)  # caches OpenCV objects, which cannot be pickled
    copy = pickle.loads(pickle.dumps(BOARD))
    assert copy == BOARD and len(copy.detect(image)) == 12
    chess = Chessboard((7, 4), 0.04)
    assert pickle.loads(pickle.dumps(chess)) == chess


def test_refine_option_validated():
    with pytest.raises(ValueError, match="refine"):
        BOARD.detect(np.zeros((10, 10), np.uint8), refine="sub")


def test_board_detection_checks_lengths():
    with pytest.raises(BoardError, match="disagree"):
        BoardDetection(np.arange(3), np.zeros((2, 3)), np.zeros((3, 2)))


# ---------------------------------------------------------------------------- real images
TUTORIAL_BOARD = CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250")


@pytest.mark.parametrize(("name", "n_corners"), [
    ("img_00", 24), ("img_01", 24), ("img_02", 24), ("img_03", 24), ("chocclusion_original", 16)])
def test_charuco_tutorial_photos(name, n_corners):
    image = cv2.imread(str(shared_data("opencv_aruco_charuco_tutorial") / f"{name}.jpg"))
    det = TUTORIAL_BOARD.detect(image)
    assert len(det) == n_corners  # OpenCV's CharucoDetector counts (README)
    ref = TUTORIAL_BOARD.detect(image, refine="none")
    # saddle and OpenCV corners agree to within a fraction of a pixel on real photos
    assert np.median(np.linalg.norm(det.image_points - ref.image_points, axis=1)) < 0.3


def test_caliscope_chessboard_frames():
    root = shared_data("caliscope_multicam") / "chessboard_intrinsic"
    board = Chessboard((9, 6), 0.025)
    assert len(board.detect(cv2.imread(str(root / "cam_0_frame_100.jpg")))) == 54
    assert len(board.detect(cv2.imread(str(root / "cam_0_frame_000.jpg")))) == 0
    # one moment seen by four cameras: the same ids must be the same physical corners.
    # Independent check: through each view's homography, interior square (i, j) (between
    # corners) must be black when i + j is even, as on the printed board; a board ordered
    # from its other end would see the opposite.
    s = board.square_length
    i, j = np.mgrid[1:9, 1:6]
    centres = np.stack([i.ravel() - 0.5, j.ravel() - 0.5], axis=-1) * s
    black = (i.ravel() + j.ravel()) % 2 == 0
    for cam in range(4):
        gray = cv2.imread(str(root / f"cam_{cam}_frame_1070.jpg"), cv2.IMREAD_GRAYSCALE)
        det = board.detect(gray)
        assert len(det) == 54
        H, _ = cv2.findHomography(det.object_points[:, :2], det.image_points)
        px = np.round(cv2.perspectiveTransform(centres.reshape(-1, 1, 2), H).reshape(-1, 2)).astype(int)
        level = gray[px[:, 1], px[:, 0]].astype(float)
        assert level[black].max() < level[~black].min(), cam


def _caliscope_frames(cam, frames):
    path = shared_data("caliscope_multicam") / "post_optimization" / "calibration" / "extrinsic"
    cap = cv2.VideoCapture(str(path / f"cam_{cam}.mp4"))
    out, k = {}, 0
    while k <= max(frames):
        ok, frame = cap.read()
        if not ok:
            break
        if k in frames:
            out[k] = frame
        k += 1
    cap.release()
    rows = list(csv.DictReader(open(path / "CHARUCO" / "xy_CHARUCO.csv")))
    ref = {(int(r["sync_index"]) - 35, int(r["keypoint_id"])): (float(r["img_loc_x"]), float(r["img_loc_y"]))
           for r in rows if int(r["cam_id"]) == cam}
    return out, ref


CALISCOPE_BOARD = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)


@pytest.mark.parametrize(("cam", "median_px", "p95_px"), [(0, 0.17, 0.80), (1, 0.26, 0.71)])
def test_caliscope_inverted_charuco_video(cam, median_px, p95_px):
    frames, ref = _caliscope_frames(cam, range(0, 57, 4))
    errors = {"opencv": [], "saddle": []}
    fit = {"opencv": [], "saddle": []}
    array = tomllib.loads((shared_data("caliscope_multicam") / "post_optimization" /
                           "camera_array.toml").read_text())["cameras"][str(cam)]
    K, dist = np.array(array["matrix"]), np.array(array["distortions"])
    n_found = 0
    for k, frame in frames.items():
        for refine in errors:
            det = CALISCOPE_BOARD.detect(frame, refine="none" if refine == "opencv" else refine)
            n_found += refine == "saddle" and len(det) > 0
            errors[refine] += [np.hypot(*(p - ref[(k, i)])) for i, p in zip(det.ids, det.image_points)
                               if (k, i) in ref]
            if len(det) >= 8:  # planarity: residual of a homography on undistorted corners
                u = cv2.undistortPoints(det.image_points.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
                H, _ = cv2.findHomography(det.object_points[:, :2], u)
                p = cv2.perspectiveTransform(det.object_points[:, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
                fit[refine].append(np.sqrt(np.mean(np.sum((p - u) ** 2, axis=1))))
    assert n_found >= 8
    e = np.array(errors["opencv"])
    assert len(e) >= 60
    # README values measured with OpenCV's corners; 0.1 px slack for the frame sample
    assert np.median(e) <= median_px + 0.1 and np.percentile(e, 95) <= p95_px + 0.1
    # the saddle corners differ from caliscope's (OpenCV) corners by at most about a pixel ...
    assert np.percentile(errors["saddle"], 95) < 1.5
    # ... and lie closer to a plane seen through caliscope's calibrated lens
    assert np.median(fit["saddle"]) < np.median(fit["opencv"])


# ---------------------------------------------------------------------------- diagnosis
def test_diagnose_fitting_board():
    image, _ = _render(BOARD)
    d = diagnose_board(image, BOARD)
    assert d.fits and d.best is None and "fits the definition" in str(d)


@pytest.mark.parametrize(("printed", "expect"), [
    (BOARD.replace(legacy=True), "legacy"),
    (BOARD.replace(inverted=True), "inverted"),
    (BOARD.replace(dictionary="DICT_5X5_50"), "DICT_5X5_50"),
    (BOARD.replace(squares=(4, 5)), "swapped"),
])
def test_diagnose_names_the_misprint(printed, expect):
    image, _ = _render(BOARD, printed=printed)
    d = diagnose_board(image, BOARD)
    assert not d.fits
    assert d.best == printed, d.message
    assert expect in d.message
    assert d.best_corners == 12 > d.n_corners


def test_diagnose_combined_misprint():
    printed = BOARD.replace(legacy=True, inverted=True)
    image, _ = _render(BOARD, printed=printed)
    d = diagnose_board(image, BOARD)
    assert d.best == printed and "legacy" in d.message and "inverted" in d.message


def test_diagnose_chessboard_miscounted():
    printed = Chessboard((7, 4), 0.04)
    image, _ = _render(printed)
    d = diagnose_board(image, Chessboard((8, 5), 0.04))  # squares counted instead of corners
    assert d.best == printed and "inner corners" in d.message


def test_diagnose_nothing_in_view():
    d = diagnose_board(np.full((200, 200), 128, np.uint8), BOARD)
    assert not d.fits and "No ArUco markers" in d.message


@pytest.mark.parametrize(("printed", "defined", "words"), [
    # the report's case: the floor board's photo checked against the calibration board
    (CharucoBoard((10, 7), 0.12, 0.09, "DICT_5X5_100"), CharucoBoard((8, 6), 0.075, 0.056, "DICT_5X5_100"),
     "10 x 7 squares, not 8 x 6"),
    (CharucoBoard((8, 6), 0.075, 0.056, "DICT_5X5_100"), CharucoBoard((7, 5), 0.075, 0.056, "DICT_5X5_100"),
     "8 x 6 squares, not 7 x 5"),
    (CharucoBoard((6, 5), 0.04, 0.03, "DICT_4X4_50"), CharucoBoard((8, 4), 0.04, 0.03, "DICT_4X4_50"),
     "6 x 5 squares, not 8 x 4"),
    (CharucoBoard((8, 6), 0.04, 0.03, "DICT_5X5_100", legacy=True, inverted=True),
     CharucoBoard((9, 5), 0.04, 0.03, "DICT_4X4_50"), "8 x 6 squares, not 9 x 5 and dictionary DICT_5X5_"),
])
def test_diagnose_searches_the_square_counts(printed, defined, words):
    H, *_ = view(printed, px_per_square=60, tilt_deg=25, roll_deg=5, size=(960, 720))
    image = render(printed, H, (960, 720), blur_sigma=0.7, noise_sigma=1.0, rng=np.random.default_rng(4))
    d = diagnose_board(image, defined)
    assert not d.fits and words in d.message, d.message
    assert (d.best.squares, d.best.inverted, d.best.legacy) == (printed.squares, printed.inverted, printed.legacy)
    assert d.best.dictionary.startswith(printed.dictionary[:8])  # 5X5_50 and 5X5_100 share their codes
    assert d.best_corners == len(printed.object_points)          # the whole print in view: all found


def test_diagnose_real_photo_with_a_wrong_square_count():
    """OpenCV's tutorial board (5 x 7 squares, 40 / 20 mm, DICT_6X6_250) checked as 6 x 8."""
    photo = cv2.imread(str(shared_data("opencv_aruco_charuco_tutorial") / "choriginal.jpg"))
    d = diagnose_board(photo, CharucoBoard((6, 8), 0.04, 0.02, "DICT_6X6_250"))
    assert d.best == CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250") and d.best_corners == 24
    assert "5 x 7 squares, not 6 x 8" in d.message
