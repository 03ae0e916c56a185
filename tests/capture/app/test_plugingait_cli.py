"""Plug-in Gait in the application: ``markerlab kinematics --model plugingait`` on Vicon's own C3D
files against the angles Vicon stored in them, its bad input, and session.toml's [model] keys.

Every static/dynamic pair of ../shared/data/plugingait_btk and plugingait_cadop goes through the
command line as a user would run it: the measurements from the static C3D's PROCESSING group
with the two inputs C3D files do not store (marker diameter: 16 mm for the "FlatFoot" subjects,
14 mm, the default, for the others; flat-foot option on for "FlatFoot" and "FF"), or a subject
file where the static's PROCESSING group holds zeros (FlatFoot-One, FlatFoot-Hole). The angles
file it writes must match Vicon's POINT:ANGLES within 0.01 deg on every frame (the same bound as
tests/kinematics/test_plugingait_model.py, which checks the model itself).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from capture.app.cli import main
from capture.app.session import SessionFileError, load_session
from capture.trajectories import MarkerTrajectories
from kinematics import plugingait as pg
from kinematics.io import read_angles_csv, read_mot
from kinematics.registry import load_calibration
from tests.capture.app.sessions import VALID
from tests.capture.app.sessions import write_folder as _write
from tests.capture.processes import markerlab
from tests.data import shared_data
from tests.kinematics._lower_limb_subject import subject as lower_limb_subject

ATOL_DEG = 0.01

#: pair -> (folder, static, motion, command-line options; None = a subject file instead)
PAIRS = {
    "3_FF": ("plugingait_btk", "PiG_Calibration3_FF", "PiG_Motion3_FF", ["--flat-foot"]),
    "3_noFF": ("plugingait_btk", "PiG_Calibration3_noFF", "PiG_Motion3_noFF", []),
    "3_FF_N18": ("plugingait_btk", "PiG_Calibration3_FF_N18", "PiG_Motion3_FF_N18", ["--flat-foot"]),
    "FlatFoot-Full": ("plugingait_btk", "PiG_Calibration-FlatFoot-Full", "PiG_Motion-FlatFoot-Full",
                      ["--flat-foot", "--marker-diameter", "16"]),
    "FlatFoot-One": ("plugingait_btk", "PiG_Calibration-FlatFoot-One", "PiG_Motion-FlatFoot-One", None),
    "FlatFoot-Hole": ("plugingait_btk", "PiG_Calibration-FlatFoot-Hole", "PiG_Motion-FlatFoot-Hole", None),
    "cadop": ("plugingait_cadop", "Static_trial", "Movement_trial", []),
}


def _files(key):
    folder, static, motion, _ = PAIRS[key]
    base = shared_data(folder)
    return base / f"{motion}.c3d", base / f"{static}.c3d"


def _subject_file(path, motion_c3d):
    """The "FlatFoot" subject's measurements as Vicon wrote them into the motion file (mm)."""
    processing = MarkerTrajectories.from_c3d(motion_c3d).c3d_extras.parameters["PROCESSING"]

    def mm(name):
        return float(np.ravel(processing[name]["value"])[0])

    lines = ["[subject]", "marker_diameter_mm = 16"]
    for side, p in (("left", "L"), ("right", "R")):
        lines += [f"[{side}]", f"leg_length_mm = {mm(p + 'LegLength'):g}", f"knee_width_mm = {mm(p + 'KneeWidth'):g}",
                  f"ankle_width_mm = {mm(p + 'AnkleWidth'):g}", "flat_foot = true"]
    path.write_text("\n".join(lines) + "\n")
    return path


def _options(key, tmp_path) -> list[str]:
    opts = PAIRS[key][3]
    return opts if opts is not None else ["--subject", str(_subject_file(tmp_path / "subject.toml", _files(key)[0]))]


def _kinematics(*args) -> int:
    return main(["kinematics", *map(str, args), "--quiet"])


def _vicon(traj, label) -> np.ndarray:
    for name in (label, label + "V"):  # the N18 reprocessing names them LHipAnglesV ...
        if name in traj.quantities:
            return np.asarray(traj.quantities[name].values)
    raise AssertionError(f"{label} not stored")


def _worst_against_vicon(columns, motion) -> dict[str, float]:
    """Largest |ours - Vicon's| per Vicon output over every frame; NaN frames must agree."""
    worst = {}
    for joint, (label, order) in pg.VICON_ANGLES.items():
        ours = np.stack([columns[f"{joint}_{a}"] for a in order], axis=1)
        ref = _vicon(motion, label)
        missing = np.isnan(ours).any(axis=1)
        np.testing.assert_array_equal(missing, np.isnan(ref).any(axis=1), err_msg=f"{label}: NaN frames")
        d = ours[~missing] - ref[~missing]
        worst[label] = float(np.abs((d + 180.0) % 360.0 - 180.0).max())
    return worst


