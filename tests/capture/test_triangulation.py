"""Tests of capture.triangulation: exactness, outliers, missing views, statistical efficiency."""

import csv

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from calibration.camera import Camera
from calibration.rig import CameraRig
from capture.triangulation import Triangulation, triangulate
from kinematics.validation import MarkerlabError, ShapeError
from tests.capture.reference_triangulation import assert_agrees_with_reference
from tests.capture.rigs import random_rig, volume_points
from tests.data import shared_data


@settings(max_examples=40, deadline=None)
@given(n_cams=st.integers(2, 8), seed=st.integers(0, 2**32 - 1),
       point=st.tuples(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(0.2, 1.8)))
def test_project_then_triangulate_is_exact(n_cams, seed, point):
    rig = random_rig(n_cams, seed, fisheye_every=3)
    p = np.array([point])
    rays = np.array([c.center - p[0] for c in rig])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    sin = np.sqrt(np.clip(1 - (rays @ rays.T) ** 2, 0, 1))
    assume(np.max(sin) > np.sin(np.radians(3)))      # the views are not all along one line
    result = triangulate(rig, rig.project(p))
    np.testing.assert_allclose(result.points, p, rtol=0, atol=1e-9)   # 1 nm: round-off only
    assert result.n_cameras[0] == n_cams and result.reprojection_error[0] < 1e-6


def test_batch_shapes_and_read_only_result():
    rig = random_rig(4, 1)
    rng = np.random.default_rng(2)
    p = volume_points(rng, 30).reshape(5, 6, 3)
    result = triangulate(rig, rig.project(p))
    assert isinstance(result, Triangulation)
    assert result.points.shape == (5, 6, 3) and result.reprojection_error.shape == (5, 6)
    assert result.n_cameras.shape == (5, 6) and result.used.shape == (4, 5, 6)
    assert result.covariance.shape == (5, 6, 3, 3) and result.view_error.shape == (4, 5, 6)
    assert result.uncertainty.shape == (5, 6)
    np.testing.assert_allclose(result.points, p, atol=1e-9)
    with pytest.raises(ValueError, match="read-only"):
        result.points[0, 0, 0] = 1.0


def test_missing_views_give_nan_below_min_cameras():
    rig = random_rig(4, 3)
    p = volume_points(np.random.default_rng(4), 4)
    obs = rig.project(p)
    obs[1:, 0] = np.nan          # point 0: one view
    obs[:, 1] = np.nan           # point 1: no view
    obs[2:, 2] = np.nan          # point 2: two views
    obs[0, 3, 1] = np.nan        # point 3: one coordinate missing = unseen
    result = triangulate(rig, obs)
    assert np.all(np.isnan(result.points[:2])) and np.all(np.isnan(result.covariance[:2]))
    assert np.all(np.isnan(result.reprojection_error[:2])) and list(result.n_cameras) == [0, 0, 2, 3]
    assert not result.used[:, :2].any() and list(result.used[:, 3]) == [False, True, True, True]
    np.testing.assert_allclose(result.points[2:], p[2:], atol=1e-9)
    strict = triangulate(rig, obs, min_cameras=3)
    assert np.all(np.isnan(strict.points[2])) and np.all(np.isfinite(strict.points[3]))


def test_an_outlying_view_of_four_is_rejected():
    rig = random_rig(4, 5)
    rng = np.random.default_rng(6)
    n = 4000
    p = volume_points(rng, n)
    obs = rig.project(p) + rng.normal(0, 0.5, (4, n, 2))
    bad_cam = rng.integers(0, 4, n)
    bad = rng.random(n) < 0.25
    offset = rng.uniform(20, 200, (n, 1)) * rng.choice([-1, 1], (n, 2))
    obs[bad_cam[bad], np.flatnonzero(bad)] += offset[bad]
    result = triangulate(rig, obs)
    rejected = ~result.used
    assert np.all(rejected[bad_cam[bad], np.flatnonzero(bad)])       # every outlier found
    assert rejected.sum() == bad.sum()                                # and nothing else
    clean = triangulate(rig, np.where(rejected[..., None], np.nan, obs))
    np.testing.assert_allclose(result.points, clean.points, atol=1e-7)  # both converged
    err = np.linalg.norm(result.points - p, axis=-1)
    assert np.max(err / result.uncertainty) < 6            # all within 6 sigma of the truth
    kept = triangulate(rig, obs, outlier_threshold=None)
    assert kept.used.all() and np.median(np.linalg.norm(kept.points - p, axis=-1)[bad]) > 0.01


