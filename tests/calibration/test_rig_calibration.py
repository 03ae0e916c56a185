"""Tests of calibration.rig_calibration: the lab frame, the report, bad input."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.boards import CharucoBoard
from calibration.bundle import bundle_adjust
from calibration.camera import Camera
from calibration.intrinsics import iter_frames
from calibration.report import CalibrationReport
from calibration.rig import CameraRig
from calibration.rig_calibration import (
    T_BOARD_LAB,
    CameraWithoutBoardError,
    RigCalibrationError,
    calibrate_rig,
    lab_frame_from_detections,
    set_lab_frame,
    wand_lengths,
    weakest_link,
)
from calibration.simulation import board_views, grid_points, ring_of_cameras, unposed_guess
from tests.calibration.test_bundle import rotation_error_deg
from tests.data import shared_data

FLOOR = CharucoBoard((7, 5), 0.08, 0.06, "DICT_4X4_50")
#: An A0-sized floor board (1.0 x 0.7 m): the lab frame's axes are only as good as the floor
#: board's pose, and a camera 2.5 m away multiplies its angle error by 2.5 m.
BIG_FLOOR = CharucoBoard((10, 7), 0.1, 0.075, "DICT_4X4_50")


def floor_points_lab(board):
    """The floor board's points in the lab (board lying face up at the lab origin)."""
    return board.object_points @ np.linalg.inv(T_BOARD_LAB)[:3, :3].T


def render_floor(camera, board, px_per_m=1500):
    """An image of the floor board seen by a distortion-free camera (a homography warp)."""
    nx, ny = board.squares
    w, h = int(nx * board.square_length * px_per_m), int(ny * board.square_length * px_per_m)
    flat = board.cv_board.generateImage((w, h), marginSize=0)
    # board image pixel (u, v) = (x, y) * px_per_m (board frame, metres; OpenCV's y down)
    T_cam_board = camera.T_cam_lab @ np.linalg.inv(T_BOARD_LAB)
    H = camera.matrix @ T_cam_board[:3][:, [0, 1, 3]] @ np.diag([1 / px_per_m, 1 / px_per_m, 1])
    return cv2.warpPerspective(flat, H, camera.size, flags=cv2.INTER_AREA, borderValue=255)


def in_other_frame(rig, T_lab_other):
    """The rig re-expressed in another frame (to be brought back by the lab frame)."""
    return CameraRig([Camera.from_T_cam_lab(c.name, c.size, c.matrix, c.distortion,
                                            c.T_cam_lab @ T_lab_other) for c in rig])


def random_transform(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-2, 2, 3)
    return T


def test_lab_frame_from_images_puts_cameras_above_the_floor():
    rng = np.random.default_rng(2)
    truth = CameraRig([dataclasses.replace(c, distortion=np.zeros(5))
                       for c in ring_of_cameras(rng, n_cams=3, radius=1.2)])
    # aim the cameras down at the floor board (the synthetic rig looks at the volume centre)
    truth = CameraRig([Camera.look_at(c.name, c.size, c.matrix, c.center, [0.28, -0.2, 0.0])
                       for c in truth])
    images = {c.name: render_floor(c, FLOOR) for c in truth}
    moved = in_other_frame(truth, random_transform(rng))
    lab = set_lab_frame(moved, images, FLOOR)
    for est, true in zip(lab, truth):
        assert est.center[2] > 1.0                       # above the floor: positive lab Z
        # rendered floor corners are exact to ~0.05 px: 0.5 mm, 0.05 degree
        np.testing.assert_allclose(est.center, true.center, atol=5e-4)
        assert rotation_error_deg(est, true) < 0.05


def test_synthetic_rig_in_the_lab_frame_matches_truth():
    """Acceptance (a): 4 cameras, perturbed intrinsics, 2 mm and 0.1 degree in the lab frame."""
    rng = np.random.default_rng(7)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, _ = board_views(cams, obj, 60, rng)
    result = bundle_adjust([unposed_guess(c) for c in cams], img, obj)
    floor_px = np.stack([c.project(floor_points_lab(BIG_FLOOR)) for c in cams])
    floor_px += rng.normal(0, 0.2, floor_px.shape)
    floor_px[~np.stack([c.in_image(p) for c, p in zip(cams, floor_px)])] = np.nan
    lab = lab_frame_from_detections(CameraRig(result.cameras), floor_px, BIG_FLOOR.object_points)
    for est, true in zip(lab, cams):
        assert np.linalg.norm(est.center - true.center) < 2e-3, est.name        # 2 mm
        assert rotation_error_deg(est, true) < 0.1, est.name                    # 0.1 degree
        assert est.center[2] > 1.0


