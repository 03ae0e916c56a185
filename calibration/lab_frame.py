"""How well the floor views fix the lab frame, and what that does to a point's coordinates.

The lab frame is the pose of a board lying on the floor (docs/conventions.md), measured from
one still per camera. Its corners' detection noise leaves the frame uncertain against the
cameras: a small rotation ``omega`` (about the lab origin) and translation ``tau``, so that a
point at ``X`` in the estimated frame is at ``X + omega x X + tau`` in the true one. That error
is common to every point of every trial; no residual of a trial shows it, and on a rendered
4-camera session at 640 x 480 it was the larger part of the error that the triangulation's
own covariance leaves out (0.017 deg of tilt: 0.3-0.6 mm at a metre or two from the origin).

:func:`lab_frame_covariance` is the Gauss-Newton covariance of ``(omega, tau)`` from the floor
corners with the cameras held fixed: ``(J^T W J)^-1``, ``J`` the corners' reprojections'
derivatives and ``W`` each camera's inverse residual variance over the degrees of freedom
(Hartley & Zisserman 2004, sec. 5.2; the bundle adjustment weighs each view by its own
precision as well), after leaving out a camera's corners beyond 4 times its RMS residual. It does not include the cameras' own calibration error. :func:`lab_point_covariance` maps it to a point:
``J_X Sigma J_X^T`` with ``J_X = [-[X]_x, I]``.

Conventions: radians and metres; ``(omega, tau)`` in that order; pixels ``(x, y)`` = (column,
row), NaN = not seen.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from kinematics.validation import check_shape

__all__ = ["board_residuals", "lab_frame_covariance", "lab_point_covariance",
           "with_lab_frame_covariance", "LAB_SIGMA_LIMIT"]

#: A camera's corners further from the fit than this many times its RMS residual are left out
#: (gross errors only: floor corners seen at a slant have heavy-tailed errors, whose tails the
#: fit does use).
LAB_SIGMA_LIMIT = 4.0
_STEP = 1e-6          # central-difference step of (omega, tau): radians and metres


def lab_frame_covariance(rig, image_points, lab_points) -> np.ndarray | None:
    """Covariance (6, 6) of the lab frame's pose ``(omega, tau)`` from the floor board's views.

    Parameters
    ----------
    rig : CameraRig
        The cameras, already posed in the lab frame.
    image_points : array_like of shape (n_cams, n_points, 2)
        The floor board's corners in each camera (rig order), pixels; NaN = unseen.
    lab_points : array_like of shape (n_points, 3)
        The same corners in the lab frame, metres.

    Returns
    -------
    ndarray of shape (6, 6) or None
        None when the views cannot fix the six parameters (fewer than 4 corners in all, or a
        singular fit).
    """
    img = check_shape(image_points, "(C, P, 2)", "image_points")
    pts = check_shape(lab_points, "(P, 3)", "lab_points")
    seen = np.all(np.isfinite(img), axis=-1)
    if seen.sum() < 4:
        return None

    users = [c for c in range(len(rig)) if seen[c].any()]

    def residuals(x):
        return board_residuals(rig, img, pts, x, seen, users)

    r = residuals(np.zeros(6))
    J = np.empty((r.size, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = _STEP
        J[:, i] = (residuals(d) - residuals(-d)) / (2 * _STEP)
    camera = np.concatenate([np.full(2 * seen[c].sum(), c) for c in users])
    keep = np.ones(r.size, bool)
    for c in users:                       # each camera's corners against its own spread
        rc = r[camera == c]
        keep[camera == c] = np.abs(rc) <= LAB_SIGMA_LIMIT * max(np.sqrt(np.mean(rc ** 2)), 1e-6)
    r, J, camera = r[keep], J[keep], camera[keep]
    dof = r.size - 6
    if dof < 2:
        return None
    pooled = r @ r / dof
    variance = np.full(r.size, pooled)
    for c in users:
        mine = camera == c
        if mine.sum() >= 8:
            variance[mine] = np.mean(r[mine] ** 2) * r.size / dof
    N = (J / variance[:, None]).T @ J
    if np.linalg.cond(N) > 1e14:
        return None
    cov = np.linalg.inv(N)
    return 0.5 * (cov + cov.T)


def board_residuals(rig, image_points, points, x, seen, cameras) -> np.ndarray:
    """Reprojection residuals (pixels, flat) of board `points` (P, 3) moved by the pose
    ``x = (rotation vector, translation)``, in each of `cameras` (rig positions) at its `seen`
    (C, P) corners of `image_points` (C, P, 2); a point the camera cannot project counts 1000 px."""
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    p = points @ R.T + x[3:]
    return np.concatenate([np.nan_to_num(rig[c].project(p[seen[c]]) - image_points[c, seen[c]],
                                         nan=1e3).ravel() for c in cameras])


def _jacobian(X) -> np.ndarray:
    """``J = [-[X]_x, I]`` (..., 3, 6) at points X (..., 3)."""
    X = np.asarray(X, dtype=np.float64)
    J = np.zeros(X.shape + (6,))
    J[..., 0, 1], J[..., 0, 2] = X[..., 2], -X[..., 1]          # -[X]_x
    J[..., 1, 0], J[..., 1, 2] = -X[..., 2], X[..., 0]
    J[..., 2, 0], J[..., 2, 1] = X[..., 1], -X[..., 0]
    J[..., 0, 3] = J[..., 1, 4] = J[..., 2, 5] = 1.0
    return J


def lab_point_covariance(points, covariance) -> np.ndarray:
    """The lab frame's uncertainty at lab points (..., 3): covariances (..., 3, 3), square metres
    (NaN where a point is NaN).

    ``J S J^T`` is a quadratic polynomial in the point's coordinates (J is linear in them), so
    its coefficients are found once from `covariance` and every point costs two small matrix
    products, not a 3 x 6 x 6 x 3 product of its own (triangulate adds it to every point)."""
    X = np.asarray(points, dtype=np.float64)
    S = check_shape(covariance, "(6, 6)", "covariance")
    J0 = _jacobian(np.zeros(3))
    Ja = _jacobian(np.eye(3)) - J0                        # dJ / dX_a, (3, 3, 6)
    linear = Ja @ S @ J0.T                                 # (3, 3, 3): X_a (Ja S J0^T + its transpose)
    linear = linear + np.swapaxes(linear, -1, -2)
    quadratic = np.einsum("aik,kl,bjl->abij", Ja, S, Ja)   # X_a X_b Ja S Jb^T
    flat = X.reshape(-1, 3)
    pairs = (flat[:, :, None] * flat[:, None, :]).reshape(-1, 9)
    out = J0 @ S @ J0.T + (flat @ linear.reshape(3, 9) + pairs @ quadratic.reshape(9, 9)).reshape(-1, 3, 3)
    return out.reshape(X.shape[:-1] + (3, 3))


def with_lab_frame_covariance(rig, covariance):
    """The rig with every camera carrying `covariance` (or None) as its lab frame's."""
    from calibration.rig import CameraRig

    return CameraRig([c.replace(lab_frame_covariance=covariance) for c in rig])