def test_two_outliers_of_six_views_are_rejected():
    rig = random_rig(6, 7)
    rng = np.random.default_rng(8)
    p = volume_points(rng, 500)
    obs = rig.project(p) + rng.normal(0, 0.3, (6, 500, 2))
    obs[1] += 40.0
    obs[4, :, 1] -= 60.0
    result = triangulate(rig, obs)
    assert not result.used[[1, 4]].any() and result.used[[0, 2, 3, 5]].all()
    assert np.max(np.linalg.norm(result.points - p, axis=-1)) < 0.01    # 1 cm


@pytest.mark.parametrize(("n_cams", "seed"), [(4, 11), (6, 12), (8, 13)])
def test_error_attains_the_cramer_rao_bound(n_cams, seed):
    # With 0.5 px Gaussian noise the estimate is efficient: its RMS 3D error equals
    # sqrt(mean trace(cov)). 20 000 points make the ratio's standard error about 0.4 %.
    rig = random_rig(n_cams, seed)
    rng = np.random.default_rng(seed + 100)
    n = 20_000
    p = volume_points(rng, n)
    obs = rig.project(p)
    assert np.all(np.isfinite(obs))
    noisy = obs + rng.normal(0, 0.5, obs.shape)
    result = triangulate(rig, noisy, pixel_noise=0.5)
    assert result.used.all()                                  # no view taken for an outlier
    rms = np.sqrt(np.mean(np.sum((result.points - p) ** 2, axis=-1)))
    bound = np.sqrt(np.mean(np.trace(result.covariance, axis1=-2, axis2=-1)))
    assert 0.95 * bound < rms < 1.05 * bound, (rms, bound)
    # and the reprojection error is that of the noise with 3 parameters fitted
    dof = 2 * n_cams - 3
    expected = 0.5 * np.sqrt(dof / n_cams)
    assert np.sqrt(np.mean(result.reprojection_error ** 2)) == pytest.approx(expected, rel=0.02)


def test_minimises_the_pixel_reprojection_error_like_least_squares():
    rig = random_rig(5, 21, fisheye_every=2)
    rng = np.random.default_rng(22)
    p = volume_points(rng, 20)
    obs = rig.project(p) + rng.normal(0, 1.0, (5, 20, 2))
    result = triangulate(rig, obs, outlier_threshold=None, tol_px=1e-9)
    for i in range(20):
        fit = least_squares(lambda x, i=i: (rig.project(x) - obs[:, i]).ravel(), p[i],
                            xtol=1e-15, ftol=1e-15, gtol=1e-15)
        np.testing.assert_allclose(result.points[i], fit.x, atol=1e-8)   # 10 nm
        rms = np.sqrt(np.mean(np.sum((rig.project(fit.x) - obs[:, i]) ** 2, axis=-1)))
        assert result.reprojection_error[i] == pytest.approx(rms, rel=1e-6)


def test_covariance_matches_monte_carlo_scatter():
    rig = random_rig(3, 31)
    rng = np.random.default_rng(32)
    p = np.array([0.2, -0.1, 1.1])
    n = 20_000
    obs = rig.project(np.broadcast_to(p, (n, 3))) + rng.normal(0, 0.8, (3, n, 2))
    result = triangulate(rig, obs, pixel_noise=0.8, outlier_threshold=None)
    scatter = np.cov((result.points - p).T)
    np.testing.assert_allclose(scatter, np.mean(result.covariance, axis=0),
                               atol=0.05 * np.trace(scatter) / 3)    # 5 % of the variance


