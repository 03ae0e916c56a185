"""C3D files for :class:`~capture.trajectories.MarkerTrajectories`, through ezc3d.

What is read and written
------------------------
- ``POINT:LABELS`` then ``LABELS2``, ``LABELS3``... (255 labels each) for
  files with more than 255 points, both ways.
- ``POINT:RATE`` (the header rate if the parameter is 0) and the header's
  first frame (kept as ``first_frame``, 1-based as C3D counts).
- ``POINT:UNITS`` ("mm", "cm" or "m"): positions and residuals are converted
  to metres on reading; files are written in millimetres with UNITS "mm".
- The fourth word of each sample: a negative residual marks the sample
  missing (read as NaN); otherwise it holds the residual (in point units) and
  the 7-bit camera-contribution mask, read into ``residuals`` (metres),
  ``camera_masks`` and ``n_cameras`` (bits set).
- Non-positional POINT entries, which Vicon and Qualisys list in
  ``POINT:ANGLES``, ``FORCES``, ``MOMENTS``, ``POWERS``, ``SCALARS`` (and any
  group named in ``POINT:TYPE_GROUPS`` whose unit is not a length), are not
  markers: they go to ``quantities`` in their stored units (deg, N, Nmm, W...)
  and are written back unchanged, with their lists and unit parameters.
  Virtual points (Plug-in Gait's segment frames PELO/PELA/PELL/PELP...,
  ``MODELED_MARKERS``) are positions and stay markers.

Reference: the C3D file format user guide, c3d.org (Motion Lab Systems).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import ezc3d
import numpy as np

from capture.trajectories import (
    MarkerTrajectories,
    PointQuantity,
    TrajectoryFileError,
    atomic_write,
)
from kinematics.validation import MarkerlabError

__all__ = ["read_c3d", "write_c3d"]

_LENGTH_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "dm": 1e-1}
# Groups that Vicon and Qualisys use for non-positional POINT entries, with the
# singular used in their unit parameter (ANGLES -> ANGLE_UNITS).
_DEFAULT_TYPE_GROUPS = {"ANGLES": "ANGLE", "FORCES": "FORCE", "MOMENTS": "MOMENT",
                        "POWERS": "POWER", "SCALARS": "SCALAR", "REACTIONS": "REACTION"}
_LABELS_PER_PARAMETER = 255


def _value(group: dict, name: str, default=None):
    param = group.get(name)
    if param is None:
        return default
    return param["value"]


def _strings(group: dict, name: str) -> list[str]:
    value = _value(group, name, [])
    if isinstance(value, str):
        return [value.strip()]
    return [str(v).strip() for v in value]


def _point_labels(point: dict) -> list[str]:
    labels = _strings(point, "LABELS")
    k = 2
    while f"LABELS{k}" in point:
        labels += _strings(point, f"LABELS{k}")
        k += 1
    return labels


def _type_groups(point: dict) -> dict[str, str]:
    """{group parameter: singular} for every POINT type group the file declares."""
    groups = dict(_DEFAULT_TYPE_GROUPS)
    declared = _strings(point, "TYPE_GROUPS")
    for plural, singular in zip(declared[0::2], declared[1::2]):
        if plural:
            groups[plural.upper()] = singular.upper()
    return groups


def read_c3d(path: str | os.PathLike) -> MarkerTrajectories:
    """Read the 3D points of a C3D file.

    Parameters
    ----------
    path : path-like
        A C3D file (any processor format ezc3d reads).

    Returns
    -------
    MarkerTrajectories
        Markers in lab metres (NaN where the file marks a sample invalid, with a
        negative residual, or stores NaN); ``residuals`` in metres,
        ``camera_masks`` / ``n_cameras`` from the camera bits, ``first_frame``
        the C3D frame number of the first frame, and ``quantities`` holding
        the non-positional POINT entries in their stored units.

    Raises
    ------
    TrajectoryFileError
        The file is missing, is not a C3D file, or has inconsistent labels or
        units.
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryFileError(f"{path}: no such file.")
    try:
        c3d = ezc3d.c3d(str(path))
    except (RuntimeError, OSError, ValueError) as exc:
        raise TrajectoryFileError(f"{path}: not a readable C3D file ({exc}).") from None
    point = c3d["parameters"]["POINT"]
    data = np.asarray(c3d["data"]["points"], dtype=np.float64)  # (4, n_points, n_frames)
    n_points = data.shape[1]

    labels = _point_labels(point)
    if len(labels) < n_points:
        raise TrajectoryFileError(
            f"{path}: POINT:LABELS (with LABELS2...) gives {len(labels)} labels for "
            f"{n_points} points. Likely cause: a truncated or hand-edited file."
        )
    labels = labels[:n_points]
    for i, lab in enumerate(labels):
        if not lab:
            labels[i] = f"*{i + 1}"

    rate = float(np.ravel(_value(point, "RATE", [0.0]))[0] or c3d["header"]["points"]["frame_rate"])
    unit_list = _strings(point, "UNITS")
    units = unit_list[0].lower() if unit_list and unit_list[0] else ""
    if not units:
        warnings.warn(f"{path}: POINT:UNITS is empty; assuming millimetres (the C3D default).",
                      stacklevel=2)
        units = "mm"
    if units not in _LENGTH_UNITS:
        raise TrajectoryFileError(
            f"{path}: POINT:UNITS is {unit_list[0]!r}; expected a length unit (mm, cm, m)."
        )
    to_m = np.full(n_points, _LENGTH_UNITS[units])

    kinds: dict[str, tuple[str, str]] = {}  # label -> (kind, unit)
    for plural, singular in _type_groups(point).items():
        members = _strings(point, plural)
        if not members:
            continue
        unit_values = _strings(point, f"{singular}_UNITS")
        unit = unit_values[0] if unit_values else ""
        if unit.lower() in _LENGTH_UNITS:  # positional group (MODELED_MARKERS): stays markers
            for lab in members:
                if lab in labels:
                    to_m[labels.index(lab)] = _LENGTH_UNITS[unit.lower()]
            continue
        for lab in members:
            if lab in labels and lab not in kinds:
                kinds[lab] = (plural, unit)

    residual = np.asarray(c3d["data"]["meta_points"]["residuals"], dtype=np.float64)[0]
    masks_bits = np.asarray(c3d["data"]["meta_points"]["camera_masks"], dtype=bool)
    weights = (1 << np.arange(masks_bits.shape[0]))[:, None, None]
    masks = (masks_bits * weights).sum(axis=0)  # (n_points, n_frames)
    invalid = (residual < 0) | np.isnan(data[:3]).any(axis=0)

    xyz = np.moveaxis(data[:3], 0, -1).transpose(1, 0, 2).copy()  # (n_frames, n_points, 3)
    xyz[invalid.T] = np.nan

    quantities = {}
    marker_cols = []
    for i, lab in enumerate(labels):
        if lab in kinds:
            kind, unit = kinds[lab]
            quantities[lab] = PointQuantity(kind, unit, xyz[:, i])
        else:
            marker_cols.append(i)
    cols = np.array(marker_cols, dtype=np.intp)
    positions = xyz[:, cols] * to_m[cols, None]
    residuals_m = np.where(invalid, np.nan, residual)[cols].T * to_m[cols]
    camera_masks = np.where(invalid, 0, masks)[cols].T
    n_cameras = np.zeros_like(camera_masks)
    for bit in range(masks_bits.shape[0]):
        n_cameras += (camera_masks >> bit) & 1
    first_frame = int(c3d["header"]["points"]["first_frame"]) + 1
    try:
        return MarkerTrajectories(
            labels=[labels[i] for i in marker_cols],
            rate=rate,
            positions=positions,
            residuals=residuals_m,
            n_cameras=n_cameras,
            camera_masks=camera_masks,
            first_frame=first_frame,
            quantities=quantities,
        )
    except MarkerlabError as exc:
        raise TrajectoryFileError(f"{path}: {exc}") from None


