"""Multi-camera triangulation of 2D observations into lab points, with uncertainty.

Method (Hartley & Zisserman 2004, ch. 12 and appendix 6; Triggs et al. 2000)
----------------------------------------------------------------------------
1. **Undistort** every observation with :meth:`calibration.Camera.undistort` (Newton on the
   full lens model to an explicit pixel tolerance) into normalised image coordinates.
2. **Linear estimate** (DLT): each view gives two equations ``x (P3 . X) - P1 . X = 0``,
   ``y (P3 . X) - P2 . X = 0`` with ``P = [R | t]``. They are weighted by ``f / z_cam`` so that
   the algebraic residual approximates the pixel residual (two passes: the depths come from
   the first), and solved for ``X = (x, y, z, 1)`` (the inhomogeneous DLT, H&Z 12.2; a lab
   point is never at infinity). The normal equations of all points are assembled with one
   matrix product and solved in closed form (batched 3x3); there is no loop over points. (The
   homogeneous form, a batched eigen-decomposition of 4x4 systems, costs about 10x more in
   numpy, 170 ms per 100,000 points, and gains nothing as Gauss-Newton follows.)
3. **Gauss-Newton** on the pixel reprojection error ``sum_views |project(X) - observed|^2``
   with the analytic Jacobian of :meth:`Camera.project` (the maximum-likelihood estimate
   under isotropic Gaussian pixel noise), until the update of every point moves its
   reprojections by less than ``tol_px`` (``|J delta|`` over the views used).
4. **Outlier views**: with 3 or more views, a point whose worst view is off by more than
   ``outlier_threshold`` pixels has each view left out in turn (linear estimate without it);
   the view whose removal best explains the others is dropped and the point refined again,
   repeated while the point still has an outlying view and 3 or more views.
5. **Covariance** ``pixel_noise^2 (J^T J)^-1`` from the Jacobian of the views used at the
   solution: the Cramér-Rao bound for Gaussian pixel noise of that standard deviation, and to
   first order the covariance of the estimate.

Conventions: observations are distorted pixels ``(n_cams, ..., 2)`` (x = column, y = row),
cameras in rig order, NaN = unseen; points are lab metres; NaN = not triangulated.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from calibration.rig import CameraRig
from kinematics.validation import MarkerlabError, ShapeError, check_shape

__all__ = ["Triangulation", "triangulate"]

# Points are processed in blocks of this many so that the temporaries stay in cache.
_BLOCK = 8192


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Result of :func:`triangulate`.

    Attributes
    ----------
    points : ndarray of shape (..., 3)
        Lab coordinates, metres; NaN where fewer than ``min_cameras`` views were usable.
    reprojection_error : ndarray of shape (...)
        RMS over the views used of the Euclidean pixel error ``|project(point) - observed|``,
        pixels; NaN where `points` is NaN.
    n_cameras : ndarray of int of shape (...)
        Number of views used (0 where `points` is NaN).
    used : ndarray of bool of shape (n_cams, ...)
        Which views were used; seen views not used were rejected as outliers.
    covariance : ndarray of shape (..., 3, 3)
        ``pixel_noise^2 (J^T J)^-1``, square metres; NaN where `points` is NaN.
    view_error : ndarray of shape (n_cams, ...)
        Pixel error of every seen view at the final point (used or not), pixels; NaN if unseen.
    pixel_noise : float
        The pixel standard deviation the covariance assumes, pixels.
    """

    points: np.ndarray
    reprojection_error: np.ndarray
    n_cameras: np.ndarray
    used: np.ndarray
    covariance: np.ndarray
    view_error: np.ndarray
    pixel_noise: float

    def __post_init__(self):
        for name in ("points", "reprojection_error", "n_cameras", "used", "covariance", "view_error"):
            getattr(self, name).setflags(write=False)

    @property
    def uncertainty(self) -> np.ndarray:
        """RMS 3D uncertainty ``sqrt(trace(covariance))`` (...), metres (x 1000 for mm)."""
        return np.sqrt(np.trace(self.covariance, axis1=-2, axis2=-1))


