"""Pipeline machinery: step records, marker processing, summaries, kinematics from marker files."""

import json
import os

import numpy as np
import pytest

from capture.app.pipeline import (
    StepCache,
    file_fingerprint,
    kinematics_from_files,
    marker_summary,
    process_markers,
    read_markers,
    write_json,
)
from capture.trajectories import MarkerTrajectories
from kinematics.model import MissingMarkersError
from tests.kinematics._lower_limb_subject import subject

MEDIAL = ("LMFE", "RMFE", "LMMA", "RMMA")


# --------------------------------------------------------------------------- step records


def test_step_cache_fresh_only_with_same_inputs_and_intact_outputs(tmp_path):
    out = tmp_path / "output"
    out.mkdir()
    f = out / "a.txt"
    f.write_text("one")
    cache = StepCache(out)
    assert not cache.fresh("step", {"p": 1})
    cache.record("step", {"p": 1, "x": np.float64(2.5)}, [f])
    again = StepCache(out)  # read back from steps.json
    assert again.fresh("step", {"p": 1, "x": 2.5})
    assert not again.fresh("step", {"p": 2, "x": 2.5})
    assert not again.fresh("other", {"p": 1, "x": 2.5})
    f.write_text("changed!")  # an output edited by hand: the step runs again
    assert not again.fresh("step", {"p": 1, "x": 2.5})
    again.record("step", {"p": 1}, [f])
    f.unlink()
    assert not StepCache(out).fresh("step", {"p": 1})
    again.forget("step")
    assert "step" not in StepCache(out).steps


def test_step_cache_ignores_a_corrupt_record(tmp_path):
    (tmp_path / "steps.json").write_text("{not json")
    assert StepCache(tmp_path).steps == {}


