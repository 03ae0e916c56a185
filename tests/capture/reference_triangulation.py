"""A textbook reference triangulation, and the check of capture.triangulate against it."""

import numpy as np

from capture.triangulation import triangulate


def reference_triangulate(rig, obs, *, threshold=10.0, pixel_noise=0.5, iterations=30):
    """Textbook reference, straightforward and slow: homogeneous SVD DLT on the undistorted
    rays, then plain Gauss-Newton on the pixel error with Camera.project's Jacobian and
    np.linalg.pinv (the leave-one-out fits of points with two views are singular; only those
    of flagged points are used), run for a fixed number of iterations; while a point with 3
    or more views has one off by more than `threshold` px, every fit leaving one view out is
    refined in full and the view whose removal leaves the smallest worst error is dropped."""
    n_cams, n = obs.shape[:2]
    P = np.stack([c.T_cam_lab[:3] for c in rig])                         # (C, 3, 4)
    xy = np.stack([c.undistort(obs[i]) for i, c in enumerate(rig)])      # (C, n, 2)
    used = np.all(np.isfinite(xy), axis=-1)

    def refine(used):
        x0 = np.where(used[..., None], xy, 0.0)
        A = np.concatenate([x0[..., :1] * P[:, None, 2] - P[:, None, 0],
                            x0[..., 1:] * P[:, None, 2] - P[:, None, 1]])   # (2C, n, 4)
        A = A * np.concatenate([used, used])[..., None]
        X = np.linalg.svd(A.transpose(1, 0, 2))[2][:, -1]
        X = X[:, :3] / X[:, 3:]
        for _ in range(iterations):
            H = np.zeros((n, 3, 3))
            g = np.zeros((n, 3))
            for i, cam in enumerate(rig):
                px, J = cam.project(X, return_jacobian=True)
                r = np.where(used[i, :, None], px - obs[i], 0.0)
                J = np.where(used[i, :, None, None], J, 0.0)
                H += np.einsum("nji,njk->nik", J, J)
                g += np.einsum("nji,nj->ni", J, r)
            X = X - (np.linalg.pinv(H) @ g[..., None])[..., 0]
        err = np.linalg.norm(np.stack([c.project(X) for c in rig]) - obs, axis=-1)   # (C, n)
        return X, err, H

    X, err, H = refine(used)
    while True:
        worst = np.max(np.where(used, err, 0.0), axis=0)
        flagged = (used.sum(axis=0) >= 3) & (worst > threshold)
        if not flagged.any():
            break
        score = np.full((n_cams, n), np.inf)
        for c in range(n_cams):
            keep = used.copy()
            keep[c] = False
            _, err_c, _ = refine(keep)
            score[c] = np.where(used[c], np.max(np.where(keep, err_c, 0.0), axis=0), np.inf)
        drop = np.argmin(score, axis=0)
        used[drop[flagged], np.flatnonzero(flagged)] = False
        X_new, err_new, H_new = refine(used)
        X[flagged], err[:, flagged], H[flagged] = X_new[flagged], err_new[:, flagged], H_new[flagged]
    rms = np.sqrt(np.sum(np.where(used, err, 0.0) ** 2, axis=0) / used.sum(axis=0))
    return X, used, err, rms, pixel_noise ** 2 * np.linalg.inv(H)


def assert_agrees_with_reference(rig, obs, seen, rng, backend="auto"):
    """Add one gross outlier (30-150 px) to a quarter of the points seen by 4 or more cameras
    (`obs` changed in place), then check triangulate (with `backend`) against
    reference_triangulate: the views used, every outlier rejected, points to 1 nm, errors and
    covariances to 1e-6, unseen points NaN; the default tolerance within 10 nm (four or more
    views) or 1e-3 sigma of it."""
    n = obs.shape[1]
    bad = np.flatnonzero((seen.sum(axis=0) >= 4) & (rng.random(n) < 0.25))
    bad_cam = np.array([rng.choice(np.flatnonzero(seen[:, i])) for i in bad])
    obs[bad_cam, bad] += rng.uniform(30, 150, (bad.size, 1)) * rng.choice([-1, 1], (bad.size, 2))
    ok = seen.sum(axis=0) >= 2
    assert bad.size > 30

    fast = triangulate(rig, obs, pixel_noise=0.5, tol_px=1e-9, backend=backend)
    X, used, err, rms, cov = reference_triangulate(rig, obs[:, ok])
    assert np.all(np.isnan(fast.points[~ok])) and not fast.used[:, ~ok].any()
    np.testing.assert_array_equal(fast.used[:, ok], used)
    assert not fast.used[bad_cam, bad].any()                  # every outlier rejected
    np.testing.assert_allclose(fast.points[ok], X, rtol=0, atol=1e-9)    # 1 nm
    np.testing.assert_allclose(fast.reprojection_error[ok], rms, rtol=1e-6)
    np.testing.assert_allclose(np.where(seen, fast.view_error, 0)[:, ok],
                               np.where(seen[:, ok], err, 0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(fast.covariance[ok], cov, rtol=1e-6)
    default = triangulate(rig, obs, pixel_noise=0.5, backend=backend)
    dev = np.linalg.norm(default.points[ok] - X, axis=-1)
    assert np.all((dev < 1e-8) | (dev < 1e-3 * default.uncertainty[ok]))
