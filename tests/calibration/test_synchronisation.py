"""Tests of calibration.interpolation and calibration.synchronisation: time offsets of
unsynchronised cameras from a moving board, against the truth of synthetic footage.

The footage (tests/calibration/_desynchronised.py): a ring of cameras films a board whose pose
is a smooth function of time; camera c's frame k shows it at ``k / rate + offset_c``. The
offsets are recovered and the footage resampled to the common instants; the rig calibrated
from it is compared with the one calibrated from synchronised footage of the same motion.
"""

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from calibration.bundle import bundle_adjust
from calibration.interpolation import (
    ObservationResampler,
    TrackInterpolator,
    interpolate_samples,
    motion_snr,
    prediction_error,
    resample_observations,
)
from calibration.synchronisation import SynchronisationError, TimeOffsets, estimate_time_offsets
from kinematics.validation import MarkerlabError
from tests.calibration._desynchronised import (
    board_points,
    board_views,
    perturbed,
    ring_cameras,
)

RATE = 50.0
OFFSETS = np.array([0.0, 0.008, -0.012, 0.015])     # seconds; within the -15..+15 ms target
N_FRAMES = 150                                      # 3 s: the board turns once round the rig


# ---------------------------------------------------------------------------- interpolation
@pytest.mark.parametrize("uniform", [True, False])
def test_cubic_tracks_are_interpolated_exactly(uniform):
    """The slopes come from 5-sample stencils inside a track: exact for cubics."""
    rng = np.random.default_rng(0)
    t = np.arange(30) / RATE if uniform else np.cumsum(rng.uniform(0.015, 0.025, 30))
    coef = rng.normal(size=(4, 3))                        # three cubic tracks
    f = np.stack([np.polyval(c, t) for c in coef.T], axis=-1)
    q = np.linspace(t[2], t[-3], 200)                    # the interior: 5-sample stencils
    out, rate = interpolate_samples(f, t, q, derivative=True)
    truth = np.stack([np.polyval(c, q) for c in coef.T], axis=-1)
    slope = np.stack([np.polyval(np.polyder(c), q) for c in coef.T], axis=-1)
    np.testing.assert_allclose(out, truth, atol=1e-9)
    np.testing.assert_allclose(rate, slope, atol=1e-6)


def test_smooth_tracks_as_accurate_as_scipy_cubic_spline():
    """A 2 Hz sine sampled at 50 fps: the local Hermite interpolant is within a small factor
    of scipy's global not-a-knot cubic spline (the same order, O(h^4))."""
    t = np.arange(50) / RATE
    q = np.linspace(t[3], t[-4], 500)
    f = np.sin(2 * np.pi * 2.0 * t)
    ours = np.abs(interpolate_samples(f, t, q) - np.sin(2 * np.pi * 2.0 * q)).max()
    scipy = np.abs(CubicSpline(t, f)(q) - np.sin(2 * np.pi * 2.0 * q)).max()
    assert ours < 1e-4                                   # of a unit amplitude
    assert ours < 3.0 * scipy


def test_never_interpolated_across_a_gap():
    t = np.arange(20) / RATE
    f = np.arange(20.0)
    f[8] = np.nan                                        # a missed detection
    q = (np.arange(200) / 10.0) / RATE                  # every tenth of a frame
    out = interpolate_samples(f, t, q)
    k = q * RATE
    assert np.all(np.isnan(out[(k > 7 + 1e-9) & (k < 9 - 1e-9)]))
    assert np.all(np.isfinite(out[(k <= 7 + 1e-9) | ((k >= 9 - 1e-9) & (k <= 19))]))
    assert np.isnan(interpolate_samples(f, t, [-0.001, t[-1] + 0.001])).all()   # not beyond
    # bursts: two runs of 5 frames half a second apart are not bridged
    tb = np.r_[np.arange(5) / RATE, 0.5 + np.arange(5) / RATE]
    out = interpolate_samples(np.arange(10.0), tb, [0.05, 0.25, 0.45, 0.51])
    np.testing.assert_array_equal(np.isnan(out), [False, True, True, False])


