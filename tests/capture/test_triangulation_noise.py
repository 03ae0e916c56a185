"""Per-camera pixel noise in capture.triangulate: weights, covariance, and its estimate."""

import dataclasses
import warnings

import numpy as np
import pytest

from calibration.rig import CameraRig
from capture.triangulation import DEFAULT_PIXEL_NOISE, triangulate
from kinematics.validation import MarkerlabError
from tests.capture.rigs import polynomial_rig, random_rig, volume_points

# four cameras, the third four times as noisy as the others (pixels per coordinate)
NOISE = np.array([0.3, 0.3, 1.2, 0.3])


def noisy(rig, p, noise, rng):
    obs = rig.project(p)
    assert np.all(np.isfinite(obs))
    sigma = np.broadcast_to(np.asarray(noise, dtype=float), (len(rig),))
    return obs + rng.normal(0.0, 1.0, obs.shape) * sigma[:, None, None]


def with_noise(rig, noise):
    return CameraRig([dataclasses.replace(c, pixel_noise=s) for c, s in zip(rig, noise)])


def test_equal_noise_gives_the_unweighted_solution():
    rig = random_rig(4, 1)
    rng = np.random.default_rng(2)
    obs = noisy(rig, volume_points(rng, 3000), 0.5, rng)
    plain = triangulate(rig, obs)                         # no measured noise: 0.5 px each
    assert np.array_equal(plain.pixel_noise, np.full(4, DEFAULT_PIXEL_NOISE))
    for noise in (0.5, [0.5] * 4):
        same = triangulate(rig, obs, pixel_noise=noise)
        assert np.array_equal(same.points, plain.points)      # weights 1: bit for bit
        assert np.array_equal(same.covariance, plain.covariance)
    # equal noise of another size: the same points, the covariance scaled by its square
    scaled = triangulate(with_noise(rig, [0.2] * 4), obs)
    assert np.array_equal(scaled.points, plain.points)
    np.testing.assert_allclose(scaled.covariance, plain.covariance * (0.2 / 0.5) ** 2, rtol=1e-12)


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_weights_are_the_maximum_likelihood_solution(backend):
    """Against scipy.optimize.least_squares on the residuals divided by each camera's noise."""
    from scipy.optimize import least_squares

    rig = polynomial_rig(4, 3)
    rng = np.random.default_rng(4)
    p = volume_points(rng, 30)
    obs = noisy(rig, p, NOISE, rng)
    result = triangulate(rig, obs, pixel_noise=NOISE, tol_px=1e-9, outlier_threshold=None,
                         backend=backend)
    for i in range(len(p)):
        fit = least_squares(lambda x, i=i: ((rig.project(x) - obs[:, i]) / NOISE[:, None]).ravel(),
                            p[i], xtol=1e-15, ftol=1e-15, gtol=1e-15)
        np.testing.assert_allclose(result.points[i], fit.x, atol=1e-8)       # 10 nm
        J = fit.jac
        np.testing.assert_allclose(result.covariance[i], np.linalg.inv(J.T @ J), rtol=1e-5)
    np.testing.assert_array_equal(result.pixel_noise, NOISE)


def test_compiled_and_array_code_agree_with_weights():
    rig = polynomial_rig(5, 5)
    rng = np.random.default_rng(6)
    p = volume_points(rng, 2000)
    noise = [0.2, 0.8, 0.3, 0.3, 2.0]
    obs = noisy(rig, p, noise, rng)
    obs[1, :50] += 100.0          # outlying views of camera 1 (its threshold: 10 x 0.8 / 0.2 px)
    a = triangulate(rig, obs, pixel_noise=noise, tol_px=1e-9, backend="compiled")
    b = triangulate(rig, obs, pixel_noise=noise, tol_px=1e-9, backend="numpy")
    np.testing.assert_array_equal(a.used, b.used)
    assert not a.used[1, :50].any()
    np.testing.assert_allclose(a.points, b.points, atol=1e-9)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6)


def test_covariance_of_unequal_noise_matches_monte_carlo_scatter():
    rig = random_rig(4, 7)
    rng = np.random.default_rng(8)
    p = np.array([0.1, -0.2, 1.0])
    n = 20_000
    obs = noisy(rig, np.broadcast_to(p, (n, 3)), NOISE, rng)
    result = triangulate(rig, obs, pixel_noise=NOISE, outlier_threshold=None)
    scatter = np.cov((result.points - p).T)
    np.testing.assert_allclose(scatter, np.mean(result.covariance, axis=0),
                               atol=0.05 * np.trace(scatter) / 3)    # 5 % of the variance