# --------------------------------------------------------------------------- Vicon's own files


@pytest.mark.parametrize("key", PAIRS)
def test_cli_angles_match_vicon_on_every_frame(key, tmp_path):
    motion_c3d, static_c3d = _files(key)
    out = tmp_path / "out"
    assert _kinematics(motion_c3d, "--static", static_c3d, "--model", "plugingait", "--out", out,
                       *_options(key, tmp_path)) == 0
    motion = MarkerTrajectories.from_c3d(motion_c3d)
    times, columns = read_angles_csv(out / "angles.csv")
    assert len(columns) == 30 and len(times) == motion.n_frames
    np.testing.assert_allclose(times, motion.times, atol=1e-9)
    worst = _worst_against_vicon(columns, motion)
    assert len(worst) == 10  # pelvis, hip, knee, ankle, foot progression; both sides
    assert max(worst.values()) < ATOL_DEG, worst
    mot_times, mot, header = read_mot(out / "angles.mot")  # the OpenSim file holds the same angles
    assert header["inDegrees"] == "yes"
    np.testing.assert_allclose(mot_times, times, atol=1e-9)
    for col, v in columns.items():
        np.testing.assert_allclose(mot[col], v, rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=col)
    cal = load_calibration(out / "model_calibration.toml")
    assert isinstance(cal, pg.CalibratedPlugInGait)
    print(f"{key}: max |CLI - Vicon| {max(worst.values()):.1e} deg ("
          + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()) + ")")


def test_default_low_pass_would_move_the_angles_off_vicons(tmp_path):
    """Why --model plugingait filters nothing by default: 12 Hz on Vicon's (already filtered) paths
    moves the angles by tenths of a degree; --cutoff still applies it when asked."""
    motion_c3d, static_c3d = _files("3_FF")
    assert _kinematics(motion_c3d, "--static", static_c3d, "--model", "plugingait", "--flat-foot",
                       "--cutoff", "12", "--out", tmp_path / "k") == 0
    _, columns = read_angles_csv(tmp_path / "k" / "angles.csv")
    worst = max(_worst_against_vicon(columns, MarkerTrajectories.from_c3d(motion_c3d)).values())
    assert 0.1 < worst < 2.0, worst  # 0.47 deg measured


def test_console_script_writes_the_angles(tmp_path):
    """The installed command in a subprocess, as users run it (exit 0, the files, one line of output)."""
    motion_c3d, static_c3d = _files("cadop")
    out = tmp_path / "cadop kinematics"
    code, stdout, stderr = markerlab("kinematics", motion_c3d, "--static", static_c3d, "--model", "plugingait",
                                     "--out", out)
    assert code == 0, stderr
    assert stdout.startswith("30 joint angles x 323 frames -> ")
    for name in ("angles.mot", "angles.csv", "poses.npz", "angles.png", "summary.json", "model_calibration.toml"):
        assert (out / name).is_file(), name


# --------------------------------------------------------------------------- bad input


def _user_error(capsys, *args) -> str:
    """Run the command; it must fail with exit code 2 and one line on stderr, returned."""
    code = _kinematics(*args)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _tag_set_csv(path):
    markers = lower_limb_subject(3, np.random.default_rng(3), angle_scale=2.0)[0]
    labels = sorted(markers)
    MarkerTrajectories(labels, 100.0, np.stack([markers[k] for k in labels], axis=1)).to_csv(path)
    return path


def test_plugingait_files_with_the_default_model(tmp_path, capsys):
    """Issue 14: the default model given Vicon's Plug-in Gait C3Ds names the marker set and the fix."""
    motion_c3d, static_c3d = _files("cadop")
    text = _user_error(capsys, motion_c3d, "--static", static_c3d, "--out", tmp_path / "k")
    assert f"static file {static_c3d} was recorded with another marker set than markerlab's lower-limb" in text
    assert "The file's labels: " in text and "LKNE" in text and "labels in all" in text
    assert "--model plugingait" in text and "docs/plugingait.md" in text
    assert "record the static trial" not in text


def test_tag_set_files_with_plugingait(tmp_path, capsys):
    static = _tag_set_csv(tmp_path / "static.csv")
    text = _user_error(capsys, static, "--static", static, "--model", "plugingait", "--subject",
                       pg.EXAMPLE_SUBJECT, "--out", tmp_path / "k")
    assert "another marker set than the Plug-in Gait model expects" in text
    assert "markerlab's lower-limb marker set" in text and "leave out --model" in text


