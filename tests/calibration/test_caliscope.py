"""Acceptance on real footage: caliscope's 4-webcam ChArUco recording (post_optimization).

The board (inverted ChArUco, 4 x 5 squares of 54.0 mm, DICT_4X4_1000) is waved through the
volume; its 12 inner corners are 54.0 mm apart. The rig is calibrated from the four videos
(initial intrinsics from caliscope's camera_array.toml, refined in the adjustment), every
frame seen by two or more cameras is triangulated, and the spacing of horizontally and
vertically adjacent corners is compared with the printed 54.0 mm. Caliscope's own
calibration of this footage, measured the same way, is the reference to beat
(README: 53.82 +/- 0.78 mm by caliscope's triangulation; 53.78 +/- 0.62 mm by ours).
"""

import numpy as np
import pytest

from calibration.boards import CharucoBoard
from calibration.bundle import triangulate_linear
from calibration.rig import CameraRig
from calibration.rig_calibration import calibrate_rig
from tests.data import shared_data

BOARD = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)
SQUARE_MM = 54.0


def corner_spacing_mm(rig, image_points):
    """Adjacent-corner distances (n_frames, 17) mm of the 3 x 4 corner grid, NaN if unseen."""
    p = triangulate_linear(list(rig), image_points)             # (n_frames, 12, 3)
    grid = p.reshape(len(p), 4, 3, 3)                            # ids row-major, 3 per row
    along_x = np.linalg.norm(np.diff(grid, axis=2), axis=-1).reshape(len(p), -1)
    along_y = np.linalg.norm(np.diff(grid, axis=1), axis=-1).reshape(len(p), -1)
    return 1e3 * np.concatenate([along_x, along_y], axis=1)


def stretch_mm(spacing):
    """The board's stretch over the volume: max - min of the per-frame mean spacing, over
    every frame seen by two or more cameras (the acceptance measure, target <= 0.45 mm)."""
    seen = np.isfinite(spacing).any(axis=1)
    per_frame = np.nanmean(spacing[seen], axis=1)
    return per_frame.max() - per_frame.min()


def origin_frame(names):
    """Video frame 45 (sync index 80) of every camera: the board where caliscope put its origin."""
    import cv2

    root = shared_data("caliscope_multicam") / "post_optimization"
    images = {}
    for name in names:
        cap = cv2.VideoCapture(str(root / "calibration" / "extrinsic" / f"{name}.mp4"))
        cap.set(cv2.CAP_PROP_POS_FRAMES, 45)
        ok, images[name] = cap.read()
        cap.release()
        assert ok, name
    return images


@pytest.fixture(scope="module")
def calibrated():
    root = shared_data("caliscope_multicam") / "post_optimization"
    initial = CameraRig.load(root / "camera_array.toml")
    videos = {name: root / "calibration" / "extrinsic" / f"{name}.mp4" for name in initial.names}
    rig, report = calibrate_rig(videos, BOARD, initial)
    return initial, rig, report


def test_reprojection_rms_per_camera_under_one_pixel(calibrated):
    _, rig, report = calibrated
    assert report.n_frames == 57
    for name in rig.names:
        assert report.per_camera_rms_px[name] <= 1.0, name
        assert report.views_per_camera[name] >= 10, name


def test_desynchronised_views_are_listed(calibrated):
    _, rig, report = calibrated
    # unsynchronised webcams: some views are displaced against the others
    assert len(report.desynchronised) > 0
    for name, frame in report.desynchronised:
        assert name in rig.names and 0 <= frame < 57
        assert not report.views_used[rig.index(name), frame]


def test_the_out_of_step_camera_is_named(calibrated):
    """cam_1's views sit a median 4.2 px off the board pose of the other cameras (most of its
    views are left out as desynchronised): the report says so, of it alone."""
    _, rig, report = calibrated
    named = [w for w in report.warnings if "desynchronised" in w]
    assert len(named) == 1 and named[0].startswith("camera 'cam_1'")
    assert "Synchronise the cameras" in report.summary()