def test_offset_zero_leaves_the_observations_unchanged():
    rng = np.random.default_rng(1)
    obs = rng.normal(500, 100, (3, 40, 6, 2))
    obs[rng.uniform(size=obs.shape[:3]) < 0.2] = np.nan
    out = resample_observations(obs, RATE, np.zeros(3))
    np.testing.assert_array_equal(out, obs)              # bit for bit, NaN where NaN


def test_resampling_undoes_a_known_time_offset():
    """Tracks of a smooth motion sampled at k / rate + offset, resampled to k / rate."""
    t = np.arange(60) / RATE
    motion = lambda s: np.stack([300 * np.sin(3 * s), 200 * np.cos(2 * s)], axis=-1)  # noqa: E731
    off = np.array([0.0, 0.013, -0.007])
    obs = np.stack([motion(t + o)[:, None] for o in off])          # (3, 60, 1, 2) px
    out = resample_observations(obs, RATE, off)
    seen = np.isfinite(out[..., 0])
    assert seen[:, 1:-1].all()                           # only the first or last frame is lost
    truth = np.broadcast_to(motion(t)[None, :, None], obs.shape)
    # px, against 300 px of motion: 1e-4 inside the tracks (5-sample stencils), 0.005 px at
    # their ends (shorter stencils)
    np.testing.assert_allclose(out[:, 3:-3][seen[:, 3:-3]], truth[:, 3:-3][seen[:, 3:-3]], atol=1e-4)
    np.testing.assert_allclose(out[seen], truth[seen], atol=5e-3)


def test_noise_gains_match_monte_carlo():
    """White noise of unit variance through the interpolant: the gains are the standard
    deviations of the values and rates, and `gain_rate` is the gain's derivative."""
    rng = np.random.default_rng(2)
    t = np.arange(12) / RATE
    noise = rng.normal(size=(12, 40000))
    noise[9] = np.nan                                    # a gap: one-sided stencils near it
    track = TrackInterpolator(noise, t)
    q = np.array([1.1, 3.5, 5.8, 7.3, 10.4]) / RATE
    r = track(q, derivative=True, noise=True)
    np.testing.assert_allclose(np.nanstd(r.value, axis=1), r.gain[:, 0], rtol=0.02)
    np.testing.assert_allclose(np.nanstd(r.rate, axis=1), r.rate_gain[:, 0], rtol=0.02)
    h = 1e-7
    fd = (track(q + h, noise=True).gain - track(q - h, noise=True).gain) / (2 * h)
    np.testing.assert_allclose(r.gain_rate[:, 0], fd[:, 0], rtol=1e-5, atol=1e-6)
    assert np.isfinite(r.value[4]).all()                 # 10.4 is beside the gap, not across it
    assert np.isnan(track([8.5 / RATE]).value).all()


def test_motion_snr_tells_still_tracks_from_moving_ones():
    """Velocities of still tracks are differentiated noise: their energy is what the noise
    gains predict (ratio 1); a track moving 2 px per frame at 0.2 px of noise is far above."""
    rng = np.random.default_rng(3)
    t = np.arange(100) / RATE
    still = 400.0 + rng.normal(0, 0.2, (1, 100, 50, 2))
    moving = still + (100.0 * t)[None, :, None, None]
    for obs, low, high in ((still, 0.8, 1.25), (moving, 20.0, np.inf)):
        r = ObservationResampler(obs, RATE)(np.array([0.004]), velocity=True, noise=True)
        snr = motion_snr(r.rate, r.rate_gain[..., 0], [0.2])
        assert low < snr[0] < high, snr


def test_bad_resampling_inputs_are_named():
    obs = np.zeros((2, 5, 3, 2))
    with pytest.raises(MarkerlabError, match="one finite time offset"):
        resample_observations(obs, RATE, [0.0])
    with pytest.raises(MarkerlabError, match="strictly increasing"):
        resample_observations(obs, None, [0.0, 0.0], times=[0, 1, 1, 2, 3])
    with pytest.raises(MarkerlabError, match="rate"):
        resample_observations(obs, -50.0, [0.0, 0.0])
    with pytest.raises(MarkerlabError, match="shape"):
        ObservationResampler(np.zeros((2, 5, 3)), RATE)


