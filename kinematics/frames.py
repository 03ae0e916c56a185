"""Segment frames from markers: three-marker constructions and the least-squares cluster fit.

Conventions (see ``docs/conventions.md``)
-----------------------------------------
Every function returns ``T_lab_<frame>`` of shape ``(..., 4, 4)``: the rotation's
COLUMNS are the frame's x, y, z axes expressed in the lab, the translation is the
frame's origin in the lab (metres). Marker positions are ``(..., 3)`` lab metres,
batch axes first (usually ``(n_frames, 3)``); NaN = missing. A frame that cannot
be built (a NaN input, collinear or coincident markers, too few markers) is NaN in
its 12 upper entries and keeps the bottom row ``0 0 0 1``.

The two three-marker constructions are those of the seed:

* skeletal (anatomical) frame: ``fx = (m3 - m2) x (m1 - m2)``, ``fz = m2 - m3``,
  ``fy = fz x fx``, each normalised, origin ``m2``;
* segment (technical) frame: ``tx = m3 - m2``, ``tz = (m3 - m2) x (m1 - m2)``,
  ``ty = tz x tx``, each normalised, origin ``m2``.

:func:`fit_pose` is the least-squares rigid fit of a marker cluster known in the
segment frame to its observed lab positions (Söderkvist & Wedin 1993; Kabsch 1976),
weighting each marker by whether it was seen in that frame. The optimal rotation is
computed in closed form from Horn's (1987) quaternion formulation, with the largest
eigenvalue from Newton's method on the characteristic polynomial (Theobald 2005):
the same optimum as the SVD solution with its reflection guard, vectorised over
frames.

References
----------
Söderkvist I, Wedin P-Å (1993). Determining the movements of the skeleton using
well-configured markers. J Biomech 26(12):1473-1477.
Kabsch W (1976). A solution for the best rotation to relate two sets of vectors.
Acta Cryst A32:922-923.
Horn BKP (1987). Closed-form solution of absolute orientation using unit quaternions.
J Opt Soc Am A 4(4):629-642.
Theobald DL (2005). Rapid calculation of RMSDs using a quaternion-based
characteristic polynomial. Acta Cryst A61:478-480.
"""

from __future__ import annotations

import warnings

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = ["fit_pose", "rotation_dilution", "segment_frame", "skeletal_frame"]

# Markers count as collinear when the sine of the angle at m2 is below this.
_COLLINEAR_SIN = 1e-9
# A cluster counts as collinear when its second singular value is below this
# fraction of its first (spread across the line / along it).
_COLLINEAR_RATIO = 1e-6
# Newton iterations for the largest eigenvalue (quadratic convergence: 5-8 suffice
# except next to a double root, i.e. a nearly ambiguous fit).
_NEWTON_MAX_ITER = 60


def _markers(m1, m2, m3, origin):
    m1 = check_shape(m1, "(..., 3)", "m1")
    m2 = check_shape(m2, "(..., 3)", "m2")
    m3 = check_shape(m3, "(..., 3)", "m3")
    if origin is None:
        origin = m2
    else:
        origin = check_shape(origin, "(..., 3)", "origin")
    try:
        shape = np.broadcast_shapes(m1.shape, m2.shape, m3.shape, origin.shape)
    except ValueError:
        raise MarkerlabError(
            f"Marker arrays do not broadcast: m1 {m1.shape}, m2 {m2.shape}, m3 {m3.shape}, "
            f"origin {origin.shape}. Give each marker as (n_frames, 3) lab metres."
        ) from None
    return (np.broadcast_to(a, shape) for a in (m1, m2, m3, origin))


