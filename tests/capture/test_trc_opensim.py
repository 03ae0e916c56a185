"""markers.trc in OpenSim itself: ``TRCFileAdapter`` and ``TimeSeriesTableVec3`` read every row,
every value and every missing sample (as NaN) of a TRC written by ``MarkerTrajectories.to_trc``,
and OpenSim's ``InverseKinematicsTool`` tracks it with a small model built here (a pelvis on a
free joint and a right thigh on a ball joint, with the renderer's landmark sites as markers),
in the lab frame and in OpenSim's Y-up frame (``axes="opensim"``), where the model stands upright.

This checks that the files are usable by OpenSim; the model is not a product. Needs the
``opensim`` package (the test extra installs it); skipped, saying so, without it.
"""

import numpy as np
import pytest

from capture.trajectories import AXES, MarkerTrajectories
from kinematics.transforms import apply
from synthetic_images.subject import Subject

osim = pytest.importorskip("opensim", reason="the opensim package (test extra) is not installed")
osim.Logger.setLevelString("error")  # OpenSim logs every file and frame at info level
osim.Logger.removeFileSink()  # no opensim.log in the working folder

SUBJECT = Subject()
MARKERS = {"pelvis": ("RASI", "LASI", "RPSI", "LPSI"), "thigh_r": ("RGTR", "RLFE", "RMFE")}
RATE = 50.0


def _walk(n_frames=60):
    """The renderer's subject walking: the landmark sites of MARKERS on their segments, with gaps
    (LPSI in frames 10-19, RMFE in 30-34); and the true pelvis poses (n_frames, 4, 4) in lab."""
    state = SUBJECT.state(np.arange(n_frames) / RATE)
    labels = [name for names in MARKERS.values() for name in names]
    positions = np.stack([apply(state.T_lab_seg[seg], np.array(SUBJECT.sites[name].local))
                          for seg, names in MARKERS.items() for name in names], axis=1)
    positions[10:20, labels.index("LPSI")] = np.nan
    positions[30:35, labels.index("RMFE")] = np.nan
    return MarkerTrajectories(labels, RATE, positions), state.T_lab_seg["pelvis"]


def _vec3s(vectors, n):
    return np.array([[vectors[k][i] for i in range(3)] for k in range(n)])


def test_trc_readers_get_every_row_and_nan(tmp_path):
    traj, _ = _walk()
    path = traj.to_trc(tmp_path / "markers.trc")
    n, m = traj.n_frames, traj.n_markers
    # TRCFileAdapter (behind TimeSeriesTableVec3 and IK's MarkersReference): the header
    table = osim.TRCFileAdapter().read(str(path))["markers"]
    assert table.getNumRows() == n
    assert list(table.getColumnLabels()) == list(traj.labels)
    assert table.getTableMetaDataAsString("Units") == "mm"
    assert float(table.getTableMetaDataAsString("DataRate")) == RATE
    # MarkerData (the older reader of the scale tool and the GUI): every frame and value
    data = osim.MarkerData(str(path))
    assert data.getNumFrames() == n and data.getUnits().getAbbreviation() == "mm"
    assert [data.getMarkerNames().get(k) for k in range(m)] == list(traj.labels)
    times = np.array([data.getFrame(i).getFrameTime() for i in range(n)])
    np.testing.assert_allclose(times, traj.times, atol=1e-6)  # Time written with 6 decimals
    values = np.stack([_vec3s([data.getFrame(i).getMarker(k) for k in range(m)], m) for i in range(n)])
    np.testing.assert_array_equal(np.isnan(values), np.isnan(traj.positions))  # 45 missing samples
    # 5 decimals of a millimetre: half of 1e-5 mm of rounding
    np.testing.assert_allclose(values[~traj.missing], traj.positions[~traj.missing] * 1e3, atol=5e-6 + 1e-9)


def test_time_series_table_vec3_reads_every_row(tmp_path):
    traj, _ = _walk(n_frames=30)
    path = traj.to_trc(tmp_path / "markers.trc", axes="opensim")
    table = osim.TimeSeriesTableVec3(str(path))
    assert table.getNumRows() == 30 and table.getNumColumns() == traj.n_markers
    np.testing.assert_allclose(np.asarray(table.getIndependentColumn()), traj.times, atol=1e-6)
    yup = traj.transformed(AXES["opensim"])
    flat = table.flatten()  # kept: the matrix below is a view into it
    values = flat.getMatrix().to_numpy().reshape(30, traj.n_markers, 3)
    np.testing.assert_array_equal(np.isnan(values), np.isnan(yup.positions))
    np.testing.assert_allclose(values[~traj.missing], yup.positions[~traj.missing] * 1e3, atol=5e-6 + 1e-9)


