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
   reprojections by less than ``tol_px`` (``|J delta|`` over the views used). Cameras with a
   polynomial lens (OpenCV's ``k1, k2, p1, p2, k3``) are projected together, with their
   Jacobians, by one in-place kernel on stacked ``(n_cams, n)`` arrays (the same model as
   :meth:`Camera.project`, checked against it by the tests); the others (fisheye, rational,
   thin-prism, tilted) through :meth:`Camera.project_rows`. ``J^T J`` and ``J^T r`` are
   accumulated directly as the 6 unique entries of a symmetric 3x3 and a 3-vector, and
   solved in closed form (adjugate).
4. **Outlier views**: with 3 or more views, a point whose worst view is off by more than
   ``outlier_threshold`` pixels has each view left out in turn (linear estimate without it);
   the view whose removal best explains the others is dropped and the point refined again,
   repeated while the point still has an outlying view and 3 or more views.
5. **Covariance** ``pixel_noise^2 (J^T J)^-1`` from the Jacobian of the views used at the
   solution: the Cramér-Rao bound for Gaussian pixel noise of that standard deviation, and to
   first order the covariance of the estimate.

Compiled kernels: when every camera has a polynomial lens and numba is installed, steps 1-3
and 5 run as compiled loops over points (numba, ``cache=True``: compiled once per machine and
source version, about 10 s and as much again the first time a view is an outlier, then loaded
from ``__pycache__`` in well under a second per process), with the same model and the
same stopping rule, each point refined on its own until it converges; step 4 keeps the array
code's selection logic with compiled refits. The array code is the fallback (other lens
models, no numba) and the reference: the two agree to nanometres at the default tolerance
(the array code lets converged points take a further sub-tolerance step while other points
of the block still move) and to round-off at ``tol_px = 1e-9``.

Conventions: observations are distorted pixels ``(n_cams, ..., 2)`` (x = column, y = row),
cameras in rig order, NaN = unseen; points are lab metres; NaN = not triangulated.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from calibration.camera import polynomial_distortion
from calibration.rig import CameraRig
from kinematics.validation import MarkerlabError, ShapeError, check_shape

__all__ = ["Triangulation", "triangulate"]

# Packed order of the unique entries of a symmetric 3x3 matrix.
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

# Points are processed in blocks of this many: numpy's per-call cost is then small against
# the work, and the reused scratch buffers stay in cache (measured best of 2048-32768).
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
    points = np.empty((n, 3))
    rms = np.empty(n)
    used = np.empty((n_cams, n), dtype=bool)
    cov = np.empty((n, 3, 3))
    view_err = np.empty((n_cams, n))
    solver = _Solver(rig, min_cameras, outlier_threshold, max_iter, tol_px, undistort_tol_px,
                     pixel_noise ** 2)
    if solver.compiled:
        flat = np.ascontiguousarray(flat, dtype=np.float64)
    for start in range(0, n, _BLOCK):
        solver.solve(flat, start, min(start + _BLOCK, n), points, rms, used, cov, view_err)

    if solver.unconverged:
        warnings.warn(f"{solver.unconverged} of {n} points still moved by more than tol_px = "
                      f"{tol_px} px after max_iter = {max_iter} Gauss-Newton iterations; their last "
                      "iterate is returned. A tol_px near floating-point round-off (< 1e-8 px) "
                      "cannot be met; otherwise check the calibration.", stacklevel=2)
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


# Formulas on scalars that the array code applies to arrays too; the compiled kernels call
# their compiled versions (_cofactors, _adjugate_solve).
def _cofactors_source(h00, h01, h02, h11, h12, h22):
    """Cofactors (c00, c01, c02, c11, c12, c22) and determinant of the symmetric 3x3 matrix
    with unique entries h00 .. h22."""
    c00 = h11 * h22 - h12 * h12
    c01 = h02 * h12 - h01 * h22
    c02 = h01 * h12 - h02 * h11
    c11 = h00 * h22 - h02 * h02
    c12 = h01 * h02 - h00 * h12
    c22 = h00 * h11 - h01 * h01
    return c00, c01, c02, c11, c12, c22, h00 * c00 + h01 * c01 + h02 * c02


