"""Plug-in Gait (the Conventional Gait Model, CGM 1.0), lower body, from the raw markers.

The model of Davis et al. (1991) and Kadaba et al. (1990) as Vicon implements it in Plug-in
Gait (Plug-in Gait Reference Guide), reproducing Vicon's own outputs (``docs/plugingait.md``):

1. :func:`calibrate` reads the static trial and the subject's measurements
   (:mod:`kinematics.plugingait_subject`): the inter-ASIS distance (measured when not given),
   the hip centres in the pelvis frame (Davis regression), and per foot the static offsets
   between the "uncorrected" foot (toe to ankle centre) and the heel-defined foot (toe to heel,
   flat-foot option): Vicon's StaticPlantFlex and StaticRotOff.
2. :meth:`CalibratedPlugInGait.skeletal_poses` builds in every frame of a trial the pelvis,
   the hip centres, the knee and ankle centres (chord function), the thigh, the shank (and the
   "untorsioned" shank rotated by the tibial torsion), the foot (uncorrected foot rotated by the
   static offsets) and the progression frame.
3. :meth:`CalibratedPlugInGait.joint_angles` gives Plug-in Gait's angles: body Y-X-Z Cardan
   angles of each distal frame in its proximal one, with Vicon's signs per side (and the 90 deg
   ankle offset); pelvis and foot progression relative to the progression frame.

The calibrated model has the interface of :class:`kinematics.model.CalibratedModel` (``name``,
``joints``, ``skeletal_poses``, ``angle_table``, ``joint_translations``, ``save``/``load``),
with markerlab column names (``hip_l_flexion``); :meth:`CalibratedPlugInGait.vicon_angles` gives
the same angles under Vicon's names (``LHipAngles`` X/Y/Z).

Segment frames follow Plug-in Gait's axes, not the ISB ones of the default model: X anterior,
Y left, Z proximal for pelvis, thighs and shanks; the foot's Z runs from the toe to the ankle.
Origins: pelvis at the midpoint of the hip centres, thigh at the knee centre, shank and foot at
the ankle centre, progression frame at the lab origin.

References
----------
Davis RB, Ounpuu S, Tyburski D, Gage JR (1991). A gait analysis data collection and reduction
technique. Hum Mov Sci 10:575-587.
Kadaba MP, Ramakrishnan HK, Wootten ME (1990). Measurement of lower extremity kinematics during
level walking. J Orthop Res 8:383-392.
Vicon Motion Systems (2016-2018). Plug-in Gait Reference Guide.
"""

from __future__ import annotations

import tomllib
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from kinematics import joints as _joints
from kinematics.angles import angles_from_matrix
from kinematics.files import atomic_write_text
from kinematics.model import Joint, MissingMarkersError, ModelError
from kinematics.plugingait_geometry import (
    chord,
    foot_axes,
    heel_foot_axes,
    hip_centre_in_pelvis,
    pelvis_axes,
    progression_axes,
    rotate_about,
    shank_axes,
    thigh_axes,
)
from kinematics.plugingait_subject import (
    EXAMPLE_SUBJECT,
    LegMeasurements,
    MissingMeasurementError,
    Subject,
    SubjectFileError,
    load_subject,
    subject_from_c3d,
)
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "EXAMPLE_SUBJECT",
    "JOINTS",
    "MARKERS",
    "NAME",
    "SEGMENTS",
    "VICON_ANGLES",
    "CalibratedPlugInGait",
    "LegMeasurements",
    "MissingMeasurementError",
    "StaticTrialError",
    "Subject",
    "SubjectFileError",
    "calibrate",
    "load_subject",
    "subject_from_c3d",
]

NAME = "plugingait"
_FORMAT = 1
SIDES = ("left", "right")
_S = {"left": "_l", "right": "_r"}
_P = {"left": "L", "right": "R"}

