"""The compiled (numba) triangulation kernels against the array code they replace."""

import numpy as np
import pytest

from calibration.camera import Camera
from capture.triangulation import triangulate
from capture.triangulation_kernels import camera_constants, undistort
from tests.capture.reference_triangulation import assert_agrees_with_reference
from tests.capture.rigs import polynomial_rig

pytest.importorskip("numba")


def both(rig, obs, **options):
    """triangulate by the compiled kernels and by the array code."""
    fast = triangulate(rig, obs, backend="compiled", **options)
    slow = triangulate(rig, obs, backend="numpy", **options)
    return fast, slow


@pytest.fixture(scope="module")
def scene():
    # 6 cameras, 0.5 px noise, 15 % of the views missing, 10 points seen once, one gross
    # outlier (30-150 px) on a quarter of the points seen 4+ times, two points behind
    # camera 0, 20 000 points (more than two blocks of the solver).
    n_cams, n = 6, 20_000
    rig = polynomial_rig(n_cams, 5)
    rng = np.random.default_rng(6)
    p = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (n, 3))
    p[-2:] = rig[0].center + 0.3 * (rig[0].center - [0, 0, 1])     # behind camera 0
    obs = rig.project(p) + rng.normal(0, 0.5, (n_cams, n, 2))
    obs[0, -2:] = [[600.0, 300.0], [700.0, 400.0]]                  # seen all the same
    obs[rng.random((n_cams, n)) < 0.15] = np.nan
    obs[1:, :10] = np.nan
    seen = np.all(np.isfinite(obs), axis=-1)
    bad = np.flatnonzero((seen.sum(axis=0) >= 4) & (rng.random(n) < 0.25))
    bad = bad[bad < n - 2]
    bad_cam = np.array([rng.choice(np.flatnonzero(seen[:, i])) for i in bad])
    obs[bad_cam, bad] += rng.uniform(30, 150, (bad.size, 1)) * rng.choice([-1, 1], (bad.size, 2))
    return rig, p, obs, bad, bad_cam


@pytest.mark.parametrize("tol_px", [1e-3, 1e-9])
def test_compiled_kernels_agree_with_the_array_code(scene, tol_px):
    rig, p, obs, bad, bad_cam = scene
    fast, slow = both(rig, obs, pixel_noise=0.5, tol_px=tol_px)
    np.testing.assert_array_equal(fast.used, slow.used)
    np.testing.assert_array_equal(fast.n_cameras, slow.n_cameras)
    assert not fast.used[bad_cam, bad].any() and bad.size > 1000
    ok = np.isfinite(slow.points[:, 0])
    np.testing.assert_array_equal(np.isfinite(fast.points[:, 0]), ok)
    assert not ok[:10].any() and np.count_nonzero(ok) > 19_900
    # the array code lets converged points take an extra (sub-tolerance) step, so the two
    # differ by the tolerance's effect (nanometres at 1e-3 px, round-off at 1e-9 px)
    atol = 1e-8 if tol_px > 1e-6 else 1e-11
    np.testing.assert_allclose(fast.points[ok], slow.points[ok], rtol=0, atol=atol)
    np.testing.assert_allclose(fast.reprojection_error, slow.reprojection_error, rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(fast.view_error, slow.view_error, rtol=1e-5, atol=1e-6)
    # (the covariance is that of the last iterate before the final update)
    np.testing.assert_array_equal(np.isnan(fast.covariance), np.isnan(slow.covariance))
    scale = np.where(ok, slow.uncertainty ** 2, 0.0)[:, None, None]
    cdiff = np.abs(np.nan_to_num(fast.covariance - slow.covariance))
    assert np.all(cdiff <= (1e-5 if tol_px > 1e-6 else 1e-9) * scale)
    assert not fast.used[0, -2:].any() and fast.n_cameras[-1] >= 2       # behind camera 0
    err = np.linalg.norm(fast.points[ok] - p[ok], axis=-1)
    assert np.max(err / fast.uncertainty[ok]) < 6


def test_compiled_kernels_with_two_cameras_and_min_cameras():
    rig = polynomial_rig(2, 7)
    rng = np.random.default_rng(8)
    p = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (300, 3))
    obs = rig.project(p) + rng.normal(0, 1.0, (2, 300, 2))
    obs[1, :5] = np.nan
    fast, slow = both(rig, obs, outlier_threshold=None, tol_px=1e-9)
    np.testing.assert_array_equal(fast.used, slow.used)
    assert np.all(np.isnan(fast.points[:5])) and np.all(np.isfinite(fast.points[5:]))
    np.testing.assert_allclose(fast.points[5:], slow.points[5:], rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.covariance[5:], slow.covariance[5:], rtol=1e-6)
    exact = triangulate(rig, rig.project(p))
    np.testing.assert_allclose(exact.points, p, rtol=0, atol=1e-9)
    assert np.all(exact.reprojection_error < 1e-6)