def _adjugate_solve_source(c00, c01, c02, c11, c12, c22, det, g0, g1, g2):
    """H^-1 g for symmetric 3x3 H from its cofactors and determinant: adjugate g / det
    (inf/NaN if H is singular)."""
    inv = 1.0 / det
    return ((c00 * g0 + c01 * g1 + c02 * g2) * inv, (c01 * g0 + c11 * g1 + c12 * g2) * inv,
            (c02 * g0 + c12 * g1 + c22 * g2) * inv)


def _solve_sym3(h, g):
    """Solve H x = g for packed symmetric (6, n) H and (3, n) g."""
    with np.errstate(divide="ignore", invalid="ignore"):   # singular systems give inf/NaN
        return _adjugate_solve_source(*_cofactors_source(*h), *g)


def _symmetric_inverse(h, scale=1.0):
    """(6, n) packed symmetric matrices -> `scale` times their (n, 3, 3) inverses (NaN if
    singular or NaN)."""
    *c, det = _cofactors_source(*h)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(det != 0, scale / det, np.nan)
    rows = np.empty((9, h.shape[1]))
    for (i, j), cij in zip(_PAIRS, c):
        np.multiply(cij, inv, out=rows[3 * i + j])
        rows[3 * j + i] = rows[3 * i + j]
    return rows.T.reshape(-1, 3, 3)


def _polynomial_lens(cam):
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



