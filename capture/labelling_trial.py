"""The machinery of :func:`capture.labelling.label_trial`: labels for pieces of tracks.

A trial's tracks are cut into pieces where they break a segment's rigid geometry; each piece
gets one label or none. See :mod:`capture.labelling` for the method; this module holds its
state (:class:`TrialLabelling`) on plain arrays: the subject's reference geometry, the
segments' label rows, parents and pivots, and the trial's points.

Conventions: lab metres; frames 0-based; -1 = no label.
"""

from __future__ import annotations

from collections.abc import Mapping

import numba
import numpy as np

from capture.segment_fit import (
    apply,
    consistent_poses,
    match_segment,
    prediction_spread,
    resolve_assignment,
)
from capture.tracking3d import Tracks

__all__ = ["TrialLabelling"]

_UP = np.array([0.0, 0.0, 1.0])
#: Noise assumed for the markers a segment's pose is fitted to (2-view points), metres.
_SIGMA = 0.002
#: Farthest a weakly predicted marker may be from its prediction, metres.
_REACH = 0.25


@numba.njit(cache=True, nogil=True)
def _accept_kernel(cand_piece, cand_label, start, stop, occ, piece_label):  # pragma: no cover
    """Give candidates (in order) their label when the piece has none and the label is free over
    the piece's frames; marks `occ` (n_frames, L). Returns the number given."""
    n = 0
    for c in range(cand_piece.shape[0]):
        p = cand_piece[c]
        lab = cand_label[c]
        if piece_label[p] >= 0:
            continue
        free = True
        for f in range(start[p], stop[p]):
            if occ[f, lab]:
                free = False
                break
        if not free:
            continue
        piece_label[p] = lab
        for f in range(start[p], stop[p]):
            occ[f, lab] = True
        n += 1
    return n


def _forward_fill(flag: np.ndarray, known: np.ndarray, first: np.ndarray) -> np.ndarray:
    """`flag` with unknown entries taken from the last known one of their run (runs start where
    `first`); leading unknowns from the first known one of the run."""
    n = len(flag)
    idx = np.arange(n)
    run = np.cumsum(first) - 1
    last = np.maximum.accumulate(np.where(known, idx, -1))
    start = np.flatnonzero(first)[run]
    ok = last >= start
    nxt = np.minimum.accumulate(np.where(known, idx, n)[::-1])[::-1]
    src = np.where(ok, last, np.minimum(nxt, n - 1))
    return np.where(known, flag, flag[src])


