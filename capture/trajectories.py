"""Marker trajectories: the container and its text files (TRC, CSV).

A :class:`MarkerTrajectories` holds the 3D paths of labelled markers sampled at
a fixed rate, as triangulated by markerlab or read from a C3D, TRC or CSV file.

Conventions (see docs/conventions.md)
-------------------------------------
- ``positions`` has shape ``(n_frames, n_markers, 3)``, float64, in lab
  **metres**; a missing sample (marker not seen, or not reconstructed) is NaN
  in all three coordinates, never 0.
- ``residuals`` ``(n_frames, n_markers)`` are the 3D reconstruction residuals
  in metres (what C3D files store per point), NaN where the marker is missing.
- ``n_cameras`` ``(n_frames, n_markers)`` int: how many cameras saw the marker
  (0 where missing or unknown).
- ``filled`` ``(n_frames, n_markers)`` bool: True where the sample was
  gap-filled (spline or rigid-body fill), not measured.
- Frames are counted from ``first_frame``, the number C3D gives the first
  stored frame (1-based, as Vicon Nexus and the C3D header count). Frame
  ``i`` of the container is at time ``(first_frame - 1 + i) / rate`` seconds,
  so slicing a trial keeps its times.
- Files users read are in millimetres: C3D and TRC are written in mm with
  their unit field set; the CSV format is in metres and reads back exactly.
- Axes: positions are in the lab frame (Z up, see docs/conventions.md).
  :meth:`MarkerTrajectories.to_trc` and :meth:`MarkerTrajectories.to_c3d`
  can write them in OpenSim's ground frame instead (``axes="opensim"``, Y up,
  :data:`AXES`); :meth:`MarkerTrajectories.transformed` moves them to any
  frame.

File formats
------------
- C3D (:meth:`MarkerTrajectories.from_c3d`, :meth:`MarkerTrajectories.to_c3d`)
  lives in :mod:`capture.trajectories_c3d`.
- TRC follows OpenSim's header rules (``PathFileType``, ``DataRate CameraRate
  NumFrames NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames``,
  a marker-name row with each label over its X/Y/Z triplet, an ``X1 Y1 Z1``
  row, a blank line, then ``Frame#`` and ``Time`` columns), tab-separated
  with a tab after every field as OpenSim's TRCFileAdapter writes; missing
  samples are empty fields (OpenSim reads them as NaN).
- CSV is a wide table ``frame,time,<label>_x,<label>_y,<label>_z`` in metres,
  preceded by one ``#`` comment line carrying the exact rate; missing samples
  are empty fields.

Every writer is atomic: it writes a temporary file in the target folder and
renames it over the target (``os.replace``), so a crash never leaves half a
file.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np

from kinematics.files import atomic_write  # also re-exported: capture.app imports it from here
from kinematics.transforms import apply, check_transform
from kinematics.validation import MarkerlabError, ShapeError, check_shape

__all__ = [
    "AXES",
    "C3DExtras",
    "MarkerTrajectories",
    "PointQuantity",
    "TrajectoryFileError",
    "UnknownLabelError",
    "atomic_write",
]


class UnknownLabelError(MarkerlabError, KeyError):
    """A marker label asked for is not in the trajectories."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class TrajectoryFileError(MarkerlabError):
    """A trajectory file (C3D, TRC, CSV) is malformed; the message names the file and line."""


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array, copy=True)
    array.flags.writeable = False
    return array


#: The frames marker files can be written in: ``{name: T_axes_lab}``, the pose of the lab frame
#: in that frame (4, 4), read-only.
#:
#: - ``"lab"``: the lab frame itself (identity): X along the floor board's x, Z up.
#: - ``"opensim"``: OpenSim's ground frame, Y up (OpenSim's models have gravity along -Y), X
#:   forward, Z to the right of a subject facing +X: ``x = X_lab, y = Z_lab, z = -Y_lab``, a
#:   rotation of -90 degrees about the lab X axis. A subject walking along the lab's +X walks
#:   forward in OpenSim, upright. (Pose2Sim's ``zup2yup`` uses ``x = Y_lab, y = Z_lab,
#:   z = X_lab`` instead, for subjects walking along the lab's Y.)
AXES = MappingProxyType({
    "lab": _readonly(np.eye(4)),
    "opensim": _readonly(np.array([[1.0, 0.0, 0.0, 0.0],
                                   [0.0, 0.0, 1.0, 0.0],
                                   [0.0, -1.0, 0.0, 0.0],
                                   [0.0, 0.0, 0.0, 1.0]])),
})


def axes_transform(axes: str) -> np.ndarray:
    """``AXES[axes]``, with an error that lists the choices for an unknown name."""
    try:
        return AXES[axes]
    except (KeyError, TypeError):
        raise MarkerlabError(f"Unknown axes {axes!r}; expected one of {', '.join(map(repr, AXES))}. "
                             f"Likely fix: axes=\"opensim\" for OpenSim's Y-up ground frame.") from None



