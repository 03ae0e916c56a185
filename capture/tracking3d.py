"""Linking unlabelled 3D points into tracks over frames: prediction, gated assignment, splits.

A track is one marker's continuous path while it is reconstructed (a Vicon or Qualisys
"trajectory" before labelling). Frame by frame, every live track predicts its position with
constant velocity (Kalman's prediction step without the covariance: ``x_f = x_last + v (f -
f_last)``, Bar-Shalom & Li 1995); a track of one point borrows the velocity of the nearest
track of two or more points in that frame (markers near each other ride on the same segment),
so that a marker seen again in the middle of a fast swing is linked from its second frame.

Points are assigned to predictions within the same colour group and within ``gate`` metres
(``first_gate`` for a track of one point that found no neighbour to borrow a velocity from),
nearest first, one point per track and one track per point. A link is made only when it is
unambiguous: the point's next-nearest prediction and the prediction's next-nearest point must
both be more than ``ambiguity`` metres farther than the link. Where the assignment is
ambiguous (two markers crossing within the prediction error), the track ends and the point
starts a new one: continuity is split rather than guessed, and the labeller, which knows each
segment's rigid geometry, joins the pieces again (:mod:`capture.labelling`). A track that
misses more than ``max_gap`` frames ends too.

Tracks shorter than ``min_length`` points can be dropped: points built from wrong matches
(ghosts, :mod:`capture.correspondence`) rarely last more than a frame, while a marker lasts as
long as it is seen. The default keeps every track (the labeller leaves ghosts unlabelled).

The frame-by-frame recursion is compiled (numba); everything else is vectorised.

Reference: Bar-Shalom Y, Li X-R (1995) Multitarget-Multisensor Tracking: Principles and
Techniques. YBS.

Conventions: lab metres; frames are 0-based indices; -1 = no track.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from capture.correspondence import FramePoints
from kinematics.validation import MarkerlabError

__all__ = ["Tracks", "TrackingError", "link_tracks"]


class TrackingError(MarkerlabError):
    """Bad input to 3D tracking."""


@dataclass(frozen=True, eq=False)
class Tracks:
    """Unlabelled tracks: the points of a trial and the track of each.

    Attributes
    ----------
    points : FramePoints
        The reconstructed points, frames in ascending order.
    track : ndarray of int of shape (P,)
        Track of each point (0 .. n_tracks - 1), -1 for a point in no track.
    start, stop : ndarray of int of shape (n_tracks,)
        Each track's first frame and last frame + 1.
    length : ndarray of int of shape (n_tracks,)
        Points in each track.
    group : ndarray of int of shape (n_tracks,)
        Each track's colour group.
    n_split : int
        Links not made because they were ambiguous (each one split a track).
    """

    points: FramePoints
    track: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    length: np.ndarray
    group: np.ndarray
    n_split: int = 0

    def __post_init__(self):
        for name in ("track", "start", "stop", "length", "group"):
            getattr(self, name).setflags(write=False)

    @property
    def n_tracks(self) -> int:
        return len(self.start)

    @property
    def n_frames(self) -> int:
        return self.points.n_frames

    def positions(self) -> np.ndarray:
        """Dense (n_frames, n_tracks, 3) lab metres, NaN where a track has no point."""
        out = np.full((self.n_frames, self.n_tracks, 3), np.nan)
        ok = self.track >= 0
        out[self.points.frame[ok], self.track[ok]] = self.points.points[ok]
        return out


@numba.njit(cache=True, nogil=True)
def _distances(last, vel, last_f, grp, alive, f, X, group, p0, m):  # pragma: no cover
    """Distances (n_alive, m) from each live track's prediction at frame f to the frame's points
    (rows p0 .. p0 + m - 1); inf across colour groups."""
    n_alive = alive.shape[0]
    D = np.full((n_alive, m), np.inf)
    for a in range(n_alive):
        t = alive[a]
        dt = f - last_f[t]
        for j in range(m):
            if grp[t] == group[p0 + j]:
                d = 0.0
                for c in range(3):
                    e = X[p0 + j, c] - (last[t, c] + vel[t, c] * dt)
                    d += e * e
                D[a, j] = np.sqrt(d)
    return D


@numba.njit(cache=True, nogil=True)
def _links(D, gates, ambiguity, alive):  # pragma: no cover
    """The point (-1: none) each live track links to: its nearest, within its gate, nearest to
    it of all tracks, and unambiguous both ways; and the number of links refused as ambiguous."""
    n_alive, m = D.shape
    best_t = np.full(n_alive, np.inf)
    second_t = np.full(n_alive, np.inf)
    arg_t = np.full(n_alive, -1)
    best_p = np.full(m, np.inf)
    second_p = np.full(m, np.inf)
    for a in range(n_alive):
        for j in range(m):
            d = D[a, j]
            if d < best_t[a]:
                second_t[a] = best_t[a]
                best_t[a] = d
                arg_t[a] = j
            elif d < second_t[a]:
                second_t[a] = d
            if d < best_p[j]:
                second_p[j] = best_p[j]
                best_p[j] = d
            elif d < second_p[j]:
                second_p[j] = d
    linked = np.full(m, -1)
    refused = 0
    for a in range(n_alive):
        j = arg_t[a]
        d = best_t[a]
        if j < 0 or d > gates[a] or best_p[j] < d:
            continue                      # no point near, or the point is nearer another track
        if second_t[a] - d <= ambiguity or second_p[j] - d <= ambiguity:
            refused += 1
            continue
        linked[j] = alive[a]
    return linked, refused


@numba.njit(cache=True, nogil=True)
def _link_kernel(slices, X, group, gate, first_gate, ambiguity, max_gap, track):  # pragma: no cover
    """Frame-by-frame linking; writes each point's track id into `track`; returns
    (number of tracks, number of ambiguous links refused)."""
    n_pts = X.shape[0]
    last = np.empty((n_pts, 3))
    vel = np.zeros((n_pts, 3))
    has_vel = np.zeros(n_pts, np.bool_)
    last_f = np.empty(n_pts, np.int64)
    length = np.zeros(n_pts, np.int64)
    grp = np.empty(n_pts, np.int64)
    alive = np.empty(n_pts, np.int64)
    n_alive = n_tracks = refused = 0
    for f in range(slices.shape[0] - 1):
        p0, m = slices[f], slices[f + 1] - slices[f]
        k = 0
        for a in range(n_alive):                           # tracks within max_gap
            if f - last_f[alive[a]] <= max_gap + 1:
                alive[k] = alive[a]
                k += 1
        n_alive = k
        live = alive[:n_alive].copy()
        gates = np.where(has_vel[live], gate, first_gate)
        linked, r = _links(_distances(last, vel, last_f, grp, live, f, X, group, p0, m), gates,
                           ambiguity, live)
        refused += r
        new_first = n_tracks
        for j in range(m):
            p, t = p0 + j, linked[j]
            if t < 0:                                       # a new track
                t = n_tracks
                n_tracks += 1
                length[t] = 0
                grp[t] = group[p]
                alive[n_alive] = t
                n_alive += 1
            else:
                for c in range(3):
                    vel[t, c] = (X[p, c] - last[t, c]) / (f - last_f[t])
                has_vel[t] = True
            for c in range(3):
                last[t, c] = X[p, c]
            last_f[t] = f
            length[t] += 1
            track[p] = t
        for t in range(new_first, n_tracks):    # borrow the nearest established track's velocity
            dmin = np.inf
            for j in range(m):
                s = linked[j]
                if s >= 0 and length[s] >= 2:
                    d = (last[s, 0] - last[t, 0]) ** 2 + (last[s, 1] - last[t, 1]) ** 2 + \
                        (last[s, 2] - last[t, 2]) ** 2
                    if d < dmin:
                        dmin = d
                        has_vel[t] = True
                        vel[t] = vel[s]
        if max_gap == 0:                        # tracks not linked this frame end
            k = 0
            for a in range(n_alive):
                if last_f[alive[a]] == f:
                    alive[k] = alive[a]
                    k += 1
            n_alive = k
    return n_tracks, refused


def link_tracks(points: FramePoints, *, gate: float = 0.03, first_gate: float = 0.1,
                ambiguity: float = 0.01, max_gap: int = 0, min_length: int = 1) -> Tracks:
    """Link each frame's unlabelled points into tracks.

    Parameters
    ----------
    points : FramePoints
        Reconstructed points (e.g. from :func:`capture.correspondence.reconstruct_frames`).
    gate : float
        Largest distance between a point and a track's predicted position, metres. It must
        cover the constant-velocity prediction error, acceleration x frame interval²: about
        16 mm on the foot in gait at 50 Hz, 4 mm at 100 Hz.
    first_gate : float
        The gate of a track's second point when it has no velocity yet (no established track
        near it to borrow one from): the farthest a marker moves in a frame, metres (0.1 m is
        5 m/s at 50 Hz, the foot in swing).
    ambiguity : float
        A link is refused (the track split) unless the next-nearest candidate is this much
        farther, metres.
    max_gap : int
        Frames a track may miss and still continue (0: a marker that is lost and seen again
        starts a new track).
    min_length : int
        Tracks with fewer points are dropped (their points get track -1).

    Returns
    -------
    Tracks

    Raises
    ------
    TrackingError
        Invalid options.
    """
    if not isinstance(points, FramePoints):
        raise TrackingError(f"Expected FramePoints (from reconstruct_frames), got {type(points).__name__}.")
    for name, v in (("gate", gate), ("first_gate", first_gate), ("ambiguity", ambiguity)):
        if not (np.isfinite(v) and v >= 0):
            raise TrackingError(f"Expected `{name}` >= 0 metres, got {v!r}.")
    if not gate > ambiguity:
        raise TrackingError(f"Expected `gate` ({gate} m) larger than `ambiguity` ({ambiguity} m).")
    for name, v, lo in (("max_gap", max_gap, 0), ("min_length", min_length, 1)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise TrackingError(f"Expected `{name}` to be an integer >= {lo}, got {v!r}.")
    track = np.full(len(points), -1, np.int64)
    n_tracks, refused = _link_kernel(points.frame_slices(), np.ascontiguousarray(points.points),
                                     np.ascontiguousarray(points.group), float(gate),
                                     float(max(first_gate, gate)), float(ambiguity), int(max_gap), track)
    length = np.bincount(track, minlength=n_tracks)
    keep = length >= min_length
    new_id = np.where(keep, np.cumsum(keep) - 1, -1)
    track = np.where(track >= 0, new_id[track], -1)
    n = int(keep.sum())
    ok = track >= 0
    start = np.full(n, np.iinfo(np.int64).max)
    stop = np.zeros(n, np.int64)
    np.minimum.at(start, track[ok], points.frame[ok])
    np.maximum.at(stop, track[ok], points.frame[ok] + 1)
    group = np.zeros(n, np.int64)
    group[track[ok]] = points.group[ok]
    return Tracks(points, track, start, stop, length[keep], group, int(refused))