def test_file_fingerprint_sees_size_and_time_of_every_file(tmp_path):
    d = tmp_path / "videos"
    (d / "sub").mkdir(parents=True)
    (d / "sub" / "a.mp4").write_bytes(b"12")
    (d / ".hidden").write_bytes(b"x")
    fp = file_fingerprint(d)
    assert list(fp) == ["sub/a.mp4"] and fp["sub/a.mp4"][0] == 2
    st = (d / "sub" / "a.mp4").stat()
    os.utime(d / "sub" / "a.mp4", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert file_fingerprint(d) != fp
    assert file_fingerprint(tmp_path / "none") is None


def test_write_json_is_strict_json_with_nan_as_null(tmp_path):
    p = write_json(tmp_path / "x.json", {"a": np.nan, "b": np.arange(3), "c": (np.int64(4), np.inf)})
    assert json.loads(p.read_text()) == {"a": None, "b": [0, 1, 2], "c": [4, None]}
    assert not list(tmp_path.glob(".*"))  # no temporary file left


# --------------------------------------------------------------------------- marker processing


def _rigid_cluster(n, rng):
    """Four markers on a rigid body turning and moving smoothly; (n, 4, 3) metres."""
    t = np.linspace(0, 2, n)
    local = rng.normal(scale=0.05, size=(4, 3))
    a = 0.8 * np.sin(2 * np.pi * 0.5 * t)
    R = np.zeros((n, 3, 3))
    R[:, 0, 0] = R[:, 1, 1] = np.cos(a)
    R[:, 0, 1], R[:, 1, 0] = -np.sin(a), np.sin(a)
    R[:, 2, 2] = 1
    centre = np.stack([t, 0.2 * np.sin(t), 1 + 0.05 * t], axis=1)
    return np.einsum("nij,mj->nmi", R, local) + centre[:, None]


def test_process_markers_fills_rigid_groups_exactly_and_flags_what_it_filled():
    rng = np.random.default_rng(0)
    true = _rigid_cluster(100, rng)
    pos = true.copy()
    pos[30:45, 0] = np.nan  # a 15-frame gap: longer than a spline would bridge well
    pos[60:63, 2] = np.nan
    traj = MarkerTrajectories(["A", "B", "C", "D"], 100.0, pos)
    out = process_markers(traj, max_gap=20, cutoff=None, rigid_groups=[["A", "B", "C", "D"]])
    np.testing.assert_allclose(out.positions, true, atol=1e-9)  # rigid-body fill is exact for rigid motion
    assert out.filled[30:45, 0].all() and out.filled[60:63, 2].all()
    assert out.filled.sum() == 15 + 3
    # without the group the spline fills, not exactly
    spline = process_markers(traj, max_gap=20, cutoff=None)
    assert np.abs(spline.positions - true).max() > 1e-6
    # gaps longer than max_gap stay missing
    short = process_markers(traj, max_gap=5, cutoff=None, rigid_groups=[["A", "B", "C", "D"]])
    assert np.isnan(short.positions[30:45, 0]).all() and not np.isnan(short.positions[60:63, 2]).any()


def test_process_markers_lowpass_removes_noise_not_motion():
    rng = np.random.default_rng(1)
    true = _rigid_cluster(200, rng)
    noisy = true + rng.normal(scale=0.5e-3, size=true.shape)  # 0.5 mm
    traj = MarkerTrajectories(list("ABCD"), 100.0, noisy)
    out = process_markers(traj, cutoff=6.0)
    rms = lambda p: np.sqrt(np.mean((p - true)[10:-10] ** 2))  # noqa: E731  (ends: filter transients)
    assert rms(out.positions) < 0.4 * rms(noisy)
    with pytest.raises(Exception, match="not below half the 100 Hz frame rate"):
        process_markers(traj, cutoff=60.0)


def test_marker_summary_counts_gaps_coverage_and_residuals():
    pos = np.zeros((10, 2, 3))
    pos[3:5, 0] = np.nan  # one interior gap of 2
    pos[8:, 1] = np.nan   # a missing end: not a gap
    res = np.full((10, 2), 1e-3)
    traj = MarkerTrajectories(["A", "B"], 50.0, pos, residuals=res, n_cameras=np.full((10, 2), 3))
    measured = ~traj.missing
    errors = np.full((2, 10, 2), 0.5)
    errors[1, :, 1] = np.nan
    s = marker_summary(traj, measured, errors, ["c0", "c1"])
    assert s["gaps"] == 1 and s["per_marker"]["A"]["gaps"] == 1 and s["per_marker"]["B"]["gaps"] == 0
    assert s["per_marker"]["A"]["measured_fraction"] == pytest.approx(0.8)
    assert s["per_marker"]["B"]["longest_gap_frames"] == 2
    assert s["per_marker"]["A"]["residual_mm_median"] == pytest.approx(1.0)
    assert s["per_marker"]["A"]["mean_cameras"] == 3
    assert s["markers_per_frame"]["min"] == 1 and s["markers_per_frame"]["max"] == 2
    assert s["reprojection"]["c0"]["rms_px"] == pytest.approx(0.5)
    assert s["reprojection"]["c1"]["observations"] == 10
    json.dumps(s)


# --------------------------------------------------------------------------- kinematics from files


def _trial(n, seed, *, static):
    markers, poses, angles = subject(n, np.random.default_rng(seed), angle_scale=0.0 if static else 25.0)
    if not static:
        markers = {k: v for k, v in markers.items() if k not in MEDIAL}
    labels = list(markers)
    return MarkerTrajectories(labels, 100.0, np.stack([markers[k] for k in labels], axis=1)), angles


@pytest.mark.parametrize("suffix", [".c3d", ".trc", ".csv"])
def test_kinematics_from_files_recovers_the_angles_through_cast(tmp_path, suffix):
    static, _ = _trial(3, 1, static=True)
    walk, angles = _trial(50, 2, static=False)
    write = {".c3d": "to_c3d", ".trc": "to_trc", ".csv": "to_csv"}[suffix]
    getattr(static, write)(tmp_path / f"static{suffix}")
    getattr(walk, write)(tmp_path / f"walk{suffix}")
    kin, out = kinematics_from_files(tmp_path / f"walk{suffix}", tmp_path / f"static{suffix}", cutoff=None)
    assert out == tmp_path / "walk_kinematics"
    for name in ("angles.mot", "angles.csv", "poses.npz", "angles.png", "model_calibration.toml",
                 "summary.json"):
        assert (out / name).is_file(), name
    from kinematics.io import read_angles_csv, read_mot

    _, table = read_angles_csv(out / "angles.csv")
    _, mot, header = read_mot(out / "angles.mot")
    assert header.get("inDegrees") == "yes"
    # C3D stores float32 millimetres (~1e-4 mm at 1 m) and TRC 5 decimals: 1e-3 deg is far above both
    for joint, true in angles.items():
        for k, col in enumerate(kin.joints[joint]):
            np.testing.assert_allclose(table[col], true[:, k], atol=1e-3, err_msg=col)
            np.testing.assert_allclose(mot[col], true[:, k], atol=1e-3, err_msg=col)
    with np.load(out / "poses.npz") as z:
        assert z["T_lab_pelvis"].shape == (50, 4, 4) and z["translation_knee_r"].shape == (50, 3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kinematics"]["angles"]["knee_r_flexion"]["range"] == pytest.approx(np.ptp(angles["knee_r"][:, 0]),
                                                                                       abs=1e-3)


def test_kinematics_from_files_names_what_the_static_trial_lacks(tmp_path):
    static, _ = _trial(3, 1, static=True)
    static.select([lab for lab in static.labels if lab not in ("RMFE", "LASI")]).to_csv(tmp_path / "static.csv")
    walk, _ = _trial(10, 2, static=False)
    walk.to_csv(tmp_path / "walk.csv")
    with pytest.raises(MissingMarkersError, match=r"static file .*static\.csv.*LASI.*RMFE"):
        kinematics_from_files(tmp_path / "walk.csv", tmp_path / "static.csv", cutoff=None)
    assert not (tmp_path / "walk_kinematics" / "angles.csv").exists()


def test_read_markers_rejects_unknown_formats(tmp_path):
    (tmp_path / "x.txt").write_text("1")
    with pytest.raises(Exception, match=r"expected a \.c3d, \.trc or \.csv"):
        read_markers(tmp_path / "x.txt")
    with pytest.raises(FileNotFoundError, match="No such marker file"):
        read_markers(tmp_path / "y.c3d")


# --------------------------------------------------------------------------- the calibrate step


def _lab_session(tmp_path):
    """A session folder (from test_session's file) with real floor images and known cameras."""
    import cv2

    from calibration.camera import Camera
    from calibration.rig import CameraRig
    from capture.app.session import load_session
    from tests.capture.app.sessions import CAMERAS
    from tests.capture.app.sessions import write_folder as _write

    folder = _write(tmp_path / "s")
    for cam in CAMERAS:
        cv2.imwrite(str(folder / "floor" / f"{cam}.png"), np.zeros((48, 64, 3), np.uint8))
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    rig = CameraRig([Camera.look_at(c, (64, 48), K, (3 * np.cos(a), 3 * np.sin(a), 2.0), (0, 0, 0.5))
                     for c, a in zip(CAMERAS, (0.3, 2.4, 4.5))])
    return load_session(folder), rig


@pytest.fixture
def fake_rig_calibration(monkeypatch):
    """A calibrate_rig stand-in that returns a known rig and counts its calls."""
    import calibration.rig_calibration as rc

    calls = []

    def calibrate_rig(views, board, cameras=None, *, floor_views=None, floor_board=None, progress=False, **kw):
        assert set(floor_views) == set(views) and floor_board is not None
        calls.append(dict(views))
        rig = calls_rig[0]
        report = rc.RigCalibrationReport(
            cameras=rig.names, n_frames=30, per_camera_rms_px={c: 0.1 * (k + 1) for k, c in enumerate(rig.names)},
            views_per_camera={c: 20 + k for k, c in enumerate(rig.names)}, rms_px=0.2, desynchronised=(),
            centers=np.stack([c.center for c in rig]), rotations=np.stack([c.rotation for c in rig]))
        return rig, report

    calls_rig = []
    monkeypatch.setattr(rc, "calibrate_rig", calibrate_rig)
    return calls, calls_rig


def test_calibrate_step_writes_reuses_and_redoes(tmp_path, fake_rig_calibration):
    import tomllib

    from capture.app.pipeline import calibrate_session

    calls, calls_rig = fake_rig_calibration
    session, rig = _lab_session(tmp_path)
    calls_rig.append(rig)
    out = calibrate_session(session, progress=False)
    assert out.names == rig.names and len(calls) == 1
    assert calls[0] == session.calibration  # the footage paths, in camera order
    doc = tomllib.loads((session.output / "calibration.toml").read_text())
    assert doc["metadata"]["units"] == "m" and doc["metadata"]["error"] == pytest.approx(0.2)
    quality = json.loads((session.output / "calibration.json").read_text())
    assert quality["cameras"]["cam_1"]["rms_px"] == pytest.approx(0.2)
    assert quality["cameras"]["cam_2"]["views"] == 22
    assert (session.output / "calibration_errors.png").is_file()
    for c in rig:  # the saved rig is the calibrated one
        np.testing.assert_allclose(out[c.name].center, c.center, atol=1e-12)
    calibrate_session(session, progress=False)
    assert len(calls) == 1  # up to date
    video = session.calibration["cam_1"]
    st = video.stat()
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns + 5 * 10**9))
    calibrate_session(session, progress=False)
    assert len(calls) == 2  # new footage: calibrated again
    calibrate_session(session, progress=False, force=True)
    assert len(calls) == 3