# ---------------------------------------------------------------------------- board offsets
@pytest.fixture(scope="module")
def board_case():
    cams = ring_cameras(np.random.default_rng(3), 4)
    obj = board_points(8, 5, 0.06)
    t = np.arange(N_FRAMES) / RATE
    img = board_views(cams, obj, t, OFFSETS, np.random.default_rng(4), period=N_FRAMES / RATE)
    sync = board_views(cams, obj, t, np.zeros(4), np.random.default_rng(4), period=N_FRAMES / RATE)
    init = [perturbed(c) for c in cams]
    return cams, obj, img, sync, init, estimate_time_offsets(img, init, obj, RATE)


def test_board_offsets_are_recovered(board_case):
    *_, result = board_case
    err = result.offsets_s - OFFSETS
    assert result.method == "board" and result.estimable.all()
    assert np.abs(err).max() < 0.5e-3                    # the target is 1 ms; 0.1 ms today
    assert np.all(np.abs(err[1:]) < 4.0 * result.stderr_s[1:])
    assert np.all(result.stderr_s[1:] < 0.3e-3)
    assert result.desynchronised == ("cam1", "cam2", "cam3")
    # the offsets explain the misfit: each camera's RMS falls to the 0.2 px noise's 0.28 px
    assert np.all(result.rms_px < 0.3)
    assert np.all(result.rms_uncorrected_px[1:] > 1.3 * result.rms_px[1:])
    assert "cam2: -12." in result.summary()


def test_corrected_footage_calibrates_as_well_as_synchronised(board_case):
    """The rig calibrated from the resampled footage against the one from synchronised
    footage of the same motion and noise: camera centres relative to camera 0, with the true
    intrinsics held (so that the difference is the timing's, not the lenses')."""
    cams, obj, img, sync, _, result = board_case

    def centre_errors(bundle):
        T0 = cams[0].T_cam_lab
        T = [e.T_cam_lab @ T0 for e in bundle.cameras[1:]]
        return np.array([1e3 * np.linalg.norm(-Ti[:3, :3].T @ Ti[:3, 3] - tr.center)
                         for Ti, tr in zip(T, cams[1:])])

    synced = centre_errors(bundle_adjust(cams, sync, obj, refine_intrinsics=False))
    corrected = bundle_adjust(cams, resample_observations(img, RATE, result), obj,
                              refine_intrinsics=False)
    assert corrected.desynchronised == ()
    assert synced.mean() < 1.0                           # mm: 0.2 px noise, true lenses
    # the resampled tracks lose a frame at each end of every track (5 % of views) and the
    # offsets are 0.1 ms off: within 25 % of synchronised, or 0.2 mm
    assert centre_errors(corrected).mean() < 1.25 * synced.mean() + 0.2


def test_standard_errors_match_the_spread_of_the_estimates():
    """Monte Carlo: 6 noise draws of the same motion (true intrinsics held, for speed): the
    estimates scatter about the truth as their standard errors say."""
    cams = ring_cameras(np.random.default_rng(5), 4)
    obj = board_points(5, 4, 0.08)
    t = np.arange(80) / RATE
    est, se = [], []
    for seed in range(6):
        img = board_views(cams, obj, t, OFFSETS, np.random.default_rng(100 + seed), noise=0.3,
                          period=1.6)
        r = estimate_time_offsets(img, cams, obj, RATE, refine_intrinsics=False)
        est.append(r.offsets_s[1:])
        se.append(r.stderr_s[1:])
    est, se = np.array(est), np.array(se)
    spread = est.std(axis=0, ddof=1)
    ratio = spread / se.mean(axis=0)
    # with 6 draws the sample standard deviation is itself uncertain by about 30 %
    assert np.all((ratio > 0.45) & (ratio < 1.9)), ratio
    assert np.all(np.abs(est.mean(axis=0) - OFFSETS[1:]) < 3 * spread / np.sqrt(6) + 1e-5)