class _Solver:
    """Per-rig constants and the block solver.

    Arrays are stored as rows: points (3, n), per-view quantities (C, n), packed symmetric
    matrices (6, n), residuals (C, 2, n) and Jacobians (C, 3, 2, n) with ``J[c, k, 0]`` =
    d u_c / d p_k and ``J[c, k, 1]`` = d v_c / d p_k. Inside, the cameras are reordered so that
    those with a polynomial lens (k1, k2, k3, p1, p2) come first: their projections and
    Jacobians are evaluated together on stacked (F, n) arrays, in place, by
    :meth:`_evaluate_polynomial`; the others (fisheye, rational, thin-prism, tilted) through
    :meth:`Camera.project_rows`.
    """

    def __init__(self, rig, min_cameras, outlier_threshold, max_iter, tol, undistort_tol_px,
                 variance):
        cams = list(rig)
        lens = [_polynomial_lens(c) for c in cams]
        order = ([i for i, k in enumerate(lens) if k is not None]
                 + [i for i, k in enumerate(lens) if k is None])
        self.order = np.array(order, dtype=np.intp)       # internal camera c is rig camera order[c]
        self.reordered = order != list(range(len(cams)))
        self.cameras = [cams[i] for i in order]
        self.min_cameras = min_cameras
        self.threshold = outlier_threshold
        self.max_iter = max_iter
        self.tol = tol
        self.undistort_tol_px = undistort_tol_px
        self.variance = variance      # pixel_noise^2: covariance = variance (J^T J)^-1
        self.unconverged = 0          # points still moving by more than tol_px after max_iter
        self._buffers = {}
        self.cx = np.array([c.matrix[0, 2] for c in self.cameras])[:, None]   # (C, 1)
        self.cy = np.array([c.matrix[1, 2] for c in self.cameras])[:, None]

        # Polynomial-lens cameras, stacked: rows of R for (x_cam of every camera, then y_cam,
        # then z_cam), so that one matrix product gives all camera coordinates; and the lens
        # coefficients as (F, 1) columns.
        F = self.n_poly = sum(k is not None for k in lens)
        if F:
            fast = self.cameras[:F]
            R = np.stack([c.rotation_matrix for c in fast])                    # (F, 3, 3)
            self.R_rows = np.ascontiguousarray(R.transpose(1, 0, 2).reshape(3 * F, 3))
            self.t_rows = np.stack([c.translation for c in fast]).T.reshape(3 * F, 1).copy()
            # columns R[c, i, k] (F, 1) for the lab Jacobian; nR2 = -R[2]
            self.R0, self.R1, self.nR2 = ([R[:, i, k].reshape(F, 1) * sign for k in range(3)]
                                          for i, sign in ((0, 1.0), (1, 1.0), (2, -1.0)))
            k = np.array([lens[i] for i in order[:F]])

            def col(a):
                return np.array(a, dtype=np.float64).reshape(F, 1)

            k1, k2, k3, p1, p2 = (col(k[:, i]) for i in range(5))
            self.k1, self.k2, self.k3 = k1, k2, k3
            self.dk1, self.dk2, self.dk3 = 2.0 * k1, 4.0 * k2, 6.0 * k3       # 2 d(radial)/d(r2)
            self.tangential = bool(np.any(k[:, 3:]))
            self.p1, self.p2 = p1, p2
            self.p1_2, self.p2_2, self.p1_6, self.p2_6 = 2.0 * p1, 2.0 * p2, 6.0 * p1, 6.0 * p2
            self.fx = col([c.matrix[0, 0] for c in fast])
            self.fy = col([c.matrix[1, 1] for c in fast])

        # Linear system: for view features (w r2, w x, w y, w) the normal matrix entries
        # (00, 01, 02, 11, 12, 22) and right-hand side (0, 1, 2), per camera, so that the
        # systems of all points are one matrix product.
        blocks = []
        focal2 = []
        iu = tuple(zip(*_PAIRS))                                # upper triangle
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
        # Compiled kernels when every camera has a polynomial lens.
        self.compiled = _USE_COMPILED and _solve_kernel is not None and F == len(cams)
        if self.compiled:
            self._setup_compiled(lens)

    def _setup_compiled(self, lens):
        """Constants of the compiled kernels: camera rows (C, _NPAR) and the undistortion
        grids of the distorting cameras (C, _NGRID), their nodes concatenated (N, 2). Kept
        for the last few camera lists (a pipeline triangulates block by block)."""
        key = tuple(id(cam) for cam in self.cameras)
        hit = _CONSTANTS.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], self.cameras)):
            self.cp, self.grid, self.nodes = hit[1:]
            return
        C = len(self.cameras)
        cp = np.zeros((C, _NPAR))
        grid = np.zeros((C, _NGRID))
        nodes = []
        offset = 0
        for c, cam in enumerate(self.cameras):
            K = cam.matrix
            k1, k2, k3, p1, p2 = lens[self.order[c]]
            cp[c, _CR:_CR + 9] = cam.rotation_matrix.ravel()
            cp[c, _CT:_CT + 3] = cam.translation
            cp[c, [_CFX, _CFY, _CCX, _CCY]] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            cp[c, [_CK1, _CK2, _CK3, _CP1, _CP2]] = k1, k2, k3, p1, p2
            cp[c, _CF2] = self.focal2[c, 0]
            if any((k1, k2, k3, p1, p2)):
                # Camera.undistort_rows starts Newton from this grid of exact inverses (cached
                # on the camera); the kernel starts from the same one.
                u0, v0, inv_step, nu, nv, nx, ny = cam._undistort_grid
                grid[c] = u0, v0, inv_step, nu, nv, offset, 1.0
                nodes.append(np.stack([nx, ny], axis=-1))
                offset += nx.size
        self.cp = cp
        self.grid = grid
        self.nodes = np.ascontiguousarray(np.concatenate(nodes)) if nodes else np.zeros((1, 2))
        if len(_CONSTANTS) >= 8:
            _CONSTANTS.pop(next(iter(_CONSTANTS)))
        # the entry holds the cameras, so their ids are not reused while it exists
        _CONSTANTS[key] = (tuple(self.cameras), cp, grid, self.nodes)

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

    # ---------------------------------------------------------------- projection
    def _scratch(self, name, shape):
        """A scratch array of `shape` for `name`, reusing one buffer for every block and
        iteration (recently touched memory stays in cache; fresh arrays are slower to write)."""
        size = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.size < size:
            buf = self._buffers[name] = np.empty(size)
        return buf[:size].reshape(shape)

    def _evaluate(self, P, ouc, ovc, jacobian=True):
        """Pixel residuals of every view at points P (3, m), and their Jacobian.

        `ouc`, `ovc` (C, m) are the observed pixels minus the principal point. Returns
        r (2, C, m) = projected - observed (pixels), e2 (C, m) = |r|^2 and, if `jacobian`,
        J (3, 2, C, m) in pixels per metre (``J[k, 0, c]`` = d u_c / d p_k, ``J[k, 1, c]`` =
        d v_c / d p_k); NaN for NaN points and views behind their camera. The arrays are
        scratch buffers, valid until the next call.
        """
        C = len(self.cameras)
        F = self.n_poly
        m = P.shape[1]
        r = self._scratch("r", (2, C, m))
        J = self._scratch("J", (3, 2, C, m)) if jacobian else None
        with np.errstate(invalid="ignore", divide="ignore"):
            if F:
                self._evaluate_polynomial(P, ouc[:F], ovc[:F], r[:, :F],
                                          J[:, :, :F] if jacobian else None)
            for c in range(F, C):
                out = self.cameras[c].project_rows(P, jacobian=jacobian)
                np.subtract(out[0] - self.cx[c], ouc[c], out=r[0, c])
                np.subtract(out[1] - self.cy[c], ovc[c], out=r[1, c])
                if jacobian:
                    J[:, 0, c] = out[2]
                    J[:, 1, c] = out[3]
        e2 = np.multiply(r[0], r[0], out=self._scratch("e2", (C, m)))
        e2 += np.multiply(r[1], r[1], out=self._scratch("tmp", (C, m)))
        return r, e2, J

    def _evaluate_polynomial(self, P, ouc, ovc, r, J):
        """:meth:`_evaluate` of the F polynomial-lens cameras together, writing into r (2, F, m)
        and J (3, 2, F, m) (or None): the model of :meth:`Camera.project` for
        ``(k1, k2, p1, p2, k3)`` with its analytic Jacobian, on stacked arrays, in place in
        reused buffers."""
        F = self.n_poly
        m = P.shape[1]

        def buf(name):
            return self._scratch(name, (F, m))

        W = np.matmul(self.R_rows, P, out=self._scratch("W", (3 * F, m)))  # camera coordinates
        W += self.t_rows
        x, y, iz = W.reshape(3, F, m)
        if not np.min(iz) > 0:                   # NaN points, views on or behind the camera
            iz[~(iz > 0)] = np.nan
        np.divide(1.0, iz, out=iz)
        x *= iz
        y *= iz
        tmp = buf("t0")
        xx = np.multiply(x, x, out=buf("xx"))
        yy = np.multiply(y, y, out=buf("yy"))
        xy = np.multiply(x, y, out=buf("xy"))
        r2 = np.add(xx, yy, out=buf("r2"))
        rad = np.multiply(self.k3, r2, out=buf("rad"))
        rad += self.k2
        rad *= r2
        rad += self.k1
        rad *= r2
        rad += 1.0                               # radial factor 1 + k1 r2 + k2 r2^2 + k3 r2^3
        ru, rv = r
        np.multiply(rad, x, out=ru)
        np.multiply(rad, y, out=rv)
        if self.tangential:
            ru += np.multiply(self.p1_2, xy, out=tmp)
            ru += np.multiply(self.p2_2, xx, out=tmp)
            ru += np.multiply(self.p2, r2, out=tmp)
            rv += np.multiply(self.p2_2, xy, out=tmp)
            rv += np.multiply(self.p1_2, yy, out=tmp)
            rv += np.multiply(self.p1, r2, out=tmp)
        ru *= self.fx
        ru -= ouc
        rv *= self.fy
        rv -= ovc
        if J is None:
            return
        # d(x_distorted, y_distorted)/d(x, y) = [[j00, j01], [j01, j11]] (the radial and
        # tangential parts are symmetric), in the buffers of xx, xy and yy.
        drad = np.multiply(self.dk3, r2, out=r2)  # 2 d(radial)/d(r2)
        drad += self.dk2
        drad *= np.add(xx, yy, out=tmp)
        drad += self.dk1
        j00 = np.multiply(xx, drad, out=xx)
        j00 += rad
        j01 = np.multiply(xy, drad, out=xy)
        j11 = np.multiply(yy, drad, out=yy)
        j11 += rad
        if self.tangential:
            j00 += np.multiply(self.p1_2, y, out=tmp)
            j00 += np.multiply(self.p2_6, x, out=tmp)
            j01 += np.multiply(self.p1_2, x, out=tmp)
            j01 += np.multiply(self.p2_2, y, out=tmp)
            j11 += np.multiply(self.p1_6, y, out=tmp)
            j11 += np.multiply(self.p2_2, x, out=tmp)
        # Pixel Jacobian in the camera frame: row (a0, a1, -(a0 x + a1 y)) with
        # (a0, a1) = (fx j00, fx j01) / z for u and (fy j01, fy j11) / z for v. In the lab,
        # sum_i a_i R[i, k] = a0 b1_k + a1 b2_k with b1 = R[0] - x R[2], b2 = R[1] - y R[2].
        su = np.multiply(self.fx, iz, out=rad)
        sv = np.multiply(self.fy, iz, out=iz)
        a1u = np.multiply(j01, su, out=buf("a1u"))
        a0u = np.multiply(j00, su, out=j00)
        a0v = np.multiply(j01, sv, out=j01)
        a1v = np.multiply(j11, sv, out=j11)
        b = buf("b")
        for k in range(3):
            Ju, Jv = J[k]
            np.multiply(x, self.nR2[k], out=b)
            b += self.R0[k]
            np.multiply(a0u, b, out=Ju)
            np.multiply(a0v, b, out=Jv)
            np.multiply(y, self.nR2[k], out=b)
            b += self.R1[k]
            Ju += np.multiply(a1u, b, out=tmp)
            Jv += np.multiply(a1v, b, out=tmp)

    # ---------------------------------------------------------------- refinement
    @staticmethod
    def _normal_equations(J, r):
        """Packed ``J^T J`` (6, m) and ``J^T r`` (3, m), summed over views and pixel axes."""
        m = r.shape[-1]
        Jf = J.reshape(3, -1, m)
        rf = r.reshape(-1, m)
        h = np.empty((6, m))
        g = np.empty((3, m))
        for q, (a, b) in enumerate(_PAIRS):
            np.einsum("km,km->m", Jf[a], Jf[b], out=h[q])
        for k in range(3):
            np.einsum("km,km->m", Jf[k], rf, out=g[k])
        return h, g

    def _gauss_newton(self, X, ouc, ovc, used):
        """Refine X (3, n) on the pixel error of the used views.

        Returns X, the per-view squared pixel errors (C, n) at X (linearised over the last
        update, which is below `tol_px`), packed ``J^T J`` (6, n) at the last iterate before that
        update, and a convergence mask (n,). Each point stops as soon as it has converged.
        """
        n = X.shape[1]
        C = len(self.cameras)
        X = X.copy()
        err2 = np.full((C, n), np.nan)
        hess = np.full((6, n), np.nan)
        converged = np.zeros(n, dtype=bool)
        failed = ~np.all(np.isfinite(X), axis=0)
        # While most points still move, every column is iterated (None): a converged point
        # then takes one more, smaller, step instead of every other point being copied out;
        # once few remain, only their columns (`active`).
        active = None if 2 * np.count_nonzero(failed) < n else np.flatnonzero(~failed)
        for _ in range(self.max_iter):
            if active is None:
                P, ou, ov, ua = X, ouc, ovc, used
            elif active.size == 0:
                break
            else:
                P, ou, ov, ua = X[:, active], ouc[:, active], ovc[:, active], used[:, active]
            m = P.shape[1]
            r, e2, J = self._evaluate(P, ou, ov)
            ok = ua & np.isfinite(e2)
            if ok.all():
                h, g = self._normal_equations(J, r)
            else:
                h, g = self._normal_equations(np.where(ok, J, 0.0), np.where(ok, r, 0.0))
            d = np.stack(_solve_sym3(h, g))
            # size of the update in pixels: |J d| over the used views = sqrt(d . J^T J d)
            step = np.sqrt(np.abs(np.einsum("im,im->m", d, g)))
            done = step <= self.tol
            bad = ~np.isfinite(step)
            if active is None:
                done |= converged       # stays converged; its error follows this last step
                done &= ~bad
            n_done = np.count_nonzero(done)
            if n_done:
                # Errors of every view at the updated point, to first order in the (small,
                # final) update.
                if n_done == m:
                    Js, rs, ds, sel = J, r, d, slice(None)
                else:
                    sel = np.flatnonzero(done)
                    Js, rs, ds = J[..., sel], r[..., sel], d[:, sel]
                rs = rs - Js[0] * ds[0]
                rs -= Js[1] * ds[1]
                rs -= Js[2] * ds[2]
                e2s = rs[0] * rs[0]
                e2s += rs[1] * rs[1]
                e2[:, sel] = e2s
            P -= d                      # P is X itself, or a copy of the active columns
            if active is None:
                err2[:] = e2
                hess = h
                converged |= done
                if bad.any():
                    X[:, bad] = np.nan
                    failed |= bad
                moving = ~(converged | failed)
                n_moving = np.count_nonzero(moving)
                if n_moving == 0:
                    break
                if 2 * n_moving < n:
                    active = np.flatnonzero(moving)
            else:
                X[:, active] = P
                err2[:, active] = e2
                hess[:, active] = h
                converged[active[done]] = True
                if bad.any():
                    X[:, active[bad]] = np.nan
                active = active[~(done | bad)]
        return X, err2, hess, converged

    # ---------------------------------------------------------------- block driver
    def solve(self, obs, start, stop, points, rms, used_out, cov, view_err):
        """Triangulate obs[:, start:stop] (obs (C, N, 2) in rig order) into points (N, 3), rms
        (N,), used (C, N), cov (N, 3, 3) and view errors (C, N) (rig order) at start:stop."""
        if self.compiled:
            return self._solve_compiled(obs, start, stop, points, rms, used_out, cov, view_err)
        sl = slice(start, stop)
        obs = obs[:, sl]
        C, n, _ = obs.shape
        if self.reordered:
            obs = obs[self.order]
        obs_u = np.ascontiguousarray(obs[..., 0])
        obs_v = np.ascontiguousarray(obs[..., 1])
        xs = np.empty((C, n))
        ys = np.empty((C, n))
        for c, cam in enumerate(self.cameras):
            xs[c], ys[c] = cam.undistort_rows(obs_u[c], obs_v[c], tol_px=self.undistort_tol_px)
        ouc = obs_u
        ouc -= self.cx
        ovc = obs_v
        ovc -= self.cy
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
        X, err2, hess, conv = self._gauss_newton(X, ouc, ovc, used)

        if self.threshold is not None and C >= 3:
            X, err2, hess, conv = self._reject(X, err2, hess, conv, (ouc, ovc), xs, ys, used)
        points[sl], rms[sl], used_out[:, sl], hess, view_err[:, sl] = self._finish(
            X, err2, hess, conv, used, valid, all_valid)
        cov[sl] = _symmetric_inverse(hess, self.variance)

    def _solve_compiled(self, obs, start, stop, points, rms, used_out, cov, view_err):
        """:meth:`solve` by the compiled kernels (every camera with a polynomial lens); obs is
        C-contiguous float64."""
        C = obs.shape[0]
        n = stop - start
        buf = self._scratch
        xs = buf("xs", (C, n))
        ys = buf("ys", (C, n))
        X = buf("X", (3, n))
        err2 = buf("err2", (C, n))
        hess = buf("hess", (6, n))
        valid = np.empty((C, n), dtype=bool)
        used = np.empty((C, n), dtype=bool)
        conv = np.empty(n, dtype=bool)
        _undistort_kernel(obs, start, self.cp, self.grid, self.nodes,
                          float(self.undistort_tol_px), xs, ys, valid)
        thr2 = -1.0 if self.threshold is None or C < 3 else float(self.threshold) ** 2
        flagged = _solve_kernel(obs, start, xs, ys, valid, self.cp, int(self.min_cameras),
                                int(self.max_iter), float(self.tol), thr2, X, used, err2, hess,
                                conv)
        if flagged:
            X, err2, hess, conv = self._reject(X, err2, hess, conv, (obs[:, start:stop],), xs,
                                               ys, used)
        self.unconverged += _finish_kernel(X, err2, hess, conv, used, valid,
                                           int(self.min_cameras), float(self.variance), start,
                                           points, rms, used_out, cov, view_err)

    def _finish(self, X, err2, hess, conv, used, valid, all_valid):
        """Points (n, 3), rms, used, hess and view errors from the refined block."""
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
        if self.reordered:
            used[self.order] = used.copy()
            view_err[self.order] = view_err.copy()
        return X.T, rms, used, hess, view_err

    def _linear_errors(self, xs, ys, w, views):
        """Squared pixel errors (C, m) of every view at the linear estimate with weights w."""
        if self.compiled:
            e2 = np.empty(xs.shape)
            _linear_errors_kernel(xs, ys, w, w > 0, views[0], self.cp, e2)
            return e2
        _, e2, _ = self._evaluate(self._linear(xs, ys, w), *views, jacobian=False)
        return e2

    def _refit(self, xs, ys, w, views, used):
        """:meth:`_gauss_newton` from the linear estimate with weights w."""
        if not self.compiled:
            return self._gauss_newton(self._linear(xs, ys, w), *views, used)
        C, m = xs.shape
        X = np.empty((3, m))
        err2 = np.empty((C, m))
        hess = np.empty((6, m))
        conv = np.empty(m, dtype=bool)
        _refine_kernel(xs, ys, w, views[0], used, self.cp, int(self.max_iter),
                       float(self.tol), X, err2, hess, conv)
        return X, err2, hess, conv

    def _reject(self, X, err2, hess, conv, views, xs, ys, used):
        """Drop, one at a time, the view whose removal best explains the others, for points
        with 3+ views whose worst view is off by more than the threshold. `views` are the
        observations as the refinement takes them: (ouc, ovc) (C, n) each, or (obs,) (C, n, 2)
        for the compiled kernels."""
        thr2 = self.threshold ** 2
        C = len(self.cameras)
        for _ in range(C - 2):
            # a used view that projects to NaN (behind the camera) counts as outlying
            outlying = used & ~(err2 <= thr2)
            if not outlying.any():              # the common case: one cheap pass, no work
                break
            flagged = np.flatnonzero(outlying.any(axis=0) & (used.sum(axis=0) >= 3))
            if flagged.size == 0:
                break
            u_f = used[:, flagged]
            xs_f, ys_f = xs[:, flagged], ys[:, flagged]
            views_f = tuple(a[:, flagged] for a in views)
            w = self._depth_weights(X[:, flagged], self.focal2)
            # Leave each view out in turn; score = worst remaining squared error.
            score = np.full((C, flagged.size), np.inf)
            for c in range(C):
                keep = u_f.copy()
                keep[c] = False
                e = self._linear_errors(xs_f, ys_f, np.where(keep, w, 0.0), views_f)
                e = np.where(keep, np.where(np.isnan(e), np.inf, e), 0.0)
                score[c] = np.where(u_f[c], e.max(axis=0), np.inf)
            drop = np.argmin(score, axis=0)
            used[drop, flagged] = False
            u_f = used[:, flagged]
            Xf, e2f, hf, cf = self._refit(xs_f, ys_f, np.where(u_f, w, 0.0), views_f, u_f)
            X[:, flagged] = Xf
            err2[:, flagged] = e2f
            hess[:, flagged] = hf
            conv[flagged] = cf
        return X, err2, hess, conv


