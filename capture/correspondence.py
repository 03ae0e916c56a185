"""Identical markers in 3D: per-frame multi-camera correspondence of blobs, with ghost rejection.

Identical spheres cannot be told apart in one image; which blob of one camera is which blob of
another is decided by geometry, frame by frame, within each colour group (what commercial
systems call reconstruction; Hartley & Zisserman 2004, ch. 9-12):

1. **Epipolar candidates.** For every pair of cameras, every pair of blobs of one frame and
   one colour group whose undistorted normalised points ``x_i``, ``x_j`` satisfy the epipolar
   constraint ``x_j^T E_ji x_i = 0`` (``E_ji = [t_ji]_x R_ji``, H&Z 9.6) to within
   ``epipolar_px`` pixels (the distance of each point from the other's epipolar line, in
   pixels of its camera) and whose rays meet in front of both cameras.
2. **Support.** Each candidate pair's ray midpoint is projected into every other camera; the
   nearest blob of that frame and group within ``support_px`` joins the candidate's set.
   The same marker found from several camera pairs gives the same set, kept once. The pair
   without its support is kept as a fallback: a blob near the projection may be another
   marker's, in front of this one on the line of sight of a camera that does not see it
   (in a static trial, in every frame), and then belongs to that marker.
3. **Triangulation** of every candidate set at once with :func:`capture.triangulation.triangulate`
   (DLT + Gauss-Newton, outlying views dropped); sets whose reprojection error exceeds
   ``max_error_px`` are discarded.
   With the spheres' size known, a set whose blob in some view is not the size of the sphere at
   the set's depth is discarded (a sliver of a sphere peeking out behind a limb has its centre
   pixels off; a nearer or farther marker's blob is another size).
4. **Consistent assignment.** Candidates compete for blobs: each blob is used by at most one
   point. They are ranked by number of views (more first), then by the number of other
   candidates they share a blob with (fewer first: a wrong match between two markers' blobs
   competes with both markers' true matches), then by reprojection error; the assignment is
   the greedy one in that order (accept the best candidate, drop every candidate sharing one
   of its blobs, repeat), computed in rounds over all frames at once: every candidate that is
   the best of every blob it uses is accepted in a round, which gives exactly the sequential
   greedy result. The fallbacks of step 2 come after all other candidates: a pair is taken
   without its support only when no other candidate wanted its two blobs.

A **ghost** is a point built from blobs of different markers. Ghosts that survive step 4 come
from blobs whose own marker is seen by one camera only (its other views hidden); they are
short-lived, and :func:`capture.tracking3d.link_tracks` drops tracks too short to be markers.

Everything is vectorised over frames and blobs (chunks of frames bound the memory); Python
loops run over camera pairs only.

Conventions: blob centres are distorted pixels (x = column, y = row); points are lab metres;
missing is NaN, an unused view is -1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from calibration.rig import CameraRig
from capture.blobs import BlobTable
from capture.triangulation import triangulate
from kinematics.validation import MarkerlabError

__all__ = ["CorrespondenceError", "FramePoints", "reconstruct_frames"]


class CorrespondenceError(MarkerlabError):
    """Bad input to the multi-camera correspondence."""


@dataclass(frozen=True, eq=False)
class FramePoints:
    """Unlabelled 3D points of a trial, one row per point, frames in ascending order.

    Attributes
    ----------
    frame : ndarray of int of shape (P,)
        Frame index of each point.
    points : ndarray of shape (P, 3)
        Lab coordinates, metres.
    group : ndarray of int of shape (P,)
        Colour group index (into `groups`).
    n_views : ndarray of int of shape (P,)
        Cameras used.
    reprojection_error : ndarray of shape (P,)
        RMS pixel error over the views used, pixels.
    residual : ndarray of shape (P,)
        RMS distance from the point to the rays of its views, metres (pixel error times
        depth over focal length: what C3D files store as a residual).
    views : ndarray of int of shape (P, n_cams)
        Row of each camera's :class:`~capture.blobs.BlobTable` used, -1 for none.
    groups : tuple of str
        Colour group names.
    n_frames : int
        Frames in the trial.
    cameras : tuple of str
        Camera names, in the order of the `views` columns.
    """

    frame: np.ndarray
    points: np.ndarray
    group: np.ndarray
    n_views: np.ndarray
    reprojection_error: np.ndarray
    residual: np.ndarray
    views: np.ndarray
    groups: tuple[str, ...]
    n_frames: int
    cameras: tuple[str, ...]

    def __post_init__(self):
        for name in ("frame", "points", "group", "n_views", "reprojection_error", "residual", "views"):
            getattr(self, name).setflags(write=False)

    def __len__(self) -> int:
        return len(self.frame)

    def frame_slices(self) -> np.ndarray:
        """Row ranges per frame: ``rows[f]:rows[f + 1]`` are frame f's points, (n_frames + 1,)."""
        return np.searchsorted(self.frame, np.arange(self.n_frames + 1))

    def select(self, rows) -> FramePoints:
        """The points of `rows` (a boolean mask or indices, kept in frame order)."""
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        rows = np.sort(rows)
        return FramePoints(self.frame[rows], self.points[rows], self.group[rows], self.n_views[rows],
                           self.reprojection_error[rows], self.residual[rows], self.views[rows],
                           self.groups, self.n_frames, self.cameras)

    @classmethod
    def from_arrays(cls, frame, points, *, group=None, n_frames=None, groups=("spheres",),
                    n_cams: int = 0) -> FramePoints:
        """Points given directly (e.g. read from a file of unlabelled points): no views known."""
        frame = np.asarray(frame, dtype=np.int64)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if frame.shape != (len(pts),):
            raise CorrespondenceError(f"Expected one frame index per point ({len(pts)}), got shape "
                                      f"{frame.shape}.")
        order = np.argsort(frame, kind="stable")
        n = len(pts)
        g = np.zeros(n, np.int64) if group is None else np.asarray(group, np.int64)
        return cls(frame[order], pts[order], g[order], np.zeros(n, np.int64), np.full(n, np.nan),
                   np.full(n, np.nan), np.full((n, n_cams), -1, np.int64), tuple(groups),
                   int(frame.max() + 1 if n_frames is None and n else (n_frames or 0)),
                   tuple(f"cam_{k}" for k in range(n_cams)))


