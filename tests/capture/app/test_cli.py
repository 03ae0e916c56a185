"""The command line: the whole pipeline in a subprocess on small rendered sessions, and bad input.

The rendered sessions (tests.data.CLI_SESSION, kept small) are made once per test run by the
session-scoped fixtures of tests/conftest.py, which mark the tests that use them ``slow``; each
pipeline run below works on its own copy.
"""

import hashlib
import json
import re
import shutil
import tomllib

import numpy as np
import pytest

from capture.app.cli import main
from capture.trajectories import MarkerTrajectories
from kinematics.io import read_angles_csv, read_mot
from tests.capture.processes import markerlab
from tests.data import CLI_SESSION as SESSION

CAMERAS = [f"cam_{k:02d}" for k in range(SESSION["cameras"])]
TRIAL_FILES = ["markers.c3d", "markers.trc", "markers.csv", "summary.json", "marker_quality.png",
               "reprojection.png"]
KINEMATICS_FILES = ["angles.mot", "angles.csv", "poses.npz", "angles.png"]
SESSION_FILES = ["calibration.toml", "calibration.json", "camera_layout.png", "calibration_errors.png",
                 "model_calibration.toml", "report.html", "markerlab.log", "steps.json"]


def assert_user_error(code, err, *words):
    """Exit code 2, one message naming what and where, no traceback."""
    assert code == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def digests(folder):
    """{relative path: sha1} of every file below `folder`; the run's own records (the steps, the
    log, how the last run ended, the session lock's holder) are rewritten by every run and left out."""
    records = ("steps.json", "markerlab.log", "last_run.json", ".markerlab.lock", ".markerlab.lock.json")
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in records}


# --------------------------------------------------------------------------- fast checks


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


@pytest.mark.parametrize("signal_exc,code,line", [(KeyboardInterrupt(), 130, "interrupted"),
                                                  (None, 143, "terminated (signal 15)")])
def test_a_signal_raised_inside_an_extension_ends_the_run_as_that_signal(monkeypatch, capsys,
                                                                         signal_exc, code, line):
    """A signal handled while an extension runs Python code (numba boxing a result) reaches the
    command as a SystemError caused by the signal's exception: still one line and its code."""
    import capture.app.cli as cli

    cause = cli.Terminated(15) if signal_exc is None else signal_exc

    def command(_args):
        try:
            raise cause
        except BaseException as exc:
            raise SystemError("<function _numba_unpickle> returned a result with an exception set") from exc

    monkeypatch.setattr(cli, "_cmd_report", command)
    assert main(["report", "anywhere"]) == code
    err = capsys.readouterr().err
    assert err.strip() == f"markerlab report: {line}"
    assert cli._signal_cause(SystemError("plain")) is None


def test_console_script_runs_in_a_subprocess():
    code, out, _ = markerlab("--version")
    assert code == 0 and out.startswith("markerlab ")


def test_every_subcommand_has_help():
    for cmd in ("calibrate", "track", "run", "kinematics", "report", "demo", "board"):
        code, out, err = markerlab(cmd, "--help")
        assert code == 0, (cmd, err)
        assert "usage: markerlab " + cmd in out


def test_missing_session_toml(tmp_path):
    code, _, err = markerlab("run", tmp_path)
    assert_user_error(code, err, "No session.toml in", str(tmp_path))
    code, _, err = markerlab("track", tmp_path / "nope")
    assert_user_error(code, err, "does not exist")


def test_kinematics_command_on_missing_files(tmp_path):
    code, _, err = markerlab("kinematics", tmp_path / "walk.c3d", "--static", tmp_path / "static.c3d")
    assert_user_error(code, err, "No such marker file", "walk.c3d")


# --------------------------------------------------------------------------- rendered sessions


def _on_copy(src, factory, name, command, *options):
    """`markerlab COMMAND <copy of src> OPTIONS --quiet`: (folder, returncode, stdout, stderr)."""
    folder = factory.mktemp(name) / "session"
    shutil.copytree(src, folder)
    options = [str(o).replace("{folder}", str(folder)) for o in options]
    return (folder, *markerlab(command, folder, *options, "--quiet"))


TRUE_CALIBRATION = ("--calibration", "{folder}/truth/calibration.toml")


@pytest.fixture(scope="module")
def tracked(aruco_session, tmp_path_factory):
    """`markerlab track` with the true calibration on a copy: detection to marker files only."""
    return _on_copy(aruco_session, tmp_path_factory, "tracked", "track", *TRUE_CALIBRATION)


