"""Labelling identical markers from the model and the static trial, as commercial systems do.

Static trial (:func:`label_static`)
-----------------------------------
The subject stands still; each marker is one stationary track (fragments of one marker are
merged). The model's labelling template (:class:`capture.marker_template.LabellingTemplate`:
marker positions on a standing subject, by segment) is placed in the lab from the floor frame
(z up, feet on the floor) and the walking direction (the subject faces it, within
``max_turn_deg``), which settles the left/right and front/back symmetries a rigid fit alone
could not; it is scaled to the subject's size and fitted to the points by a similarity ICP
with one-to-one assignment, then each segment is fitted rigidly on its own, proximal to
distal, from a few rotations about the lateral axis (knees a little bent, toes turned out).
Cluster plates are found first by their exact shape (the template's plate, not scaled: plates
are made, not grown) where the posed template puts them; then all segments' predictions are
assigned to the remaining points at once (:mod:`capture.segment_fit`), and a last pass gives
a marker still without a point the leftover point that is unambiguously nearest it. A segment
with fewer than ``min_markers`` markers found fails: the error names it, lists what was
found, and says how to label one frame by hand instead (``hand_labels``). The labelled static
points are this subject's marker geometry: every segment's rigid inter-marker distances, kept
in the returned :class:`CalibratedLabeller`. The template need only be close: with landmarks
within about 1 cm and plates within about 2 cm (and 10 degrees) of the template's sites the
static trial is labelled in full; markers placed much farther from them may be labelled
wrongly, which is what ``hand_labels`` is for.

Dynamic trials (:func:`label_trial`)
------------------------------------
Labels are given to whole tracks (:mod:`capture.tracking3d`), segment by segment:

1. **Seeding.** In one frame (at first the one whose unlabelled points belong to the longest
   tracks), each segment without a pose is found among the points from this subject's exact
   geometry, in whatever pose it is (:func:`capture.segment_fit.match_segment`: triples of
   points at the distances of triples of the segment's markers, scored by the other
   markers they predict; a mirror image fits the triangle, not the rest), proximal to
   distal, the parent's pose telling where the segment's joint region should be; markers of
   the segment already labelled in that frame take part and must keep their labels.
2. **Propagation.** In every frame, each segment's pose is fitted to its labelled markers
   (trimmed: a marker that breaks the segment's rigid geometry is left out, see
   :func:`capture.segment_fit.consistent_poses`), and predicts its missing markers. An
   unlabelled track takes the label whose prediction it follows, within ``gate`` in every
   frame where that label is predicted and free; competing tracks are taken best first, one
   track per label at a time. Where the markers a pose is fitted to are nearly collinear (the
   foot's heel, toe and fifth metatarsal when the first is hidden) the prediction of the
   others is weak (:func:`capture.segment_fit.prediction_spread`), and a track follows a
   label there when its distances to the segment's labelled markers are the label's
   (trilateration). A track that follows a prediction in some frames and not in
   others is split where it changes (two markers swapped by the tracker).
3. **Swaps.** A labelled track whose points are left out of their segment's fit is split
   there; the pieces go back to step 2 (counted as swaps corrected).
4. Steps 2-3 repeat until nothing changes; then a new seed is tried where segments have no
   pose but unlabelled points remain (a segment lost from view and seen again), up to
   ``max_seeds`` times.

What is left unlabelled (ghosts, markers not in the template, spurious reflections) is kept
as unlabelled trajectories ``*0``, ``*1``, ... in order of appearance, as Vicon writes them.

Conventions: lab metres, Z up (docs/conventions.md); NaN = missing; -1 = no label.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from capture.labelling_trial import TrialLabelling
from capture.marker_template import LabellingTemplate, segment_markers
from capture.segment_fit import (
    SegmentFit,
    apply,
    assign_points,
    fit_segments,
    icp_assign,
    match_segment,
    rigid_fits,
)
from capture.tracking3d import Tracks
from capture.trajectories import MarkerTrajectories
from kinematics.model import Model
from kinematics.validation import MarkerlabError

__all__ = ["CalibratedLabeller", "LabellingError", "LabellingReport", "StaticLabellingError",
           "label_static", "label_trial"]

_UP = np.array([0.0, 0.0, 1.0])


class LabellingError(MarkerlabError):
    """Bad input to marker labelling."""


class StaticLabellingError(LabellingError):
    """The static trial could not be labelled from the template."""


@dataclass(frozen=True, eq=False)
class CalibratedLabeller:
    """A subject's marker geometry from the static trial, for labelling its dynamic trials.

    Attributes
    ----------
    labels : tuple of str
        Every label it gives.
    segment_names : tuple of str
        The model's segments, proximal first.
    segment_of : ndarray of int of shape (L,)
        Index into `segment_names` of each label's segment.
    parent : tuple of int
        Each segment's proximal segment (index, -1 for the root).
    pivot : tuple of int
        Each segment's label nearest its parent (the joint region).
    reference : ndarray of shape (L, 3)
        Each marker's position in the static trial, lab metres; NaN = not found there (the
        label is never given).
    group : ndarray of int of shape (L,)
        Colour group (index into `groups`) of each label, -1 = any.
    groups : tuple of str
        Colour group names.
    forward : ndarray of shape (3,)
        Horizontal unit vector the subject faced in the static trial.
    static_rms : dict str -> float
        RMS distance of each segment's markers from the template fitted to them, metres.
    """

    labels: tuple[str, ...]
    segment_names: tuple[str, ...]
    segment_of: np.ndarray
    parent: tuple[int, ...]
    pivot: tuple[int, ...]
    reference: np.ndarray
    group: np.ndarray
    groups: tuple[str, ...]
    forward: np.ndarray
    static_rms: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self):
        for name in ("segment_of", "reference", "group", "forward"):
            getattr(self, name).setflags(write=False)

    @property
    def segments(self) -> dict[str, np.ndarray]:
        """Segment name -> rows of its labels that have a reference position."""
        ok = np.isfinite(self.reference[:, 0])
        return {name: np.flatnonzero((self.segment_of == s) & ok)
                for s, name in enumerate(self.segment_names)}

    @property
    def missing(self) -> tuple[str, ...]:
        """Labels not found in the static trial."""
        return tuple(lab for lab, ok in zip(self.labels, np.isfinite(self.reference[:, 0])) if not ok)


@dataclass(frozen=True)
class LabellingReport:
    """How well a trial was labelled.

    Attributes
    ----------
    n_samples : int
        Reconstructed points in tracks.
    labelled_fraction : float
        Share of them that carry a label.
    swaps_corrected : int
        Labelled tracks split because they broke their segment's rigid geometry, or because
        they followed one label's prediction and then left it.
    unlabelled_points : int
        Samples left unlabelled.
    unlabelled_tracks : int
        Unlabelled trajectories written (``*0``, ``*1``, ...).
    seeds : int
        Frames in which segments were found from scratch.
    coverage : dict str -> float
        Share of frames in which each label is present.
    """

    n_samples: int
    labelled_fraction: float
    swaps_corrected: int
    unlabelled_points: int
    unlabelled_tracks: int
    seeds: int
    coverage: Mapping[str, float]

    def as_dict(self) -> dict:
        return {"n_samples": self.n_samples, "labelled_fraction": self.labelled_fraction,
                "swaps_corrected": self.swaps_corrected, "unlabelled_points": self.unlabelled_points,
                "unlabelled_tracks": self.unlabelled_tracks, "seeds": self.seeds,
                "coverage": dict(self.coverage)}


# --------------------------------------------------------------------------- helpers

def _horizontal(v) -> np.ndarray:
    v = np.asarray(v, float).reshape(3)
    h = v - (v @ _UP) * _UP
    n = np.linalg.norm(h)
    if not n > 1e-9:
        raise LabellingError(f"Expected a horizontal walking direction (lab x, y), got {tuple(v)}.")
    return h / n


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _structure(model: Model, labels: Sequence[str], extra: Mapping[str, str]):
    """Segment index of each label, parent and pivot per segment (segments in model order)."""
    by_seg = segment_markers(model, {k: v for k, v in extra.items() if k in labels})
    names = tuple(model.segments)
    seg_of = np.full(len(labels), -1, np.int64)
    for s, name in enumerate(names):
        for lab in by_seg[name]:
            if lab in labels:
                seg_of[labels.index(lab)] = s
    stray = [lab for lab, s in zip(labels, seg_of) if s < 0]
    if stray:
        raise LabellingError(f"Markers {', '.join(stray)} are on no segment of model {model.name!r} "
                             f"({model.source}). Likely fix: give their segments, e.g. "
                             f"extra_segments={{{stray[0]!r}: 'thigh_r'}}, or leave them out.")
    parent_name = {j.distal: j.proximal for j in model.joints.values()}
    parent = tuple(names.index(parent_name[n]) if n in parent_name else -1 for n in names)
    return names, seg_of, parent


def _pivots(reference: np.ndarray, seg_of: np.ndarray, parent: Sequence[int]) -> tuple[int, ...]:
    """Each segment's label nearest its parent's labels (its own first label for the root)."""
    out = []
    ok = np.isfinite(reference[:, 0])
    for s, p in enumerate(parent):
        mine = np.flatnonzero((seg_of == s) & ok)
        if not len(mine):
            out.append(-1)
            continue
        theirs = np.flatnonzero((seg_of == p) & ok) if p >= 0 else np.zeros(0, int)
        if not len(theirs):
            out.append(int(mine[0]))
            continue
        d = np.linalg.norm(reference[mine, None] - reference[None, theirs], axis=-1).min(axis=1)
        out.append(int(mine[np.argmin(d)]))
    return tuple(out)


def _group_index(labels, marker_groups, names: Sequence[str]) -> np.ndarray:
    out = np.full(len(labels), -1, np.int64)
    for k, lab in enumerate(labels):
        g = (marker_groups or {}).get(lab)
        if g is None:
            continue
        if g not in names:
            raise LabellingError(f"Marker {lab!r} is in colour group {g!r}, which the points do not "
                                 f"have (their groups: {', '.join(names)}).")
        out[k] = list(names).index(g)
    return out


def _static_points(tracks: Tracks, min_fraction: float):
    """Stationary points of a static trial: track means, fragments of one marker (means within
    10 mm, same group, not overlapping in time) merged. Returns points (m, 3), groups (m,),
    coverage (m,) (fraction of frames) and spread (m,) (RMS motion, metres)."""
    ok = tracks.track >= 0
    t = tracks.track[ok]
    X = tracks.points.points[ok]
    n = tracks.n_tracks
    if n == 0:
        raise StaticLabellingError("The static trial has no tracked points: nothing was reconstructed. "
                                   "Check the calibration and that the markers are seen.")
    count = np.bincount(t, minlength=n)
    mean = np.stack([np.bincount(t, X[:, c], n) for c in range(3)], axis=1) / count[:, None]
    pairs = cKDTree(mean).query_pairs(0.01, output_type="ndarray")
    if len(pairs):
        a, b = pairs.T
        same = (tracks.group[a] == tracks.group[b]) & \
            ((tracks.stop[a] <= tracks.start[b]) | (tracks.stop[b] <= tracks.start[a]))
        a, b = a[same], b[same]
    else:
        a = b = np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    cid = comp[t]
    m = comp.max() + 1
    cnt = np.bincount(cid, minlength=m)
    P = np.stack([np.bincount(cid, X[:, c], m) for c in range(3)], axis=1) / cnt[:, None]
    spread = np.sqrt(np.bincount(cid, ((X - P[cid]) ** 2).sum(axis=1), m) / cnt)
    group = np.zeros(m, np.int64)
    group[comp] = tracks.group
    coverage = cnt / max(tracks.n_frames, 1)
    keep = coverage >= min_fraction
    return P[keep], group[keep], coverage[keep], spread[keep]


# --------------------------------------------------------------------------- static trial

def _match_plates(template_pos, posed, clusters, P, label_group, Pg) -> dict[int, int]:
    """Cluster plates found by their exact shape (the template's, unscaled: plates are made, not
    grown) near where the posed template puts them: {label row: point}."""
    fixed: dict[int, int] = {}
    for rows in clusters.values():
        if len(rows) < 3:
            continue
        free = np.setdiff1d(np.arange(len(P)), list(fixed.values()))
        fit = match_segment(template_pos[rows], P[free], 0.012, tol=0.008, prior=posed[rows],
                            reach=0.12, ref_group=None if label_group is None else label_group[rows],
                            pt_group=Pg[free])
        if fit is not None and len(fit.rows) == len(rows):
            fixed.update({int(rows[r]): int(free[c]) for r, c in zip(fit.rows, fit.cols)})
    return fixed


def _assign_with_fixed(posed, poses, seg_rows, P, gate, fixed, label_group, Pg) -> np.ndarray:
    """resolve_assignment of the markers not in `fixed` to the points not in it, then `fixed`."""
    point = np.full(len(posed), -1, np.int64)
    rows = np.setdiff1d(np.arange(len(posed)), list(fixed))
    pts = np.setdiff1d(np.arange(len(P)), list(fixed.values()))
    pred = _predictions(posed, poses, seg_rows)
    r, c, _ = assign_points(pred[rows], P[pts], gate, None if label_group is None else label_group[rows], Pg[pts])
    point[rows[r]] = pts[c]
    for k, v in fixed.items():
        point[k] = v
    return point


def _fit_template(template_pos, seg_rows, clusters, parent, pivot, P, Pg, label_group, forward, max_turn):
    """Place, scale and fit the template; returns (point per label (-1 none), per-segment fits,
    the direction the subject faces)."""
    f = _horizontal(forward)
    lateral = np.cross(_UP, f)
    z90 = np.percentile(P[:, 2], 90) if len(P) else 1.0
    scale = float(np.clip(z90 / np.percentile(template_pos[:, 2], 90), 0.7, 1.4))
    ref = scale * template_pos
    base = np.arctan2(f[1], f[0])
    best = None
    for turn in np.arange(-max_turn, max_turn + 1e-9, 15.0):
        R = _rz(base + np.deg2rad(turn))
        T0 = np.eye(4)
        T0[:3, :3] = R
        T0[:2, 3] = np.median(P[:, :2], axis=0) - (R @ np.r_[np.median(ref[:, :2], axis=0), 0.0])[:2]
        fit = icp_assign(ref, P, T0, (0.15, 0.10, 0.06), scale=True, ref_group=label_group, pt_group=Pg)
        if fit is not None and (best is None or fit.score > best.score):
            best = fit
    if best is None:
        return np.full(len(ref), -1, np.int64), {}, f
    posed = apply(best.T, ref)
    facing = _horizontal(best.T[:3, :3] @ np.array([1.0, 0.0, 0.0]))
    names = list(seg_rows)
    par = {n: (names[parent[s]] if parent[s] >= 0 else None) for s, n in enumerate(names)}
    piv = {n: pivot[s] for s, n in enumerate(names)}
    fits = fit_segments(posed, seg_rows, par, piv, P, np.eye(4), lateral, (-20.0, 0.0, 20.0),
                        (0.10, 0.07, 0.05), ref_group=label_group, pt_group=Pg)
    poses = {n: (ft.T if ft is not None else np.eye(4)) for n, ft in fits.items()}
    fixed = _match_plates(template_pos, posed, clusters, P, label_group, Pg)
    for gate in (0.06, 0.05):              # assign all at once, refit each segment, again
        point = _assign_with_fixed(posed, poses, seg_rows, P, gate, fixed, label_group, Pg)
        for n, rows in seg_rows.items():
            got = rows[point[rows] >= 0]
            if len(got) >= 3:
                poses[n] = rigid_fits(posed[got], P[point[got]])
                d = np.linalg.norm(apply(poses[n], posed[got]) - P[point[got]], axis=1)
                fits[n] = SegmentFit(poses[n], got, point[got], float(np.sqrt(np.mean(d ** 2))))
            else:
                fits[n] = None
    _leftovers(posed, poses, seg_rows, P, point, label_group, Pg)
    return point, fits, facing


def _predictions(posed, poses, seg_rows) -> np.ndarray:
    """Each template marker's position from its segment's pose (L, 3); NaN without a pose."""
    pred = np.full((len(posed), 3), np.nan)
    for n, T in poses.items():
        pred[seg_rows[n]] = apply(T, posed[seg_rows[n]])
    return pred


def _leftovers(posed, poses, seg_rows, P, point, label_group, Pg, gate: float = 0.08) -> None:
    """Give template markers still without a point the leftover point that is mutually nearest
    (within `gate`, and nearer than any rival by half again): a marker placed farther from its
    template site than the others. Modifies `point` in place."""
    pred = _predictions(posed, poses, seg_rows)
    labs = np.flatnonzero((point < 0) & np.isfinite(pred[:, 0]))
    free = np.setdiff1d(np.arange(len(P)), point[point >= 0])
    if not len(labs) or not len(free):
        return
    D = np.linalg.norm(pred[labs, None] - P[None, free], axis=-1)
    if label_group is not None:
        D[(label_group[labs, None] >= 0) & (label_group[labs, None] != Pg[None, free])] = np.inf
    near_p = np.argmin(D, axis=1)
    near_l = np.argmin(D, axis=0)
    rows = np.arange(len(labs))
    d1 = D[rows, near_p]
    Ds = np.sort(D, axis=1)
    second_p = Ds[:, 1] if D.shape[1] > 1 else np.full(len(labs), np.inf)
    Dc = np.sort(D, axis=0)
    second_l = Dc[1] if D.shape[0] > 1 else np.full(len(free), np.inf)
    ok = (near_l[near_p] == rows) & (d1 < gate) & (second_p > 1.5 * d1) & (second_l[near_p] > 1.5 * d1)
    point[labs[ok]] = free[near_p[ok]]


def _hand_positions(hand_labels) -> dict[str, np.ndarray]:
    if isinstance(hand_labels, MarkerTrajectories):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN columns
            mean = np.nanmean(hand_labels.positions, axis=0)
        return {lab: mean[k] for k, lab in enumerate(hand_labels.labels) if np.isfinite(mean[k]).all()}
    if isinstance(hand_labels, Mapping):
        out = {}
        for lab, xyz in hand_labels.items():
            p = np.asarray(xyz, float).reshape(-1)
            if p.shape != (3,):
                raise LabellingError(f"Expected hand_labels[{lab!r}] to be (x, y, z) lab metres, got {xyz!r}.")
            out[str(lab)] = p
        return out
    raise LabellingError(f"Expected hand_labels as a mapping label -> (x, y, z) or MarkerTrajectories "
                         f"(e.g. a static frame labelled by hand, read from C3D), got {type(hand_labels).__name__}.")


def _static_failure(template_src, failed, fits, point, labels, seg_rows, n_points, spread, forward) -> str:
    lines = []
    for name in failed:
        rows = seg_rows[name]
        found = [labels[r] for r in rows if point[r] >= 0]
        ft = fits.get(name)
        rms = f", RMS {1000 * ft.rms:.0f} mm from the template" if ft is not None else ""
        lines.append(f"  {name}: {len(found)} of {len(rows)} markers found"
                     f"{' (' + ', '.join(found) + ')' if found else ''}{rms}")
    moved = int(np.sum(spread > 0.01))
    why = (f" {moved} points moved by more than 10 mm RMS: the subject did not stand still." if moved else "")
    return (f"The static trial could not be labelled from the labelling template {template_src}: the "
            f"template did not fit segment(s) {', '.join(failed)}:\n" + "\n".join(lines) +
            f"\n{n_points} stationary points were found for {len(labels)} template markers.{why} Likely "
            f"causes: markers missing or hidden in the static trial, the subject not standing upright "
            f"facing the walking direction ({', '.join(f'{v:.2f}' for v in np.ravel(forward))}), or markers "
            "far from the template's sites. Fix: label one static frame by hand (e.g. in Mokka or Vicon "
            "Nexus, saved as a C3D file) and pass it as hand_labels=MarkerTrajectories.from_c3d(path) "
            "(or a mapping label -> (x, y, z) in lab metres), or write a template for this marker set.")


def label_static(model: Model, static: Tracks, *, forward=(1.0, 0.0, 0.0),
                 template: LabellingTemplate | None = None, hand_labels=None,
                 marker_groups: Mapping[str, str] | None = None,
                 extra_segments: Mapping[str, str] | None = None, max_turn_deg: float = 60.0,
                 min_fraction: float = 0.5, min_markers: int = 3) -> CalibratedLabeller:
    """Label the static trial from the model's template (or hand labels); the subject's geometry.

    Parameters
    ----------
    model : Model
        Segments and their markers (:func:`capture.marker_template.segment_markers`).
    static : Tracks
        The static trial's tracks (:func:`capture.tracking3d.link_tracks`).
    forward : array_like of shape (3,)
        The walking direction in the lab (the subject faces it, within `max_turn_deg`).
    template : LabellingTemplate, optional
        Default: the model's (``<model>_template.toml`` beside the model file).
    hand_labels : mapping label -> (3,) or MarkerTrajectories, optional
        Instead of the template: each marker's static position, labelled by hand (a frame of
        the static trial labelled in a C3D editor); each is matched to the nearest static point.
    marker_groups : mapping label -> colour group name, optional
        The colour group of each marker (all markers may take any point if None).
    extra_segments : mapping label -> segment, optional
        Segments of markers neither the model nor the template places.
    max_turn_deg : float
        How far from `forward` the subject may face, degrees.
    min_fraction : float
        A static point must be seen in this fraction of the static frames.
    min_markers : int
        Fewest markers a segment needs (3 define its pose).

    Returns
    -------
    CalibratedLabeller

    Raises
    ------
    StaticLabellingError
        A segment could not be found: the message names the failed segments and how to label a
        frame by hand.
    """
    if not isinstance(static, Tracks):
        raise LabellingError(f"Expected the static trial's Tracks (link_tracks), got {type(static).__name__}.")
    P, Pg, _, spread = _static_points(static, min_fraction)
    if len(P) < 3:
        raise StaticLabellingError(
            f"The static trial has {len(P)} points seen in {100 * min_fraction:.0f} % of its "
            f"{static.n_frames} frames; labelling needs the markers seen standing still. Check "
            "that the static trial shows the subject and that the calibration is right.")
    extra = dict(extra_segments or {})
    fits: dict = {}
    if hand_labels is None:
        if template is None:
            template = LabellingTemplate.for_model(model)
        extra = {**template.segments, **extra}
        labels = list(template.labels)
        pos = template.positions
        src = template.source
    else:
        hand = _hand_positions(hand_labels)
        labels, pos, src = list(hand), np.array(list(hand.values())).reshape(-1, 3), "hand_labels"
    if hand_labels is not None:                     # markers on no segment are not labelled
        on_segments = {m for v in segment_markers(model, extra).values() for m in v}
        stray = [lab for lab in labels if lab not in on_segments]
        if stray:
            warnings.warn(f"hand_labels: markers {', '.join(stray)} are on no segment of model "
                          f"{model.name!r} and are not labelled (give their segments in "
                          "extra_segments to label them).", stacklevel=2)
            keep = [k for k, lab in enumerate(labels) if lab in on_segments]
            labels, pos = [labels[k] for k in keep], pos[keep]
    names, seg_of, parent = _structure(model, labels, extra)
    lgroup = _group_index(labels, marker_groups, static.points.groups)
    seg_rows = {n: np.flatnonzero(seg_of == s) for s, n in enumerate(names)}
    facing = _horizontal(forward)
    if hand_labels is None:
        clusters = {n: np.array([labels.index(k) for k in model.segments[n].cluster if k in labels], int)
                    for n in names}
        point, fits, facing = _fit_template(pos, seg_rows, clusters, parent, _pivots(pos, seg_of, parent),
                                            P, Pg, lgroup, forward, max_turn_deg)
    else:
        rows, cols, _ = assign_points(pos, P, 0.02, lgroup, Pg)
        point = np.full(len(labels), -1, np.int64)
        point[rows] = cols
    found = point >= 0
    failed = [n for n, rows in seg_rows.items() if len(rows) and found[rows].sum() < min(min_markers, len(rows))]
    if failed:
        raise StaticLabellingError(_static_failure(src, failed, fits, point, labels, seg_rows, len(P), spread,
                                                   forward))
    reference = np.full((len(labels), 3), np.nan)
    reference[found] = P[point[found]]
    static_rms = {n: float(ft.rms) for n, ft in fits.items() if ft is not None}
    return CalibratedLabeller(tuple(labels), names, seg_of, parent, _pivots(reference, seg_of, parent),
                              reference, lgroup, tuple(static.points.groups), facing, static_rms)


# --------------------------------------------------------------------------- dynamic trials

def _assemble(labeller: CalibratedLabeller, tracks: Tracks, st: TrialLabelling, rate: float):
    """MarkerTrajectories (labels then *0, *1, ...) and the LabellingReport of a labelled trial."""
    pts = tracks.points
    F, L = tracks.n_frames, len(labeller.labels)
    lab = st.point_labels()
    res = pts.residual[st.rows]
    ncam = pts.n_views[st.rows]
    un_pieces = np.unique(st.piece[lab < 0])
    start, _ = st.ranges()
    un_pieces = un_pieces[np.argsort(start[un_pieces], kind="stable")]
    column = np.full(len(st.piece_label), -1, np.int64)
    column[un_pieces] = L + np.arange(len(un_pieces))
    col = np.where(lab >= 0, lab, column[st.piece])
    n_cols = L + len(un_pieces)
    P = np.full((F, n_cols, 3), np.nan)
    R = np.full((F, n_cols), np.nan)
    N = np.zeros((F, n_cols), np.int64)
    P[st.frame, col] = st.X
    R[st.frame, col] = res
    N[st.frame, col] = ncam
    names = list(labeller.labels) + [f"*{k}" for k in range(len(un_pieces))]
    traj = MarkerTrajectories(names, rate, P, residuals=R, n_cameras=N)
    n = len(lab)
    coverage = {name: float(np.isfinite(P[:, k, 0]).mean()) if F else 0.0
                for k, name in enumerate(labeller.labels)}
    report = LabellingReport(n, float((lab >= 0).mean()) if n else 0.0, st.swaps, int((lab < 0).sum()),
                             len(un_pieces), st.seeds, coverage)
    return traj, report


def label_trial(labeller: CalibratedLabeller, tracks: Tracks, *, rate: float,
                labels: Sequence[str] | None = None, gate: float = 0.015, max_seeds: int = 20,
                max_rounds: int = 30) -> tuple[MarkerTrajectories, LabellingReport]:
    """Label a trial's tracks with the subject's geometry from :func:`label_static`.

    Parameters
    ----------
    labeller : CalibratedLabeller
    tracks : Tracks
        The trial's tracks (:func:`capture.tracking3d.link_tracks`).
    rate : float
        Frame rate, Hz (for the trajectories).
    labels : sequence of str, optional
        The markers worn in this trial (default: all of the labeller's); e.g. without the
        medial markers that only the static trial has. Only these are given.
    gate : float
        A marker within this distance (metres) of the position its segment predicts follows
        it; it must exceed the reconstruction noise and the markers' motion on the skin
        relative to the segment's other markers, and stay below half the smallest distance
        between markers.
    max_seeds : int
        Frames in which segments may be searched from scratch.
    max_rounds : int
        Propagation rounds after each seed.

    Returns
    -------
    trajectories : MarkerTrajectories
        One column per label of `labeller` (NaN where absent), then the unlabelled tracks
        ``*0``, ``*1``, ...; lab metres, residuals (metres) and camera counts of each sample.
    report : LabellingReport
    """
    if not isinstance(labeller, CalibratedLabeller):
        raise LabellingError(f"Expected a CalibratedLabeller (from label_static), got {type(labeller).__name__}.")
    if not isinstance(tracks, Tracks):
        raise LabellingError(f"Expected Tracks (from link_tracks), got {type(tracks).__name__}.")
    if not (np.isfinite(gate) and gate > 0):
        raise LabellingError(f"Expected `gate` > 0 metres, got {gate!r}.")
    names = tracks.points.groups
    lgroup = np.array([names.index(labeller.groups[g]) if g >= 0 and labeller.groups[g] in names else -1
                       for g in labeller.group], np.int64)
    ref = np.array(labeller.reference)
    if labels is not None:
        unknown = [lab for lab in labels if lab not in labeller.labels]
        if unknown:
            raise LabellingError(f"Labels {', '.join(unknown)} are not the labeller's; it labels "
                                 f"{', '.join(labeller.labels)}.")
        ref[[k for k, lab in enumerate(labeller.labels) if lab not in set(labels)]] = np.nan
    segments = {n: rows[np.isfinite(ref[rows, 0])] for n, rows in labeller.segments.items()}
    seg_names = labeller.segment_names
    parent = {n: (seg_names[p] if p >= 0 else None) for n, p in zip(seg_names, labeller.parent)}
    pivot = dict(zip(seg_names, _pivots(ref, labeller.segment_of, labeller.parent)))
    st = TrialLabelling(ref, segments, parent, pivot, lgroup, tracks, gate)
    st.run(max_rounds=int(max_rounds), max_seeds=int(max_seeds))
    return _assemble(labeller, tracks, st, rate)
