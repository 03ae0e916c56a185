"""Rigid fits of a segment's marker geometry to unlabelled points, and its poses over a trial.

The geometry behind labelling identical markers (:mod:`capture.labelling`):

- :func:`assign_points`: the optimal one-to-one assignment of predicted marker positions to
  points within a gate (Hungarian method, ``scipy.optimize.linear_sum_assignment``; Kuhn
  1955, Crouse 2016), colour groups kept apart.
- :func:`icp_assign`: iterative closest points with that assignment (Besl & McKay 1992):
  assign, fit the rigid pose (or similarity, Umeyama 1991) of the matched markers, repeat
  with a shrinking gate.
- :func:`fit_segments`: every segment of a body from a whole-body guess, proximal to distal:
  a segment starts from its parent's fitted pose turned about the lateral axis through the
  marker nearest the parent (the joint region) by each of a few angles, and keeps the start
  whose fit matches most markers, then the lowest RMS; :func:`resolve_assignment` then
  assigns all segments' predictions to the points at once, so that no point gets two labels.
- :func:`match_segment`: a segment found anywhere, in any pose, from its exact geometry (the
  static trial's): every triple of points whose three distances match a triple of the
  segment's markers (the widest triangles first) is a pose hypothesis, scored by how many of
  the segment's other markers it predicts onto points; a mirror image matches the triangle
  but not the markers off its plane. Near-ties between different point sets are settled by a
  prior (where the segment's pivot should be, from its parent), else the match is refused.
- :func:`consistent_poses`: a segment's pose in every frame from its labelled markers,
  vectorised over frames and segments (:func:`rigid_fits`), trimmed: while the worst
  marker is farther than a gate from the fit, it is left out and the pose fitted again.
  What is left out is inconsistent with the segment's rigid geometry (a swapped or wrong
  label); with fewer than 3 markers left the frame has no pose and every marker is
  inconsistent.

References: Besl PJ, McKay ND (1992) A method for registration of 3-D shapes, IEEE PAMI
14:239-256. Umeyama S (1991) Least-squares estimation of transformation parameters between
two point patterns, IEEE PAMI 13:376-380. Crouse DF (2016) On implementing 2D rectangular
assignment algorithms, IEEE Trans. Aerosp. Electron. Syst. 52:1679-1696.

Conventions: lab metres; ``T`` maps reference coordinates to the lab (``p = R r + t``); NaN =
missing; -1 = no point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

__all__ = ["SegmentFit", "assign_points", "consistent_poses", "fit_segments", "icp_assign",
           "match_segment", "prediction_spread", "refine_assignment", "resolve_assignment", "rigid_fits",
           "rotation_about", "segment_residuals"]

_BIG = 1e9
#: refine_assignment: a marker without a point costs as much as one this many times `cap` off.
_MISSING = 1.5


@dataclass(frozen=True)
class SegmentFit:
    """A rigid fit of reference markers to points: pose, matched rows, RMS distance (metres)."""

    T: np.ndarray          # (4, 4) reference -> lab
    rows: np.ndarray       # matched reference markers
    cols: np.ndarray       # their points
    rms: float

    @property
    def score(self) -> tuple:
        return (len(self.rows), -self.rms)


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``R p + t`` for T (..., 4, 4) and points (..., n, 3)."""
    return p @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def rotation_about(axis, angle: float, pivot) -> np.ndarray:
    """Transform (4, 4) turning by `angle` (radians) about the line through `pivot` along `axis`."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(pivot) - R @ np.asarray(pivot)
    return T


def _similarity(ref: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Least-squares similarity (4, 4) (scale in the rotation block) mapping ref (n, 3) to obs."""
    mr, mo = ref.mean(axis=0), obs.mean(axis=0)
    a, b = ref - mr, obs - mo
    U, S, Vt = np.linalg.svd(b.T @ a)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / max((a ** 2).sum(), 1e-12))
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mo - s * R @ mr
    return T