@dataclass(frozen=True, eq=False)
class PointQuantity:
    """A non-positional 3-component quantity stored in a C3D file's POINT block.

    Vicon and Qualisys store joint angles, forces, moments, powers and scalars
    as POINT entries listed in ``POINT:ANGLES`` (``FORCES``, ``MOMENTS``,
    ``POWERS``, ``SCALARS``...), each kind with its own unit parameter
    (``POINT:ANGLE_UNITS`` = "deg", ``FORCE_UNITS`` = "N", ``MOMENT_UNITS`` =
    "Nmm", ``POWER_UNITS`` = "W"...). They are kept here exactly as stored,
    never scaled, so that a file read and written again loses nothing.

    Parameters
    ----------
    kind : str
        The POINT parameter that lists it, e.g. ``"ANGLES"``.
    unit : str
        Its unit as the file states it, e.g. ``"deg"``; ``""`` if unstated.
    values : ndarray of shape (n_frames, 3)
        The values in ``unit``; NaN where the file marks the sample invalid.
    """

    kind: str
    unit: str
    values: np.ndarray

    def __post_init__(self) -> None:
        values = check_shape(self.values, "(n_frames, 3)", "values")
        object.__setattr__(self, "values", _readonly(values))
        object.__setattr__(self, "kind", str(self.kind))
        object.__setattr__(self, "unit", str(self.unit))


def _freeze(value):
    """Read-only copy of a C3D parameter value: arrays read-only, lists as tuples."""
    if isinstance(value, np.ndarray):
        return _readonly(value)
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, Mapping):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    return value


@dataclass(frozen=True, eq=False)
class C3DExtras:
    """What a C3D file holds besides its 3D points, kept so that writing it back loses nothing.

    Parameters
    ----------
    parameters : mapping
        ``{group: {parameter: {"type", "value", "description", "is_locked"},
        "__METADATA__": {"DESCRIPTION", "IS_LOCKED"}}}`` as ezc3d reads them:
        every group (TRIAL, SUBJECTS, PROCESSING with the subject's
        measurements, EVENT, ANALOG, FORCE_PLATFORM, MANUFACTURER...) and the
        POINT parameters that the trajectories do not themselves hold
        (X_SCREEN, MOVIE_ID, MODELED_MARKERS...). Read-only.
    analogs : ndarray of shape (n_frames * samples_per_frame, n_channels)
        The analog channels (force plates, EMG) in the file's analog units;
        described by the ANALOG group.
    samples_per_frame : int
        Analog samples per point frame (analog rate / point rate).

    Notes
    -----
    Parameter values are kept as read; after slicing frames, parameters that
    count frames (TRIAL:ACTUAL_START_FIELD) are not rewritten, EVENT times
    stay absolute.
    """

    parameters: Mapping = field(default_factory=dict)
    analogs: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    samples_per_frame: int = 0

    def __post_init__(self) -> None:
        analogs = np.asarray(self.analogs, dtype=np.float64)
        if analogs.ndim != 2:
            raise ShapeError(f"Expected `analogs` to have shape (n_samples, n_channels), "
                             f"got {analogs.shape}.")
        ratio = self.samples_per_frame
        if isinstance(ratio, bool) or not float(ratio).is_integer() or ratio < 0:
            raise MarkerlabError(f"Expected `samples_per_frame` to be a whole number >= 0, "
                                 f"got {ratio!r}.")
        object.__setattr__(self, "samples_per_frame", int(ratio))
        object.__setattr__(self, "analogs", _readonly(analogs))
        object.__setattr__(self, "parameters", _freeze(dict(self.parameters)))

    def parameter(self, group: str, name: str, default=None):
        """The value of parameter ``group:name`` (e.g. ``"PROCESSING", "LLegLength"``), or `default`."""
        try:
            return self.parameters[group][name]["value"]
        except KeyError:
            return default


def _per_sample(array, name: str, shape: tuple[int, int], dtype) -> np.ndarray | None:
    if array is None:
        return None
    arr = check_shape(array, "(n_frames, n_markers)", name, dtype=None)
    if arr.shape != shape:
        raise ShapeError(
            f"Expected `{name}` to have shape {shape} (n_frames, n_markers) like `positions`, "
            f"got {arr.shape}."
        )
    if dtype is bool and arr.dtype != bool:
        raise MarkerlabError(f"Expected `{name}` to be a boolean mask, got dtype {arr.dtype}.")
    if np.issubdtype(np.dtype(dtype), np.integer):
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
                raise MarkerlabError(
                    f"Expected `{name}` to hold whole numbers, got non-integer values "
                    f"(dtype {arr.dtype})."
                )
        if arr.size and arr.min() < 0:
            raise MarkerlabError(f"Expected `{name}` to be >= 0, got a minimum of {arr.min()}.")
    return _readonly(arr.astype(dtype))


