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
   homogeneous form, a batched eigen-decomposition of 4x4 systems, would cost more and gain
   nothing, as Gauss-Newton follows.)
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
   repeated while the point still has an outlying view and 3 or more views. With cameras of
   unequal noise, errors are compared in units of the least noisy camera's noise (a camera
   with twice its noise may be off by twice the threshold).
5. **Covariance** ``(sum_c J_c^T J_c / sigma_c^2)^-1`` from the Jacobian of the views used
   at the solution, sigma_c the pixel noise of camera c: the Cramér-Rao bound for Gaussian
   pixel noise of those standard deviations, and to first order the covariance of the estimate.

Per-camera noise
----------------
Cameras differ: a blurred, distant or desynchronised camera's observations scatter more. Each
view's pixel residual is then weighted by ``1 / sigma_c^2`` in the linear estimate and in
Gauss-Newton (the maximum-likelihood estimate under independent Gaussian noise of standard
deviation sigma_c per pixel coordinate in camera c). With equal noise the weights are all 1
and the solution is the unweighted one. The noise comes from the cameras' calibration
(:attr:`calibration.Camera.pixel_noise`), is given, or is estimated from the observations
themselves (``pixel_noise="estimate"``), robustly and from leave-one-camera-out residuals
(:mod:`capture.triangulation_noise`), with the points re-solved with the new weights until
every camera's noise moves by less than 2 % (a few rounds).

The covariance is of the lab coordinates: the measurement's, plus the lab frame's own
uncertainty when the calibration measured it from its floor views
(:mod:`calibration.lab_frame`), an error shared by all points that no residual shows.

Compiled kernels (:mod:`capture.triangulation_kernels`): when every camera has a polynomial
lens and numba is installed, steps 1-3 and 5 run as compiled loops over points (numba,
``cache=True``: compiled on first use, once per machine and source version, then loaded
from ``__pycache__``), with the same model and the same stopping rule, each point refined on its own until it converges; step 4 keeps the array
code's selection logic with compiled refits. The array code is the fallback (other lens
models, no numba) and the reference: the two agree to nanometres at the default tolerance
(the array code lets converged points take a further sub-tolerance step while other points
of the block still move) and to round-off at ``tol_px = 1e-9``.

Conventions: observations are distorted pixels ``(n_cams, ..., 2)`` (x = column, y = row),
cameras in rig order, NaN = unseen; points are lab metres; NaN = not triangulated.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import numpy as np

from calibration.lab_frame import lab_point_covariance
from calibration.rig import CameraRig
from capture import triangulation_kernels as kernels
from capture.triangulation_kernels import SYM3_PAIRS as _PAIRS
from capture.triangulation_kernels import adjugate_solve, cofactors, polynomial_lens
from capture.triangulation_noise import ESTIMATE_MIN_VIEWS, estimate_camera_noise
from kinematics.validation import MarkerlabError, ShapeError, check_shape

__all__ = ["DEFAULT_PIXEL_NOISE", "ESTIMATE_MIN_VIEWS", "Triangulation", "triangulate"]