#: The Plug-in Gait lower-body marker set (Vicon labels) and where each marker goes.
MARKERS = MappingProxyType({
    "LASI": "left anterior superior iliac spine",
    "RASI": "right anterior superior iliac spine",
    "LPSI": "left posterior superior iliac spine (or SACR instead of LPSI and RPSI)",
    "RPSI": "right posterior superior iliac spine (or SACR instead of LPSI and RPSI)",
    "SACR": "sacrum, midway between the PSIS (instead of LPSI and RPSI)",
    "LTHI": "left thigh wand, lateral thigh, in the plane of hip centre, knee centre and knee axis",
    "LKNE": "left lateral femoral epicondyle, on the knee flexion axis",
    "LTIB": "left tibial wand, lateral shank, in the plane of knee centre, ankle centre and ankle axis",
    "LANK": "left lateral malleolus",
    "LHEE": "left calcaneus, at the height of the toe marker",
    "LTOE": "left second metatarsal head",
    "RTHI": "right thigh wand, lateral thigh, in the plane of hip centre, knee centre and knee axis",
    "RKNE": "right lateral femoral epicondyle, on the knee flexion axis",
    "RTIB": "right tibial wand, lateral shank, in the plane of knee centre, ankle centre and ankle axis",
    "RANK": "right lateral malleolus",
    "RHEE": "right calcaneus, at the height of the toe marker",
    "RTOE": "right second metatarsal head",
})
_LEG_MARKERS = ("THI", "KNE", "TIB", "ANK", "TOE")

SEGMENTS = ("progression", "pelvis",
            "thigh_l", "shank_l", "shank_untorsioned_l", "foot_l",
            "thigh_r", "shank_r", "shank_untorsioned_r", "foot_r")


def _joint(name, prox, dist, angles, signs, offsets=(0.0, 0.0, 0.0)) -> Joint:
    return Joint(name, prox, dist, "YXZ", "body", angles, tuple(float(s) for s in signs),
                 tuple(float(o) for o in offsets))


_HIP = ("flexion", "adduction", "internal_rotation")
#: Joints: body Y-X-Z angles with Vicon's signs (angle = sign * raw + offset, raw order).
JOINTS = MappingProxyType({j.name: j for j in (
    _joint("pelvis_l", "progression", "pelvis", ("tilt", "obliquity", "rotation"), (1, 1, -1)),
    _joint("pelvis_r", "progression", "pelvis", ("tilt", "obliquity", "rotation"), (1, -1, 1)),
    _joint("hip_l", "pelvis", "thigh_l", _HIP, (-1, -1, -1)),
    _joint("hip_r", "pelvis", "thigh_r", _HIP, (-1, 1, 1)),
    _joint("knee_l", "thigh_l", "shank_untorsioned_l", _HIP, (1, -1, -1)),
    _joint("knee_r", "thigh_r", "shank_untorsioned_r", _HIP, (1, 1, 1)),
    _joint("ankle_l", "shank_l", "foot_l", ("dorsiflexion", "internal_rotation", "inversion"),
           (-1, -1, -1), (-90, 0, 0)),
    _joint("ankle_r", "shank_r", "foot_r", ("dorsiflexion", "internal_rotation", "inversion"),
           (-1, 1, 1), (-90, 0, 0)),
    _joint("foot_progression_l", "progression", "foot_l", ("tilt", "internal_rotation", "eversion"),
           (1, -1, 1)),
    _joint("foot_progression_r", "progression", "foot_r", ("tilt", "internal_rotation", "eversion"),
           (1, 1, -1)),
)})

#: Vicon's output name and the angles giving its X, Y, Z components, per joint.
VICON_ANGLES = MappingProxyType({
    **{f"pelvis{_S[s]}": (f"{_P[s]}PelvisAngles", ("tilt", "obliquity", "rotation")) for s in SIDES},
    **{f"hip{_S[s]}": (f"{_P[s]}HipAngles", _HIP) for s in SIDES},
    **{f"knee{_S[s]}": (f"{_P[s]}KneeAngles", _HIP) for s in SIDES},
    **{f"ankle{_S[s]}": (f"{_P[s]}AnkleAngles", ("dorsiflexion", "inversion", "internal_rotation"))
       for s in SIDES},
    **{f"foot_progression{_S[s]}": (f"{_P[s]}FootProgressAngles", ("tilt", "eversion", "internal_rotation"))
       for s in SIDES},
})


