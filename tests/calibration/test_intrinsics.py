"""Intrinsic calibration: OpenCV's published recipes, synthetic ground truth, the report."""

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.boards import BoardDetection, CharucoBoard, Chessboard
from calibration.intrinsics import (
    CalibrationError,
    TooFewViewsError,
    View,
    calibrate_camera,
    calibrate_detections,
    degenerate_view,
    detect_views,
    iter_frames,
    select_views,
)
from kinematics.validation import MarkerlabError
from synthetic_images.exact import board_homography as homography
from synthetic_images.exact import render_board as render
from tests.data import shared_data

# README reference values (OpenCV modules/python/test/test_calibration.py)
REF_RMS = 0.196334638034
REF_K = np.array([[532.80992189, 0, 342.4952186], [0, 532.93346422, 233.8879292], [0, 0, 1]])
REF_DIST = np.array([-2.81325576e-01, 2.91130406e-02, 1.21234330e-03, -1.40825372e-04, 1.54865844e-01])
STEREO_BOARD = Chessboard((9, 6), 1.0)  # the test uses square_size 1.0


def _stereo_files(side):
    root = shared_data("opencv_stereo_chessboard")
    return [root / f"{side}{i:02d}.jpg" for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)]


OPENCV_RECIPE = {"refine": "opencv", "reject_outliers": False, "max_views": None, "flags": 0}


@pytest.fixture(scope="module")
def stereo():
    """Detections of both stereo cameras, in both refinements (detected once)."""
    out = {}
    for side in ("left", "right"):
        for refine in ("opencv", "saddle"):
            views, size, n = detect_views(_stereo_files(side), STEREO_BOARD, refine=refine)
            out[side, refine] = (views, size)
    return out


def _calibrate(stereo, side, refine, **kw):
    from calibration.intrinsics import calibrate_detections
    views, size = stereo[side, refine]
    return calibrate_detections(views, size, refine=refine, **kw)


def test_opencv_stereo_recipe_reproduces_reference(stereo):
    views, _ = stereo["left", "opencv"]
    assert len(views) == 13
    cam, rep = _calibrate(stereo, "left", "opencv", reject_outliers=False)
    assert abs(rep.rms_px - REF_RMS) < 0.01  # the reference test's tolerance
    np.testing.assert_allclose(cam.matrix, REF_K, atol=1.0)  # 1 px on every entry
    assert np.abs(cam.distortion - REF_DIST).sum() < 0.05  # the reference test's L1 tolerance
    assert rep.views_rejected == () and len(rep.per_view_rms_px) == 13


def test_calibrate_camera_from_files_is_the_recipe():
    cam, rep = calibrate_camera(_stereo_files("left"), STEREO_BOARD, warn=False, **OPENCV_RECIPE)
    np.testing.assert_allclose(cam.matrix, REF_K, atol=1.0)
    assert abs(rep.rms_px - REF_RMS) < 0.01
    assert rep.n_frames == rep.n_detected == 13


def test_saddle_corners_fit_better_on_stereo_chessboards(stereo):
    _, rep_cv = _calibrate(stereo, "left", "opencv", reject_outliers=False)
    cam, rep = _calibrate(stereo, "left", "saddle", reject_outliers=False)
    # the lower reprojection error of the same model is the corners' gain (0.196 -> about 0.17)
    assert rep.rms_px < rep_cv.rms_px - 0.01
    np.testing.assert_allclose(cam.matrix, REF_K, atol=3.0)  # about 5 sigma of fx (0.4 px)


