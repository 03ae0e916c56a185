"""Labelling the static trial from the model's template (or by hand): :func:`label_static`.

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

The result is the subject's :class:`capture.labelling.CalibratedLabeller`, which labels its
dynamic trials (:func:`capture.labelling.label_trial`).

Conventions: lab metres, Z up (docs/conventions.md); NaN = missing; -1 = no label.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from capture.labelling import (
    FIXED_GROUP,
    LANDMARK_LIMIT,
    LANDMARK_RMS_LIMIT,
    STATIC_ANGLE_LIMIT,
    CalibratedLabeller,
    LabellingError,
    StaticLabellingError,
    StaticQuality,
    _pivots,
)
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

__all__ = ["label_static"]

_UP = np.array([0.0, 0.0, 1.0])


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