def test_a_still_board_tells_no_offset():
    """A board held still (the recording's every frame) cannot time the cameras: each offset is
    reported as not estimable, with the board's motion, and left uncorrected."""
    cams = ring_cameras(np.random.default_rng(3), 4)
    obj = board_points(6, 4, 0.07)
    t = np.arange(40) / RATE
    for t0 in np.arange(0.0, 10.0, 0.25):               # a pose two or more cameras see
        img = board_views(cams, obj, t, OFFSETS, np.random.default_rng(6), still=(t0, t0 + 9))
        views = np.isfinite(img[..., 0]).sum(axis=-1) >= 4
        if (views.sum(axis=0) >= 2).all() and views[0].all():
            break
    cams, img = [cams[c] for c in np.flatnonzero(views.any(axis=1))], img[views.any(axis=1)]
    r = estimate_time_offsets(img, cams, obj, RATE)
    assert not r.estimable[1:].any()
    np.testing.assert_array_equal(r.correction_s, 0.0)
    assert r.desynchronised == ()
    assert len(r.notes) == len(cams) - 1
    assert all("not estimable" in n and "moved a median" in n for n in r.notes)
    assert all(f"camera {c.name!r}" in n for c, n in zip(cams[1:], r.notes))
    np.testing.assert_array_equal(resample_observations(img, RATE, r), img)


