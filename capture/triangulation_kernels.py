"""Compiled (numba) kernels of :func:`capture.triangulation.triangulate`.

The same algorithm as the array code of :mod:`capture.triangulation` (steps 1-3 and 5 of
its method, and the refits of step 4), for rigs whose cameras all have a polynomial lens
(OpenCV's ``k1, k2, p1, p2, k3``): one point at a time in registers, without temporary
arrays; the undistortion runs camera by camera so that each camera's grid stays in cache.
The array code is the reference (tests/capture/test_triangulation_compiled.py checks that
both agree) and the fallback for the other lens models and when numba is not installed.
Each kernel's docstring names the method of the array code (``_Solver`` there) it reproduces.
``cache=True`` keeps the machine code in ``__pycache__``: it is compiled once per machine and
source version, and later processes load it.

The kernels read the cameras as rows of :func:`camera_constants` (columns named by the
``_C*`` constants below) and write into arrays the caller allocates: points (3, m),
per-view quantities (C, m) and packed symmetric 3x3 matrices (6, m) (entries 00, 01, 02,
11, 12, 22), as the array code stores them. Observations are distorted pixels
``(C, n, 2)``, NaN = unseen. Each view's residual is in pixels, weighted in the sums by its
camera's weight ``w = variance / pixel_noise^2`` (1 for every camera when their noise is
equal); the covariance is ``scale (J^T W J)^-1`` with ``scale`` that variance.
"""

from __future__ import annotations

import numpy as np

from calibration.camera import polynomial_distortion

__all__ = [
    "AVAILABLE",
    "SYM3_PAIRS",
    "adjugate_solve",
    "camera_constants",
    "cofactors",
    "finish",
    "linear_errors",
    "polynomial_lens",
    "refine",
    "solve",
    "undistort",
    "weighted_constants",
]

try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None

#: Whether the kernels are compiled (numba is installed); the functions below are None if not.
AVAILABLE = _numba is not None

#: Packed order of the unique entries (i, j) of a symmetric 3x3 matrix, as :func:`cofactors`
#: takes them.
SYM3_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def polynomial_lens(cam):
    """(k1, k2, k3, p1, p2) of a pinhole camera whose lens model has no other terms (OpenCV's
    0-, 4- and 5-coefficient models, or longer vectors whose other terms are zero), else None."""
    if cam.model != "pinhole":
        return None
    d = np.zeros(14)
    d[: cam.distortion.size] = cam.distortion
    if np.any(d[5:]):
        return None
    k1, k2, p1, p2, k3 = d[:5]
    return k1, k2, k3, p1, p2


# Formulas on scalars that the array code applies to arrays too; the kernels call their
# compiled versions (_cofactors, _adjugate_solve).
def cofactors(h00, h01, h02, h11, h12, h22):
    """Cofactors (c00, c01, c02, c11, c12, c22) and determinant of the symmetric 3x3 matrix
    with unique entries h00 .. h22."""
    c00 = h11 * h22 - h12 * h12
    c01 = h02 * h12 - h01 * h22
    c02 = h01 * h12 - h02 * h11
    c11 = h00 * h22 - h02 * h02
    c12 = h01 * h02 - h00 * h12
    c22 = h00 * h11 - h01 * h01
    return c00, c01, c02, c11, c12, c22, h00 * c00 + h01 * c01 + h02 * c02


def adjugate_solve(c00, c01, c02, c11, c12, c22, det, g0, g1, g2):
    """H^-1 g for symmetric 3x3 H from its cofactors and determinant: adjugate g / det
    (inf/NaN if H is singular)."""
    inv = 1.0 / det
    return ((c00 * g0 + c01 * g1 + c02 * g2) * inv, (c01 * g0 + c11 * g1 + c12 * g2) * inv,
            (c02 * g0 + c12 * g1 + c22 * g2) * inv)


# Columns of the per-camera parameter rows (C, _NPAR) the kernels read: R row-major, t, fx,
# fy, cx, cy, k1, k2, k3, p1, p2, the linear weight f^2 w and the camera's weight w of its
# pixel residuals (1 unless weighted_constants sets it).
_CR, _CT, _CFX, _CFY, _CCX, _CCY, _CK1, _CK2, _CK3, _CP1, _CP2, _CF2, _CW = (
    0, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22)
_NPAR = 23
# Columns of the per-camera undistortion grid rows (C, _NGRID): first node (u, v), 1 / spacing,
# nodes along u and v, offset of the camera's nodes in the concatenated (N, 2) grid, and
# whether the lens distorts at all (0/1).
_NGRID = 7