@dataclass(frozen=True, eq=False)
class MarkerTrajectories:
    """Labelled 3D marker paths sampled at a fixed rate.

    Parameters
    ----------
    labels : sequence of str
        One unique, non-empty label per marker, e.g. ``("RASI", "LASI")``.
    rate : float
        Sampling rate in Hz (> 0).
    positions : array_like of shape (n_frames, n_markers, 3)
        Marker positions in lab metres; NaN = missing (all three coordinates
        are set to NaN if any is).
    residuals : array_like of shape (n_frames, n_markers), optional
        3D reconstruction residual in metres; forced to NaN where the marker
        is missing.
    n_cameras : array_like of shape (n_frames, n_markers), optional
        Number of cameras that saw each marker (int >= 0; 0 where missing).
    filled : array_like of shape (n_frames, n_markers), optional
        True where a sample was gap-filled rather than measured.
    first_frame : int
        Frame number of the first frame, as C3D counts (1-based). Default 1.
    camera_masks : array_like of shape (n_frames, n_markers), optional
        C3D camera-contribution bit masks (bit k set = camera k+1 of 7
        contributed), kept so that a C3D file read and written again keeps
        them; int 0..127.
    quantities : mapping of str to PointQuantity, optional
        Non-positional POINT entries of a C3D file (angles, forces, moments,
        powers, scalars) in their stored units; see :class:`PointQuantity`.
    c3d_extras : C3DExtras, optional
        The rest of a C3D file read (parameter groups, analog channels),
        written back by :meth:`to_c3d`; None for trajectories not read from C3D.

    Notes
    -----
    The object is frozen and its arrays are read-only; derive a changed copy
    with :func:`dataclasses.replace` (``replace(traj, positions=p)``).
    Slicing (:meth:`frames`, :meth:`between`) and selecting (:meth:`select`)
    return new objects and keep every per-sample array in step.

    Examples
    --------
    >>> import numpy as np
    >>> traj = MarkerTrajectories(["RASI", "LASI"], 100.0, np.zeros((5, 2, 3)))
    >>> traj["RASI"].shape
    (5, 3)
    """

    labels: tuple[str, ...]
    rate: float
    positions: np.ndarray
    residuals: np.ndarray | None = None
    n_cameras: np.ndarray | None = None
    filled: np.ndarray | None = None
    first_frame: int = 1
    camera_masks: np.ndarray | None = None
    quantities: Mapping[str, PointQuantity] = field(default_factory=dict)
    c3d_extras: C3DExtras | None = None

    # ------------------------------------------------------------------ validation
    def __post_init__(self) -> None:
        labels = _checked_labels(self.labels)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "rate", _checked_rate(self.rate))
        positions, missing = _checked_positions(self.positions, labels)
        object.__setattr__(self, "positions", positions)
        shape = positions.shape[:2]
        for name, value in _checked_samples(self, shape, missing).items():
            object.__setattr__(self, name, value)
        first = self.first_frame
        if isinstance(first, bool) or not float(first).is_integer():
            raise MarkerlabError(f"Expected `first_frame` to be an integer, got {first!r}.")
        object.__setattr__(self, "first_frame", int(first))
        quantities = _checked_quantities(self.quantities, shape[0], labels)
        object.__setattr__(self, "quantities", MappingProxyType(quantities))
        _check_extras(self.c3d_extras, shape[0])

    # ------------------------------------------------------------------ properties
    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return self.positions.shape[0]

    @property
    def n_markers(self) -> int:
        """Number of markers."""
        return self.positions.shape[1]

    @property
    def times(self) -> np.ndarray:
        """Time of each frame in seconds, ``(first_frame - 1 + i) / rate``; shape (n_frames,)."""
        t = (self.first_frame - 1 + np.arange(self.n_frames)) / self.rate
        t.flags.writeable = False
        return t

    @property
    def missing(self) -> np.ndarray:
        """(n_frames, n_markers) bool, True where a marker is missing (NaN)."""
        return np.isnan(self.positions[..., 0])

    def __len__(self) -> int:
        return self.n_frames

    def __contains__(self, label: object) -> bool:
        return label in self.labels

    def __repr__(self) -> str:
        shown = ", ".join(self.labels[:6]) + (", ..." if self.n_markers > 6 else "")
        return (f"MarkerTrajectories({self.n_frames} frames x {self.n_markers} markers "
                f"[{shown}] at {self.rate:g} Hz, first_frame={self.first_frame})")

    # ------------------------------------------------------------------ selection
    def index(self, label: str) -> int:
        """Column of `label` in `positions`; raises UnknownLabelError if absent."""
        try:
            return self.labels.index(label)
        except ValueError:
            raise UnknownLabelError(self._unknown_message([label])) from None

    def _unknown_message(self, wanted: Iterable[str]) -> str:
        missing = [lab for lab in wanted if lab not in self.labels]
        shown = ", ".join(self.labels[:12]) + (", ..." if self.n_markers > 12 else "")
        return (f"No marker labelled {', '.join(map(repr, missing))} in these trajectories; "
                f"they have {self.n_markers}: {shown}. Likely fix: check the marker set's "
                f"labels (labels are case-sensitive).")

    def __getitem__(self, label: str) -> np.ndarray:
        """Positions of one marker, (n_frames, 3) lab metres (read-only view)."""
        if not isinstance(label, str):
            raise TypeError(
                "MarkerTrajectories is indexed by a marker label, e.g. traj['RASI']; "
                "use traj.frames(start, stop) to slice frames and traj.select([...]) for markers."
            )
        return self.positions[:, self.index(label)]

    def select(self, labels: Sequence[str]) -> MarkerTrajectories:
        """The trajectories of `labels` only, in that order (quantities are kept)."""
        if isinstance(labels, str):
            labels = [labels]
        labels = list(labels)
        if any(lab not in self.labels for lab in labels):
            raise UnknownLabelError(self._unknown_message(labels))
        cols = np.array([self.labels.index(lab) for lab in labels], dtype=np.intp)
        return self._take(markers=cols, new_labels=tuple(labels))

    def frames(self, start: int | None = None, stop: int | None = None) -> MarkerTrajectories:
        """Frames ``start:stop`` (0-based indices into this container, Python slice rules).

        ``first_frame`` advances so that times are kept. ``start``/``stop`` are
        container indices, not C3D frame numbers (frame number ``n`` is index
        ``n - first_frame``).
        """
        begin, end, _ = slice(start, stop).indices(self.n_frames)
        end = max(end, begin)
        return self._take(rows=slice(begin, end), first_frame=self.first_frame + begin)

    def between(self, t0: float, t1: float) -> MarkerTrajectories:
        """Frames whose time lies in ``[t0, t1]`` seconds (both ends included, to 1 ns)."""
        if not t1 >= t0:
            raise MarkerlabError(f"Expected t0 <= t1 seconds, got t0={t0!r}, t1={t1!r}.")
        t = self.times
        keep = np.flatnonzero((t >= t0 - 1e-9) & (t <= t1 + 1e-9))
        if keep.size == 0:
            return self.frames(0, 0)
        return self.frames(int(keep[0]), int(keep[-1]) + 1)

    def _take(self, *, rows: slice = slice(None), markers=None, new_labels=None,
              first_frame: int | None = None) -> MarkerTrajectories:
        cols = slice(None) if markers is None else markers

        def cut(a):
            return None if a is None else a[rows][:, cols]

        quantities = {name: replace(q, values=q.values[rows]) for name, q in self.quantities.items()}
        extras = self.c3d_extras
        if extras is not None and extras.analogs.shape[1]:
            ratio = extras.samples_per_frame
            begin, end, _ = rows.indices(self.n_frames)
            extras = replace(extras, analogs=extras.analogs[begin * ratio:max(end, begin) * ratio])
        return replace(
            self,
            labels=self.labels if new_labels is None else new_labels,
            positions=cut(self.positions),
            residuals=cut(self.residuals),
            n_cameras=cut(self.n_cameras),
            filled=cut(self.filled),
            camera_masks=cut(self.camera_masks),
            first_frame=self.first_frame if first_frame is None else first_frame,
            quantities=quantities,
            c3d_extras=extras,
        )

    def rename(self, names: Mapping[str, str] | Callable[[str], str]) -> MarkerTrajectories:
        """A copy with markers renamed, by a mapping (labels not in it are kept) or a function.

        E.g. ``traj.rename(lambda lab: lab.split(":")[-1])`` drops Vicon's
        ``Subject:`` label prefixes. The new labels must be unique.
        """
        rename = names if callable(names) else (lambda lab: names.get(lab, lab))
        return replace(self, labels=tuple(rename(lab) for lab in self.labels))

    def transformed(self, T_new_lab) -> MarkerTrajectories:
        """The same trajectories with positions expressed in another frame.

        Parameters
        ----------
        T_new_lab : array_like of shape (4, 4)
            The pose of the lab frame in the new frame (a rigid transform,
            metres), e.g. ``AXES["opensim"]``; ``p_new = R @ p_lab + t``.

        Returns
        -------
        MarkerTrajectories
            Positions in the new frame, NaN where missing as before; residuals,
            camera counts and masks, the filled mask and frame numbers are
            unchanged (a rigid motion does not change them).

        Raises
        ------
        MarkerlabError
            If the trajectories carry C3D quantities or parameter groups
            (angles, forces, force-plate corners), which are lab-frame values
            this would not move. Likely fix: ``replace(traj, quantities={},
            c3d_extras=None)`` first.
        """
        T = check_transform(np.asarray(T_new_lab, dtype=np.float64), "T_new_lab")
        if T.shape != (4, 4):
            raise ShapeError(f"Expected `T_new_lab` to have shape (4, 4), got {T.shape}.")
        if self.quantities or self.c3d_extras is not None:
            raise MarkerlabError(
                "These trajectories carry C3D quantities or parameter groups (angles, forces, "
                "force-plate corners) in the frame they were recorded in, which transformed() "
                "would not move. Likely fix: dataclasses.replace(traj, quantities={}, "
                "c3d_extras=None) first."
            )
        return replace(self, positions=apply(T, self.positions))

    def as_dict(self) -> dict[str, np.ndarray]:
        """``{label: (n_frames, 3) positions in lab metres}``, read-only views, in label order."""
        return {lab: self.positions[:, i] for i, lab in enumerate(self.labels)}

    # ------------------------------------------------------------------ files
    @classmethod
    def from_c3d(cls, path: str | os.PathLike) -> MarkerTrajectories:
        """Read a C3D file; see :func:`capture.trajectories_c3d.read_c3d`."""
        from capture.trajectories_c3d import read_c3d

        return read_c3d(path)

    def to_c3d(self, path: str | os.PathLike, *, axes: str = "lab") -> Path:
        """Write a C3D file in millimetres; see :func:`capture.trajectories_c3d.write_c3d`.

        ``axes="opensim"`` writes the positions in OpenSim's Y-up ground frame
        (:data:`AXES`).
        """
        from capture.trajectories_c3d import write_c3d

        return write_c3d(self, path, axes=axes)

    @classmethod
    def from_trc(cls, path: str | os.PathLike) -> MarkerTrajectories:
        """Read an OpenSim TRC file (units m, cm or mm); empty fields are missing samples."""
        return _read_trc(Path(path))

    def to_trc(self, path: str | os.PathLike, *, decimals: int = 5, axes: str = "lab") -> Path:
        """Write an OpenSim TRC file in millimetres, missing samples as empty fields.

        Parameters
        ----------
        path : path-like
            Target file; written atomically.
        decimals : int
            Decimal places of the millimetre values (5 = 10 nm).
        axes : {"lab", "opensim"}
            The frame of the written positions (:data:`AXES`): the lab frame
            (Z up), or OpenSim's ground frame (Y up), in which an OpenSim
            model stands upright.

        Notes
        -----
        Only positions, labels, rate and frame numbers are stored; residuals,
        camera counts, the filled mask and quantities need C3D.

        Returns
        -------
        Path
            The path written.
        """
        T = axes_transform(axes)
        traj = self if axes == "lab" else replace(self, positions=_apply(T, self.positions))
        return _write_trc(traj, Path(path), decimals)

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> MarkerTrajectories:
        """Read the wide CSV written by :meth:`to_csv` (metres, empty fields = missing)."""
        return _read_csv(Path(path))

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write ``frame,time,<label>_x,<label>_y,<label>_z`` rows in metres.

        Values are written with 17 significant digits, so :meth:`from_csv`
        reads back exactly the same float64 positions; missing samples are
        empty fields. The first line is a ``#`` comment with the exact rate.
        Only positions, labels, rate and frame numbers are stored.
        """
        return _write_csv(self, Path(path))


# ====================================================================== TRC
_TRC_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_TRC_KEYS = ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
             "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames"]


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points `p` (..., 3) mapped by the rigid transform `T` (4, 4); NaN stays NaN."""
    return p @ T[:3, :3].T + T[:3, 3]