def test_compiled_undistortion_matches_camera_undistort():
    # A strongly barrel-distorting lens: pixels across the image, its margin and far beyond,
    # where the model folds over and Camera.undistort gives NaN.
    K = [[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]
    cam = Camera("c", (1280, 720), K, [-0.45, 0.12, 0.002, -0.001, -0.01], [0, 0, 0], [0, 0, 0])
    cp, grid, nodes = camera_constants([cam])
    rng = np.random.default_rng(9)
    px = np.concatenate([rng.uniform([-400, -400], [1680, 1120], (20_000, 2)),
                         [[np.nan, 5.0], [640.0, 360.0], [1e12, 1e12]]])
    obs = np.ascontiguousarray(px[None])
    m = px.shape[0]
    xs, ys, valid = np.empty((1, m)), np.empty((1, m)), np.empty((1, m), dtype=bool)
    undistort(obs, 0, cp, grid, nodes, 1e-3, xs, ys, valid)
    ref = cam.undistort(px, tol_px=1e-3)
    ok = np.all(np.isfinite(ref), axis=-1)
    assert 1000 < np.count_nonzero(~ok) < m - 10_000                  # both kinds present
    np.testing.assert_array_equal(valid[0], ok)
    # the same roots, each within the pixel tolerance (near the fold the lens compresses, so
    # 1e-3 px there is up to 2e-5 in normalised coordinates)
    np.testing.assert_allclose(xs[0, ok], ref[ok, 0], rtol=0, atol=3e-5)
    np.testing.assert_allclose(ys[0, ok], ref[ok, 1], rtol=0, atol=3e-5)
    back = cam.project(np.stack([xs[0, ok], ys[0, ok], np.ones(np.count_nonzero(ok))], axis=-1))
    assert np.max(np.abs(back - px[ok])) <= 1e-3


def test_compiled_kernels_agree_with_the_straightforward_reference():
    # As test_triangulation's reference test, on a rig the compiled kernels handle.
    n_cams, n = 6, 400
    rig = polynomial_rig(n_cams, 93)
    rng = np.random.default_rng(94)
    p = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (n, 3))
    obs = rig.project(p) + rng.normal(0, 0.5, (n_cams, n, 2))
    obs[rng.random((n_cams, n)) < 0.15] = np.nan
    obs[1:, :10] = np.nan
    # views beyond the fold of a lens are unusable to both; the reference's leave-one-out
    # fits of points it does not flag would then be singular
    beyond = np.stack([np.isnan(c.undistort(obs[i])[:, 0]) for i, c in enumerate(rig)])
    obs[beyond] = np.nan
    seen = np.all(np.isfinite(obs), axis=-1)
    assert_agrees_with_reference(rig, obs, seen, rng, backend="compiled")


def test_compiled_kernels_batch_axes_and_unconverged_points():
    # max_iter = 2 with an unreachable tolerance: every point takes exactly two updates in
    # both implementations (the same iterates), and both warn.
    rig = polynomial_rig(3, 11)
    rng = np.random.default_rng(12)
    p = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (4, 5, 3))
    obs = rig.project(p) + rng.normal(0, 1.0, (3, 4, 5, 2))
    obs = obs.astype(np.float32)
    with pytest.warns(UserWarning, match="20 of 20 points still moved"):
        fast = triangulate(rig, obs, tol_px=1e-18, max_iter=2, backend="compiled")
    with pytest.warns(UserWarning, match="20 of 20 points still moved"):
        slow = triangulate(rig, obs, tol_px=1e-18, max_iter=2, backend="numpy")
    assert fast.points.shape == (4, 5, 3) and fast.used.shape == (3, 4, 5)
    assert fast.covariance.shape == (4, 5, 3, 3) and fast.view_error.shape == (3, 4, 5)
    np.testing.assert_allclose(fast.points, slow.points, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.covariance, slow.covariance, rtol=1e-9)
    np.testing.assert_allclose(fast.view_error, slow.view_error, rtol=1e-9, atol=1e-12)
    converged = triangulate(rig, obs)
    np.testing.assert_allclose(fast.points, converged.points,
                               atol=1e-3 * np.max(converged.uncertainty))
    empty = triangulate(rig, np.zeros((3, 0, 2)))
    assert empty.points.shape == (0, 3) and empty.used.shape == (3, 0)