def camera_constants(cameras):
    """The kernels' camera rows (C, _NPAR) and the undistortion grids of the distorting
    cameras: grid rows (C, _NGRID) and their nodes concatenated (N, 2), for cameras that all
    have a polynomial lens (:func:`polynomial_lens`). Kept for the last few camera lists (a
    pipeline triangulates block by block)."""
    key = tuple(id(cam) for cam in cameras)
    hit = _CONSTANTS.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], cameras)):
        return hit[1:]
    C = len(cameras)
    cp = np.zeros((C, _NPAR))
    grid = np.zeros((C, _NGRID))
    nodes = []
    offset = 0
    for c, cam in enumerate(cameras):
        K = cam.matrix
        k1, k2, k3, p1, p2 = polynomial_lens(cam)
        cp[c, _CR:_CR + 9] = cam.rotation_matrix.ravel()
        cp[c, _CT:_CT + 3] = cam.translation
        cp[c, [_CFX, _CFY, _CCX, _CCY]] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        cp[c, [_CK1, _CK2, _CK3, _CP1, _CP2]] = k1, k2, k3, p1, p2
        cp[c, _CF2] = 0.5 * (K[0, 0] ** 2 + K[1, 1] ** 2)
        cp[c, _CW] = 1.0
        if any((k1, k2, k3, p1, p2)):
            # Camera.undistort_rows starts Newton from this grid of exact inverses (cached
            # on the camera); the kernel starts from the same one.
            u0, v0, inv_step, nu, nv, nx, ny = cam._undistort_grid
            grid[c] = u0, v0, inv_step, nu, nv, offset, 1.0
            nodes.append(np.stack([nx, ny], axis=-1))
            offset += nx.size
    nodes = np.ascontiguousarray(np.concatenate(nodes)) if nodes else np.zeros((1, 2))
    if len(_CONSTANTS) >= 8:
        _CONSTANTS.pop(next(iter(_CONSTANTS)))
    # the entry holds the cameras, so their ids are not reused while it exists
    _CONSTANTS[key] = (tuple(cameras), cp, grid, nodes)
    return cp, grid, nodes


# Constants of the kernels for recent camera lists (camera_constants).
_CONSTANTS = {}


def weighted_constants(cp, weights):
    """A copy of the camera rows `cp` (:func:`camera_constants`) whose cameras' pixel residuals
    are weighted by `weights` (C,) in the Gauss-Newton sums and in the linear estimate
    (``variance / pixel_noise^2`` of each camera)."""
    out = np.array(cp, dtype=np.float64, copy=True)
    w = np.asarray(weights, dtype=np.float64)
    out[:, _CF2] *= w
    out[:, _CW] = w
    return out


def _lens_source(cp, c):
    """(fx, fy, k1, k2, k3, p1, p2) of camera c."""
    return (cp[c, _CFX], cp[c, _CFY], cp[c, _CK1], cp[c, _CK2], cp[c, _CK3], cp[c, _CP1],
            cp[c, _CP2])


def _residual_source(cp, c, X0, X1, X2, u, v, jacobian):
    """Projected minus observed pixel (u, v) of lab point X in camera c, and if `jacobian` its
    lab derivatives (du/dX0..2, dv/dX0..2); NaN if z_cam <= 0."""
    xc = cp[c, _CR] * X0 + cp[c, _CR + 1] * X1 + cp[c, _CR + 2] * X2 + cp[c, _CT]
    yc = cp[c, _CR + 3] * X0 + cp[c, _CR + 4] * X1 + cp[c, _CR + 5] * X2 + cp[c, _CT + 1]
    zc = cp[c, _CR + 6] * X0 + cp[c, _CR + 7] * X1 + cp[c, _CR + 8] * X2 + cp[c, _CT + 2]
    iz = 1.0 / zc if zc > 0 else np.nan
    x = xc * iz
    y = yc * iz
    fx, fy, k1, k2, k3, p1, p2 = _lens(cp, c)
    xd, yd, _, j00, j01, j11 = _distort(x, y, k1, k2, k3, p1, p2, jacobian)
    ru = fx * xd - (u - cp[c, _CCX])
    rv = fy * yd - (v - cp[c, _CCY])
    if not jacobian:
        return ru, rv, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    su = fx * iz
    sv = fy * iz
    a0u = j00 * su
    a1u = j01 * su
    a0v = j01 * sv
    a1v = j11 * sv
    # lab rows of d(x, y): (R[0] - x R[2]) / z and (R[1] - y R[2]) / z (the 1/z is in a)
    b10 = cp[c, _CR] - x * cp[c, _CR + 6]
    b11 = cp[c, _CR + 1] - x * cp[c, _CR + 7]
    b12 = cp[c, _CR + 2] - x * cp[c, _CR + 8]
    b20 = cp[c, _CR + 3] - y * cp[c, _CR + 6]
    b21 = cp[c, _CR + 4] - y * cp[c, _CR + 7]
    b22 = cp[c, _CR + 5] - y * cp[c, _CR + 8]
    return (ru, rv, a0u * b10 + a1u * b20, a0u * b11 + a1u * b21, a0u * b12 + a1u * b22,
            a0v * b10 + a1v * b20, a0v * b11 + a1v * b21, a0v * b12 + a1v * b22)