# ---------------------------------------------------------------------------
# Compiled kernels (numba): the same algorithm as _Solver's array code, for rigs whose
# cameras all have a polynomial lens, one point at a time in registers (no temporary
# arrays); the undistortion runs camera by camera so that each camera's grid stays in cache.
# The array code is the reference (the tests check that both agree) and the fallback for the
# other lens models and when numba is not installed. ``cache=True`` keeps the machine code in
# __pycache__: it is compiled once per machine and source version, later processes load it.
# ---------------------------------------------------------------------------

try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None

# Columns of the per-camera parameter rows (C, _NPAR) the kernels read: R row-major, t, fx,
# fy, cx, cy, k1, k2, k3, p1, p2 and the linear weight f^2.
_CR, _CT, _CFX, _CFY, _CCX, _CCY, _CK1, _CK2, _CK3, _CP1, _CP2, _CF2 = (0, 9, 12, 13, 14, 15, 16,
                                                                       17, 18, 19, 20, 21)
_NPAR = 22
# Columns of the per-camera undistortion grid rows (C, _NGRID): first node (u, v), 1 / spacing,
# nodes along u and v, offset of the camera's nodes in the concatenated (N, 2) grid, and
# whether the lens distorts at all (0/1).
_NGRID = 7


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
                h00 += a0 * a0 + b0 * b0
                h01 += a0 * a1 + b0 * b1
                h02 += a0 * a2 + b0 * b2
                h11 += a1 * a1 + b1 * b1
                h12 += a1 * a2 + b1 * b2
                h22 += a2 * a2 + b2 * b2
                g0 += a0 * ru + b0 * rv
                g1 += a1 * ru + b1 * rv
                g2 += a2 * ru + b2 * rv
        c00, c01, c02, c11, c12, c22, det = _cofactors(h00, h01, h02, h11, h12, h22)
        d0, d1, d2 = _adjugate_solve(c00, c01, c02, c11, c12, c22, det, g0, g1, g2)
        # size of the update in pixels, |J d| = sqrt(d . J^T J d) = sqrt(d . g)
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


