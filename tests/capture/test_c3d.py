"""C3D reading and writing of MarkerTrajectories, against ezc3d read directly,
the independent `c3d` package, and real Vicon / kineticstoolkit files."""

import warnings
from dataclasses import replace

import ezc3d
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.trajectories import MarkerTrajectories, PointQuantity, TrajectoryFileError
from kinematics.validation import MarkerlabError, ShapeError
from tests.data import SHARED_DATA, shared_data

REAL_FILES = sorted(
    p.relative_to(SHARED_DATA).as_posix()
    for folder in ("plugingait_cadop", "plugingait_btk", "kineticstoolkit_racing")
    for p in (SHARED_DATA / folder).glob("*.c3d")
)
UNIT_TO_M = {"mm": 1e-3, "m": 1.0}


def _real(name):
    folder, file = name.split("/")
    return shared_data(folder) / file


def _raw(path):
    """Labels, rate, units, type-group members and (n_frames, n_points, 3) data read by ezc3d."""
    c = ezc3d.c3d(str(path))
    point = c["parameters"]["POINT"]
    labels = list(point["LABELS"]["value"])
    k = 2
    while f"LABELS{k}" in point:
        labels += list(point[f"LABELS{k}"]["value"])
        k += 1
    non_positional = set()
    for kind in ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS"):
        if kind in point:
            non_positional |= set(point[kind]["value"])
    xyz = np.transpose(c["data"]["points"][:3], (2, 1, 0))
    residual = c["data"]["meta_points"]["residuals"][0].T
    return dict(labels=labels, rate=float(point["RATE"]["value"][0]),
                units=point["UNITS"]["value"][0], quantities=non_positional, xyz=xyz,
                residual=residual, first_frame=c["header"]["points"]["first_frame"])


@pytest.mark.skipif(not REAL_FILES, reason="no shared C3D data")
@pytest.mark.parametrize("name", REAL_FILES)
def test_real_file_matches_ezc3d(name):
    path = _real(name)
    raw = _raw(path)
    traj = MarkerTrajectories.from_c3d(path)
    markers = [lab for lab in raw["labels"] if lab not in raw["quantities"]]
    assert list(traj.labels) == markers
    assert sorted(traj.quantities) == sorted(raw["quantities"] & set(raw["labels"]))
    assert traj.rate == pytest.approx(raw["rate"], rel=1e-12)
    assert traj.n_frames == raw["xyz"].shape[0]
    assert traj.first_frame == raw["first_frame"] + 1  # ezc3d counts from 0, C3D from 1
    scale = UNIT_TO_M[raw["units"]]
    # every marker value equals ezc3d's reading converted to metres (exact: one multiplication)
    cols = [raw["labels"].index(lab) for lab in traj.labels]
    expected = raw["xyz"][:, cols] * scale
    invalid = (raw["residual"][:, cols] < 0) | np.isnan(expected).any(axis=-1)
    expected[invalid] = np.nan
    np.testing.assert_array_equal(traj.positions, expected)
    # one value spelled out: the first valid sample of the first marker seen at all
    frame, marker = np.argwhere(~invalid)[0]
    label = traj.labels[marker]
    assert traj[label][frame, 2] == raw["xyz"][frame, raw["labels"].index(label), 2] * scale
    for q_name, q in traj.quantities.items():
        j = raw["labels"].index(q_name)
        valid = raw["residual"][:, j] >= 0
        np.testing.assert_array_equal(q.values[valid], raw["xyz"][valid, j])  # never scaled
        assert np.isnan(q.values[~valid]).all()


def test_vicon_quantities_keep_kind_and_unit():
    traj = MarkerTrajectories.from_c3d(shared_data("plugingait_cadop") / "Movement_trial.c3d")
    assert traj.rate == 120.0 and traj.n_frames == 323 and traj.first_frame == 695
    knee = traj.quantities["LKneeAngles"]
    assert (knee.kind, knee.unit) == ("ANGLES", "deg")
    assert (traj.quantities["LKneeMoment"].kind, traj.quantities["LKneeMoment"].unit) == ("MOMENTS", "Nmm")
    assert traj.quantities["LHipPower"].unit == "W"
    assert traj.quantities["LGroundReactionForce"].unit == "N"
    # segment-frame virtual points and modelled markers are positions: they stay markers
    for lab in ("PELO", "PELA", "PELL", "PELP", "LFEO", "CentreOfMass"):
        assert lab in traj.labels
    # PELA is fixed in the pelvis frame: its distance to PELO is the same in every frame
    d = np.linalg.norm(traj["PELA"] - traj["PELO"], axis=-1)
    d = d[np.isfinite(d)]
    assert d.size > 300 and 0.05 < d.mean() < 0.5  # a segment-sized axis, in metres
    np.testing.assert_allclose(d, d.mean(), atol=1e-5)  # 0.01 mm: float32 mm storage
    assert not knee.values.flags.writeable
    with pytest.raises(TypeError):
        traj.quantities["x"] = knee