def _linear_point_source(xs, ys, w, used, cp, j, X0, X1, X2, depth):
    """Weighted inhomogeneous DLT of point j (_Solver._linear) from normalised xs, ys (C, n).
    Each view gives ``(x R[2] - R[0]) . X = t0 - x t2`` and ``(y R[2] - R[1]) . X = t1 - y t2``,
    weighted by w[c, j] (0 = unused) if `w` has the shape of xs, else used views by f^2 and,
    if `depth`, divided by z_cam^2 at (X0, X1, X2) (_Solver._depth_weights)."""
    h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = 0.0
    weighted = w.shape == xs.shape
    for c in range(xs.shape[0]):
        r20 = cp[c, _CR + 6]
        r21 = cp[c, _CR + 7]
        r22 = cp[c, _CR + 8]
        t2 = cp[c, _CT + 2]
        if weighted:
            wc = w[c, j]
            if wc == 0.0:
                continue
        else:
            if not used[c, j]:
                continue
            wc = cp[c, _CF2]
            if depth:
                z = r20 * X0 + r21 * X1 + r22 * X2 + t2
                if z > 0:
                    wc = wc / (z * z)
        x = xs[c, j]
        y = ys[c, j]
        a0 = x * r20 - cp[c, _CR]
        a1 = x * r21 - cp[c, _CR + 1]
        a2 = x * r22 - cp[c, _CR + 2]
        b = cp[c, _CT] - x * t2
        e0 = y * r20 - cp[c, _CR + 3]
        e1 = y * r21 - cp[c, _CR + 4]
        e2 = y * r22 - cp[c, _CR + 5]
        f = cp[c, _CT + 1] - y * t2
        h00 += wc * (a0 * a0 + e0 * e0)
        h01 += wc * (a0 * a1 + e0 * e1)
        h02 += wc * (a0 * a2 + e0 * e2)
        h11 += wc * (a1 * a1 + e1 * e1)
        h12 += wc * (a1 * a2 + e1 * e2)
        h22 += wc * (a2 * a2 + e2 * e2)
        g0 += wc * (a0 * b + e0 * f)
        g1 += wc * (a1 * b + e1 * f)
        g2 += wc * (a2 * b + e2 * f)
    c00, c01, c02, c11, c12, c22, det = _cofactors(h00, h01, h02, h11, h12, h22)
    return _adjugate_solve(c00, c01, c02, c11, c12, c22, det, g0, g1, g2)


