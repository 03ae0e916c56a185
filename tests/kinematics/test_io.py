"""Angle files: CSV and OpenSim .mot round trips, header rules, atomic writes, bad input."""

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from kinematics.io import AnglesFileError, read_angles_csv, read_mot, write_angles_csv, write_mot


def _table(rng, n=50, names=("hip_r_flexion", "hip_r_adduction", "knee_l_flexion")):
    time = np.arange(n) / 100.0
    cols = {name: rng.normal(0, 40, n) for name in names}
    cols[names[0]][[3, 7]] = np.nan  # missing frames
    return time, cols


def test_csv_round_trip_exact(tmp_path):
    rng = np.random.default_rng(0)
    time, cols = _table(rng)
    path = write_angles_csv(tmp_path / "angles.csv", time, cols)
    t2, c2 = read_angles_csv(path)
    np.testing.assert_array_equal(t2, time)  # repr() writes every bit: exact
    assert list(c2) == list(cols)  # column order kept
    for name in cols:
        np.testing.assert_array_equal(c2[name], cols[name])  # NaN compares equal here
    assert path.read_text().splitlines()[0] == "# inDegrees=yes"


def test_mot_header_follows_opensim_rules(tmp_path):
    rng = np.random.default_rng(1)
    time, cols = _table(rng, n=12)
    path = write_mot(tmp_path / "walk.mot", time, cols)
    lines = path.read_text().splitlines()
    assert lines[0] == "walk"  # name line
    # OpenSim 4's header (STOFileAdapter's keys; no legacy nRows/nColumns)
    assert lines[1:5] == ["inDegrees=yes", "DataType=double", "version=3", "endheader"]
    assert lines[5].split("\t") == ["time", *cols]  # tab-separated labels, time first
    assert len(lines) == 6 + 12
    assert all(len(ln.split("\t")) == 4 for ln in lines[6:])
    assert "NaN" in lines[6 + 3]


def test_mot_round_trip_and_header_dict(tmp_path):
    rng = np.random.default_rng(2)
    time, cols = _table(rng)
    path = write_mot(tmp_path / "a.mot", time, cols, in_degrees=False, name="trial one")
    t2, c2, header = read_mot(path)
    np.testing.assert_array_equal(t2, time)
    for name in cols:
        np.testing.assert_array_equal(c2[name], cols[name])
    assert header == {"name": "trial one", "inDegrees": "no", "DataType": "double", "version": "3"}


def test_read_mot_written_by_opensim_style_writer(tmp_path):
    # As OpenSim 4 writes .sto/.mot: header lines, DataType/version/OpenSimVersion, blank-free
    # labels, full-precision numbers; reading stops at the first empty line.
    text = ("Coordinates\nversion=1\nnRows=2\nnColumns=3\ninDegrees=yes\n\n"
            "Units are S.I. units (second, meters, Newtons, ...)\nendheader\n"
            "time\tknee_angle_r\thip_flexion_r\n"
            "      0.00000000\t     -5.50000000\t     12.25000000\n"
            "      0.01000000\t     -6.00000000\t     12.50000000\n\n")
    p = tmp_path / "ik.mot"
    p.write_text(text)
    t, c, header = read_mot(p)
    np.testing.assert_allclose(t, [0.0, 0.01])
    np.testing.assert_allclose(c["knee_angle_r"], [-5.5, -6.0])
    assert header["inDegrees"] == "yes" and header["name"] == "Coordinates"


@pytest.mark.parametrize("text, match", [
    ("x\nnRows=1\nnColumns=2\n0.0\t1.0\n", "Missing end of header"),
    ("x\nnRows=1\nnColumns=2\n", "no 'endheader'"),
    ("x\nendheader\nframe\ta\n0\t1\n", "first column label must be 'time'"),
    ("x\nendheader\ntime\ta\n0\t1\t2\n", "expected 2 values"),
    ("x\nnRows=3\nnColumns=2\nendheader\ntime\ta\n0\t1\n", "nRows=3 but the file has 1"),
    ("x\nnRows=1\nnColumns=5\nendheader\ntime\ta\n0\t1\n", "nColumns=5"),
    ("x\nendheader\ntime\ta\n0\tabc\n", "'abc' is not a number"),
])
def test_read_mot_rejects_malformed(tmp_path, text, match):
    p = tmp_path / "bad.mot"
    p.write_text(text)
    with pytest.raises(AnglesFileError, match=match):
        read_mot(p)


@pytest.mark.parametrize("columns, match", [
    ({"knee r": np.zeros(3)}, "without blanks"),
    ({"time": np.zeros(3)}, "reserved"),
    ({"a": np.zeros(4)}, r"shape \(3,\)"),
])
def test_writers_reject_bad_columns(tmp_path, columns, match):
    for writer in (write_mot, write_angles_csv):
        with pytest.raises(AnglesFileError, match=match):
            writer(tmp_path / "x", np.arange(3.0), columns)
    assert not any(tmp_path.iterdir())  # nothing written, no temp file left


def test_non_finite_time_rejected(tmp_path):
    with pytest.raises(AnglesFileError, match="finite time"):
        write_mot(tmp_path / "x.mot", [0.0, np.nan], {"a": [1.0, 2.0]})


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    path = write_mot(tmp_path / "a.mot", np.arange(3.0), {"a": np.ones(3)})
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_mot(path, np.arange(5.0), {"a": np.zeros(5)})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mot"]  # temp file removed


def test_read_csv_errors(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("frame,a\n0,1\n")
    with pytest.raises(AnglesFileError, match="must be 'time'"):
        read_angles_csv(p)
    p.write_text("time,a\n0,1,2\n")
    with pytest.raises(AnglesFileError, match="expected 2 values"):
        read_angles_csv(p)
    with pytest.raises(AnglesFileError, match="Cannot read"):
        read_angles_csv(tmp_path / "missing.csv")


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 20), st.integers(1, 4)),
              elements=st.floats(allow_infinity=False, width=64)))
def test_round_trip_property(tmp_path_factory, values):
    d = tmp_path_factory.mktemp("rt")
    time = np.arange(values.shape[0]) * 0.01
    cols = {f"c{j}": values[:, j] for j in range(values.shape[1])}
    for write, read in ((write_mot, read_mot), (write_angles_csv, read_angles_csv)):
        out = read(write(d / "f", time, cols))
        for name in cols:
            np.testing.assert_array_equal(out[1][name], cols[name])