def test_gap_in_real_static_is_nan():
    traj = MarkerTrajectories.from_c3d(shared_data("plugingait_btk") / "PiG_Calibration-FlatFoot-Hole.c3d")
    gap = np.flatnonzero(np.isnan(traj["RASI"]).any(axis=1))
    assert gap.size == 9  # README: RASI missing for 9 frames
    np.testing.assert_array_equal(gap, np.arange(gap[0], gap[0] + 9))
    # this Vicon file stores residual 0 (C3D's "computed") for every valid sample: no residuals
    assert traj.residuals is None and traj.filled is None and traj.n_cameras is None


@pytest.mark.skipif(not REAL_FILES, reason="no shared C3D data")
@pytest.mark.parametrize("name", [n for n in REAL_FILES if "Motion-FlatFoot-Full" in n
                                  or "Movement_trial" in n or "racing_full" in n])
def test_real_file_round_trip(name, tmp_path):
    traj = MarkerTrajectories.from_c3d(_real(name))
    out = traj.to_c3d(tmp_path / "copy.c3d")
    back = MarkerTrajectories.from_c3d(out)
    _assert_same(back, traj)
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def _assert_same(back, traj, *, residuals=False):
    assert back.labels == traj.labels
    assert back.rate == pytest.approx(traj.rate, rel=1e-7)  # RATE is stored as float32
    assert back.first_frame == traj.first_frame
    np.testing.assert_array_equal(np.isnan(back.positions), np.isnan(traj.positions))
    # C3D stores float32 millimetres: relative precision 2**-24
    np.testing.assert_allclose(back.positions, traj.positions, rtol=2**-23, atol=1e-12)
    assert list(back.quantities) == list(traj.quantities)
    for name, q in traj.quantities.items():
        b = back.quantities[name]
        assert (b.kind, b.unit) == (q.kind, q.unit)
        np.testing.assert_array_equal(b.values, q.values.astype(np.float32))


def _synthetic(n_frames=40, n_markers=5, seed=0):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-2.0, 2.0, (n_frames, n_markers, 3))
    positions[rng.random((n_frames, n_markers)) < 0.1] = np.nan
    labels = [f"M{i:03d}" for i in range(n_markers)]
    return MarkerTrajectories(labels, 150.0, positions, first_frame=17)


def test_synthetic_round_trip(tmp_path):
    traj = _synthetic()
    angles = np.random.default_rng(1).normal(0, 30, (traj.n_frames, 3))
    angles[3] = np.nan
    traj = MarkerTrajectories(traj.labels, traj.rate, traj.positions, first_frame=traj.first_frame,
                              quantities={"RKneeAngles": PointQuantity("ANGLES", "deg", angles)})
    back = MarkerTrajectories.from_c3d(traj.to_c3d(tmp_path / "t.c3d"))
    _assert_same(back, traj)
    assert np.isnan(back.quantities["RKneeAngles"].values[3]).all()


def test_more_than_255_markers_round_trip(tmp_path):
    traj = _synthetic(n_frames=12, n_markers=600)
    path = traj.to_c3d(tmp_path / "many.c3d")
    point = ezc3d.c3d(str(path))["parameters"]["POINT"]
    assert len(point["LABELS"]["value"]) == 255
    assert len(point["LABELS2"]["value"]) == 255
    assert len(point["LABELS3"]["value"]) == 90
    _assert_same(MarkerTrajectories.from_c3d(path), traj)