def test_floor_board_seen_by_no_camera_fails():
    rng = np.random.default_rng(1)
    rig = CameraRig(ring_of_cameras(rng, n_cams=2))
    blank = np.full((720, 1280), 255, np.uint8)
    with pytest.raises(RigCalibrationError, match="floor board was not detected"):
        set_lab_frame(rig, {"cam0": blank, "cam1": blank}, FLOOR)
    with pytest.raises(RigCalibrationError, match=r"cameras \['camX'\] that are not in the rig"):
        set_lab_frame(rig, {"camX": blank}, FLOOR)


# ---------------------------------------------------------------------------- bad input
BOARD = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)


def blank_frames(n):
    return [np.zeros((72, 128), np.uint8) for _ in range(n)]


def test_mismatched_frame_counts_fail_naming_cameras():
    with pytest.raises(RigCalibrationError, match="a: 3, b: 4"):
        calibrate_rig({"a": blank_frames(3), "b": blank_frames(4)}, BOARD)


def test_board_never_detected_fails_naming_camera_and_file():
    video = shared_data("caliscope_multicam") / "post_optimization/calibration/extrinsic/cam_0.mp4"
    wrong = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=False)   # not inverted
    frames = iter(blank_frames(57))
    # no camera sees the board: the footage given as a file is checked against the definition
    with pytest.raises(CameraWithoutBoardError,
                       match=r"never detected by any camera \('cam_0' \(.*cam_0\.mp4\), 'cam_1'\) in 57 "
                             r"frames\. Checked against 5 frames of camera 'cam_0': .*The print looks like an "
                             r"inverted \(white-on-black\) print") as err:
        calibrate_rig({"cam_0": video, "cam_1": frames}, wrong)
    assert err.value.cameras == ("cam_0", "cam_1")


def test_camera_seeing_nothing_fails_naming_it():
    with pytest.raises(RigCalibrationError, match="never detected by any camera \\('dark', 'also'\\)"):
        calibrate_rig({"dark": blank_frames(2), "also": blank_frames(2)}, BOARD)


def test_one_blind_camera_is_named_against_the_others():
    """The board definition is right when other cameras detect the board: the camera is named,
    with the others' counts, and the fix is about the camera, not the definition."""
    video = shared_data("caliscope_multicam") / "post_optimization/calibration/extrinsic/cam_0.mp4"
    n = sum(1 for _ in iter_frames(video))
    with pytest.raises(CameraWithoutBoardError, match=rf"never detected by camera 'dark' in its {n} frames, "
                                                      r"while the other cameras detected it \(cam_0 in \d+ "
                                                      r"frames\).*calibrate without it") as err:
        calibrate_rig({"cam_0": video, "dark": iter(blank_frames(n))}, BOARD)
    assert err.value.cameras == ("dark",)


def test_corrupt_video_fails_naming_camera_and_file(tmp_path):
    bad = tmp_path / "cam_1.mp4"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(RigCalibrationError, match=r"camera 'cam_1' \(.*cam_1\.mp4\)"):
        calibrate_rig({"cam_1": bad, "cam_2": blank_frames(3)}, BOARD)
    with pytest.raises(RigCalibrationError, match=r"camera 'cam_3' \(.*nothing\.mp4\)"):
        calibrate_rig({"cam_3": tmp_path / "nothing.mp4"}, BOARD)


def test_views_must_be_a_dict():
    with pytest.raises(RigCalibrationError, match="Expected `views` as a dict"):
        calibrate_rig([blank_frames(2)], BOARD)


def test_wand_lengths_with_the_true_rig():
    rng = np.random.default_rng(9)
    rig = CameraRig(ring_of_cameras(rng, n_cams=3))
    a = np.array([0, 0, 0.8]) + rng.uniform(-0.4, 0.4, (20, 3))
    b = a + [0.0, 0.3, 0.0]
    px = np.stack([c.project(np.stack([a, b], axis=1)) for c in rig])
    px[1:, 0, 0] = np.nan                        # frame 0: end A seen by one camera only
    lengths = wand_lengths(rig, px)
    assert np.isnan(lengths[0])
    np.testing.assert_allclose(lengths[1:], 0.3, atol=1e-9)     # exact projections


# ---------------------------------------------------------------------------- rendered session
# A small session from the project's renderer (tests.data.RIG_SESSION, rendered once per test run
# by tests/conftest.py): 4 cameras (at the corners of the volume, 90 deg apart), 24 frames of the
# hand-held board, the floor board; PNG frames (exact bytes).