def assign_points(pred, pts, gate: float, pred_group=None, pt_group=None):
    """One-to-one assignment of predicted positions to points, nearest in total, within `gate`.

    Parameters
    ----------
    pred : ndarray of shape (k, 3)
        Predicted marker positions, lab metres (NaN rows take no point).
    pts : ndarray of shape (n, 3)
        Points, lab metres.
    gate : float
        Largest distance of a match, metres.
    pred_group, pt_group : ndarray of int, optional
        Colour groups; a marker only takes a point of its group (-1: any).

    Returns
    -------
    rows, cols : ndarray of int
        Matched markers and points.
    dist : ndarray
        Their distances, metres.
    """
    if len(pred) == 0 or len(pts) == 0:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0)
    D = cdist(np.nan_to_num(pred, nan=_BIG), pts)
    if pred_group is not None and pt_group is not None:
        clash = (pred_group[:, None] != pt_group[None, :]) & (pred_group[:, None] >= 0)
        D[clash] = _BIG
    cost = np.where(D < gate, D, _BIG)
    rows, cols = linear_sum_assignment(cost)
    ok = D[rows, cols] < gate
    return rows[ok], cols[ok], D[rows[ok], cols[ok]]


def icp_assign(ref, pts, T0, gates: Sequence[float], *, scale: bool = False, ref_group=None,
               pt_group=None) -> SegmentFit | None:
    """Iterative closest points with one-to-one assignment, from pose T0, gates shrinking.

    At each gate the markers are assigned and the pose refitted to the matches (a gate
    matching fewer than 3 keeps the pose); returns the fit at the last gate, or None when
    it matches fewer than 3 markers.
    """
    T = np.asarray(T0, float)
    for gate in list(gates) + [gates[-1]]:
        rows, cols, _ = assign_points(apply(T, ref), pts, gate, ref_group, pt_group)
        if len(rows) < 3:
            continue
        T_new = _similarity(ref[rows], pts[cols]) if scale else rigid_fits(ref[rows], pts[cols])
        if np.isfinite(T_new).all():
            T = T_new
    rows, cols, dist = assign_points(apply(T, ref), pts, gates[-1], ref_group, pt_group)
    if len(rows) < 3:
        return None
    return SegmentFit(T, rows, cols, float(np.sqrt(np.mean(dist ** 2))))


def fit_segments(ref, segments: Mapping[str, np.ndarray], parent: Mapping[str, str | None],
                 pivot: Mapping[str, int], pts, T_body, lateral, angles_deg: Sequence[float],
                 gates: Sequence[float], *, ref_group=None, pt_group=None,
                 known: Mapping[str, np.ndarray] | None = None) -> dict[str, SegmentFit | None]:
    """Fit every segment's reference markers to the points, proximal to distal.

    Parameters
    ----------
    ref : ndarray of shape (L, 3)
        Reference marker positions (any frame in which the body pose `T_body` is given), metres.
    segments : mapping name -> ndarray of int
        Marker rows of each segment, in proximal-to-distal order (parents first).
    parent : mapping name -> name or None
        Each segment's proximal neighbour.
    pivot : mapping name -> int
        The marker row of each segment nearest its parent (the joint region).
    pts : ndarray of shape (n, 3)
        Unlabelled points, lab metres.
    T_body : ndarray of shape (4, 4)
        Guess of the whole body's pose (reference -> lab).
    lateral : array_like of shape (3,)
        The subject's lateral axis in the lab (the flexion axis of the legs).
    angles_deg : sequence of float
        Start rotations of each segment about the lateral axis, degrees.
    gates : sequence of float
        ICP gates, metres, shrinking.
    known : mapping name -> ndarray (4, 4), optional
        Poses already known (not fitted again, used as parents).

    Returns
    -------
    dict name -> SegmentFit or None
        None where no start matched 3 markers.
    """
    known = dict(known or {})
    fits: dict[str, SegmentFit | None] = {}
    poses: dict[str, np.ndarray] = dict(known)
    for name, rows in segments.items():
        if name in known:
            continue
        up = parent.get(name)
        T_start = poses.get(up, T_body) if up is not None else T_body
        piv = apply(T_start, ref[pivot[name]][None])[0]
        g = None if ref_group is None else ref_group[rows]
        best = None
        for a in angles_deg:
            T0 = rotation_about(lateral, np.deg2rad(a), piv) @ T_start
            fit = icp_assign(ref[rows], pts, T0, gates, ref_group=g, pt_group=pt_group)
            if fit is not None and (best is None or fit.score > best.score):
                best = fit
        fits[name] = None if best is None else SegmentFit(best.T, rows[best.rows], best.cols, best.rms)
        if best is not None:
            poses[name] = best.T
    return fits


def _triangles(ref: np.ndarray, n: int = 10) -> list[tuple[int, int, int]]:
    """Up to n marker triples of `ref` (finite rows), widest triangle first."""
    ok = np.flatnonzero(np.isfinite(ref[:, 0]))
    tri = [(a, b, c) for i, a in enumerate(ok) for j, b in enumerate(ok[i + 1:], i + 1) for c in ok[j + 1:]]
    area = [np.linalg.norm(np.cross(ref[b] - ref[a], ref[c] - ref[a])) for a, b, c in tri]
    order = np.argsort(area)[::-1][:n]
    return [tri[k] for k in order if area[k] > 1e-4]


