"""MarkerTrajectories container, TRC and CSV files."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.trajectories import (
    MarkerTrajectories,
    PointQuantity,
    TrajectoryFileError,
    UnknownLabelError,
)
from kinematics.validation import MarkerlabError, ShapeError


def _traj(n_frames=20, labels=("RASI", "LASI", "SAC1"), seed=0, first_frame=1, rate=100.0):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-1.5, 1.5, (n_frames, len(labels), 3))
    positions[rng.random((n_frames, len(labels))) < 0.15] = np.nan
    return MarkerTrajectories(labels, rate, positions, first_frame=first_frame)


# ---------------------------------------------------------------- container
def test_selection_by_label_and_dict():
    traj = _traj()
    np.testing.assert_array_equal(traj["LASI"], traj.positions[:, 1])
    sub = traj.select(["SAC1", "RASI"])
    assert sub.labels == ("SAC1", "RASI")
    np.testing.assert_array_equal(sub.positions, traj.positions[:, [2, 0]])
    d = traj.as_dict()
    assert list(d) == list(traj.labels)
    np.testing.assert_array_equal(d["SAC1"], traj.positions[:, 2])
    assert (traj.n_frames, traj.n_markers, len(traj)) == (20, 3, 20)
    assert "RASI" in traj and "XXXX" not in traj


def test_arrays_are_read_only_and_copied():
    positions = np.zeros((4, 1, 3))
    traj = MarkerTrajectories(["A"], 50.0, positions, filled=np.zeros((4, 1), bool))
    positions[0, 0, 0] = 9.0
    assert traj.positions[0, 0, 0] == 0.0
    for array in (traj.positions, traj["A"], traj.filled, traj.times, traj.as_dict()["A"]):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1
    with pytest.raises(AttributeError):
        traj.rate = 10.0


def test_partial_nan_marks_whole_sample_missing():
    positions = np.zeros((3, 1, 3))
    positions[1, 0, 2] = np.nan
    traj = MarkerTrajectories(["A"], 10.0, positions, residuals=np.full((3, 1), 1e-3),
                              n_cameras=np.full((3, 1), 3))
    assert np.isnan(traj.positions[1, 0]).all()
    assert np.isnan(traj.residuals[1, 0]) and traj.n_cameras[1, 0] == 0
    np.testing.assert_array_equal(traj.missing[:, 0], [False, True, False])


def test_times_and_slicing_keep_time():
    traj = _traj(n_frames=50, first_frame=11, rate=200.0)
    np.testing.assert_allclose(traj.times, (10 + np.arange(50)) / 200.0, rtol=0, atol=1e-15)
    part = traj.frames(5, 15)
    assert part.n_frames == 10 and part.first_frame == 16
    np.testing.assert_array_equal(part.times, traj.times[5:15])
    np.testing.assert_array_equal(part.positions, traj.positions[5:15])
    between = traj.between(traj.times[3], traj.times[7])  # both ends included
    np.testing.assert_array_equal(between.positions, traj.positions[3:8])
    assert traj.between(100.0, 200.0).n_frames == 0
    assert traj.frames(-5).n_frames == 5
    with pytest.raises(MarkerlabError, match="t0 <= t1"):
        traj.between(1.0, 0.5)


def test_slicing_keeps_every_per_sample_array_in_step():
    rng = np.random.default_rng(3)
    n = 12
    q = PointQuantity("ANGLES", "deg", rng.normal(size=(n, 3)))
    traj = MarkerTrajectories(
        ["A", "B"], 30.0, rng.normal(size=(n, 2, 3)), residuals=rng.random((n, 2)) * 1e-3,
        n_cameras=rng.integers(2, 6, (n, 2)), filled=rng.random((n, 2)) < 0.5,
        camera_masks=rng.integers(0, 128, (n, 2)), quantities={"RKneeAngles": q})
    part = traj.select(["B"]).frames(2, 9)
    np.testing.assert_array_equal(part.residuals, traj.residuals[2:9, [1]])
    np.testing.assert_array_equal(part.n_cameras, traj.n_cameras[2:9, [1]])
    np.testing.assert_array_equal(part.filled, traj.filled[2:9, [1]])
    np.testing.assert_array_equal(part.camera_masks, traj.camera_masks[2:9, [1]])
    np.testing.assert_array_equal(part.quantities["RKneeAngles"].values, q.values[2:9])


def test_validation_messages():
    p = np.zeros((5, 2, 3))
    with pytest.raises(ShapeError, match="one column per label"):
        MarkerTrajectories(["A"], 100.0, p)
    with pytest.raises(MarkerlabError, match="duplicates: A"):
        MarkerTrajectories(["A", "A"], 100.0, p)
    with pytest.raises(MarkerlabError, match="rate` > 0"):
        MarkerTrajectories(["A", "B"], 0.0, p)
    with pytest.raises(MarkerlabError, match="rate` > 0"):
        MarkerTrajectories(["A", "B"], float("nan"), p)
    with pytest.raises(ShapeError, match=r"\(n_frames, n_markers, 3\), got \(5, 2\)"):
        MarkerTrajectories(["A", "B"], 100.0, np.zeros((5, 2)))
    with pytest.raises(ShapeError, match="residuals"):
        MarkerTrajectories(["A", "B"], 100.0, p, residuals=np.zeros((4, 2)))
    with pytest.raises(MarkerlabError, match="boolean"):
        MarkerTrajectories(["A", "B"], 100.0, p, filled=np.zeros((5, 2)))
    with pytest.raises(MarkerlabError, match="single string"):
        MarkerTrajectories("AB", 100.0, np.zeros((5, 2, 3)))
    with pytest.raises(MarkerlabError, match="non-empty"):
        MarkerTrajectories(["A", ""], 100.0, p)
    traj = MarkerTrajectories(["A", "B"], 100.0, p)
    with pytest.raises(UnknownLabelError, match="No marker labelled 'RASI'.*A, B"):
        traj["RASI"]
    with pytest.raises(KeyError):
        traj.select(["A", "RASI"])
    with pytest.raises(TypeError, match="indexed by a marker label"):
        traj[0]


# ---------------------------------------------------------------- CSV
def test_csv_round_trip_is_exact(tmp_path):
    traj = _traj(rate=69.99261474609375, first_frame=5)
    out = traj.to_csv(tmp_path / "m.csv")
    back = MarkerTrajectories.from_csv(out)
    assert back.labels == traj.labels and back.rate == traj.rate
    assert back.first_frame == traj.first_frame
    np.testing.assert_array_equal(back.positions, traj.positions)  # exact, NaN pattern included
    header = out.read_text().splitlines()[1]
    assert header.startswith("frame,time,RASI_x,RASI_y,RASI_z,LASI_x")
    assert list(tmp_path.iterdir()) == [out]


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=False, width=64), min_size=6, max_size=6))
def test_csv_round_trip_property(tmp_path_factory, values):
    p = np.array(values).reshape(2, 1, 3)
    traj = MarkerTrajectories(["M"], 100.0, p)
    path = tmp_path_factory.mktemp("csv") / "p.csv"
    np.testing.assert_array_equal(MarkerTrajectories.from_csv(traj.to_csv(path)).positions,
                                  traj.positions)


def test_csv_without_comment_infers_rate(tmp_path):
    path = tmp_path / "plain.csv"
    path.write_text("frame,time,A_x,A_y,A_z\n1,0,1,2,3\n2,0.01,,,\n3,0.02,4,5,6\n")
    traj = MarkerTrajectories.from_csv(path)
    assert traj.rate == pytest.approx(100.0, rel=1e-12)
    assert np.isnan(traj["A"][1]).all() and traj["A"][2, 2] == 6.0


def test_csv_errors_name_file_and_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("frame,time,A_x,A_y,A_z\n1,0,1,2,3\n2,0.01,1,oops,3\n")
    with pytest.raises(TrajectoryFileError, match=r"bad\.csv, line 3: not a number"):
        MarkerTrajectories.from_csv(path)
    path.write_text("frame,time,A_x,A_y\n")
    with pytest.raises(TrajectoryFileError, match=r"bad\.csv, line 1: expected the header"):
        MarkerTrajectories.from_csv(path)
    path.write_text("frame,time,A_x,A_y,A_z\n1,0,1,2\n")
    with pytest.raises(TrajectoryFileError, match=r"line 2: expected 5 fields \(frame, time, 3 per marker\), got 4"):
        MarkerTrajectories.from_csv(path)


# ---------------------------------------------------------------- TRC
def test_trc_header_follows_opensim_rules(tmp_path):
    traj = _traj(n_frames=4, first_frame=7)
    out = traj.to_trc(tmp_path / "walk.trc")
    lines = out.read_text().split("\n")
    assert lines[0].split("\t") == ["PathFileType", "4", "(X/Y/Z)", "walk.trc"]
    assert lines[1].split("\t") == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
                                    "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames"]
    assert lines[2].split("\t") == ["100.0", "100.0", "4", "3", "mm", "100.0", "7", "4"]
    names = lines[3].split("\t")
    assert names[:2] == ["Frame#", "Time"]
    assert names[2::3] == ["RASI", "LASI", "SAC1", ""]  # each label over its X column
    assert set(names[3::3] + names[4::3]) == {""}
    assert lines[4].split("\t") == ["", ""] + [f"{a}{i}" for i in (1, 2, 3) for a in "XYZ"] + [""]
    assert lines[5] == ""  # OpenSim's blank line before the data
    first = lines[6].split("\t")
    assert len(first) == 2 + 9 + 1  # a tab after every field, as OpenSim writes
    assert first[0] == "7" and float(first[1]) == pytest.approx(0.06)
    # millimetres, missing samples as empty fields
    row = traj.positions[0].ravel() * 1e3
    for field, value in zip(first[2:], row):
        assert (field == "") if np.isnan(value) else float(field) == pytest.approx(value, abs=1e-5)


def _opensim_tokens(line):
    """OpenSim's TRCFileAdapter row split: every tab ends a (possibly empty) field, and the
    text after the last tab counts only if non-empty (FileAdapter::tokenize)."""
    parts = line.split("\t")
    return parts if parts[-1] else parts[:-1]


def test_trc_rows_have_opensim_row_length_even_when_last_marker_missing(tmp_path):
    p = np.ones((3, 2, 3))
    p[1, 1] = np.nan  # last marker missing in one row
    p[2] = np.nan  # everything missing
    out = MarkerTrajectories(["A", "B"], 50.0, p).to_trc(tmp_path / "m.trc")
    rows = out.read_text().splitlines()[6:]
    assert [len(_opensim_tokens(r)) for r in rows] == [8, 8, 8]
    assert _opensim_tokens(rows[1])[5:8] == ["", "", ""]


def test_trc_round_trip(tmp_path):
    traj = _traj(n_frames=30, first_frame=3, rate=69.99261474609375)
    back = MarkerTrajectories.from_trc(traj.to_trc(tmp_path / "m.trc"))
    assert back.labels == traj.labels and back.rate == traj.rate  # rate written exactly
    assert back.first_frame == 3
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(traj.positions))
    np.testing.assert_allclose(back.positions, traj.positions, atol=5e-9)  # 5 decimals of mm


@pytest.mark.parametrize(("line", "text", "message"), [
    (0, "Hello\t4", r"line 1: expected a TRC file"),
    (2, "100\t100\t3\t3\tfeet\t100\t1\t3", r"line 3: unknown Units 'feet'"),
    (2, "100\t100\t3\t9\tmm\t100\t1\t3", r"line 4: NumMarkers says 9"),
    (2, "100\t100\t5\t3\tmm\t100\t1\t5", r"NumFrames says 5 but the file has 3"),
    (4, "\t\tX1\tY1\tZ1", r"line 5: expected the axis row"),
    (6, "1\t0\t1\t2\tabc" + "\t" * 7, r"line 7: not a number in column 5 \(RASI Z\)"),
    (7, "2\t0.01\t1\t2\t3", r"line 8: expected 11 fields \(Frame#, Time, 3 per marker\), got 5"),
])
def test_trc_errors_name_file_and_line(tmp_path, line, text, message):
    path = _traj(n_frames=3).to_trc(tmp_path / "bad.trc")
    lines = path.read_text().split("\n")
    lines[line] = text
    path.write_text("\n".join(lines))
    with pytest.raises(TrajectoryFileError, match=r"bad\.trc, " + message if "line" in message
                       else message):
        MarkerTrajectories.from_trc(path)


@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_trc_in_metres_reads(tmp_path, newline):
    # as other tools write it: no trailing tabs, CRLF line ends on Windows
    path = tmp_path / "m.trc"
    path.write_bytes((
        "PathFileType\t4\t(X/Y/Z)\tm.trc\n"
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
        "60\t60\t2\t1\tm\t60\t1\t2\n"
        "Frame#\tTime\tTOE\t\t\n"
        "\t\tX1\tY1\tZ1\n"
        "\n"
        "1\t0.000\t0.1\t0.2\t0.3\n"
        "2\t0.017\t\t\t\n").replace("\n", newline).encode())
    traj = MarkerTrajectories.from_trc(path)
    np.testing.assert_array_equal(traj["TOE"][0], [0.1, 0.2, 0.3])
    assert np.isnan(traj["TOE"][1]).all() and traj.rate == 60.0


def test_failed_write_leaves_no_file(tmp_path):
    traj = _traj()
    bad = replace(traj, labels=("RA,SI", "LASI", "SAC1"))
    with pytest.raises(MarkerlabError, match="comma"):
        bad.to_csv(tmp_path / "x.csv")
    assert list(tmp_path.iterdir()) == []


def test_rename():
    traj = MarkerTrajectories(["Subj:RASI", "Subj:LASI"], 100.0, np.zeros((3, 2, 3)))
    assert traj.rename(lambda lab: lab.split(":")[-1]).labels == ("RASI", "LASI")
    assert traj.rename({"Subj:LASI": "LASI"}).labels == ("Subj:RASI", "LASI")
    with pytest.raises(MarkerlabError, match="duplicates: X"):
        traj.rename(lambda lab: "X")


def test_written_files_get_ordinary_permissions(tmp_path):
    import os
    import stat

    traj = _traj()
    umask = os.umask(0o022)
    try:
        new = traj.to_csv(tmp_path / "new.csv")
        assert stat.S_IMODE(new.stat().st_mode) == 0o644  # not the 0600 of a temporary file
        existing = tmp_path / "old.trc"
        existing.write_text("x")
        existing.chmod(0o640)
        traj.to_trc(existing)
        assert stat.S_IMODE(existing.stat().st_mode) == 0o640
    finally:
        os.umask(umask)