def triangulate(rig: CameraRig, observations, *, min_cameras: int = 2, pixel_noise: float = 0.5,
                outlier_threshold: float | None = 10.0, max_iter: int = 10, tol_px: float = 1e-3,
                undistort_tol_px: float = 0.01) -> Triangulation:
    """Triangulate distorted pixel observations from a calibrated rig.

    Parameters
    ----------
    rig : CameraRig
        The cameras, in the order of `observations`' first axis.
    observations : array_like of shape (n_cams, ..., 2)
        Distorted pixel coordinates ``(x, y)`` = (column, row) of each point in each camera,
        e.g. ``(n_cams, n_frames, n_markers, 2)``. NaN (either coordinate) = unseen.
    min_cameras : int
        Fewest views a point needs (at least 2); points with fewer are NaN.
    pixel_noise : float
        Standard deviation of the observation noise, pixels, for the covariance.
    outlier_threshold : float or None
        A view whose pixel error exceeds this (pixels) is rejected when the point has 3 or
        more views; None keeps every view.
    max_iter : int
        Gauss-Newton iterations at most.
    tol_px : float
        Gauss-Newton stops for a point once its update moves the reprojections by less than
        this, pixels (``sqrt(delta^T J^T J delta)``: a tolerance in units of the measurement,
        so equally strict for well and poorly conditioned points). The update is applied and
        the iteration contracts, so the default 1e-3 px leaves the point within 1e-3 standard
        deviations of full convergence (nanometres with four or more views).
    undistort_tol_px : float
        Pixel tolerance of the undistortion (step 1). It only seeds the linear estimate:
        Gauss-Newton works on the distorted pixels themselves, so the result does not depend
        on it.

    Returns
    -------
    Triangulation

    Raises
    ------
    ShapeError
        `observations` is not ``(len(rig), ..., 2)``.
    MarkerlabError
        Invalid options.

    Notes
    -----
    The covariance is evaluated at the last Gauss-Newton iterate, within `tol_px` of the
    returned point; the pixel errors at the returned point (to first order in that last update).
    """
    if not isinstance(rig, CameraRig):
        raise MarkerlabError(f"Expected `rig` to be a CameraRig, got {type(rig).__name__}. "
                             "Load one with CameraRig.load(path).")
    obs = check_shape(observations, "(..., 2)", "observations")
    n_cams = len(rig)
    if obs.ndim < 2 or obs.shape[0] != n_cams:
        raise ShapeError(f"Expected `observations` to have shape (n_cams, ..., 2) with n_cams = "
                         f"{n_cams} (the rig's cameras {list(rig.names)}), got {obs.shape}. "
                         "Put the camera axis first, in rig order.")
    if isinstance(min_cameras, bool) or not isinstance(min_cameras, int | np.integer) or min_cameras < 2:
        raise MarkerlabError(f"Expected `min_cameras` to be an integer >= 2, got {min_cameras!r}.")
    if not (np.isfinite(pixel_noise) and pixel_noise > 0):
        raise MarkerlabError(f"Expected `pixel_noise` > 0 pixels, got {pixel_noise!r}.")
    if outlier_threshold is not None and not outlier_threshold > 0:
        raise MarkerlabError(f"Expected `outlier_threshold` > 0 pixels or None, got "
                             f"{outlier_threshold!r}.")

    if not tol_px > 0:
        raise MarkerlabError(f"Expected `tol_px` > 0 pixels, got {tol_px!r}.")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 1:
        raise MarkerlabError(f"Expected `max_iter` to be an integer >= 1, got {max_iter!r}.")

    batch = obs.shape[1:-1]
    flat = obs.reshape(n_cams, -1, 2)
    n = flat.shape[1]
    points = np.full((n, 3), np.nan)
    rms = np.full(n, np.nan)
    used = np.zeros((n_cams, n), dtype=bool)
    hess = np.full((n, 6), np.nan)
    view_err = np.full((n_cams, n), np.nan)
    solver = _Solver(rig, min_cameras, outlier_threshold, max_iter, tol_px, undistort_tol_px)
    for start in range(0, n, _BLOCK):
        sl = slice(start, min(start + _BLOCK, n))
        points[sl], rms[sl], used[:, sl], hess[sl], view_err[:, sl] = solver.solve(flat[:, sl])

    if solver.unconverged:
        warnings.warn(f"{solver.unconverged} of {n} points still moved by more than tol_px = "
                      f"{tol_px} px after max_iter = {max_iter} Gauss-Newton iterations; their last "
                      "iterate is returned. A tol_px near floating-point round-off (< 1e-8 px) "
                      "cannot be met; otherwise check the calibration.", stacklevel=2)
    cov = _symmetric_inverse(hess) * pixel_noise ** 2
    n_used = used.sum(axis=0)
    return Triangulation(
        points=points.reshape(batch + (3,)),
        reprojection_error=rms.reshape(batch),
        n_cameras=n_used.reshape(batch),
        used=used.reshape((n_cams,) + batch),
        covariance=cov.reshape(batch + (3, 3)),
        view_error=view_err.reshape((n_cams,) + batch),
        pixel_noise=float(pixel_noise),
    )