def test_calibration_copied_in_is_reused_when_newer_than_the_footage(tmp_path, fake_rig_calibration):
    from capture.app.pipeline import calibrate_session

    calls, calls_rig = fake_rig_calibration
    session, rig = _lab_session(tmp_path)
    session.output.mkdir()
    rig.save(session.output / "calibration.toml")  # written after the footage: a lab's own calibration
    assert calibrate_session(session, progress=False).names == rig.names
    assert calls == []
    from calibration.rig import CameraRig

    CameraRig([rig["cam_0"], rig["cam_1"]]).save(session.output / "calibration.toml")
    from capture.app.pipeline import PipelineError

    with pytest.raises(PipelineError, match=r"has no camera 'cam_2'.*delete .*calibration\.toml"):
        calibrate_session(session, progress=False)


# --------------------------------------------------------------------------- the kinematics step


def test_kinematics_step_from_tracked_files_with_resume(tmp_path):
    from capture.app.pipeline import run_session
    from kinematics.io import read_angles_csv

    session, _ = _lab_session(tmp_path)
    static, _ = _trial(3, 1, static=True)
    walk, angles = _trial(40, 2, static=False)
    for name, traj in (("static", static), ("walk", walk)):
        (session.output / name).mkdir(parents=True)
        traj.to_csv(session.output / name / "markers.csv")
    session = session.with_processing(cutoff=None)
    result = run_session(session, only="kinematics", progress=False)
    assert list(result["kinematics"]) == ["walk"]
    out = session.output / "walk"
    for name in ("angles.mot", "angles.csv", "poses.npz", "angles.png", "summary.json"):
        assert (out / name).is_file(), name
    assert (session.output / "model_calibration.toml").is_file()
    assert (session.output / "report.html").is_file()
    _, table = read_angles_csv(out / "angles.csv")
    np.testing.assert_allclose(table["hip_l_adduction"], angles["hip_l"][:, 1], atol=1e-6)  # CSV keeps 17 digits
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kinematics"]["segments_posed_fraction"]["shank_r"] == 1.0
    assert summary["kinematics"]["unposed_diluted_frames"] == {}
    # nothing changed: nothing recomputed
    again = run_session(session, only="kinematics", progress=False)
    assert again["kinematics"] == {}
    # new static markers: the model is calibrated again and the angles recomputed
    static.to_csv(session.output / "static" / "markers.csv")
    st = (session.output / "static" / "markers.csv").stat()
    os.utime(session.output / "static" / "markers.csv", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert list(run_session(session, only="kinematics", progress=False)["kinematics"]) == ["walk"]


def test_kinematics_step_needs_the_static_trial(tmp_path):
    from capture.app.pipeline import PipelineError, run_session

    session, _ = _lab_session(tmp_path)
    with pytest.raises(PipelineError, match=r"static trial 'static' has not been tracked.*markerlab track"):
        run_session(session, only="kinematics", progress=False)


def test_frames_left_without_a_pose_by_a_diluted_cluster_are_counted():
    # shank_l reduced to one tag (and its malleolus lost) in 3 frames: no pose there, counted in
    # the kinematics summary; the other segments keep every frame
    from capture.app.joint_kinematics import compute_kinematics
    from capture.trajectories import MarkerTrajectories
    from kinematics.model import load_model
    from tests.kinematics._lower_limb_subject import subject

    rng = np.random.default_rng(8)
    static, _, _ = subject(1, rng, angle_scale=1.0)
    cal = load_model().calibrate(static)
    walk, _, _ = subject(12, rng)
    labels = list(walk)
    points = np.stack([walk[lb] for lb in labels], axis=1)
    for k, lb in enumerate(labels):
        if lb == "LLMA" or lb.startswith(("LSH2", "LSH3")):
            points[4:7, k] = np.nan
    kin = compute_kinematics(cal, MarkerTrajectories(labels, 50.0, points))
    assert kin.unposed_diluted == {"shank_l": 3}
    assert np.isnan(kin.angles["knee_l_flexion"][4:7]).all()
    assert np.isfinite(kin.angles["knee_r_flexion"]).all()