def test_relative_pose_matches_stereo_calibrate(stereo):
    """Relative pose from two separate calibrations = cv2.stereoCalibrate on the same corners."""
    cams, reps = {}, {}
    for side in ("left", "right"):
        cams[side], reps[side] = _calibrate(stereo, side, "opencv", reject_outliers=False)
    views_l, size = stereo["left", "opencv"]
    views_r, _ = stereo["right", "opencv"]
    assert [v.frame for v in views_l] == [v.frame for v in views_r]
    # per view: T_right_left = T_right_board @ inv(T_left_board); average over views
    T = reps["right"].T_cam_board @ np.linalg.inv(reps["left"].T_cam_board)
    R_mean = Rotation.from_matrix(T[:, :3, :3]).mean()
    t_mean = T[:, :3, 3].mean(axis=0)
    obj = [v.detection.object_points.astype(np.float32) for v in views_l]
    img_l = [v.detection.image_points.astype(np.float32) for v in views_l]
    img_r = [v.detection.image_points.astype(np.float32) for v in views_r]
    out = cv2.stereoCalibrate(obj, img_l, img_r, np.array(cams["left"].matrix),
                              np.array(cams["left"].distortion), np.array(cams["right"].matrix),
                              np.array(cams["right"].distortion), size, flags=cv2.CALIB_FIX_INTRINSIC)
    rms, R, t = out[0], out[5], out[6].ravel()
    assert rms < 0.3  # README: 0.2175 px
    angle = np.degrees((R_mean * Rotation.from_matrix(R).inv()).magnitude())
    assert angle < 0.1, angle  # degrees
    np.testing.assert_allclose(t_mean, t, atol=0.03)  # squares; baseline 3.33 squares (README)
    assert abs(np.linalg.norm(t) - 3.328) < 0.02


def test_rational_model_fits_at_least_as_well(stereo):
    cam5, rep5 = _calibrate(stereo, "left", "opencv", reject_outliers=False)
    cam8, rep8 = _calibrate(stereo, "left", "opencv", reject_outliers=False, model="rational")
    assert cam8.distortion.shape == (8,) and cam5.distortion.shape == (5,)
    assert rep8.rms_px <= rep5.rms_px + 1e-6
    assert rep8.distortion_std.shape == (8,)


TUTORIAL_BOARD = CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250")


def _tutorial_files():
    root = shared_data("opencv_aruco_charuco_tutorial")
    return [root / f"img_0{i}.jpg" for i in range(4)]


def test_charuco_tutorial_calibration():
    files = _tutorial_files()
    with pytest.warns(UserWarning) as record:
        cam, rep = calibrate_camera(files, TUTORIAL_BOARD, refine="opencv")
    assert any("only 4 views" in str(w.message) for w in record)
    assert rep.n_detected == 4 and len(rep.views_used) == 4
    # tutorial_camera_charuco.yml: fx 452.51, fy 456.77, cx 317.70, cy 277.75, RMS 0.182
    np.testing.assert_allclose([cam.matrix[0, 0], cam.matrix[1, 1]], [452.51, 456.77], atol=8.0)
    np.testing.assert_allclose([cam.matrix[0, 2], cam.matrix[1, 2]], [317.70, 277.75], atol=5.0)
    assert abs(rep.rms_px - 0.182) < 0.02


def _colour_split(views, cam, rep, board):
    """Mean calibration residual (board frame, milli-squares) at the corners with ink on one
    diagonal minus the mean at the others: a per-colouring bias of the corners, which no
    lens or pose can fit."""
    res, colour = [], []
    for v, T in zip(views, rep.T_cam_board):
        d = v.detection
        rvec = cv2.Rodrigues(T[:3, :3])[0]
        p = cv2.projectPoints(d.object_points, rvec, T[:3, 3], cam.matrix, cam.distortion)[0]
        H, _ = cv2.findHomography(d.object_points[:, :2], d.image_points)
        X = np.c_[d.object_points[:, :2], np.ones(len(d))] @ H.T
        q = X[:, :2] / X[:, 2:]
        jac = (H[None, :2, :2] - q[:, :, None] * H[None, 2, :2][:, None, :]) / X[:, 2, None, None]
        e = d.image_points - p.reshape(-1, 2)
        res.append(np.linalg.solve(jac * board.square_length, e[..., None])[..., 0] * 1000)
        colour.append(np.round(d.object_points[:, :2] / board.square_length).sum(1) % 2)
    res, colour = np.concatenate(res), np.concatenate(colour)
    return np.linalg.norm(res[colour == 1].mean(0) - res[colour == 0].mean(0))


@pytest.fixture(scope="module")
def tutorial_views():
    return {r: detect_views(_tutorial_files(), TUTORIAL_BOARD, refine=r)[0]
            for r in ("opencv", "saddle")}