def _model():
    """A pelvis on a free joint (coordinates pelvis_rx..rz, pelvis_tx..tz: the pelvis frame's
    origin, mid-ASIS, in ground) and a right thigh on a ball joint at the hip centre; gravity
    along -Y as in every OpenSim model; markers at the sites' segment-frame positions."""
    model = osim.Model()
    model.setName("pelvis_thigh")
    model.setGravity(osim.Vec3(0.0, -9.80665, 0.0))
    pelvis = osim.Body("pelvis", 10.0, osim.Vec3(0.0), osim.Inertia(0.1, 0.1, 0.1))
    thigh = osim.Body("thigh_r", 8.0, osim.Vec3(0.0, -0.2, 0.0), osim.Inertia(0.1, 0.02, 0.1))
    model.addBody(pelvis)
    model.addBody(thigh)
    free = osim.FreeJoint("ground_pelvis", model.getGround(), pelvis)
    hip = osim.BallJoint("hip_r", pelvis, osim.Vec3(*SUBJECT.hip_centre(1)), osim.Vec3(0.0),
                         thigh, osim.Vec3(0.0), osim.Vec3(0.0))
    model.addJoint(free)
    model.addJoint(hip)
    for k, name in enumerate(("pelvis_rx", "pelvis_ry", "pelvis_rz", "pelvis_tx", "pelvis_ty", "pelvis_tz")):
        free.upd_coordinates(k).setName(name)
    for segment, names in MARKERS.items():
        body = pelvis if segment == "pelvis" else thigh
        for name in names:
            model.addMarker(osim.Marker(name, body, osim.Vec3(*SUBJECT.sites[name].local)))
    model.finalizeConnections()
    return model


def _inverse_kinematics(model, trc, out, t_end):
    """Run OpenSim's InverseKinematicsTool on `trc`: (coordinates TimeSeriesTable, marker RMS
    error per frame (m), max marker error per frame (m))."""
    ik = osim.InverseKinematicsTool()
    ik.setModel(model)
    ik.setMarkerDataFileName(str(trc))
    ik.setStartTime(0.0)
    ik.setEndTime(t_end)
    ik.set_accuracy(1e-9)
    ik.setResultsDir(str(out))
    ik.setOutputMotionFileName(str(out / "ik.mot"))
    ik.set_report_errors(True)
    tasks = ik.getIKTaskSet()
    for label in (name for names in MARKERS.values() for name in names):
        task = osim.IKMarkerTask()
        task.setName(label)
        task.setWeight(1.0)
        tasks.cloneAndAppend(task)
    assert ik.run()
    errors = osim.TimeSeriesTable(str(out / "_ik_marker_errors.sto"))
    return (osim.TimeSeriesTable(str(out / "ik.mot")), errors.getDependentColumn("marker_error_RMS").to_numpy(),
            errors.getDependentColumn("marker_error_max").to_numpy())


def _pelvis_up_in_ground(model, coordinates, frame):
    """The pelvis's superior axis (its frame's y) in OpenSim's ground at `frame` of the IK result."""
    state = model.initSystem()
    for name in coordinates.getColumnLabels():
        value = coordinates.getDependentColumn(name).to_numpy()[frame]
        coordinate = model.getCoordinateSet().get(name)
        rotational = coordinate.getMotionType() == osim.Coordinate.Rotational
        coordinate.setValue(state, np.deg2rad(value) if rotational else value, False)
    model.realizePosition(state)
    R = model.getBodySet().get("pelvis").getTransformInGround(state).R().asMat33()
    return np.array([R.get(i, 1) for i in range(3)])


@pytest.mark.parametrize("axes", ["lab", "opensim"])
def test_inverse_kinematics_tracks_the_trc(tmp_path, axes):
    traj, T_lab_pelvis = _walk()
    trc = traj.to_trc(tmp_path / "markers.trc", axes=axes)
    model = _model()
    coordinates, rms, worst = _inverse_kinematics(model, trc, tmp_path, traj.times[-1])
    assert coordinates.getNumRows() == traj.n_frames
    # exact marker paths on the model's own sites: OpenSim puts every marker where the file says,
    # gaps included (a missing marker is left out of that frame), to the TRC's 1e-5 mm rounding
    # and the solver's tolerance
    assert worst.max() < 1e-7, worst.max()  # 0.1 micrometre (measured: 1e-8 m)
    origin = np.column_stack([coordinates.getDependentColumn(f"pelvis_t{a}").to_numpy() for a in "xyz"])
    np.testing.assert_allclose(origin, apply(AXES[axes], T_lab_pelvis[:, :3, 3]), atol=1e-7)
    up = _pelvis_up_in_ground(model, coordinates, frame=0)
    tilt = np.degrees(np.arccos(np.clip(up[1], -1.0, 1.0)))  # from OpenSim's vertical, +Y
    if axes == "opensim":
        assert tilt < 15.0, tilt  # upright: the pelvis's 9 deg anterior tilt and its obliquity
    else:
        assert 70.0 < tilt < 110.0, tilt  # Z-up lab frame: the subject lies on its back in OpenSim