class StaticTrialError(MarkerlabError):
    """The static trial cannot calibrate Plug-in Gait (the subject is not standing still, or a foot is never seen)."""


# --------------------------------------------------------------------------- markers


def _marker_table(markers, where: str, *, static: bool) -> tuple[dict, int]:
    """Label -> (n, 3) arrays of the markers Plug-in Gait uses; MissingMarkersError if absent."""
    if hasattr(markers, "as_dict") and callable(markers.as_dict):
        markers = markers.as_dict()
    if not isinstance(markers, Mapping):
        raise MarkerlabError(f"`markers` must map labels to (n_frames, 3) arrays, got "
                             f"{type(markers).__name__}. Likely fix: pass MarkerTrajectories.")
    need = ["LASI", "RASI"] + [p + m for p in "LR" for m in _LEG_MARKERS]
    if static:
        need += ["LHEE", "RHEE"]
    rear = ["SACR"] if "SACR" in markers else ["LPSI", "RPSI"]
    lacking = [m for m in need + rear if m not in markers]
    if lacking:
        raise MissingMarkersError(
            f"{where} lacks Plug-in Gait markers " + ", ".join(f"{m} ({MARKERS[m]})" for m in lacking)
            + ". Likely fix: check the marker labels (Vicon's Plug-in Gait names) or place the markers.")
    out = {}
    n = None
    for m in need + rear:
        arr = check_shape(markers[m], "(n, 3)", f"markers[{m!r}]")
        if n is not None and arr.shape[0] != n:
            raise MarkerlabError(f"{where}: marker {m} has {arr.shape[0]} frames, the others {n}.")
        n = arr.shape[0]
        out[m] = arr
    if not n:
        raise MarkerlabError(f"{where} has no frames.")
    out["_rear"] = out["SACR"] if "SACR" in out else 0.5 * (out["LPSI"] + out["RPSI"])
    return out, n


