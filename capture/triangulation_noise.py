"""Each camera's pixel noise estimated from the observations it triangulates.

Used by :func:`capture.triangulation.triangulate` with ``pixel_noise="estimate"``. The noise is
estimated robustly, from **leave-one-camera-out** residuals: for every point seen by two or more cameras, each view is compared with the
point the other views give (to first order, from the weighted normal equations:
``e_c = r_c - J_c A_c^-1 g_c``, with ``A_c`` and ``g_c`` the other views' information and
gradient, and ``S_c = J_c A_c^-1 J_c^T`` their covariance in camera c's image). ``e_c`` does
not depend on camera c's own weight, so the estimate cannot drift toward whichever camera is
weighted most (plain residuals shrink toward it). Under the model
``e_c ~ N(0, sigma_c^2 I + S_c)`` and ``q = e_c^T (sigma_c^2 I + S_c)^-1 e_c`` is chi-square
with 2 degrees of freedom; when the other views are one camera's, the point is free along
that camera's ray and only the component of e_c across the ray's image (the epipolar line)
is measured, with 1 degree of freedom. sigma_c is set so that the median over the camera's
views of the chi-square distribution function of q is 1/2 (a scale that gross errors cannot
move), then so that the mean of q / dof is 1 over the views within the chi-square quantile
``1 - 1e-4`` at that scale (iterated): the variance of all but the gross errors, so that the
points' covariance stays honest when the noise has heavier tails than Gaussian. Each camera's
estimate depends on the others' (through S_c), so they are iterated together (damped); then the points are re-solved
with them, until every camera's noise moves by less than 2 % (a few rounds). With two
cameras only their sum is measured, and in a ring of four whose points are each seen by two
neighbours opposite cameras can trade noise freely: a camera with fewer than
``ESTIMATE_MIN_VIEWS`` views of points seen by three or more cameras therefore keeps its
starting noise relative to the other such cameras (its calibrated noise), all of them scaled
by one factor that the two-view residuals measure.

Conventions as :mod:`capture.triangulation`: observations in distorted pixels, cameras in rig
order, NaN = unseen; noise in pixels per image coordinate.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.rig import CameraRig
from capture.triangulation_kernels import SYM3_PAIRS as _PAIRS
from capture.triangulation_kernels import cofactors

__all__ = ["ESTIMATE_MIN_VIEWS", "estimate_camera_noise"]

#: Fewest leave-one-camera-out views a camera needs for its noise to be estimated (else it
#: keeps its prior noise), the damped iterations of one estimate at most, the points sampled
#: at most (evenly spread over the observations), and the smallest noise returned (pixels).
ESTIMATE_MIN_VIEWS = 10
_ESTIMATE_INNER = 100
_ESTIMATE_MAX_POINTS = 20_000
_ESTIMATE_FLOOR_PX = 1e-3
#: Tail probability beyond which a view's left-out residual counts as a gross error (left out
#: of the noise estimate; 3.9 sigma for one coordinate).
_ESTIMATE_TRIM = 1e-4


def estimate_camera_noise(rig: CameraRig, flat: np.ndarray, solved, noise: np.ndarray):
    """Each camera's pixel noise (C,) from the leave-one-camera-out residuals of the points
    seen by two or more cameras (module notes), and the set of cameras with too few such
    views (they keep `noise`).

    `flat` (C, n, 2) are the observations, `solved` what :func:`_solve_all` made of them, and
    `noise` (C,) the starting values, pixels. The residuals and Jacobians are taken at the
    solved points; the point each camera's view is left out of is, to first order, the
    solved point plus the weighted least-squares step of the other views. Each camera's
    noise depends on the others' (their uncertainty, projected into its image, explains part
    of its residuals), so the medians are iterated, damped (the mean of the old and new
    variances), until they move by less than 0.3 %; then one factor scales them all
    (:func:`_variance_factor`). Cameras with fewer than ``ESTIMATE_MIN_VIEWS`` views of
    points seen by three or more cameras share one factor on their starting noise (module
    notes).
    """
    points, _, used, _, _ = solved
    C = len(rig)
    sel = np.flatnonzero((used.sum(axis=0) >= 2) & np.all(np.isfinite(points), axis=1))
    if sel.size > _ESTIMATE_MAX_POINTS:
        sel = sel[np.linspace(0, sel.size - 1, _ESTIMATE_MAX_POINTS).astype(np.intp)]
    P = points[sel]
    r = np.empty((C, sel.size, 2))
    J = np.empty((C, sel.size, 2, 3))
    for c, cam in enumerate(rig):                          # loop over cameras
        px, J[c] = cam.project(P, return_jacobian=True)
        r[c] = px - flat[c, sel]
    ok = used[:, sel] & np.all(np.isfinite(r), axis=-1) & np.all(np.isfinite(J), axis=(-2, -1))
    n_views = ok.sum(axis=0)
    ok &= n_views >= 2
    r = np.where(ok[..., None], r, 0.0)
    J = np.where(ok[..., None, None], J, 0.0)
    JtJ = np.einsum("cmki,cmkj->cmij", J, J)               # (C, m, 3, 3)
    Jtr = np.einsum("cmki,cmk->cmi", J, r)                 # (C, m, 3)
    # each camera's views of points seen by three or more cameras, where it has enough of them
    # (their left-out residuals measure it in both image directions); else of points seen by
    # two or more (with two, one direction only, and shared with the other camera)
    three = ok & (n_views >= 3)
    rows = [np.flatnonzero(three[c] if three[c].sum() >= ESTIMATE_MIN_VIEWS else ok[c])
            for c in range(C)]
    dof = np.where(n_views >= 3, 2, 1)
    few = {c for c in range(C) if rows[c].size < ESTIMATE_MIN_VIEWS}
    var = np.square(np.asarray(noise, dtype=np.float64))

    def left_out(var):
        w = 1.0 / var
        A = np.einsum("c,cmij->mij", w, JtJ)
        g = np.einsum("c,cmi->mi", w, Jtr)
        return [None if c in few else
                _left_out(A[k], g[k], w[c], JtJ[c, k], Jtr[c, k], J[c, k], r[c, k], dof[k])
                for c, k in enumerate(rows)]

    # cameras measured by two-view points only: the residual across the epipolar line measures
    # a pair of cameras together, not their split (in a ring of four, opposite cameras trade
    # noise freely), so they keep their relative starting noise, scaled by one common factor
    paired = [c for c in range(C) if c not in few and three[c].sum() < ESTIMATE_MIN_VIEWS]
    base = var.copy()
    for _ in range(_ESTIMATE_INNER):
        new = var.copy()
        stats = left_out(var)
        for c, st in enumerate(stats):
            if st is None:
                few.add(c)
            elif c not in paired:
                new[c] = _median_scale(*st) ** 2
        group = [c for c in paired if stats[c] is not None]
        if group:
            k = _median_scale(np.concatenate([stats[c][0] for c in group]),
                              np.concatenate([stats[c][1] for c in group]),
                              np.concatenate([np.full(len(stats[c][1]), base[c]) for c in group]))
            new[group] = k ** 2 * base[group]
        new = 0.5 * (var + new)
        settled = np.allclose(np.sqrt(new), np.sqrt(var), rtol=3e-3, atol=0.0)
        var = new
        if settled:
            break
    # the medians set the cameras' relative noise; one factor for all sets its scale (the
    # views' mean q / dof, gross errors left out), so that the covariance is honest when the
    # noise has heavier tails than Gaussian
    stats = left_out(var)
    estimated = [c for c in range(C) if stats[c] is not None]
    var[estimated] *= _variance_factor(stats, var)
    out = np.sqrt(var)
    out[list(few)] = np.asarray(noise)[list(few)]
    return out, few


def _left_out(A, g, w_c, JtJ_c, Jtr_c, J_c, r_c, dof):
    """One camera's views (k of them) against the points the other views give: (stats (k, 5),
    dof (k,)) for :func:`_q`, the usable views only, or None if fewer than
    ``ESTIMATE_MIN_VIEWS`` are usable.

    `A` (k, 3, 3) and `g` (k, 3) are the information and gradient of all the views of each
    point, weighted; without the camera's own (weight `w_c`) they are the others', ``A_c``
    and ``g_c``, and the left-out residual is ``e = r_c - J_c A_c^-1 g_c``, the others'
    covariance in the camera's image ``S = J_c A_c^-1 J_c^T``. A point whose other views are
    one camera's is free along that camera's ray: ``A_c`` is singular along it and is
    inverted with a relative ridge of 1e-9, which makes S huge along the ray's image, so that
    only the component of e across it (the epipolar line) counts, with 1 degree of freedom.
    """
    Ac = A - w_c * JtJ_c
    gc = g - w_c * Jtr_c
    ridge = 1e-9 * np.trace(Ac, axis1=1, axis2=2)
    *cof, det = cofactors(*[Ac[:, i, j] + (ridge if i == j else 0.0) for i, j in _PAIRS])
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        Ainv = np.empty(Ac.shape)
        for (i, j), cij in zip(_PAIRS, cof):
            Ainv[:, i, j] = Ainv[:, j, i] = cij / det
        e = r_c - np.einsum("kij,kj->ki", J_c, np.einsum("kij,kj->ki", Ainv, gc))
        S = J_c @ Ainv @ np.swapaxes(J_c, 1, 2)
    stats = np.stack([S[:, 0, 0], S[:, 0, 1], S[:, 1, 1], e[:, 0], e[:, 1]], axis=1)
    good = np.all(np.isfinite(stats), axis=1)
    if np.count_nonzero(good) < ESTIMATE_MIN_VIEWS:
        return None
    return stats[good], dof[good]


def _q(stats: np.ndarray, s2) -> np.ndarray:
    """``e^T (s2 I + S)^-1 e`` of each view (k,) at the camera variance s2 (pixels^2), from
    stats (k, 5) = S00, S01, S11, e0, e1 (closed form of the 2 x 2 inverse)."""
    S00, S01, S11, e0, e1 = stats.T
    a = S00 + s2
    c = S11 + s2
    return (c * e0 * e0 - 2.0 * S01 * e0 * e1 + a * e1 * e1) / (a * c - S01 * S01)


def _median_scale(stats: np.ndarray, dof: np.ndarray, base=1.0) -> float:
    """sigma (pixels; with `base` (k,), the factor k of each view's variance ``k^2 base``)
    such that the median over the views of ``F_dof(q)`` (:func:`_q`) is 1/2, F_d the
    chi-square distribution function with d (1 or 2) degrees of freedom. At least
    ``_ESTIMATE_FLOOR_PX``."""
    from scipy.optimize import brentq
    from scipy.special import erf
    from scipy.stats import chi2

    two = dof == 2
    if two.all() or not two.any():          # one distribution: the median of q itself
        target = chi2.median(2 if two.all() else 1)

        def excess(log_s2):
            return float(np.median(_q(stats, math.exp(log_s2) * base))) - target
    else:
        def excess(log_s2):
            q = _q(stats, math.exp(log_s2) * base)
            F = np.empty(q.shape)
            F[two] = -np.expm1(-0.5 * q[two])
            F[~two] = erf(np.sqrt(0.5 * q[~two]))
            return float(np.median(F)) - 0.5

    lo = 2.0 * math.log(_ESTIMATE_FLOOR_PX / math.sqrt(float(np.min(base))))
    if excess(lo) <= 0.0:          # the others' uncertainty alone explains the residuals
        return math.exp(0.5 * lo)
    hi = math.log(max(float(np.median((stats[:, 3] ** 2 + stats[:, 4] ** 2) / base)),
                      1e-12)) + 2.0
    while excess(hi) > 0.0:
        hi += 2.0
    return float(math.exp(0.5 * brentq(excess, lo, hi, xtol=1e-3)))


def _variance_factor(stats, var: np.ndarray) -> float:
    """The factor k^2 by which every camera's variance `var` (C,) is to be scaled so that the
    views' ``q / dof`` average 1 over all cameras, leaving out the views beyond the chi-square
    quantile ``1 - _ESTIMATE_TRIM`` (gross errors), iterated; `stats` are each camera's
    (stats, dof) of :func:`_left_out` at `var` (None for a camera not estimated). Scaling
    every variance by k^2 scales each q by 1 / k^2 (the others' covariance scales with them)."""
    from scipy.stats import chi2

    q = np.concatenate([_q(st[0], v) for st, v in zip(stats, var) if st is not None] or [[]])
    dof = np.concatenate([st[1] for st in stats if st is not None] or [[]])
    if q.size == 0:
        return 1.0
    bound = chi2.isf(_ESTIMATE_TRIM, dof)
    k2, kept = 1.0, None
    for _ in range(50):
        keep = q <= k2 * bound
        if kept is not None and np.array_equal(keep, kept):
            break
        kept = keep
        k2 = float(np.sum(q[keep]) / np.sum(dof[keep]))
    return k2