@pytest.mark.parametrize("start", [None, 0.05, [2.0, 0.1, 0.1, 3.0]])
def test_estimate_recovers_each_cameras_noise(start):
    """From any start (the rig's values, too small, wrong way round) the estimate settles on
    the true noise: the left-out residuals do not shrink toward a heavily weighted camera."""
    rig = random_rig(4, 9)
    rng = np.random.default_rng(10)
    p = volume_points(rng, 20_000)
    obs = noisy(rig, p, NOISE, rng)
    if start is not None:
        rig = with_noise(rig, np.broadcast_to(start, 4))
    result = triangulate(rig, obs, pixel_noise="estimate")
    # 20 000 views per camera: the median's standard error is about 1 %
    np.testing.assert_allclose(result.pixel_noise, NOISE, rtol=0.04)
    known = triangulate(rig, obs, pixel_noise=NOISE)
    err = np.linalg.norm(result.points - p, axis=-1)
    assert np.sqrt(np.mean(err ** 2)) <= 1.01 * np.sqrt(
        np.mean(np.linalg.norm(known.points - p, axis=-1) ** 2))


def test_weighting_the_noisy_camera_beats_equal_weights_and_leaving_it_out():
    rig = random_rig(4, 11)
    rng = np.random.default_rng(12)
    p = volume_points(rng, 20_000)
    obs = noisy(rig, p, NOISE, rng)

    def rms_mm(tri):
        return 1e3 * np.sqrt(np.mean(np.sum((tri.points - p) ** 2, axis=-1)))

    weighted = triangulate(rig, obs, pixel_noise="estimate")
    equal = triangulate(rig, obs, pixel_noise=0.3)
    without = obs.copy()
    without[2] = np.nan
    left_out = triangulate(rig, without, pixel_noise=0.3)
    assert rms_mm(weighted) < rms_mm(left_out) < rms_mm(equal)
    # honest uncertainties: each coordinate's error over its predicted sigma has RMS 1
    z = (weighted.points - p) / np.sqrt(np.diagonal(weighted.covariance, axis1=-2, axis2=-1))
    assert 0.97 < np.sqrt(np.mean(z ** 2)) < 1.03
    z_equal = (equal.points - p) / np.sqrt(np.diagonal(equal.covariance, axis1=-2, axis2=-1))
    assert np.sqrt(np.mean(z_equal ** 2)) > 1.3       # 0.3 px for every camera understates


def test_estimate_is_robust_to_outlying_views():
    """Gross errors in 5 % of one camera's views move its estimate by little (a median), and
    are rejected as outliers from the points."""
    rig = random_rig(5, 13)
    rng = np.random.default_rng(14)
    p = volume_points(rng, 10_000)
    noise = np.full(5, 0.4)
    obs = noisy(rig, p, noise, rng)
    bad = rng.random(10_000) < 0.05
    obs[0, bad] += rng.normal(0.0, 5.0, (bad.sum(), 2))            # 5 px, under the threshold
    result = triangulate(rig, obs, pixel_noise="estimate")
    np.testing.assert_allclose(result.pixel_noise[1:], 0.4, rtol=0.04)
    assert 0.4 < result.pixel_noise[0] < 0.48


def test_estimate_with_too_few_views_keeps_the_start_and_names_the_camera():
    rig = random_rig(3, 15)
    rng = np.random.default_rng(16)
    p = volume_points(rng, 500)
    obs = noisy(rig, p, 0.5, rng)
    obs[2, 5:] = np.nan                     # camera 2: 5 views of points seen twice or more
    with pytest.warns(UserWarning, match=r"Camera 'cam_02'.*too few to estimate"):
        result = triangulate(with_noise(rig, [0.5, 0.5, 0.7]), obs, pixel_noise="estimate")
    assert result.pixel_noise[2] == 0.7


def test_two_cameras_are_estimated_from_the_residual_across_the_epipolar_lines():
    """Two views leave one degree of freedom per point, the distance from the epipolar line:
    it measures the two cameras' noise together (their split rests on the start), enough for
    honest uncertainties."""
    rig = with_noise(random_rig(2, 17), [0.2, 0.2])
    rng = np.random.default_rng(18)
    p = volume_points(rng, 20_000)
    obs = noisy(rig, p, 0.5, rng)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = triangulate(rig, obs, pixel_noise="estimate")
    np.testing.assert_allclose(result.pixel_noise, 0.5, rtol=0.25)
    z = (result.points - p) / np.sqrt(np.diagonal(result.covariance, axis1=-2, axis2=-1))
    assert 0.95 < np.sqrt(np.mean(z ** 2)) < 1.05