def _cofactors(h):
    """Cofactors (c00, c01, c02, c11, c12, c22) and determinant of packed symmetric 3x3 H."""
    h00, h01, h02, h11, h12, h22 = h
    c00 = h11 * h22 - h12 * h12
    c01 = h02 * h12 - h01 * h22
    c02 = h01 * h12 - h02 * h11
    c11 = h00 * h22 - h02 * h02
    c12 = h01 * h02 - h00 * h12
    c22 = h00 * h11 - h01 * h01
    det = h00 * c00 + h01 * c01 + h02 * c02
    return (c00, c01, c02, c11, c12, c22), det


def _solve_sym3(h, g):
    """Solve H x = g for symmetric 3x3 H given as (h00, h01, h02, h11, h12, h22); batched."""
    (c00, c01, c02, c11, c12, c22), det = _cofactors(h)
    g0, g1, g2 = g
    with np.errstate(divide="ignore", invalid="ignore"):   # singular systems give inf/NaN
        inv = 1.0 / det
        return ((c00 * g0 + c01 * g1 + c02 * g2) * inv,
                (c01 * g0 + c11 * g1 + c12 * g2) * inv,
                (c02 * g0 + c12 * g1 + c22 * g2) * inv)


def _symmetric_inverse(h):
    """(n, 6) packed symmetric matrices -> (n, 3, 3) inverses (NaN if singular or NaN)."""
    c, det = _cofactors(h.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(det != 0, 1.0 / det, np.nan)
    out = np.empty((len(h), 3, 3))
    for (i, j), cij in zip(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), c):
        out[:, i, j] = cij * inv
        out[:, j, i] = out[:, i, j]
    return out