def test_board_square_is_54_mm_across_the_volume(calibrated):
    initial, rig, report = calibrated
    used = np.where(report.views_used[..., None, None], report.image_points, np.nan)
    spacing = corner_spacing_mm(rig, used)
    seen = np.isfinite(spacing).any(axis=1)
    assert seen.sum() >= 50                          # frames seen by two or more cameras
    assert abs(np.nanmean(spacing) - SQUARE_MM) < 0.2
    assert np.nanstd(spacing) <= 0.55
    assert stretch_mm(spacing) <= 0.55                  # 0.52 mm today; the target is below
    # better than caliscope's own calibration measured the same way (all its views)
    reference = corner_spacing_mm(initial, report.image_points)
    assert np.nanstd(spacing) < np.nanstd(reference)
    assert abs(np.nanmean(spacing) - SQUARE_MM) < abs(np.nanmean(reference) - SQUARE_MM)


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "stretch 0.52 mm (max - min of the per-frame mean spacing, 53 frames). The webcams are "
    "desynchronised by tens of milliseconds: cam_1's views sit 4.2 px (median) off the board "
    "pose of the other cameras, and per-view time offsets fitted along the board's motion "
    "spread over 94 ms (interquartile). Which views are kept then sets the stretch: the "
    "chi-square test of each view against the others (consistency_alpha, below) keeps those "
    "that agree and reaches 0.25 mm, but on a synthetic desynchronised rig with known truth "
    "the same test does not make the cameras more accurate (8 seeds: 15.3 against 15.5 mm, "
    "0.35 against 0.31 deg), so it is not the default (benchmarks/RESULTS_calibration.md)"))
def test_board_stretch_meets_the_target(calibrated):
    _, rig, report = calibrated
    used = np.where(report.views_used[..., None, None], report.image_points, np.nan)
    assert stretch_mm(corner_spacing_mm(rig, used)) <= 0.45



def test_chi_square_consistency_test_keeps_views_that_agree(calibrated):
    """With the optional test of each view against its frame's other views, the views kept
    agree on a board of 54.0 mm within the acceptance figures (a measure of the views kept,
    which the selection favours, not of the cameras' accuracy alone)."""
    from calibration.bundle import bundle_adjust

    initial, _, report = calibrated
    plain = bundle_adjust(list(initial), report.image_points, BOARD.object_points)
    result = bundle_adjust(list(initial), report.image_points, BOARD.object_points,
                           consistency_alpha=0.01)
    assert set(plain.desynchronised) != set(result.desynchronised)
    used = np.isfinite(result.view_rms_px)
    spacing = corner_spacing_mm(result.cameras, np.where(used[..., None, None],
                                                         report.image_points, np.nan))
    assert np.isfinite(spacing).any(axis=1).sum() >= 45           # of 57 frames (48 today)
    assert abs(np.nanmean(spacing) - SQUARE_MM) < 0.2
    assert np.nanstd(spacing) <= 0.55
    assert stretch_mm(spacing) <= 0.45
    assert np.all(result.rms_px <= 1.0)
    # cam_1, the least synchronised camera, keeps the fewest views
    assert np.argmin(result.views_used) == 1 and result.views_used.min() >= 8


def test_lab_frame_from_caliscope_origin_frame(calibrated):
    """Caliscope set its world origin on the board at sync index 80 (capture_volume.toml),
    video frame 45: our lab frame from that frame puts every camera above the board, at the
    distance from the origin that caliscope's own calibration gives."""
    from calibration.rig_calibration import set_lab_frame

    initial, rig, _ = calibrated
    lab = set_lab_frame(rig, origin_frame(rig.names), BOARD)
    for ours, theirs in zip(lab, initial):
        assert ours.center[2] > 0.5, ours.name                   # above the board, Z up
        assert ours.rotation_matrix[2, 2] < -0.5, ours.name      # looking down at it
        # caliscope's world axes differ from ours, its origin is the same board corner; its
        # calibration is another estimate, not the truth: agree within 1.5 % (2 cm at 1.4 m)
        d_ours, d_theirs = np.linalg.norm(ours.center), np.linalg.norm(theirs.center)
        assert abs(d_ours - d_theirs) < 0.015 * d_theirs, ours.name


def test_floor_views_joining_the_adjustment_give_the_same_lab(calibrated):
    from calibration.rig_calibration import set_lab_frame

    initial, rig, _ = calibrated
    root = shared_data("caliscope_multicam") / "post_optimization"
    videos = {name: root / "calibration" / "extrinsic" / f"{name}.mp4" for name in initial.names}
    floor = origin_frame(initial.names)
    joint, report = calibrate_rig(videos, BOARD, initial, floor_views=floor)
    after = set_lab_frame(rig, floor, BOARD)
    assert report.frame == "lab"
    for a, b in zip(joint, after):
        assert a.center[2] > 0.5, a.name
        # two estimates of one lab frame from the same footage: within 1 cm
        assert np.linalg.norm(a.center - b.center) < 0.01, a.name


