"""The models markerlab ships, and the one place a model is chosen, calibrated and read back.

Users name a model the same way on the command line (``markerlab kinematics --model``) and in
``session.toml`` (``[model] file``):

* ``"default"`` (or nothing): markerlab's lower-limb model, ``kinematics/models/lower_limb.toml``
  (ISB frames, CAST clusters; :mod:`kinematics.model`, ``docs/markers.md``);
* ``"plugingait"``: Vicon Plug-in Gait's lower body computed from the raw markers and the
  subject's measurements (:mod:`kinematics.plugingait`, ``docs/plugingait.md``);
* anything else: the path of a model TOML file (schema in :mod:`kinematics.model`).

:func:`choose_model` turns the name into a :class:`ModelChoice`;
:meth:`ModelChoice.calibrate` calibrates it on a static trial (CAST offsets for a model file,
hip centres and foot offsets for Plug-in Gait); :func:`load_calibration` reads a saved
calibration back, whichever model wrote it (Plug-in Gait's files say
``[calibration] model = "plugingait"``). :func:`plugingait_subject` gathers Plug-in Gait's
measurements from a subject file or a C3D file's PROCESSING group.

When the static trial lacks (by label) half or more of the markers the model needs, it was
recorded with another marker set, and :meth:`ModelChoice.calibrate` says so instead of asking for
the missing markers: the message lists the labels the file has and, when they hold at least half
of another shipped model's distinctive markers (Plug-in Gait's thigh and tibia wands, knee and
ankle markers; the lower-limb model's epicondyles, malleoli, metatarsals and cluster plates),
names that model and how to choose it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from kinematics import plugingait
from kinematics.model import (
    DEFAULT_MODEL,
    CalibratedModel,
    MissingMarkersError,
    Model,
    ModelError,
    load_model,
)
from kinematics.plugingait import (
    CalibratedPlugInGait,
    MissingMeasurementError,
    Subject,
    SubjectFileError,
)
from kinematics.schema import read_toml
from kinematics.validation import MarkerlabError

__all__ = [
    "SHIPPED_MODELS",
    "ForeignMarkerSetError",
    "ModelChoice",
    "choose_model",
    "load_calibration",
    "plugingait_subject",
]

#: The models that ship with markerlab, by the name users give them.
SHIPPED_MODELS = MappingProxyType({
    "default": "markerlab's lower-limb model (ISB frames, landmark tags and cluster plates; "
               "kinematics/models/lower_limb.toml, docs/markers.md)",
    "plugingait": "Vicon Plug-in Gait lower body (Conventional Gait Model) from the raw markers and "
                  "the subject's measurements (docs/plugingait.md)",
})

# Each shipped model's marker set, and how a message tells the user to choose the model.
_MARKER_SETS = {
    "default": ("markerlab's lower-limb marker set",
                'leave out --model (or give --model default; in session.toml [model] file = "default"); '
                "see docs/markers.md"),
    "plugingait": ("Vicon Plug-in Gait's marker set",
                   'use --model plugingait (in session.toml [model] file = "plugingait"); see '
                   "docs/plugingait.md"),
}
_LABELS_SHOWN = 40


class ForeignMarkerSetError(MissingMarkersError):
    """The static trial was recorded with another marker set than the chosen model's."""


