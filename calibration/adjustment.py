"""The least-squares problem of the bundle adjustment, its noise model and its solver.

:class:`_Problem` packs the parameters (the extrinsics of all cameras but the fixed ones,
optionally their intrinsics fx, fy, cx, cy, k1, k2, p1, p2, k3 of OpenCV's model, Zhang 2000,
every board pose about the board's centroid and, optionally, the two ends of a wand per wand
frame) and gives the vectorised residuals (pixels; a weak Gaussian prior on the intrinsics; a
wand-length residual) and the sparsity of their Jacobian. :func:`_solve` runs
``scipy.optimize.least_squares`` (Triggs et al. 2000: method ``"trf"``, a robust loss,
``x_scale="jac"``, a sparse finite-difference Jacobian) on block-whitened variables.
:func:`_effective_noise_px` estimates the noise the intrinsics prior is weighed against from
the residuals, and :func:`_view_weights` weighs each view by the precision its own
single-view fit shows.

Conventions (docs/conventions.md): pixels ``(x, y)`` = (column, row), origin at the centre of
the top-left pixel; ``x_cam = R @ x_rig + t``; NaN marks an unseen point. Distances in metres.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.optimize import least_squares
from scipy.sparse.linalg import lsmr

from calibration.pose_graph import _project_normalised, _rodrigues

try:  # BLAS threads fight over a small machine during the many short sparse products of LSMR
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - optional
    threadpool_limits = None


_LSMR_TOL = 1e-8
#: Relative finite-difference step in the whitened variables (scipy's default is sqrt(eps),
#: 1.5e-8). A whitened unit moves the residuals by about 1 px in norm (a block's standard
#: deviation at 1 px of noise), so 1e-5 of a unit is far inside the quadratic range, while
#: the Jacobian stays precise enough for the trust-region ratio test once the cost has
#: settled (with scipy's step its first-order optimality stalls near 1e-4 and the steps
#: there keep failing).
_DIFF_STEP = 1e-5
#: Residual evaluations of one whitened solve before the whitening is recomputed, and in all.
_RESTART_NFEV = 40
_MAX_NFEV = 1000
#: Noise (pixels) the prior is weighed against in the first round when it is estimated.
_FIRST_ROUND_NOISE_PX = 1.0
#: Fixed-point iterations of the estimate of the error shared by a view's points.
_NOISE_ITERATIONS = 50
#: Confidence with which a view's own fit must show it noisier before it weighs less.
_VIEW_NOISE_CONFIDENCE = 0.99
#: Smallest detection noise (pixels) the prior is weighed against.
_MIN_NOISE_PX = 1e-3


class _Problem:
    """Parameter packing, vectorised residuals and the Jacobian sparsity of one adjustment."""

    def __init__(self, img, obj, use, n_cams, refine_intrinsics, fixed, wand, wand_weight,
                 prior=None, view_weight=None):
        self.prior = prior if refine_intrinsics else None      # (intr0 (C, 9), sigma (C, 9))
        self.obj = obj
        self.n_cams = n_cams
        self.refine_intrinsics = refine_intrinsics
        self.frames = np.flatnonzero(use.any(axis=0))                 # frames with a board pose
        frame_slot = np.full(use.shape[1], -1)
        frame_slot[self.frames] = np.arange(self.frames.size)
        c, f, p = np.nonzero(use[:, :, None] & np.all(np.isfinite(img), axis=-1))
        self.obs_cam, self.obs_board, self.obs_point = c, frame_slot[f], p
        self.obs_frame = f
        self.observed = img[c, f, p]
        # each view's residuals weighed by its precision relative to the detections' (1 for
        # most; less for a view whose own fit shows noisier corners)
        self.obs_weight = (np.ones(c.size) if view_weight is None
                           else np.asarray(view_weight, dtype=np.float64)[c, f])
        self.free_cams = np.array([k for k in range(n_cams) if k not in fixed], dtype=np.int64)
        self.cam_slot = np.full(n_cams, -1)
        self.cam_slot[self.free_cams] = np.arange(self.free_cams.size)
        n_intr = 9 if refine_intrinsics else 0
        self.o_ext = 0
        self.o_intr = 6 * self.free_cams.size
        self.o_board = self.o_intr + n_intr * n_cams
        self.o_wand = self.o_board + 6 * self.frames.size
        self.wand = wand
        self.wand_weight = wand_weight
        if wand is not None:
            wc, wf, we = np.nonzero(np.all(np.isfinite(wand["pixels"]), axis=-1))
            self.w_cam, self.w_frame, self.w_end = wc, wf, we
            self.w_observed = wand["pixels"][wc, wf, we]
            self.n_wand = wand["pixels"].shape[1]
        else:
            self.n_wand = 0
        self.n_params = self.o_wand + 6 * self.n_wand

    def pack(self, ext, intr, boards, wand_pts):
        parts = [ext[self.free_cams].ravel()]
        if self.refine_intrinsics:
            parts.append(intr.ravel())
        parts.append(boards[self.frames].ravel())
        if self.n_wand:
            parts.append(wand_pts.ravel())
        return np.concatenate(parts)

    def unpack(self, x, ext0, intr0):
        ext = ext0.copy()
        ext[self.free_cams] = x[: self.o_intr].reshape(-1, 6)
        intr = x[self.o_intr: self.o_board].reshape(self.n_cams, 9) if self.refine_intrinsics else intr0
        boards = x[self.o_board: self.o_wand].reshape(-1, 6)
        wand_pts = x[self.o_wand:].reshape(self.n_wand, 2, 3) if self.n_wand else None
        return ext, intr, boards, wand_pts

    def board_residuals(self, ext, intr, boards):
        Rc = _rodrigues(ext[:, :3])
        Rb = _rodrigues(boards[:, :3])
        X = np.einsum("nij,nj->ni", Rb[self.obs_board], self.obj[self.obs_point]) + boards[self.obs_board, 3:]
        Xc = np.einsum("nij,nj->ni", Rc[self.obs_cam], X) + ext[self.obs_cam, 3:]
        return self._pixels(Xc, intr[self.obs_cam]) - self.observed

    @staticmethod
    def _pixels(Xc, intr):
        z = Xc[:, 2]
        z = np.where(z > 1e-9, z, 1e-9)       # keeps the residual finite if a step overshoots
        return _project_normalised(Xc[:, 0] / z, Xc[:, 1] / z, intr)

    def residuals(self, x, ext0, intr0):
        ext, intr, boards, wand_pts = self.unpack(x, ext0, intr0)
        r = [(self.board_residuals(ext, intr, boards) * self.obs_weight[:, None]).ravel()]
        if self.prior is not None:
            r.append(((intr - self.prior[0]) / self.prior[1]).ravel())
        if self.n_wand:
            Rc = _rodrigues(ext[:, :3])
            X = wand_pts[self.w_frame, self.w_end]
            Xc = np.einsum("nij,nj->ni", Rc[self.w_cam], X) + ext[self.w_cam, 3:]
            r.append((self._pixels(Xc, intr[self.w_cam]) - self.w_observed).ravel())
            d = np.linalg.norm(wand_pts[:, 0] - wand_pts[:, 1], axis=-1)
            r.append(self.wand_weight * (d - self.wand["length"]))
        return np.concatenate(r)

    def sparsity(self):
        rows, cols = [], []

        def block(res_rows, col_start, width):
            # res_rows: (n,) first residual row of each 2-row observation
            rr = (res_rows[:, None, None] + np.arange(2)[None, :, None]) + 0 * np.arange(width)[None, None, :]
            cc = col_start[:, None, None] + np.arange(width)[None, None, :] + 0 * rr
            rows.append(rr.ravel())
            cols.append(cc.ravel())

        n_obs = self.obs_cam.size
        r0 = 2 * np.arange(n_obs)
        free = self.cam_slot[self.obs_cam] >= 0
        block(r0[free], self.o_ext + 6 * self.cam_slot[self.obs_cam[free]], 6)
        if self.refine_intrinsics:
            block(r0, self.o_intr + 9 * self.obs_cam, 9)
        block(r0, self.o_board + 6 * self.obs_board, 6)
        n_rows = 2 * n_obs
        if self.n_wand:
            w0 = n_rows + 2 * np.arange(self.w_cam.size)
            free = self.cam_slot[self.w_cam] >= 0
            block(w0[free], self.o_ext + 6 * self.cam_slot[self.w_cam[free]], 6)
            if self.refine_intrinsics:
                block(w0, self.o_intr + 9 * self.w_cam, 9)
            block(w0, self.o_wand + 6 * self.w_frame + 3 * self.w_end, 3)
            n_rows += 2 * self.w_cam.size
            d0 = n_rows + np.arange(self.n_wand)
            rows.append(np.repeat(d0, 6))
            cols.append((self.o_wand + 6 * np.arange(self.n_wand)[:, None] + np.arange(6)).ravel())
            n_rows += self.n_wand
        if self.prior is not None:
            # the prior rows come right after the board rows in `residuals`: shift the others
            n_prior = 9 * self.n_cams
            board_rows = 2 * n_obs
            rows = [np.where(rr >= board_rows, rr + n_prior, rr) for rr in rows]
            rows.append(board_rows + np.arange(n_prior))
            cols.append(self.o_intr + np.arange(n_prior))
            n_rows += n_prior
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        return scipy.sparse.csr_matrix((np.ones(r.size, dtype=np.int8), (r, c)),
                                       shape=(n_rows, self.n_params))


def _effective_noise_px(problem, ext, intr, boards, wand_pts, white_px: float,
                        loss: str = "linear", loss_scale_px: float = 1.0) -> float:
    """Noise scale (pixels) to weigh the intrinsics prior against, from the residuals.

    The detections' white noise ``white_px`` (what the single-view fits show) plus error
    shared by all the points of a view, which the single-view fits absorb: a desynchronised
    camera, rolling shutter, a board caught moving. A shared error is one error per view, not
    one per point, so its per-coordinate variance ``s**2`` counts ``n`` times (n = mean points
    per view): the returned scale is ``sqrt(white**2 + n * s**2)``.

    ``s**2`` is measured from the views' mean residual vectors (view-level offsets) on the
    linearised adjustment. The residuals are ``r = (I - H) e``, H the (robust-loss weighted)
    hat matrix of the adjustment's Jacobian, prior rows included, and the errors
    ``e = A s + w``: A spreads an offset ``s_v`` over the points of view v, w is independent
    noise of the view's own scatter about its mean (per coordinate, at least the detections'
    noise). The views' mean residuals ``m = M r`` (M averages per view) then have the
    covariance ``C + s**2 G G^T`` with ``G = M (I - H) A`` and
    ``C = M (I - H) D (I - H)^T M^T``, D = diag of the independent variances. The board
    poses and cameras absorb most offsets (a frame of two views keeps about one of its four
    offset coordinates, the one across the epipolar lines); G says what is left. ``s**2``
    is the root of the Gaussian likelihood's score with the coordinates taken as independent,
    ``sum g (m**2 - c - s**2 g) / (c + s**2 g)**2 = 0`` (c, g: diagonals of C and G G^T),
    found by fixed-point iteration from 0, and 0 when the views' offsets are no larger than
    their own noise predicts. So a view with large but independent residuals (corners seen
    at a slant) adds nothing, and weighs little, while a desynchronised view (the whole board
    displaced) adds its displacement.
    """
    from scipy.optimize._numdiff import approx_derivative

    n_obs = problem.obs_cam.size
    if n_obs == 0:
        return float("nan")
    x = problem.pack(ext, intr, boards, wand_pts)
    J = approx_derivative(problem.residuals, x, sparsity=problem.sparsity(),
                          args=(ext, intr)).tocsr()
    # the robust loss weighs each residual as iteratively reweighted least squares does
    weight = _loss_weight(problem.residuals(x, ext, intr), loss, loss_scale_px)
    Jb = J[: 2 * n_obs]                                # board rows: observation-major, (x, y)
    WJ = scipy.sparse.diags(weight[: 2 * n_obs]) @ Jb
    res = (problem.board_residuals(ext, intr, boards[problem.frames])
           * problem.obs_weight[:, None]).ravel()
    key = problem.obs_cam * (int(problem.obs_frame.max()) + 1) + problem.obs_frame
    _, view, n = np.unique(key, return_inverse=True, return_counts=True)
    n_views = n.size
    cols = 2 * np.repeat(view, 2) + np.tile([0, 1], n_obs)          # (view, coordinate)
    A = scipy.sparse.csr_matrix((np.ones(2 * n_obs), (np.arange(2 * n_obs), cols)),
                                shape=(2 * n_obs, 2 * n_views))
    inv_n = 1.0 / np.repeat(n, 2)
    mean = (A.T @ res) * inv_n
    dev = res - A @ mean
    scatter = np.bincount(view, (dev * dev).reshape(-1, 2).sum(axis=-1))
    var_v = scatter / (2.0 * np.maximum(n - 1, 1))
    var_rows = np.maximum(np.repeat(var_v[view], 2), white_px ** 2)
    MJ = (scipy.sparse.diags(inv_n) @ (A.T @ Jb)).toarray()          # (2V, params)
    N = (J.T @ scipy.sparse.diags(weight) @ J).toarray()
    N[np.diag_indices_from(N)] += 1e-12 * np.trace(N) / N.shape[0]
    try:
        Y = scipy.linalg.solve(N, MJ.T, assume_a="pos").T            # M J N^-1
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
        Y = np.linalg.lstsq(N, MJ.T, rcond=None)[0].T
    G = np.eye(2 * n_views) - Y @ (WJ.T @ A).toarray()
    g = np.sum(G * G, axis=1)
    # diag(C) = diag(M D M^T) - 2 diag(Y J^T W D M^T) + diag(Y J^T W D W J Y^T)
    D = scipy.sparse.diags(var_rows)
    JWDM = (WJ.T @ D @ A).toarray() * inv_n                          # (params, 2V)
    c = ((A.T @ var_rows) * inv_n ** 2 - 2.0 * np.sum(Y * JWDM.T, axis=1)
         + np.sum((Y @ (WJ.T @ D @ WJ).toarray()) * Y, axis=1))
    m2 = mean * mean
    shared_var = 0.0
    for _ in range(_NOISE_ITERATIONS):
        w = g / (c + shared_var * g) ** 2
        info = float(np.sum(w * g))
        if not info > 0:
            break
        new = max(float(np.sum(w * (m2 - c))) / info, 0.0)
        done = abs(new - shared_var) <= 1e-4 * new
        shared_var = new
        if done:
            break
    return float(np.sqrt(white_px ** 2 + n_obs / n_views * shared_var))


def _view_weights(pnp_rms_px, n_points, white_px: float) -> np.ndarray:
    """Weight (n_cams, n_frames) of each view's residuals: the detections' noise over the
    view's own, as far as the view's own fit proves it noisier.

    The per-coordinate noise of a view's single-view PnP fit (which absorbs 6 of its 2 n
    coordinates) is estimated with ``dof = 2 n - 6`` degrees of freedom; the weight is
    ``min(1, white / sigma_low)`` with ``sigma_low`` its lower one-sided confidence bound
    (``_VIEW_NOISE_CONFIDENCE``, chi-square). A view of noisier corners (seen at a slant,
    blurred) then weighs as its precision says (maximum likelihood with one noise level per
    view), a view of a few points whose scatter is only by chance above the detections' keeps
    weight 1, and no view weighs more than 1. Views of 4 or fewer points, and views not
    posed, keep weight 1.
    """
    from scipy.stats import chi2

    rms = np.asarray(pnp_rms_px, dtype=np.float64)
    n = np.asarray(n_points, dtype=np.float64)
    dof = 2.0 * n - 6.0
    ok = np.isfinite(rms) & (dof > 0) & (rms > 0)
    w = np.ones(rms.shape)
    var_low = n[ok] * rms[ok] ** 2 / chi2.ppf(_VIEW_NOISE_CONFIDENCE, dof[ok])
    w[ok] = np.minimum(white_px / np.sqrt(var_low), 1.0)
    return w


def _loss_weight(res, loss: str, scale: float) -> np.ndarray:
    """Weights rho'(z), z = (res / scale)**2, of residuals under scipy's robust losses."""
    z = (res / scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z * z)
    return np.ones_like(z)


def _view_rms(problem, ext, intr, boards, shape):
    res = problem.board_residuals(ext, intr, boards[problem.frames])
    sq = np.sum(res * res, axis=-1)
    total = np.zeros(shape)
    count = np.zeros(shape)
    np.add.at(total, (problem.obs_cam, problem.obs_frame), sq)
    np.add.at(count, (problem.obs_cam, problem.obs_frame), 1)
    with np.errstate(invalid="ignore"):
        return np.sqrt(total / count)


def _parameter_blocks(problem) -> list[np.ndarray]:
    """Column indices of each camera's extrinsics and intrinsics, board pose and wand frame."""
    out = [6 * k + np.arange(6) for k in range(problem.free_cams.size)]
    if problem.refine_intrinsics:
        out += [problem.o_intr + 9 * k + np.arange(9) for k in range(problem.n_cams)]
    out += [problem.o_board + 6 * k + np.arange(6) for k in range(problem.frames.size)]
    out += [problem.o_wand + 6 * k + np.arange(6) for k in range(problem.n_wand)]
    return out