def test_charuco_tutorial_saddle_corners(tutorial_views):
    """Saddle against OpenCV corners on the tutorial photos (benchmarks/RESULTS_corners.md).

    Four views tilted 21-26 degrees leave fx poorly determined: the fit's own std is 12-16 px,
    and noise of the photos' size (0.16 px) spreads fx over 437-480 px (16-84 %) in a
    Monte Carlo, while on renders of these views with known fx the refiners' own biases are
    2-4 px (saddle) and about +10 px (OpenCV). So fx is asserted only within that spread;
    what the corners determine well agrees: the two sets differ by 0.09-0.18 px RMS per
    photo, and with the principal point held at the image centre both give the same fx.
    """
    from calibration.intrinsics import calibrate_detections
    views = tutorial_views
    for vo, vs in zip(views["opencv"], views["saddle"]):
        np.testing.assert_array_equal(vo.detection.ids, vs.detection.ids)
        d = vs.detection.image_points - vo.detection.image_points
        assert np.sqrt(np.mean(np.sum(d * d, axis=1))) < 0.2      # px; 0.094-0.177
    fits = {r: calibrate_detections(v, (640, 480), refine=r) for r, v in views.items()}
    (cam_o, rep_o), (cam_s, rep_s) = fits["opencv"], fits["saddle"]
    assert rep_s.rms_px < rep_o.rms_px - 0.02                     # 0.159 vs 0.188 px
    # fx 475.6 vs 457.3: within twice the saddle fit's std (11.9 px) of each other, and
    # within 3 std of the tutorial's 452.51
    assert abs(cam_s.matrix[0, 0] - cam_o.matrix[0, 0]) < 2 * rep_s.matrix_std[0]
    assert abs(cam_s.matrix[0, 0] - 452.51) < 3 * rep_s.matrix_std[0]
    # the ink's brightness drifts by 3-4 grey levels per square on these prints; without
    # the level correction it split the two corner colourings by 1.55 milli-squares
    # (s.e. 0.5), with it 0.45 (OpenCV's corners: 0.70)
    assert _colour_split(views["saddle"], cam_s, rep_s, TUTORIAL_BOARD) < 0.8
    # the well-determined direction: principal point at the centre, fx 503.7 vs 505.8
    centre = {r: calibrate_detections(v, (640, 480), refine=r, flags=cv2.CALIB_FIX_PRINCIPAL_POINT)
              for r, v in views.items()}
    assert abs(centre["saddle"][0].matrix[0, 0] - centre["opencv"][0].matrix[0, 0]) < 4.0


