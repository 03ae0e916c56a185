"""The checks before any work: sources that open, one image size per camera, frame counts that
agree; on small image-folder and video sessions made here (blank frames: nothing is detected)."""

import cv2
import numpy as np
import pytest

from calibration.camera import Camera
from calibration.rig import CameraRig
from capture.app.preflight import PreflightError, preflight, trial_source
from capture.app.session import load_session, session_document, write_session

CAMERAS = ("cam_0", "cam_1", "cam_2")
SIZE = (64, 48)


def _images(folder, n, size=SIZE):
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.full((size[1], size[0], 3), 40 + i, np.uint8))
    return folder


def _video(path, n, size=SIZE):
    path.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, size)
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), 40 + 5 * i, np.uint8))
    w.release()
    return path


def _session(root, *, frames=8, walking=None, declared=None):
    """Calibration folders of 6 frames, floor stills, a static trial (4 frames) and a walking
    trial of `frames` frames per camera (`walking` overrides: camera -> count) as image folders."""
    board = {"squares": [5, 4], "square_length": 0.04, "marker_length": 0.03, "dictionary": "DICT_4X4_50"}
    (root / "floor").mkdir(parents=True)
    for cam in CAMERAS:
        _images(root / "calibration" / cam, 6)
        cv2.imwrite(str(root / "floor" / f"{cam}.png"), np.zeros((SIZE[1], SIZE[0], 3), np.uint8))
        _images(root / "trials" / "static" / cam, 4)
        _images(root / "trials" / "walking" / cam, (walking or {}).get(cam, frames))
    trials = {"static": {"static": True, "videos": {c: f"trials/static/{c}" for c in CAMERAS}},
              "walking": {"videos": {c: f"trials/walking/{c}" for c in CAMERAS}}}
    if declared is not None:
        trials["walking"]["frames"] = declared
    doc = session_document(cameras=CAMERAS, calibration={c: f"calibration/{c}" for c in CAMERAS},
                           floor={c: f"floor/{c}.png" for c in CAMERAS}, calibration_board=board,
                           floor_board=board, markers={"kind": "aruco", "dictionary": "DICT_4X4_50",
                                                       "ids": {"RASI": 0}},
                           trials=trials, static_trial="static", frame_rate=50.0)
    write_session(root, doc)
    return load_session(root)


def test_a_good_session_passes(tmp_path):
    s = _session(tmp_path / "s", declared=8)
    found = preflight(s, ["static", "walking"], calibrate=True)
    assert found.warnings == ()
    assert found.trials["walking"].frames == 8 and found.trials["static"].frames == 4
    assert found.calibration.frames == 6 and found.calibration.sizes == {c: SIZE for c in CAMERAS}
    assert found.floor_sizes == {c: SIZE for c in CAMERAS}
    assert len(trial_source(s, "walking")) == 8


def test_declared_frames_differ_from_the_videos(tmp_path):
    s = _session(tmp_path / "s", declared=40)
    with pytest.raises(PreflightError, match=r"Trial 'walking' .*trials.walking.frames = 40, but every "
                                             r"camera has 8 frames \(frame indices 8..39 are missing at the "
                                             r"end; .*cam_0, .*cam_2\).*correct trials.walking.frames in session.toml.*"
                                             r"--common-frames"):
        preflight(s, ["walking"], calibrate=False)
    with pytest.warns(UserWarning, match=r"using the 8 frames every camera has \(--common-frames\)"):
        found = preflight(s, ["walking"], calibrate=False, common_frames=True)
    assert found.trials["walking"].frames == 8 and len(found.warnings) == 1
    assert len(trial_source(s, "walking", common_frames=True)) == 8


def test_a_camera_short_at_the_end_or_with_a_hole(tmp_path):
    s = _session(tmp_path / "s", walking={"cam_1": 6})
    with pytest.raises(PreflightError, match=r"different numbers of frames: 'cam_0': 8, 'cam_1': 6 \(.*cam_1; "
                                             r"frame indices 6..7 are missing at the end\), 'cam_2': 8"):
        preflight(s, ["walking"], calibrate=False)
    with pytest.warns(UserWarning, match="using the 6 frames"):
        assert preflight(s, ["walking"], calibrate=False, common_frames=True).trials["walking"].frames == 6
    (s.root / "trials" / "walking" / "cam_2" / "000003.png").unlink()
    # a hole shifts every later frame: never accepted, not even with common_frames
    for common in (False, True):
        with pytest.raises(PreflightError, match=r"'cam_2': 7 \(.*missing file 000003.png \(file index 3\)\).*"
                                                 r"out of step.*restore the missing file"):
            preflight(s, ["walking"], calibrate=False, common_frames=common)