def test_missing_measurements_are_named(tmp_path, capsys):
    """FlatFoot-One's static PROCESSING group holds zeros: each measurement is named, and --subject."""
    motion_c3d, static_c3d = _files("FlatFoot-One")
    text = _user_error(capsys, motion_c3d, "--static", static_c3d, "--model", "plugingait", "--out", tmp_path / "k")
    for words in ("LLegLength (left leg length: ASIS to medial malleolus", "RKneeWidth (right knee width",
                  "LAnkleWidth (left ankle width", "--subject FILE"):
        assert words in text, text
    plain = tmp_path / "static.csv"
    MarkerTrajectories.from_c3d(static_c3d).to_csv(plain)  # no PROCESSING group at all
    text = _user_error(capsys, motion_c3d, "--static", plain, "--model", "plugingait", "--out", tmp_path / "k")
    assert f"static file {plain} carries no Plug-in Gait subject measurements" in text and "--subject" in text


def test_missing_marker_is_named(tmp_path, capsys):
    """A marker taken out of the static, then of the dynamic trial (CSV files; the example subject
    file holds the 3_FF subject's measurements)."""
    motion_c3d, static_c3d = _files("3_FF")
    static = MarkerTrajectories.from_c3d(static_c3d)
    static.select([lb for lb in static.labels if lb != "LTIB"]).to_csv(tmp_path / "static.csv")
    text = _user_error(capsys, motion_c3d, "--static", tmp_path / "static.csv", "--model", "plugingait",
                       "--subject", pg.EXAMPLE_SUBJECT, "--out", tmp_path / "k")
    assert f"static file {tmp_path / 'static.csv'} lacks Plug-in Gait markers LTIB (left tibial wand" in text
    motion = MarkerTrajectories.from_c3d(motion_c3d)
    motion.select([lb for lb in motion.labels if lb != "RKNE"]).to_csv(tmp_path / "walk.csv")
    text = _user_error(capsys, tmp_path / "walk.csv", "--static", static_c3d, "--model", "plugingait",
                       "--flat-foot", "--out", tmp_path / "k")
    assert f"markers file {tmp_path / 'walk.csv'}: " in text
    assert "RKNE (right lateral femoral epicondyle" in text


def test_walking_trial_as_static_is_named(tmp_path, capsys):
    motion_c3d, _ = _files("3_FF")
    text = _user_error(capsys, motion_c3d, "--static", motion_c3d, "--model", "plugingait", "--flat-foot",
                       "--out", tmp_path / "k")
    assert f"static file {motion_c3d}: the subject is not standing still: the pelvis moved" in text


@pytest.mark.parametrize("extra, words", [
    (["--subject", "s.toml"], "--subject: Plug-in Gait's subject options, but the model is markerlab's"),
    (["--marker-diameter", "14", "--no-flat-foot"], "--marker-diameter, --flat-foot: Plug-in Gait's"),
    (["--model", "plugingait", "--subject", str(pg.EXAMPLE_SUBJECT), "--marker-diameter", "16"],
     "a marker diameter (--marker-diameter) given besides the subject file"),
    (["--model", "plugin-gait"], "plugin-gait is no model file (it does not exist)"),
])
def test_option_mistakes(tmp_path, capsys, extra, words):
    motion_c3d, static_c3d = _files("3_FF")
    text = _user_error(capsys, motion_c3d, "--static", static_c3d, "--out", tmp_path / "k", *extra)
    assert words in text and "Likely fix" in text, text
    assert not (tmp_path / "k").exists()


def test_marker_diameter_must_be_a_length(capsys):
    with pytest.raises(SystemExit):
        main(["kinematics", "m.c3d", "--static", "s.c3d", "--model", "plugingait", "--marker-diameter", "-3"])
    assert "expected a length > 0 in millimetres, got -3" in capsys.readouterr().err

# --------------------------------------------------------------------------- session.toml [model]

_PIG = VALID.replace('file = "default"', 'file = "plugingait"\nsubject = "subject.toml"')


def _pig_session(tmp_path, text=_PIG, subject: str | None = None):
    folder = _write(tmp_path / "s", text)
    (folder / "subject.toml").write_text(pg.EXAMPLE_SUBJECT.read_text() if subject is None else subject)
    return folder


def test_plugingait_session_names_the_model_and_the_subject(tmp_path):
    s = load_session(_pig_session(tmp_path))
    assert s.model_file == "plugingait" and s.model.is_plugingait and s.model_path is None
    assert s.subject_path == (tmp_path / "s" / "subject.toml").resolve()
    assert s.clusters == []  # Plug-in Gait poses every segment from its landmarks
    default = load_session(_write(tmp_path / "d"))
    assert default.model_file == "default" and default.model.name == "lower_limb"
    assert default.subject_path is None and default.clusters  # the lower-limb model's plates