def _pose(R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    R, origin = np.broadcast_arrays(R, origin[..., None, :])
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = origin[..., 0, :]
    bad = ~np.isfinite(T[..., :3, :]).all(axis=(-2, -1))
    T[bad, :3, :] = np.nan
    T[..., 3, 3] = 1.0
    return T


# --------------------------------------------------------------------------- calibration


def _hip_centres(subject: Subject, inter_asis_distance: float) -> dict[str, np.ndarray]:
    mean_leg = 0.5 * (subject.left.leg_length + subject.right.leg_length)
    return {side: hip_centre_in_pelvis(side=side, mean_leg_length=mean_leg,
                                       asis_trochanter_distance=subject.leg(side).trochanter_distance,
                                       inter_asis_distance=inter_asis_distance,
                                       marker_diameter=subject.marker_diameter)
            for side in SIDES}


def _legs(m: dict, subject: Subject, hips: dict, R_pelvis: np.ndarray) -> dict:
    """Joint centres and segment axes of both legs, every frame."""
    origin = 0.5 * (m["LASI"] + m["RASI"])
    out = {}
    for side in SIDES:
        p, leg = _P[side], subject.leg(side)
        hjc = origin + np.einsum("nij,j->ni", R_pelvis, hips[side])
        kjc = chord(m[p + "KNE"], hjc, m[p + "THI"], 0.5 * (leg.knee_width + subject.marker_diameter))
        ajc = chord(m[p + "ANK"], kjc, m[p + "TIB"], 0.5 * (leg.ankle_width + subject.marker_diameter))
        R_thigh = thigh_axes(hjc, kjc, m[p + "KNE"], m[p + "THI"], side=side)
        R_shank = shank_axes(kjc, ajc, m[p + "TIB"], side=side)
        torsion = leg.tibial_torsion if side == "right" else -leg.tibial_torsion
        out[side] = dict(hjc=hjc, kjc=kjc, ajc=ajc, thigh=R_thigh, shank=R_shank,
                         shank_untorsioned=rotate_about(R_shank, torsion, 2),
                         foot_uncorrected=foot_axes(ajc, m[p + "TOE"], R_shank))
    return out


def _check_standing(m: dict, legs: dict, *, max_travel: float, max_tilt: float, where: str) -> None:
    mid = 0.5 * (m["LASI"] + m["RASI"])
    seen = mid[np.isfinite(mid).all(axis=1)]
    if seen.shape[0] == 0:
        raise StaticTrialError(f"{where}: the ASIS markers are never both seen, so the pelvis cannot "
                               "be placed. Likely fix: record the static trial with every marker visible.")
    travel = float(np.linalg.norm(seen.max(axis=0) - seen.min(axis=0)))
    if travel > max_travel:
        raise StaticTrialError(
            f"{where}: the subject is not standing still: the pelvis moved {1000 * travel:.0f} mm during "
            f"the trial (at most {1000 * max_travel:.0f} mm expected). Likely fix: use the standing "
            "static trial for calibration, not a walking trial.")
    up = np.array([0.0, 0.0, 1.0])
    axes = {"pelvis": pelvis_axes(m["LASI"], m["RASI"], m["_rear"])[..., 2]}
    for side in SIDES:
        axes[f"{side} thigh"] = legs[side]["thigh"][..., 2]
        axes[f"{side} shank"] = legs[side]["shank"][..., 2]
    for name, z in axes.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(z, axis=0)
        tilt = float(np.degrees(np.arccos(np.clip(mean @ up / np.linalg.norm(mean), -1, 1))))
        if not np.isfinite(tilt) or tilt > np.degrees(max_tilt):
            raise StaticTrialError(
                f"{where}: the subject is not standing: the {name}'s long axis is {tilt:.0f} deg from "
                f"the lab vertical (at most {np.degrees(max_tilt):.0f} deg expected). Likely fix: record "
                "the static trial standing upright; check that the lab's Z axis points up.")


def _check_present(m: dict, min_fraction: float, where: str) -> None:
    low = []
    for label, arr in m.items():
        if label.startswith("_"):
            continue
        frac = float(np.isfinite(arr).all(axis=1).mean())
        if frac < min_fraction:
            low.append(f"{label} ({MARKERS[label]}; seen in {100 * frac:.0f}% of the frames)")
    if low:
        raise MissingMarkersError(
            f"{where}: markers {', '.join(low)} are missing in more than {100 * (1 - min_fraction):.0f}% "
            "of the static frames. Likely fix: record the static trial with every marker visible, or "
            "check the labels.")


def calibrate(static_markers, subject: Subject, *, max_travel: float = 0.1,
              max_tilt: float = np.radians(45.0), min_fraction: float = 0.5,
              where: str = "the static trial") -> CalibratedPlugInGait:
    """Calibrate Plug-in Gait on a static standing trial.

    Parameters
    ----------
    static_markers : mapping str -> array_like of shape (n_frames, 3), or MarkerTrajectories
        The static trial, lab metres (Z up), NaN = missing; needs the markers of :data:`MARKERS`
        (SACR or LPSI and RPSI). One frame is enough.
    subject : Subject
        Measurements (:func:`kinematics.plugingait.subject_from_c3d`, :func:`load_subject`).
    max_travel : float
        Metres: the pelvis (mid-ASIS) may move at most this much during the static trial.
    max_tilt : float
        Radians: the long axes of pelvis, thighs and shanks may lean at most this much from the
        lab vertical.
    min_fraction : float
        Each marker must be seen in at least this fraction of the static frames.
    where : str
        Named in messages (e.g. the file).

    Returns
    -------
    CalibratedPlugInGait

    Raises
    ------
    MissingMarkersError
        A marker is absent or seen in too few frames (each named with where it goes).
    StaticTrialError
        The subject is not standing still, or a foot is never seen.
    """
    if not isinstance(subject, Subject):
        raise MarkerlabError(f"`subject` must be a plugingait.Subject, got {type(subject).__name__}. "
                             "Likely fix: plugingait.subject_from_c3d(...) or plugingait.load_subject(path).")
    m, n = _marker_table(static_markers, where, static=True)
    _check_present(m, min_fraction, where)
    if subject.inter_asis_distance is not None:
        iad = subject.inter_asis_distance
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            iad = float(np.linalg.norm(np.nanmean(m["LASI"] - m["RASI"], axis=0)))
    hips = _hip_centres(subject, iad)
    legs = _legs(m, subject, hips, pelvis_axes(m["LASI"], m["RASI"], m["_rear"]))
    _check_standing(m, legs, max_travel=max_travel, max_tilt=max_tilt, where=where)
    offsets = {}
    for side in SIDES:
        leg, d = subject.leg(side), legs[side]
        R_heel = heel_foot_axes(m[_P[side] + "HEE"], m[_P[side] + "TOE"], d["shank"],
                                flat_foot=leg.flat_foot, sole_delta=leg.sole_delta)
        rel = np.swapaxes(d["foot_uncorrected"], -1, -2) @ R_heel
        ok = np.isfinite(rel).all(axis=(-2, -1))
        if not ok.any():
            raise StaticTrialError(f"{where}: the {side} foot (TOE, HEE, ankle centre) is never seen "
                                   "whole, so its static offsets cannot be measured.")
        a = angles_from_matrix(rel[ok], sequence="YXZ", convention="body").mean(axis=0)
        # Vicon's signs: StaticPlantFlex = -a1; StaticRotOff = -a2 (left), +a2 (right)
        offsets[side] = (float(-a[0]), float(-a[1] if side == "left" else a[1]))
    return CalibratedPlugInGait(subject, iad, MappingProxyType(hips), MappingProxyType(offsets))


# --------------------------------------------------------------------------- the calibrated model


@dataclass(frozen=True, eq=False)
class CalibratedPlugInGait:
    """Plug-in Gait calibrated on a static trial.

    Attributes
    ----------
    subject : Subject
        The measurements used.
    inter_asis_distance : float
        Metres (the subject's, or measured on the static trial).
    hip_centres : mapping side -> ndarray of shape (3,)
        Hip centres in the pelvis axes from mid-ASIS, metres.
    foot_offsets : mapping side -> (plantar_flexion, rotation)
        Vicon's StaticPlantFlex and StaticRotOff, radians, with Vicon's signs.
    """

    subject: Subject
    inter_asis_distance: float
    hip_centres: Mapping[str, np.ndarray]
    foot_offsets: Mapping[str, tuple[float, float]]

    @property
    def joints(self) -> Mapping[str, Joint]:
        """The joints (:data:`JOINTS`): segments, Y-X-Z sequence, angle names, Vicon's signs."""
        return JOINTS

    @property
    def name(self) -> str:
        """``"plugingait"``."""
        return NAME

    @property
    def segments(self) -> tuple[str, ...]:
        """Names of the segment poses :meth:`skeletal_poses` returns."""
        return SEGMENTS

    @property
    def landmarks(self) -> tuple[str, ...]:
        """Marker labels a trial needs (with LPSI and RPSI; SACR may replace them)."""
        return tuple(m for m in MARKERS if m not in ("SACR", "LHEE", "RHEE"))

    @property
    def angle_columns(self) -> list[str]:
        """Column names ``<joint>_<angle>``, in joint then angle order."""
        return [c for j in self.joints.values() for c in j.columns]

    def static_parameters(self) -> dict[str, float]:
        """The calibration under Vicon's PROCESSING names (lengths mm, angles radians)."""
        out = {"InterAsisDistance": 1000.0 * self.inter_asis_distance}
        for side in SIDES:
            p = _P[side]
            out[p + "AsisTrocanterDistance"] = 1000.0 * self.subject.leg(side).trochanter_distance
            out[p + "StaticPlantFlex"], out[p + "StaticRotOff"] = self.foot_offsets[side]
        return out

    def _reconstruct(self, markers, *, static: bool, where: str) -> tuple[dict, dict]:
        m, n = _marker_table(markers, where, static=static)
        R_pelvis = pelvis_axes(m["LASI"], m["RASI"], m["_rear"])
        legs = _legs(m, self.subject, self.hip_centres, R_pelvis)
        centres, poses = {}, {}
        poses["progression"] = _pose(progression_axes(m["LASI"], m["RASI"], m["_rear"], where=where)
                                     [None].repeat(n, axis=0), np.zeros((n, 3)))
        poses["pelvis"] = _pose(R_pelvis, 0.5 * (legs["left"]["hjc"] + legs["right"]["hjc"]))
        for side in SIDES:
            d, s, leg = legs[side], _S[side], self.subject.leg(side)
            if static:
                R_foot = heel_foot_axes(m[_P[side] + "HEE"], m[_P[side] + "TOE"], d["shank"],
                                        flat_foot=leg.flat_foot, sole_delta=leg.sole_delta)
            else:
                plantar, rotation = self.foot_offsets[side]
                R_foot = rotate_about(rotate_about(d["foot_uncorrected"], -plantar, 1),
                                      -rotation if side == "left" else rotation, 0)
            poses["thigh" + s] = _pose(d["thigh"], d["kjc"])
            poses["shank" + s] = _pose(d["shank"], d["ajc"])
            poses["shank_untorsioned" + s] = _pose(d["shank_untorsioned"], d["ajc"])
            poses["foot" + s] = _pose(R_foot, d["ajc"])
            for key in ("hjc", "kjc", "ajc"):
                v = d[key].copy()
                v[~np.isfinite(v).all(axis=1)] = np.nan
                centres[key + s] = v
        return {k: poses[k] for k in SEGMENTS}, centres

    def skeletal_poses(self, markers, *, static: bool = False, where: str = "the trial") -> dict[str, np.ndarray]:
        """Segment frames in every frame of a trial.

        Parameters
        ----------
        markers : mapping str -> array_like of shape (n_frames, 3), or MarkerTrajectories
            Lab metres (Z up), NaN = missing.
        static : bool
            Vicon's static model: the foot from the heel marker in every frame (the frame whose
            mean offsets the calibration measures) instead of the toe-ankle line and the offsets.
        where : str
            Named in messages.

        Returns
        -------
        dict str -> ndarray of shape (n_frames, 4, 4)
            ``T_lab_seg`` of each of :data:`SEGMENTS` (Plug-in Gait axes); NaN (12 upper entries)
            in frames where a marker it needs is missing.

        Raises
        ------
        MissingMarkersError
            A marker is absent from the trial (named).
        """
        return self._reconstruct(markers, static=static, where=where)[0]

    def joint_centres(self, markers, *, where: str = "the trial") -> dict[str, np.ndarray]:
        """Hip, knee and ankle centres (``hjc_l``, ``kjc_l``, ``ajc_l``, ...), lab metres, (n_frames, 3)."""
        return self._reconstruct(markers, static=False, where=where)[1]

    def joint_angles(self, poses: Mapping[str, np.ndarray], *, degrees: bool = False) -> dict[str, np.ndarray]:
        """Plug-in Gait angles per joint, (n_frames, 3), in the order of each joint's ``angles``.

        Parameters
        ----------
        poses : mapping str -> array_like of shape (n_frames, 4, 4)
            From :meth:`skeletal_poses`.
        degrees : bool

        Returns
        -------
        dict str -> ndarray of shape (n_frames, 3)
            ``sign * raw + offset`` of the body Y-X-Z angles; NaN where a pose is missing.
        """
        out = {}
        for name, j in self.joints.items():
            prox, dist = _need(poses, j.proximal, name), _need(poses, j.distal, name)
            raw = _joints.joint_angles(prox, dist, sequence=j.sequence, convention=j.convention,
                                       degrees=degrees)
            off = np.asarray(j.offsets) if degrees else np.radians(j.offsets)
            out[name] = raw * np.asarray(j.signs) + off
        return out

    def angle_table(self, poses, *, degrees: bool = True) -> dict[str, np.ndarray]:
        """Angles as columns ``<joint>_<angle>`` -> (n_frames,), degrees by default."""
        angles = self.joint_angles(poses, degrees=degrees)
        return {col: angles[j.name][:, k] for j in self.joints.values() for k, col in enumerate(j.columns)}

    def vicon_angles(self, poses) -> dict[str, np.ndarray]:
        """The angles under Vicon's names (``LHipAngles`` ...), (n_frames, 3) X, Y, Z, degrees."""
        table = self.angle_table(poses, degrees=True)
        return {label: np.stack([table[f"{joint}_{a}"] for a in order], axis=1)
                for joint, (label, order) in VICON_ANGLES.items()}

    def joint_translations(self, poses) -> dict[str, np.ndarray]:
        """Distal origin in the proximal frame per joint, metres, (n_frames, 3)."""
        return {name: _joints.joint_translations(_need(poses, j.proximal, name), _need(poses, j.distal, name))
                for name, j in self.joints.items()}

    def save(self, path) -> Path:
        """Write the calibration (subject, inter-ASIS distance, hip centres, foot offsets) as TOML, atomically."""
        import tomli_w

        doc = {"calibration": {"format": _FORMAT, "model": NAME},
               "subject": self.subject.to_dict(),
               "pelvis": {"inter_asis_distance": self.inter_asis_distance,
                          **{f"hip_centre_{side}": self.hip_centres[side].tolist() for side in SIDES}},
               "foot_offsets": {side: {"plantar_flexion": self.foot_offsets[side][0],
                                       "rotation": self.foot_offsets[side][1]} for side in SIDES}}
        path = Path(path)
        atomic_write_text(path, tomli_w.dumps(doc))
        return path

    @classmethod
    def load(cls, path) -> CalibratedPlugInGait:
        """Read a file written by :meth:`save`."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ModelError(f"Cannot read calibration file {path}: {exc.strerror}.") from None
        except tomllib.TOMLDecodeError as exc:
            raise ModelError(f"{path} is not valid TOML: {exc}.") from None
        head = data.get("calibration", {})
        if head.get("model") != NAME or head.get("format") != _FORMAT:
            raise ModelError(f"{path} is not a Plug-in Gait calibration (format {_FORMAT}); its header is "
                             f"{head!r}. Likely fix: recalibrate on the static trial.")
        try:
            pelvis = data["pelvis"]
            hips = {side: check_shape(pelvis[f"hip_centre_{side}"], "(3,)", f"hip_centre_{side}")
                    for side in SIDES}
            offsets = {side: (float(data["foot_offsets"][side]["plantar_flexion"]),
                              float(data["foot_offsets"][side]["rotation"])) for side in SIDES}
            return cls(Subject.from_dict(data["subject"]), float(pelvis["inter_asis_distance"]),
                       MappingProxyType(hips), MappingProxyType(offsets))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{path}: invalid Plug-in Gait calibration ({exc!r}). Likely fix: recalibrate "
                             "on the static trial.") from None


def _need(poses: Mapping, segment: str, joint: str) -> np.ndarray:
    if segment not in poses:
        raise MissingMarkersError(f"Joint {joint!r} needs the pose of segment {segment!r}, which `poses` "
                                  f"lacks (it has {', '.join(poses) or 'none'}).")
    return check_shape(poses[segment], "(..., 4, 4)", f"poses[{segment!r}]")