def test_image_size_against_the_calibration(tmp_path):
    s = _session(tmp_path / "s")
    folder = s.root / "trials" / "walking" / "cam_2"
    for p in folder.iterdir():
        cv2.imwrite(str(p), np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(PreflightError, match=r"Camera 'cam_2': the images of trial 'walking' \(.*cam_2\) are "
                                             r"32 x 24 px, but its calibration footage .* is 64 x 48 px"):
        preflight(s, ["walking"], calibrate=True)
    preflight(s, ["static"], calibrate=True)   # only the walking trial is wrong
    rig = CameraRig([Camera(c, SIZE if c != "cam_1" else (128, 96), np.diag([50.0, 50.0, 1.0]), np.zeros(5),
                            np.zeros(3), np.zeros(3)) for c in CAMERAS])
    with pytest.raises(PreflightError, match=r"Camera 'cam_1': the images of trial 'static' .* are 64 x 48 px, "
                                             r"but its calibration \(calib.toml\) is 128 x 96 px"):
        preflight(s, ["static"], calibrate=False, rig=rig, rig_file="calib.toml")


def test_floor_still_size_and_unreadable_floor(tmp_path):
    s = _session(tmp_path / "s")
    cv2.imwrite(str(s.root / "floor" / "cam_1.png"), np.zeros((96, 128, 3), np.uint8))
    with pytest.raises(PreflightError, match=r"Camera 'cam_1': the floor image .*cam_1.png is 128 x 96 px, but "
                                             r"its calibration footage .* is 64 x 48 px"):
        preflight(s, [], calibrate=True)
    (s.root / "floor" / "cam_1.png").write_bytes(b"not a png")
    with pytest.raises(PreflightError, match=r"Camera 'cam_1': cannot read the floor image"):
        preflight(s, [], calibrate=True)


def test_truncated_video_is_named_before_any_work(tmp_path, capfd):
    s = _session(tmp_path / "s")
    path = _video(s.root / "trials" / "walking" / "cam_1.mp4", 8)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    text = (s.root / "session.toml").read_text().replace('cam_1 = "trials/walking/cam_1"',
                                                         'cam_1 = "trials/walking/cam_1.mp4"')
    (s.root / "session.toml").write_text(text)
    s = load_session(s.root)
    with pytest.raises(PreflightError, match=r"Trial 'walking' .*Camera 'cam_1': cannot open video file "
                                             r".*cam_1.mp4: the file is incomplete"):
        preflight(s, ["walking"], calibrate=False)
    assert "moov atom" not in capfd.readouterr().err


def test_calibration_footage_counts(tmp_path):
    s = _session(tmp_path / "s")
    (s.root / "calibration" / "cam_0" / "000005.png").unlink()
    with pytest.raises(PreflightError, match=r"Calibration footage .*'cam_0': 5 \(.*frame index 5 is missing at "
                                             r"the end\)"):
        preflight(s, ["walking"], calibrate=True)
    preflight(s, ["walking"], calibrate=False)  # not calibrating: the footage is not read


def test_a_camera_with_noisy_images_is_named(tmp_path):
    # the same scene (a shading gradient and a dark square) through three cameras, with 1.5, 2
    # and 8 grey levels of Gaussian sensor noise
    s = _session(tmp_path / "s")
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    scene = 60.0 + 1.5 * xx + 80.0 * ((xx > 20) & (xx < 44) & (yy > 14) & (yy < 34))
    for cam, sigma in zip(CAMERAS, (1.5, 2.0, 8.0)):
        for i in range(6):
            img = np.clip(scene + rng.normal(scale=sigma, size=scene.shape), 0, 255).astype(np.uint8)
            cv2.imwrite(str(tmp_path / "s" / "calibration" / cam / f"{i:06d}.png"), np.dstack([img] * 3))
    with pytest.warns(UserWarning, match=r"camera 'cam_2': its images are noisier .* its calibration footage: "
                      r"\d\.\d\d grey levels against 1\.\d+, [45]\.\dx\)"):
        found = preflight(s, ["walking"], calibrate=True)
    assert found.image_noise["calibration"]["cam_2"] == pytest.approx(8.0, rel=0.15)
    assert found.image_noise["calibration"]["cam_0"] == pytest.approx(1.5, rel=0.25)
    assert found.image_noise["walking"]["cam_2"] < 1.0          # the trial's flat frames: no noise
    assert len(found.warnings) == 1
