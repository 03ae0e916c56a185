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
by singular value decomposition with the reflection guard, weighting each marker by
whether it was seen in that frame.

References
----------
Söderkvist I, Wedin P-Å (1993). Determining the movements of the skeleton using
well-configured markers. J Biomech 26(12):1473-1477.
Kabsch W (1976). A solution for the best rotation to relate two sets of vectors.
Acta Cryst A32:922-923.
"""

from __future__ import annotations

import warnings

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = ["fit_pose", "segment_frame", "skeletal_frame"]

# Markers count as collinear when the sine of the angle at m2 is below this.
_COLLINEAR_SIN = 1e-9
# A cluster counts as collinear when its second singular value is below this
# fraction of its first (spread across the line / along it).
_COLLINEAR_RATIO = 1e-6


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
    (``w_i = 1`` if marker i is seen, else 0): weighted centroids, the 3x3
    cross-covariance ``A = sum_i w_i (o_i - o_c)(r_i - r_c)^T``, its SVD
    ``A = U S V^T`` and ``R = U diag(1, 1, det(U V^T)) V^T`` (the reflection guard
    keeps R a proper rotation even for noisy planar clusters), ``t = o_c - R @ r_c``.
    All frames are solved at once (batched SVD); there is no loop over frames.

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
        fewer than 3 seen markers or with the seen markers collinear.
    rms : ndarray of shape (...,)
        Only with ``return_residual=True``: RMS residual in metres over the seen
        markers; NaN where the pose is NaN.

    Notes
    -----
    With exact data the fit recovers the pose to rounding error; with isotropic noise
    of standard deviation sigma the rotation error scales as sigma / (cluster radius).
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
    # A = sum_i w_i (o_i - o_c) r_i^T; the ref centroid term vanishes with centred o.
    A = np.einsum("nm,nmi,mj->nij", w, obs0 - o_c[:, None, :], ref0)
    A[~ok] = np.eye(3)
    U, _, Vt = np.linalg.svd(A)
    R = U @ Vt
    # Reflection guard: where det(U V^T) = -1, flip the least significant direction,
    # R = U diag(1, 1, -1) V^T = U V^T - 2 u3 v3^T.
    det = np.einsum("ni,ni->n", R[:, :, 0], np.cross(R[:, :, 1], R[:, :, 2]))
    flip = det < 0
    if flip.any():
        R[flip] -= 2.0 * U[flip, :, 2, None] * Vt[flip, None, 2, :]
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