def _assemble(x, y, z, origin, degenerate, kind):
    """Stack unnormalised orthogonal axes into T; NaN where degenerate or missing.

    `degenerate` is computed from the inputs, so it is False where an input is NaN;
    missing frames are those with a NaN axis or origin.
    """
    T = np.zeros(x.shape[:-1] + (4, 4))
    for col, axis in enumerate((x, y, z)):
        with np.errstate(invalid="ignore", divide="ignore"):
            T[..., :3, col] = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    T[..., :3, 3] = origin
    missing = (np.isnan(x).any(axis=-1) | np.isnan(y).any(axis=-1)
               | np.isnan(z).any(axis=-1) | np.isnan(origin).any(axis=-1))
    n_collinear = int(np.count_nonzero(degenerate & ~missing))
    bad = missing | degenerate
    if bad.any():
        T[..., :3, :][bad] = np.nan
    T[..., 3, 3] = 1.0
    if n_collinear:
        n = int(np.prod(T.shape[:-2], dtype=int))
        warnings.warn(
            f"{kind}: m1, m2, m3 are collinear or coincident in {n_collinear} of {n} frames; "
            "those frames are NaN. Check the marker labels, or place the markers in a triangle.",
            RuntimeWarning, stacklevel=3)
    return T


def _collinear(a, b, cross):
    """True where the vectors a, b (from m2) are parallel or one is zero."""
    with np.errstate(invalid="ignore"):
        return (np.linalg.norm(cross, axis=-1)
                <= _COLLINEAR_SIN * np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))


def _adjugate4(a):
    """Adjugate and determinant of 4x4 matrices given entry-wise.

    `a` is a 4x4 nested list of (N,) arrays (entry [i][j] of every frame's matrix);
    returns the adjugate in the same form and the determinant (N,), by Laplace
    expansion in complementary 2x2 minors. Element-wise on contiguous arrays, so fast
    for many small matrices.
    """
    s0 = a[0][0] * a[1][1] - a[1][0] * a[0][1]
    s1 = a[0][0] * a[1][2] - a[1][0] * a[0][2]
    s2 = a[0][0] * a[1][3] - a[1][0] * a[0][3]
    s3 = a[0][1] * a[1][2] - a[1][1] * a[0][2]
    s4 = a[0][1] * a[1][3] - a[1][1] * a[0][3]
    s5 = a[0][2] * a[1][3] - a[1][2] * a[0][3]
    c5 = a[2][2] * a[3][3] - a[3][2] * a[2][3]
    c4 = a[2][1] * a[3][3] - a[3][1] * a[2][3]
    c3 = a[2][1] * a[3][2] - a[3][1] * a[2][2]
    c2 = a[2][0] * a[3][3] - a[3][0] * a[2][3]
    c1 = a[2][0] * a[3][2] - a[3][0] * a[2][2]
    c0 = a[2][0] * a[3][1] - a[3][0] * a[2][1]
    adj = [[a[1][1] * c5 - a[1][2] * c4 + a[1][3] * c3,
            -a[0][1] * c5 + a[0][2] * c4 - a[0][3] * c3,
            a[3][1] * s5 - a[3][2] * s4 + a[3][3] * s3,
            -a[2][1] * s5 + a[2][2] * s4 - a[2][3] * s3],
           [-a[1][0] * c5 + a[1][2] * c2 - a[1][3] * c1,
            a[0][0] * c5 - a[0][2] * c2 + a[0][3] * c1,
            -a[3][0] * s5 + a[3][2] * s2 - a[3][3] * s1,
            a[2][0] * s5 - a[2][2] * s2 + a[2][3] * s1],
           [a[1][0] * c4 - a[1][1] * c2 + a[1][3] * c0,
            -a[0][0] * c4 + a[0][1] * c2 - a[0][3] * c0,
            a[3][0] * s4 - a[3][1] * s2 + a[3][3] * s0,
            -a[2][0] * s4 + a[2][1] * s2 - a[2][3] * s0],
           [-a[1][0] * c3 + a[1][1] * c1 - a[1][2] * c0,
            a[0][0] * c3 - a[0][1] * c1 + a[0][2] * c0,
            -a[3][0] * s3 + a[3][1] * s1 - a[3][2] * s0,
            a[2][0] * s3 - a[2][1] * s1 + a[2][2] * s0]]
    det = s0 * c5 - s1 * c4 + s2 * c3 + s3 * c2 - s4 * c1 + s5 * c0
    return adj, det


