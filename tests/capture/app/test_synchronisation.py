"""The pipeline on a rendered session whose cameras are out of step: time offsets estimated
from the calibration board's motion (or a trial's markers, or given in session.toml), the
board's and the trials' 2D tracks resampled to the common instants, the cameras named.

The session (rendered once, 4 cameras at 640 x 480, 50 fps): calibration footage in 24 bursts
of 5 consecutive frames, a 20-frame walk; cam_01, cam_02 and cam_03 expose 8 ms late, 12 ms
early and 5 ms late. The truth is at the common instants.
"""

import json
import shutil

import numpy as np
import pytest

from capture.app.calibrate import calibrate_session
from capture.app.demo import compare_with_truth
from capture.app.session import load_session
from capture.app.track import track_trial
from synthetic_images.session import make_session
from synthetic_images.truth import TruthFolder, read_markers

OFFSETS = {"cam_01": 0.008, "cam_02": -0.012, "cam_03": 0.005}
TRUE = np.array([0.0, 0.008, -0.012, 0.005])

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    return make_session(tmp_path_factory.mktemp("desync") / "session", cameras=4, size=(640, 480),
                        frames=20, static_frames=1, calibration_frames=120, calibration_burst=5,
                        time_offsets=OFFSETS, seed=2, processes=2)


@pytest.fixture(scope="module")
def calibrated(rendered, tmp_path_factory):
    """A copy of the session, calibrated."""
    folder = shutil.copytree(rendered, tmp_path_factory.mktemp("calibrated") / "session")
    session = load_session(folder)
    return session, calibrate_session(session, progress=False)


def _marker_rms_mm(session, trial="walking"):
    labels, truth = read_markers(TruthFolder(session.truth).markers(trial))
    from capture.trajectories import MarkerTrajectories

    traj = MarkerTrajectories.from_csv(session.output / trial / "markers.csv")
    cols = [traj.labels.index(lab) for lab in labels if lab in traj.labels]
    ref = truth[:, [labels.index(lab) for lab in labels if lab in traj.labels]]
    d = np.linalg.norm(traj.positions[:, cols] - ref, axis=-1)
    return 1e3 * np.sqrt(np.nanmean(d ** 2)), np.isfinite(d).mean()


def test_board_offsets_recovered_and_cameras_named(calibrated):
    session, _ = calibrated
    cal = json.loads((session.output / "calibration.json").read_text())
    t = cal["time_offsets"]
    assert t["method"] == "board" and t["cameras"] == list(session.cameras)
    np.testing.assert_allclose(t["offsets_s"], TRUE, atol=1e-3)      # the 1 ms target
    # the standard errors are honest: the errors within 4 of them (or 0.1 ms)
    err = np.abs(np.array(t["offsets_s"]) - TRUE)
    assert np.all(err[1:] <= np.maximum(4 * np.array(t["stderr_s"][1:]), 1e-4))
    assert t["desynchronised"] == ["cam_01", "cam_02", "cam_03"]
    for k, name in enumerate(t["cameras"][1:], start=1):        # each named, with its figures
        (warning,) = [w for w in cal["warnings"] if f"camera '{name}' is out of step" in w]
        assert f"{1e3 * t['offsets_s'][k]:+.2f} +/- {1e3 * t['stderr_s'][k]:.2f} ms" in warning
    # with the offsets the board fits to its noise; as recorded it did not
    assert np.all(np.array(t["rms_uncorrected_px"][1:]) > 2 * np.array(t["rms_px"][1:]))


def test_calibration_with_offsets_corrected_matches_the_truth(calibrated):
    session, _ = calibrated
    cal = compare_with_truth(session)["calibration"]
    # a 640 x 480 rig from 120 frames: a few millimetres (the field target is 3 mm at 1280 x 720)
    for name, err in cal.items():
        assert err["position_mm"] < 5.0, name
        assert err["rotation_deg"] < 0.2, name


def test_walking_trial_resampled_with_the_board_offsets(calibrated):
    session, rig = calibrated
    track_trial(session, "walking", rig, progress=False)
    summary = json.loads((session.output / "walking" / "summary.json").read_text())["markers"]
    assert summary["time_offsets"]["source"] == "calibration"
    rms, coverage = _marker_rms_mm(session)
    # uncorrected, a 12 ms offset puts walking feet tens of mm apart between cameras
    assert rms < 3.0 and coverage > 0.6


def test_markers_time_the_cameras_without_board_offsets(calibrated, tmp_path):
    """Tracked with a calibration file that has no board offsets beside it (the true rig),
    the walking trial's own markers time the cameras, and the warnings name them."""
    session, _ = calibrated
    folder = shutil.copytree(session.root, tmp_path / "session")
    s = load_session(folder)
    truth_rig = TruthFolder(s.truth).rig
    from calibration.rig import CameraRig

    track_trial(s, "walking", CameraRig.load(truth_rig), progress=False, force=True,
                calibration_file=truth_rig)
    t = json.loads((s.output / "walking" / "summary.json").read_text())["markers"]["time_offsets"]
    assert t["method"] == "markers" and t["source"] == "markers of walking"
    # 20 frames at 640 x 480: every marker is seen by two cameras at most, and the tags'
    # detection errors (0.12-0.19 px median, smooth in time) are not white; an eighth of a
    # frame (the board gives 0.1 ms on the same rig)
    np.testing.assert_allclose(t["offsets_s"], TRUE, atol=2.5e-3)
    assert t["desynchronised"] == ["cam_01", "cam_02", "cam_03"]
    assert all(any(f"'{name}'" in w for w in t["warnings"]) for name in OFFSETS)
    assert _marker_rms_mm(s)[0] < 3.0


def test_given_offsets_are_used_as_given(calibrated, tmp_path):
    session, rig = calibrated
    folder = shutil.copytree(session.root, tmp_path / "session")
    toml = folder / "session.toml"
    text = toml.read_text().replace("[cameras.calibration]", "[cameras.time_offsets]\n"
                                    + "".join(f"{k} = {v}\n" for k, v in OFFSETS.items())
                                    + "\n[cameras.calibration]", 1)
    toml.write_text(text)
    s = load_session(folder)
    assert s.time_offsets == OFFSETS
    track_trial(s, "walking", rig, progress=False, force=True)
    t = json.loads((s.output / "walking" / "summary.json").read_text())["markers"]["time_offsets"]
    assert t["method"] == "given" and t["source"] == "session.toml"
    np.testing.assert_array_equal(t["offsets_s"], TRUE)
    assert _marker_rms_mm(s)[0] < 3.0