def _essential(cam_i, cam_j) -> np.ndarray:
    """E (3, 3) with x_j^T E x_i = 0 for normalised homogeneous points of cameras i and j."""
    R = cam_j.rotation_matrix @ cam_i.rotation_matrix.T
    t = cam_j.translation - R @ cam_i.translation
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return tx @ R


def _focal(cam) -> float:
    return 0.5 * (cam.matrix[0, 0] + cam.matrix[1, 1])


@dataclass
class _CameraChunk:
    """One camera's blobs of a chunk of frames."""

    rows: np.ndarray        # (n,) rows of the camera's BlobTable
    key: np.ndarray         # (n,) frame-in-chunk * n_groups + group, sorted
    xh: np.ndarray          # (n, 3) undistorted normalised homogeneous points
    ray: np.ndarray         # (n, 3) unit ray directions, lab
    uv: np.ndarray          # (n, 2) distorted pixels


def _chunk(cam, table: BlobTable, lo: int, hi: int, f0: int, n_groups: int) -> _CameraChunk:
    rows = np.arange(lo, hi)
    key = (table.frame[rows] - f0) * n_groups + table.group[rows]
    order = np.argsort(key, kind="stable")
    rows, key = rows[order], key[order]
    xy = cam.undistort(table.centres[rows], tol_px=1e-3)
    ok = np.isfinite(xy).all(axis=1)
    rows, key, xy = rows[ok], key[ok], xy[ok]
    xh = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    ray = xh @ cam.rotation_matrix
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    return _CameraChunk(rows, key, xh, ray, np.ascontiguousarray(table.centres[rows]))