def _checked_labels(labels) -> tuple[str, ...]:
    if isinstance(labels, str):
        raise MarkerlabError(
            f"Expected `labels` to be a sequence of marker names, got the single string "
            f"{labels!r}. Likely fix: pass [{labels!r}]."
        )
    labels = tuple(labels)
    for label in labels:
        if not isinstance(label, str) or not label:
            raise MarkerlabError(
                f"Expected every label to be a non-empty string, got {label!r}."
            )
    seen: set[str] = set()
    duplicates = sorted({lab for lab in labels if lab in seen or seen.add(lab)})
    if duplicates:
        raise MarkerlabError(
            f"Expected unique marker labels, got duplicates: {', '.join(duplicates)}. "
            f"Likely fix: rename the repeated markers (e.g. RASI and RASI_2)."
        )
    return labels


def _checked_rate(rate) -> float:
    try:
        value = float(rate)
    except (TypeError, ValueError):
        raise MarkerlabError(f"Expected `rate` to be a number in Hz, got {rate!r}.") from None
    if not math.isfinite(value) or value <= 0:
        raise MarkerlabError(f"Expected `rate` > 0 Hz, got {rate!r}.")
    return value


def _checked_positions(positions, labels: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Read-only positions (NaN in all three coordinates where any is NaN) and the missing
    mask (n_frames, n_markers)."""
    positions = check_shape(positions, "(n_frames, n_markers, 3)", "positions",
                            hint="Trajectories are (n_frames, n_markers, 3) lab metres.")
    if positions.shape[1] != len(labels):
        raise ShapeError(
            f"Expected `positions` to have one column per label ({len(labels)} labels), "
            f"got {positions.shape[1]} markers in shape {positions.shape}."
        )
    positions = positions.copy()
    missing = np.isnan(positions).any(axis=-1)
    positions[missing] = np.nan
    if np.isinf(positions).any():
        raise MarkerlabError("Expected finite `positions` (NaN for missing), got inf values.")
    return _readonly(positions), missing


def _checked_samples(traj: MarkerTrajectories, shape: tuple[int, int], missing: np.ndarray) -> dict:
    """The per-sample arrays of `traj` checked against `shape` (residuals NaN and camera counts
    0 where a marker is `missing`), read-only; None where not given."""
    residuals = _per_sample(traj.residuals, "residuals", shape, np.float64)
    if residuals is not None:
        residuals = residuals.copy()
        residuals[missing] = np.nan
        residuals = _readonly(residuals)
    n_cameras = _per_sample(traj.n_cameras, "n_cameras", shape, np.int64)
    if n_cameras is not None and missing.any():
        n_cameras = np.where(missing, 0, n_cameras)
        n_cameras = _readonly(n_cameras)
    filled = _per_sample(traj.filled, "filled", shape, bool)
    masks = _per_sample(traj.camera_masks, "camera_masks", shape, np.int64)
    if masks is not None and masks.size and masks.max() > 127:
        raise MarkerlabError(
            f"Expected `camera_masks` in 0..127 (7 camera bits, as C3D stores them), "
            f"got a maximum of {masks.max()}."
        )
    return {"residuals": residuals, "n_cameras": n_cameras, "filled": filled, "camera_masks": masks}


def _checked_quantities(quantities, n_frames: int, labels: tuple[str, ...]) -> dict:
    quantities = dict(quantities or {})
    for name, q in quantities.items():
        if not isinstance(q, PointQuantity):
            raise MarkerlabError(
                f"Expected quantities[{name!r}] to be a PointQuantity, got {type(q).__name__}."
            )
        if q.values.shape[0] != n_frames:
            raise ShapeError(
                f"Expected quantities[{name!r}] to have {n_frames} frames like `positions`, "
                f"got {q.values.shape[0]}."
            )
        if name in labels:
            raise MarkerlabError(
                f"Expected quantity names distinct from marker labels, got {name!r} in both."
            )
    return quantities


def _check_extras(extras, n_frames: int) -> None:
    if extras is None:
        return
    if not isinstance(extras, C3DExtras):
        raise MarkerlabError(f"Expected `c3d_extras` to be a C3DExtras, got "
                             f"{type(extras).__name__}.")
    n_samples, n_channels = extras.analogs.shape
    if n_channels and n_samples != n_frames * extras.samples_per_frame:
        raise ShapeError(
            f"Expected `c3d_extras` to hold {n_frames} frames x "
            f"{extras.samples_per_frame} analog samples, got {n_samples}. Likely cause: "
            f"positions replaced with another number of frames; slice with frames()."
        )


def _fmt_rate(rate: float) -> str:
    return repr(float(rate))  # shortest text that reads back to the same float


def _format_rows(traj: MarkerTrajectories, values: np.ndarray, delimiter: str, value_fmt: str,
                 time_fmt: str, *, trailing: bool) -> str:
    """Data rows ``frame, time, values...`` as text; NaN values become empty fields.

    One ``%`` format per row does the number formatting in C; "nan" (the only
    alphabetic text a row can hold) is then removed in one pass.
    """
    n, width = values.shape
    fmt = delimiter.join(["%d", time_fmt] + [value_fmt] * width) + (delimiter if trailing else "")
    frames = np.arange(traj.first_frame, traj.first_frame + n)
    rows = np.column_stack([frames, traj.times, values]).tolist()
    return "\n".join([fmt % tuple(row) for row in rows]).replace("nan", "")


def _write_trc(traj: MarkerTrajectories, path: Path, decimals: int) -> Path:
    for lab in traj.labels:
        if any(c in lab for c in "\t\r\n"):
            raise MarkerlabError(f"Cannot write label {lab!r} to TRC: it contains a tab or newline.")
    n, m = traj.n_frames, traj.n_markers
    rate = _fmt_rate(traj.rate)
    header = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "\t".join(_TRC_KEYS),
        "\t".join([rate, rate, str(n), str(m), "mm", rate, str(traj.first_frame), str(n)]),
        "Frame#\tTime\t" + "".join(f"{lab}\t\t\t" for lab in traj.labels),
        "\t\t" + "".join(f"X{i}\tY{i}\tZ{i}\t" for i in range(1, m + 1)),
        "",
    ]
    # every field is followed by a tab, as OpenSim writes: a row whose last markers are
    # missing then still has all its fields for OpenSim's reader
    body = _format_rows(traj, traj.positions.reshape(n, 3 * m) * 1e3, "\t",
                        f"%.{int(decimals)}f", "%.6f", trailing=True)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="\n", encoding="utf-8") as f:
            f.write("\n".join(header) + "\n")
            if body:
                f.write(body + "\n")

    return atomic_write(path, write)


def _file_error(path: Path, line: int | None, message: str) -> TrajectoryFileError:
    where = f"{path}, line {line}" if line is not None else f"{path}"
    return TrajectoryFileError(f"{where}: {message}")


def _read_lines(path: Path, n_header: int) -> tuple[list[str], str]:
    """The first `n_header` lines of a text file, and the rest as one string."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            text = f.read().replace("\r\n", "\n").replace("\r", "\n")
            parts = text.split("\n", n_header)
            body = parts.pop() if len(parts) > n_header else ""
            return parts, body
    except FileNotFoundError:
        raise TrajectoryFileError(f"{path}: no such file.") from None
    except UnicodeDecodeError as exc:
        raise TrajectoryFileError(f"{path}: not a text file ({exc}).") from None


def _numeric_table(path: Path, body: str, first_number: int, delimiter: str, width: int,
                   names: Sequence[str], *, trailing: bool) -> np.ndarray:
    """Parse data rows (empty field = NaN) into a (n_rows, width) float array.

    The fast path rewrites empty fields as "nan" with string replacements and
    parses the block with ``np.loadtxt`` (C code, no loop over rows here); if
    that fails, a line-by-line pass finds the first bad line for the error
    message (or parses a file the fast path could not). With `trailing`, rows
    are expected to end with one delimiter, as OpenSim writes them (rows
    without it are parsed too); blank lines are skipped. ``names[c]`` names column
    ``c`` in messages; ``first_number`` is the file line number of ``lines[0]``.
    """
    d = delimiter
    text = body + "\n"
    if trailing:
        text = text.replace(d + "\n", "\n")  # one trailing delimiter per row
    while "\n\n" in text:  # blank lines
        text = text.replace("\n\n", "\n")
    text = text.lstrip("\n")
    if not text.strip():
        return np.empty((0, width))
    # empty fields -> nan (twice: "\t\t\t" holds two overlapping pairs), then at line ends
    text = text.replace(d + d, d + "nan" + d).replace(d + d, d + "nan" + d)
    text = text.replace(d + "\n", d + "nan\n")
    text = ("nan" + text) if text.startswith(d) else text
    text = text.replace("\n" + d, "\nnan" + d)
    try:
        data = np.loadtxt(io.StringIO(text), delimiter=delimiter, ndmin=2, dtype=np.float64,
                          comments=None)
        if data.shape[1] == width:
            return data
    except ValueError:
        pass
    rows = []
    for number, line in enumerate(body.split("\n"), start=first_number):
        if not line.strip():
            continue
        fields = line.rstrip("\r").split(delimiter)
        if trailing and len(fields) == width + 1 and not fields[-1].strip():
            fields = fields[:-1]
        if len(fields) != width:
            raise _file_error(path, number, f"expected {width} fields ({names[0]}, {names[1]}, 3 "
                                            f"per marker), got {len(fields)}.")
        row = []
        for c, text_value in enumerate(fields):
            try:
                row.append(float(text_value) if text_value.strip() else np.nan)
            except ValueError:
                raise _file_error(path, number, f"not a number in column {c + 1} "
                                                f"({names[c]}): {text_value!r}.") from None
        rows.append(row)
    return np.array(rows, dtype=np.float64).reshape(len(rows), width)


def _read_trc(path: Path) -> MarkerTrajectories:
    lines, body = _read_lines(path, 5)
    if len(lines) < 5:
        raise _file_error(path, len(lines) or None,
                          f"a TRC file has at least 5 header lines, this one has {len(lines)}.")
    if not lines[0].startswith("PathFileType"):
        raise _file_error(path, 1, f"expected a TRC file starting with 'PathFileType', got "
                                   f"{lines[0][:40]!r}. Likely cause: not a TRC file.")
    keys = lines[1].strip().split("\t")
    values = lines[2].strip().split("\t")
    if keys[: len(_TRC_KEYS)] != _TRC_KEYS:
        raise _file_error(path, 2, f"expected the TRC keys {' '.join(_TRC_KEYS)}, got "
                                   f"{' '.join(keys)!r}.")
    if len(values) < len(_TRC_KEYS):
        raise _file_error(path, 3, f"expected {len(_TRC_KEYS)} values under the keys, got "
                                   f"{len(values)}.")
    info = dict(zip(keys, values))
    try:
        rate = float(info["DataRate"])
        n_frames = int(info["NumFrames"])
        n_markers = int(info["NumMarkers"])
        start = int(float(info["OrigDataStartFrame"]))
    except ValueError as exc:
        raise _file_error(path, 3, f"bad number in the TRC header ({exc}).") from None
    units = info["Units"].strip()
    if units not in _TRC_UNITS:
        raise _file_error(path, 3, f"unknown Units {units!r}; expected one of mm, cm, m.")

    names = lines[3].rstrip("\r\n").split("\t")
    if names[:2] != ["Frame#", "Time"]:
        raise _file_error(path, 4, f"expected the row to start with 'Frame#<TAB>Time', got "
                                   f"{'<TAB>'.join(names[:2])!r}.")
    # like OpenSim, take the non-empty names in order wherever the tabs put them
    labels = [lab.strip() for lab in names[2:] if lab.strip()]
    if len(labels) != n_markers:
        raise _file_error(path, 4, f"NumMarkers says {n_markers} but the name row has "
                                   f"{len(labels)} names.")
    axes = lines[4].strip().split("\t")
    want = [f"{a}{i}" for i in range(1, n_markers + 1) for a in "XYZ"]
    if axes != want:
        raise _file_error(path, 5, f"expected the axis row X1 Y1 Z1 ... Z{n_markers}, got "
                                   f"{' '.join(axes[:6])!r}...")

    width = 2 + 3 * n_markers
    names = ["Frame#", "Time"] + [f"{lab} {axis}" for lab in labels for axis in "XYZ"]
    table = _numeric_table(path, body, 6, "\t", width, names, trailing=True)
    if table.shape[0] != n_frames:
        raise _file_error(path, 6 + body.rstrip("\n").count("\n"), f"NumFrames says {n_frames} but the file has "
                                            f"{table.shape[0]} data rows.")
    if n_frames:
        if not np.isfinite(table[0, 0]):
            raise _file_error(path, 7, "the first data row has no Frame#.")
        first = int(table[0, 0])
    else:
        first = start
    mm = table[:, 2:]
    positions = mm.reshape(n_frames, n_markers, 3) * _TRC_UNITS[units]
    try:
        return MarkerTrajectories(labels, rate, positions, first_frame=first)
    except MarkerlabError as exc:
        raise _file_error(path, None, str(exc)) from None


# ====================================================================== CSV
_AXES = ("x", "y", "z")


def _write_csv(traj: MarkerTrajectories, path: Path) -> Path:
    for lab in traj.labels:
        if any(c in lab for c in ',"\r\n'):
            raise MarkerlabError(f"Cannot write label {lab!r} to CSV: it contains a comma, "
                                 f"quote or newline.")
    n, m = traj.n_frames, traj.n_markers
    header = ["frame", "time"] + [f"{lab}_{a}" for lab in traj.labels for a in _AXES]
    body = _format_rows(traj, traj.positions.reshape(n, 3 * m), ",", "%.17g", "%.17g",
                        trailing=False)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="\n", encoding="utf-8") as f:
            f.write(f"# markerlab marker trajectories; rate={traj.rate!r} Hz; positions in metres\n")
            f.write(",".join(header) + "\n")
            if body:
                f.write(body + "\n")

    return atomic_write(path, write)


