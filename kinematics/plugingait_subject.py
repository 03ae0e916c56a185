"""Plug-in Gait subject measurements: from a C3D file's PROCESSING group or a TOML subject file.

The Plug-in Gait model (Davis et al. 1991; Kadaba et al. 1990; Vicon's Plug-in Gait reference
guide) scales its joint centres with a few anthropometric measurements taken on the subject:

================================  ==============================================================
measurement                       meaning
================================  ==============================================================
leg length (left, right)          ASIS to medial malleolus, through the knee, standing (required)
knee width (left, right)          distance between the femoral epicondyles (required)
ankle width (left, right)         distance between the malleoli (required)
marker diameter                   of the reflective markers (Vicon's default: 14 mm)
flat foot (left, right)           the foot is flat on the floor in the static trial: the heel
                                  marker is taken at the toe marker's height (plus sole delta)
inter-ASIS distance               optional; measured from the static trial when absent
ASIS-trochanter distance          optional; 0.1288 leg length - 48.56 mm when absent
tibial torsion (left, right)      optional, 0: ankle flexion axis externally rotated from the
                                  knee flexion axis (positive)
sole delta (left, right)          optional, 0: heel sole minus toe sole thickness (flat foot)
mass, height                      not used by the kinematics; kept for reports
================================  ==============================================================

Inside markerlab every value is SI (metres, radians, kilograms). Vicon stores them in the
PROCESSING group of every C3D file it writes (lengths in millimetres, angles in radians, zero
meaning "not entered"); a subject file (``kinematics/models/plugingait_subject.toml``) gives
them in millimetres and degrees, the units clinicians measure in, with the unit in each key.
A required measurement that is missing, zero or implausible (e.g. given in metres) is an error
that names it and says what it is.

References
----------
Davis RB, Ounpuu S, Tyburski D, Gage JR (1991). A gait analysis data collection and reduction
technique. Hum Mov Sci 10:575-587.
Kadaba MP, Ramakrishnan HK, Wootten ME (1990). Measurement of lower extremity kinematics during
level walking. J Orthop Res 8:383-392.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinematics.validation import MarkerlabError

__all__ = [
    "EXAMPLE_SUBJECT",
    "LegMeasurements",
    "MissingMeasurementError",
    "Subject",
    "SubjectFileError",
    "load_subject",
    "subject_from_c3d",
]

EXAMPLE_SUBJECT = Path(__file__).resolve().parent / "models" / "plugingait_subject.toml"

# name in messages -> (what it is, plausible range in mm)
_DESCRIPTION = {
    "leg_length": ("leg length: ASIS to medial malleolus, through the knee", (300.0, 1500.0)),
    "knee_width": ("knee width: distance between the femoral epicondyles", (40.0, 250.0)),
    "ankle_width": ("ankle width: distance between the malleoli", (25.0, 200.0)),
    "marker_diameter": ("diameter of the reflective markers", (3.0, 50.0)),
    "inter_asis_distance": ("distance between the two ASIS", (100.0, 500.0)),
    "asis_trochanter_distance": ("ASIS to greater trochanter, antero-posterior", (10.0, 200.0)),
}
_VICON_SIDE = {"left": "L", "right": "R"}


class SubjectFileError(MarkerlabError):
    """A Plug-in Gait subject file (or measurement value) is invalid."""


class MissingMeasurementError(MarkerlabError):
    """A required Plug-in Gait subject measurement is missing."""


@dataclass(frozen=True)
class LegMeasurements:
    """One leg's measurements, SI units.

    Attributes
    ----------
    leg_length : float
        ASIS to medial malleolus, metres.
    knee_width : float
        Femoral epicondyles, metres.
    ankle_width : float
        Malleoli, metres.
    flat_foot : bool
        The sole is flat on the floor in the static trial (the heel marker is taken at the toe
        marker's height plus `sole_delta`).
    asis_trochanter_distance : float or None
        Metres; None = the regression ``0.1288 leg_length - 48.56 mm`` (Davis et al. 1991).
    tibial_torsion : float
        Radians; positive = ankle flexion axis externally rotated from the knee flexion axis.
    sole_delta : float
        Heel minus toe sole thickness, metres (used with `flat_foot`).
    """

    leg_length: float
    knee_width: float
    ankle_width: float
    flat_foot: bool = False
    asis_trochanter_distance: float | None = None
    tibial_torsion: float = 0.0
    sole_delta: float = 0.0

    def __post_init__(self) -> None:
        for name in ("leg_length", "knee_width", "ankle_width"):
            _check_plausible(name, getattr(self, name), "LegMeasurements")
        if self.asis_trochanter_distance is not None:
            _check_plausible("asis_trochanter_distance", self.asis_trochanter_distance,
                             "LegMeasurements")
        for name in ("tibial_torsion", "sole_delta"):
            if not math.isfinite(getattr(self, name)):
                raise SubjectFileError(f"LegMeasurements.{name} must be finite, got {getattr(self, name)!r}.")
        object.__setattr__(self, "flat_foot", bool(self.flat_foot))

    @property
    def trochanter_distance(self) -> float:
        """ASIS-trochanter distance used by the hip regression, metres."""
        if self.asis_trochanter_distance is not None:
            return self.asis_trochanter_distance
        return 0.1288 * self.leg_length - 0.04856


@dataclass(frozen=True)
class Subject:
    """A subject's Plug-in Gait measurements, SI units.

    Attributes
    ----------
    left, right : LegMeasurements
    marker_diameter : float
        Metres (Vicon's default is 0.014).
    inter_asis_distance : float or None
        Metres; None = measured from the static trial (mean LASI-RASI distance).
    mass : float or None
        Kilograms (not used by the kinematics).
    height : float or None
        Metres (not used by the kinematics).
    source : str
        Where the measurements came from, for messages.
    """

    left: LegMeasurements
    right: LegMeasurements
    marker_diameter: float = 0.014
    inter_asis_distance: float | None = None
    mass: float | None = None
    height: float | None = None
    source: str = "<subject>"

    def __post_init__(self) -> None:
        for side in ("left", "right"):
            if not isinstance(getattr(self, side), LegMeasurements):
                raise SubjectFileError(f"{self.source}: Subject.{side} must be LegMeasurements, got "
                                       f"{type(getattr(self, side)).__name__}.")
        _check_plausible("marker_diameter", self.marker_diameter, self.source)
        if self.inter_asis_distance is not None:
            _check_plausible("inter_asis_distance", self.inter_asis_distance, self.source)

    def leg(self, side: str) -> LegMeasurements:
        """The measurements of side ``"left"`` or ``"right"``."""
        if side not in ("left", "right"):
            raise MarkerlabError(f"side must be 'left' or 'right', got {side!r}.")
        return self.left if side == "left" else self.right

    def to_dict(self) -> dict:
        """The measurements as plain values (SI; None left out), e.g. to embed in a calibration file."""
        def leg(m: LegMeasurements) -> dict:
            d = {"leg_length": m.leg_length, "knee_width": m.knee_width, "ankle_width": m.ankle_width,
                 "flat_foot": m.flat_foot, "tibial_torsion": m.tibial_torsion, "sole_delta": m.sole_delta}
            if m.asis_trochanter_distance is not None:
                d["asis_trochanter_distance"] = m.asis_trochanter_distance
            return d

        out = {"marker_diameter": self.marker_diameter, "left": leg(self.left), "right": leg(self.right),
               "source": self.source}
        for key in ("inter_asis_distance", "mass", "height"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out

    @classmethod
    def from_dict(cls, data: Mapping) -> Subject:
        """Inverse of :meth:`to_dict`."""
        try:
            legs = {s: LegMeasurements(**dict(data[s])) for s in ("left", "right")}
            rest = {k: data[k] for k in ("marker_diameter", "inter_asis_distance", "mass", "height", "source")
                    if k in data}
            return cls(legs["left"], legs["right"], **rest)
        except (KeyError, TypeError) as exc:
            raise SubjectFileError(f"Invalid subject measurements {dict(data)!r}: {exc}.") from None


def _check_plausible(name: str, value, where: str) -> None:
    what, (lo, hi) = _DESCRIPTION[name]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SubjectFileError(f"{where}: {name} ({what}) must be a number in metres, got {value!r}.")
    mm = 1000.0 * value
    if not lo <= mm <= hi:
        raise SubjectFileError(
            f"{where}: {name} ({what}) = {mm:g} mm is not plausible (expected {lo:g} to {hi:g} mm). "
            "Likely fix: check the unit (markerlab works in metres inside; C3D PROCESSING values and "
            "subject files are in millimetres).")


# --------------------------------------------------------------------------- C3D PROCESSING


def _processing_value(group: Mapping, name: str) -> float | None:
    """A PROCESSING parameter as a float; None when absent or 0 (Vicon's "not entered")."""
    if name not in group:
        return None
    item = group[name]
    value = item["value"] if isinstance(item, Mapping) else item
    arr = np.ravel(np.asarray(value, dtype=float))
    if arr.size == 0 or not np.isfinite(arr[0]) or arr[0] == 0.0:
        return None
    return float(arr[0])


def subject_from_c3d(processing: Mapping, *, marker_diameter: float = 0.014,
                     flat_foot: bool | tuple[bool, bool] = False, source: str = "the C3D file") -> Subject:
    """Subject measurements from a Vicon C3D file's PROCESSING group.

    Parameters
    ----------
    processing : mapping
        The PROCESSING parameter group, as read (``traj.c3d_extras.parameters["PROCESSING"]``:
        name -> ``{"value": array, ...}``) or name -> number. Vicon's names: ``LLegLength``,
        ``RKneeWidth``, ``LAnkleWidth``, ``InterAsisDistance``, ``LAsisTrocanterDistance``,
        ``LTibialTorsion`` (radians), ``LSoleDelta``, ``Bodymass`` (kg), ``Height`` (mm); lengths
        in millimetres. A value of 0 means "not entered".
    marker_diameter : float
        Metres. The C3D file does not store it; Vicon's default is 14 mm.
    flat_foot : bool or (bool, bool)
        The flat-foot option (both feet, or (left, right)); not stored in the C3D file either.
    source : str
        Named in messages, e.g. the file path.

    Returns
    -------
    Subject
        SI units.

    Raises
    ------
    MissingMeasurementError
        A required measurement (leg length, knee width, ankle width of either side) is absent or
        0; the message lists every one with its meaning.
    SubjectFileError
        A value is not plausible (e.g. not in millimetres).
    """
    if not isinstance(processing, Mapping):
        raise SubjectFileError(f"{source}: expected the PROCESSING parameter group (a mapping), "
                               f"got {type(processing).__name__}.")
    flat = (flat_foot, flat_foot) if isinstance(flat_foot, bool) else tuple(flat_foot)
    if len(flat) != 2 or not all(isinstance(f, bool) for f in flat):
        raise SubjectFileError(f"flat_foot must be true/false or a (left, right) pair of them, got {flat_foot!r}.")
    missing, legs = [], {}
    for side, ff in zip(("left", "right"), flat):
        p = _VICON_SIDE[side]
        req = {}
        for key, vicon in (("leg_length", "LegLength"), ("knee_width", "KneeWidth"),
                           ("ankle_width", "AnkleWidth")):
            value = _processing_value(processing, p + vicon)
            if value is None:
                missing.append(f"{p}{vicon} ({side} {_DESCRIPTION[key][0]}, mm)")
            req[key] = None if value is None else value / 1000.0
        if any(v is None for v in req.values()):
            continue
        troch = _processing_value(processing, p + "AsisTrocanterDistance")
        legs[side] = LegMeasurements(
            **req, flat_foot=bool(ff),
            asis_trochanter_distance=None if troch is None else troch / 1000.0,
            tibial_torsion=_processing_value(processing, p + "TibialTorsion") or 0.0,
            sole_delta=(_processing_value(processing, p + "SoleDelta") or 0.0) / 1000.0)
    if missing:
        raise MissingMeasurementError(
            f"{source}: the PROCESSING group lacks (or has 0 for) {', '.join(missing)}, which Plug-in "
            "Gait needs. Likely fix: enter them in the Vicon subject (VSK) and reprocess, or give the "
            f"measurements in a subject file (see {EXAMPLE_SUBJECT.name}).")
    iad = _processing_value(processing, "InterAsisDistance")
    height = _processing_value(processing, "Height")
    return Subject(legs["left"], legs["right"], marker_diameter=marker_diameter,
                   inter_asis_distance=None if iad is None else iad / 1000.0,
                   mass=_processing_value(processing, "Bodymass"),
                   height=None if height is None else height / 1000.0, source=source)


# --------------------------------------------------------------------------- TOML subject file

_LEG_KEYS = {  # key -> (required, kind, scale to SI)
    "leg_length_mm": (True, "length", 1e-3),
    "knee_width_mm": (True, "length", 1e-3),
    "ankle_width_mm": (True, "length", 1e-3),
    "flat_foot": (False, "bool", None),
    "asis_trochanter_distance_mm": (False, "length", 1e-3),
    "tibial_torsion_deg": (False, "number", math.pi / 180.0),
    "sole_delta_mm": (False, "number", 1e-3),
}
_SUBJECT_KEYS = {
    "marker_diameter_mm": (True, "length", 1e-3),
    "inter_asis_distance_mm": (False, "length", 1e-3),
    "mass_kg": (False, "length", 1.0),
    "height_mm": (False, "length", 1e-3),
    "name": (False, "str", None),
}


def _read_table(table, keys: dict, where: str, path: Path, missing: list) -> dict:
    if not isinstance(table, dict):
        raise SubjectFileError(f"{path}: [{where}] must be a table of key = value lines, got {table!r}.")
    for key in table:
        if key not in keys:
            raise SubjectFileError(f"{path}: [{where}] has unknown key {key!r}. Likely fix: check the "
                                   f"spelling; allowed keys are {', '.join(keys)}.")
    out = {}
    for key, (required, kind, scale) in keys.items():
        if key not in table:
            if required:
                name = key.rsplit("_", 1)[0]
                missing.append(f"[{where}] {key} ({_DESCRIPTION[name][0]})")
            continue
        value = table[key]
        if kind == "bool":
            if not isinstance(value, bool):
                raise SubjectFileError(f"{path}: [{where}] {key} must be true or false, got {value!r}.")
            out[key] = value
        elif kind == "str":
            if not isinstance(value, str):
                raise SubjectFileError(f"{path}: [{where}] {key} must be a string, got {value!r}.")
            out[key] = value
        else:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise SubjectFileError(f"{path}: [{where}] {key} must be a number, got {value!r}.")
            if kind == "length" and value <= 0:
                raise SubjectFileError(f"{path}: [{where}] {key} must be > 0, got {value!r}. Likely fix: "
                                       "leave an optional measurement out instead of writing 0.")
            out[key] = float(value) * scale
    return out


def load_subject(path) -> Subject:
    """Read a Plug-in Gait subject file (TOML, millimetres and degrees).

    The file has a ``[subject]`` table (``marker_diameter_mm``; optional ``inter_asis_distance_mm``,
    ``mass_kg``, ``height_mm``, ``name``) and ``[left]`` / ``[right]`` tables (``leg_length_mm``,
    ``knee_width_mm``, ``ankle_width_mm``; optional ``flat_foot``, ``asis_trochanter_distance_mm``,
    ``tibial_torsion_deg``, ``sole_delta_mm``). ``kinematics/models/plugingait_subject.toml`` is a
    commented example.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Subject
        SI units.

    Raises
    ------
    MissingMeasurementError
        Required measurements are missing (all listed, each with its meaning).
    SubjectFileError
        Unreadable file, invalid TOML, unknown keys, wrong types or implausible values.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SubjectFileError(f"Cannot read subject file {path}: {exc.strerror}. Likely fix: check the "
                               f"path; {EXAMPLE_SUBJECT} is an example to copy.") from None
    except tomllib.TOMLDecodeError as exc:
        raise SubjectFileError(f"{path} is not valid TOML: {exc}.") from None
    for key in data:
        if key not in ("subject", "left", "right"):
            raise SubjectFileError(f"{path}: unknown table or key {key!r}; expected [subject], [left] "
                                   "and [right].")
    missing: list[str] = []
    head = _read_table(data.get("subject", {}), _SUBJECT_KEYS, "subject", path, missing)
    legs = {side: _read_table(data.get(side, {}), _LEG_KEYS, side, path, missing) for side in ("left", "right")}
    if missing:
        raise MissingMeasurementError(
            f"{path}: missing {'; '.join(missing)}. Likely fix: measure them on the subject and add them "
            f"(millimetres; see {EXAMPLE_SUBJECT.name}).")
    where = str(path)
    built = {}
    for side, d in legs.items():
        try:
            built[side] = LegMeasurements(
                leg_length=d["leg_length_mm"], knee_width=d["knee_width_mm"],
                ankle_width=d["ankle_width_mm"], flat_foot=d.get("flat_foot", False),
                asis_trochanter_distance=d.get("asis_trochanter_distance_mm"),
                tibial_torsion=d.get("tibial_torsion_deg", 0.0), sole_delta=d.get("sole_delta_mm", 0.0))
        except SubjectFileError as exc:
            raise SubjectFileError(f"{path}: [{side}] {str(exc).split(': ', 1)[1]}") from None
    return Subject(built["left"], built["right"], marker_diameter=head["marker_diameter_mm"],
                   inter_asis_distance=head.get("inter_asis_distance_mm"), mass=head.get("mass_kg"),
                   height=head.get("height_mm"), source=where)