def test_written_file_reads_in_independent_c3d_package(tmp_path):
    c3d = pytest.importorskip("c3d")
    traj = _synthetic(n_frames=30, n_markers=7)
    path = traj.to_c3d(tmp_path / "t.c3d")
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        reader = c3d.Reader(handle)
        labels = [lab.strip() for lab in reader.point_labels]
        rate = reader.point_rate
        first = reader.first_frame
        frames = [(n, p.copy()) for n, p, _ in reader.read_frames()]
    assert labels == list(traj.labels)
    assert rate == pytest.approx(traj.rate)
    assert first == traj.first_frame
    numbers = [n for n, _ in frames]
    assert numbers == list(range(traj.first_frame, traj.first_frame + traj.n_frames))
    points = np.stack([p for _, p in frames]).astype(np.float64)  # (n_frames, n_markers, 5): x y z residual cameras
    invalid = points[..., 3] < 0
    np.testing.assert_array_equal(invalid, np.isnan(traj.positions[..., 0]))
    np.testing.assert_allclose(points[~invalid][:, :3] * 1e-3, traj.positions[~invalid],
                               rtol=2**-23, atol=1e-12)  # float32 millimetres


def test_unit_conversion_from_metre_file(tmp_path):
    # a file in metres (as kineticstoolkit writes) is read in metres, written back in mm
    path = shared_data("kineticstoolkit_racing") / "kinematics_racing_static.c3d"
    raw = _raw(path)
    assert raw["units"] == "m"
    traj = MarkerTrajectories.from_c3d(path)
    out = traj.to_c3d(tmp_path / "mm.c3d")
    assert _raw(out)["units"] == "mm"
    np.testing.assert_allclose(_raw(out)["xyz"][:, :3], raw["xyz"][:, :3] * 1e3, rtol=2**-23)


def test_read_errors_name_the_file(tmp_path):
    with pytest.raises(TrajectoryFileError, match="nothere.c3d: no such file"):
        MarkerTrajectories.from_c3d(tmp_path / "nothere.c3d")
    bad = tmp_path / "bad.c3d"
    bad.write_text("not a c3d file at all\n" * 50)
    with pytest.raises(TrajectoryFileError, match="bad.c3d"):
        MarkerTrajectories.from_c3d(bad)


def test_write_errors(tmp_path):
    traj = _synthetic()
    with pytest.raises(MarkerlabError, match=r"\.c3d"):
        traj.to_c3d(tmp_path / "t.trc")
    with pytest.raises(MarkerlabError, match="start at 1"):
        replace(traj, first_frame=0).to_c3d(tmp_path / "t.c3d")
    with pytest.raises(MarkerlabError, match="at least one frame"):
        traj.frames(0, 0).to_c3d(tmp_path / "t.c3d")
    assert list(tmp_path.iterdir()) == []


def _with_metadata(seed=4, n_frames=25, n_markers=4):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-1.0, 1.0, (n_frames, n_markers, 3))
    positions[rng.random((n_frames, n_markers)) < 0.1] = np.nan
    residuals = rng.uniform(1e-5, 2.5e-3, (n_frames, n_markers))  # 0.01 .. 2.5 mm
    masks = _camera_masks(rng, (n_frames, n_markers))
    filled = rng.random((n_frames, n_markers)) < 0.1
    return MarkerTrajectories([f"T{i}" for i in range(n_markers)], 120.0, positions,
                              residuals=residuals, n_cameras=_bit_count(masks), camera_masks=masks,
                              filled=filled)


def _camera_masks(rng, shape):
    """Random sets of at least 2 of 7 cameras, as C3D bit masks (bit k = camera k)."""
    masks = rng.integers(0, 128, shape)
    few = _bit_count(masks) < 2
    masks[few] |= 0b11 << rng.integers(0, 6, few.sum())  # two neighbouring cameras added
    return masks


def _bit_count(masks):
    return sum((np.asarray(masks) >> k) & 1 for k in range(7))


def test_residuals_cameras_and_filled_round_trip(tmp_path):
    traj = _with_metadata()
    back = MarkerTrajectories.from_c3d(traj.to_c3d(tmp_path / "r.c3d"))
    _assert_same(back, traj)
    valid = ~traj.missing
    np.testing.assert_array_equal(back.filled, traj.filled & valid)
    np.testing.assert_array_equal(back.n_cameras, np.where(valid, traj.n_cameras, 0))
    np.testing.assert_array_equal(back.camera_masks, np.where(valid, traj.camera_masks, 0))
    measured = valid & ~traj.filled
    # residuals are stored in 0.01 mm steps (POINT:SCALE -0.01), at least one step when measured
    np.testing.assert_allclose(back.residuals[measured], traj.residuals[measured], atol=5e-6 + 1e-12)
    assert np.isnan(back.residuals[~valid]).all()


