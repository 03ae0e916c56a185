"""Plug-in Gait from cameras: ``markerlab run`` on a rendered session whose subject wears Plug-in
Gait's markers as tags, against Plug-in Gait on the true marker paths.

The session is small (4 cameras at 1280 x 720, a 2-frame static and a 24-frame walking trial;
fewer cameras or smaller images leave the knee, ankle and foot tags (60-70 mm) to one camera or too
few pixels, tests/data.py) and is processed with its true calibration: the rig calibration is
tested by tests/calibration and its figures are in the demo (docs/plugingait.md). What is
measured is the rest of the chain: tag detection, triangulation, gap filling, the 12 Hz
low-pass and Plug-in Gait calibrated on the tracked static trial, against Plug-in Gait
calibrated on the true static paths with the same subject file.
"""

from __future__ import annotations

import numpy as np
import pytest

from capture.app.cli import main
from kinematics import plugingait as pg
from kinematics.io import read_angles_csv, read_mot

SESSION = {"cameras": 4, "size": (1280, 720), "frames": 24, "static_frames": 2, "calibration_frames": 1,
           "seed": 1, "model": "plugingait", "processes": 1}
#: Bound on the RMS (over the 24 walking frames, each side) of the tracked-minus-true hip, knee
#: and ankle flexion, degrees. Measured: 0.03-0.06 deg (largest single frame 0.16 deg); 0.5 deg
#: leaves room for another OpenCV's detector and stays well under the 1 deg aimed at.
FLEXION_RMS_DEG = 0.5


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    from synthetic_images.session import make_session

    folder = make_session(tmp_path_factory.mktemp("pig_session") / "session", **SESSION)
    code = main(["run", str(folder), "--quiet", "--workers", "1",
                 "--calibration", str(folder / "truth" / "calibration.toml")])
    return folder, code


@pytest.mark.slow
def test_run_writes_plugingait_angles(processed):
    folder, code = processed
    assert code == 0
    columns = read_mot(folder / "output" / "walking" / "angles.mot")[1]
    model = pg.calibrate(*_static_and_subject(folder))
    assert set(model.angle_columns) <= set(columns)
    assert (folder / "output" / "model_calibration.toml").read_text().count('model = "plugingait"') == 1


@pytest.mark.slow
def test_flexion_from_tracked_markers_matches_the_true_paths(processed):
    folder, code = processed
    assert code == 0
    _, truth = read_angles_csv(folder / "truth" / "walking" / "angles.csv")
    _, tracked = read_angles_csv(folder / "output" / "walking" / "angles.csv")
    for joint, angle in (("hip", "flexion"), ("knee", "flexion"), ("ankle", "dorsiflexion")):
        for side in "lr":
            col = f"{joint}_{side}_{angle}"
            d = tracked[col] - truth[col]
            assert np.isfinite(d).all(), col                       # every frame has a value
            assert np.sqrt(np.mean(d**2)) < FLEXION_RMS_DEG, (col, np.sqrt(np.mean(d**2)))


@pytest.mark.slow
def test_demo_comparison_reads_plugingait(processed):
    """The demo's comparison with the truth (capture.app.demo) takes Plug-in Gait's joints from the
    session's model, and its RMS is the one computed from the angle files (1e-9 deg)."""
    from capture.app.demo import compare_with_truth, format_table
    from capture.app.session import load_session

    folder, _ = processed
    summary = compare_with_truth(load_session(folder))
    assert set(summary["joints"]) == set(pg.JOINTS)
    _, truth = read_angles_csv(folder / "truth" / "walking" / "angles.csv")
    _, tracked = read_angles_csv(folder / "output" / "walking" / "angles.csv")
    d = tracked["knee_r_flexion"] - truth["knee_r_flexion"]
    assert summary["joints"]["knee_r"]["flexion"] == pytest.approx(np.sqrt(np.mean(d**2)), abs=1e-9)
    assert "Plug-in Gait angles" in format_table({**summary, "model": "plugingait"})


def _static_and_subject(folder):
    from capture.trajectories import MarkerTrajectories

    static = MarkerTrajectories.from_csv(folder / "output" / "static" / "markers.csv")
    return static, pg.load_subject(folder / "subject.toml")
