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
are made, not grown) where the posed template puts them (a plate with one sphere unseen by the
pair of points at the exact distance of two of its spheres); then all segments' predictions
are assigned to the remaining points at once (:mod:`capture.segment_fit`), and a last pass
gives a marker still without a point the leftover point that is unambiguously nearest it.
The assignment is then improved by local search (:func:`capture.segment_fit.refine_assignment`):
swapping two markers' points, giving a marker a free point, and placing each segment's markers
anew as a whole, scored by how far the markers are from their segment's rigid fit (the plates
down-weighted, since a plate's place on the limb varies from one subject to the next); a
template fitted a few centimetres off gives a marker its neighbour's point (the lateral
malleolus the heel's, a whole foot one marker out of step), which breaks its segment's fit.
A segment with fewer than ``min_markers`` markers found fails: the error names it, lists what
was found, and says how to label one frame by hand instead (``hand_labels``). The labelled
static points are this subject's marker geometry: every segment's rigid inter-marker
distances, kept in the returned :class:`CalibratedLabeller`.

How sure the static labelling is (:class:`StaticQuality`): each segment's markers' RMS
distance from the template fitted to it, the farthest marker, each label's margin (how much
worse the cheapest other point fits), and the model's joint angles of the labelled standing
pose; a segment fitting the template worse than a subject's markers normally do, or a standing
joint angle no one stands with, makes it doubtful, which is warned of and reported. The
template need only be close: with landmarks within about 1.5 cm and plates within about 3 cm
(and 15 degrees) of the template's sites the static trial is labelled in full; markers placed
much farther from them may be labelled wrongly, and are then reported doubtful; that is what
``hand_labels`` is for. Markers labelled by another means (ArUco tags mixed with the spheres,
labelled by their ids: ``fixed``) keep their labels and place their segments.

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
A label found in few of the frames in which its segment is tracked while an unlabelled
trajectory moves rigidly with that segment, or the labels of a segment hardly ever found
while long unlabelled trajectories remain, are reported (:attr:`LabellingReport.suspect`):
the static trial may have given them to the wrong markers. Markers labelled by another means
(``fixed``: tags) are held labelled and seed and pose their segments.

Conventions: lab metres, Z up (docs/conventions.md); NaN = missing; -1 = no label.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from capture.correspondence import FramePoints
from capture.labelling_trial import TrialLabelling
from capture.marker_template import LabellingTemplate, segment_markers
from capture.segment_fit import (
    SegmentFit,
    apply,
    assign_points,
    fit_segments,
    icp_assign,
    match_segment,
    refine_assignment,
    rigid_fits,
    segment_residuals,
)
from capture.tracking3d import Tracks
from capture.trajectories import MarkerTrajectories
from kinematics.model import Model
from kinematics.validation import MarkerlabError

__all__ = ["CalibratedLabeller", "LabellingError", "LabellingReport", "StaticLabellingError", "StaticQuality",
           "label_static", "label_trial"]

_UP = np.array([0.0, 0.0, 1.0])
#: Colour group of markers labelled by another means (ArUco tags, by their ids): `fixed`.
FIXED_GROUP = "labelled"
#: A static labelling is doubtful when a segment's landmarks are farther than this from the
#: template fitted to it (RMS, metres), one landmark farther than LANDMARK_LIMIT, or a joint
#: angle of the standing pose beyond STATIC_ANGLE_LIMIT (degrees).
LANDMARK_RMS_LIMIT = 0.030
LANDMARK_LIMIT = 0.070
STATIC_ANGLE_LIMIT = 60.0


class LabellingError(MarkerlabError):
    """Bad input to marker labelling."""


class StaticLabellingError(LabellingError):
    """The static trial could not be labelled from the template."""