def test_a_camera_sharing_no_board_view_is_named(board_case):
    _, obj, img, _, init, _ = board_case
    img = img.copy()
    seen3 = np.flatnonzero(np.isfinite(img[3, ..., 0]).sum(axis=-1) >= 4)
    alone = seen3[: len(seen3) // 3]                     # cam3 alone in a third of its frames
    img[:3, alone] = np.nan
    img[3, np.setdiff1d(np.arange(img.shape[1]), alone)] = np.nan
    r = estimate_time_offsets(img, init, obj, RATE)
    assert r.estimable[:3].all() and not r.estimable[3]
    assert np.isnan(r.offsets_s[3]) and r.correction_s[3] == 0.0
    assert any(n.startswith("camera 'cam3'") and "overlap no moving board views" in n
               for n in r.notes)
    assert np.abs(r.offsets_s[1:3] - OFFSETS[1:3]).max() < 0.5e-3


def test_footage_in_bursts_and_offsets_beyond_a_frame():
    """A time-lapse of 5-frame bursts (each frame's nominal time given), one offset of 2.3
    frames: the bursts are resampled within themselves, never across the breaks."""
    cams = ring_cameras(np.random.default_rng(3), 4)
    obj = board_points(8, 5, 0.06)
    times = (np.arange(30)[:, None] * 0.2 + np.arange(5)[None] / RATE).ravel()
    off = np.array([0.0, 0.046, -0.012, 0.004])
    img = board_views(cams, obj, times, off, np.random.default_rng(7), period=6.0)
    r = estimate_time_offsets(img, [perturbed(c) for c in cams], obj, times=times)
    assert np.abs(r.offsets_s - off).max() < 0.5e-3
    assert r.rate == pytest.approx(RATE)


def test_epipolar_search_alone_is_within_a_quarter_frame(board_case):
    _, obj, img, _, init, _ = board_case
    r = estimate_time_offsets(img, init, obj, RATE, refine=False)
    assert np.abs(r.offsets_s - OFFSETS).max() < 0.25 / RATE


def test_prediction_error_tells_smooth_rough_and_time_lapse_tracks():
    """Smooth tracks at 50 fps predict to their noise (white noise: 1.54 x the per-coordinate
    noise, the median of a Rayleigh of scale 1.31 sigma); a camera whose exposures jitter
    predicts worse; a time-lapse (frames 0.5 s apart) cannot be predicted at all."""
    cams = ring_cameras(np.random.default_rng(3), 4)
    obj = board_points(8, 5, 0.06)
    t = np.arange(N_FRAMES) / RATE
    jitter = np.random.default_rng(9).uniform(-0.015, 0.015, N_FRAMES)
    img = board_views(cams, obj, t, np.zeros(4), np.random.default_rng(8), period=3.0)
    img[2] = board_views(cams[2:3], obj, t + jitter, [0.0], np.random.default_rng(10),
                         period=3.0)[0]
    p = prediction_error(img, RATE)
    np.testing.assert_allclose(p[[0, 1, 3]], 1.54 * 0.2, rtol=0.15)
    assert p[2] > 3 * p[[0, 1, 3]].max()
    r = estimate_time_offsets(img, cams, obj, RATE)
    # its residuals lie along the image motion: named as irregular in time, not as noisy
    assert r.along_motion[2] > 0.7
    assert [n for n in r.notes if "rougher" in n] == [
        n for n in r.notes if n.startswith("camera 'cam2'") and "irregular instants" in n]
    assert len(r.notes) == 1
    np.testing.assert_allclose(r.prediction_px, p)
    lapse = np.arange(40) * 0.5
    img = board_views(cams, obj, lapse, OFFSETS, np.random.default_rng(11), period=10.0)
    r = estimate_time_offsets(img, cams, obj, times=lapse)
    assert not r.estimable[1:].any() and np.all(r.correction_s == 0.0)
    assert sum("cannot be interpolated" in n for n in r.notes) == 3


def test_given_offsets():
    given = TimeOffsets.given(["cam0", "cam1", "cam2"], {"cam1": 0.008, "cam2": -0.012}, RATE)
    np.testing.assert_array_equal(given.correction_s, [0.0, 0.008, -0.012])
    assert given.desynchronised == ("cam1", "cam2") and given.method == "given"
    assert given.as_dict()["offsets_s"] == [0.0, 0.008, -0.012]
    with pytest.raises(SynchronisationError, match="not in the rig"):
        TimeOffsets.given(["cam0", "cam1"], {"cam7": 0.01}, RATE)


def test_bad_board_inputs_are_named(board_case):
    _, obj, img, _, init, _ = board_case
    with pytest.raises(SynchronisationError, match="one camera per row"):
        estimate_time_offsets(img, init[:3], obj, RATE)
    with pytest.raises(SynchronisationError, match="still image has no time offset"):
        estimate_time_offsets(img[:, :1], init, obj, RATE)
    with pytest.raises(MarkerlabError, match="shape"):
        estimate_time_offsets(img[0], init, obj, RATE)


def test_insignificant_offsets_are_not_corrected_and_the_dict_round_trips():
    """An estimate within 3 standard errors of 0 stays as recorded (resampling a camera in step
    would only lose its tracks' ends); warnings name the cameras out of step with their
    figures, then the notes; from_dict(as_dict()) gives the same offsets."""
    r = TimeOffsets(("cam0", "cam1", "cam2", "cam3"), [0.0, 0.00004, 0.0080, np.nan],
                    [0.0, 0.00002, 0.00003, np.nan], [True, True, True, False], "board", RATE,
                    notes=("camera 'cam3': time offset not estimable",))
    np.testing.assert_array_equal(r.correction_s, [0.0, 0.0, 0.008, 0.0])
    assert r.desynchronised == ("cam2",)
    assert r.warnings() == [
        "camera 'cam2' is out of step: its frames are exposed +8.00 +/- 0.03 ms (+0.40 frames) from "
        "'cam0''s (estimated from the calibration board's motion); its 2D tracks are resampled to the "
        "common instants", "camera 'cam3': time offset not estimable"]
    back = TimeOffsets.from_dict(r.as_dict())
    np.testing.assert_array_equal(back.offsets_s, r.offsets_s)
    np.testing.assert_array_equal(back.correction_s, r.correction_s)
    assert back.notes == r.notes and back.cameras == r.cameras and back.method == "board"
    with pytest.raises(SynchronisationError, match="as_dict"):
        TimeOffsets.from_dict({"cameras": ["a"]})