@pytest.fixture(scope="module")
def rendered(rig_session):
    from capture.app.session import load_session

    folder = rig_session
    session = load_session(folder)
    floor = {name: cv2.imread(str(path)) for name, path in session.floor_images().items()}
    rig, report = calibrate_rig(session.calibration_sources(), session.calibration_board,
                                floor_views=floor, floor_board=session.floor_board)
    truth = CameraRig.load(folder / "truth" / "calibration.toml")
    return folder, session, floor, rig, report, truth


def test_rendered_session_calibrates_to_the_truth(rendered):
    """Acceptance: camera centres within 2 mm and orientations within 0.1 degree of the truth
    in the lab frame of the floor board, from the rendered footage alone (own intrinsics)."""
    *_, rig, report, truth = rendered
    assert report.frame == "lab"
    assert isinstance(report, CalibrationReport)        # DESIGN.md: calibrate_rig's report type
    for est, true in zip(rig, truth):
        assert np.linalg.norm(est.center - true.center) < 2e-3, est.name          # 2 mm
        assert rotation_error_deg(est, true) < 0.1, est.name                      # 0.1 degree
    # no shared bias along lab Z (the lab frame's height): within the per-camera tolerance / 2
    dz = np.array([e.center[2] - t.center[2] for e, t in zip(rig, truth)])
    assert abs(dz.mean()) < 1e-3


def test_rendered_session_reprojection_rms_is_the_detection_noise(rendered):
    folder, _, _, rig, report, _ = rendered
    truth = np.load(folder / "truth" / "calibration" / "board.npz")
    used = report.views_used[..., None] & np.isfinite(report.image_points[..., 0])
    err = np.where(used[..., None], report.image_points - truth["uv"], np.nan)
    for k, name in enumerate(rig.names):
        # the renderer's image noise gives the corners an error of ~0.015 px against the exact
        # projections; the 2-D RMS of the adjustment's residuals matches sqrt(2) times its
        # per-coordinate RMS within 10 % (the parameters absorb a little of it)
        injected = np.sqrt(np.nanmean(err[k] ** 2)) * np.sqrt(2)
        np.testing.assert_allclose(report.per_camera_rms_px[name], injected, rtol=0.10)


def test_rendered_session_noise_estimate_is_the_detections(rendered):
    folder, _, _, rig, report, _ = rendered
    truth = np.load(folder / "truth" / "calibration" / "board.npz")
    used = report.views_used[..., None] & np.isfinite(report.image_points[..., 0])
    err = np.where(used[..., None], report.image_points - truth["uv"], np.nan)
    # the noise the intrinsics prior was weighed against is the detections', not 1 px
    per_coordinate = np.sqrt(np.nanmean(err ** 2))
    assert per_coordinate / 2 < report.noise_px < 3 * per_coordinate


def test_rendered_session_floor_view_rms_is_its_detection_error(rendered):
    """The floor view's RMS is reported on its own (its slanted corners are the less precise
    ones): it matches the floor detections' error against the exact projections."""
    folder, session, floor, rig, report, _ = rendered
    truth = np.load(folder / "truth" / "floor.npz")
    assert list(report.floor_rms_px) == list(rig.names)
    for k, name in enumerate(rig.names):
        det = session.floor_board.detect(floor[name])
        assert len(det) >= 20, name                   # of 54 corners, seen at 70 deg
        err = det.image_points - truth["uv"][k][det.ids]
        injected = np.sqrt(np.mean(np.sum(err ** 2, axis=1)))
        np.testing.assert_allclose(report.floor_rms_px[name], injected, rtol=0.15)
        assert f"floor view RMS {report.floor_rms_px[name]:.3f} px" in report.summary()


def test_rendered_session_intrinsics_are_refined(rendered):
    *_, rig, report, truth = rendered
    start = report.initial_cameras
    f_start = np.array([abs(s.matrix[0, 0] - t.matrix[0, 0]) for s, t in zip(start, truth)])
    f_end = np.array([abs(e.matrix[0, 0] - t.matrix[0, 0]) for e, t in zip(rig, truth)])
    pp_end = np.array([np.abs(e.matrix[:2, 2] - t.matrix[:2, 2]).max() for e, t in zip(rig, truth)])
    # the single-camera calibrations (8-9 views each, tilted up to ~50 deg) leave the focal
    # lengths 0.1-0.9 px off (mean 0.34); the joint adjustment brings them closer (mean 0.25,
    # all under 0.5 px) and the principal points to within 1.5 px (the camera's yaw takes up
    # what is left; the corner rig's long lenses, f ~ 1.9 image widths: 0.5-1.25 px)
    assert f_end.mean() < f_start.mean()
    assert f_end.max() < 0.5                                        # px, of f ~ 1800 px
    assert pp_end.max() < 1.5