def _hypotheses(ref, pts, D, tol, ref_group, pt_group):
    """Pose hypotheses (H, 4, 4) from point triples matching the distances of marker triples."""
    out = []
    for a, b, c in _triangles(ref):
        dab, dac, dbc = (np.linalg.norm(ref[i] - ref[j]) for i, j in ((a, b), (a, c), (b, c)))
        p, q = np.nonzero(np.abs(D - dab) < tol)
        if ref_group is not None and pt_group is not None:
            keep = ((ref_group[a] < 0) | (pt_group[p] == ref_group[a])) & \
                ((ref_group[b] < 0) | (pt_group[q] == ref_group[b]))
            p, q = p[keep], q[keep]
        third = (np.abs(D[p] - dac) < tol) & (np.abs(D[q] - dbc) < tol)
        if ref_group is not None and pt_group is not None and ref_group[c] >= 0:
            third &= pt_group[None, :] == ref_group[c]
        h, r = np.nonzero(third)
        if len(h):
            obs = np.stack([pts[p[h]], pts[q[h]], pts[r]], axis=1)
            out.append(rigid_fits(ref[[a, b, c]], obs))
    return np.concatenate(out) if out else np.zeros((0, 4, 4))


def match_segment(ref, pts, gate: float, *, tol: float | None = None, prior=None, pivot: int = 0,
                  reach: float = 0.25, ref_group=None, pt_group=None) -> SegmentFit | None:
    """Find a segment among points from its exact marker geometry, in any pose.

    Parameters
    ----------
    ref : ndarray of shape (k, 3)
        The segment's markers in any one frame (e.g. the static trial), metres; NaN = unknown.
    pts : ndarray of shape (n, 3)
        Unlabelled points, lab metres.
    gate : float
        A predicted marker within this of a point matches it, metres.
    tol : float, optional
        Tolerance on each inter-marker distance, metres (default 0.6 gate).
    prior : array_like of shape (3,) or (k, 3), optional
        Where the marker `pivot` is expected (e.g. from the parent segment), or where every
        marker is (NaN rows: unknown), lab metres; hypotheses farther than `reach` (RMS over the
        markers) are refused, and of those matching as many markers about as well (RMS within
        half of `tol`), the nearest is taken.
    ref_group, pt_group : ndarray of int, optional
        Colour groups of the markers and points (-1: any).

    Returns
    -------
    SegmentFit or None
        The one-to-one assignment at the best hypothesis; None if no triple matches, or if two
        hypotheses on different points match as many markers as well and no prior decides.
    """
    ref = np.asarray(ref, float)
    tol = 0.6 * gate if tol is None else tol
    if len(pts) < 3 or np.isfinite(ref[:, 0]).sum() < 3:
        return None
    D = cdist(pts, pts)
    np.fill_diagonal(D, np.inf)
    T = _hypotheses(ref, pts, D, tol, ref_group, pt_group)
    if not len(T):
        return None
    pred = apply(T, np.nan_to_num(ref))                          # (H, k, 3)
    dist, idx = cKDTree(pts).query(pred, k=1)
    dist[:, ~np.isfinite(ref[:, 0])] = np.inf
    if ref_group is not None and pt_group is not None:
        dist[(ref_group[None] >= 0) & (pt_group[np.minimum(idx, len(pts) - 1)] != ref_group[None])] = np.inf
    hit = dist < gate
    count = hit.sum(axis=1)
    rms = np.sqrt(np.where(hit, dist ** 2, 0).sum(axis=1) / np.maximum(count, 1))
    if prior is None:
        away = np.zeros(len(T))
    else:
        prior = np.asarray(prior, float)
        if prior.ndim == 1:                                      # where the pivot should be
            away = np.linalg.norm(pred[:, pivot] - prior, axis=1)
        else:                                                    # where every marker should be
            seen = np.isfinite(prior[:, 0]) & np.isfinite(ref[:, 0])
            away = np.sqrt(np.mean(np.sum((pred[:, seen] - prior[seen]) ** 2, axis=-1), axis=1))
    ok = (count >= 3) & (away <= reach)
    if not ok.any():
        return None
    # most markers matched; among those fitting as well (within the distance tolerance), the one
    # nearest the prior, else the smallest RMS (refused if another place fits about as well)
    top = ok & (count == count[ok].max())
    close = top & (rms <= rms[top].min() + 0.5 * tol)
    key = away if prior is not None else rms
    best = int(np.flatnonzero(close)[np.argmin(key[close])])
    sets = np.where(hit, idx, -1)
    rivals = np.flatnonzero(top & np.any(sets != sets[best], axis=1))
    if len(rivals) and prior is None and rms[rivals].min() - rms[best] < 0.2 * gate:
        return None                                              # two places fit as well
    known = np.flatnonzero(np.isfinite(ref[:, 0]))
    fit = icp_assign(ref[known], pts, T[best], (gate,), pt_group=pt_group,
                     ref_group=None if ref_group is None else ref_group[known])
    return None if fit is None else SegmentFit(fit.T, known[fit.rows], fit.cols, fit.rms)


