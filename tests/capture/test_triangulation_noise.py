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
