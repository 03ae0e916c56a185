"""Identical spheres end to end: rendered sessions (tests.data.SPHERES_SESSION, one colour and
three colour groups) tracked, labelled and taken to joint angles by ``markerlab run`` with the
true calibration, against the renderer's truth.

The targets (the issue's): >= 99.5 % of the markers' reconstructed samples carry the right label,
no wrong label held for more than 2 frames, walking markers < 1 mm RMS, joint angles within the
tag demo's targets (flexion < 0.5 deg, every other angle < 1 deg).
"""

import contextlib
import io
import json
import shutil
import tomllib

import cv2
import numpy as np
import pytest

from capture.app.cli import main
from capture.trajectories import MarkerTrajectories
from tests.capture.app.test_cli import KINEMATICS_FILES, TRIAL_FILES, _session
from tests.data import SPHERES_SESSION

SPHERE_DIAMETER = 0.025        # m, the renderer's (SessionSpec.sphere_diameter)
JOINTS = ("hip_r", "hip_l", "knee_r", "knee_l", "ankle_r", "ankle_l")


def _markerlab(*args):
    """`markerlab ARGS` in this process (the detection workers stay warm between runs):
    (returncode, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def _run_copy(src, folder, *options):
    """`markerlab run` with the true calibration on a copy of `src` in `folder`:
    (folder, returncode, stdout, stderr)."""
    shutil.copytree(src, folder)
    return (folder, *_markerlab("run", folder, "--calibration", folder / "truth" / "calibration.toml",
                                *options))


@pytest.fixture(scope="module")
def white_run(spheres_session, tmp_path_factory):
    return _run_copy(spheres_session, tmp_path_factory.mktemp("white_run") / "session", "--quiet")


@pytest.fixture(scope="module")
def groups_run(spheres3_session, tmp_path_factory):
    return _run_copy(spheres3_session, tmp_path_factory.mktemp("groups_run") / "session", "--quiet")


@pytest.fixture(params=["white", "groups"])
def run(request, white_run, groups_run):
    return {"white": white_run, "groups": groups_run}[request.param]


def test_labels_markers_and_angles_meet_the_targets(run):
    from capture.app.demo import compare_with_truth

    folder, code, out, err = run
    assert code == 0, err
    assert "Traceback" not in err and out == "" and err == ""      # --quiet
    for trial in ("static", "walking"):
        for name in TRIAL_FILES:
            assert (folder / "output" / trial / name).is_file(), (trial, name)
    for name in KINEMATICS_FILES:
        assert (folder / "output" / "walking" / name).is_file(), name
    traj = MarkerTrajectories.from_c3d(folder / "output" / "walking" / "markers.c3d")
    assert traj.n_frames == SPHERES_SESSION["frames"] and traj.residuals is not None
    t = compare_with_truth(_session(folder))
    labels = t["labels"]
    assert labels["right_percent"] >= 99.5, labels                # measured 100 %
    assert labels["longest_wrong_frames"] <= 2, labels              # measured: no wrong label
    assert t["markers"]["rms_mm"] < 1.0, t["markers"]               # measured 0.58 (white), 0.83 mm (groups)
    for joint in JOINTS:
        for angle, rms in t["joints"][joint].items():
            limit = 0.5 if angle in ("flexion", "dorsiflexion") else 1.0
            assert rms is not None and rms < limit, (joint, angle, rms)


def test_labelling_is_reported(run):
    folder, code, _, err = run
    assert code == 0, err
    output = folder / "output"
    walking = json.loads((output / "walking" / "summary.json").read_text())["labelling"]
    assert walking["labelled_fraction"] >= 0.995 and walking["suspect"] == {}
    assert walking["n_samples"] == walking["points"] and sum(walking["blobs"].values()) > walking["points"]
    static = json.loads((output / "static" / "summary.json").read_text())["labelling"]
    assert static["static"]["sure"] and static["labelled_fraction"] == 1.0
    assert (output / "labeller.json").is_file()
    html = (output / "report.html").read_text()
    assert "Labelling (identical spheres)" in html and "samples labelled" in html
    traj = MarkerTrajectories.from_c3d(output / "walking" / "markers.c3d")
    truth_labels = {line.split(",")[1] for line in
                    (folder / "truth" / "walking" / "markers.csv").read_text().splitlines()[1:]}
    assert truth_labels <= set(traj.labels)                         # every worn sphere labelled
    unlabelled = [k for k in traj.labels if k.startswith("*")]      # as Vicon writes them
    assert unlabelled == [f"*{k}" for k in range(walking["unlabelled_tracks"])], traj.labels
    for words in ("swaps corrected", "unlabelled trajectories", "unlabelled samples"):
        assert words in html, words
    assert not [k for k in traj.labels if k.endswith("_c0")]        # no tag corners: spheres


def test_colour_groups_are_in_the_session_file(groups_run):
    folder = groups_run[0]
    doc = tomllib.loads((folder / "session.toml").read_text())
    assert set(doc["markers"]["colours"].values()) == {"red", "green", "blue"}
    lab = json.loads((folder / "output" / "labeller.json").read_text())
    assert set(lab["groups"]) == {"red", "green", "blue"}


#: The left shank's and foot's spheres (lower_limb_template.toml): hidden in the bad static trial.
HIDDEN = ("LSH1", "LSH2", "LSH3", "LLMA", "LMMA", "LHEE", "LTOE", "LMT1", "LMT5")


def _hide_markers(folder, labels, radius_px=12, moved=None):
    """Paint a dark disc over each of `labels` in every static video (truth projections);
    `moved` ``{label: offset}`` paints that sphere again `offset` (3,) lab metres away."""
    from calibration.rig import CameraRig
    from capture.sources import VideoSource
    from synthetic_images.truth import read_markers

    z = np.load(folder / "truth" / "static" / "projections.npz")
    cols = [list(z["labels"]).index(lab) for lab in labels]
    rig = CameraRig.load(folder / "truth" / "calibration.toml")
    names, true = read_markers(folder / "truth" / "static" / "markers.csv")
    for k, cam in enumerate(z["cameras"]):
        path = folder / "trials" / "static" / f"{cam}.mp4"
        frames = list(VideoSource(path))
        h, w = frames[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 50.0, (w, h))
        for f, img in enumerate(frames):
            for c in cols:
                if z["in_image"][k, f, c]:
                    u, v = np.round(z["uv"][k, f, c]).astype(int)
                    cv2.circle(img, (int(u), int(v)), radius_px, (20, 20, 20), thickness=-1)
            for lab, offset in (moved or {}).items():
                offset = np.asarray(offset, float)
                uv = rig[str(cam)].project(true[f, names.index(lab)] + np.asarray(offset))
                p_cam = rig[str(cam)].T_cam_lab[:3, :3] @ (true[f, names.index(lab)] + offset) \
                    + rig[str(cam)].T_cam_lab[:3, 3]
                r = rig[str(cam)].matrix[0, 0] * 0.5 * SPHERE_DIAMETER / p_cam[2]   # px
                canvas = np.zeros(img.shape[:2], np.uint8)
                cv2.circle(canvas, tuple(int(round(16 * t)) for t in uv), int(round(16 * r)), 255,
                           thickness=-1, lineType=cv2.LINE_AA, shift=4)
                a = canvas[..., None] / 255.0
                img[:] = np.round(img * (1 - a) + np.array([235, 235, 235]) * a).astype(np.uint8)
            writer.write(img)
        writer.release()


def test_static_trial_that_cannot_be_fitted(spheres_session, tmp_path):
    """The left shank's and foot's spheres are hidden in the static trial: the run stops with an
    error naming those segments and how to label a frame by hand."""
    folder = tmp_path / "session"
    shutil.copytree(spheres_session, folder)
    _hide_markers(folder, HIDDEN)
    text = (folder / "session.toml").read_text()
    # the walking direction given, so that the walking trial is not tracked for it
    text = text.replace('kind = "spheres"\n', 'kind = "spheres"\nfacing = [1.0, 0.0]\n', 1)
    (folder / "session.toml").write_text(text)
    code, _, err = _markerlab("track", folder, "--trial", "static", "--calibration",
                              folder / "truth" / "calibration.toml", "--quiet")
    assert code == 2, err
    assert "Traceback" not in err
    assert "the template did not fit segment(s)" in err, err
    failed = set(err.split("segment(s) ")[1].split(":")[0].split(", "))
    assert {"shank_l", "foot_l"} <= failed <= {"shank_l", "foot_l", "thigh_l"}, failed
    assert "label one static frame by hand" in err and "[markers] hand_labels" in err, err
    assert not (folder / "output" / "labeller.json").exists()


def test_doubtful_static_labelling_warns(spheres_session, tmp_path):
    """LLFE's sphere painted 80 mm lateral of where it is in the static trial: the template
    still fits every segment, but that marker is far from its site, so the labelling is
    doubtful: the step warns (naming the trial and the segment) and records it for the report."""
    folder = tmp_path / "session"
    shutil.copytree(spheres_session, folder)
    _hide_markers(folder, ["LLFE"], moved={"LLFE": (0.0, 0.08, 0.0)})
    text = (folder / "session.toml").read_text()
    text = text.replace('kind = "spheres"\n', 'kind = "spheres"\nfacing = [1.0, 0.0]\n', 1)
    (folder / "session.toml").write_text(text)
    code, _, err = _markerlab("track", folder, "--trial", "static", "--calibration",
                              folder / "truth" / "calibration.toml")
    assert code == 0, err
    assert "track static: Static labelling from the template" in err and "Doubtful:" in err, err
    assert "label one static frame by hand" in err
    static = json.loads((folder / "output" / "static" / "summary.json").read_text())["labelling"]["static"]
    assert not static["sure"] and any("thigh_l" in why for why in static["doubtful"]), static


def test_rerun_skips_the_sphere_steps(white_run, tmp_path):
    folder, code, _, err = white_run
    assert code == 0, err
    copy, code, _, err = _run_copy(folder, tmp_path / "session")
    assert code == 0, err
    assert "track static: up to date" in err and "track walking: up to date" in err
    measured = np.load(copy / "output" / "walking" / "tracking.npz")["points_m"]
    assert np.isfinite(measured).any()


def test_demo_options(tmp_path, capsys):
    """`markerlab demo --markers spheres [--colours N]`: the options reach the demo; colour
    groups without spheres are refused before anything is rendered."""
    from capture.app.cli import build_parser

    args = build_parser().parse_args(["demo", str(tmp_path / "d"), "--markers", "spheres", "--colours", "3"])
    assert (args.markers, args.colours) == ("spheres", 3)
    assert main(["demo", str(tmp_path / "d"), "--colours", "3", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--colours 3 is for --markers spheres" in err and "--markers aruco" in err
    assert "Traceback" not in err and not (tmp_path / "d").exists()


def test_cameras_out_of_step_are_named_for_a_sphere_trial(spheres_session, tmp_path):
    # the board timed cam_01 +8 ms and cam_03 -15 ms late: a sphere trial cannot be resampled,
    # so its warning names them, with what the offsets are at 1 m/s
    from calibration.synchronisation import TimeOffsets
    from capture.app.session import load_session
    from capture.app.track_spheres import out_of_step_warning

    session = load_session(spheres_session)
    names = list(session.cameras)
    calib = tmp_path / "calibration.toml"
    off = np.zeros(len(names))
    off[1], off[3] = 0.008, -0.015
    board = TimeOffsets(tuple(names), off, np.full(len(names), 1e-5), np.ones(len(names), bool), "board", 50.0)
    (tmp_path / "calibration.json").write_text(json.dumps({"time_offsets": board.as_dict()}))
    text = out_of_step_warning(session, "walking", names, calib)
    assert f"'{names[1]}' +8.00 ms, '{names[3]}' -15.00 ms from '{names[0]}'" in text
    assert "up to 15 mm off" in text and "trial 'walking'" in text
    (tmp_path / "calibration.json").write_text(json.dumps({"time_offsets": TimeOffsets(
        tuple(names), np.zeros(len(names)), np.full(len(names), 1e-5), np.ones(len(names), bool), "board",
        50.0).as_dict()}))
    assert out_of_step_warning(session, "walking", names, calib) == ""
    assert out_of_step_warning(session, "walking", names, tmp_path / "none" / "calibration.toml") == ""