@pytest.fixture(scope="module")
def colour_tracked(colour_session, tmp_path_factory):
    return _on_copy(colour_session, tmp_path_factory, "colour_tracked", "track", *TRUE_CALIBRATION)


def _session(folder):
    from capture.app.session import load_session

    return load_session(folder)


def _check_run(folder, code, out, err):
    assert code == 0, err
    assert "Traceback" not in err and out == "" and err == ""  # --quiet
    output = folder / "output"
    for name in SESSION_FILES:
        assert (output / name).is_file(), name
    for trial in ("static", "walking"):
        for name in TRIAL_FILES:
            assert (output / trial / name).is_file(), (trial, name)
    for name in KINEMATICS_FILES:
        assert (output / "walking" / name).is_file(), name
    cal = tomllib.loads((output / "calibration.toml").read_text())
    assert cal["metadata"]["units"] == "m"
    traj = MarkerTrajectories.from_c3d(output / "walking" / "markers.c3d")
    assert traj.n_frames == SESSION["frames"] and traj.rate == 50.0
    assert traj.residuals is not None and traj.n_cameras is not None
    _, mot, header = read_mot(output / "walking" / "angles.mot")
    assert header.get("inDegrees") == "yes"
    _, csv = read_angles_csv(output / "walking" / "angles.csv")
    assert list(csv) == list(mot)
    summary = json.loads((output / "walking" / "summary.json").read_text())
    assert {"markers", "kinematics"} <= set(summary)
    assert summary["markers"]["frames"] == SESSION["frames"]


def _check_truth(folder, *, marker_rms_mm, angle_rms_deg, flexion_rms_deg):
    from capture.app.demo import compare_with_truth

    t = compare_with_truth(_session(folder))
    for cam, v in t["calibration"].items():
        # four cameras calibrated from 40 frames: centres to a few mm, axes to a few 0.01 deg
        assert v["position_mm"] < 5.0, (cam, v)
        assert v["rotation_deg"] < 0.1, (cam, v)
    assert t["markers"]["rms_mm"] < marker_rms_mm, t["markers"]
    for joint in ("hip_r", "hip_l", "knee_r", "knee_l", "ankle_r", "ankle_l"):
        per = t["joints"][joint]
        for angle, rms in per.items():
            assert rms is not None and np.isfinite(rms), (joint, angle)
            limit = flexion_rms_deg if angle in ("flexion", "dorsiflexion") else angle_rms_deg
            assert rms < limit, (joint, angle, rms)
    return t


# the whole system --------------------------------------------------------------------------


def test_run_writes_every_output(aruco_run):
    _check_run(*aruco_run)


def test_calibration_matches_the_truth(aruco_run):
    from capture.app.demo import compare_with_truth

    folder = aruco_run[0]  # the calibrate step runs first: its outputs stand whatever comes later
    out = folder / "output"
    for name in ("calibration.toml", "calibration.json", "calibration_errors.png"):
        assert (out / name).is_file(), name
    quality = json.loads((out / "calibration.json").read_text())
    assert list(quality["cameras"]) == CAMERAS and quality["rms_px"] < 0.2
    cal = compare_with_truth(_session(folder))["calibration"]
    assert list(cal) == CAMERAS
    for cam, v in cal.items():
        # 40 calibration frames and the floor board: 0.3-0.5 mm, 0.014-0.032 deg for this seed
        # (3 cameras at 640 x 480: 0.4-2.9 mm, 0.03-0.13 deg; benchmarks/RESULTS_calibration.md)
        assert v["position_mm"] < 2.0, (cam, v)
        assert v["rotation_deg"] < 0.1, (cam, v)
        assert v["reprojection_px"] < 0.2, (cam, v)


def test_run_matches_the_truth(aruco_run):
    folder, code, _, err = aruco_run
    assert code == 0, err
    # the demo's targets (this session reaches 0.53 mm, at most 0.21 deg, flexion at most 0.10 deg)
    _check_truth(folder, marker_rms_mm=1.0, angle_rms_deg=1.0, flexion_rms_deg=0.5)


def test_report_opens_in_a_browser(aruco_run):
    from tests.capture.app.browser import rendered_dom
    from tests.capture.app.test_report import _page

    folder, code, _, err = aruco_run
    # the report is written even when a later step fails: it shows what was done
    page = _page(rendered_dom(folder / "output" / "report.html"))
    assert {"calibration", "coverage"} <= set(page.tables)
    assert [r[0] for r in page.tables["calibration"][1:]] == CAMERAS
    assert [r[0] for r in page.tables["coverage"][1:]] == ["static", "walking"]
    assert len(page.images) >= 6  # layout, calibration errors, quality and reprojection of each trial
    assert code == 0, err
    assert "angles" in page.tables