def _block_whitening(problem, x0, ext, intr, sparsity):
    """Block-Jacobi preconditioner P = blockdiag((J_b^T J_b)^(-1/2)) at the start point.

    Adjusting ``y`` with ``x = x0 + P y`` decorrelates the parameters within each block (a
    board's rotation and translation, a camera's focal length and distortion), which the
    diagonal scaling of ``x_scale="jac"`` cannot; LSMR then needs far fewer iterations per
    step. P is block diagonal, so the whitened Jacobian stays as sparse (a residual touching
    part of a block touches all of it). Returns P and the Jacobian J at x0.
    """
    from scipy.optimize._numdiff import approx_derivative

    J = approx_derivative(problem.residuals, x0, sparsity=sparsity, args=(ext, intr))
    JtJ = (J.T @ J).toarray()
    rows, cols, vals = [], [], []
    for block in _parameter_blocks(problem):                 # small blocks; loop is fine
        A = JtJ[np.ix_(block, block)]
        w, V = np.linalg.eigh(A)
        w = np.maximum(w, 1e-18)
        P = (V / np.sqrt(w)) @ V.T
        r, c = np.meshgrid(block, block, indexing="ij")
        rows.append(r.ravel())
        cols.append(c.ravel())
        vals.append(P.ravel())
    P = scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                shape=(x0.size, x0.size))
    return P, J