def _gauss_newton_point_source(j, X0, X1, X2, obs, j0, used, cp, max_iter, tol, rj, err2,
                               hess):
    """_Solver._gauss_newton of point j from (X0, X1, X2): writes err2[:, j] (linearised over
    the final update if it converged, else at the last iterate before the update) and
    hess[:, j], returns the point and whether it converged (a NaN point if an update is not
    finite). Its observations are obs[:, j0 + j]; rj (C, 9) is scratch: residuals, Jacobian
    rows and squared error of each view."""
    C = obs.shape[0]
    h00 = h01 = h02 = h11 = h12 = h22 = 0.0
    converged = False
    for _ in range(max_iter):
        h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = 0.0
        for c in range(C):
            ru, rv, a0, a1, a2, b0, b1, b2 = _residual(cp, c, X0, X1, X2, obs[c, j0 + j, 0],
                                                       obs[c, j0 + j, 1], True)
            e2 = ru * ru + rv * rv
            rj[c, 0] = ru
            rj[c, 1] = rv
            rj[c, 2] = a0
            rj[c, 3] = a1
            rj[c, 4] = a2
            rj[c, 5] = b0
            rj[c, 6] = b1
            rj[c, 7] = b2
            rj[c, 8] = e2
            if used[c, j] and np.isfinite(e2):
                wc = cp[c, _CW]
                h00 += wc * (a0 * a0 + b0 * b0)
                h01 += wc * (a0 * a1 + b0 * b1)
                h02 += wc * (a0 * a2 + b0 * b2)
                h11 += wc * (a1 * a1 + b1 * b1)
                h12 += wc * (a1 * a2 + b1 * b2)
                h22 += wc * (a2 * a2 + b2 * b2)
                g0 += wc * (a0 * ru + b0 * rv)
                g1 += wc * (a1 * ru + b1 * rv)
                g2 += wc * (a2 * ru + b2 * rv)
        c00, c01, c02, c11, c12, c22, det = _cofactors(h00, h01, h02, h11, h12, h22)
        d0, d1, d2 = _adjugate_solve(c00, c01, c02, c11, c12, c22, det, g0, g1, g2)
        # size of the update in pixels, |W^1/2 J d| = sqrt(d . J^T W J d) = sqrt(d . g)
        step2 = np.abs(d0 * g0 + d1 * g1 + d2 * g2)
        if not np.isfinite(step2):
            X0 = X1 = X2 = np.nan
            break
        X0 -= d0
        X1 -= d1
        X2 -= d2
        if np.sqrt(step2) <= tol:
            for c in range(C):      # errors at the updated point, to first order
                ru = rj[c, 0] - (rj[c, 2] * d0 + rj[c, 3] * d1 + rj[c, 4] * d2)
                rv = rj[c, 1] - (rj[c, 5] * d0 + rj[c, 6] * d1 + rj[c, 7] * d2)
                rj[c, 8] = ru * ru + rv * rv
            converged = True
            break
    for c in range(C):
        err2[c, j] = rj[c, 8]
    hess[0, j] = h00
    hess[1, j] = h01
    hess[2, j] = h02
    hess[3, j] = h11
    hess[4, j] = h12
    hess[5, j] = h22
    return X0, X1, X2, converged


def _undistort_newton_source(cp, c, x, y, u, v, tol, max_iter):
    """Camera._newton_undistort of one pixel (u, v) of a polynomial lens from (x, y), whose
    residual is not within `tol`: the root (NaN if none within `max_iter` iterations, or a
    spurious one with a radial factor or Jacobian determinant <= 0)."""
    fx, fy, k1, k2, k3, p1, p2 = _lens(cp, c)
    cx = cp[c, _CCX]
    cy = cp[c, _CCY]
    for it in range(max_iter + 1):
        xd, yd, rad, d00, d01, d11 = _distort(x, y, k1, k2, k3, p1, p2, True)
        ru = fx * xd + cx - u
        rv = fy * yd + cy - v
        j00 = fx * d00          # pixel Jacobian d(u, v)/d(x, y)
        j01 = fx * d01
        j10 = fy * d01
        j11 = fy * d11
        det = j00 * j11 - j01 * j10
        if it > 0 and abs(ru) <= tol and abs(rv) <= tol:
            if det > 0 and rad > 0:
                return x, y
            return np.nan, np.nan
        if it == max_iter or not np.isfinite(det):
            return np.nan, np.nan
        inv = 1.0 / det
        x = x - (j11 * ru - j01 * rv) * inv
        y = y - (j00 * rv - j10 * ru) * inv
    return np.nan, np.nan


