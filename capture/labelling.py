"""Labelling identical markers from the model and the static trial, as commercial systems do.

The static trial gives the subject's marker geometry (:class:`CalibratedLabeller`, from
:func:`capture.labelling_static.label_static`: see :mod:`capture.labelling_static` for
the method, and :class:`StaticQuality` for how sure it is); with it the subject's dynamic
trials are labelled.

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

from capture.correspondence import FramePoints
from capture.labelling_trial import TrialLabelling
from capture.tracking3d import Tracks
from capture.trajectories import MarkerTrajectories
from kinematics.validation import MarkerlabError

__all__ = ["CalibratedLabeller", "LabellingError", "LabellingReport", "StaticLabellingError", "StaticQuality",
           "label_trial"]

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
    """Label a trial's tracks with the subject's geometry from :func:`capture.labelling_static.label_static`.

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