def _undistort_kernel_source(obs, j0, cp, grid, g2, tol, xs, ys, valid):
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


def _solve_kernel_source(obs, j0, xs, ys, valid, cp, min_cameras, max_iter, tol, thr2,
                         X, used, err2, hess, conv):
    """_Solver.solve's two-pass linear estimate and Gauss-Newton of every point of
    obs[:, j0:j0 + m] (undistorted: xs, ys, valid (C, m)), into X (3, m),
    used (C, m), err2 (C, m), hess (6, m), conv (m,). Returns the number of points with 3 or
    more views of which one is off by more than sqrt(thr2) pixels (not counted if thr2 < 0)."""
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
                if used[c, j] and not err2[c, j] <= thr2:
                    flagged += 1
                    break
    return flagged


def _refine_kernel_source(xs, ys, w, obs, used, cp, max_iter, tol, X, err2, hess, conv):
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


def _linear_errors_kernel_source(xs, ys, w, valid, obs, cp, e2):
    """Squared pixel errors e2 (C, m) of every view at the linear estimate with weights w."""
    C, m = xs.shape
    for j in range(m):
        X0, X1, X2 = _linear_point(xs, ys, w, valid, cp, j, 0.0, 0.0, 0.0, False)
        for c in range(C):
            ru, rv, _, _, _, _, _, _ = _residual(cp, c, X0, X1, X2, obs[c, j, 0], obs[c, j, 1],
                                                 False)
            e2[c, j] = ru * ru + rv * rv


