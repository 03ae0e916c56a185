"""angles.mot in OpenSim itself: its two readers (``Storage``, ``TimeSeriesTable``) get every row,
every value and every NaN of a file written by :func:`kinematics.io.write_mot`, and
:func:`kinematics.io.read_mot` reads a file OpenSim wrote.

Needs the ``opensim`` package (the test extra installs it); skipped, saying so, without it.
"""

import numpy as np
import pytest

from kinematics.io import read_mot, write_mot

osim = pytest.importorskip("opensim", reason="the opensim package (test extra) is not installed")
osim.Logger.setLevelString("error")  # OpenSim logs every file it reads at info level
osim.Logger.removeFileSink()  # no opensim.log in the working folder


def _angles(n=100, rate=50.0, seed=0):
    """A gait-like table in degrees with a gap at the start of one side (as a late-seen marker
    leaves) and a single missing sample elsewhere: (time (n,), {name: (n,)})."""
    rng = np.random.default_rng(seed)
    time = np.arange(n) / rate
    names = [f"{joint}_{side}_{angle}" for joint in ("hip", "knee", "ankle") for side in "rl"
             for angle in ("flexion", "adduction", "internal_rotation")]
    cols = {name: 30.0 * np.sin(2 * np.pi * time / 1.1 + rng.uniform(0, 6)) + rng.normal(0, 1e-3, n)
            for name in names}
    for name in names[-3:]:
        cols[name][:13] = np.nan  # ankle_l unseen in the first 13 frames
    cols["knee_r_flexion"][n // 2] = np.nan
    return time, cols


def _storage_table(path):
    """Every column of OpenSim's ``Storage`` reading of `path`: (n_rows, {label: (n_rows,)})."""
    storage = osim.Storage(str(path))
    labels = storage.getColumnLabels()
    out = {}
    for k in range(1, labels.getSize()):  # label 0 is time
        column = osim.ArrayDouble()
        storage.getDataColumn(labels.get(k), column)
        out[labels.get(k)] = np.array([column.get(i) for i in range(column.getSize())])
    times = osim.ArrayDouble()
    storage.getTimeColumn(times)
    out["time"] = np.array([times.get(i) for i in range(times.getSize())])
    return storage.getSize(), out, storage.isInDegrees()


def test_storage_reads_every_row_and_nan(tmp_path):
    time, cols = _angles()
    path = write_mot(tmp_path / "angles.mot", time, cols)
    n_rows, table, in_degrees = _storage_table(path)
    assert n_rows == len(time)  # the legacy version=1 header gave 1 row of 100 here
    assert in_degrees
    np.testing.assert_array_equal(table["time"], time)
    for name, values in cols.items():
        # repr() text parsed by C++: exact doubles; NaN exactly where written
        np.testing.assert_array_equal(table[name], values, err_msg=name)
    assert sum(int(np.isnan(v).sum()) for v in cols.values()) == 3 * 13 + 1


def test_time_series_table_reads_every_row_and_nan(tmp_path):
    time, cols = _angles(seed=1)
    path = write_mot(tmp_path / "angles.mot", time, cols, name="walking")
    table = osim.TimeSeriesTable(str(path))
    assert table.getNumRows() == len(time)
    assert list(table.getColumnLabels()) == list(cols)
    assert table.getTableMetaDataAsString("inDegrees") == "yes"
    np.testing.assert_array_equal(np.asarray(table.getIndependentColumn()), time)
    for name, values in cols.items():
        np.testing.assert_array_equal(table.getDependentColumn(name).to_numpy(), values, err_msg=name)


def test_radians_flag_reaches_opensim(tmp_path):
    time, cols = _angles(n=20, seed=2)
    path = write_mot(tmp_path / "rad.mot", time, {k: np.deg2rad(v) for k, v in cols.items()},
                     in_degrees=False)
    n_rows, _, in_degrees = _storage_table(path)
    assert n_rows == 20 and not in_degrees


def test_read_mot_reads_what_opensim_writes(tmp_path):
    time, cols = _angles(n=40, seed=3)
    table = osim.TimeSeriesTable()
    table.setColumnLabels(list(cols))
    data = np.column_stack(list(cols.values()))
    for t, row in zip(time, data):
        table.appendRow(float(t), osim.RowVector(row.tolist()))
    table.addTableMetaDataString("inDegrees", "yes")
    path = tmp_path / "opensim.mot"
    osim.STOFileAdapter.write(table, str(path))
    t2, c2, header = read_mot(path)
    np.testing.assert_allclose(t2, time, rtol=0, atol=1e-12)
    assert list(c2) == list(cols)
    for name, values in cols.items():
        # OpenSim writes a fixed number of significant digits (not every bit)
        np.testing.assert_allclose(c2[name], values, rtol=1e-6, atol=1e-9, err_msg=name)
    assert header["inDegrees"] == "yes" and header["version"] == "3"