# ---------------------------------------------------------------------------- synthetic
TRUE_K = np.array([[700.0, 0.0, 322.0], [0.0, 700.0, 236.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
SYN_BOARD = CharucoBoard((7, 5), 0.04, 0.03, "DICT_4X4_50")


def _synthetic_frames(n, rng, *, focal_scale=None, spread=1.0):
    """Board poses spread over the image with 10-50 degree tilts, rendered exactly."""
    frames = []
    for k in range(n):
        tilt = math.radians(rng.uniform(10, 50))
        axis = rng.uniform(0, 2 * math.pi)
        rvec = tilt * np.array([math.cos(axis), math.sin(axis), 0.0])
        R = cv2.Rodrigues(rvec)[0] @ cv2.Rodrigues(np.array([0, 0, rng.uniform(-0.4, 0.4)]))[0]
        centre = np.array([0.14, 0.10, 0.0])
        target = np.array([rng.uniform(-0.12, 0.12) * spread, rng.uniform(-0.08, 0.08) * spread,
                           rng.uniform(0.75, 1.0)])
        t = target - R @ centre
        K = TRUE_K.copy()
        if focal_scale is not None and k == n - 1:
            K[:2, :2] *= focal_scale  # a frame from another zoom: an outlier view
        frames.append(render(SYN_BOARD, homography(K, R, t), SIZE, blur_sigma=0.6,
                             noise_sigma=1.5, rng=rng))
    return frames


def _assert_matrix_within(cam, rep, n_sigma):
    """fx, fy, cx, cy within n_sigma of the reported standard deviations of the truth."""
    got = cam.matrix[[0, 1, 0, 1], [0, 1, 2, 2]]
    want = TRUE_K[[0, 1, 0, 1], [0, 1, 2, 2]]
    assert np.all(rep.matrix_std < 2.0), rep.matrix_std  # a well-posed fit: px
    assert np.all(np.abs(got - want) < n_sigma * rep.matrix_std + 0.05), (got, rep.matrix_std)


@pytest.fixture(scope="module")
def synthetic():
    return _synthetic_frames(14, np.random.default_rng(7))


def test_synthetic_ground_truth_recovered(synthetic):
    cam, rep = calibrate_camera(iter(synthetic), SYN_BOARD, warn=False)
    assert rep.rms_px < 0.05  # exact renders: the saddle corners' accuracy
    _assert_matrix_within(cam, rep, 3.0)
    assert np.abs(cam.distortion[:2]).max() < 0.05
    assert cam.size == SIZE and cam.model == "pinhole"
    np.testing.assert_array_equal(cam.rotation, 0.0)


def test_fisheye_model_on_undistorted_views(synthetic):
    cam, rep = calibrate_camera(synthetic, SYN_BOARD, model="fisheye", warn=False)
    assert cam.model == "fisheye" and cam.distortion.shape == (4,)
    np.testing.assert_allclose(cam.matrix, TRUE_K, atol=2.0)
    assert rep.rms_px < 0.1
    assert np.isnan(rep.matrix_std).all()  # fisheye solver gives no uncertainties


def test_outlier_view_rejected_and_named():
    rng = np.random.default_rng(11)
    frames = _synthetic_frames(10, rng, focal_scale=1.08)
    cam, rep = calibrate_camera(frames, SYN_BOARD, warn=False)
    assert rep.views_rejected == (9,)
    assert rep.rejected_rms_px[0] > rep.rejection_threshold_px
    assert 9 not in rep.views_used and len(rep.views_used) == 9
    _assert_matrix_within(cam, rep, 3.0)
    assert "rejected" in rep.summary() and "9" in rep.summary()


def test_video_path_streams_frames(synthetic, tmp_path):
    path = tmp_path / "calib.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, SIZE)
    assert writer.isOpened()
    for f in synthetic:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()
    cam, rep = calibrate_camera(path, SYN_BOARD, warn=False, every=2)
    assert rep.n_frames == 14 and rep.views_used == tuple(range(0, 14, 2))
    _assert_matrix_within(cam, rep, 3.0)  # JPEG-compressed frames


def test_poor_coverage_and_tilt_warn(tmp_path):
    rng = np.random.default_rng(5)
    frames = []
    for _ in range(6):  # board always in the centre, nearly facing the camera
        R = cv2.Rodrigues(np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0]))[0]
        t = np.array([0.0, 0.0, 1.2]) - R @ np.array([0.14, 0.10, 0.0])
        frames.append(render(SYN_BOARD, homography(TRUE_K, R, t), SIZE, blur_sigma=0.6))
    png = tmp_path / "coverage.png"
    with pytest.warns(UserWarning) as record:
        cam, rep = calibrate_camera(frames, SYN_BOARD, coverage_png=png)
    assert any("cover only" in str(w.message) for w in record)
    assert any("never tilted" in str(w.message) for w in record)
    assert rep.coverage_fraction < 0.5 and rep.tilt_deg.max() < 20
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 100
    text = rep.summary()
    assert "RMS reprojection error" in text and "warning" in text


def test_select_views_spreads_over_the_image():
    rng = np.random.default_rng(2)
    obj = SYN_BOARD.object_points
    views = []
    def make(frame, shift, tilt):
        R = cv2.Rodrigues(np.array([tilt, 0.0, 0.0]))[0]
        t = np.array([shift[0], shift[1], 0.9]) - R @ np.array([0.14, 0.10, 0.0])
        img = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, TRUE_K, None)[0].reshape(-1, 2)
        from calibration.boards import BoardDetection
        return View(frame, BoardDetection(np.arange(len(obj)), obj, img))
    for k in range(30):  # 30 near-duplicates in the centre
        views.append(make(k, rng.normal(0, 0.002, 2), 0.2))
    corners = [(-0.12, -0.08), (0.12, -0.08), (-0.12, 0.08), (0.12, 0.08)]
    for k, c in enumerate(corners):
        views.append(make(30 + k, c, 0.6))
    chosen = select_views(views, SIZE, 5)
    assert len(chosen) == 5
    assert set(range(30, 34)) <= set(chosen)  # every distinct view is kept
    assert select_views(views, SIZE, None) == list(range(34))