def test_rendered_board_views_alone_leave_the_rig_split(rendered):
    """The renderer shows the board to each camera alone and to neighbouring pairs: in 24
    frames a split of the rig shares only a few board views (2 here), which is why the floor
    board joins the adjustment; the report says so without warning, since the floor links
    them."""
    *_, report, _ = rendered
    assert report.weakest_link < 5
    assert not any("share only" in w for w in report.warnings)


def test_weakest_link_finds_the_split():
    used = np.zeros((4, 10), bool)
    used[[0, 2], :6] = True                 # cameras 0 and 2 share 6 views
    used[[1, 3], 6:] = True                 # cameras 1 and 3 share 4
    used[[0, 1], 9] = True                  # one view links the pairs
    shared, a, b = weakest_link(used)
    assert shared == 1 and sorted([a, b]) == [[0, 2], [1, 3]]
    used[:, 9] = False
    assert weakest_link(used)[0] == 0       # split


class _OneRowAt:
    """The session's board, but in one given frame only its first row of corners is found
    (as when the board's edge alone is in view at the image's edge): a degenerate view."""

    def __init__(self, board, frame):
        self.board, self.frame = board, frame
        self.object_points = board.object_points

    def detect(self, image):
        det = self.board.detect(image)
        if image is not self.frame or not len(det):
            return det
        row = det.object_points[:, 1] == det.object_points[0, 1]
        keep = np.flatnonzero(row)[:6]
        return type(det)(det.ids[keep], det.object_points[keep], det.image_points[keep])


def test_unsynchronised_camera_keeps_its_floor_view_and_a_degenerate_view_is_dropped(rig_session):
    """cam_01's calibration frames one frame late (a time offset): many of its board views are
    left out as desynchronised, but never its floor still, which holds its place in the lab
    (before: the floor view was left out too and cam_01 came out 2.1 m off). One view of
    cam_02 with its corners on one line is left out and counted, not fatal."""
    from capture.app.session import load_session

    session = load_session(rig_session)
    floor = {n: cv2.imread(str(p)) for n, p in session.floor_images().items()}
    frames = {n: list(iter_frames(p)) for n, p in session.calibration_sources().items()}
    late = frames["cam_01"]
    frames["cam_01"] = late[1:] + late[:1]
    n = len(late)
    bad = next(k for k in range(n) if len(session.calibration_board.detect(frames["cam_02"][k])) >= 12)
    board = _OneRowAt(session.calibration_board, frames["cam_02"][bad])
    rig, report = calibrate_rig(frames, board, floor_views=floor, floor_board=session.floor_board)
    assert any(name == "cam_01" for name, _ in report.desynchronised)
    assert all(f < n for _, f in report.desynchronised)             # frame n is the floor still
    assert np.isfinite(report.floor_rms_px["cam_01"])
    assert report.degenerate_views["cam_02"].get("corners on one line") == 1
    assert "cam_02: degenerate view(s) left out: 1 with corners on one line" in report.summary()
    truth = CameraRig.load(rig_session / "truth" / "calibration.toml")
    for est, true in zip(rig, truth):  # 0.4-2.2 mm measured
        assert np.linalg.norm(est.center - true.center) < 5e-3, est.name


@pytest.mark.parametrize(("rms", "named"), [
    ((0.0366, 0.0317, 0.1240, 0.0330, 0.0413), ["cam_02"]),
    # the field session's calibration (cam_02 with sensor noise, defocus and compression: 1.8x,
    # named by its images' noise instead) and rendered cameras alike (up to 2x)
    ((0.0366, 0.0317, 0.0618, 0.0330, 0.0413), []),
    ((0.0289, 0.0350, 0.0166, 0.0176), []),
])
def test_a_noisy_camera_is_named_with_its_rms(rms, named):
    from types import SimpleNamespace

    from calibration.rig_calibration import _noisy

    names = tuple(f"cam_{k:02d}" for k in range(len(rms)))
    found = _noisy(SimpleNamespace(cameras=names, per_camera_rms_px=dict(zip(names, rms))))
    assert [w.split("'")[1] for w in found] == named
    for w in found:
        assert "0.124 px against 0.035 px, 3.6x" in w


def test_rendered_cameras_in_focus_are_not_called_noisy(rendered):
    *_, report, _ = rendered
    assert not [w for w in report.warnings if "noisier" in w], report.warnings