def _warm_offset(problem, x0, ext, intr, P, J) -> np.ndarray:
    """Start point of a warm whitened solve: a constant shift of length |Gauss-Newton step|.

    scipy's "trf" takes its first trust radius from the norm of the (scaled) start point, 1
    when it is zero, and doubles it at most once per iteration. From a previous solution (a
    later round, the prior reweighed; a restart) the remaining correction is a long move along
    weakly observed directions (intrinsics against all board poses, ~50-100 whitened units)
    with a nearly quadratic cost, which from radius 1 takes 6-8 evaluations of doubling alone.
    Shifting the whitened variables by a constant vector whose length is that of the
    Gauss-Newton step (one LSMR solve, robust loss left out) lets the first step be the
    Gauss-Newton step; a step too long is cut by the trust region at one evaluation each.
    (The whitened Jacobian's columns have unit norm at x0, so the scaled norm scipy takes is
    about the same.) Side effects of the shift: the finite-difference steps, relative to
    ``max(1, |y|)``, and the ``xtol`` test, relative to ``|y|``, grow with it.
    """
    f = problem.residuals(x0, ext, intr)
    step = lsmr((J @ P).tocsr(), -f, atol=_LSMR_TOL, btol=_LSMR_TOL)[0]
    length = float(np.linalg.norm(step))
    if not np.isfinite(length) or length == 0.0:
        return np.zeros_like(x0)
    return np.full_like(x0, length / np.sqrt(x0.size))