def test_bad_inputs():
    with pytest.raises(MarkerlabError, match="model"):
        calibrate_camera([], SYN_BOARD, model="kannala")
    with pytest.raises(CalibrationError, match="No frames"):
        calibrate_camera([], SYN_BOARD)
    with pytest.raises(CalibrationError, match="at least 3 frames"):
        calibrate_camera([np.full((48, 64), 128, np.uint8)] * 2, SYN_BOARD)
    with pytest.raises(MarkerlabError, match="frame 1"):
        calibrate_camera([np.zeros((48, 64), np.uint8), np.zeros((40, 64), np.uint8)], SYN_BOARD)
    with pytest.raises(FileNotFoundError):
        calibrate_camera("/nonexistent/video.mp4", SYN_BOARD)


def test_the_report_is_a_calibration_report():
    import warnings

    from calibration import CalibrationReport, CameraCalibrationReport

    root = shared_data("opencv_aruco_charuco_tutorial")
    board = CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, rep = calibrate_camera([root / f"img_0{i}.jpg" for i in range(4)], board)
    assert isinstance(rep, CameraCalibrationReport) and isinstance(rep, CalibrationReport)
    assert "RMS" in rep.summary()


def _one_row(det, n=6):
    """The first `n` corners of the view's first row of corners: all on one line."""
    row = det.object_points[:, 1] == det.object_points[0, 1]
    keep = np.flatnonzero(row)[:n]
    return BoardDetection(det.ids[keep], det.object_points[keep], det.image_points[keep])


def test_degenerate_views_are_left_out_and_counted(synthetic):
    """One view of 6 corners in one row (an edge of the board at the image's edge) made OpenCV
    stop the whole calibration (matH0.size() == Size(3, 3)); it is left out and counted."""
    views, size, _ = detect_views(synthetic, SYN_BOARD)
    bad = View(99, _one_row(views[3].detection))
    assert len(bad.detection) == 6 and degenerate_view(bad.detection) == "corners on one line"
    with pytest.raises(cv2.error, match=r"matH0.size\(\) == Size\(3, 3\)"):
        cv2.calibrateCamera([v.detection.object_points.astype(np.float32) for v in [*views, bad]],
                            [v.detection.image_points.astype(np.float32) for v in [*views, bad]],
                            size, None, None)
    cam, rep = calibrate_detections([*views, bad], size)
    ref, _ = calibrate_detections(views, size)
    np.testing.assert_allclose(cam.matrix, ref.matrix, atol=1e-9)   # as if it had never come
    assert rep.views_degenerate == {"corners on one line": (99,)} and 99 not in rep.views_used
    assert "1 degenerate view(s) left out: 1 with corners on one line (frame 99)" in rep.warnings
    few = BoardDetection(views[0].detection.ids[:5], views[0].detection.object_points[:5],
                         views[0].detection.image_points[:5])
    assert degenerate_view(few) == "too few corners" and degenerate_view(views[0].detection) is None
    with pytest.raises(TooFewViewsError, match=r"found it in 2 \(2 more view\(s\) were degenerate: 1 with too "
                                               r"few corners \(frame 7\), 1 with corners on one line"):
        calibrate_detections([views[0], views[1], View(7, few), bad], size)


def test_incomplete_video_is_named_and_ffmpeg_kept_off_stderr(tmp_path, capfd):
    path = tmp_path / "cam_0.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (160, 120))
    for i in range(10):
        w.write(np.full((120, 160, 3), 20 * i, np.uint8))
    w.release()
    path.write_bytes(path.read_bytes()[:1500])
    with pytest.raises(MarkerlabError, match=r"Could not open .*cam_0.mp4 as a video: the file is incomplete"):
        list(iter_frames(path))
    assert "moov atom" not in capfd.readouterr().err