def _finish_kernel_source(X, err2, hess, conv, used, valid, min_cameras, scale, j0,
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
    # The small formulas are compiled on their own and inlined by LLVM (as fast; inlining them
    # into numba's IR as well made compiling about 40 % slower).
    _cofactors = _jit(_cofactors_source)
    _adjugate_solve = _jit(_adjugate_solve_source)
    _lens = _jit(_lens_source)
    _distort = _jit(polynomial_distortion)
    _residual = _inline(_residual_source)
    _linear_point = _inline(_linear_point_source)
    _gauss_newton_point = _inline(_gauss_newton_point_source)
    _set_nan = _jit(_set_nan_source)
    _undistort_newton = _jit(_undistort_newton_source)
    _undistort_kernel = _jit(_undistort_kernel_source)
    _solve_kernel = _jit(_solve_kernel_source)
    _refine_kernel = _jit(_refine_kernel_source)
    _linear_errors_kernel = _jit(_linear_errors_kernel_source)
    _finish_kernel = _jit(_finish_kernel_source)
else:  # pragma: no cover
    _solve_kernel = None

# The compiled kernels are used when available (the tests switch them off to compare).
_USE_COMPILED = True
# Constants of the compiled kernels for recent camera lists (_Solver._setup_compiled).
_CONSTANTS = {}