def test_agrees_with_opencv_triangulate_points_without_distortion():
    rng = np.random.default_rng(41)
    K = [[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]
    rig = CameraRig([Camera.look_at("a", (1280, 720), K, [3, 0, 1.5], [0, 0, 1]),
                     Camera.look_at("b", (1280, 720), K, [0, 3, 1.2], [0, 0, 1])])
    p = volume_points(rng, 200)
    exact = rig.project(p)
    P = [np.asarray(K) @ c.T_cam_lab[:3] for c in rig]

    def opencv(obs):
        X = cv2.triangulatePoints(P[0], P[1], obs[0].T, obs[1].T)
        return (X[:3] / X[3]).T

    np.testing.assert_allclose(triangulate(rig, exact).points, opencv(exact), atol=1e-9)
    # With noise cv2 minimises an algebraic error, we the pixel error: ours reprojects better.
    noisy = exact + rng.normal(0, 0.5, exact.shape)
    ours = triangulate(rig, noisy)
    theirs = np.sqrt(np.mean(np.sum((rig.project(opencv(noisy)) - noisy) ** 2, axis=-1), axis=0))
    assert np.all(ours.reprojection_error <= theirs + 1e-12)
    np.testing.assert_allclose(ours.points, opencv(noisy), atol=2e-3)     # both near the truth


def test_points_behind_a_camera_drop_that_view():
    K = [[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]
    rig = CameraRig([Camera.look_at("a", (1280, 720), K, [3, 0, 1], [0, 0, 1]),
                     Camera.look_at("b", (1280, 720), K, [0, 3, 1], [0, 0, 1]),
                     Camera.look_at("c", (1280, 720), K, [-1, -1, 1], [-3, -3, 1])])
    p = np.array([[0.0, 0.0, 1.0]])          # behind camera c
    obs = rig.project(p)
    assert np.all(np.isnan(obs[2]))
    result = triangulate(rig, obs)
    np.testing.assert_allclose(result.points, p, atol=1e-9)
    assert list(result.used[:, 0]) == [True, True, False]


def test_bad_input_is_rejected():
    rig = random_rig(3, 51)
    obs = np.zeros((3, 10, 2))
    with pytest.raises(ShapeError, match=r"n_cams = 3.*got \(2, 10, 2\)"):
        triangulate(rig, obs[:2])
    with pytest.raises(ShapeError, match=r"\(\.\.\., 2\), got \(3, 10, 3\)"):
        triangulate(rig, np.zeros((3, 10, 3)))
    with pytest.raises(MarkerlabError, match="min_cameras"):
        triangulate(rig, obs, min_cameras=1)
    with pytest.raises(MarkerlabError, match="pixel_noise"):
        triangulate(rig, obs, pixel_noise=0.0)
    with pytest.raises(MarkerlabError, match="outlier_threshold"):
        triangulate(rig, obs, outlier_threshold=-1.0)
    with pytest.raises(MarkerlabError, match="tol_px"):
        triangulate(rig, obs, tol_px=0.0)
    with pytest.raises(MarkerlabError, match="max_iter"):
        triangulate(rig, obs, max_iter=0)
    with pytest.raises(MarkerlabError, match="CameraRig"):
        triangulate(list(rig), obs)
    with pytest.raises(MarkerlabError, match="backend"):
        triangulate(rig, obs, backend="fast")
    fisheye = random_rig(3, 51, fisheye_every=3)
    with pytest.raises(MarkerlabError, match=r"'cam_02' \(fisheye"):
        triangulate(fisheye, obs, backend="compiled")


def test_real_caliscope_charuco_corners():
    # caliscope's 2D ChArUco detections through its own calibration: the 12 inner corners
    # (3 x 4, square 54 mm) triangulate with neighbour spacing close to 54 mm, and close to
    # caliscope's own triangulation (README: spacing mean 53.58 mm, std 0.58 mm).
    folder = shared_data("caliscope_multicam") / "post_optimization"
    rig = CameraRig.load(folder / "camera_array.toml")
    base = folder / "calibration" / "extrinsic" / "CHARUCO"
    with open(base / "xy_CHARUCO.csv") as f:
        rows = list(csv.DictReader(f))
    keys = sorted({(int(r["sync_index"]), int(r["keypoint_id"])) for r in rows})
    where = {k: i for i, k in enumerate(keys)}
    obs = np.full((4, len(keys), 2), np.nan)
    for r in rows:
        obs[int(r["cam_id"]), where[int(r["sync_index"]), int(r["keypoint_id"])]] = \
            [float(r["img_loc_x"]), float(r["img_loc_y"])]
    result = triangulate(rig, obs, pixel_noise=1.0)
    assert np.all(np.isfinite(result.points)) and len(keys) == 660
    with open(base / "xyz_CHARUCO.csv") as f:
        theirs = {(int(r["sync_index"]), int(r["keypoint_id"])):
                  [float(r[c]) for c in ("x_coord", "y_coord", "z_coord")] for r in csv.DictReader(f)}
    diff = np.linalg.norm(result.points - np.array([theirs[k] for k in keys]), axis=-1)
    assert np.median(diff) < 0.0015 and np.max(diff) < 0.004          # metres
    frames = np.array([k[0] for k in keys])
    ids = np.array([k[1] for k in keys])
    spacing = []
    for step, same_row in ((1, True), (3, False)):
        for i in range(len(keys)):
            j = where.get((frames[i], ids[i] + step))
            if j is not None and (not same_row or ids[i] % 3 != 2):
                spacing.append(np.linalg.norm(result.points[j] - result.points[i]))
    spacing = np.array(spacing)
    assert abs(spacing.mean() - 0.054) < 0.0005 and spacing.std() < 0.001
    assert np.median(result.uncertainty) < 0.003       # mm-level at 1 px noise


def test_single_point_without_batch_axes():
    rig = random_rig(3, 61)
    p = np.array([0.1, 0.2, 1.0])
    result = triangulate(rig, rig.project(p))
    assert result.points.shape == (3,) and result.covariance.shape == (3, 3)
    assert result.used.shape == (3,) and int(result.n_cameras) == 3
    np.testing.assert_allclose(result.points, p, atol=1e-9)
    empty = triangulate(rig, np.zeros((3, 0, 2)))
    assert empty.points.shape == (0, 3) and empty.used.shape == (3, 0)


@pytest.mark.parametrize("n_cams", [2, 4, 8])
def test_default_tolerance_is_negligible_against_the_uncertainty(n_cams):
    # The last update moves the reprojections by < 1e-3 px and the iteration contracts, so the
    # result is within 1e-3 sigma of full convergence (two-view points can be poorly
    # conditioned, hence the relative bound), and within 0.1 um with four or more views.
    rig = random_rig(n_cams, 70 + n_cams)
    rng = np.random.default_rng(71)
    p = volume_points(rng, 5000)
    obs = rig.project(p) + rng.normal(0, 1.0, (n_cams, 5000, 2))
    default = triangulate(rig, obs)
    tight = triangulate(rig, obs, tol_px=1e-9, undistort_tol_px=1e-10)
    dev = np.linalg.norm(default.points - tight.points, axis=-1)
    assert np.all(dev <= 1e-3 * tight.uncertainty)
    if n_cams >= 4:
        assert np.max(dev) < 1e-7
    np.testing.assert_allclose(default.reprojection_error, tight.reprojection_error, atol=1e-4)


def test_unreachable_tolerance_warns_and_keeps_the_points():
    rig = random_rig(2, 81)
    rng = np.random.default_rng(82)
    p = volume_points(rng, 200)
    obs = rig.project(p) + rng.normal(0, 1.0, (2, 200, 2))
    with pytest.warns(UserWarning, match="still moved by more than tol_px"):
        result = triangulate(rig, obs, tol_px=1e-18, max_iter=3)
    assert np.all(np.isfinite(result.points))
    np.testing.assert_allclose(result.points, triangulate(rig, obs).points,
                               atol=1e-3 * np.max(result.uncertainty))


@pytest.mark.parametrize(("n_cams", "seed", "fisheye_every"), [(6, 91, 0), (7, 92, 3)])
def test_agrees_with_a_straightforward_reference(n_cams, seed, fisheye_every):
    # Random lens models (polynomial, rational, thin-prism, tilted, fisheye), 0.5 px noise,
    # about 15 % of the views missing (and 10 points seen once), and one gross outlier
    # (30-150 px) on a quarter of the points seen by 4 or more cameras.
    rig = random_rig(n_cams, seed, fisheye_every=fisheye_every)
    rng = np.random.default_rng(seed)
    n = 400
    p = volume_points(rng, n)
    obs = rig.project(p) + rng.normal(0, 0.5, (n_cams, n, 2))
    obs[rng.random((n_cams, n)) < 0.15] = np.nan
    obs[1:, :10] = np.nan                                     # one view: not triangulated
    seen = np.all(np.isfinite(obs), axis=-1)
    assert not (seen.sum(axis=0) >= 2).all()
    assert_agrees_with_reference(rig, obs, seen, rng)