@dataclass(frozen=True)
class ModelChoice:
    """A model to calibrate: a model TOML file (the default one or a user's) or Plug-in Gait.

    Attributes
    ----------
    spec : str
        ``"default"``, ``"plugingait"``, or the model file's path as given.
    path : Path or None
        The model TOML file (:data:`kinematics.model.DEFAULT_MODEL` for ``"default"``); None for
        Plug-in Gait, which is code, not a file.
    """

    spec: str
    path: Path | None

    @property
    def is_plugingait(self) -> bool:
        """True for Plug-in Gait, which needs the subject's measurements to calibrate."""
        return self.spec == plugingait.NAME

    @property
    def is_shipped(self) -> bool:
        """True for the models that ship with markerlab (:data:`SHIPPED_MODELS`)."""
        return self.spec in SHIPPED_MODELS

    def model(self) -> Model:
        """The model definition read from its TOML file (not for Plug-in Gait).

        Raises
        ------
        ModelError
            Plug-in Gait (no file), or an unreadable or invalid model file.
        """
        if self.path is None:
            raise ModelError("Plug-in Gait is not defined by a model file; use ModelChoice.calibrate.")
        return load_model(self.path)

    @property
    def name(self) -> str:
        """The model's name (``"lower_limb"``, ``"plugingait"``, or the model file's name key)."""
        return plugingait.NAME if self.path is None else self.model().name

    def markers(self) -> tuple[str, ...]:
        """Marker labels a static trial must hold: landmarks, then cluster markers.

        For Plug-in Gait: :data:`kinematics.plugingait.MARKERS` with LPSI and RPSI (SACR may
        replace them).
        """
        if self.path is None:
            return tuple(m for m in plugingait.MARKERS if m != "SACR")
        model = self.model()
        return tuple(dict.fromkeys(model.landmarks + model.cluster_markers))

    def describe(self) -> str:
        """The model as messages name it."""
        if self.path is None:
            return "the Plug-in Gait model"
        if self.spec == "default":
            return f"markerlab's lower-limb model ({self.path})"
        return f"model file {self.path}"

    def calibrate(self, static_markers, *, subject: Subject | None = None,
                  where: str = "the static trial") -> CalibratedModel | CalibratedPlugInGait:
        """Calibrate the model on a static trial.

        Parameters
        ----------
        static_markers : mapping str -> array_like of shape (n_frames, 3), or MarkerTrajectories
            The static (standing) trial, lab metres (Z up), NaN = missing.
        subject : Subject, optional
            Plug-in Gait's measurements (:func:`plugingait_subject`); required for Plug-in Gait,
            not accepted for a model file.
        where : str
            The trial, as messages name it (e.g. ``"static file walk.c3d"``).

        Returns
        -------
        CalibratedModel or CalibratedPlugInGait
            Both have ``name``, ``joints``, ``angle_columns``, ``skeletal_poses(markers)``,
            ``angle_table(poses)``, ``joint_translations(poses)`` and ``save(path)``.

        Raises
        ------
        ForeignMarkerSetError
            The trial was recorded with another marker set (its labels listed, the fitting
            model named).
        MissingMarkersError
            The trial lacks markers the model needs, or they are missing in most frames.
        MissingMeasurementError
            Plug-in Gait without a subject.
        StaticTrialError
            Plug-in Gait: the subject is not standing still (:func:`kinematics.plugingait.calibrate`).
        """
        markers = static_markers.as_dict() if callable(getattr(static_markers, "as_dict", None)) \
            else static_markers
        if self.is_plugingait:
            if subject is None:
                raise MissingMeasurementError(
                    f"The Plug-in Gait model needs the subject's measurements to calibrate on {where} "
                    "(leg lengths, knee and ankle widths, marker diameter). Likely fix: a subject file "
                    f'(--subject FILE; in session.toml [model] subject = "FILE"; example: '
                    f"{plugingait.EXAMPLE_SUBJECT}), or a Vicon C3D static trial whose PROCESSING "
                    "group holds them.")
            try:
                return plugingait.calibrate(markers, subject, where=where)
            except MissingMarkersError as exc:
                raise self._foreign(markers, where) or exc from None
        if subject is not None:
            raise MarkerlabError(f"Subject measurements are used by the Plug-in Gait model only, not by "
                                 f"{self.describe()}. Likely fix: leave out the subject, or choose "
                                 "the Plug-in Gait model (--model plugingait).")
        try:
            return self.model().calibrate(markers)
        except MissingMarkersError as exc:
            raise self._foreign(markers, where) or MissingMarkersError(f"{where}: {exc}") from None

    def _foreign(self, markers: Mapping, where: str) -> ForeignMarkerSetError | None:
        """The error for a static trial of another marker set, or None when it is not one."""
        labels = list(markers)
        have = set(labels)
        needed = self.markers()
        if self.is_plugingait and "SACR" in have:
            needed = tuple(m for m in needed if m not in ("LPSI", "RPSI")) + ("SACR",)
        absent = [m for m in needed if m not in have]
        if not absent:
            return None
        if len(absent) < len(needed) / 2:
            return None
        other = next((name for name in SHIPPED_MODELS if name != self.spec and _looks_like(name, have)),
                     None)
        present = [m for m in needed if m in have]
        shown = ", ".join(labels[:_LABELS_SHOWN]) + (f", ... ({len(labels)} labels in all)"
                                                     if len(labels) > _LABELS_SHOWN else "")
        text = (f"{where} was recorded with another marker set than {self.describe()} expects: it has "
                f"{len(present)} of the model's {len(needed)} markers"
                + (f" ({', '.join(present)})" if present else "")
                + f" and lacks {', '.join(absent)}. The file's labels: {shown or 'none'}.")
        if other is not None:
            marker_set, how = _MARKER_SETS[other]
            sample = [m for m in _distinctive(other) if m in have][:6]
            text += f" They are {marker_set} ({', '.join(sample)}, ...). Likely fix: {how}."
        else:
            text += (" Likely fix: a model file for this marker set (--model FILE; the schema is in "
                     "kinematics/model.py, the conventions in docs/conventions.md), or the markers "
                     "relabelled with the model's names.")
        return ForeignMarkerSetError(text)


def _distinctive(name: str) -> tuple[str, ...]:
    """Markers of shipped model `name` that the other shipped models do not use."""
    mine = choose_model(name).markers()
    others = {m for other in SHIPPED_MODELS if other != name for m in choose_model(other).markers()}
    if name == "plugingait":
        others |= {"SACR"}
    return tuple(m for m in mine if m not in others)


