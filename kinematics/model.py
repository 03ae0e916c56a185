"""Kinematic models: segments, their frames and clusters, joints and their angles, from a TOML file.

A model file declares

* ``[points.<name>]`` — virtual landmarks: the ``midpoint`` of two or more
  markers, a hip joint centre placed by a ``regression`` in the pelvis frame
  (Harrington et al. 2007 or Bell et al. 1990; :func:`kinematics.anatomy.hip_joint_centre`),
  or a ``local`` point fixed in a
  segment's frame. Anywhere a point is expected, a marker label or one of these
  names may be given;
* ``[segments.<name>]`` — each segment's skeletal (anatomical) frame, either
  ``method = "isb"`` (an ``origin`` point; a primary ``axis`` from one point to
  another; a second axis made to lie in the ``plane`` of the primary axis and a
  third vector; the last axis completes a right-handed frame — the wording of
  the ISB recommendations, Wu et al. 2002; :func:`kinematics.anatomy.isb_frame`) or ``method = "landmarks"`` (three
  landmarks m1, m2, m3 fed to :func:`kinematics.frames.skeletal_frame`, the
  seed's construction, with an optional ``origin``); and optionally a technical
  ``cluster`` of at least 3 markers (``tag_corners = true`` adds each tag's
  corners ``<label>_c0`` .. ``<label>_c3`` when the static trial has them);
* ``[joints.<name>]`` — ``proximal`` and ``distal`` segments, the rotation
  ``sequence`` and ``convention`` (body = moving axes, space = fixed axes),
  three ``angles`` names in sequence order, per-angle ``signs`` (±1) and
  optional ``offsets`` in degrees: ``angle_k = sign_k * raw_k + offset_k``.

Unknown keys, missing keys and wrong types are errors naming the file, the key
and the fix.

CAST (Cappozzo et al. 1995)
---------------------------
:meth:`Model.calibrate` reads a static trial: for every segment with a cluster,
the cluster's mean marker positions give its reference geometry in a technical
frame (:func:`kinematics.frames.segment_frame` of the first three markers), and
:func:`kinematics.cast.static_offset` gives the fixed ``T_seg_skel`` from the
technical to the skeletal frame. Regression landmarks become fixed points of
their segment. In any later trial the technical pose is
:func:`kinematics.frames.segment_frame` (exactly 3 markers) or
:func:`kinematics.frames.fit_pose` (more, NaN-tolerant), and
``T_lab_skel = T_lab_seg @ T_seg_skel``.

Rule used by :meth:`CalibratedModel.skeletal_poses` (``source="auto"``): in each
frame, a segment whose landmark definition is complete (every point it needs is
present and finite) uses its landmarks; in the other frames it uses its cluster
and static offset; a segment without a cluster has only its landmarks. A cluster gives a
pose from 3 or more of its markers, except where the markers seen fix the orientation over
:data:`MAX_ROTATION_DILUTION` times less precisely than the whole cluster would
(:func:`kinematics.frames.rotation_dilution`; e.g. one tag's centre and corners left of
three tags): such frames have no pose (:meth:`CalibratedModel.diluted_frames` lists them). Points
fixed in a segment (e.g. the hip centre) follow that segment's pose, whichever
way it was obtained. ``source="clusters"`` uses clusters wherever a segment has
one, ``source="landmarks"`` never uses them.

The default lower-limb model (``DEFAULT_MODEL``)
------------------------------------------------
Every skeletal frame follows ISB: x anterior, y superior (proximal), z to the
subject's RIGHT, on both sides (Wu et al. 2002); the left side's angles get
signs so that each angle means the same thing on both sides.

* pelvis: origin mid-ASIS; z from LASI to RASI; x in the plane of the ASIS and
  mid-PSIS, from mid-PSIS towards mid-ASIS; y = z × x, superior.
* thigh: origin the hip joint centre (Harrington et al. 2007); y from the knee
  centre (mid-epicondyles) to the hip centre; z in the plane of the
  epicondyles, pointing right (medial→lateral on the right, lateral→medial on
  the left); x = y × z, anterior.
* shank: origin the ankle centre (mid-malleoli); y from the ankle centre to the
  knee centre; z in the plane of the malleoli, pointing right; x anterior.
* foot: origin HEE (no medial marker needed); x from HEE to TOE (the long axis); z in the
  plane of MT1 and MT5, pointing right; y = z × x, superior.

Joints (Grood & Suntay 1983 joint coordinate system = body Z-X-Y: flexion about
the proximal z, ab/adduction about the floating axis, rotation about the distal
y), angles in the order listed:

========  =================================  =====================  ==============
joint     angles                             right signs            left signs
========  =================================  =====================  ==============
hip       flexion, adduction, int. rotation  +1, +1, +1             +1, -1, -1
knee      flexion, adduction, int. rotation  -1, +1, +1             -1, -1, -1
ankle     dorsiflexion, inversion, int. rot  +1, +1, +1             +1, -1, -1
========  =================================  =====================  ==============

Why: a positive rotation about z (pointing right) turns x (anterior) towards y
(up): the thigh flexes, the foot dorsiflexes, but the shank extends, so knee
flexion is ``-z``. A positive rotation about the floating x axis (anterior)
tilts y towards z (right): the distal end of a right limb moves medially
(adduction, inversion) but that of a left limb moves laterally, so the left
sign is -1. A positive rotation about y (up) turns x towards -z (left): right
limbs rotate internally, left limbs externally, hence -1 on the left. The
mapping to Vicon Plug-in Gait is in ``docs/conventions.md``.

References
----------
Wu G et al. (2002). ISB recommendation on definitions of joint coordinate system
of various joints for the reporting of human joint motion — part I: ankle, hip,
and spine. J Biomech 35:543-548.
Grood ES, Suntay WJ (1983). A joint coordinate system for the clinical
description of three-dimensional motions: application to the knee. J Biomech Eng
105:136-144.
Cappozzo A, Catani F, Della Croce U, Leardini A (1995). Position and orientation
in space of bones during movement: anatomical frame definition and
determination. Clin Biomech 10:171-178.
Harrington ME, Zavatsky AB, Lawson SEM, Yuan Z, Theologis TN (2007). Prediction
of the hip joint centre in adults, children, and patients with cerebral palsy
based on magnetic resonance imaging. J Biomech 40:595-602.
Bell AL, Pedersen DR, Brand RA (1990). A comparison of the accuracy of several
hip center location prediction methods. J Biomech 23:617-621.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from kinematics import cast, frames, joints
from kinematics.anatomy import _apply, hip_joint_centre, isb_frame
from kinematics.model_file import (
    FORMAT_VERSION,
    Joint,
    ModelError,
    Point,
    Segment,
    parse_model,
)
from kinematics.schema import Schema, read_toml
from kinematics.transforms import invert
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "DEFAULT_MODEL",
    "CalibratedModel",
    "Joint",
    "Model",
    "ModelError",
    "MissingMarkersError",
    "Point",
    "Segment",
    "load_model",
]

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "lower_limb.toml"


class MissingMarkersError(MarkerlabError, KeyError):
    """A trial lacks markers that the model needs."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