def test_rerun_skips_finished_steps(aruco_run, tmp_path):
    folder, code, _, err = aruco_run
    assert code == 0, err
    folder = _copy(folder, tmp_path)  # the run writes into the session
    before = digests(folder / "output")
    code, out, err = markerlab("run", folder)
    assert code == 0, err
    for step in ("calibrate:", "track static: up to date", "track walking: up to date",
                 "kinematics walking: up to date"):
        assert step in err, (step, err)
    after = digests(folder / "output")
    after.pop("report.html"), before.pop("report.html")  # the report is rebuilt (its time stamp)
    assert after == before


def test_colour_session(colour_run):
    folder, code, out, err = colour_run
    _check_run(folder, code, out, err)
    t = _check_truth(folder, marker_rms_mm=3.0, angle_rms_deg=5.0, flexion_rms_deg=3.0)
    assert t["markers"]["coverage"]["RGTR"] > 50.0  # a coloured landmark, found in most frames


# tracking with the true calibration -----------------------------------------------------------


def test_track_writes_marker_files_close_to_the_truth(tracked):
    from synthetic_images.truth import read_markers as _truth_markers

    folder, code, out, err = tracked
    assert code == 0, err
    assert out == "" and "Traceback" not in err
    output = folder / "output"
    for trial in ("static", "walking"):
        for name in TRIAL_FILES:
            assert (output / trial / name).is_file(), (trial, name)
    assert not (output / "walking" / "angles.csv").exists()  # track stops before kinematics
    labels, true = _truth_markers(folder / "truth" / "walking" / "markers.csv")
    traj = MarkerTrajectories.from_csv(output / "walking" / "markers.csv")
    common = [lab for lab in labels if lab in traj.labels]
    err_mm = 1000 * np.linalg.norm(traj.select(common).positions - true[:, [labels.index(c) for c in common]],
                                   axis=-1)
    ok = np.isfinite(err_mm)
    assert ok.mean() > 0.05  # some markers are found at this small size
    # the 4-camera 1280 x 720 demo session reaches a median of 0.5 mm; at 640 x 480 a pixel covers
    # twice the distance, and filled samples and grazing views make the tail
    assert np.median(err_mm[ok]) < 2.0
    assert np.sqrt(np.mean(err_mm[ok] ** 2)) < 4.0
    c3d = MarkerTrajectories.from_c3d(output / "walking" / "markers.c3d")
    np.testing.assert_allclose(c3d.positions, traj.positions, atol=2e-6)  # float32 mm
    summary = json.loads((output / "walking" / "summary.json").read_text())["markers"]
    assert summary["frames"] == SESSION["frames"] and list(summary["reprojection"]) == CAMERAS
    assert all(v["noise_px"] > 0 for v in summary["reprojection"].values())   # estimated


def _marker_errors_mm(folder, trial="walking"):
    """{label: errors (n_frames,) mm} of the tracked markers against the truth (NaN = no position)."""
    from synthetic_images.truth import read_markers as _truth_markers

    labels, true = _truth_markers(folder / "truth" / trial / "markers.csv")
    traj = MarkerTrajectories.from_csv(folder / "output" / trial / "markers.csv")
    return {lab: 1000 * np.linalg.norm(traj[lab] - true[:, labels.index(lab)], axis=-1)
            for lab in labels if lab in traj.labels}


def test_colour_landmarks_are_tracked(colour_tracked):
    folder, code, out, err = colour_tracked
    assert code == 0, err
    truth = np.load(folder / "truth" / "walking" / "projections.npz")
    labels = list(truth["labels"])
    seen2 = truth["visible"].sum(axis=0) >= 2  # (frames, points) in view of two cameras or more
    measured = np.load(folder / "output" / "walking" / "tracking.npz")["measured"]
    traj_labels = MarkerTrajectories.from_csv(folder / "output" / "walking" / "markers.csv").labels
    spheres = [lab for lab in _session(folder).colours if lab in labels
               and seen2[:, labels.index(lab)].mean() >= 0.9]
    assert len(spheres) >= 8
    found = np.array([measured[:, traj_labels.index(lab)].mean() for lab in spheres])
    assert found.min() > 0.5 and found.mean() > 0.85, dict(zip(spheres, found))
    errors = _marker_errors_mm(folder)
    e = np.concatenate([errors[lab] for lab in spheres])
    # sphere centroids at 640 x 480: within a few millimetres (the silhouette, not the centre,
    # is what a camera sees; partial occlusion by the limbs shifts it)
    assert np.nanmedian(e) < 4.0, np.nanmedian(e)