@numba.njit(cache=True, nogil=True)
def _epipolar_kernel(key_i, key_j, xi, xj, E, fi, fj, thr, out_a, out_b):  # pragma: no cover
    """Pairs (a, b) with key_i[a] == key_j[b] (both sorted) whose points are within `thr` pixels
    of each other's epipolar lines; written to out_a, out_b. Returns the count, or -1 when the
    buffers are too small."""
    n = 0
    p = 0
    q = 0
    ni, nj = key_i.shape[0], key_j.shape[0]
    while p < ni and q < nj:
        if key_i[p] < key_j[q]:
            p += 1
        elif key_i[p] > key_j[q]:
            q += 1
        else:
            k = key_i[p]
            p1 = p
            while p1 < ni and key_i[p1] == k:
                p1 += 1
            q1 = q
            while q1 < nj and key_j[q1] == k:
                q1 += 1
            for a in range(p, p1):
                l0 = E[0, 0] * xi[a, 0] + E[0, 1] * xi[a, 1] + E[0, 2]
                l1 = E[1, 0] * xi[a, 0] + E[1, 1] * xi[a, 1] + E[1, 2]
                l2 = E[2, 0] * xi[a, 0] + E[2, 1] * xi[a, 1] + E[2, 2]
                nl = np.sqrt(l0 * l0 + l1 * l1)
                for b in range(q, q1):
                    alg = abs(xj[b, 0] * l0 + xj[b, 1] * l1 + l2)
                    if alg * fj > thr * nl:
                        continue
                    m0 = E[0, 0] * xj[b, 0] + E[1, 0] * xj[b, 1] + E[2, 0]
                    m1 = E[0, 1] * xj[b, 0] + E[1, 1] * xj[b, 1] + E[2, 1]
                    if alg * fi > thr * np.sqrt(m0 * m0 + m1 * m1):
                        continue
                    if n >= out_a.shape[0]:
                        return -1
                    out_a[n] = a
                    out_b[n] = b
                    n += 1
            p = p1
            q = q1
    return n


def _pair_candidates(rig, cams, i: int, j: int, epipolar_px: float):
    """Candidate blob pairs of cameras i, j: (a, b) chunk indices and the rays' midpoints (n, 3)."""
    ci, cj = cams[i], cams[j]
    E = _essential(rig[i], rig[j])
    cap = 8 * (len(ci.key) + len(cj.key)) + 16
    while True:
        a = np.empty(cap, np.int64)
        b = np.empty(cap, np.int64)
        n = _epipolar_kernel(ci.key, cj.key, ci.xh, cj.xh, E, _focal(rig[i]), _focal(rig[j]),
                             float(epipolar_px), a, b)
        if n >= 0:
            break
        cap *= 4
    a, b = a[:n], b[:n]
    # midpoint of the closest approach of the two rays (unit directions u, v)
    u, v = ci.ray[a], cj.ray[b]
    w0 = rig[i].center - rig[j].center
    uv = np.sum(u * v, axis=1)
    d = u @ w0
    e = v @ w0
    den = 1.0 - uv * uv
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (uv * e - d) / den
        t = (e - uv * d) / den
    front = (s > 0) & (t > 0) & (den > 1e-9)
    X = 0.5 * (rig[i].center + s[:, None] * u + rig[j].center + t[:, None] * v)
    return a[front], b[front], X[front]


@numba.njit(cache=True, nogil=True)
def _nearest_kernel(lo, hi, uv, q, radius, out):  # pragma: no cover
    """For each query q[i] (2,), the index in lo[i]:hi[i] of the nearest uv within radius (-1)."""
    r2 = radius * radius
    for i in range(q.shape[0]):
        best = r2
        out[i] = -1
        for j in range(lo[i], hi[i]):
            d = (uv[j, 0] - q[i, 0]) ** 2 + (uv[j, 1] - q[i, 1]) ** 2
            if d <= best:
                best = d
                out[i] = j