@dataclass(frozen=True)
class StaticQuality:
    """How sure the labelling of a static trial is.

    Attributes
    ----------
    source : str
        ``"template"`` (the model's labelling template) or ``"hand_labels"``.
    landmark_rms : dict segment -> float
        RMS distance of the segment's markers (its cluster plate's left out) from the template
        fitted to the segment (the plate down-weighted: a plate's place on the limb varies),
        metres. A subject's markers are typically 10-25 mm from the template's sites.
    worst : dict segment -> (str, float)
        The segment's marker farthest from that fit, and how far, metres.
    margin : dict label -> float
        How much the assignment's cost rises, as a distance (metres), for the cheapest other
        point of each label: a small margin is a label another point could as well have.
    static_angles : dict str -> float
        The model's joint angles of the labelled standing pose, degrees (NaN where not posed).
    doubtful : tuple of str
        Why the labelling may be wrong (empty: nothing found): a segment whose markers fit the
        template badly (landmark RMS above :data:`LANDMARK_RMS_LIMIT`, one marker beyond
        :data:`LANDMARK_LIMIT`), or a standing joint angle beyond :data:`STATIC_ANGLE_LIMIT`.
    """

    source: str
    landmark_rms: Mapping[str, float] = field(default_factory=dict)
    worst: Mapping[str, tuple] = field(default_factory=dict)
    margin: Mapping[str, float] = field(default_factory=dict)
    static_angles: Mapping[str, float] = field(default_factory=dict)
    doubtful: tuple[str, ...] = ()

    @property
    def sure(self) -> bool:
        """No reason to doubt the labelling was found."""
        return not self.doubtful

    def summary(self) -> str:
        """One paragraph for logs and the report."""
        if self.source == "hand_labels":
            return "The static trial was labelled from hand-labelled positions."
        rms = max(self.landmark_rms.values(), default=float("nan"))
        m = min(self.margin.values(), default=float("inf"))
        head = (f"Static labelling from the template: markers within {1000 * rms:.0f} mm RMS of the "
                f"template fitted to each segment; the least certain label has a margin of "
                f"{1000 * m:.0f} mm.")
        if self.sure:
            return head
        return head + " Doubtful: " + "; ".join(self.doubtful) + (
            ". Check the static labels (e.g. in the static trial's markers.c3d), or label one static "
            "frame by hand (hand_labels).")

    def as_dict(self) -> dict:
        return {"source": self.source, "sure": self.sure, "doubtful": list(self.doubtful),
                "landmark_rms_m": dict(self.landmark_rms),
                "worst": {k: {"label": v[0], "distance_m": v[1]} for k, v in self.worst.items()},
                "margin_m": dict(self.margin), "static_angles_deg": dict(self.static_angles)}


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
    quality : StaticQuality, optional
        How sure the static labelling is.
    fixed : tuple of str
        Labels given by another means (ArUco tags): never given to a sphere.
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
    quality: StaticQuality | None = None
    fixed: tuple[str, ...] = ()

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

    def save(self, path) -> Path:
        """Write it as JSON (atomically; reference in lab metres, null where not found)."""
        import json

        from kinematics.files import atomic_write_text

        q = self.quality
        doc = {"format": 1, "labels": list(self.labels), "segment_names": list(self.segment_names),
               "segment_of": self.segment_of.tolist(), "parent": list(self.parent), "pivot": list(self.pivot),
               "reference": [None if not np.isfinite(r[0]) else r.tolist() for r in self.reference],
               "group": self.group.tolist(), "groups": list(self.groups), "forward": self.forward.tolist(),
               "static_rms": dict(self.static_rms), "fixed": list(self.fixed),
               "quality": None if q is None else {
                   "source": q.source, "landmark_rms": dict(q.landmark_rms),
                   "worst": {k: list(v) for k, v in q.worst.items()}, "margin": dict(q.margin),
                   "static_angles": {k: (v if np.isfinite(v) else None) for k, v in q.static_angles.items()},
                   "doubtful": list(q.doubtful)}}
        return atomic_write_text(Path(path), json.dumps(doc, indent=1) + "\n")

    @classmethod
    def load(cls, path) -> CalibratedLabeller:
        """Read what :meth:`save` wrote."""
        import json

        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
            ref = np.array([[np.nan] * 3 if r is None else r for r in d["reference"]], float).reshape(-1, 3)
            q = d.get("quality")
            quality = None if q is None else StaticQuality(
                q["source"], q["landmark_rms"], {k: tuple(v) for k, v in q["worst"].items()}, q["margin"],
                {k: (np.nan if v is None else v) for k, v in q["static_angles"].items()}, tuple(q["doubtful"]))
            return cls(tuple(d["labels"]), tuple(d["segment_names"]), np.array(d["segment_of"], np.int64),
                       tuple(d["parent"]), tuple(d["pivot"]), ref, np.array(d["group"], np.int64),
                       tuple(d["groups"]), np.array(d["forward"], float), d["static_rms"], quality,
                       tuple(d["fixed"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise LabellingError(f"Cannot read the static labelling {path}: {exc}. Likely fix: track the "
                                 "static trial again (it writes this file).") from None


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
    suspect : dict str -> str
        Labels the static trial may have given to the wrong marker, and why: a label found in
        few of the frames in which its segment is tracked while an unlabelled trajectory moves
        rigidly with that segment (the marker the label should have been given), or the labels
        of a segment hardly ever found while long unlabelled trajectories remain.
    """

    n_samples: int
    labelled_fraction: float
    swaps_corrected: int
    unlabelled_points: int
    unlabelled_tracks: int
    seeds: int
    coverage: Mapping[str, float]
    suspect: Mapping[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"n_samples": self.n_samples, "labelled_fraction": self.labelled_fraction,
                "swaps_corrected": self.swaps_corrected, "unlabelled_points": self.unlabelled_points,
                "unlabelled_tracks": self.unlabelled_tracks, "seeds": self.seeds,
                "coverage": dict(self.coverage), "suspect": dict(self.suspect)}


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

def _match_plates(template_pos, posed, clusters, P, label_group, Pg, given=None) -> dict[int, int]:
    """Cluster plates found by their exact shape (the template's, unscaled: plates are made, not
    grown) near where the posed template puts them: {label row: point}; the markers `given`
    (label row -> point) first."""
    fixed: dict[int, int] = dict(given or {})
    for rows in clusters.values():
        if len(rows) < 3 or any(int(r) in fixed for r in rows):
            continue
        free = np.setdiff1d(np.arange(len(P)), list(fixed.values()))
        fit = match_segment(template_pos[rows], P[free], 0.012, tol=0.008, prior=posed[rows],
                            reach=0.12, ref_group=None if label_group is None else label_group[rows],
                            pt_group=Pg[free])
        if fit is not None and len(fit.rows) == len(rows):
            fixed.update({int(rows[r]): int(free[c]) for r, c in zip(fit.rows, fit.cols)})
        else:
            fixed.update(_plate_pair(template_pos, posed, rows, P, free, label_group, Pg))
    return fixed


def _plate_pair(template_pos, posed, rows, P, free, label_group, Pg, tol: float = 0.008, reach: float = 0.12,
                clear: float = 0.02) -> dict[int, int]:
    """Two spheres of a plate whose third was not seen: the pair of points at the exact distance
    of two of the plate's spheres (plates are made: their distances are the template's) nearest
    where the posed template puts them, when no other pair is nearly as near."""
    best = []
    X = P[free]
    D = np.linalg.norm(X[:, None] - X[None], axis=-1)
    for i, a in enumerate(rows):
        for b in rows[i + 1:]:
            d_ab = np.linalg.norm(template_pos[a] - template_pos[b])
            p, q = np.nonzero(np.abs(D - d_ab) < tol)           # ordered pairs: both ways
            if label_group is not None:
                ok = ((label_group[a] < 0) | (Pg[free[p]] == label_group[a])) & \
                    ((label_group[b] < 0) | (Pg[free[q]] == label_group[b]))
                p, q = p[ok], q[ok]
            away = np.sqrt((np.sum((X[p] - posed[a]) ** 2, axis=1) + np.sum((X[q] - posed[b]) ** 2, axis=1)) / 2)
            best += [(float(w), int(a), int(b), int(free[pp]), int(free[qq])) for w, pp, qq in zip(away, p, q)]
    best.sort()
    if not best or best[0][0] > reach:
        return {}
    w, a, b, pa, pb = best[0]
    rivals = [r for r in best[1:] if {r[3], r[4]} != {pa, pb} or (r[1], r[2]) != (a, b)]
    if rivals and rivals[0][0] - w < clear:
        return {}
    return {a: pa, b: pb}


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


@dataclass
class _TemplateFit:
    """What :func:`_fit_template` found: the point of each label (-1 none), per-segment fits,
    the direction the subject faces, the posed template (L, 3), the labels held fixed, the
    weight of each label's point in its segment's pose, and each label's margin (metres)."""

    point: np.ndarray
    fits: dict
    facing: np.ndarray
    posed: np.ndarray | None = None
    fixed: tuple = ()
    weight: np.ndarray | None = None
    margin: np.ndarray | None = None


def _fit_template(template_pos, seg_rows, clusters, parent, pivot, P, Pg, label_group, forward, max_turn,
                  given=None) -> _TemplateFit:
    """Place, scale and fit the template (the markers `given`, label row -> point, held)."""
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
        return _TemplateFit(np.full(len(ref), -1, np.int64), {}, f)
    posed = apply(best.T, ref)
    facing = _horizontal(best.T[:3, :3] @ np.array([1.0, 0.0, 0.0]))
    names = list(seg_rows)
    par = {n: (names[parent[s]] if parent[s] >= 0 else None) for s, n in enumerate(names)}
    piv = {n: pivot[s] for s, n in enumerate(names)}
    fits = fit_segments(posed, seg_rows, par, piv, P, np.eye(4), lateral, (-20.0, 0.0, 20.0),
                        (0.10, 0.07, 0.05), ref_group=label_group, pt_group=Pg)
    poses = {n: (ft.T if ft is not None else np.eye(4)) for n, ft in fits.items()}
    fixed = _match_plates(template_pos, posed, clusters, P, label_group, Pg, given)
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
    weight = np.ones(len(posed))
    on_plates = {int(r) for rows in clusters.values() for r in rows}
    plates = [k for k in fixed if k not in (given or {}) or k in on_plates]
    weight[plates] = 0.2                       # a plate's place on its segment is known least
    point, margin = refine_assignment(posed, seg_rows, P, point, fixed=list(fixed), weight=weight,
                                      ref_group=label_group, pt_group=Pg)
    for n, rows in seg_rows.items():
        got = rows[point[rows] >= 0]
        if len(got) >= 3:
            T = rigid_fits(posed[got], P[point[got]])
            d = np.linalg.norm(apply(T, posed[got]) - P[point[got]], axis=1)
            fits[n] = SegmentFit(T, got, point[got], float(np.sqrt(np.mean(d ** 2))))
        else:
            fits[n] = None
    return _TemplateFit(point, fits, facing, posed, tuple(plates), weight, margin)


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
            "Nexus, saved as a C3D file next to session.toml) and name it in session.toml as [markers] "
            "hand_labels = \"static_labelled.c3d\" (in Python: hand_labels=MarkerTrajectories.from_c3d(path), "
            "or a mapping label -> (x, y, z) in lab metres), or write a template for this marker set.")


def _standing_angles(model: Model, labels, reference) -> dict[str, float]:
    """The model's joint angles (degrees) of the labelled standing pose, from its landmarks."""
    markers = {lab: reference[k][None] for k, lab in enumerate(labels) if np.isfinite(reference[k, 0])}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            table = model.angle_table(model.skeletal_poses(markers), degrees=True)
    except MarkerlabError:
        return {}
    return {col: float(v[0]) for col, v in table.items()}


def _static_quality(model, labels, seg_rows, tf: _TemplateFit, P, reference) -> StaticQuality:
    """How sure the template's labelling of the static trial is (StaticQuality's limits)."""
    dist, _ = segment_residuals(tf.posed, seg_rows, P, tf.point, weight=tf.weight)
    plate = np.zeros(len(labels), bool)
    plate[list(tf.fixed)] = True                 # the plates found by their shape
    rms, worst, doubtful = {}, {}, []
    for n, rows in seg_rows.items():
        mine = rows[~plate[rows] & np.isfinite(dist[rows])]
        if not len(mine):
            continue
        rms[n] = float(np.sqrt(np.mean(dist[mine] ** 2)))
        k = int(mine[np.argmax(dist[mine])])
        worst[n] = (labels[k], float(dist[k]))
        if rms[n] > LANDMARK_RMS_LIMIT:
            doubtful.append(f"{n}: its markers are {1000 * rms[n]:.0f} mm RMS from the template fitted to it "
                            f"(above {1000 * LANDMARK_RMS_LIMIT:.0f} mm)")
        elif dist[k] > LANDMARK_LIMIT:
            doubtful.append(f"{n}: {labels[k]} is {1000 * dist[k]:.0f} mm from where the template fitted to "
                            f"the segment puts it (above {1000 * LANDMARK_LIMIT:.0f} mm)")
    angles = _standing_angles(model, labels, reference)
    odd = {c: v for c, v in angles.items() if np.isfinite(v) and abs(v) > STATIC_ANGLE_LIMIT}
    if odd:
        doubtful.append("the labelled standing pose has " + ", ".join(f"{c} {v:.0f} deg" for c, v in odd.items())
                        + f" (beyond {STATIC_ANGLE_LIMIT:.0f} deg)")
    margin = {labels[k]: float(m) for k, m in enumerate(tf.margin) if np.isfinite(m)} \
        if tf.margin is not None else {}
    return StaticQuality("template", rms, worst, margin, angles, tuple(doubtful))


def label_static(model: Model, static: Tracks, *, forward=(1.0, 0.0, 0.0),
                 template: LabellingTemplate | None = None, hand_labels=None,
                 marker_groups: Mapping[str, str] | None = None,
                 extra_segments: Mapping[str, str] | None = None, max_turn_deg: float = 60.0,
                 min_fraction: float = 0.5, min_markers: int = 3, fixed=None) -> CalibratedLabeller:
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
    fixed : mapping label -> (3,) or MarkerTrajectories, optional
        Markers labelled by another means in the static trial (ArUco tags mixed with the
        spheres, labelled by their ids: their centres, lab metres): each keeps its label and
        position and takes no sphere's point; they place their segments for the spheres.
        Every other marker then needs a colour group (`marker_groups`, or the points' only one).

    Returns
    -------
    CalibratedLabeller
        With its :class:`StaticQuality` (``quality``); a doubtful labelling is also warned of.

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
    groups = tuple(static.points.groups)
    lgroup = _group_index(labels, marker_groups, groups)
    given_pos = {k: v for k, v in (_hand_positions(fixed) if fixed is not None else {}).items() if k in labels}
    given = {}
    fixed_group = -2
    if given_pos:                            # tags: their own points, in a group of their own
        groups = groups + (FIXED_GROUP,)
        fixed_group = len(groups) - 1
        rows = [labels.index(k) for k in given_pos]
        if (lgroup < 0).any():
            if len(static.points.groups) != 1:
                untold = [labels[k] for k in np.flatnonzero(lgroup < 0) if k not in rows]
                raise LabellingError(f"With markers labelled by another means (fixed), every sphere needs "
                                     f"its colour group; {', '.join(untold[:8])} have none (marker_groups).")
            lgroup = np.where(lgroup < 0, 0, lgroup)
        lgroup[rows] = fixed_group
        given = {r: len(P) + j for j, r in enumerate(rows)}
        P = np.concatenate([P, np.array(list(given_pos.values())).reshape(-1, 3)])
        Pg = np.concatenate([Pg, np.full(len(rows), fixed_group)])
        spread = np.concatenate([spread, np.zeros(len(rows))])
    seg_rows = {n: np.flatnonzero(seg_of == s) for s, n in enumerate(names)}
    facing = _horizontal(forward)
    quality = StaticQuality("hand_labels")
    if hand_labels is None:
        landmarks = set(model.landmarks)         # a cluster of landmarks (the feet's) is no plate
        clusters = {n: np.array([labels.index(k) for k in model.segments[n].cluster
                                 if k in labels and k not in landmarks], int) for n in names}
        tf = _fit_template(pos, seg_rows, clusters, parent, _pivots(pos, seg_of, parent), P, Pg, lgroup,
                           forward, max_turn_deg, given)
        point, fits, facing = tf.point, tf.fits, tf.facing
    else:
        rows, cols, _ = assign_points(pos, P, 0.02, lgroup, Pg)
        point = np.full(len(labels), -1, np.int64)
        point[rows] = cols
        for r, q in given.items():
            point[r] = q
    found = point >= 0
    failed = [n for n, rows in seg_rows.items() if len(rows) and found[rows].sum() < min(min_markers, len(rows))]
    if failed:
        raise StaticLabellingError(_static_failure(src, failed, fits, point, labels, seg_rows, len(P), spread,
                                                   forward))
    reference = np.full((len(labels), 3), np.nan)
    reference[found] = P[point[found]]
    if hand_labels is None:
        quality = _static_quality(model, labels, seg_rows, tf, P, reference)
        if not quality.sure:
            warnings.warn(quality.summary(), stacklevel=2)
    static_rms = {n: float(ft.rms) for n, ft in fits.items() if ft is not None}
    return CalibratedLabeller(tuple(labels), names, seg_of, parent, _pivots(reference, seg_of, parent),
                              reference, lgroup, groups, facing, static_rms, quality, tuple(given_pos))


# --------------------------------------------------------------------------- dynamic trials

def _suspects(labeller: CalibratedLabeller, P: np.ndarray, T: Mapping[str, np.ndarray], worn: np.ndarray,
              L: int, min_share: float = 0.3, rigid: float = 0.005) -> dict[str, str]:
    """Labels found in under half of the frames their segment is tracked in, while an unlabelled
    trajectory lasting `min_share` of the trial keeps its distances (within `rigid` metres, std)
    to that segment's labelled markers: {label: why}."""
    F = P.shape[0]
    seen = np.isfinite(P[..., 0])
    long = [c for c in range(L, P.shape[1]) if seen[:, c].mean() >= min_share]
    out = {}
    if not long or not F:
        return out
    for s, name in enumerate(labeller.segment_names):
        posed = np.isfinite(T[name][:, 0, 0]) if name in T else np.zeros(F, bool)
        rows = np.flatnonzero((labeller.segment_of == s) & worn)
        if not len(rows):
            continue
        if posed.mean() < 0.1:                      # the segment is hardly ever found
            for r in rows:
                if labeller.labels[r] not in labeller.fixed:
                    out[labeller.labels[r]] = (
                        f"its segment {name} is found in {100 * posed.mean():.0f} % of the frames, while "
                        f"{len(long)} unlabelled trajectories last {100 * min_share:.0f} % of the trial or "
                        "more: the static trial may have labelled this segment's markers wrongly")
            continue
        if posed.sum() < 10:
            continue
        low = [r for r in rows if labeller.labels[r] not in labeller.fixed
               and seen[posed, r].mean() < 0.5]
        if not low:
            continue
        riders = []
        for c in long:
            d = np.linalg.norm(P[:, c, None] - P[:, rows], axis=-1)           # (F, k)
            common = np.isfinite(d)
            stds = [np.std(d[common[:, j], j]) for j in range(len(rows)) if common[:, j].sum() >= 10]
            if len(stds) >= 2 and np.median(stds) < rigid:
                riders.append(c)
        for r in low:
            if riders:
                out[labeller.labels[r]] = (
                    f"found in {100 * seen[posed, r].mean():.0f} % of the {int(posed.sum())} frames in which "
                    f"{name} is tracked, while unlabelled trajectory *{riders[0] - L} moves with {name}: the "
                    "static trial may have given this label to another marker")
    return out


def _assemble(labeller: CalibratedLabeller, tracks: Tracks, st: TrialLabelling, rate: float, worn, n_fixed: int,
              origin: np.ndarray):
    """MarkerTrajectories (labels then *0, *1, ...), the LabellingReport of a labelled trial
    (the last `n_fixed` tracks are the fixed markers', not counted in the report), and the row
    of the caller's points of each sample (`origin`: row of each of `tracks`' points, -1 for a
    fixed marker's)."""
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
    rows = np.full((F, n_cols), -1, np.int64)
    rows[st.frame, col] = origin[st.rows]
    names = list(labeller.labels) + [f"*{k}" for k in range(len(un_pieces))]
    traj = MarkerTrajectories(names, rate, P, residuals=R, n_cameras=N)
    spheres = tracks.track[st.rows] < tracks.n_tracks - n_fixed
    n = int(spheres.sum())
    coverage = {name: float(np.isfinite(P[:, k, 0]).mean()) if F else 0.0
                for k, name in enumerate(labeller.labels)}
    T, _, _ = st.poses()
    suspect = _suspects(labeller, P, T, worn, L)
    if suspect:
        warnings.warn("Labelling: " + "; ".join(f"{k} {v}" for k, v in suspect.items()) + ". Check the static "
                      "trial's labels, or label one static frame by hand (hand_labels).", stacklevel=3)
    report = LabellingReport(n, float((lab[spheres] >= 0).mean()) if n else 0.0, st.swaps,
                             int((lab[spheres] < 0).sum()), len(un_pieces), st.seeds, coverage, suspect)
    return traj, report, rows


def _with_fixed(tracks: Tracks, fixed, labeller: CalibratedLabeller):
    """`tracks` with one more track per marker of `fixed` (label -> (F, 3) lab metres) in the
    FIXED_GROUP colour group, the labels of those tracks (label row per new track), and the row
    in `tracks` of each point (-1 for the new ones)."""
    pts = tracks.points
    F = tracks.n_frames
    labs = [k for k in fixed if k in labeller.labels]
    if not labs:
        return tracks, [], np.arange(len(pts))
    groups = tuple(pts.groups) + (() if FIXED_GROUP in pts.groups else (FIXED_GROUP,))
    g = groups.index(FIXED_GROUP)
    frames, xyz, track = [pts.frame], [pts.points], [tracks.track]
    for j, lab in enumerate(labs):
        X = np.asarray(fixed[lab], float).reshape(F, 3)
        f = np.flatnonzero(np.isfinite(X).all(axis=1))
        frames.append(f)
        xyz.append(X[f])
        track.append(np.full(len(f), tracks.n_tracks + j))
    frame = np.concatenate(frames)
    order = np.argsort(frame, kind="stable")
    n_new = len(frame) - len(pts)
    cat = np.concatenate
    points = FramePoints(frame[order], cat(xyz)[order], cat([pts.group, np.full(n_new, g)])[order],
                         cat([pts.n_views, np.zeros(n_new, np.int64)])[order],
                         cat([pts.reprojection_error, np.full(n_new, np.nan)])[order],
                         cat([pts.residual, np.full(n_new, np.nan)])[order],
                         cat([pts.views, np.full((n_new, pts.views.shape[1]), -1, np.int64)])[order],
                         groups, pts.n_frames, pts.cameras)
    new_track = cat(track)[order]
    starts = [np.min(f) if len(f) else 0 for f in frames[1:]]
    stops = [np.max(f) + 1 if len(f) else 0 for f in frames[1:]]
    out = Tracks(points, new_track, cat([tracks.start, starts]).astype(np.int64),
                 cat([tracks.stop, stops]).astype(np.int64), cat([tracks.length, [len(f) for f in frames[1:]]]),
                 cat([tracks.group, np.full(len(labs), g)]).astype(np.int64), tracks.n_split)
    origin = cat([np.arange(len(pts)), np.full(n_new, -1)])[order]
    return out, [labeller.labels.index(k) for k in labs], origin


def label_trial(labeller: CalibratedLabeller, tracks: Tracks, *, rate: float,
                labels: Sequence[str] | None = None, fixed=None, gate: float = 0.015, max_seeds: int = 20,
                max_rounds: int = 30, with_rows: bool = False):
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
    fixed : mapping label -> ndarray (n_frames, 3) or MarkerTrajectories, optional
        Markers labelled by another means in this trial (ArUco tags, by their ids), lab metres,
        NaN where not seen: they keep their labels, place their segments for the spheres, and
        their columns of the result are these positions.
    gate : float
        A marker within this distance (metres) of the position its segment predicts follows
        it; it must exceed the reconstruction noise and the markers' motion on the skin
        relative to the segment's other markers, and stay below half the smallest distance
        between markers.
    max_seeds : int
        Frames in which segments may be searched from scratch.
    max_rounds : int
        Propagation rounds after each seed.
    with_rows : bool
        Also return which reconstructed point each sample is.

    Returns
    -------
    trajectories : MarkerTrajectories
        One column per label of `labeller` (NaN where absent), then the unlabelled tracks
        ``*0``, ``*1``, ...; lab metres, residuals (metres) and camera counts of each sample.
    report : LabellingReport
    rows : ndarray of int of shape (n_frames, n_columns)
        Only with ``with_rows=True``: the row of ``tracks.points`` of each sample (-1 for none,
        and for the samples of `fixed`).
    """
    if not isinstance(labeller, CalibratedLabeller):
        raise LabellingError(f"Expected a CalibratedLabeller (from label_static), got {type(labeller).__name__}.")
    if not isinstance(tracks, Tracks):
        raise LabellingError(f"Expected Tracks (from link_tracks), got {type(tracks).__name__}.")
    if not (np.isfinite(gate) and gate > 0):
        raise LabellingError(f"Expected `gate` > 0 metres, got {gate!r}.")
    given = {}
    if fixed is not None:
        if isinstance(fixed, MarkerTrajectories):
            if fixed.n_frames != tracks.n_frames:
                raise LabellingError(f"Expected `fixed` over the trial's {tracks.n_frames} frames, got "
                                     f"{fixed.n_frames}.")
            given = {lab: fixed.positions[:, k] for k, lab in enumerate(fixed.labels)}
        elif isinstance(fixed, Mapping):
            given = dict(fixed)
        else:
            raise LabellingError(f"Expected `fixed` as MarkerTrajectories or a mapping label -> (n_frames, 3), "
                                 f"got {type(fixed).__name__}.")
    tracks, fixed_rows, origin = _with_fixed(tracks, given, labeller)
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
    n_fixed = len(fixed_rows)
    locked = {tracks.n_tracks - n_fixed + j: r for j, r in enumerate(fixed_rows)}
    st = TrialLabelling(ref, segments, parent, pivot, lgroup, tracks, gate, locked=locked)
    st.run(max_rounds=int(max_rounds), max_seeds=int(max_seeds))
    traj, report, rows = _assemble(labeller, tracks, st, rate, np.isfinite(ref[:, 0]), n_fixed, origin)
    return (traj, report, rows) if with_rows else (traj, report)