def test_track_again_is_up_to_date(tracked, tmp_path):
    folder, code, _, err = tracked
    assert code == 0, err
    folder = _copy(folder, tmp_path)  # the run writes into the session
    before = digests(folder / "output")
    code, _, err = markerlab("track", folder, "--calibration", folder / "truth" / "calibration.toml")
    assert code == 0, err
    assert "track static: up to date" in err and "track walking: up to date" in err
    now = digests(folder / "output")
    now.pop("report.html"), before.pop("report.html")
    assert now == before


# bad sessions -------------------------------------------------------------------------------


def _copy(folder, tmp_path):
    """A copy of a session (modification times kept, so its finished steps stay fresh)."""
    dst = tmp_path / "session"
    shutil.copytree(folder, dst)
    return dst


def test_missing_camera_video(tracked, tmp_path):
    s = _copy(tracked[0], tmp_path)
    (s / "trials" / "walking" / "cam_01.mp4").unlink()
    before = digests(s / "output")
    code, _, err = markerlab("run", s, "--quiet")
    assert_user_error(code, err, "trials.walking.videos.cam_01", str(s / "trials" / "walking" / "cam_01.mp4"))
    assert digests(s / "output") == before


def test_static_trial_without_the_landmarks(tracked, tmp_path):
    s = _copy(tracked[0], tmp_path)
    # the walking trial has no medial markers: as the static trial, the model cannot be calibrated
    toml = (s / "session.toml").read_text().replace('"trials/static/', '"trials/walking/')
    # the static trial's declared frame count is the static recording's, not the walking one's
    toml = re.sub(r"(\[trials\.static\]\nstatic = true\n)frames = \d+\n", r"\1", toml)
    (s / "session.toml").write_text(toml)
    keep = {k: v for k, v in digests(s / "output").items() if k.startswith("walking/markers")}
    code, _, err = markerlab("run", s, "--quiet", "--calibration", s / "truth" / "calibration.toml")
    assert_user_error(code, err, "static trial 'static'", str(s / "trials" / "walking"), "LMFE", "RMFE", "LMMA",
                      "RMMA")
    after = digests(s / "output")
    assert all(after[k] == v for k, v in keep.items())
    for name in TRIAL_FILES:  # the track step of the (new) static trial finished before
        assert (s / "output" / "static" / name).is_file()
    assert not (s / "output" / "model_calibration.toml").exists()


def test_trial_with_no_markers_seen(tracked, tmp_path):
    s = _copy(tracked[0], tmp_path)
    # the calibration footage shows the board only: none of the session's tags
    toml = (s / "session.toml").read_text().replace('"trials/walking/', '"calibration/')
    toml = re.sub(r"(\[trials\.walking\]\nstatic = false\n)frames = \d+\n", r"\1", toml)  # the footage's own length
    (s / "session.toml").write_text(toml)
    keep = {k: v for k, v in digests(s / "output").items() if not k.startswith("walking/")}
    keep.pop("report.html")
    code, _, err = markerlab("track", s, "--trial", "walking", "--quiet", "--calibration",
                             s / "truth" / "calibration.toml")
    assert_user_error(code, err, "Trial 'walking'", "no marker was seen", str(s / "calibration"))
    after = digests(s / "output")
    assert all(after[k] == v for k, v in keep.items())
    assert (s / "output" / "walking" / "markers.csv").is_file()  # the last good result stays


def test_kinematics_command_on_the_tracked_files(aruco_run, tmp_path):
    folder, code, _, err = aruco_run
    assert code == 0, err
    out = folder / "output"
    # the marker files are already filled and filtered: --cutoff 0 runs the pipeline's own
    # kinematics step on them (a second low-pass would move the trial's ends by ~0.1 deg)
    code, text, err = markerlab("kinematics", out / "walking" / "markers.trc", "--static",
                                out / "static" / "markers.trc", "--out", tmp_path / "k", "--cutoff", "0")
    assert code == 0, err
    assert "18 joint angles" in text
    _, a = read_angles_csv(tmp_path / "k" / "angles.csv")
    _, b = read_angles_csv(out / "walking" / "angles.csv")
    for col in b:  # the same steps on the same markers (TRC keeps 10 nm: 1e-5 deg measured)
        np.testing.assert_allclose(a[col], b[col], atol=1e-3, err_msg=col)