def _undistort_source(obs, j0, cp, grid, g2, tol, xs, ys, valid):
    """Camera.undistort_rows of every view of obs[:, j0:j0 + m] into xs, ys (C, m) (0 where not
    valid): the bilinear start in the camera's grid of exact inverses, accepted when it is
    within `tol` pixels (the common case), else Newton's method."""
    C, m = xs.shape
    for c in range(C):
        fx, fy, k1, k2, k3, p1, p2 = _lens(cp, c)
        ifx = 1.0 / fx
        ify = 1.0 / fy
        cx = cp[c, _CCX]
        cy = cp[c, _CCY]
        distorting = grid[c, 6] != 0.0
        u0 = grid[c, 0]
        v0 = grid[c, 1]
        inv_step = grid[c, 2]
        nu = int(grid[c, 3])
        hi_u = grid[c, 3] - 2.0
        hi_v = grid[c, 4] - 2.0
        off = int(grid[c, 5])
        for j in range(m):
            u = obs[c, j0 + j, 0]
            v = obs[c, j0 + j, 1]
            x = (u - cx) * ifx
            y = (v - cy) * ify
            if not (np.isfinite(x) and np.isfinite(y)):
                valid[c, j] = False
                xs[c, j] = 0.0
                ys[c, j] = 0.0
                continue
            if distorting:
                gu = (u - u0) * inv_step
                gv = (v - v0) * inv_step
                iu = int(min(max(gu, 0.0), hi_u))
                iv = int(min(max(gv, 0.0), hi_v))
                a = gu - iu
                b = gv - iv
                k = off + iv * nu + iu
                x00 = g2[k, 0]
                x01 = g2[k + 1, 0]
                x10 = g2[k + nu, 0]
                x11 = g2[k + nu + 1, 0]
                y00 = g2[k, 1]
                y01 = g2[k + 1, 1]
                y10 = g2[k + nu, 1]
                y11 = g2[k + nu + 1, 1]
                sx = x00 + a * (x01 - x00) + b * (x10 - x00) + a * b * (x11 - x10 - x01 + x00)
                sy = y00 + a * (y01 - y00) + b * (y10 - y00) + a * b * (y11 - y10 - y01 + y00)
                if np.isfinite(sx) and np.isfinite(sy):
                    x = sx
                    y = sy
                xd, yd, rad, _, _, _ = _distort(x, y, k1, k2, k3, p1, p2, False)
                ru = fx * xd + cx - u
                rv = fy * yd + cy - v
                if not (abs(ru) <= tol and abs(rv) <= tol and rad > 0):
                    x, y = _undistort_newton(cp, c, x, y, u, v, tol, 50)
            ok = np.isfinite(x) and np.isfinite(y)
            valid[c, j] = ok
            xs[c, j] = x if ok else 0.0
            ys[c, j] = y if ok else 0.0


def _set_nan_source(j, X, err2, hess):
    """Point j is not triangulated: NaN point, errors and J^T J."""
    for c in range(err2.shape[0]):
        err2[c, j] = np.nan
    for q in range(6):
        hess[q, j] = np.nan
    X[0, j] = X[1, j] = X[2, j] = np.nan


def _solve_source(obs, j0, xs, ys, valid, cp, min_cameras, max_iter, tol, thr2,
                         X, used, err2, hess, conv):
    """_Solver.solve's two-pass linear estimate and Gauss-Newton of every point of
    obs[:, j0:j0 + m] (undistorted: xs, ys, valid (C, m)), into X (3, m),
    used (C, m), err2 (C, m), hess (6, m), conv (m,). Returns the number of points with 3 or
    more views of which one is off by more than sqrt(thr2) pixels of the least noisy camera
    (squared error times the camera's weight; not counted if thr2 < 0)."""
    C, m = xs.shape
    rj = np.empty((C, 9))
    none = np.empty((0, 0))
    flagged = 0
    for j in range(m):
        count = 0
        for c in range(C):
            used[c, j] = valid[c, j]
            count += valid[c, j]
        conv[j] = False
        if count < min_cameras:
            for c in range(C):
                used[c, j] = False
            _set_nan(j, X, err2, hess)
            continue
        X0, X1, X2 = _linear_point(xs, ys, none, used, cp, j, 0.0, 0.0, 0.0, False)
        # f^2 / z^2 weights from the first estimate
        X0, X1, X2 = _linear_point(xs, ys, none, used, cp, j, X0, X1, X2, True)
        if not (np.isfinite(X0) and np.isfinite(X1) and np.isfinite(X2)):
            _set_nan(j, X, err2, hess)
            continue
        X0, X1, X2, conv[j] = _gauss_newton_point(j, X0, X1, X2, obs, j0, used, cp, max_iter,
                                                  tol, rj, err2, hess)
        X[0, j] = X0
        X[1, j] = X1
        X[2, j] = X2
        if thr2 >= 0 and count >= 3:
            for c in range(C):
                if used[c, j] and not err2[c, j] * cp[c, _CW] <= thr2:
                    flagged += 1
                    break
    return flagged


def _refine_source(xs, ys, w, obs, used, cp, max_iter, tol, X, err2, hess, conv):
    """Linear estimate with weights w (C, m) (0 = unused), then Gauss-Newton on the used
    views, of every point (the refit after an outlying view is dropped)."""
    C, m = xs.shape
    rj = np.empty((C, 9))
    for j in range(m):
        X0, X1, X2 = _linear_point(xs, ys, w, used, cp, j, 0.0, 0.0, 0.0, False)
        conv[j] = False
        if not (np.isfinite(X0) and np.isfinite(X1) and np.isfinite(X2)):
            _set_nan(j, X, err2, hess)
            continue
        X0, X1, X2, conv[j] = _gauss_newton_point(j, X0, X1, X2, obs, 0, used, cp, max_iter,
                                                  tol, rj, err2, hess)
        X[0, j] = X0
        X[1, j] = X1
        X[2, j] = X2


