"""Tests of capture.synchronisation: time offsets from trial markers with a calibrated rig,
against the truth of a synthetic walker filmed by unsynchronised cameras.

The footage (tests/calibration/_desynchronised.py): a ring of cameras films a treadmill
walker's 23 markers; camera c's frame k shows them at ``k / rate + offset_c``, with 0.2 px of
noise and runs of occluded frames. The offsets are estimated, the 2D tracks resampled to the
common instants and triangulated (capture.triangulate), against the true marker paths.
"""

import numpy as np
import pytest

from calibration.interpolation import resample_observations as calibration_resample
from calibration.rig import CameraRig
from capture.synchronisation import (
    SynchronisationError,
    TimeOffsets,
    estimate_offsets_from_markers,
    resample_observations,
)
from capture.triangulation import triangulate
from tests.calibration._desynchronised import marker_views, ring_cameras

RATE = 50.0
OFFSETS = np.array([0.0, 0.008, -0.012, 0.015])     # seconds; within the -15..+15 ms target
N_FRAMES = 120


def rms_mm(rig, obs, truth):
    points = triangulate(rig, obs).points
    d = np.linalg.norm(points - truth, axis=-1)
    return 1e3 * np.sqrt(np.nanmean(d ** 2))


@pytest.fixture(scope="module")
def walk():
    cams = ring_cameras(np.random.default_rng(3), 4)
    rig = CameraRig(cams)
    t = np.arange(N_FRAMES) / RATE
    obs, truth = marker_views(cams, t, OFFSETS, np.random.default_rng(1), occlusion=0.02)
    sync, _ = marker_views(cams, t, np.zeros(4), np.random.default_rng(1), occlusion=0.02)
    return rig, obs, sync, truth, estimate_offsets_from_markers(rig, obs, RATE)


def test_marker_offsets_are_recovered(walk):
    *_, result = walk
    err = result.offsets_s - OFFSETS
    assert result.method == "markers" and result.estimable.all()
    assert np.abs(err).max() < 0.1e-3                    # the target is 1 ms; 0.02 ms today
    assert np.all(np.abs(err[1:]) < 4.0 * result.stderr_s[1:])
    assert result.desynchronised == ("cam1", "cam2", "cam3")
    assert np.all(result.rms_px < 0.3)                   # 0.2 px noise per coordinate
    assert np.all(result.rms_uncorrected_px > 3 * result.rms_px)


def test_corrected_markers_triangulate_as_well_as_synchronised(walk):
    rig, obs, sync, truth, result = walk
    synced = rms_mm(rig, sync, truth)
    corrected = rms_mm(rig, resample_observations(obs, RATE, result), truth)
    uncorrected = rms_mm(rig, obs, truth)
    assert synced < 1.0                                  # mm, 0.2 px noise
    assert corrected < 1.15 * synced                     # the target: within 15 %
    assert uncorrected > 4 * synced                      # feet move up to 3 m/s: 45 mm in 15 ms


def test_resampled_tracks_keep_their_gaps(walk):
    """A marker occluded in a camera stays missing where its track has no samples around
    the common instant; nothing is invented across the gap."""
    _, obs, _, _, result = walk
    out = resample_observations(obs, RATE, result)
    seen = np.isfinite(obs[..., 0])
    k = np.arange(N_FRAMES)
    for c in range(1, 4):
        i = np.floor(k - result.offsets_s[c] * RATE).astype(int)   # samples around instant k
        inside = (i >= 0) & (i + 1 < N_FRAMES)
        around = np.zeros_like(seen[c])
        around[inside] = seen[c][i[inside]] & seen[c][i[inside] + 1]
        got = np.isfinite(out[c, ..., 0])
        assert got.sum() > 0.8 * seen[c].sum()
        assert not (got & ~around).any(), c
    np.testing.assert_array_equal(out, calibration_resample(obs, RATE, result.correction_s))