def _solve(problem, x0, ext, intr, loss, loss_scale_px, max_nfev, warm=False):
    """least_squares ("trf", robust loss, sparse FD Jacobian, x_scale="jac") on whitened blocks.

    The whitening is that of the start point; when a run stops on its evaluation budget
    (``_RESTART_NFEV``) rather than on convergence, it is recomputed where the run stopped and
    the solve restarted from there, which keeps a long, curved valley (weakly observed
    intrinsics) from costing thousands of steps in stale variables.

    ``warm``: x0 is a previous solution (a later round); the first trust radius is then the
    length of the Gauss-Newton step (:func:`_warm_offset`), as for every restart.
    """
    sparsity = problem.sparsity()

    def run(x_start, budget, warm_start):
        P, J = _block_whitening(problem, x_start, ext, intr, sparsity)
        # a residual touching one column of a block (the intrinsics prior) touches the whole
        # block in the whitened variables
        sparsity_y = (sparsity.astype(np.float64) @ abs(P) != 0).astype(np.int8)
        y0 = (_warm_offset(problem, x_start, ext, intr, P, J) if warm_start
              else np.zeros_like(x_start))

        def fun(y, ext, intr):
            return problem.residuals(x_start + P @ (y - y0), ext, intr)

        sol = least_squares(fun, y0, jac_sparsity=sparsity_y, method="trf",
                            loss=loss, f_scale=loss_scale_px, x_scale="jac", args=(ext, intr),
                            max_nfev=budget, diff_step=_DIFF_STEP,
                            tr_options={"atol": _LSMR_TOL, "btol": _LSMR_TOL})
        sol.x = x_start + P @ (sol.x - y0)
        return sol

    def restarted():
        x, nfev, warm_start = x0, 0, warm
        total = max_nfev if max_nfev is not None else _MAX_NFEV
        while True:
            budget = min(_RESTART_NFEV, total - nfev)
            sol = run(x, budget, warm_start)
            nfev += sol.nfev
            x = sol.x
            warm_start = True
            if sol.status != 0 or nfev >= total:
                sol.nfev = nfev
                return sol

    with _one_blas_thread():
        return restarted()


def _one_blas_thread():
    """One BLAS thread (many short products; threads fight over a small machine)."""
    import contextlib

    if threadpool_limits is None:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