def _read_csv(path: Path) -> MarkerTrajectories:
    (first,), body = _read_lines(path, 1)
    rate = None
    start = 0
    if first.startswith("#"):
        for part in first.split(";"):
            part = part.strip()
            if part.startswith("rate="):
                try:
                    rate = float(part[5:].split()[0])
                except (ValueError, IndexError):
                    raise _file_error(path, 1, f"bad rate in the comment line: {part!r}.") from None
        start = 1
        first, _, body = body.partition("\n")
    if not first.strip():
        raise _file_error(path, start + 1, "empty; expected a header row frame,time,<label>_x,...")
    header = next(csv.reader([first]))
    if header[:2] != ["frame", "time"] or (len(header) - 2) % 3:
        raise _file_error(path, start + 1, "expected the header frame,time,<label>_x,<label>_y,"
                                           f"<label>_z,...; got {','.join(header[:5])!r}...")
    labels = []
    for k in range(2, len(header), 3):
        trio = header[k: k + 3]
        base = trio[0][:-2]
        if [h[:-2] for h in trio] != [base] * 3 or [h[-2:] for h in trio] != ["_x", "_y", "_z"]:
            raise _file_error(path, start + 1, f"columns {k + 1}-{k + 3} must be "
                                               f"<label>_x,<label>_y,<label>_z; got {trio}.")
        labels.append(base)
    data = _numeric_table(path, body, start + 2, ",", len(header), header,
                          trailing=False)
    n_rows = data.shape[0]
    frames, times = data[:, 0], data[:, 1]
    if rate is None:
        if n_rows < 2:
            raise _file_error(path, None, "cannot tell the rate: no '# ... rate=' comment line "
                                          "and fewer than two rows.")
        rate = (frames[-1] - frames[0]) / (times[-1] - times[0])
    first = int(frames[0]) if n_rows else 1
    positions = data[:, 2:].reshape(n_rows, len(labels), 3)
    try:
        return MarkerTrajectories(labels, rate, positions, first_frame=first)
    except MarkerlabError as exc:
        raise _file_error(path, None, str(exc)) from None
