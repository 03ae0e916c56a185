"""Zero-lag Butterworth low-pass against its analytic magnitude response, and gap handling."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.filtering import lowpass, min_run_length
from capture.trajectories import MarkerTrajectories
from kinematics.validation import MarkerlabError

RATE = 100.0


def _sine(freq, n_frames=2000, amplitude=0.05):
    t = np.arange(n_frames) / RATE
    wave = amplitude * np.sin(2 * np.pi * freq * t)
    p = np.stack([wave, 0.5 * wave, -wave], axis=-1)[:, None, :] + np.array([0.3, 0.1, 1.0])
    return MarkerTrajectories(["TOE"], RATE, p)


def _gain(traj, out):
    mid = slice(500, -500)  # steady state, far from the ends
    x = traj.positions[mid, 0, 0] - traj.positions[:, 0, 0].mean()
    y = out.positions[mid, 0, 0] - traj.positions[:, 0, 0].mean()
    return float(np.sqrt(np.mean(y**2) / np.mean(x**2)))


def _butterworth_gain(freq, design, per_pass):
    """Analytic magnitude of the forward-backward bilinear Butterworth: |H|^2."""
    ratio = math.tan(math.pi * freq / RATE) / math.tan(math.pi * design / RATE)
    return 1.0 / (1.0 + ratio ** (2 * per_pass))


def test_cutoff_is_minus_3_db_of_the_zero_lag_filter():
    traj = _sine(6.0)
    assert _gain(traj, lowpass(traj, cutoff=6.0)) == pytest.approx(1 / math.sqrt(2), abs=2e-3)
    # without the correction the double pass is -6 dB at the design frequency
    assert _gain(traj, lowpass(traj, cutoff=6.0, correct_cutoff=False)) == pytest.approx(0.5, abs=2e-3)


def test_sine_below_cutoff_passes():
    traj = _sine(1.0)
    out = lowpass(traj, cutoff=6.0)
    assert _gain(traj, out) == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(out.positions[200:-200], traj.positions[200:-200], atol=1e-4)  # 0.1 mm
    # zero lag: no phase shift, so the filtered peak is where the input's is
    assert np.argmax(out.positions[300:400, 0, 0]) == np.argmax(traj.positions[300:400, 0, 0])


@pytest.mark.parametrize(("freq", "order"), [(12.0, 4), (20.0, 4), (12.0, 8), (15.0, 2)])
def test_sine_above_cutoff_attenuated_as_butterworth(freq, order):
    traj = _sine(freq)
    out = lowpass(traj, cutoff=6.0, order=order)
    per_pass = order // 2
    # per-pass design frequency that puts -3 dB of the double pass at 6 Hz
    design = math.atan(math.tan(math.pi * 6.0 / RATE) / (math.sqrt(2) - 1) ** (1 / order)) * RATE / math.pi
    expected = _butterworth_gain(freq, design, per_pass)
    assert _gain(traj, out) == pytest.approx(expected, abs=2e-3)
    assert expected < 0.5  # really attenuated
    # a steeper filter attenuates more
    if order == 4:
        assert _gain(traj, lowpass(traj, cutoff=6.0, order=8)) < _gain(traj, out)


def test_gaps_stay_nan_and_runs_are_independent():
    rng = np.random.default_rng(0)
    p = np.cumsum(rng.normal(0, 1e-3, (300, 2, 3)), axis=0)
    p[100:110, 0] = np.nan
    p[200:205, 0] = np.nan  # leaves a run 205..299 and 110..199
    p[50:53, 1] = np.nan  # with the next gap, leaves a run 53..57 of 5 samples: too short
    p[58:60, 1] = np.nan
    traj = MarkerTrajectories(["A", "B"], RATE, p)
    out = lowpass(traj)
    np.testing.assert_array_equal(np.isnan(out.positions), np.isnan(p))
    # a run too short to filter is returned unchanged
    assert 5 < min_run_length(4)
    np.testing.assert_array_equal(out.positions[53:58, 1], p[53:58, 1])
    # changing the data on one side of a gap leaves the other side's output untouched
    q = p.copy()
    q[110:200, 0] += rng.normal(0, 5e-3, (90, 3))
    out2 = lowpass(MarkerTrajectories(["A", "B"], RATE, q))
    np.testing.assert_array_equal(out2.positions[:100, 0], out.positions[:100, 0])
    np.testing.assert_array_equal(out2.positions[205:, 0], out.positions[205:, 0])
    assert not np.allclose(out2.positions[110:200, 0], out.positions[110:200, 0])
    # marker B's long runs are filtered (changed), marker A does not affect B
    np.testing.assert_array_equal(out2.positions[:, 1], out.positions[:, 1])
    assert np.abs(out.positions[100:, 1] - p[100:, 1]).max() > 0


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 280), st.integers(1, 20))
def test_complete_marker_filtered_the_same_alone_or_with_gappy_ones(start, length):
    rng = np.random.default_rng(start)
    p = np.cumsum(rng.normal(0, 1e-3, (300, 2, 3)), axis=0)
    p[start:start + length, 1] = np.nan
    both = lowpass(MarkerTrajectories(["A", "B"], RATE, p))
    alone = lowpass(MarkerTrajectories(["A"], RATE, p[:, :1]))
    np.testing.assert_array_equal(both.positions[:, 0], alone.positions[:, 0])
    np.testing.assert_array_equal(np.isnan(both.positions), np.isnan(p))


def test_metadata_kept():
    traj = _sine(2.0, n_frames=50)
    traj = MarkerTrajectories(traj.labels, RATE, traj.positions, residuals=np.full((50, 1), 1e-3),
                              filled=np.zeros((50, 1), bool), first_frame=9)
    out = lowpass(traj)
    assert out.first_frame == 9 and out.labels == traj.labels
    np.testing.assert_array_equal(out.residuals, traj.residuals)
    np.testing.assert_array_equal(out.filled, traj.filled)


def test_bad_parameters():
    traj = _sine(1.0, n_frames=50)
    with pytest.raises(MarkerlabError, match="even integer"):
        lowpass(traj, order=3)
    with pytest.raises(MarkerlabError, match=r"0 < cutoff < 50 Hz"):
        lowpass(traj, cutoff=60.0)
    with pytest.raises(MarkerlabError, match="cutoff"):
        lowpass(traj, cutoff=0.0)