def test_a_static_trial_tells_no_offset():
    """Markers that do not move cannot time the cameras: each offset is reported as not
    estimable, with the markers' image motion, and left uncorrected."""
    cams = ring_cameras(np.random.default_rng(3), 4)
    rig = CameraRig(cams)
    t = np.arange(40) / RATE
    obs, truth = marker_views(cams, t, OFFSETS, np.random.default_rng(2), still=True)
    r = estimate_offsets_from_markers(rig, obs, RATE)
    assert not r.estimable[1:].any()
    np.testing.assert_array_equal(r.correction_s, 0.0)
    assert r.desynchronised == ()
    assert len(r.notes) == 3
    for cam, note in zip(cams[1:], r.notes):
        assert note.startswith(f"camera {cam.name!r}") and "moved a median" in note
    np.testing.assert_array_equal(resample_observations(obs, RATE, r), obs)


def test_standard_errors_match_the_spread_of_the_estimates():
    """Monte Carlo: 6 noise draws of the same walk; the estimates scatter as their standard
    errors say."""
    cams = ring_cameras(np.random.default_rng(4), 4)
    rig = CameraRig(cams)
    t = np.arange(60) / RATE
    est, se = [], []
    for seed in range(6):
        obs, _ = marker_views(cams, t, OFFSETS, np.random.default_rng(50 + seed), noise=0.5)
        r = estimate_offsets_from_markers(rig, obs, RATE)
        est.append(r.offsets_s[1:])
        se.append(r.stderr_s[1:])
    est, se = np.array(est), np.array(se)
    ratio = est.std(axis=0, ddof=1) / se.mean(axis=0)
    # with 6 draws the sample standard deviation is itself uncertain by about 30 %
    assert np.all((ratio > 0.45) & (ratio < 1.9)), ratio


def test_a_noisy_camera_weighs_as_its_noise_says():
    """One camera with 1.5 px of noise (the others 0.2 px): every offset is still recovered,
    the noisy camera's within its larger standard error, and its RMS names it."""
    cams = ring_cameras(np.random.default_rng(3), 4)
    rig = CameraRig(cams)
    t = np.arange(80) / RATE
    obs, _ = marker_views(cams, t, OFFSETS, np.random.default_rng(12))
    noisy, _ = marker_views(cams, t, OFFSETS, np.random.default_rng(13), noise=1.5)
    obs[2] = noisy[2]
    r = estimate_offsets_from_markers(rig, obs, RATE)
    err = np.abs(r.offsets_s - OFFSETS)
    assert np.all(err[1:] < 4 * r.stderr_s[1:]) and err.max() < 0.3e-3
    assert r.stderr_s[2] > 2 * max(r.stderr_s[1], r.stderr_s[3])
    assert r.rms_px[2] > 4 * np.delete(r.rms_px, 2).max()
    assert r.along_motion[2] < 0.6                       # its residuals are noise, not timing
    assert all("irregular" not in n for n in r.notes)


def test_given_offsets_correct_as_estimated_ones(walk):
    rig, obs, _, truth, result = walk
    given = TimeOffsets.given(rig.names, dict(zip(rig.names, OFFSETS)), RATE)
    corrected = rms_mm(rig, resample_observations(obs, RATE, given), truth)
    assert corrected == pytest.approx(rms_mm(rig, resample_observations(obs, RATE, result), truth),
                                      rel=0.02)


def test_bad_marker_inputs_are_named(walk):
    rig, obs, *_ = walk
    with pytest.raises(SynchronisationError, match="CameraRig"):
        estimate_offsets_from_markers(list(rig), obs, RATE)
    with pytest.raises(SynchronisationError, match="rig's 4 cameras"):
        estimate_offsets_from_markers(rig, obs[:3], RATE)
    with pytest.raises(SynchronisationError, match="still image has no time offset"):
        estimate_offsets_from_markers(rig, obs[:, :2], RATE)
    with pytest.raises(SynchronisationError, match="No point is seen"):
        lonely = np.full_like(obs, np.nan)
        lonely[0] = obs[0]
        estimate_offsets_from_markers(rig, lonely, RATE)