def test_large_residuals_choose_a_coarser_scale(tmp_path):
    traj = _with_metadata(n_frames=5)
    big = replace(traj, residuals=traj.residuals * 8.0, filled=None)  # up to 20 mm
    back = MarkerTrajectories.from_c3d(big.to_c3d(tmp_path / "big.c3d"))
    point = ezc3d.c3d(str(tmp_path / "big.c3d"))["parameters"]["POINT"]
    assert point["SCALE"]["value"][0] == pytest.approx(-0.1)
    valid = ~big.missing
    np.testing.assert_allclose(back.residuals[valid], big.residuals[valid], atol=5e-5 + 1e-12)


def test_c3d_package_reads_our_residuals_and_cameras(tmp_path):
    c3d = pytest.importorskip("c3d")
    traj = replace(_with_metadata(n_frames=10), filled=None)
    path = traj.to_c3d(tmp_path / "r.c3d")
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = c3d.Reader(handle)  # checks the header scale against POINT:SCALE
        points = np.stack([p.copy() for _, p, _ in reader.read_frames()]).astype(np.float64)
    valid = ~traj.missing
    np.testing.assert_allclose(points[..., 3][valid] * 1e-3, traj.residuals[valid], atol=5e-6 + 1e-12)
    bits = points[..., 4][valid].astype(int)
    np.testing.assert_array_equal(bits, traj.camera_masks[valid])