class _Solver:
    """Per-rig constants and the block solver. Arrays are stored as rows: points (3, n),
    per-view quantities (n_cams, n), packed symmetric matrices (6, n)."""

    def __init__(self, rig, min_cameras, outlier_threshold, max_iter, tol, undistort_tol_px):
        self.cameras = list(rig)
        self.min_cameras = min_cameras
        self.threshold = outlier_threshold
        self.max_iter = max_iter
        self.tol = tol
        self.undistort_tol_px = undistort_tol_px
        self.unconverged = 0          # points still moving by more than tol_px after max_iter
        # Linear system: for view features (w r2, w x, w y, w) the normal matrix entries
        # (00, 01, 02, 11, 12, 22) and right-hand side (0, 1, 2), per camera, so that the
        # systems of all points are one matrix product.
        blocks = []
        focal2 = []
        iu = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
        for cam in self.cameras:
            r1, r2, r3 = cam.rotation_matrix
            t1, t2, t3 = cam.translation
            mats = [np.outer(r3, r3), -(np.outer(r3, r1) + np.outer(r1, r3)),
                    -(np.outer(r3, r2) + np.outer(r2, r3)), np.outer(r1, r1) + np.outer(r2, r2)]
            vecs = [t3 * r3, -(t1 * r3 + t3 * r1), -(t2 * r3 + t3 * r2), t1 * r1 + t2 * r2]
            blocks.append(np.stack([np.concatenate([m[iu], -v]) for m, v in zip(mats, vecs)]))
            focal2.append(0.5 * (cam.matrix[0, 0] ** 2 + cam.matrix[1, 1] ** 2))
        self.blocks_t = np.ascontiguousarray(np.concatenate(blocks).T)   # (9, 4 n_cams)
        self.focal2 = np.array(focal2)[:, None]                          # (n_cams, 1)
        self.R3 = np.stack([c.rotation_matrix[2] for c in self.cameras])  # (n_cams, 3)
        self.t3 = np.array([c.translation[2] for c in self.cameras])[:, None]

    # ---------------------------------------------------------------- linear
    def _linear(self, xs, ys, w):
        """Weighted inhomogeneous DLT: xs, ys (C, n) normalised coordinates (0 where unseen),
        w (C, n) weights (0 where unused) -> points (3, n)."""
        C, n = xs.shape
        F = np.empty((C, 4, n))
        np.multiply(w, xs, out=F[:, 1])
        np.multiply(w, ys, out=F[:, 2])
        F[:, 0] = F[:, 1] * xs + F[:, 2] * ys
        F[:, 3] = w
        sys = self.blocks_t @ F.reshape(4 * C, n)          # (9, n)
        return np.stack(_solve_sym3(sys[:6], sys[6:]))

    def _depth_weights(self, X, fallback):
        """f^2 / z_cam^2 (C, n) at points X (3, n): makes the algebraic error pixel-like."""
        z = self.R3 @ X + self.t3
        with np.errstate(divide="ignore", invalid="ignore"):
            w = self.focal2 / (z * z)
        return np.where(z > 0, w, fallback)      # NaN or behind a camera: fallback

    def _linear_two_pass(self, xs, ys, used):
        w0 = np.where(used, self.focal2, 0.0)
        X = self._linear(xs, ys, w0)
        return self._linear(xs, ys, np.where(used, self._depth_weights(X, self.focal2), 0.0))

    # ---------------------------------------------------------------- refinement
    def _gauss_newton(self, X, obs_u, obs_v, used):
        """Refine X (3, n) on the pixel error of the used views.

        Returns X, the per-view squared pixel errors (C, n) at X (linearised over the last
        update, which is below `tol_px`), packed ``J^T J`` (6, n) at the last iterate before that
        update, and a convergence mask (n,).
        """
        n = X.shape[1]
        C = len(self.cameras)
        X = X.copy()
        err2 = np.full((C, n), np.nan)
        hess = np.full((6, n), np.nan)
        converged = np.zeros(n, dtype=bool)
        active = np.flatnonzero(np.all(np.isfinite(X), axis=0))
        everyone = active.size == n
        for _ in range(self.max_iter):
            if active.size == 0:
                break
            if everyone:
                P = X.copy()
                ou, ov, ua_all = obs_u, obs_v, used
            else:
                P = X[:, active]
                ou, ov, ua_all = obs_u[:, active], obs_v[:, active], used[:, active]
            m = P.shape[1]
            h = np.zeros((6, m))
            g = np.zeros((3, m))
            e2 = np.empty((C, m))
            parts = []
            for c, cam in enumerate(self.cameras):
                u, v, Ju, Jv = cam.project_rows(P, jacobian=True)
                ru = u - ou[c]
                rv = v - ov[c]
                sq = ru * ru
                sq += rv * rv
                e2[c] = sq
                parts.append((ru, rv, Ju, Jv))
                ok = ua_all[c] & np.isfinite(sq)
                if not np.all(ok):
                    ru = np.where(ok, ru, 0.0)
                    rv = np.where(ok, rv, 0.0)
                    Ju = np.where(ok, Ju, 0.0)
                    Jv = np.where(ok, Jv, 0.0)
                ux, uy, uz = Ju
                vx, vy, vz = Jv
                h[0] += ux * ux + vx * vx
                h[1] += ux * uy + vx * vy
                h[2] += ux * uz + vx * vz
                h[3] += uy * uy + vy * vy
                h[4] += uy * uz + vy * vz
                h[5] += uz * uz + vz * vz
                g += Ju * ru
                g += Jv * rv
            d = np.stack(_solve_sym3(h, g))
            # size of the update in pixels: |J d| over the used views = sqrt(d . J^T J d)
            step = np.sqrt(np.abs(np.einsum("im,im->m", d, g)))
            done = step <= self.tol
            bad = ~np.isfinite(step)
            n_done = np.count_nonzero(done)
            if n_done:
                # Errors at the updated point, to first order in the (small, final) update.
                sel = slice(None) if n_done == m else np.flatnonzero(done)
                ds = d[:, sel]
                for c, (ru, rv, Ju, Jv) in enumerate(parts):
                    Ju, Jv = Ju[:, sel], Jv[:, sel]
                    ru = ru[sel] - (Ju[0] * ds[0] + Ju[1] * ds[1] + Ju[2] * ds[2])
                    rv = rv[sel] - (Jv[0] * ds[0] + Jv[1] * ds[1] + Jv[2] * ds[2])
                    e2[c, sel] = ru * ru + rv * rv
            P -= d
            if everyone:
                X = P
                err2 = e2
                hess = h
                converged |= done
                if np.any(bad):
                    X[:, bad] = np.nan
            else:
                X[:, active] = P
                err2[:, active] = e2
                hess[:, active] = h
                converged[active[done]] = True
                if np.any(bad):
                    X[:, active[bad]] = np.nan
            active = active[~(done | bad)]
            everyone = False
        return X, err2, hess, converged

    # ---------------------------------------------------------------- block driver
    def solve(self, obs):
        """obs (C, n, 2) -> points (n, 3), rms (n,), used (C, n), hess (n, 6), view error (C, n)."""
        C, n, _ = obs.shape
        obs_u = np.ascontiguousarray(obs[..., 0])
        obs_v = np.ascontiguousarray(obs[..., 1])
        xs = np.empty((C, n))
        ys = np.empty((C, n))
        for c, cam in enumerate(self.cameras):
            xs[c], ys[c] = cam.undistort_rows(obs_u[c], obs_v[c], tol_px=self.undistort_tol_px)
        valid = np.isfinite(xs) & np.isfinite(ys)
        all_valid = bool(np.all(valid))
        if not all_valid:
            xs[~valid] = 0.0
            ys[~valid] = 0.0
        used = valid.copy()
        enough = used.sum(axis=0) >= self.min_cameras
        if not np.all(enough):
            used &= enough
        X = self._linear_two_pass(xs, ys, used)
        X[:, ~enough] = np.nan
        X, err2, hess, conv = self._gauss_newton(X, obs_u, obs_v, used)

        if self.threshold is not None and C >= 3:
            X, err2, hess, conv = self._reject(X, err2, hess, conv, obs_u, obs_v, xs, ys, used)

        # Views that project to NaN at the solution (behind a camera) are not used.
        used &= np.isfinite(err2)
        n_used = used.sum(axis=0)
        ok = np.all(np.isfinite(X), axis=0) & (n_used >= self.min_cameras)
        self.unconverged += int(np.count_nonzero(ok & ~conv))
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.sqrt(np.where(used, err2, 0.0).sum(axis=0) / n_used)
        view_err = np.sqrt(err2)
        if not np.all(ok):
            used &= ok
            X[:, ~ok] = np.nan
            hess[:, ~ok] = np.nan
            rms[~ok] = np.nan
            view_err[:, ~ok] = np.nan
        if not all_valid:
            view_err[~valid] = np.nan
        return X.T, rms, used, hess.T, view_err

    def _reject(self, X, err2, hess, conv, obs_u, obs_v, xs, ys, used):
        """Drop, one at a time, the view whose removal best explains the others, for points
        with 3+ views whose worst view is off by more than the threshold."""
        thr2 = self.threshold ** 2
        C = len(self.cameras)
        for _ in range(C - 2):
            n_used = used.sum(axis=0)
            # a used view that projects to NaN (behind the camera) counts as outlying
            worst = np.max(np.where(used, np.where(np.isnan(err2), np.inf, err2), 0.0), axis=0)
            flagged = np.flatnonzero((n_used >= 3) & (worst > thr2))
            if flagged.size == 0:
                break
            u_f = used[:, flagged]
            xs_f, ys_f = xs[:, flagged], ys[:, flagged]
            ou_f, ov_f = obs_u[:, flagged], obs_v[:, flagged]
            w = self._depth_weights(X[:, flagged], self.focal2)
            # Leave each view out in turn; score = worst remaining squared error.
            score = np.full((C, flagged.size), np.inf)
            for c in range(C):
                keep = u_f.copy()
                keep[c] = False
                Xc = self._linear(xs_f, ys_f, np.where(keep, w, 0.0))
                worst_c = np.zeros(flagged.size)
                for k, cam in enumerate(self.cameras):
                    pu, pv = cam.project_rows(Xc)
                    e = (pu - ou_f[k]) ** 2 + (pv - ov_f[k]) ** 2
                    e = np.where(keep[k], e, 0.0)
                    worst_c = np.maximum(worst_c, np.where(np.isfinite(e), e, np.inf))
                score[c] = np.where(u_f[c], worst_c, np.inf)
            drop = np.argmin(score, axis=0)
            used[drop, flagged] = False
            u_f = used[:, flagged]
            Xf, e2f, hf, cf = self._gauss_newton(self._linear(xs_f, ys_f, np.where(u_f, w, 0.0)),
                                                 ou_f, ov_f, u_f)
            X[:, flagged] = Xf
            err2[:, flagged] = e2f
            hess[:, flagged] = hf
            conv[flagged] = cf
        return X, err2, hess, conv
