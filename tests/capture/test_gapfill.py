"""Gap filling against ground truth: smooth and polynomial paths, synthetic rigid motion."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from capture.gapfill import fill_gaps, gap_runs, rigid_body_fill
from capture.trajectories import MarkerTrajectories
from kinematics.validation import MarkerlabError

RATE = 100.0


def _traj(positions, **kw):
    labels = [f"M{i}" for i in range(positions.shape[1])]
    return MarkerTrajectories(labels, RATE, positions, **kw)


# ---------------------------------------------------------------- gap runs
def test_gap_runs():
    missing = np.array([[1, 0], [1, 1], [0, 1], [1, 0], [0, 1]], bool)
    marker, start, stop = gap_runs(missing)
    assert list(zip(marker, start, stop)) == [(0, 0, 2), (0, 3, 4), (1, 1, 3), (1, 4, 5)]


# ---------------------------------------------------------------- spline fill
def test_cubic_motion_is_filled_exactly():
    # a not-a-knot cubic spline reproduces a cubic polynomial exactly
    f = np.arange(60.0)
    scale = np.array([1e-1, 1e-2, 1e-4, 1e-6])[:, None, None]  # up to ~0.2 m over 60 frames
    coeffs = np.random.default_rng(0).normal(size=(4, 2, 3)) * scale
    truth = sum(coeffs[k] * f[:, None, None] ** k for k in range(4))
    holes = truth.copy()
    holes[10:15, 0] = np.nan
    holes[30, 1] = np.nan
    holes[40:50, 1] = np.nan
    out = fill_gaps(_traj(holes), max_gap=10)
    np.testing.assert_allclose(out.positions, truth, atol=1e-9)  # rounding only (metres)
    np.testing.assert_array_equal(out.filled, np.isnan(holes[..., 0]))


def test_sine_gap_error_within_spline_bound():
    # cubic spline interpolation error is at most 5/384 h^4 max|f''''| for the largest
    # knot spacing h (Hall & Meyer 1976), here the gap's width
    amplitude, freq = 0.1, 1.5  # 10 cm at 1.5 Hz, a walking-like marker path
    t = np.arange(300) / RATE
    truth = amplitude * np.stack([np.sin(2 * np.pi * freq * t), np.cos(2 * np.pi * freq * t),
                                  np.sin(2 * np.pi * freq * t + 1.0)], axis=-1)[:, None, :]
    holes = truth.copy()
    gap = slice(100, 110)
    holes[gap] = np.nan
    out = fill_gaps(_traj(holes), max_gap=10)
    width = (10 + 1) / RATE  # from the last sample before to the first after the gap
    bound = 5 / 384 * width**4 * amplitude * (2 * np.pi * freq) ** 4
    err = np.abs(out.positions[gap] - truth[gap]).max()
    assert 0 < err < bound, (err, bound)


def test_long_and_end_gaps_stay_missing():
    rng = np.random.default_rng(1)
    p = np.cumsum(rng.normal(0, 1e-3, (80, 1, 3)), axis=0)
    p[:4] = np.nan  # start: no extrapolation
    p[20:31] = np.nan  # 11 frames > max_gap
    p[50:52] = np.nan  # filled
    p[75:] = np.nan  # end
    traj = _traj(p, residuals=np.full((80, 1), 1e-3), n_cameras=np.full((80, 1), 4))
    out = fill_gaps(traj, max_gap=10)
    expect_nan = np.zeros(80, bool)
    expect_nan[:4] = expect_nan[20:31] = expect_nan[75:] = True
    np.testing.assert_array_equal(np.isnan(out.positions[:, 0, 0]), expect_nan)
    np.testing.assert_array_equal(np.flatnonzero(out.filled[:, 0]), [50, 51])
    # measured samples are untouched, filled ones carry no residual and no camera
    measured = ~np.isnan(p[:, 0, 0])
    np.testing.assert_array_equal(out.positions[measured], p[measured])
    assert np.isnan(out.residuals[50:52, 0]).all() and (out.n_cameras[50:52, 0] == 0).all()
    assert fill_gaps(traj, max_gap=11).filled[20:31, 0].all()


def test_spline_fill_keeps_earlier_filled_mask():
    p = np.linspace(0, 1, 30)[:, None, None] * np.ones((1, 2, 3))
    p[5, 0] = np.nan
    earlier = np.zeros((30, 2), bool)
    earlier[12, 1] = True
    out = fill_gaps(_traj(p, filled=earlier))
    assert out.filled[5, 0] and out.filled[12, 1] and out.filled.sum() == 2


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 59), st.integers(1, 12)), max_size=6),
       st.integers(0, 12))
def test_fill_only_touches_short_interior_gaps(holes, max_gap):
    p = np.sin(np.arange(60) / 7.0)[:, None, None] * np.ones((1, 1, 3))
    for start, length in holes:
        p[start:start + length] = np.nan
    out = fill_gaps(_traj(p), max_gap=max_gap)
    measured = ~np.isnan(p[:, 0, 0])
    np.testing.assert_array_equal(out.positions[measured], p[measured])
    for _, s, e in zip(*gap_runs(np.isnan(p[..., 0]))):
        should = s > 0 and e < 60 and e - s <= max_gap
        assert out.filled[s:e, 0].all() == should and np.isnan(out.positions[s:e, 0, 0]).all() != should


def test_fill_gaps_bad_max_gap():
    with pytest.raises(MarkerlabError, match="max_gap"):
        fill_gaps(_traj(np.zeros((5, 1, 3))), max_gap=-1)


# ---------------------------------------------------------------- rigid-body fill
def _rigid_motion(n_frames=240, seed=0, noise=0.0):
    """A 4-marker cluster (plate ~10 cm) moving smoothly, plus its true positions."""
    rng = np.random.default_rng(seed)
    reference = rng.uniform(-0.06, 0.06, (4, 3))
    t = np.arange(n_frames) / RATE
    rotvec = np.stack([0.6 * np.sin(2 * np.pi * 0.8 * t), 0.4 * np.cos(2 * np.pi * 0.5 * t),
                       0.9 * t], axis=-1)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    origin = np.stack([1.2 * t, 0.3 * np.sin(3 * t), 0.9 + 0.05 * np.cos(5 * t)], axis=-1)
    truth = np.einsum("fij,mj->fmi", R, reference) + origin[:, None, :]
    observed = truth + rng.normal(0.0, noise, truth.shape)
    return truth, observed


LABELS = ["RTH1", "RTH2", "RTH3", "RTH4"]


def test_rigid_body_fill_exact_motion():
    truth, obs = _rigid_motion()
    obs[60:120, 0] = np.nan  # a long gap: spline fill could not bridge it
    obs[:15, 1] = np.nan  # at the start
    obs[230:, 2] = np.nan  # at the end
    obs[150, 1:] = np.nan  # only one marker seen: cannot be posed
    traj = MarkerTrajectories(LABELS, RATE, obs)
    out = rigid_body_fill(traj, LABELS)
    holes = np.isnan(obs[..., 0])
    posable = holes & ((~holes).sum(axis=1) >= 3)[:, None]
    np.testing.assert_array_equal(out.filled, posable)
    np.testing.assert_allclose(out.positions[posable], truth[posable], atol=1e-12)  # rounding
    assert np.isnan(out.positions[150, 1:]).all()
    np.testing.assert_array_equal(out.positions[~holes], obs[~holes])


def test_rigid_body_fill_with_noise():
    noise = 0.5e-3  # 0.5 mm per coordinate
    truth, obs = _rigid_motion(seed=3, noise=noise)
    obs[40:100, 3] = np.nan
    out = rigid_body_fill(MarkerTrajectories(LABELS, RATE, obs), LABELS, fill=["RTH3", "RTH4"])
    err = np.linalg.norm(out.positions[40:100, 3] - truth[40:100, 3], axis=-1)
    # a 3-marker fit over a ~10 cm cluster: error of order the marker noise, not more
    assert np.sqrt(np.mean(err**2)) < 3 * noise * np.sqrt(3)
    assert out.filled[40:100, 3].all() and out.filled.sum() == 60


def test_rigid_body_fill_given_reference_and_max_gap():
    truth, obs = _rigid_motion(seed=5)
    obs[:, 0] = np.nan  # RTH1 is only seen while RTH2 is hidden: never the whole cluster
    obs[100:150, 0] = truth[100:150, 0]
    obs[100:150, 1] = np.nan
    traj = MarkerTrajectories(LABELS, RATE, obs)
    with pytest.raises(MarkerlabError, match="No frame has all of"):
        rigid_body_fill(traj, LABELS)
    reference = truth[0] - truth[0].mean(axis=0)  # the cluster in any frame of its own
    out = rigid_body_fill(traj, LABELS, reference=reference, max_gap=95)
    # RTH1's gaps are 100 (too long) and 90 frames, RTH2's is 50
    expected = np.zeros((240, 4), bool)
    expected[150:, 0] = True
    expected[100:150, 1] = True
    np.testing.assert_array_equal(out.filled, expected)
    np.testing.assert_allclose(out.positions[expected], truth[expected], atol=1e-12)
    assert np.isnan(out.positions[:100, 0]).all()


def test_rigid_body_fill_bad_input():
    _, obs = _rigid_motion(n_frames=10)
    traj = MarkerTrajectories(LABELS, RATE, obs)
    with pytest.raises(MarkerlabError, match="at least 3 markers"):
        rigid_body_fill(traj, LABELS[:2])
    with pytest.raises(MarkerlabError, match="not in `cluster_labels`"):
        rigid_body_fill(traj, LABELS[:3], fill=["RTH4"])
    with pytest.raises(KeyError, match="RTH9"):
        rigid_body_fill(traj, ["RTH1", "RTH2", "RTH9"])
    with pytest.raises(MarkerlabError, match=r"shape \(4, 3\)"):
        rigid_body_fill(traj, LABELS, reference=np.zeros((3, 3)))


@pytest.mark.parametrize("label", ["RASI", "LKNE", "LANK", "LTOE"])
def test_spline_fill_on_real_gait(label):
    from tests.data import shared_data

    traj = MarkerTrajectories.from_c3d(shared_data("plugingait_btk") / "PiG_Motion-FlatFoot-Full.c3d")
    truth = traj.positions.copy()
    i = traj.index(label)
    holes = truth.copy()
    holes[150:155, i] = np.nan  # 50 ms hidden mid-stride
    out = fill_gaps(MarkerTrajectories(traj.labels, traj.rate, holes), max_gap=10)
    err = np.abs(out.positions[150:155, i] - truth[150:155, i]).max()
    assert err < 2e-3  # 2 mm: what labs accept from a short spline fill
    assert out.filled.sum() == 5


def test_rigid_body_fill_rejects_frames_that_do_not_fit():
    truth, obs = _rigid_motion(seed=7, n_frames=60)
    obs = np.concatenate([obs, truth[:, :1] + [0.0, 0.0, 0.05]], axis=1)  # a fifth, rigid marker
    labels = LABELS + ["RTH5"]
    obs[20:30, 4] = np.nan
    obs[25, 1] += 0.02  # a marker knocked by 2 cm in one frame
    traj = MarkerTrajectories(labels, RATE, obs)
    out = rigid_body_fill(traj, labels, max_rms=2e-3)
    filled = np.flatnonzero(out.filled[:, 4])
    np.testing.assert_array_equal(filled, [f for f in range(20, 30) if f != 25])
    assert rigid_body_fill(traj, labels).filled[25, 4]  # without the check it is filled


def test_rigid_body_fill_on_real_probe():
    # kineticstoolkit's six-marker probe is a rigid body: hide Probe1 in every other frame
    # and rebuild it from Probe2-6, with the geometry estimated from the frames left
    from tests.data import shared_data

    path = shared_data("kineticstoolkit_racing") / "kinematics_racing_probing_medial_epicondyle_R.c3d"
    traj = MarkerTrajectories.from_c3d(path)
    probe = [f"Probe{i}" for i in range(1, 7)]
    i = traj.index("Probe1")
    assert not traj.select(probe).missing.any()
    hidden = np.arange(0, traj.n_frames, 2)
    holes = traj.positions.copy()
    holes[hidden, i] = np.nan
    out = rigid_body_fill(MarkerTrajectories(traj.labels, traj.rate, holes), probe, fill=["Probe1"])
    err = np.linalg.norm(out.positions[hidden, i] - traj.positions[hidden, i], axis=-1)
    np.testing.assert_array_equal(np.flatnonzero(out.filled[:, i]), hidden)
    # 0.5 mm: the probe's markers are measured to about 0.05 mm (their distances vary that much)
    assert err.max() < 0.5e-3 and np.sqrt(np.mean(err**2)) < 0.2e-3