def _linear_errors_source(xs, ys, w, valid, obs, cp, e2):
    """Squared pixel errors e2 (C, m) of every view at the linear estimate with weights w."""
    C, m = xs.shape
    for j in range(m):
        X0, X1, X2 = _linear_point(xs, ys, w, valid, cp, j, 0.0, 0.0, 0.0, False)
        for c in range(C):
            ru, rv, _, _, _, _, _, _ = _residual(cp, c, X0, X1, X2, obs[c, j, 0], obs[c, j, 1],
                                                 False)
            e2[c, j] = ru * ru + rv * rv


def _finish_source(X, err2, hess, conv, used, valid, min_cameras, scale, j0,
                          points, rms, used_out, cov, view_err):
    """_Solver._finish: views projecting to NaN are not used; points with fewer than
    min_cameras views or not finite are NaN; points (m, 3), rms (m,), covariance
    scale H^-1 (m, 3, 3) and view errors (C, m), written at j0 + j of points, rms, used_out,
    cov and view_err. Returns the number of unconverged points."""
    C, m = err2.shape
    unconverged = 0
    for j in range(m):
        n_used = 0
        s = 0.0
        for c in range(C):
            u = used[c, j] and np.isfinite(err2[c, j])
            used_out[c, j0 + j] = u
            if u:
                n_used += 1
                s += err2[c, j]
        ok = (n_used >= min_cameras and np.isfinite(X[0, j]) and np.isfinite(X[1, j])
              and np.isfinite(X[2, j]))
        if not ok:
            for c in range(C):
                used_out[c, j0 + j] = False
                view_err[c, j0 + j] = np.nan
            rms[j0 + j] = np.nan
            for k in range(3):
                points[j0 + j, k] = np.nan
                for i in range(3):
                    cov[j0 + j, k, i] = np.nan
            continue
        unconverged += not conv[j]
        for k in range(3):
            points[j0 + j, k] = X[k, j]
        rms[j0 + j] = np.sqrt(s / n_used)
        for c in range(C):
            view_err[c, j0 + j] = np.sqrt(err2[c, j]) if valid[c, j] else np.nan
        c00, c01, c02, c11, c12, c22, det = _cofactors(hess[0, j], hess[1, j], hess[2, j],
                                                       hess[3, j], hess[4, j], hess[5, j])
        inv = scale / det if det != 0 else np.nan
        cov[j0 + j, 0, 0] = c00 * inv
        cov[j0 + j, 0, 1] = cov[j0 + j, 1, 0] = c01 * inv
        cov[j0 + j, 0, 2] = cov[j0 + j, 2, 0] = c02 * inv
        cov[j0 + j, 1, 1] = c11 * inv
        cov[j0 + j, 1, 2] = cov[j0 + j, 2, 1] = c12 * inv
        cov[j0 + j, 2, 2] = c22 * inv
    return unconverged


if _numba is not None:  # pragma: no branch
    # fused multiply-add allowed (round-off only); no other fast-math (NaN marks unseen views)
    _JIT_OPTIONS = dict(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
    _jit = _numba.njit(**_JIT_OPTIONS)
    _inline = _numba.njit(inline="always", **_JIT_OPTIONS)
    # The small formulas are compiled on their own and inlined by LLVM, not in numba's IR
    # (which would compile more slowly for the same machine code).
    _cofactors = _jit(cofactors)
    _adjugate_solve = _jit(adjugate_solve)
    _lens = _jit(_lens_source)
    _distort = _jit(polynomial_distortion)
    _residual = _inline(_residual_source)
    _linear_point = _inline(_linear_point_source)
    _gauss_newton_point = _inline(_gauss_newton_point_source)
    _set_nan = _jit(_set_nan_source)
    _undistort_newton = _jit(_undistort_newton_source)
    undistort = _jit(_undistort_source)
    solve = _jit(_solve_source)
    refine = _jit(_refine_source)
    linear_errors = _jit(_linear_errors_source)
    finish = _jit(_finish_source)
else:  # pragma: no cover
    undistort = solve = refine = linear_errors = finish = None