def test_reads_residuals_written_by_c3d_package(tmp_path):
    c3d = pytest.importorskip("c3d")
    writer = c3d.Writer(point_rate=50.0, analog_rate=0.0, point_scale=-0.01)
    writer.set_point_labels(["A", "B"])
    frames = []
    for i in range(4):
        points = np.zeros((2, 5), np.float32)
        points[:, :3] = [[100.0, 200.0, 300.0], [1.0, 2.0, 3.0]]
        points[:, 3] = [0.5, 2.0]  # residuals, mm
        points[:, 4] = [0b101, 0b1000001]  # cameras 1+3, 1+7
        if i == 2:
            points[1, 3] = -1.0
        frames.append((points, np.zeros((0, 0), np.float32)))
    writer.add_frames(frames)
    path = tmp_path / "w.c3d"
    with open(path, "wb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        writer.write(handle)
    traj = MarkerTrajectories.from_c3d(path)
    np.testing.assert_allclose(traj["A"], np.tile([0.1, 0.2, 0.3], (4, 1)), rtol=1e-7)
    assert np.isnan(traj["B"][2]).all() and np.isfinite(traj["B"][[0, 1, 3]]).all()
    np.testing.assert_allclose(traj.residuals[:, 0], 5e-4, rtol=1e-6)
    np.testing.assert_allclose(traj.residuals[[0, 1, 3], 1], 2e-3, rtol=1e-6)
    np.testing.assert_array_equal(traj.camera_masks[:, 0], 0b101)
    np.testing.assert_array_equal(traj.n_cameras[:, 0], 2)
    np.testing.assert_array_equal(traj.camera_masks[:, 1], [65, 65, 0, 65])


def _params_equal(a, b):
    same_type = a["type"] == b["type"] or {a["type"], b["type"]} == {1, 2}  # ezc3d writes BYTE as INT
    va, vb = a["value"], b["value"]
    if isinstance(va, tuple) or isinstance(vb, tuple):
        return same_type and tuple(va) == tuple(vb)
    return same_type and np.array_equal(np.asarray(va), np.asarray(vb))


def test_vicon_file_rewritten_loses_nothing(tmp_path):
    path = shared_data("plugingait_cadop") / "Movement_trial.c3d"
    traj = MarkerTrajectories.from_c3d(path)
    extras = traj.c3d_extras
    assert extras.parameter("PROCESSING", "LLegLength")[0] == 877.0  # README: leg length L877 mm
    assert extras.parameter("PROCESSING", "Bodymass")[0] == pytest.approx(85.0)
    assert extras.analogs.shape == (323 * 9, 69)  # 1080 Hz analog = 9 samples per 120 Hz frame
    out = traj.to_c3d(tmp_path / "again.c3d")
    back = MarkerTrajectories.from_c3d(out)
    _assert_same(back, traj)
    np.testing.assert_array_equal(back.c3d_extras.analogs, extras.analogs)
    assert set(back.c3d_extras.parameters) == set(extras.parameters)  # group order is free
    for group, params in extras.parameters.items():
        assert set(back.c3d_extras.parameters[group]) == set(params)
        for name, param in params.items():
            if name != "__METADATA__":
                assert _params_equal(param, back.c3d_extras.parameters[group][name]), (group, name)
    # the POINT group has exactly the parameters the original has
    original = set(ezc3d.c3d(str(path))["parameters"]["POINT"])
    assert set(ezc3d.c3d(str(out))["parameters"]["POINT"]) == original


def test_slicing_keeps_analogs_in_step(tmp_path):
    traj = MarkerTrajectories.from_c3d(shared_data("plugingait_btk") / "PiG_Motion-FlatFoot-Full.c3d")
    assert traj.c3d_extras.samples_per_frame == 10  # 1000 Hz analog, 100 Hz points
    with pytest.raises(ShapeError, match="slice with frames"):
        replace(traj, positions=traj.positions[::3], quantities={})
    part = traj.frames(20, 50).select(["LASI", "RASI"])
    np.testing.assert_array_equal(part.c3d_extras.analogs, traj.c3d_extras.analogs[200:500])
    back = MarkerTrajectories.from_c3d(part.to_c3d(tmp_path / "part.c3d"))
    _assert_same(back, part)
    np.testing.assert_array_equal(back.c3d_extras.analogs, part.c3d_extras.analogs)


def test_repeated_labels_are_renamed_with_a_warning(tmp_path):
    traj = _synthetic(n_frames=5, n_markers=3)
    path = traj.to_c3d(tmp_path / "dup.c3d")
    c = ezc3d.c3d(str(path))
    c["parameters"]["POINT"]["LABELS"]["value"] = ["A", "A", "B"]
    c.write(str(tmp_path / "dup2.c3d"))
    with pytest.warns(UserWarning, match=r"repeated POINT labels renamed: A -> A_2"):
        back = MarkerTrajectories.from_c3d(tmp_path / "dup2.c3d")
    assert back.labels == ("A", "A_2", "B")


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 30), st.integers(1, 6), st.integers(1, 500), st.integers(0, 2**32 - 1))
def test_c3d_round_trip_property(tmp_path_factory, n_frames, n_markers, first_frame, seed):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-5.0, 5.0, (n_frames, n_markers, 3))  # a 10 m volume
    positions[rng.random((n_frames, n_markers)) < 0.3] = np.nan
    traj = MarkerTrajectories([f"P{i}" for i in range(n_markers)], float(rng.uniform(10, 2000)),
                              positions, residuals=rng.uniform(1e-5, 2e-3, (n_frames, n_markers)),
                              camera_masks=rng.integers(0, 128, (n_frames, n_markers)),
                              first_frame=first_frame)
    path = tmp_path_factory.mktemp("c3d") / "p.c3d"
    back = MarkerTrajectories.from_c3d(traj.to_c3d(path))
    _assert_same(back, traj)
    valid = ~traj.missing
    if valid.any():
        np.testing.assert_allclose(back.residuals[valid], traj.residuals[valid], atol=5e-6 + 1e-12)
    else:  # nothing valid: the file carries no residual
        assert back.residuals is None
    expected_masks = np.where(valid, traj.camera_masks, 0)
    if expected_masks.any():
        np.testing.assert_array_equal(back.camera_masks, expected_masks)
        np.testing.assert_array_equal(back.n_cameras, _bit_count(expected_masks))
    else:
        assert back.n_cameras is None and back.camera_masks is None


def test_c3d_package_reads_the_same_analogs_after_rewrite(tmp_path):
    c3d = pytest.importorskip("c3d")
    original = shared_data("plugingait_btk") / "PiG_Motion-FlatFoot-Full.c3d"
    rewritten = MarkerTrajectories.from_c3d(original).to_c3d(tmp_path / "again.c3d")

    def analogs(path):
        with open(path, "rb") as handle, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = c3d.Reader(handle)
            data = np.concatenate([a for _, _, a in reader.read_frames()], axis=1)
            return data, reader.analog_rate, [lab.strip() for lab in reader.analog_labels]

    (a, rate_a, labels_a), (b, rate_b, labels_b) = analogs(original), analogs(rewritten)
    assert (rate_b, labels_b) == (rate_a, labels_a) and a.shape == (38, 3150)
    np.testing.assert_array_equal(b, a)  # force-plate channels kept bit for bit