def test_bad_noise_is_rejected():
    rig = random_rig(3, 18)
    obs = np.zeros((3, 4, 2))
    for bad, match in ((-1.0, "pixel_noise` > 0"), ([0.5, 0.5], r"one per camera \(3"),
                       ([0.5, np.nan, 0.5], "pixel_noise` > 0"), ("guess", '"estimate"'),
                       ([[0.5]], "got shape")):
        with pytest.raises(MarkerlabError, match=match):
            triangulate(rig, obs, pixel_noise=bad)


# ---------------------------------------------------------------------------- rendered session
@pytest.fixture(scope="module")
def noisy_camera_session(tmp_path_factory):
    """A small rendered session (4 cameras, 640 x 480, 40 walking frames) whose cam_02 has 12x
    the others' sensor noise (24 grey levels), calibrated (floor board in the adjustment) and
    its walking trial detected: (calibrated rig, detections, true marker positions, the true
    projections of the detected points)."""
    import cv2

    from calibration.rig_calibration import calibrate_rig
    from capture.app.session import load_session
    from capture.trial_detection import detect_trial
    from synthetic_images.session import make_session
    from synthetic_images.truth import read_markers, read_projections

    folder = make_session(tmp_path_factory.mktemp("noisy") / "session", cameras=4,
                          size=(640, 480), frames=40, static_frames=1, calibration_frames=30,
                          seed=1, noise={"cam_02": 24.0}, processes=2)
    session = load_session(folder)
    floor = {n: cv2.imread(str(p)) for n, p in session.floor_images().items()}
    rig, _ = calibrate_rig(session.calibration_sources(), session.calibration_board,
                           floor_views=floor, floor_board=session.floor_board)
    rig = CameraRig([rig[n] for n in session.cameras])
    det = detect_trial(session.trial_sources("walking"), session.worn(session.marker_set, "walking"),
                       session.dictionary, cameras=rig, progress=False, n_workers=1)
    labels, true = read_markers(folder / "truth" / "walking" / "markers.csv")
    proj = read_projections(folder / "truth" / "walking" / "projections.npz")
    uv = proj["uv"][:, :, [list(proj["labels"]).index(lab) for lab in det.labels]]
    return rig, det.observations, true[:, [labels.index(lab) for lab in det.labels]], uv


@pytest.mark.slow
def test_a_noisy_rendered_camera_weighs_less(noisy_camera_session):
    """Every marker point of the walk is seen by two cameras at most, so a camera's noise
    cannot be told from its partner's by residuals: the estimate keeps the calibration's
    relative noise (cam_02's board corners are the noisiest) at the scale the residuals show.
    Weighted, the markers are closer to the truth than with equal weights; leaving cam_02 out
    loses every point it sees and changes none of the others. The uncertainties are honest:
    each coordinate's error over the sigma of its covariance (the lab frame's own included) has
    an RMS within 0.8-1.25 over every sample (measured 1.23; without the lab frame 1.30)."""
    rig, obs, truth, uv = noisy_camera_session
    assert np.all(np.isfinite(obs[..., 0]).sum(axis=0) <= 2)
    detection_px = [np.sqrt(np.nanmean((obs[c] - uv[c]) ** 2)) for c in range(4)]
    assert np.argmax(detection_px) == 2                 # cam_02's tags are the least precise
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                 # two-view points only: warnings expected
        weighted = triangulate(rig, obs, pixel_noise="estimate")
        equal = triangulate(rig, obs, pixel_noise=0.5)
        without = obs.copy()
        without[2] = np.nan
        left_out = triangulate(rig, without, pixel_noise="estimate")
    noise = weighted.pixel_noise
    assert np.argmax(noise) == 2 and noise[2] > 2 * np.median(noise)
    ok = np.isfinite(weighted.points[..., 0])
    assert np.array_equal(ok, np.isfinite(equal.points[..., 0]))

    def rms_mm(points, mask):
        return 1e3 * np.sqrt(np.mean(np.sum((points[mask] - truth[mask]) ** 2, axis=-1)))

    assert rms_mm(weighted.points, ok) < rms_mm(equal.points, ok)
    both = ok & np.isfinite(left_out.points[..., 0])
    assert both.sum() < 0.6 * ok.sum()                  # cam_02 is in nearly half the points
    assert rms_mm(weighted.points, both) <= 1.01 * rms_mm(left_out.points, both)

    def z_rms(tri):
        sd = np.sqrt(np.diagonal(tri.covariance[ok], axis1=-2, axis2=-1))
        return float(np.sqrt(np.mean(((tri.points[ok] - truth[ok]) / sd) ** 2)))

    assert 0.8 <= z_rms(weighted) <= 1.25
    assert weighted.lab_frame_covariance is not None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert z_rms(triangulate(rig, obs, pixel_noise="estimate", lab_frame=False)) > z_rms(weighted)