# --------------------------------------------------------------------------- the model


def _as_markers(markers) -> Mapping[str, np.ndarray]:
    if hasattr(markers, "as_dict") and callable(markers.as_dict):
        markers = markers.as_dict()
    if not isinstance(markers, Mapping):
        raise MarkerlabError(f"`markers` must map labels to (n_frames, 3) arrays, got {type(markers).__name__}. "
                             "Likely fix: pass MarkerTrajectories.as_dict().")
    return markers


def _n_frames(markers: Mapping[str, np.ndarray]) -> int:
    for v in markers.values():
        return int(np.shape(v)[0])
    raise MarkerlabError("`markers` is empty: no marker trajectories given.")


class _Evaluator:
    """Resolves points and poses for one trial, memoised, vectorised over frames."""

    def __init__(self, model: Model, markers, *, strict: bool, calibration: CalibratedModel | None = None,
                 source: str = "auto"):
        self.model = model
        self.markers = _as_markers(markers)
        self.n = _n_frames(self.markers)
        self.strict = strict
        self.cal = calibration
        self.source = source
        self.points: dict[str, np.ndarray] = {}
        self.poses: dict[str, np.ndarray] = {}
        self.landmark_poses: dict[str, np.ndarray] = {}

    def marker(self, label: str) -> np.ndarray:
        if label in self.markers:
            return check_shape(self.markers[label], f"({self.n}, 3)", f"markers[{label!r}]",
                               hint="Every trajectory must have the same number of frames.")
        if self.strict:
            raise MissingMarkersError(f"The trial has no marker {label!r}, needed by model "
                                      f"{self.model.name!r}.")
        return np.full((self.n, 3), np.nan)

    def point(self, name: str) -> np.ndarray:
        if name in self.points:
            return self.points[name]
        pt = self.model.points.get(name)
        if self.cal is not None and name in self.cal.fixed_points:
            seg, local = self.cal.fixed_points[name]
            value = _apply(self.pose(seg), local)
        elif pt is None:
            value = self.marker(name)
        elif pt.kind == "midpoint":
            value = np.mean([self.point(n) for n in pt.of], axis=0)
        elif pt.kind == "regression":
            value = hip_joint_centre(*(self.point(n) for n in pt.of), side=pt.side, method=pt.method)
        else:
            value = _apply(self.pose(pt.segment), np.asarray(pt.local))
        self.points[name] = value
        return value

    def landmark_pose(self, name: str) -> np.ndarray:
        if name in self.landmark_poses:
            return self.landmark_poses[name]
        seg = self.model.segments[name]
        if seg.method == "isb":
            T = isb_frame(self.point(seg.origin), self.point(seg.axis[1]), self.point(seg.axis[2]),
                          self.point(seg.plane[1]), self.point(seg.plane[2]),
                          axis=seg.axis[0], plane=seg.plane[0])
        else:
            m1, m2, m3 = (self.point(n) for n in seg.landmarks)
            origin = None if seg.origin is None else self.point(seg.origin)
            T = frames.skeletal_frame(m1, m2, m3, origin=origin)
        self.landmark_poses[name] = T
        return T

    def pose(self, name: str) -> np.ndarray:
        if name in self.poses:
            return self.poses[name]
        self.poses[name] = np.full((self.n, 4, 4), np.nan)  # guards against recursion
        cal = self.cal
        has_cluster = cal is not None and name in cal.clusters
        if not has_cluster or self.source == "landmarks":
            T = self.landmark_pose(name)
        elif self.source == "clusters":
            T = cal._skeletal_from_cluster(name, self)
        else:
            T = self.landmark_pose(name).copy()
            missing = np.isnan(T[:, :3, :]).any(axis=(-2, -1))
            if missing.any():
                T[missing] = cal._skeletal_from_cluster(name, self)[missing]
        self.poses[name] = T
        return T