def _shifted(K, lam):
    """K - lam I, entry-wise."""
    return [[K[i][j] - lam if i == j else K[i][j] for j in range(4)] for i in range(4)]


def _normalise(q, ok):
    qn = np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    ok &= qn > 1e-200
    qn = np.where(ok, qn, 1.0)
    return [qi / qn for qi in q]


def _rotation_from_cross_covariance(S, bound):
    """Least-squares rotation from S[n, a, b] = sum_i w_i r_ia o_ib (centred markers).

    Horn's (1987) closed form: the rotation's unit quaternion is the eigenvector of the
    largest eigenvalue of the symmetric 4x4 matrix K(S). The eigenvalue is found by
    Newton's method on the characteristic polynomial ``l^4 + c2 l^2 + c1 l + c0``
    (``c2 = -2 |S|^2``, ``c1 = -8 det S``, ``c0 = det K``), started above the largest
    root, from where it decreases monotonically (Theobald 2005); the eigenvector is the
    largest row of adj(K - l I), refined by two rounds of Rayleigh quotient and inverse
    iteration (which keep full accuracy for thin clusters, where two roots are close).
    The result is always a proper rotation, the same optimum as the SVD solution with
    its reflection guard, computed element-wise on all frames at once.
    Returns R (N, 3, 3) and a mask of the frames where it failed.
    """
    scale = np.sqrt(np.einsum("nij,nij->n", S, S))
    ok = scale > 0
    safe = np.where(ok, scale, 1.0)
    S = S / safe[:, None, None]
    bound = np.minimum(bound / safe, np.sqrt(3.0))
    (Sxx, Sxy, Sxz), (Syx, Syy, Syz), (Szx, Szy, Szz) = (
        [np.ascontiguousarray(S[:, i, j]) for j in range(3)] for i in range(3))
    k01, k02, k03 = Syz - Szy, Szx - Sxz, Sxy - Syx
    k12, k13, k23 = Sxy + Syx, Szx + Sxz, Syz + Szy
    K = [[Sxx + Syy + Szz, k01, k02, k03],
         [k01, Sxx - Syy - Szz, k12, k13],
         [k02, k12, -Sxx + Syy - Szz, k23],
         [k03, k13, k23, -Sxx - Syy + Szz]]
    c1 = -8.0 * (Sxx * (Syy * Szz - Syz * Szy) - Sxy * (Syx * Szz - Syz * Szx)
                 + Sxz * (Syx * Szy - Syy * Szx))
    c0 = _adjugate4(K)[1]
    c2 = -2.0                                   # -2 |S|^2 with |S| = 1 after scaling
    lam = bound + 1e-12
    active = np.arange(lam.size)              # iterate only on frames not yet converged
    for _ in range(_NEWTON_MAX_ITER):
        la, a0, a1 = lam[active], c0[active], c1[active]
        la2 = la * la
        p = la2 * la2 + c2 * la2 + a1 * la + a0
        dp = 4.0 * la2 * la + 2.0 * c2 * la + a1
        step = np.where(dp > 0, p / np.where(dp > 0, dp, 1.0), 0.0)
        lam[active] = la - step
        active = active[np.abs(step) > 1e-15]
        if active.size == 0:
            break
    adj = _adjugate4(_shifted(K, lam))[0]
    norms = np.stack([sum(x * x for x in row) for row in adj])
    best = norms.argmax(axis=0)
    q = _normalise([np.choose(best, [adj[r][j] for r in range(4)]) for j in range(4)], ok)
    for _ in range(2):
        lam = sum(q[i] * K[i][j] * q[j] for i in range(4) for j in range(4))
        adj = _adjugate4(_shifted(K, lam))[0]
        q = _normalise([sum(adj[i][j] * q[j] for j in range(4)) for i in range(4)], ok)
    w, x, y, z = q
    R = np.empty((S.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R, ~ok

def skeletal_frame(m1, m2, m3, origin=None) -> np.ndarray:
    """Skeletal (anatomical) frame from three landmarks, the seed's construction.

    ``fx = (m3 - m2) x (m1 - m2)``, ``fz = m2 - m3``, ``fy = fz x fx``, each normalised;
    the origin is ``m2`` unless `origin` is given. ``fz`` points from m3 to m2 (e.g.
    distal to proximal when m3 is the distal landmark), ``fx`` is normal to the plane of
    the three markers.

    Parameters
    ----------
    m1, m2, m3 : array_like of shape (..., 3)
        Landmark positions in the lab, metres; NaN = missing. Batch axes broadcast.
    origin : array_like of shape (..., 3), optional
        Frame origin in the lab, metres (e.g. a joint centre); default `m2`.

    Returns
    -------
    T_lab_skel : ndarray of shape (..., 4, 4)
        Columns of the rotation are fx, fy, fz in the lab. NaN in the 12 upper entries
        where any input is NaN or the markers are collinear (one ``RuntimeWarning`` per
        call gives the number of collinear frames).
    """
    m1, m2, m3, origin = _markers(m1, m2, m3, origin)
    a, b = m3 - m2, m1 - m2
    fx = np.cross(a, b)
    fz = m2 - m3
    fy = np.cross(fz, fx)
    return _assemble(fx, fy, fz, origin, _collinear(a, b, fx), "skeletal_frame")


def segment_frame(m1, m2, m3, origin=None) -> np.ndarray:
    """Segment (technical) frame from three markers, the seed's construction.

    ``tx = m3 - m2``, ``tz = (m3 - m2) x (m1 - m2)``, ``ty = tz x tx``, each normalised;
    the origin is ``m2`` unless `origin` is given. ``tx`` points from m2 to m3, ``tz``
    is normal to the plane of the three markers and ``ty`` lies in it, towards m1.

    Parameters
    ----------
    m1, m2, m3 : array_like of shape (..., 3)
        Marker positions in the lab, metres; NaN = missing. Batch axes broadcast.
    origin : array_like of shape (..., 3), optional
        Frame origin in the lab, metres; default `m2`.

    Returns
    -------
    T_lab_seg : ndarray of shape (..., 4, 4)
        Columns of the rotation are tx, ty, tz in the lab. NaN in the 12 upper entries
        where any input is NaN or the markers are collinear (one ``RuntimeWarning`` per
        call gives the number of collinear frames).
    """
    m1, m2, m3, origin = _markers(m1, m2, m3, origin)
    a, b = m3 - m2, m1 - m2
    tx = a
    tz = np.cross(a, b)
    ty = np.cross(tz, tx)
    return _assemble(tx, ty, tz, origin, _collinear(a, b, tz), "segment_frame")


def fit_pose(reference, observed, *, return_residual: bool = False):
    """Least-squares rigid pose of a marker cluster (Söderkvist & Wedin 1993).

    Finds, for every frame, the rotation ``R`` and translation ``t`` minimising
    ``sum_i w_i |R @ r_i + t - o_i|^2`` over the markers seen in that frame
    (``w_i = 1`` if marker i is seen, else 0): with the weighted centroids ``r_c``,
    ``o_c`` and the cross-covariance ``S = sum_i w_i (r_i - r_c)(o_i - o_c)^T``, R is
    the rotation maximising ``trace(R S)`` and ``t = o_c - R @ r_c``. This is the
    problem Söderkvist & Wedin solve by the SVD ``S^T = U D V^T``,
    ``R = U diag(1, 1, det(U V^T)) V^T``; here the same optimum is computed in
    closed form, element-wise over all frames at once (no loop over frames, no
    per-frame LAPACK call): Horn's unit-quaternion solution, whose eigenvalue is found
    by Newton's method on the characteristic polynomial (Theobald 2005). A quaternion
    is always a proper rotation, so the result is reflection-safe, including noisy
    planar clusters.

    Parameters
    ----------
    reference : array_like of shape (M, 3)
        Marker positions in the segment frame, metres, M >= 3 (e.g. the cluster's
        positions expressed in its own frame during the static trial). A NaN row is a
        marker without a reference position, ignored in every frame.
    observed : array_like of shape (..., M, 3)
        The same markers, same order, in the lab, metres, one set per frame;
        NaN = missing in that frame.
    return_residual : bool
        Also return the per-frame RMS distance between the fitted and observed
        markers, to spot a bad cluster (a marker knocked or mislabelled).

    Returns
    -------
    T_lab_seg : ndarray of shape (..., 4, 4)
        Pose of the segment frame in the lab. NaN (12 upper entries) in frames with
        fewer than 3 seen markers, with the seen markers collinear in `reference`, or
        with all seen markers observed at one point.
    rms : ndarray of shape (...,)
        Only with ``return_residual=True``: RMS residual in metres over the seen
        markers; NaN where the pose is NaN.

    Notes
    -----
    With exact data the fit recovers the pose to rounding error (1e-13 relative,
    tested against a per-frame SVD also for half turns, planar and very thin
    clusters). With isotropic noise of standard deviation sigma on the observed
    markers, the small rotation error has covariance
    ``sigma^2 (sum_i |r_i|^2 I - r_i r_i^T)^-1`` (``r_i`` centred on the seen markers)
    and the seen markers' centroid an error of ``sigma^2 / k`` per axis for k markers:
    spread the markers wide and use more than three.
    """
    ref = check_shape(reference, "(M, 3)", "reference")
    obs = check_shape(observed, "(..., M, 3)", "observed")
    M = ref.shape[0]
    if obs.shape[-2] != M:
        raise MarkerlabError(
            f"`reference` has {M} markers but `observed` has {obs.shape[-2]} "
            f"(shape {obs.shape}). Give the same markers in the same order, observed as "
            "(n_frames, M, 3).")
    if M < 3:
        raise MarkerlabError(
            f"fit_pose needs at least 3 markers in the cluster, got {M}.")
    batch = obs.shape[:-2]
    obs = obs.reshape(-1, M, 3)
    seen = ~np.isnan(obs).any(axis=-1) & ~np.isnan(ref).any(axis=-1)      # (N, M)

    # The reference-only quantities (centroid, collinearity) depend on the frame only
    # through which markers are seen: compute them once per distinct pattern.
    if M <= 62:
        codes = seen.astype(np.int64) @ (np.int64(1) << np.arange(M, dtype=np.int64))
        _, first, inverse = np.unique(codes, return_index=True, return_inverse=True)
    else:
        _, first, inverse = np.unique(seen, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    ref0 = np.nan_to_num(ref)
    pattern_ok = np.zeros(len(first), bool)
    pattern_centroid = np.zeros((len(first), 3))
    for k, f in enumerate(first):                       # a loop over patterns, not frames
        w = seen[f]
        if w.sum() < 3:
            continue
        pts = ref0[w]
        c = pts.mean(axis=0)
        s = np.linalg.svd(pts - c, compute_uv=False)
        pattern_ok[k] = s[1] > _COLLINEAR_RATIO * s[0]
        pattern_centroid[k] = c
    ok = pattern_ok[inverse]                                                 # (N,)
    r_c = pattern_centroid[inverse]                                          # (N, 3)

    w = seen.astype(float)
    obs0 = np.where(seen[..., None], obs, 0.0)
    n_seen = np.maximum(w.sum(axis=-1), 1.0)
    o_c = np.einsum("nm,nmj->nj", w, obs0) / n_seen[:, None]
    # S = sum_i w_i (r_i - r_c) (o_i - o_c)^T, with unseen markers zeroed.
    r_d = np.where(seen[..., None], ref0[None] - r_c[:, None, :], 0.0)      # (N, M, 3)
    o_d = np.where(seen[..., None], obs - o_c[:, None, :], 0.0)
    S = np.swapaxes(r_d, 1, 2) @ o_d
    # Upper bound of the largest eigenvalue: (sum w |r - r_c|^2 + sum w |o - o_c|^2) / 2.
    bound = 0.5 * (np.einsum("nmi,nmi->n", r_d, r_d) + np.einsum("nmi,nmi->n", o_d, o_d))
    S[~ok] = np.eye(3)
    bound[~ok] = 3.0
    R, failed = _rotation_from_cross_covariance(S, bound)
    ok &= ~failed
    t = o_c - (R @ r_c[:, :, None])[:, :, 0]

    T = np.zeros((obs.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[~ok, :3, :] = np.nan
    T[:, 3, 3] = 1.0
    T = T.reshape(batch + (4, 4))
    if not return_residual:
        return T
    fitted = np.einsum("nij,mj->nmi", R, ref0) + t[:, None, :]
    sq = np.where(seen, ((fitted - obs0) ** 2).sum(axis=-1), 0.0)
    rms = np.sqrt(sq.sum(axis=-1) / n_seen)
    rms[~ok] = np.nan
    return T, rms.reshape(batch)


def _rotation_information(ref: np.ndarray) -> np.ndarray:
    """``sum_i |r_i|^2 I - r_i r_i^T`` of markers `ref` (k, 3), centred on their centroid: the
    inverse, in units of the markers' noise variance, of a rigid fit's rotation covariance."""
    c = ref - ref.mean(axis=0)
    return np.sum(c * c) * np.eye(3) - c.T @ c


def rotation_dilution(reference, seen) -> np.ndarray:
    """How much less precisely the seen markers fix a cluster's orientation than all of them.

    For a rigid fit (:func:`fit_pose`) with isotropic marker noise, the rotation error has
    covariance ``sigma^2 J^-1`` with ``J = sum_i |r_i|^2 I - r_i r_i^T`` over the seen markers
    (centred on their centroid). The dilution of a frame is the largest ratio, over the
    directions of rotation, of the standard deviation with the markers seen there to that
    with the whole cluster: ``sqrt(max eig(J_seen^-1 J_all))``, as the dilution of precision
    of a satellite fix compares a geometry with the ideal one. It is 1 with every marker
    seen, grows as the seen markers huddle (one tag's corners of a cluster of three tags:
    about 9), and is infinite when they are fewer than 3 or collinear.

    Parameters
    ----------
    reference : array_like of shape (M, 3)
        The cluster's markers in its own frame, metres (NaN rows: no reference, never seen).
    seen : array_like of bool, shape (..., M)
        Which markers are seen in each frame.

    Returns
    -------
    ndarray of shape (...,)
        The dilution per frame (>= 1; inf without a pose).
    """
    ref = check_shape(reference, "(M, 3)", "reference")
    seen = np.asarray(seen, dtype=bool)
    M = ref.shape[0]
    if seen.shape[-1:] != (M,):
        raise MarkerlabError(f"`seen` must end with the cluster's {M} markers, got shape {seen.shape}.")
    has_ref = np.isfinite(ref).all(axis=-1)
    flat = seen.reshape(-1, M) & has_ref
    out = np.full(flat.shape[0], np.inf)
    if has_ref.sum() < 3:
        return out.reshape(seen.shape[:-1])
    j_all = _rotation_information(ref[has_ref])
    patterns, inverse = np.unique(flat, axis=0, return_inverse=True)
    value = np.full(len(patterns), np.inf)
    for k, w in enumerate(patterns):                    # a loop over patterns, not frames
        if w.sum() < 3:
            continue
        vals, vecs = np.linalg.eigh(_rotation_information(ref[w]))
        if vals[0] <= _COLLINEAR_RATIO * max(vals[-1], np.finfo(float).tiny):
            continue
        # J_seen^-1/2 J_all J_seen^-1/2 is symmetric and has the eigenvalues of J_seen^-1 J_all
        half = vecs @ np.diag(vals ** -0.5) @ vecs.T
        value[k] = np.sqrt(max(np.linalg.eigvalsh(half @ j_all @ half)[-1], 1.0))
    out = value[inverse.reshape(-1)]
    return out.reshape(seen.shape[:-1])