def resolve_assignment(ref, poses: Mapping[str, np.ndarray], segments: Mapping[str, np.ndarray], pts,
                       gate: float, *, ref_group=None, pt_group=None) -> np.ndarray:
    """Point (or -1) of every reference marker from its segment's pose, one point per marker."""
    L = len(ref)
    pred = np.full((L, 3), np.nan)
    for name, T in poses.items():
        rows = segments[name]
        pred[rows] = apply(T, ref[rows])
    rows, cols, _ = assign_points(pred, pts, gate, ref_group, pt_group)
    out = np.full(L, -1, np.int64)
    out[rows] = cols
    return out


def rigid_fits(ref, observed, weights=None) -> np.ndarray:
    """Least-squares rigid poses of many marker sets at once, each with its own reference.

    The Söderkvist & Wedin (1993) solution (SVD of the weighted cross-covariance, reflection
    corrected), batched over every leading axis: what :func:`kinematics.frames.fit_pose` does for
    one reference, here for a reference per batch item, so that all segments of all frames are
    one call (numpy's batched SVD: no per-call cost that grows with the number of segments).

    Parameters
    ----------
    ref : ndarray of shape (..., k, 3)
        Reference markers, metres; NaN rows are ignored.
    observed : ndarray of shape (..., k, 3)
        Observed markers, lab metres; NaN = not seen (ignored).
    weights : ndarray of shape (..., k), optional
        Weight of each marker (default 1): the weighted least-squares pose.

    Returns
    -------
    ndarray of shape (..., 4, 4)
        Reference -> lab; NaN (upper 12 entries) with fewer than 3 markers seen.
    """
    ref, obs = np.broadcast_arrays(np.asarray(ref, float), np.asarray(observed, float))
    seen = np.isfinite(ref[..., 0]) & np.isfinite(obs[..., 0])
    w = seen.astype(np.float64)
    if weights is not None:
        w = w * np.broadcast_to(np.asarray(weights, float), w.shape)
        seen &= w > 0
    count = seen.sum(axis=-1)
    n = w.sum(axis=-1)
    r = np.where(w[..., None] > 0, ref, 0.0)
    o = np.where(w[..., None] > 0, obs, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rc = (w[..., None] * r).sum(axis=-2) / n[..., None]
        oc = (w[..., None] * o).sum(axis=-2) / n[..., None]
    enough = count >= 3
    rc, oc = np.where(enough[..., None], rc, 0.0), np.where(enough[..., None], oc, 0.0)
    S = np.einsum("...k,...ki,...kj->...ij", w, o - oc[..., None, :], r - rc[..., None, :])
    U, _, Vt = np.linalg.svd(S)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= np.where(d == 0, 1.0, d)[..., None]
    R = U @ Vt
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = oc - np.einsum("...ij,...j->...i", R, rc)
    T[..., 3, 3] = 1.0
    T[~enough, :3, :] = np.nan
    return T


def consistent_poses(ref, observed, gate: float):
    """Poses of segments in every frame from their markers, leaving out inconsistent markers.

    Parameters
    ----------
    ref : ndarray of shape (S, k, 3)
        Each segment's reference markers, metres (NaN rows: unknown or padding, never used).
    observed : ndarray of shape (n_frames, S, k, 3)
        Labelled marker positions, lab metres, NaN = not seen.
    gate : float
        A marker farther than this from the fit of the others is inconsistent, metres.

    Returns
    -------
    T : ndarray of shape (n_frames, S, 4, 4)
        Reference -> lab; NaN (upper 12) where fewer than 3 consistent markers remain.
    inconsistent : ndarray of bool of shape (n_frames, S, k)
        Seen markers left out of the fit.
    """
    k = observed.shape[-2]
    seen = np.isfinite(observed[..., 0]) & np.isfinite(ref[..., 0])
    mask = seen.copy()
    for _ in range(max(k - 2, 1)):
        T = rigid_fits(ref, np.where(mask[..., None], observed, np.nan))
        r = np.linalg.norm(observed - apply(T, ref), axis=-1)
        r = np.where(mask & np.isfinite(r), r, -1.0)
        worst = np.argmax(r, axis=-1)
        drop = np.take_along_axis(r, worst[..., None], axis=-1)[..., 0] > gate
        if not drop.any():
            break
        hit = np.zeros_like(mask)
        np.put_along_axis(hit, worst[..., None], drop[..., None], axis=-1)
        mask &= ~hit
    T = rigid_fits(ref, np.where(mask[..., None], observed, np.nan))
    r = np.linalg.norm(observed - apply(T, ref), axis=-1)
    dropped = seen & ~mask
    few = mask.sum(axis=-1) < 3
    unresolved = (few & dropped.any(axis=-1)) | (~few & np.any(mask & ~(r <= gate), axis=-1))
    T[few | unresolved, :3, :] = np.nan
    return T, dropped | (seen & unresolved[..., None])


def prediction_spread(ref, used, sigma: float) -> np.ndarray:
    """How far a segment's predicted markers may be off, from the geometry of the markers fitted.

    A rigid fit to markers ``r_i`` (centred on their centroid) with noise ``sigma`` turns by
    about ``sigma / sqrt(lambda_min)`` about its worst axis, ``lambda_min`` the smallest
    eigenvalue of ``sum_i |r_i|^2 I - r_i r_i^T``; a marker at distance ``rho`` from the
    centroid then moves by about ``sigma rho / sqrt(lambda_min)``. Nearly collinear markers
    (a small ``lambda_min``) predict the markers off their line poorly.

    Parameters
    ----------
    ref : ndarray of shape (k, 3)
        Reference markers, metres.
    used : ndarray of bool of shape (n_frames, k)
        Markers the pose of each frame was fitted to.
    sigma : float
        Noise of the marker positions, metres.

    Returns
    -------
    ndarray of shape (n_frames, k)
        Spread of each marker's prediction, metres; inf where fewer than 3 markers were used.
    """
    w = used.astype(np.float64)
    n = w.sum(axis=1)
    r = np.nan_to_num(ref)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (w @ r) / n[:, None]
        d = r[None] - c[:, None]                                     # (F, k, 3)
        sq = (d ** 2).sum(axis=-1)
        M = np.einsum("fk,fk->f", w, sq)[:, None, None] * np.eye(3) - np.einsum("fk,fki,fkj->fij", w, d, d)
        lam = np.linalg.eigvalsh(np.where(n[:, None, None] >= 3, M, np.eye(3)))[:, 0]
        out = sigma * np.sqrt(sq) / np.sqrt(np.maximum(lam, 1e-12))[:, None]
    return np.where((n >= 3)[:, None], out, np.inf)


def _padded(segments: Mapping[str, np.ndarray]) -> np.ndarray:
    """(S, K) label rows of each segment, -1 padding."""
    K = max((len(r) for r in segments.values()), default=0)
    out = np.full((len(segments), K), -1, np.int64)
    for s, rows in enumerate(segments.values()):
        out[s, :len(rows)] = rows
    return out


def _prior_poses(ref, rows, pts, point, prior: float, weight=None):
    """Each segment's pose (..., S, 4, 4) for assignments `point` (..., L): the rigid fit of its
    reference markers to their points (weight 1) and to the reference itself (weight `prior`:
    the pose is kept near the reference's, so that a segment seen by few markers does not swing
    about them), each marker weighted by `weight` (L,) (default 1); with the reference markers
    (S, K, 3) and which have a point (..., S, K)."""
    real = rows >= 0                                                  # (S, K)
    r = np.maximum(rows, 0)
    p = point[..., r]                                                 # (..., S, K)
    has = real & (p >= 0)
    obs = np.where(has[..., None], pts[np.maximum(p, 0)], np.nan)     # (..., S, K, 3)
    ref_s = np.where(real[..., None], ref[r], np.nan)                 # (S, K, 3)
    both_ref = np.concatenate([ref_s, ref_s], axis=-2)
    both_obs = np.concatenate([obs, np.broadcast_to(ref_s, obs.shape)], axis=-2)
    wm = np.ones(rows.shape) if weight is None else np.where(real, np.asarray(weight, float)[r], 0.0)
    w = np.concatenate([np.broadcast_to(wm, obs.shape[:-1]), np.full(obs.shape[:-1], float(prior))], axis=-1)
    return rigid_fits(both_ref, both_obs, w), ref_s, obs, has


def _segment_costs(ref, rows, pts, point, cap: float, prior: float, weight=None) -> np.ndarray:
    """Cost (..., S) of assignments `point` (..., L): per segment, the truncated squared
    distances min(r^2, cap^2) of its markers from their points, the segment posed by
    :func:`_prior_poses`; (_MISSING cap)^2 for a marker without a point."""
    T, ref_s, obs, has = _prior_poses(ref, rows, pts, point, prior, weight)
    d2 = np.sum((apply(T, ref_s) - obs) ** 2, axis=-1)
    c2 = cap * cap
    cost = np.where(has, np.minimum(np.nan_to_num(d2, nan=c2), c2), _MISSING ** 2 * c2)
    return np.where(rows >= 0, cost, 0.0).sum(axis=-1)


@dataclass(frozen=True, eq=False)
class _Search:
    """What :func:`refine_assignment`'s stages share: the reference (L, 3), the segments' label
    rows (S, K; -1 pads), the points (n, 3), the pose prior and marker weights, the cost cap and
    the reach (metres), the markers held (L,), the colour groups of markers (L,) and points (n,)
    (-1: any) and each marker's segment (L,; -1: none)."""

    ref: np.ndarray
    rows: np.ndarray
    pts: np.ndarray
    prior: float
    weight: np.ndarray | None
    cap: float
    reach: float
    frozen: np.ndarray
    lg: np.ndarray
    pg: np.ndarray
    seg_of: np.ndarray

    @property
    def L(self) -> int:
        return len(self.ref)

    @property
    def n(self) -> int:
        return len(self.pts)


def _search_costs(sr: _Search, point) -> np.ndarray:
    """:func:`_segment_costs` (..., S) of assignments `point` (..., L) of the search."""
    return _segment_costs(sr.ref, sr.rows, sr.pts, point, sr.cap, sr.prior, sr.weight)


def _ok_group(sr: _Search, a, q):
    """Whether markers `a` may take points `q` (their colour groups)."""
    return (sr.lg[a] < 0) | (sr.pg[q] == sr.lg[a])


def _swap_moves(sr: _Search, point):
    """Assignments (M, L) swapping the points of two free markers less than `reach` apart,
    and the two markers each moves (M, 2); None if fewer than two free markers have points."""
    have = np.flatnonzero((point >= 0) & ~sr.frozen & (sr.seg_of >= 0))
    if not len(have) > 1:
        return None
    X = sr.pts[point[have]]
    a, b = np.nonzero(np.triu(np.linalg.norm(X[:, None] - X[None], axis=-1) < sr.reach, 1))
    a, b = have[a], have[b]
    good = _ok_group(sr, a, point[b]) & _ok_group(sr, b, point[a])
    a, b = a[good], b[good]
    P = np.repeat(point[None], len(a), axis=0)
    P[np.arange(len(a)), a], P[np.arange(len(a)), b] = point[b], point[a]
    return P, np.stack([a, b], axis=1)


def _free_point_moves(sr: _Search, point, pred):
    """Assignments (M, L) giving a free marker a free point less than `reach` from its point or
    from its predicted position `pred` (L, 3), and the marker each moves (M, 2; -1 pads); None
    without free points or markers."""
    free = np.setdiff1d(np.arange(sr.n), point[point >= 0])
    cand = np.flatnonzero(~sr.frozen & (sr.seg_of >= 0))
    if not (len(free) and len(cand)):
        return None
    here = np.where((point[cand] >= 0)[:, None, None], sr.pts[np.maximum(point[cand], 0)][:, None], np.nan)
    near = (np.linalg.norm(pred[cand, None] - sr.pts[None, free], axis=-1) < sr.reach) | \
        (np.linalg.norm(here - sr.pts[None, free], axis=-1) < sr.reach)
    a, q = np.nonzero(near)
    a, q = cand[a], free[q]
    good = _ok_group(sr, a, q)
    a, q = a[good], q[good]
    P = np.repeat(point[None], len(a), axis=0)
    P[np.arange(len(a)), a] = q
    return P, np.stack([a, np.full(len(a), -1)], axis=1)


def _moves(sr: _Search, point):
    """Candidate assignments (M, L) and the markers each moves (M, 2; -1 pads)."""
    poses = _prior_poses(sr.ref, sr.rows, sr.pts, point, sr.prior, sr.weight)[0]
    pred = np.full((sr.L, 3), np.nan)
    for s in range(len(sr.rows)):
        real = sr.rows[s] >= 0
        pred[sr.rows[s][real]] = apply(poses[s], sr.ref[sr.rows[s][real]])
    found = [m for m in (_swap_moves(sr, point), _free_point_moves(sr, point, pred)) if m is not None]
    if not found:
        return np.zeros((0, sr.L), np.int64), np.zeros((0, 2), np.int64)
    return np.concatenate([P for P, _ in found]), np.concatenate([who for _, who in found])


def _local_search(sr: _Search, point, max_moves: int):
    """The best improving move made until none improves (or `max_moves`): (point, cost)."""
    cost = _search_costs(sr, point).sum()
    for _ in range(int(max_moves)):
        cand, _ = _moves(sr, point)
        if not len(cand):
            break
        c = _search_costs(sr, cand).sum(axis=-1)
        k = int(np.argmin(c))
        if not c[k] < cost - 1e-9:
            break
        point, cost = cand[k], float(c[k])
    return point, cost


def _segment_maps(sr: _Search, point, s: int, max_maps: int):
    """Assignments (M, L) giving segment s's free markers every injective map into the
    points within `reach` of their predictions (others' points taken from them)."""
    L, n, rows, frozen = sr.L, sr.n, sr.rows, sr.frozen
    labs = rows[s][(rows[s] >= 0)]
    labs = labs[~frozen[labs]]
    if not len(labs):
        return np.zeros((0, L), np.int64)
    pose = _prior_poses(sr.ref, rows[s:s + 1], sr.pts, point, sr.prior, sr.weight)[0][0]
    pred = apply(pose, sr.ref[labs])
    near = np.linalg.norm(pred[:, None] - sr.pts[None], axis=-1) < sr.reach       # (k, n)
    for spread in (near.any(axis=0)[None], near):   # any point near the segment, else near each
        options = [np.r_[np.flatnonzero(spread[min(a, len(spread) - 1)] & _ok_group(sr, lab, np.arange(n))), -1]
                   for a, lab in enumerate(labs)]
        if np.prod([len(o) for o in options], dtype=float) <= max_maps:
            break
    else:
        return np.zeros((0, L), np.int64)
    grid = np.stack(np.meshgrid(*options, indexing="ij"), axis=-1).reshape(-1, len(labs))
    taken = np.where(grid >= 0, grid, -1 - np.arange(len(labs)))
    distinct = np.array([len(np.unique(t)) == len(t) for t in taken])
    grid = grid[distinct]
    out = np.repeat(point[None], len(grid), axis=0)
    owner = np.full(n, -1, np.int64)
    owner[point[point >= 0]] = np.flatnonzero(point >= 0)
    for col, lab in enumerate(labs):
        q = grid[:, col]
        prev = np.where(q >= 0, owner[np.maximum(q, 0)], -1)
        steal = (prev >= 0) & ~np.isin(prev, labs)
        out[np.flatnonzero(steal), prev[steal]] = -1                    # taken from another marker
        out[:, lab] = q
    return out[~np.any(frozen[None] & (out != point[None]), axis=1)]


def _replace_segments(sr: _Search, point, cost, max_moves: int, max_maps: int):
    """Each segment's markers re-placed as a whole (:func:`_segment_maps`), the best map kept
    if it improves, and the local search run again: (point, cost)."""
    for s in range(len(sr.rows)):
        cand = _segment_maps(sr, point, s, max_maps)
        if not len(cand):
            continue
        c = _search_costs(sr, cand).sum(axis=-1)
        k = int(np.argmin(c))
        if c[k] < cost - 1e-9:
            point, cost = _local_search(sr, cand[k], max_moves)
    return point, cost


def _margins(sr: _Search, point, cost) -> np.ndarray:
    """Each marker's margin (L,): sqrt of the cheapest rise of the cost by a move of its point
    (or to it), metres; inf without a move."""
    cand, who = _moves(sr, point)
    margin = np.full(sr.L, np.inf)
    if len(cand):
        delta = np.maximum(_search_costs(sr, cand).sum(axis=-1) - cost, 0.0)
        for col in (0, 1):
            m = who[:, col] >= 0
            np.minimum.at(margin, who[m, col], np.sqrt(delta[m]))
    return margin


def refine_assignment(ref, segments: Mapping[str, np.ndarray], pts, point, *, fixed=(),
                      reach: float = 0.15, cap: float = 0.05, prior: float = 0.3, weight=None,
                      ref_group=None, pt_group=None, max_moves: int = 60,
                      max_maps: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Improve a one-to-one assignment of markers to points by local search on rigid fits.

    The cost of an assignment is the sum over segments of the truncated squared distances
    ``min(r^2, cap^2)`` of each marker from its point, ``(1.5 cap)^2`` for a marker without a
    point (a marker keeps a point that fits badly rather than none),
    each segment posed by the weighted rigid fit (Soderkvist & Wedin 1993) of its reference
    markers to their points and, with weight `prior`, to the reference itself (a segment keeps
    near the reference's pose when few of its markers have points). Moves are swapping the
    points of two markers less than `reach` apart, and giving a marker a free point less than
    `reach` from its point or its predicted position; the best improving move is made until
    none improves (or `max_moves`). Then each segment's markers are placed anew as a whole: every
    one-to-one map of its markers to the points within `reach` of any of its predicted markers
    (or, past `max_maps` maps, of each marker's own prediction; points taken from other markers
    leave those without) is tried, the best kept if it improves, and the local search run
    again. A marker given a point near another marker's
    site, by a template fitted a few centimetres off, breaks its segment's rigid fit and is
    moved; a segment fitted one marker out of step (a foot turned) is placed again.

    Parameters
    ----------
    ref : ndarray of shape (L, 3)
        Reference marker positions (e.g. the posed template), metres.
    segments : mapping name -> ndarray of int
        Marker rows of each segment.
    pts : ndarray of shape (n, 3)
        Points, lab metres.
    point : ndarray of int of shape (L,)
        Point of each marker, -1 for none.
    fixed : iterable of int
        Markers whose point does not change.
    reach, cap : float
        Metres.
    prior : float
        Weight of each reference marker in its segment's pose, relative to a marker's point.
    weight : ndarray of shape (L,), optional
        Weight of each marker's point in its segment's pose (default 1; e.g. less for a cluster
        plate's markers, whose place on the segment the reference knows less well).
    ref_group, pt_group : ndarray of int, optional
        Colour groups (-1: any).

    Returns
    -------
    point : ndarray of int of shape (L,)
        The improved assignment.
    margin : ndarray of shape (L,)
        For each marker, how much the cost rises by the cheapest move of its point (or to it),
        as an equivalent distance ``sqrt(delta)``, metres (inf: no move); a small margin is an
        ambiguous label.
    """
    ref = np.asarray(ref, float)
    pts = np.asarray(pts, float)
    point = np.asarray(point, np.int64).copy()
    L, n = len(ref), len(pts)
    frozen = np.zeros(L, bool)
    frozen[list(fixed)] = True
    seg_of = np.full(L, -1, np.int64)
    for s, r in enumerate(segments.values()):
        seg_of[np.asarray(r)] = s
    sr = _Search(ref, _padded(segments), pts, prior, weight, cap, reach, frozen,
                 np.full(L, -1) if ref_group is None else np.asarray(ref_group),
                 np.full(n, -1) if pt_group is None else np.asarray(pt_group), seg_of)
    point, cost = _local_search(sr, point, max_moves)
    point, cost = _replace_segments(sr, point, cost, max_moves, max_maps)
    return point, _margins(sr, point, cost)


def segment_residuals(ref, segments: Mapping[str, np.ndarray], pts, point, *, prior: float = 0.3,
                      weight=None) -> tuple[np.ndarray, np.ndarray]:
    """Each marker's distance from its segment's fit, as :func:`refine_assignment` poses segments.

    Parameters
    ----------
    ref, segments, pts, point, prior, weight
        As :func:`refine_assignment`.

    Returns
    -------
    distance : ndarray of shape (L,)
        Metres from each marker's point to where its segment's pose puts it; NaN for a marker
        without a point.
    predicted : ndarray of shape (L, 3)
        Where each marker's segment's pose puts it, lab metres (NaN for a marker on no segment).
    """
    ref = np.asarray(ref, float)
    pts = np.asarray(pts, float)
    point = np.asarray(point, np.int64)
    rows = _padded(segments)
    T, ref_s, obs, has = _prior_poses(ref, rows, pts, point, prior, weight)
    pred_s = apply(T, ref_s)
    distance = np.full(len(ref), np.nan)
    predicted = np.full((len(ref), 3), np.nan)
    real = rows >= 0
    predicted[rows[real]] = pred_s[real]
    d = np.linalg.norm(pred_s - obs, axis=-1)
    distance[rows[real & has]] = d[real & has]
    return distance, predicted