# ---------------------------------------------------------------------------- per-camera noise
def opencv_charuco_corners(names):
    """OpenCV's own ChArUco corners (CharucoDetector, marker corners refined by
    CORNER_REFINE_SUBPIX, on 255 - grey: the print is inverted) in every frame of every camera:
    (n_cams, 57, 12, 2) pixels, NaN where not found. Independent of markerlab's detector."""
    import cv2

    root = shared_data("caliscope_multicam") / "post_optimization"
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    board = cv2.aruco.CharucoBoard((4, 5), 0.054, 0.0405, dictionary)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)
    out = []
    for name in names:
        cap = cv2.VideoCapture(str(root / "calibration" / "extrinsic" / f"{name}.mp4"))
        frames = []
        while True:
            ok, image = cap.read()
            if not ok:
                break
            corners, ids, _, _ = detector.detectBoard(255 - cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
            px = np.full((12, 2), np.nan)
            if ids is not None and len(ids):
                px[np.ravel(ids)] = np.asarray(corners).reshape(-1, 2)
            frames.append(px)
        cap.release()
        out.append(np.stack(frames))
    return np.stack(out)


def adjacent_pairs():
    """Index pairs (17, 2) of horizontally and vertically adjacent corners of the 3 x 4 grid."""
    pairs = [(i, i + 1) for i in range(12) if i % 3 != 2] + [(i, i + 3) for i in range(9)]
    return np.array(pairs)


@pytest.fixture(scope="module")
def own_intrinsics():
    """The rig calibrated from the four videos alone (each camera's intrinsics from its own
    views), and OpenCV's corners of every frame."""
    root = shared_data("caliscope_multicam") / "post_optimization"
    names = CameraRig.load(root / "camera_array.toml").names
    videos = {name: root / "calibration" / "extrinsic" / f"{name}.mp4" for name in names}
    rig, report = calibrate_rig(videos, BOARD)
    return rig, report, opencv_charuco_corners(names)


def test_each_camera_carries_its_measured_noise(calibrated, own_intrinsics, tmp_path):
    """The calibration residuals give each camera's noise; the out-of-step cam_1 gets the
    spread of its views' offsets against the other cameras' board pose instead (several px)."""
    for rig, report in (calibrated[1:], own_intrinsics[:2]):
        noise = {c.name: c.pixel_noise for c in rig}
        assert noise == report.pixel_noise_px
        for name in ("cam_0", "cam_2", "cam_3"):
            # per coordinate: the per-camera 2-D RMS over sqrt(2)
            assert noise[name] == pytest.approx(report.per_camera_rms_px[name] / np.sqrt(2),
                                                rel=1e-9)
        assert noise["cam_1"] > 3.0 > 5 * max(noise["cam_0"], noise["cam_2"], noise["cam_3"])
        rig.save(tmp_path / "calibration.toml")
        assert CameraRig.load(tmp_path / "calibration.toml") == rig


def test_estimated_noise_puts_the_square_at_54_mm(own_intrinsics):
    """OpenCV's corners, triangulated from all four cameras with the rig calibrated from the
    videos alone: over the adjacent corners both seen by 3 or more cameras (753 pairs), the
    spacing with the noise estimated per camera is 54.04 +/- 0.35 mm, against 54.13 +/- 0.73
    with 0.5 px for every camera, 53.74 +/- 0.53 through caliscope's calibration, and
    54.02 +/- 0.37 with cam_1 left out of the triangulation."""
    from capture.triangulation import triangulate

    rig, _, corners = own_intrinsics
    pairs = adjacent_pairs()
    seen = np.isfinite(corners[..., 0]).sum(axis=0)                       # (57, 12)
    three = (seen[:, pairs[:, 0]] >= 3) & (seen[:, pairs[:, 1]] >= 3)
    assert three.sum() == 753

    def spacing_mm(tri):
        p = tri.points
        return 1e3 * np.linalg.norm(p[:, pairs[:, 0]] - p[:, pairs[:, 1]], axis=-1)[three]

    estimated = triangulate(rig, corners, pixel_noise="estimate")
    s = spacing_mm(estimated)
    assert abs(s.mean() - SQUARE_MM) < 0.1 and s.std() <= 0.40
    equal = spacing_mm(triangulate(rig, corners, pixel_noise=0.5))
    assert s.std() < 0.6 * equal.std()
    root = shared_data("caliscope_multicam") / "post_optimization"
    theirs = spacing_mm(triangulate(CameraRig.load(root / "camera_array.toml"), corners))
    assert s.std() < theirs.std() and abs(s.mean() - SQUARE_MM) < abs(theirs.mean() - SQUARE_MM)
    # cam_1, out of step, is found the noisiest by far
    noise = dict(zip(rig.names, estimated.pixel_noise))
    assert noise["cam_1"] > 5 * max(noise["cam_0"], noise["cam_2"], noise["cam_3"])
    # as good as leaving cam_1 out, which the figures measured before knew to do
    without = corners.copy()
    without[1] = np.nan
    assert s.std() <= spacing_mm(triangulate(rig, without, pixel_noise=0.5)).std() + 0.02