def _support(rig, cams, X: np.ndarray, key: np.ndarray, k: int, support_px: float) -> np.ndarray:
    """Row (in camera k's table) of the blob nearest each point's projection, -1 if none near."""
    out = np.full(len(X), -1, np.int64)
    ck = cams[k]
    if not len(ck.rows) or not len(X):
        return out
    uv = rig[k].project(X)
    ok = np.flatnonzero(np.isfinite(uv).all(axis=1))
    if not len(ok):
        return out
    lo = np.searchsorted(ck.key, key[ok], side="left")     # the blobs of the same frame and group
    hi = np.searchsorted(ck.key, key[ok], side="right")
    idx = np.empty(len(ok), np.int64)
    _nearest_kernel(lo, hi, ck.uv, np.ascontiguousarray(uv[ok]), float(support_px), idx)
    out[ok] = np.where(idx >= 0, ck.rows[np.maximum(idx, 0)], -1)
    return out


def _candidate_sets(rig, cams, epipolar_px, support_px) -> tuple[np.ndarray, np.ndarray]:
    """Unique candidate view sets (n, C) of table rows (-1 = view not used), and whether each is
    a supported pair's fallback without its support (bool (n,))."""
    C = len(rig)
    sets, fallbacks = [], []
    for i in range(C):
        for j in range(i + 1, C):
            a, b, X = _pair_candidates(rig, cams, i, j, epipolar_px)
            if not len(a):
                continue
            v = np.full((len(a), C), -1, np.int64)
            v[:, i] = cams[i].rows[a]
            v[:, j] = cams[j].rows[b]
            key = cams[i].key[a]
            bare = v.copy()
            for k in range(C):
                if k not in (i, j):
                    v[:, k] = _support(rig, cams, X, key, k, support_px)
            sets.append(v)
            # the pair on its own too, where a support blob may be another marker's (one in front
            # of this marker on the line of sight of a camera that cannot see it)
            fallbacks.append(bare[(v >= 0).sum(axis=1) > 2])
    if not sets:
        return np.zeros((0, C), np.int64), np.zeros(0, bool)
    n_first = sum(len(v) for v in sets)
    sets = np.concatenate(sets + fallbacks)
    # the same set found from several camera pairs: keep one (rows hashed to one int64 each),
    # a set found with its support before the same set as a fallback
    weights = np.random.default_rng(0).integers(1, 2 ** 62, C, dtype=np.int64) | 1
    with np.errstate(over="ignore"):
        h = (sets + 1) @ weights
    _, first = np.unique(h, return_index=True)
    return sets[first], first >= n_first