class TrialLabelling:
    """Labels of the pieces of one trial's tracks.

    Parameters
    ----------
    reference : ndarray of shape (L, 3)
        The subject's static marker positions, lab metres (NaN rows: never labelled).
    segments : mapping name -> ndarray of int
        Label rows of each segment, proximal first.
    parent : mapping name -> name or None
    pivot : mapping name -> int
    label_group : ndarray of int of shape (L,)
        Colour group of each label in the trial's group numbering (-1: any).
    tracks : Tracks
    gate : float
        Metres: a marker within this of its prediction follows it.
    locked : mapping int -> int, optional
        Tracks labelled from the start (track -> label row; markers labelled by another
        means), never unlabelled or split.
    """

    def __init__(self, reference, segments: Mapping[str, np.ndarray], parent, pivot, label_group,
                 tracks: Tracks, gate: float, locked: Mapping[int, int] | None = None):
        ok = tracks.track >= 0
        pts = tracks.points
        self.ref = np.asarray(reference, float)
        self.segments = {n: np.asarray(r) for n, r in segments.items() if len(r) >= 3}
        self.seg_of = np.full(len(self.ref), -1, np.int64)
        K = max((len(r) for r in self.segments.values()), default=0)
        self.padded = np.full((len(self.segments), K), -1, np.int64)
        for k, rows in enumerate(self.segments.values()):
            self.seg_of[rows] = k
            self.padded[k, :len(rows)] = rows
        self.parent, self.pivot = dict(parent), dict(pivot)
        self.label_group = np.asarray(label_group)
        self.X = pts.points[ok]
        self.frame = pts.frame[ok]
        self.group = pts.group[ok]
        self.rows = np.flatnonzero(ok)                  # rows of tracks.points
        self.piece = tracks.track[ok].copy()
        self.piece_label = np.full(tracks.n_tracks, -1, np.int64)
        self.locked = np.zeros(tracks.n_tracks, bool)
        for t, lab in (locked or {}).items():
            self.piece_label[t] = lab
            self.locked[t] = True
        self.F, self.L = tracks.n_frames, len(self.ref)
        self.gate = float(gate)
        self.slices = np.searchsorted(self.frame, np.arange(self.F + 1))
        self.swaps = 0
        self.seeds = 0
        self.tried: set[int] = set()

    # ------------------------------------------------------------------ state
    def ranges(self):
        """First frame and last frame + 1 of every piece."""
        n = len(self.piece_label)
        start = np.full(n, self.F, np.int64)
        stop = np.zeros(n, np.int64)
        np.minimum.at(start, self.piece, self.frame)
        np.maximum.at(stop, self.piece, self.frame + 1)
        return start, np.maximum(stop, start)

    def point_labels(self) -> np.ndarray:
        return self.piece_label[self.piece]

    def labelled_positions(self) -> np.ndarray:
        Y = np.full((self.F, self.L, 3), np.nan)
        lab = self.point_labels()
        ok = lab >= 0
        Y[self.frame[ok], lab[ok]] = self.X[ok]
        return Y

    def occupancy(self) -> np.ndarray:
        """(F, L) bool: a labelled piece holds the label over its frame range."""
        start, stop = self.ranges()
        lab = np.flatnonzero(self.piece_label >= 0)
        diff = np.zeros((self.F + 1, self.L), np.int64)
        np.add.at(diff, (start[lab], self.piece_label[lab]), 1)
        np.add.at(diff, (stop[lab], self.piece_label[lab]), -1)
        return np.cumsum(diff, axis=0)[:-1] > 0

    def poses(self):
        """Each segment's consistent pose per frame, the predicted label positions (F, L, 3),
        the labelled samples inconsistent with their segment (F, L), and where a prediction is
        weak (F, L; the markers fitted are nearly collinear)."""
        Y = self.labelled_positions()
        rows = self.padded                                  # (S, K) label rows, -1 padding
        ref = np.where(rows[..., None] >= 0, self.ref[np.maximum(rows, 0)], np.nan)
        obs = np.where(rows[..., None] >= 0, Y[:, np.maximum(rows, 0)], np.nan)
        T_all, inc = consistent_poses(ref, obs, self.gate)   # (F, S, 4, 4), (F, S, K)
        pred_s = apply(T_all, ref)                            # (F, S, K, 3)
        used = np.isfinite(obs[..., 0]) & ~inc & np.isfinite(T_all[..., :1, 0])
        spread = np.stack([prediction_spread(ref[s], used[:, s], _SIGMA) for s in range(len(rows))], axis=1)
        pred = np.full_like(Y, np.nan)
        bad = np.zeros((self.F, self.L), bool)
        weak = np.zeros((self.F, self.L), bool)
        real = rows >= 0
        s_idx, k_idx = np.nonzero(real)
        lab = rows[real]
        pred[:, lab] = pred_s[:, s_idx, k_idx]
        bad[:, lab] = inc[:, s_idx, k_idx]
        weak[:, lab] = spread[:, s_idx, k_idx] > self.gate / 3
        self.Y, self.weak = Y, weak
        T = {name: T_all[:, s] for s, name in enumerate(self.segments)}
        return T, pred, bad

    def _split(self, flag: np.ndarray, which: np.ndarray) -> np.ndarray:
        """Cut the pieces `which` (bool per piece) where `flag` (bool per point) changes along
        their frames; returns the piece of each point's run flag (bool per new piece id)."""
        sel = np.flatnonzero(which[self.piece])
        order = sel[np.lexsort((self.frame[sel], self.piece[sel]))]
        p, fl = self.piece[order], flag[order]
        first = np.r_[True, p[1:] != p[:-1]]
        change = first | np.r_[False, fl[1:] != fl[:-1]]
        new = change & ~first
        n0 = len(self.piece_label)
        ids = np.where(new, n0 + np.cumsum(new) - 1, -1)
        ids = np.where(change, np.where(first, p, ids), 0)
        run_id = np.maximum.accumulate(np.where(change, np.arange(len(order)), 0))
        self.piece[order] = ids[run_id]
        self.piece_label = np.concatenate([self.piece_label, self.piece_label[p[new]]])
        self.locked = np.concatenate([self.locked, self.locked[p[new]]])
        run_flag = np.zeros(len(self.piece_label), bool)
        run_flag[self.piece[order]] = fl
        return run_flag

    # ------------------------------------------------------------------ rounds
    def split_inconsistent(self, bad: np.ndarray) -> int:
        """Unlabel the runs of labelled samples that break their segment's geometry."""
        lab = self.point_labels()
        flag = np.zeros(len(lab), bool)
        ok = (lab >= 0) & ~self.locked[self.piece]
        flag[ok] = bad[self.frame[ok], lab[ok]]
        which = np.zeros(len(self.piece_label), bool)
        which[self.piece[flag]] = True
        if not which.any():
            return 0
        run_flag = self._split(flag, which)
        self.piece_label[run_flag] = -1
        self.swaps += int(which.sum())
        return int(which.sum())

    def _scores(self, pred: np.ndarray, occ: np.ndarray):
        """hits, misses and summed distances (n_pieces, L) of unlabelled points against the free
        predictions of each label, and the near flag of each unlabelled point per label."""
        u = np.flatnonzero(self.piece_label[self.piece] < 0)
        n_p = len(self.piece_label)
        hits = np.zeros((n_p, self.L), np.int64)
        miss = np.zeros((n_p, self.L), np.int64)
        dsum = np.zeros((n_p, self.L))
        fu, pu, gu = self.frame[u], self.piece[u], self.group[u]
        for lab in range(self.L):                        # a loop over labels, vectorised over points
            d = np.linalg.norm(self.X[u] - pred[fu, lab], axis=1)
            valid = np.isfinite(d) & ~occ[fu, lab]
            if self.label_group[lab] >= 0:
                valid &= gu == self.label_group[lab]
            near = valid & (d < self.gate)
            weak = valid & self.weak[fu, lab] & (d < _REACH)
            if weak.any():                               # a weak prediction: the distances decide
                near[weak] = self._distances_fit(u[weak], lab)
            hits[:, lab] = np.bincount(pu[near], minlength=n_p)
            miss[:, lab] = np.bincount(pu[valid & ~near], minlength=n_p)
            dsum[:, lab] = np.bincount(pu[near], d[near], minlength=n_p)
        return u, hits, miss, dsum

    def _distances_fit(self, points: np.ndarray, lab: int) -> np.ndarray:
        """Whether each point is at label `lab`'s distances (within the gate) from every labelled
        marker of its segment in its frame (trilateration; the segment's pose is weak there)."""
        rows = self.segments[list(self.segments)[self.seg_of[lab]]]
        rows = rows[rows != lab]
        d_ref = np.linalg.norm(self.ref[rows] - self.ref[lab], axis=1)
        Yp = self.Y[self.frame[points]][:, rows]                # (n, k, 3)
        e = np.abs(np.linalg.norm(self.X[points, None] - Yp, axis=-1) - d_ref)
        seen = np.isfinite(e)
        worst = np.where(seen, e, 0.0).max(axis=1)
        return (seen.sum(axis=1) >= 3) & (worst < self.gate)

    def propose(self, pred: np.ndarray) -> int:
        """Label unlabelled pieces that follow a free prediction; split those that follow one
        only part of the time. Returns the number of pieces changed."""
        occ = self.occupancy()
        u, hits, miss, dsum = self._scores(pred, occ)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = dsum / hits
        p, lab = np.nonzero((hits > 0) & (miss == 0))
        order = np.lexsort((mean[p, lab], -hits[p, lab]))
        start, stop = self.ranges()
        n = _accept_kernel(p[order], lab[order], start, stop, occ, self.piece_label)
        # pieces following their best label only part of the time: cut where that changes
        best = np.argmax(hits, axis=1)
        nb = np.arange(len(best))
        mixed = (hits[nb, best] > 0) & (miss[nb, best] > 0) & (self.piece_label < 0)
        if not mixed.any():
            return n
        lab_u = best[self.piece[u]]
        d = np.linalg.norm(self.X[u] - pred[self.frame[u], lab_u], axis=1)
        near = np.zeros(len(self.piece), bool)
        known = np.zeros(len(self.piece), bool)
        near[u] = d < self.gate
        known[u] = np.isfinite(d) & ~occ[self.frame[u], lab_u]
        sel = np.flatnonzero(mixed[self.piece])
        order = sel[np.lexsort((self.frame[sel], self.piece[sel]))]
        first = np.r_[True, self.piece[order][1:] != self.piece[order][:-1]]
        near[order] = _forward_fill(near[order], known[order], first)
        self._split(near, mixed)
        self.swaps += int(mixed.sum())
        return n + int(mixed.sum())

    # ------------------------------------------------------------------ seeding
    def seed(self, f: int, T: dict) -> int:
        """Find the segments without a pose in frame f among its unlabelled points, proximal first
        (:func:`capture.segment_fit.match_segment`, the parent's pose placing each child)."""
        self.tried.add(f)
        at = np.arange(self.slices[f], self.slices[f + 1])
        unl = at[self.piece_label[self.piece[at]] < 0]
        poses = {n: T[n][f] for n in self.segments if n in T and np.isfinite(T[n][f]).all()}
        if not len(unl) or len(poses) == len(self.segments):
            return 0
        self.seeds += 1
        free = np.ones(len(unl), bool)
        found = {}
        lab_at = self.piece_label[self.piece[at]]
        for name, rows in self.segments.items():
            if name in poses:
                continue
            mine = at[np.isin(lab_at, rows)]              # its markers labelled in this frame
            cand = np.concatenate([unl[free], mine])
            up = self.parent.get(name)
            prior = apply(poses[up], self.ref[self.pivot[name]][None])[0] if up in poses else None
            piv = int(np.flatnonzero(rows == self.pivot[name])[0]) if self.pivot[name] in rows else 0
            fit = match_segment(self.ref[rows], self.X[cand], self.gate, prior=prior, pivot=piv,
                                ref_group=self.label_group[rows], pt_group=self.group[cand])
            if fit is None or fit.rms > (0.4 if len(fit.rows) == 3 else 0.6) * self.gate:
                continue
            # the markers already labelled must keep their labels
            took = cand[fit.cols]
            own = self.piece_label[self.piece[took]]
            if np.any((own >= 0) & (own != rows[fit.rows])) or len(fit.rows) - np.sum(own >= 0) < 1:
                continue
            poses[name] = found[name] = fit.T
            free[np.isin(unl, took)] = False
        if not found:
            return 0
        point = resolve_assignment(self.ref, found, self.segments, self.X[unl], self.gate,
                                   ref_group=self.label_group, pt_group=self.group[unl])
        lab = np.flatnonzero(point >= 0)
        start, stop = self.ranges()
        return _accept_kernel(self.piece[unl[point[lab]]], lab, start, stop, self.occupancy(),
                              self.piece_label)

    def seed_frame(self, T: dict) -> int | None:
        """The untried frame with the most unlabelled samples (weighted by their pieces' lengths,
        at least 3: not a lone ghost) where a segment has no pose, or None."""
        unl = self.piece_label[self.piece] < 0
        if not unl.any():
            return None
        length = np.bincount(self.piece, minlength=len(self.piece_label))
        score = np.bincount(self.frame[unl], length[self.piece[unl]], minlength=self.F)
        unposed = np.zeros(self.F, bool)
        for name in self.segments:
            unposed |= ~np.isfinite(T[name][:, 0, 0]) if name in T else True
        score[(score < 3) | ~unposed] = 0
        if self.tried:
            score[np.fromiter(self.tried, np.int64)] = 0
        f = int(np.argmax(score))
        return f if score[f] > 0 else None

    def run(self, *, max_rounds: int = 30, max_seeds: int = 20) -> None:
        """Seed, propagate and split until nothing changes."""
        T, pred, bad = self.poses()
        f = self.seed_frame(T)
        seeds = 0
        while f is not None and seeds < max_seeds:
            seeds += 1
            self.seed(f, T)
            for _ in range(max_rounds):
                T, pred, bad = self.poses()
                changed = self.split_inconsistent(bad)
                if changed:
                    T, pred, bad = self.poses()
                changed += self.propose(pred)
                if not changed:
                    break
            T, pred, bad = self.poses()
            f = self.seed_frame(T)