def test_model_file_path_is_resolved(tmp_path):
    folder = _write(tmp_path / "s", VALID.replace('file = "default"', 'file = "models/mine.toml"'))
    (folder / "models").mkdir()
    (folder / "models" / "mine.toml").write_text(pg.EXAMPLE_SUBJECT.read_text())
    s = load_session(folder)
    assert s.model_path == (folder / "models" / "mine.toml").resolve() and not s.model.is_shipped


@pytest.mark.parametrize("old, new, subject, key, words", [
    ('subject = "subject.toml"\n', "", None, "model.subject",
     "missing: the Plug-in Gait model needs the subject's measurements"),
    ('subject = "subject.toml"', 'subject = "visit3.toml"', None, "model.subject",
     "the subject file"),
    ('file = "plugingait"', 'file = "default"', None, "model.subject",
     "used by the Plug-in Gait model only"),
    ('file = "plugingait"', 'file = "plugin-gait"', None, "model.file",
     'write file = "default" or file = "plugingait"'),
    ("", "", "[subject]\nmarker_diameter_mm = 14\n[left]\nleg_length_mm = 900\n", "model.subject",
     "missing [left] knee_width_mm (knee width: distance between the femoral epicondyles)"),
    ("", "", pg.EXAMPLE_SUBJECT.read_text().replace("marker_diameter_mm = 14", "marker_diameter_mm = 0.014"),
     "model.subject",
     "marker_diameter (diameter of the reflective markers) = 0.014 mm is not plausible"),
    ('subject = "subject.toml"', "subject = 3", None, "model.subject", "expected a non-empty string"),
])
def test_model_mistakes_name_the_key_and_the_fix(tmp_path, old, new, subject, key, words):
    folder = _pig_session(tmp_path, _PIG.replace(old, new, 1), subject)
    with pytest.raises(SessionFileError) as err:
        load_session(folder)
    text = str(err.value)
    assert str(folder / "session.toml") in text
    assert re.search(rf"(^|\W){re.escape(key)}\W", text), text
    assert words in text and "Likely fix" in text, text


# --------------------------------------------------------------------------- the pipeline's kinematics step


def test_session_kinematics_step_runs_plugingait_and_reuses_its_calibration(tmp_path):
    """kinematics_session on a session with [model] file = "plugingait": the tracked markers (here
    Vicon's 3_FF pair written where `markerlab track` writes them; the example subject file holds
    that subject) give Vicon's angles; a rerun reloads output/model_calibration.toml as a
    Plug-in Gait calibration; a changed subject file recalibrates."""
    from capture.app.pipeline import kinematics_session

    session = load_session(_pig_session(tmp_path))
    motion_c3d, static_c3d = _files("3_FF")
    for trial, c3d in (("static", static_c3d), ("walk", motion_c3d)):
        (session.output / trial).mkdir(parents=True)
        MarkerTrajectories.from_c3d(c3d).to_csv(session.output / trial / "markers.csv")
    kinematics_session(session, ["walk"], {})
    motion = MarkerTrajectories.from_c3d(motion_c3d)
    _, first = read_angles_csv(session.output / "walk" / "angles.csv")
    assert max(_worst_against_vicon(first, motion).values()) < ATOL_DEG
    calibration = session.output / "model_calibration.toml"
    assert isinstance(load_calibration(calibration), pg.CalibratedPlugInGait)
    written = calibration.stat().st_mtime_ns

    # new walking markers, same static and subject: the calibration is read back, not redone
    MarkerTrajectories.from_c3d(motion_c3d).to_csv(session.output / "walk" / "markers.csv")
    (session.output / "walk" / "angles.csv").unlink()
    assert set(kinematics_session(session, ["walk"], {})) == {"walk"}
    assert calibration.stat().st_mtime_ns == written
    _, again = read_angles_csv(session.output / "walk" / "angles.csv")
    for col, v in first.items():
        np.testing.assert_allclose(again[col], v, atol=1e-9, equal_nan=True, err_msg=col)

    # another knee width: recalibrated, and the knee angles move
    session.subject_path.write_text(pg.EXAMPLE_SUBJECT.read_text().replace("knee_width_mm = 102",
                                                                           "knee_width_mm = 112"))
    kinematics_session(session, ["walk"], {})
    assert calibration.stat().st_mtime_ns != written
    assert load_calibration(calibration).subject.left.knee_width == pytest.approx(0.112)
    _, wider = read_angles_csv(session.output / "walk" / "angles.csv")
    assert np.nanmax(np.abs(wider["knee_l_flexion"] - first["knee_l_flexion"])) > 0.1
