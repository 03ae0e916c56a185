"""What ``markerlab demo`` says and leaves, and the pipeline's files in other tools.

One run of the console script (``demo --axes opensim``) on a copy of the rendered test session
(tests/conftest.py; the demo reuses a session whose demo.json matches), with stderr a pipe as in
a log or CI: where the session, outputs and report are; ``output/markerlab.log`` as ``run``
writes it; plain progress lines; no absolute path in report.html. Then the files themselves:
the C3D camera byte against the cameras the triangulation used (decoded by the ``c3d`` package),
the TRC in OpenSim's axes against the lab-frame CSV, and angles.mot and markers.trc read by
OpenSim (when installed).
"""

import json
import shutil
import warnings

import numpy as np
import pytest

from capture.app.demo import DEMO_SESSION
from capture.trajectories import AXES, MarkerTrajectories
from tests.capture.processes import markerlab


@pytest.fixture(scope="module")
def demo(aruco_session, tmp_path_factory):
    """(demo folder, stdout, stderr) of ``markerlab demo OUT --axes opensim``."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    shutil.copytree(aruco_session, out / "session")
    (out / "demo.json").write_text(json.dumps(dict(DEMO_SESSION, markers="aruco")))  # reuse it
    code, stdout, stderr = markerlab("demo", out, "--axes", "opensim", timeout=1800)
    assert code == 0, stderr
    return out, stdout, stderr


def test_demo_says_where_everything_is(demo):
    out, stdout, stderr = demo
    where = dict(line.split(":", 1) for line in stdout.splitlines()
                 if line.split(":")[0] in ("session", "outputs", "report", "log"))
    assert where["session"].split(" (")[0].strip() == str(out / "session")
    assert where["outputs"].split(" (")[0].strip() == str(out / "session" / "output")
    assert where["report"].strip() == str(out / "session" / "output" / "report.html")
    log = out / "session" / "output" / "markerlab.log"
    assert where["log"].strip() == str(log)
    text = log.read_text()
    for line in ("markerlab demo: session", "calibrate:", "track walking:", "kinematics walking"):
        assert line in text, line
    assert not (out / "markerlab.log").exists()  # one log, where run writes it
    assert "\r" not in stderr  # stderr is a pipe: plain progress lines, no bars
    assert "detecting markers: " in stderr


def test_report_has_no_absolute_path(demo):
    out, _, _ = demo
    html = (out / "session" / "output" / "report.html").read_text()
    assert str(out) not in html and str(out.parent) not in html


def test_c3d_camera_byte_holds_the_cameras_used(demo):
    c3d = pytest.importorskip("c3d", reason="the c3d package (test extra) is not installed")
    trial = demo[0] / "session" / "output" / "walking"
    with open(trial / "markers.c3d", "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        points = np.stack([p.copy() for _, p, _ in c3d.Reader(handle).read_frames()])
    with np.load(trial / "tracking.npz") as z:
        measured, n_cameras, view_error = z["measured"], z["n_cameras"], z["view_error_px"]
    valid = points[..., 3] >= 0  # residual -1: C3D's invalid sample (its camera byte means nothing)
    bits = np.where(valid, points[..., 4].astype(int), 0)  # (n_frames, n_points), bit k = rig camera k
    per_camera = np.stack([(bits >> k) & 1 for k in range(view_error.shape[0])]).astype(bool)
    filled = ~measured & valid
    np.testing.assert_array_equal(per_camera.sum(axis=0)[measured], n_cameras[measured])
    assert not per_camera[:, filled].any()  # a filled sample is seen by no camera
    assert np.isfinite(view_error[per_camera]).all()  # every bit is a camera with a view
    seen_by = {tuple(np.flatnonzero(per_camera[:, f, m])) for f, m in zip(*np.nonzero(measured))}
    assert len(seen_by) > 2  # the cameras that saw them, not the lowest n_cameras bits


def test_trc_in_opensim_axes(demo):
    trial = demo[0] / "session" / "output" / "walking"
    lab = MarkerTrajectories.from_csv(trial / "markers.csv")  # markerlab's own file: lab frame
    trc = MarkerTrajectories.from_trc(trial / "markers.trc")
    np.testing.assert_array_equal(trc.missing, lab.missing)
    # y = Z_lab (up), z = -Y_lab; 5 decimals of a mm
    np.testing.assert_allclose(trc.positions, lab.transformed(AXES["opensim"]).positions, atol=5e-9)
    c3d = MarkerTrajectories.from_c3d(trial / "markers.c3d")
    np.testing.assert_allclose(c3d.positions, trc.positions, atol=1e-6)  # float32 storage
    summary = json.loads((trial / "summary.json").read_text())
    assert summary["markers"]["axes"] == {"markers.c3d": "opensim", "markers.trc": "opensim",
                                          "markers.csv": "lab"}


def test_opensim_reads_the_pipelines_files(demo):
    osim = pytest.importorskip("opensim", reason="the opensim package (test extra) is not installed")
    osim.Logger.setLevelString("error")
    osim.Logger.removeFileSink()  # no opensim.log in the working folder
    from kinematics.io import read_mot

    trial = demo[0] / "session" / "output" / "walking"
    time, columns, _ = read_mot(trial / "angles.mot")
    storage = osim.Storage(str(trial / "angles.mot"))
    assert storage.getSize() == len(time)  # every row (the legacy header gave 1)
    table = osim.TimeSeriesTable(str(trial / "angles.mot"))
    for name, values in columns.items():
        np.testing.assert_array_equal(table.getDependentColumn(name).to_numpy(), values)
    markers = osim.TimeSeriesTableVec3(str(trial / "markers.trc"))
    trc = MarkerTrajectories.from_trc(trial / "markers.trc")
    assert markers.getNumRows() == trc.n_frames and markers.getNumColumns() == trc.n_markers