# Points are processed in blocks of this many: numpy's per-call cost is then small against
# the work, and the reused scratch buffers stay in cache.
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
        Of the lab coordinates, square metres: ``(sum_c J_c^T J_c / pixel_noise[c]^2)^-1``
        over the views used, plus `lab_frame_covariance` when there is one; NaN where
        `points` is NaN.
    view_error : ndarray of shape (n_cams, ...)
        Pixel error of every seen view at the final point (used or not), pixels; NaN if unseen.
    pixel_noise : ndarray of shape (n_cams,)
        The standard deviation of each camera's pixel noise (per coordinate) that weighted the
        solution and that the covariance assumes, pixels, in rig order (estimated with
        ``pixel_noise="estimate"``).
    lab_frame_covariance : ndarray of shape (..., 3, 3) or None
        The part of `covariance` that the lab frame's own uncertainty gives each point
        (:attr:`calibration.Camera.lab_frame_covariance`, :mod:`calibration.lab_frame`): an
        error shared by every point, where the rest is each point's own. None when the
        cameras carry none, or with ``lab_frame=False``.
    """

    points: np.ndarray
    reprojection_error: np.ndarray
    n_cameras: np.ndarray
    used: np.ndarray
    covariance: np.ndarray
    view_error: np.ndarray
    pixel_noise: np.ndarray
    lab_frame_covariance: np.ndarray | None = None

    def __post_init__(self):
        for name in ("points", "reprojection_error", "n_cameras", "used", "covariance",
                     "view_error", "pixel_noise", "lab_frame_covariance"):
            if getattr(self, name) is not None:
                getattr(self, name).setflags(write=False)

    @property
    def uncertainty(self) -> np.ndarray:
        """RMS 3D uncertainty ``sqrt(trace(covariance))`` (...), metres (x 1000 for mm)."""
        return np.sqrt(np.trace(self.covariance, axis1=-2, axis2=-1))


#: Pixel noise (standard deviation per coordinate, pixels) of a camera that has no measured
#: noise (a calibration file written by another tool).
DEFAULT_PIXEL_NOISE = 0.5
#: ``pixel_noise="estimate"``: the rounds of estimate and re-solve at most, and the relative
#: change of every camera's noise below which the estimate has settled.
_ESTIMATE_ROUNDS = 5
_ESTIMATE_RTOL = 0.02


@dataclass(frozen=True)
class _Options:
    """The options of :func:`triangulate` (documented there), checked; `pixel_noise` is the
    noise of each camera (pixels, rig order), `estimate` whether it is to be re-estimated."""

    min_cameras: int
    outlier_threshold: float | None
    max_iter: int
    tol_px: float
    undistort_tol_px: float
    pixel_noise: tuple
    backend: str
    estimate: bool = False

    def __post_init__(self):
        n, noise, thr, tol, it = (self.min_cameras, self.pixel_noise, self.outlier_threshold,
                                  self.tol_px, self.max_iter)
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 2:
            raise MarkerlabError(f"Expected `min_cameras` to be an integer >= 2, got {n!r}.")
        if not all(np.isfinite(s) and s > 0 for s in noise):
            raise MarkerlabError(f"Expected `pixel_noise` > 0 pixels, got {list(noise)!r}.")
        if thr is not None and not thr > 0:
            raise MarkerlabError(f"Expected `outlier_threshold` > 0 pixels or None, got {thr!r}.")
        if not tol > 0:
            raise MarkerlabError(f"Expected `tol_px` > 0 pixels, got {tol!r}.")
        if isinstance(it, bool) or not isinstance(it, int | np.integer) or it < 1:
            raise MarkerlabError(f"Expected `max_iter` to be an integer >= 1, got {it!r}.")
        if self.backend not in _BACKENDS:
            raise MarkerlabError(f"Expected `backend` to be one of {_BACKENDS}, got "
                                 f"{self.backend!r}.")

    @property
    def variance(self) -> float:
        """The smallest camera variance ``min(pixel_noise)^2``, pixels^2: the covariance is
        ``variance (sum_c weight_c J_c^T J_c)^-1``."""
        return min(self.pixel_noise) ** 2

    @property
    def weights(self) -> np.ndarray:
        """Each camera's weight ``variance / pixel_noise^2`` (n_cams,), rig order: 1 for the
        least noisy camera, and for every camera when their noise is equal."""
        return self.variance / np.square(self.pixel_noise)


_BACKENDS = ("auto", "compiled", "numpy")


def _noise_option(rig: CameraRig, pixel_noise) -> tuple[tuple, bool]:
    """The `pixel_noise` argument of :func:`triangulate` as (noise per camera, estimate)."""
    estimate = isinstance(pixel_noise, str)
    if estimate and pixel_noise != "estimate":
        raise MarkerlabError(f"Expected `pixel_noise` to be a number of pixels, one per camera, "
                             f"None or \"estimate\", got {pixel_noise!r}.")
    if pixel_noise is None or estimate:
        return tuple(DEFAULT_PIXEL_NOISE if c.pixel_noise is None else c.pixel_noise
                     for c in rig), estimate
    try:
        noise = np.asarray(pixel_noise, dtype=np.float64)
    except (TypeError, ValueError):
        raise MarkerlabError(f"Expected `pixel_noise` to be a number of pixels, one per camera, "
                             f"None or \"estimate\", got {pixel_noise!r}.") from None
    if noise.ndim == 0:
        noise = np.full(len(rig), float(noise))
    if noise.shape != (len(rig),):
        raise MarkerlabError(f"Expected `pixel_noise` to be one number or one per camera "
                             f"({len(rig)}: {list(rig.names)}), got shape {noise.shape}.")
    return tuple(float(s) for s in noise), False


def triangulate(rig: CameraRig, observations, *, min_cameras: int = 2, pixel_noise=None,
                outlier_threshold: float | None = 10.0, max_iter: int = 10, tol_px: float = 1e-3,
                undistort_tol_px: float = 0.01, backend: str = "auto",
                lab_frame: bool = True) -> Triangulation:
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
    pixel_noise : None, float, array_like of shape (n_cams,), or "estimate"
        Standard deviation of each camera's pixel noise per coordinate, pixels: it weights
        each view (``1 / pixel_noise^2``) and sets the covariance. None: each camera's
        measured :attr:`~calibration.Camera.pixel_noise`, and ``DEFAULT_PIXEL_NOISE`` (0.5 px)
        for a camera without one (a calibration file written by another tool). A number: the
        same for every camera. ``"estimate"``: estimated from these observations, starting
        from the values None gives, by leave-one-camera-out residuals of the points seen by
        two or more cameras (module notes); a camera with fewer than ``ESTIMATE_MIN_VIEWS``
        such views keeps its starting value, with a warning naming it.
    outlier_threshold : float or None
        A view whose pixel error exceeds this (pixels; for a camera of noise sigma_c,
        ``outlier_threshold * sigma_c / min(pixel_noise)``) is rejected when the point has 3
        or more views; None keeps every view.
    max_iter : int
        Gauss-Newton iterations at most.
    tol_px : float
        Gauss-Newton stops for a point once its update moves the reprojections by less than
        this, pixels of the least noisy camera (``sqrt(delta^T J^T W J delta)`` with the
        cameras' weights W, 1 for the least noisy: a tolerance in units of the measurement,
        so equally strict for well and poorly conditioned points). The update is applied and
        the iteration contracts, so the default 1e-3 px leaves the point within 1e-3 standard
        deviations of full convergence (nanometres with four or more views).
    undistort_tol_px : float
        Pixel tolerance of the undistortion (step 1). It only seeds the linear estimate:
        Gauss-Newton works on the distorted pixels themselves, so the result does not depend
        on it.
    backend : {"auto", "compiled", "numpy"}
        ``"auto"`` uses the compiled kernels (:mod:`capture.triangulation_kernels`) when numba
        is installed and every camera has a polynomial lens (OpenCV's ``k1, k2, p1, p2, k3``),
        else the array code; ``"compiled"`` requires the kernels; ``"numpy"`` always uses the
        array code. Both give the same points to nanometres (see the module notes).
    lab_frame : bool
        Add the lab frame's own uncertainty to each point's covariance, when the cameras carry
        it (:attr:`calibration.Camera.lab_frame_covariance`; the cameras of one calibration
        share it, and the first camera's that has one is used). It never changes the points
        or their weights.

    Returns
    -------
    Triangulation

    Raises
    ------
    ShapeError
        `observations` is not ``(len(rig), ..., 2)``.
    MarkerlabError
        Invalid options, or ``backend="compiled"`` where the kernels cannot run.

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
    noise, estimate = _noise_option(rig, pixel_noise)
    options = _Options(min_cameras, outlier_threshold, max_iter, tol_px, undistort_tol_px,
                       noise, backend, estimate)

    batch = obs.shape[1:-1]
    flat = obs.reshape(n_cams, -1, 2)
    n = flat.shape[1]
    solver = _Solver(rig, options)
    if solver.compiled:
        flat = np.ascontiguousarray(flat, dtype=np.float64)
    out = _solve_all(solver, flat)
    if estimate:
        warned = set()
        for _ in range(_ESTIMATE_ROUNDS):
            new, few = estimate_camera_noise(rig, flat, out, np.array(options.pixel_noise))
            for c in few - warned:
                warnings.warn(
                    f"Camera {rig.names[c]!r}: fewer than {ESTIMATE_MIN_VIEWS} of its views are "
                    f"of points seen by 2 or more cameras, too few to estimate its pixel noise; "
                    f"{options.pixel_noise[c]:.3g} px (its calibrated value, or the default) is "
                    "kept.", stacklevel=2)
            warned |= few
            if np.allclose(new, options.pixel_noise, rtol=_ESTIMATE_RTOL, atol=0.0):
                break
            options = dataclasses.replace(options, pixel_noise=tuple(float(s) for s in new))
            solver = _Solver(rig, options)
            out = _solve_all(solver, flat)
    points, rms, used, cov, view_err = out

    if solver.unconverged:
        warnings.warn(f"{solver.unconverged} of {n} points still moved by more than tol_px = "
                      f"{tol_px} px after max_iter = {max_iter} Gauss-Newton iterations; their last "
                      "iterate is returned. A tol_px near floating-point round-off (< 1e-8 px) "
                      "cannot be met; otherwise check the calibration.", stacklevel=2)
    n_used = used.sum(axis=0)
    lab = next((c.lab_frame_covariance for c in rig if c.lab_frame_covariance is not None), None)
    lab_cov = None
    if lab_frame and lab is not None:
        lab_cov = lab_point_covariance(points, lab).reshape(batch + (3, 3))
        cov = cov + lab_cov.reshape(cov.shape)
    return Triangulation(
        points=points.reshape(batch + (3,)),
        reprojection_error=rms.reshape(batch),
        n_cameras=n_used.reshape(batch),
        used=used.reshape((n_cams,) + batch),
        covariance=cov.reshape(batch + (3, 3)),
        view_error=view_err.reshape((n_cams,) + batch),
        pixel_noise=np.array(options.pixel_noise),
        lab_frame_covariance=lab_cov,
    )


def _solve_all(solver: _Solver, flat: np.ndarray):
    """Points (n, 3), rms (n,), used (C, n), covariance (n, 3, 3) and view errors (C, n) of
    the observations `flat` (C, n, 2), block by block."""
    n_cams, n = flat.shape[:2]
    points = np.empty((n, 3))
    rms = np.empty(n)
    used = np.empty((n_cams, n), dtype=bool)
    cov = np.empty((n, 3, 3))
    view_err = np.empty((n_cams, n))
    for start in range(0, n, _BLOCK):
        solver.solve(flat, start, min(start + _BLOCK, n), points, rms, used, cov, view_err)
    return points, rms, used, cov, view_err


def _solve_sym3(h, g):
    """Solve H x = g for packed symmetric (6, n) H and (3, n) g."""
    with np.errstate(divide="ignore", invalid="ignore"):   # singular systems give inf/NaN
        return adjugate_solve(*cofactors(*h), *g)


def _symmetric_inverse(h, scale=1.0):
    """(6, n) packed symmetric matrices -> `scale` times their (n, 3, 3) inverses (NaN if
    singular or NaN)."""
    *c, det = cofactors(*h)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(det != 0, scale / det, np.nan)
    rows = np.empty((9, h.shape[1]))
    for (i, j), cij in zip(_PAIRS, c):
        np.multiply(cij, inv, out=rows[3 * i + j])
        rows[3 * j + i] = rows[3 * i + j]
    return rows.T.reshape(-1, 3, 3)



def _not_compiled_message(cameras, lens) -> str:
    if not kernels.AVAILABLE:
        return ("backend='compiled' needs numba, which is not installed. Likely fix: install "
                "numba, or pass backend='auto'.")
    other = [f"{c.name!r} ({c.model}, {c.distortion.size} coefficients)"
             for c, k in zip(cameras, lens) if k is None]
    return (f"backend='compiled' needs every camera to have OpenCV's polynomial lens (k1, k2, "
            f"p1, p2, k3), got {', '.join(other)}. Likely fix: pass backend='auto'.")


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

    def __init__(self, rig: CameraRig, options: _Options):
        cams = list(rig)
        lens = [polynomial_lens(c) for c in cams]
        order = ([i for i, k in enumerate(lens) if k is not None]
                 + [i for i, k in enumerate(lens) if k is None])
        self.order = np.array(order, dtype=np.intp)       # internal camera c is rig camera order[c]
        self.reordered = order != list(range(len(cams)))
        self.cameras = [cams[i] for i in order]
        self.min_cameras = options.min_cameras
        self.threshold = options.outlier_threshold
        self.max_iter = options.max_iter
        self.tol = options.tol_px
        self.undistort_tol_px = options.undistort_tol_px
        # covariance = variance (J^T W J)^-1, W the cameras' weights variance / pixel_noise^2
        self.variance = options.variance
        weights = options.weights[order]                  # internal camera order
        self.weighted = bool(np.any(weights != 1.0))
        self.cam_weight = weights[:, None]                # (C, 1)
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
        # linear weights: f^2 (pixel-like algebraic error) times the camera's weight
        self.focal2 = np.array(focal2)[:, None]                          # (n_cams, 1)
        if self.weighted:
            self.focal2 = self.focal2 * self.cam_weight
        self.R3 = np.stack([c.rotation_matrix[2] for c in self.cameras])  # (n_cams, 3)
        self.t3 = np.array([c.translation[2] for c in self.cameras])[:, None]
        # Compiled kernels when every camera has a polynomial lens.
        self.compiled = options.backend != "numpy" and kernels.AVAILABLE and F == len(cams)
        if options.backend == "compiled" and not self.compiled:
            raise MarkerlabError(_not_compiled_message(cams, lens))
        if self.compiled:
            self.cp, self.grid, self.nodes = kernels.camera_constants(self.cameras)
            if self.weighted:
                self.cp = kernels.weighted_constants(self.cp, weights)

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
    def _normal_equations(self, J, r):
        """Packed ``J^T W J`` (6, m) and ``J^T W r`` (3, m), summed over views and pixel axes,
        W the cameras' weights (J (3, 2, C, m), r (2, C, m))."""
        m = r.shape[-1]
        Jf = J.reshape(3, -1, m)
        if self.weighted:
            WJ = J * self.cam_weight
            r = r * self.cam_weight
        else:
            WJ = J
        WJf = WJ.reshape(3, -1, m)
        rf = r.reshape(-1, m)
        h = np.empty((6, m))
        g = np.empty((3, m))
        for q, (a, b) in enumerate(_PAIRS):
            np.einsum("km,km->m", Jf[a], WJf[b], out=h[q])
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
            # size of the update in pixels (of the least noisy camera): |W^1/2 J d| over the
            # used views = sqrt(d . J^T W J d)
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
        kernels.undistort(obs, start, self.cp, self.grid, self.nodes,
                          float(self.undistort_tol_px), xs, ys, valid)
        thr2 = -1.0 if self.threshold is None or C < 3 else float(self.threshold) ** 2
        flagged = kernels.solve(obs, start, xs, ys, valid, self.cp, int(self.min_cameras),
                                int(self.max_iter), float(self.tol), thr2, X, used, err2, hess,
                                conv)
        if flagged:
            X, err2, hess, conv = self._reject(X, err2, hess, conv, (obs[:, start:stop],), xs,
                                               ys, used)
        self.unconverged += kernels.finish(X, err2, hess, conv, used, valid,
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
            kernels.linear_errors(xs, ys, w, w > 0, views[0], self.cp, e2)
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
        kernels.refine(xs, ys, w, views[0], used, self.cp, int(self.max_iter),
                       float(self.tol), X, err2, hess, conv)
        return X, err2, hess, conv

    def _reject(self, X, err2, hess, conv, views, xs, ys, used):
        """Drop, one at a time, the view whose removal best explains the others, for points
        with 3+ views whose worst view is off by more than the threshold (errors in pixels of
        the least noisy camera: each view's squared error times its camera's weight). `views` are the
        observations as the refinement takes them: (ouc, ovc) (C, n) each, or (obs,) (C, n, 2)
        for the compiled kernels."""
        thr2 = self.threshold ** 2
        C = len(self.cameras)
        for _ in range(C - 2):
            # a used view that projects to NaN (behind the camera) counts as outlying
            outlying = used & ~(err2 * self.cam_weight <= thr2)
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
                if self.weighted:
                    e = e * self.cam_weight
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