def _split_labels(point_labels: list[str]) -> list[list[str]]:
    return [point_labels[k:k + _LABELS_PER_PARAMETER]
            for k in range(0, max(len(point_labels), 1), _LABELS_PER_PARAMETER)]


def write_c3d(traj: MarkerTrajectories, path: str | os.PathLike) -> Path:
    """Write `traj` to a C3D file in millimetres (POINT:UNITS "mm"), atomically.

    Markers are written first, then the ``quantities`` unchanged in their own
    units with their ``POINT:<KIND>`` lists and ``<KIND>_UNITS`` parameters.
    Missing samples get residual -1 (the C3D "invalid" flag); measured samples
    carry ``residuals`` (0 where unknown, C3D's "computed" value) and the camera
    bits (``camera_masks``, else the lowest ``n_cameras`` bits).

    Parameters
    ----------
    traj : MarkerTrajectories
        The trajectories to write.
    path : path-like
        Target file (``.c3d``).

    Returns
    -------
    Path
        The path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".c3d":
        raise MarkerlabError(f"Expected a .c3d path, got {str(path)!r}. Likely fix: add '.c3d'.")
    if traj.first_frame < 1:
        raise MarkerlabError(
            f"C3D frame numbers start at 1; these trajectories have first_frame="
            f"{traj.first_frame}. Likely fix: dataclasses.replace(traj, first_frame=1)."
        )
    n_frames, n_markers = traj.n_frames, traj.n_markers
    names = list(traj.quantities)
    point_labels = list(traj.labels) + names
    n_points = len(point_labels)

    data = np.zeros((4, n_points, n_frames))
    data[3] = 1.0
    xyz = np.empty((n_frames, n_points, 3))
    xyz[:, :n_markers] = traj.positions * 1e3
    for k, name in enumerate(names):
        xyz[:, n_markers + k] = traj.quantities[name].values
    invalid = np.isnan(xyz).any(axis=-1)  # (n_frames, n_points)
    data[:3] = np.where(invalid[..., None], 0.0, xyz).transpose(2, 1, 0)

    residual = np.zeros((n_frames, n_points))
    if traj.residuals is not None:
        residual[:, :n_markers] = np.nan_to_num(traj.residuals * 1e3, nan=0.0)
    residual[invalid] = -1.0
    masks = np.zeros((n_frames, n_points), dtype=np.int64)
    if traj.camera_masks is not None:
        masks[:, :n_markers] = traj.camera_masks
    elif traj.n_cameras is not None:
        masks[:, :n_markers] = (1 << np.minimum(traj.n_cameras, 7)) - 1
    masks[invalid] = 0
    camera_bits = ((masks.T[None] >> np.arange(7)[:, None, None]) & 1).astype(bool)

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [traj.rate]
    chunks = _split_labels(point_labels)
    c3d["parameters"]["POINT"]["LABELS"]["value"] = chunks[0]
    for k, chunk in enumerate(chunks[1:], start=2):
        c3d.add_parameter("POINT", f"LABELS{k}", chunk)
    c3d.add_parameter("POINT", "UNITS", ["mm"])
    by_kind: dict[str, list[str]] = {}
    for name in names:
        by_kind.setdefault(traj.quantities[name].kind, []).append(name)
    type_groups = []
    for kind, members in by_kind.items():
        singular = kind[:-1] if kind.endswith("S") else kind
        units = {traj.quantities[name].unit for name in members}
        if len(units) > 1:
            raise MarkerlabError(
                f"C3D stores one unit per kind; the {kind} quantities have {sorted(units)}."
            )
        c3d.add_parameter("POINT", kind, members)
        c3d.add_parameter("POINT", f"{singular}_UNITS", [units.pop()])
        type_groups += [kind, singular]
    if type_groups:
        c3d.add_parameter("POINT", "TYPE_GROUPS", type_groups)
    c3d["data"]["points"] = data
    c3d["data"]["meta_points"] = {"residuals": residual.T[None], "camera_masks": camera_bits}
    c3d["header"]["points"]["first_frame"] = traj.first_frame - 1

    def write(tmp: Path) -> None:
        c3d.write(str(tmp))

    return atomic_write(path, write)