def _greedy_assignment(views: np.ndarray, rank: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Accepted candidates (bool (n,)) of the greedy one-use-per-blob assignment in `rank` order
    (0 = best), by rounds: a candidate best among all alive candidates on each of its blobs
    is accepted, and every candidate sharing a blob with it dies."""
    n, C = views.shape
    used = views >= 0
    gid = np.where(used, views + offsets[:C], -1)        # global blob ids
    n_blobs = int(offsets[-1])
    alive = np.ones(n, bool)
    accepted = np.zeros(n, bool)
    big = np.iinfo(np.int64).max
    while alive.any():
        best = np.full(n_blobs + 1, big)
        sel = used & alive[:, None]
        np.minimum.at(best, gid[sel], np.broadcast_to(rank[:, None], gid.shape)[sel])
        local = alive & np.all(~used | (best[np.where(used, gid, n_blobs)] == rank[:, None]), axis=1)
        accepted |= local
        taken = np.zeros(n_blobs + 1, bool)
        taken[gid[used & local[:, None]]] = True
        alive &= ~local & ~np.any(used & taken[np.where(used, gid, n_blobs)], axis=1)
    return accepted


def _residual_m(rig, used: np.ndarray, view_error: np.ndarray, points: np.ndarray) -> np.ndarray:
    """RMS over the views used (used, view_error (C, n)) of pixel error x depth / focal, metres."""
    out2 = np.zeros(points.shape[0])
    for k, cam in enumerate(rig):
        z = points @ cam.rotation_matrix[2] + cam.translation[2]
        out2 += np.where(used[k], (view_error[k] * z / _focal(cam)) ** 2, 0.0)
    n = used.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(out2 / n), np.nan)


def _sizes_agree(rig, blobs, views: np.ndarray, points: np.ndarray, radius: float, tolerance: float) -> np.ndarray:
    """(n,) whether every view of each candidate has the blob radius of a sphere of `radius`
    metres at the candidate's depth (a blob without a radius agrees)."""
    ok = np.ones(len(views), bool)
    lo, hi = 1.0 - tolerance, 1.0 / (1.0 - tolerance)
    for c, (cam, t) in enumerate(zip(rig, blobs)):
        has = views[:, c] >= 0
        if not has.any():
            continue
        z = points[has] @ cam.rotation_matrix[2] + cam.translation[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = t.radii[views[has, c]] / (_focal(cam) * radius / z)
        ok[np.flatnonzero(has)[(ratio < lo) | (ratio > hi)]] = False      # NaN ratios pass
    return ok


def _check_inputs(rig, blobs, epipolar_px, support_px, max_error_px, min_cameras) -> None:
    if not isinstance(rig, CameraRig):
        raise CorrespondenceError(f"Expected `rig` to be a CameraRig, got {type(rig).__name__}. "
                                  "Load one with CameraRig.load(path).")
    if len(blobs) != len(rig):
        raise CorrespondenceError(f"Expected one BlobTable per camera of the rig ({len(rig)}: "
                                  f"{list(rig.names)}), got {len(blobs)}.")
    for name, t in zip(rig.names, blobs):
        if not isinstance(t, BlobTable):
            raise CorrespondenceError(f"Expected a BlobTable for camera {name!r}, got {type(t).__name__}.")
        if t.groups != blobs[0].groups or t.n_frames != blobs[0].n_frames:
            raise CorrespondenceError(
                f"Camera {name!r} has groups {t.groups} and {t.n_frames} frames, camera "
                f"{rig.names[0]!r} {blobs[0].groups} and {blobs[0].n_frames}: every camera's blobs "
                "must come from the same frames with the same colour groups.")
    for name, v in (("epipolar_px", epipolar_px), ("support_px", support_px), ("max_error_px", max_error_px)):
        if not (np.isfinite(v) and v > 0):
            raise CorrespondenceError(f"Expected `{name}` > 0 pixels, got {v!r}.")
    if isinstance(min_cameras, bool) or not isinstance(min_cameras, int | np.integer) or min_cameras < 2:
        raise CorrespondenceError(f"Expected `min_cameras` to be an integer >= 2, got {min_cameras!r}.")


def reconstruct_frames(rig: CameraRig, blobs: Sequence[BlobTable], *, epipolar_px: float = 2.0,
                       support_px: float = 2.5, max_error_px: float = 1.5, outlier_px: float = 1.5,
                       min_cameras: int = 2, pixel_noise: float = 0.3, sphere_radius: float | None = None,
                       size_tolerance: float = 0.2, chunk_frames: int = 128) -> FramePoints:
    """Unlabelled 3D points of every frame from the blobs of identical markers.

    Parameters
    ----------
    rig : CameraRig
        Calibrated cameras, in the order of `blobs`.
    blobs : sequence of BlobTable
        Each camera's blobs over the trial (same frames, same colour groups).
    epipolar_px : float
        Largest distance of a blob from the epipolar line of its partner, pixels (about 4-6
        standard deviations of the blob centres plus the calibration's error).
    support_px : float
        Largest distance of a third camera's blob from a candidate's projection, pixels.
    max_error_px : float
        Largest RMS reprojection error of an accepted point, pixels.
    outlier_px : float
        A view of a 3+ view point off by more than this (pixels) is dropped from it.
    min_cameras : int
        Fewest views of a point (2 or more).
    pixel_noise : float
        Standard deviation of the blob centres, pixels (for the triangulation's covariance).
    sphere_radius : float, optional
        The spheres' radius, metres: a candidate with a view whose blob radius is not that of
        the sphere at the candidate's depth (``f radius / z``, within `size_tolerance`, as a
        fraction) is refused: the blob is a sliver of a sphere hidden behind a limb (its centre
        pixels off) or another marker's. Blobs without a radius (NaN) are not checked.
    size_tolerance : float
        Blob radii from ``(1 - size_tolerance)`` to ``1 / (1 - size_tolerance)`` of the
        sphere's are accepted.
    chunk_frames : int
        Frames handled together (bounds the memory of the all-pairs step).

    Returns
    -------
    FramePoints
        Every accepted point with its views; each blob is used at most once.

    Raises
    ------
    CorrespondenceError
        A wrong rig or blob tables, or invalid options.
    """
    _check_inputs(rig, blobs, epipolar_px, support_px, max_error_px, min_cameras)
    C = len(rig)
    n_frames = blobs[0].n_frames
    n_groups = len(blobs[0].groups)
    slices = [t.frame_slices() for t in blobs]
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in blobs])])
    parts, fallback = [], []
    for f0 in range(0, max(n_frames, 1), int(chunk_frames)):   # chunks of frames, not frames
        f1 = min(f0 + int(chunk_frames), n_frames)
        cams = [_chunk(cam, t, s[f0], s[f1], f0, n_groups) for cam, t, s in zip(rig, blobs, slices)]
        views, fb = _candidate_sets(rig, cams, epipolar_px, support_px)
        if len(views):
            parts.append(views)
            fallback.append(fb)
    views = np.concatenate(parts) if parts else np.zeros((0, C), np.int64)
    fallback = np.concatenate(fallback) if fallback else np.zeros(0, bool)
    obs = np.full((C, len(views), 2), np.nan)
    for c, t in enumerate(blobs):
        has = views[:, c] >= 0
        obs[c, has] = t.centres[views[has, c]]
    tri = triangulate(rig, obs, min_cameras=min_cameras, pixel_noise=pixel_noise,
                      outlier_threshold=outlier_px)
    views = np.where(tri.used.T, views, -1)
    ok = np.isfinite(tri.points[:, 0]) & (tri.reprojection_error <= max_error_px) & \
        (tri.n_cameras >= min_cameras)
    if sphere_radius is not None:
        ok &= _sizes_agree(rig, blobs, views, tri.points, float(sphere_radius), float(size_tolerance))
    # rank: more views, fewer competitors (among the candidates that are not fallbacks), smaller
    # error; the fallbacks after all others, for the blobs no other candidate took
    gid = np.where(views >= 0, views + offsets[:C], offsets[-1])
    usage = np.bincount(gid[ok & ~fallback].ravel(), minlength=offsets[-1] + 1)
    usage[-1] = 1
    conflicts = (usage[gid] - 1).sum(axis=1)
    cand = np.flatnonzero(ok)
    order = np.lexsort((tri.reprojection_error[cand], conflicts[cand], -tri.n_cameras[cand],
                        fallback[cand]))
    rank = np.empty(len(cand), np.int64)
    rank[order] = np.arange(len(cand))
    acc = cand[_greedy_assignment(views[cand], rank, offsets)]
    frame = np.full(len(acc), -1, np.int64)
    group = np.zeros(len(acc), np.int64)
    for c, t in enumerate(blobs):                      # any view gives the frame and the group
        has = views[acc, c] >= 0
        frame[has] = t.frame[views[acc[has], c]]
        group[has] = t.group[views[acc[has], c]]
    order = np.argsort(frame, kind="stable")
    acc, frame, group = acc[order], frame[order], group[order]
    pts = tri.points[acc]
    residual = _residual_m(rig, tri.used[:, acc], tri.view_error[:, acc], pts)
    return FramePoints(frame, pts, group,
                       tri.n_cameras[acc].astype(np.int64), tri.reprojection_error[acc], residual,
                       views[acc], blobs[0].groups, n_frames, tuple(rig.names))