@dataclass(frozen=True)
class Model:
    """A kinematic model read from a TOML file (see the module docstring for the schema).

    Attributes
    ----------
    name : str
    segments : mapping str -> Segment
        In file order.
    joints : mapping str -> Joint
        In file order.
    points : mapping str -> Point
        Virtual landmarks.
    source : str
        Where the definition came from (a path), for messages.
    definition : dict
        The parsed TOML, kept so that a calibration file can embed the model.
    """

    name: str
    segments: Mapping[str, Segment]
    joints: Mapping[str, Joint]
    points: Mapping[str, Point] = field(default_factory=dict)
    source: str = "<model>"
    definition: Mapping = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_dict(cls, data: Mapping, source: str = "<model>") -> Model:
        """Build and validate a model from the TOML structure (a dict)."""
        data = _plain(data)
        name, points, segments, joint_defs = parse_model(data, source)
        return cls(name, MappingProxyType(segments), MappingProxyType(joint_defs),
                   MappingProxyType(points), source, data)

    @property
    def landmarks(self) -> tuple[str, ...]:
        """Marker labels the skeletal frames need (what a static trial must contain), in file order."""
        out: list[str] = []

        def walk(name: str) -> None:
            pt = self.points.get(name)
            if pt is None:
                if name not in out:
                    out.append(name)
            else:
                for n in pt.of:
                    walk(n)

        for seg in self.segments.values():
            for n in seg.points:
                walk(n)
        return tuple(out)

    @property
    def cluster_markers(self) -> tuple[str, ...]:
        """Technical cluster labels of every segment (tag corners not included)."""
        return tuple(label for seg in self.segments.values() for label in seg.cluster)

    @property
    def angle_columns(self) -> list[str]:
        """Column names ``<joint>_<angle>`` of every joint, in joint then angle order."""
        return [c for j in self.joints.values() for c in j.columns]

    def skeletal_poses(self, markers) -> dict[str, np.ndarray]:
        """Skeletal frames of every segment from its landmarks.

        Parameters
        ----------
        markers : mapping str -> array_like of shape (n_frames, 3), or MarkerTrajectories
            Lab positions, metres; NaN = missing. Must hold every label in
            :attr:`landmarks`.

        Returns
        -------
        dict str -> ndarray of shape (n_frames, 4, 4)
            ``T_lab_skel`` per segment, in model order; NaN in frames where a
            landmark is missing.

        Raises
        ------
        MissingMarkersError
            A landmark label is absent (the message lists them all).
        """
        markers = _as_markers(markers)
        missing = [m for m in self.landmarks if m not in markers]
        if missing:
            raise MissingMarkersError(
                f"Model {self.name!r} ({self.source}) needs landmarks {', '.join(missing)}, which the "
                "trial does not have. Likely fix: check the marker labels, or calibrate the model on a "
                "static trial and use CalibratedModel.skeletal_poses, which falls back on clusters.")
        ev = _Evaluator(self, markers, strict=True)
        return {name: ev.pose(name) for name in self.segments}

    def calibrate(self, static_markers, *, min_fraction: float = 0.5) -> CalibratedModel:
        """Static calibration (CAST, Cappozzo et al. 1995).

        Parameters
        ----------
        static_markers : mapping str -> array_like of shape (n_frames, 3), or MarkerTrajectories
            The static trial, lab metres, NaN = missing; one frame is enough.
        min_fraction : float
            A landmark or cluster marker counts as present when finite in at least
            this fraction of the static frames.

        Returns
        -------
        CalibratedModel
            Cluster reference geometry (technical frame), ``T_seg_skel`` per segment
            with a cluster, and regression landmarks fixed in their segment.

        Raises
        ------
        MissingMarkersError
            The static trial lacks landmarks or cluster markers (all named).
        """
        markers = _as_markers(static_markers)
        n = _n_frames(markers)

        def present(label: str) -> bool:
            if label not in markers:
                return False
            v = np.asarray(markers[label], dtype=float)
            return np.isfinite(v).all(axis=-1).mean() >= min_fraction if n else False

        lacking = [m for m in self.landmarks if not present(m)]
        # a cluster marker missing from the static trial is left out of its cluster, as long as
        # three of the cluster's points (tag corners included) remain to pose the segment
        lacking_cl, left_out = [], []
        for seg in self.segments.values():
            missing = [m for m in seg.cluster if m not in lacking and not present(m)]
            if len([lb for lb in seg.cluster_labels(markers) if present(lb)]) < 3:
                lacking_cl += missing
            else:
                left_out += missing
        if lacking or lacking_cl:
            lacking_cl = [m for m in self.cluster_markers if m in lacking_cl or m in left_out]
        elif left_out:
            warnings.warn(f"The static trial lacks cluster markers {', '.join(left_out)}; they are left "
                          "out of their clusters (the others pose the segments).", stacklevel=2)
        if lacking or lacking_cl:
            parts = []
            if lacking:
                parts.append(f"landmarks {', '.join(lacking)}")
            if lacking_cl:
                parts.append(f"cluster markers {', '.join(lacking_cl)}")
            raise MissingMarkersError(
                f"The static trial lacks {' and '.join(parts)} (absent, or missing in more than "
                f"{100 * (1 - min_fraction):.0f}% of its frames), which model {self.name!r} "
                f"({self.source}) needs to calibrate. Likely fix: record the static trial with every "
                "landmark and cluster marker visible, or check the labels.")

        ev = _Evaluator(self, markers, strict=True)
        skel = {name: ev.pose(name) for name in self.segments}
        for name, T in skel.items():
            if np.isnan(T[:, :3, :]).any(axis=(-2, -1)).all():
                raise MarkerlabError(f"Calibration: segment {name!r} has no valid frame in the static "
                                     "trial (its landmarks are never all present together, or are "
                                     "collinear).")
        clusters: dict[str, tuple[tuple[str, ...], np.ndarray]] = {}
        offsets: dict[str, np.ndarray] = {}
        for name, seg in self.segments.items():
            if not seg.cluster:
                continue
            labels = tuple(lb for lb in seg.cluster_labels(markers) if present(lb))
            obs = np.stack([np.asarray(markers[lb], dtype=float) for lb in labels], axis=1)  # (n, M, 3)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns are handled below
                mean = np.nanmean(obs, axis=0)
            T_ref = frames.segment_frame(mean[0], mean[1], mean[2])
            if np.isnan(T_ref).any():
                raise MarkerlabError(f"Calibration: the first three cluster markers of segment {name!r} "
                                     f"({', '.join(labels[:3])}) are collinear in the static trial.")
            reference = _apply(invert(T_ref), mean)
            clusters[name] = (labels, reference)
            T_tech = _technical_pose(reference, obs)
            offsets[name] = cast.static_offset(T_tech, skel[name])
        fixed: dict[str, tuple[str, np.ndarray]] = {}
        for pname, pt in self.points.items():
            if pt.kind == "regression":
                local = _apply(invert(skel[pt.segment]), ev.point(pname))
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    fixed[pname] = (pt.segment, np.nanmedian(local, axis=0))
        return CalibratedModel(self, MappingProxyType(clusters), MappingProxyType(offsets),
                               MappingProxyType(fixed))

    def joint_angles(self, poses: Mapping[str, np.ndarray], *, degrees: bool = False) -> dict[str, np.ndarray]:
        """Joint angles of every joint, clinical signs and offsets applied.

        Parameters
        ----------
        poses : mapping str -> array_like of shape (n_frames, 4, 4)
            ``T_lab_skel`` per segment (from :meth:`skeletal_poses`).
        degrees : bool
            Return degrees instead of radians.

        Returns
        -------
        dict str -> ndarray of shape (n_frames, 3)
            Per joint, angles in the order of the joint's ``angles`` names; NaN where
            a pose is missing.
        """
        out = {}
        for name, j in self.joints.items():
            prox, dist = _need_pose(poses, j.proximal, name), _need_pose(poses, j.distal, name)
            raw = joints.joint_angles(prox, dist, sequence=j.sequence, convention=j.convention,
                                      degrees=degrees)
            off = np.asarray(j.offsets) if degrees else np.deg2rad(j.offsets)
            out[name] = raw * np.asarray(j.signs) + off
        return out

    def angle_table(self, poses: Mapping[str, np.ndarray], *, degrees: bool = True) -> dict[str, np.ndarray]:
        """Joint angles as columns ``<joint>_<angle>`` -> (n_frames,), ready for kinematics.io writers."""
        angles = self.joint_angles(poses, degrees=degrees)
        return {col: angles[j.name][:, k] for j in self.joints.values() for k, col in enumerate(j.columns)}

    def joint_translations(self, poses: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Distal origin in the proximal skeletal frame per joint, metres, (n_frames, 3)."""
        return {name: joints.joint_translations(_need_pose(poses, j.proximal, name),
                                                _need_pose(poses, j.distal, name))
                for name, j in self.joints.items()}


def _need_pose(poses: Mapping, seg: str, joint: str) -> np.ndarray:
    if seg not in poses:
        raise MissingMarkersError(f"Joint {joint!r} needs the pose of segment {seg!r}, which `poses` "
                                  f"lacks (it has {', '.join(poses) or 'none'}).")
    return check_shape(poses[seg], "(..., 4, 4)", f"poses[{seg!r}]")


#: A frame whose seen cluster markers fix the segment's orientation more than this many times
#: less precisely than the whole cluster (:func:`kinematics.frames.rotation_dilution`) has no
#: cluster pose. One tag's centre and corners left of a cluster of three tags dilutes it 4.4x
#: (a compact plate) to 9x (a foot's tags along its length): a few millimetres of error across
#: a 25-60 mm tag turn the whole segment by degrees. Two tags of three dilute it 1.2-3.8x, three
#: spheres of a plate of four 1.5-1.8x.
MAX_ROTATION_DILUTION = 4.0


def _technical_pose(reference: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Technical frame of a cluster: segment_frame for exactly 3 markers, else fit_pose; NaN
    in the frames whose seen markers dilute its precision over :data:`MAX_ROTATION_DILUTION`."""
    if reference.shape[0] == 3:
        return frames.segment_frame(observed[..., 0, :], observed[..., 1, :], observed[..., 2, :])
    T = frames.fit_pose(reference, observed)
    T[_diluted(reference, np.isfinite(observed).all(axis=-1)), :3, :] = np.nan
    return T


def _diluted(reference: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """The frames (bool, ``seen.shape[:-1]``) in which 3 or more of the cluster's markers are seen
    but fix its orientation over :data:`MAX_ROTATION_DILUTION` times less precisely than all."""
    return (frames.rotation_dilution(reference, seen) > MAX_ROTATION_DILUTION) & (seen.sum(axis=-1) >= 3)


def _plain(obj):
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    return obj


@dataclass(frozen=True)
class CalibratedModel:
    """A model with its static calibration (CAST offsets and cluster geometry).

    Attributes
    ----------
    model : Model
    clusters : mapping segment -> (labels, reference (M, 3))
        Cluster markers used and their positions in the technical frame, metres.
    offsets : mapping segment -> ndarray (4, 4)
        ``T_seg_skel``: the skeletal frame in the technical frame.
    fixed_points : mapping point -> (segment, local (3,))
        Regression landmarks fixed in their segment's skeletal frame, metres.
    """

    model: Model
    clusters: Mapping[str, tuple[tuple[str, ...], np.ndarray]]
    offsets: Mapping[str, np.ndarray]
    fixed_points: Mapping[str, tuple[str, np.ndarray]] = field(default_factory=dict)

    def _skeletal_from_cluster(self, name: str, ev: _Evaluator) -> np.ndarray:
        labels, reference = self.clusters[name]
        obs = np.stack([ev.marker(lb) for lb in labels], axis=1)
        return cast.skeletal_from_segment(_technical_pose(reference, obs), self.offsets[name])

    @property
    def name(self) -> str:
        """The model's name."""
        return self.model.name

    @property
    def segments(self) -> Mapping[str, Segment]:
        """The model's segments, in order."""
        return self.model.segments

    @property
    def joints(self) -> Mapping[str, Joint]:
        """The model's joints, in order."""
        return self.model.joints

    @property
    def landmarks(self) -> tuple[str, ...]:
        """Landmark labels of the model (see :attr:`Model.landmarks`)."""
        return self.model.landmarks

    @property
    def angle_columns(self) -> list[str]:
        """Column names ``<joint>_<angle>`` (see :attr:`Model.angle_columns`)."""
        return self.model.angle_columns

    def skeletal_poses(self, markers, *, source: str = "auto") -> dict[str, np.ndarray]:
        """Skeletal frames of every segment, from landmarks or clusters + static offsets.

        Parameters
        ----------
        markers : mapping str -> array_like of shape (n_frames, 3), or MarkerTrajectories
            Lab metres, NaN = missing. Absent labels count as missing.
        source : {"auto", "clusters", "landmarks"}
            ``"auto"``: per frame, landmarks where the segment's landmark frame is
            complete, else its cluster (module docstring). ``"clusters"``: the
            cluster wherever the segment has one. ``"landmarks"``: never clusters.

        Returns
        -------
        dict str -> ndarray of shape (n_frames, 4, 4)
            ``T_lab_skel`` per segment; NaN where neither source is available.
        """
        if source not in ("auto", "clusters", "landmarks"):
            raise MarkerlabError(f"source must be 'auto', 'clusters' or 'landmarks', got {source!r}.")
        ev = _Evaluator(self.model, markers, strict=False, calibration=self, source=source)
        return {name: ev.pose(name) for name in self.model.segments}

    def diluted_frames(self, markers) -> dict[str, np.ndarray]:
        """Per segment with a cluster, the frames (bool, (n_frames,)) in which 3 or more of its
        cluster markers are seen but fix its orientation over :data:`MAX_ROTATION_DILUTION`
        times less precisely than the whole cluster, so that the cluster gives no pose there."""
        markers = _as_markers(markers)
        n = _n_frames(markers)
        out = {}
        for name, (labels, reference) in self.clusters.items():
            if reference.shape[0] == 3:
                continue
            seen = np.stack([np.isfinite(np.asarray(markers[lb], float)).all(axis=-1) if lb in markers
                             else np.zeros(n, bool) for lb in labels], axis=1)
            out[name] = _diluted(reference, seen)
        return out

    def joint_angles(self, poses, *, degrees: bool = False) -> dict[str, np.ndarray]:
        """Same as :meth:`Model.joint_angles`."""
        return self.model.joint_angles(poses, degrees=degrees)

    def angle_table(self, poses, *, degrees: bool = True) -> dict[str, np.ndarray]:
        """Same as :meth:`Model.angle_table`."""
        return self.model.angle_table(poses, degrees=degrees)

    def joint_translations(self, poses) -> dict[str, np.ndarray]:
        """Same as :meth:`Model.joint_translations`."""
        return self.model.joint_translations(poses)

    def save(self, path) -> Path:
        """Write the calibration, with the model definition embedded, to a TOML file (atomic)."""
        import tomli_w

        from kinematics.files import atomic_write_text

        doc = {
            "calibration": {"format": FORMAT_VERSION, "model_source": self.model.source},
            "model_definition": _plain(self.model.definition),
            "clusters": {name: {"markers": list(labels), "reference": reference.tolist(),
                                "T_seg_skel": self.offsets[name].tolist()}
                         for name, (labels, reference) in self.clusters.items()},
            "fixed_points": {name: {"segment": seg, "local": local.tolist()}
                             for name, (seg, local) in self.fixed_points.items()},
        }
        path = Path(path)
        atomic_write_text(path, tomli_w.dumps(doc))
        return path

    @classmethod
    def load(cls, path) -> CalibratedModel:
        """Read a file written by :meth:`save`; the embedded model is validated again."""
        path = Path(path)
        data = read_toml(path, what="calibration file", error=ModelError)
        p = Schema(str(path), ModelError)
        p.table(data, "top level", ["calibration", "model_definition"], ["clusters", "fixed_points"])
        head = p.table(data["calibration"], "calibration", ["format"], ["model_source"])
        if head["format"] != FORMAT_VERSION:
            raise p.fail("calibration.format", f"unsupported format {head['format']!r}.",
                         f"recalibrate with this markerlab (format {FORMAT_VERSION}).")
        model = Model.from_dict(data["model_definition"], source=f"{path} [model_definition]")
        clusters, offsets, fixed = {}, {}, {}
        for name, spec in data.get("clusters", {}).items():
            where = f"clusters.{name}"
            if name not in model.segments:
                raise p.fail(where, f"unknown segment {name!r}.")
            p.table(spec, where, ["markers", "reference", "T_seg_skel"])
            labels = p.names(spec["markers"], f"{where}.markers", at_least=3)
            ref = check_shape(spec["reference"], f"({len(labels)}, 3)", f"{where}.reference")
            T = check_shape(spec["T_seg_skel"], "(4, 4)", f"{where}.T_seg_skel")
            clusters[name] = (labels, ref)
            offsets[name] = T
        for name, spec in data.get("fixed_points", {}).items():
            where = f"fixed_points.{name}"
            p.table(spec, where, ["segment", "local"])
            seg = p.string(spec["segment"], f"{where}.segment", list(model.segments))
            fixed[name] = (seg, np.asarray(p.numbers(spec["local"], f"{where}.local", 3)))
        return cls(model, MappingProxyType(clusters), MappingProxyType(offsets), MappingProxyType(fixed))


def load_model(path=None) -> Model:
    """Read and validate a model TOML file.

    Parameters
    ----------
    path : str or Path, optional
        The model file; None reads the default lower-limb model
        (:data:`DEFAULT_MODEL`, ``kinematics/models/lower_limb.toml``).

    Returns
    -------
    Model

    Raises
    ------
    ModelError
        Unreadable file, a file that is not UTF-8 text, invalid TOML, or an invalid
        definition; the message names the file, the key and the likely fix. A UTF-8
        byte-order mark is accepted (:func:`kinematics.schema.read_toml`).
    """
    path = DEFAULT_MODEL if path is None else Path(path)
    data = read_toml(path, what="model file", error=ModelError,
                     fix="check the path (session.toml's model key), or omit it to use the default "
                         "lower-limb model.")
    return Model.from_dict(data, source=str(path))