def _looks_like(name: str, labels: set[str]) -> bool:
    """The labels hold at least half of shipped model `name`'s distinctive markers."""
    marks = _distinctive(name)
    return bool(marks) and sum(m in labels for m in marks) >= len(marks) / 2


def choose_model(spec: str | Path | None = None) -> ModelChoice:
    """The model named by `spec`.

    Parameters
    ----------
    spec : str or Path, optional
        ``None`` or ``"default"``: markerlab's lower-limb model; ``"plugingait"``: Plug-in
        Gait; anything else: the path of a model TOML file.

    Returns
    -------
    ModelChoice

    Raises
    ------
    ModelError
        `spec` is neither a shipped model's name nor an existing file.
    """
    if spec is None or (isinstance(spec, str) and spec == "default"):
        return ModelChoice("default", DEFAULT_MODEL)
    if isinstance(spec, str) and spec == plugingait.NAME:
        return ModelChoice(plugingait.NAME, None)
    path = Path(spec)
    if not path.is_file():
        shipped = ", ".join(f"{name!r}" for name in SHIPPED_MODELS)
        what = "is a folder, not a model file" if path.is_dir() else "is no model file (it does not exist)"
        raise ModelError(f"{path} {what}. Likely fix: the path of a model TOML file, or one of the "
                         f"models markerlab ships: {shipped}.")
    return ModelChoice(str(spec), path)


def load_calibration(path) -> CalibratedModel | CalibratedPlugInGait:
    """Read a model calibration written by ``save`` of either calibrated model.

    Parameters
    ----------
    path : str or Path
        A ``model_calibration.toml``: ``[calibration] model = "plugingait"`` is read by
        :meth:`kinematics.plugingait.CalibratedPlugInGait.load`, any other by
        :meth:`kinematics.model.CalibratedModel.load`.

    Returns
    -------
    CalibratedModel or CalibratedPlugInGait

    Raises
    ------
    ModelError
        Unreadable or invalid file.
    """
    data = read_toml(path, what="model calibration file", error=ModelError,
                     fix="recalibrate the model on the static trial.")
    head = data.get("calibration")
    if isinstance(head, Mapping) and head.get("model") == plugingait.NAME:
        return CalibratedPlugInGait.load(path)
    return CalibratedModel.load(path)


def plugingait_subject(*, subject_file=None, processing: Mapping | None = None,
                       marker_diameter: float | None = None, flat_foot: bool | Sequence[bool] | None = None,
                       source: str = "the static trial") -> Subject:
    """Plug-in Gait's subject measurements: from a subject file, else a C3D PROCESSING group.

    Parameters
    ----------
    subject_file : str or Path, optional
        A TOML subject file (:func:`kinematics.plugingait.load_subject`); it gives the marker
        diameter and the flat-foot option itself.
    processing : mapping, optional
        A Vicon C3D file's PROCESSING parameter group (:func:`kinematics.plugingait.subject_from_c3d`),
        used when no subject file is given.
    marker_diameter : float, optional
        Metres; with `processing` only (C3D files do not store it). None: Vicon's default, 14 mm.
    flat_foot : bool or (bool, bool), optional
        The flat-foot option (both feet, or left and right); with `processing` only. None: off.
    source : str
        The file holding `processing`, for messages.

    Returns
    -------
    Subject
        SI units.

    Raises
    ------
    MissingMeasurementError
        No subject file and no PROCESSING group, or measurements missing from either (each named
        with what it is).
    SubjectFileError
        An invalid subject file or value, or a marker diameter or flat-foot option given besides a
        subject file (which holds its own).
    """
    if subject_file is not None:
        given = [what for what, value in (("a marker diameter (--marker-diameter)", marker_diameter),
                                          ("the flat-foot option (--flat-foot)", flat_foot)) if value is not None]
        if given:
            raise SubjectFileError(
                f"{' and '.join(given)} given besides the subject file {subject_file}, which holds its "
                "own (marker_diameter_mm in [subject], flat_foot in [left] and [right]). Likely fix: "
                "write them in the subject file.")
        return plugingait.load_subject(subject_file)
    if not processing:
        raise MissingMeasurementError(
            f"{source} carries no Plug-in Gait subject measurements (no C3D PROCESSING group), and no "
            "subject file was given. The model needs each leg's length, knee width and ankle width, "
            f'and the marker diameter. Likely fix: a subject file (--subject FILE; in session.toml [model] '
            f'subject = "FILE"); copy {plugingait.EXAMPLE_SUBJECT}.')
    extra = {} if marker_diameter is None else {"marker_diameter": marker_diameter}
    if flat_foot is not None:
        extra["flat_foot"] = flat_foot if isinstance(flat_foot, bool) else tuple(flat_foot)
    try:
        return plugingait.subject_from_c3d(processing, source=source, **extra)
    except MissingMeasurementError as exc:
        raise MissingMeasurementError(f"{exc} With markerlab kinematics: --subject FILE.") from None
