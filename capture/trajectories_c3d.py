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
  ``camera_masks`` and ``n_cameras`` (bits set). Bit k of the mask stands for
  camera k + 1 of the system (C3D user guide: "bit 0 ... camera #1"); markerlab
  writes its rig's camera k (0-based, rig order) as bit k, so cameras beyond
  the seventh cannot be shown. Only ``camera_masks`` is written there: a
  count of cameras without their identities (``n_cameras`` alone) leaves the
  camera byte 0, as C3D has no way to say "two unnamed cameras".
- ``POINT:X_SCREEN`` and ``POINT:Y_SCREEN``, the axes a viewer (Mokka,
  Nexus) draws to the right and upward: "+X", "+Z" for the lab frame, "+X",
  "+Y" for OpenSim's axes (``axes="opensim"``).
- Non-positional POINT entries, which Vicon and Qualisys list in
  ``POINT:ANGLES``, ``FORCES``, ``MOMENTS``, ``POWERS``, ``SCALARS`` (and any
  group named in ``POINT:TYPE_GROUPS`` whose unit is not a length), are not
  markers: they go to ``quantities`` in their stored units (deg, N, Nmm, W...)
  and are written back unchanged, with their lists and unit parameters.
  Virtual points (Plug-in Gait's segment frames PELO/PELA/PELL/PELP...,
  ``MODELED_MARKERS``) are positions and stay markers.
- Everything else, every other parameter group (TRIAL, SUBJECTS, PROCESSING,
  EVENT, ANALOG, FORCE_PLATFORM...), the remaining POINT parameters and the
  analog channels, is kept in ``c3d_extras`` and written back, so a Vicon or
  Qualisys file read and written again keeps its content. What is not kept:
  the per-point DESCRIPTIONS, ezc3d's ROTATION extension, and BYTE-typed
  parameters come back as INT (ezc3d writes them so).

The fourth word of floating-point files
----------------------------------------
In a floating-point C3D file (negative ``POINT:SCALE``) the fourth word of
each sample is a float holding an integer: -1 for an invalid sample, otherwise
``camera_byte << 8 | residual_byte`` with the residual in units of
``|POINT:SCALE|`` point units (C3D user guide, "3D point data"). ezc3d 1.7
swaps the two bytes and keeps only 7 bits of the residual for such files
(pyomeca/ezc3d#386), so this module reads and writes that word itself from the
data block; integer-format files keep ezc3d's decoding. Residuals are written
with ``POINT:SCALE`` = -0.01 mm (Vicon's choice: 0.01 mm steps up to 2.55 mm)
or the next of -0.1, -1, -10 mm that holds the largest residual; a measured
sample's residual is at least one step, 0 being C3D's mark of a computed
(filled) sample. On reading, a file whose valid samples all have residual 0
carries no residuals (``residuals`` is None); otherwise residual 0 marks the
sample ``filled``. All-zero camera bits likewise give ``n_cameras`` None.

Reference: the C3D file format user guide, c3d.org (Motion Lab Systems).
"""

from __future__ import annotations

import os
import re
import struct
import warnings
from pathlib import Path

import ezc3d
import numpy as np

from capture.trajectories import (
    C3DExtras,
    MarkerTrajectories,
    PointQuantity,
    TrajectoryFileError,
    axes_transform,
)
from kinematics.files import atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["read_c3d", "write_c3d"]

_LENGTH_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "dm": 1e-1}
# Groups that Vicon and Qualisys use for non-positional POINT entries, with the
# singular used in their unit parameter (ANGLES -> ANGLE_UNITS).
_DEFAULT_TYPE_GROUPS = {"ANGLES": "ANGLE", "FORCES": "FORCE", "MOMENTS": "MOMENT",
                        "POWERS": "POWER", "SCALARS": "SCALAR", "REACTIONS": "REACTION"}
_LABELS_PER_PARAMETER = 255
_MANAGED_POINT = re.compile(r"(USED|FRAMES|DATA_START|SCALE|RATE|TYPE_GROUPS|"
                            r"(LABELS|DESCRIPTIONS|UNITS)\d*)")
_DROPPED_GROUPS = {"EZC3D", "ROTATION"}  # ezc3d writes its own; rotations are not kept
_RESIDUAL_STEPS = (0.01, 0.1, 1.0, 10.0)  # |POINT:SCALE| candidates, mm per residual unit
_SCREEN = {"lab": ("+X", "+Z"), "opensim": ("+X", "+Y")}  # POINT:X_SCREEN, Y_SCREEN per axes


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


_PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}


def _dec_to_ieee(raw: np.ndarray) -> np.ndarray:
    """DEC F-floating (bytes as stored) to float32: swap the 16-bit halves, divide by 4."""
    halves = raw.view("<u2").reshape(raw.shape + (2,)).astype(np.uint32)
    return ((halves[..., 0] << 16) | halves[..., 1]).view(np.float32) / np.float32(4.0)


def _float_fourth_words(path: Path, n_frames: int) -> tuple[np.ndarray, float] | None:
    """The integer value of each sample's fourth word, (n_frames, n_points), and |scale|.

    Returns None for integer-format files or layouts this reader does not
    know, where ezc3d's own decoding is used.
    """
    with open(path, "rb") as f:
        head = f.read(512)
        if len(head) < 512 or head[1] != 0x50:
            return None
        f.seek((head[0] - 1) * 512)
        param_head = f.read(4)
    if len(param_head) < 4 or param_head[3] not in _PROCESSORS:
        return None
    processor = _PROCESSORS[param_head[3]]
    order = ">" if processor == "mips" else "<"
    n_points, n_analog = struct.unpack_from(order + "HH", head, 2)
    data_start = struct.unpack_from(order + "H", head, 16)[0]
    scale_raw = np.frombuffer(head, dtype=np.uint8, count=4, offset=12)
    if processor == "dec":
        scale = float(_dec_to_ieee(scale_raw.copy().view("<f4"))[0])
    else:
        scale = float(np.frombuffer(scale_raw.tobytes(), dtype=order + "f4")[0])
    if not scale < 0 or n_points == 0:
        return None
    width = 4 * n_points + n_analog
    count = n_frames * width
    words = np.fromfile(path, dtype=order + "f4", count=count, offset=(data_start - 1) * 512)
    if words.size != count:
        return None
    fourth = words.reshape(n_frames, width)[:, 3:4 * n_points:4]
    if processor == "dec":
        fourth = _dec_to_ieee(fourth.astype("<f4"))
    fourth = np.asarray(fourth, dtype=np.float64)
    return np.where(np.isfinite(fourth), fourth, -1.0).astype(np.int64), -scale


def _check_complete(path: Path, n_read: int) -> None:
    """Raise TrajectoryFileError when the file holds fewer frames than its header declares.

    The header (C3D user guide, "The header section": words 2-5 points, analog samples per
    frame, first and last frame; word 7-8 the scale, whose sign gives the word size; word 9
    the first data block) fixes the bytes every frame takes; a file cut short, by an
    interrupted copy or download, holds fewer of them. ezc3d reads what is there and
    rewrites its own frame counts to match, so the header's are read here from the bytes. A
    header whose last frame is 65535 (the 16-bit field saturated: the count is then only in
    the parameters) is not judged.
    """
    with open(path, "rb") as f:
        head = f.read(512)
        if len(head) < 512 or head[1] != 0x50:
            return
        f.seek((head[0] - 1) * 512)
        param_head = f.read(4)
    if len(param_head) < 4 or param_head[3] not in _PROCESSORS:
        return
    processor = _PROCESSORS[param_head[3]]
    order = ">" if processor == "mips" else "<"
    n_points, n_analog, first, last = struct.unpack_from(order + "HHHH", head, 2)
    data_start = struct.unpack_from(order + "H", head, 16)[0]
    scale_raw = np.frombuffer(head, dtype=np.uint8, count=4, offset=12)
    if processor == "dec":
        scale = float(_dec_to_ieee(scale_raw.copy().view("<f4"))[0])
    else:
        scale = float(np.frombuffer(scale_raw.tobytes(), dtype=order + "f4")[0])
    if last == 0xFFFF or last < first or data_start < 1:
        return
    declared = last - first + 1
    frame_bytes = (4 * n_points + n_analog) * (4 if scale < 0 else 2)
    if frame_bytes == 0:
        return
    start = (data_start - 1) * 512
    size = path.stat().st_size
    held = max(size - start, 0) // frame_bytes
    if min(n_read, held) >= declared:
        return
    raise TrajectoryFileError(
        f"{path}: the header declares {declared} frames ({first}..{last}) but the file holds "
        f"{min(n_read, held)}: it is {size:,} bytes, and {declared} frames end at byte "
        f"{start + declared * frame_bytes:,}. Likely cause: a truncated copy or download; copy "
        "the file again from its source.")


def _patch_fourth_words(path: Path, words: np.ndarray, scale: float) -> None:
    """Overwrite the fourth word of every sample and the header scale of an Intel float file."""
    with open(path, "r+b") as f:
        head = f.read(512)
        f.seek((head[0] - 1) * 512)
        if f.read(4)[3] != 84:
            raise RuntimeError(f"{path}: expected ezc3d to write an Intel-format file")
        n_points, n_analog = struct.unpack_from("<HH", head, 2)
        data_start = struct.unpack_from("<H", head, 16)[0]
        f.seek(12)
        f.write(struct.pack("<f", -scale))
    n_frames = words.shape[0]
    width = 4 * n_points + n_analog
    block = np.memmap(path, dtype="<f4", mode="r+", offset=(data_start - 1) * 512,
                      shape=(n_frames, width))
    block[:, 3:4 * n_points:4] = words
    block.flush()
    del block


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
        the C3D frame number of the first frame, ``quantities`` holding
        the non-positional POINT entries in their stored units, and
        ``c3d_extras`` the other parameters and the analog channels.

    Raises
    ------
    TrajectoryFileError
        The file is missing, is not a C3D file, holds fewer frames than its
        header declares (a truncated copy), or has inconsistent labels or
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
    _check_complete(path, data.shape[2])
    n_points = data.shape[1]
    labels = _unique_labels(path, point, n_points)
    rate = float(np.ravel(_value(point, "RATE", [0.0]))[0] or c3d["header"]["points"]["frame_rate"])
    to_m = _metres_per_unit(path, point, n_points)
    kinds = _quantity_kinds(point, labels, to_m)
    quantity_params = set()
    for kind, _ in set(kinds.values()):
        quantity_params |= {kind, f"{_type_groups(point)[kind]}_UNITS"}
    extras = _extras(c3d, quantity_params)

    invalid, residual, masks = _fourth_words(path, c3d, data)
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
    samples = _marker_samples(xyz[:, cols], invalid[cols], residual[cols], masks[cols], to_m[cols])
    first_frame = int(c3d["header"]["points"]["first_frame"]) + 1
    try:
        return MarkerTrajectories(labels=[labels[i] for i in marker_cols], rate=rate,
                                  first_frame=first_frame, quantities=quantities, c3d_extras=extras,
                                  **samples)
    except MarkerlabError as exc:
        raise TrajectoryFileError(f"{path}: {exc}") from None


def _unique_labels(path: Path, point: dict, n_points: int) -> list[str]:
    """The labels of the `n_points` points: empty ones named ``*<i>`` (1-based), repeated ones
    given a suffix ``_2``, ``_3``... (with a warning)."""
    labels = _point_labels(point)
    if len(labels) < n_points:
        raise TrajectoryFileError(
            f"{path}: POINT:LABELS (with LABELS2...) gives {len(labels)} labels for "
            f"{n_points} points. Likely cause: a truncated or hand-edited file."
        )
    labels = labels[:n_points]
    seen: dict[str, int] = {}
    renamed = []
    for i, lab in enumerate(labels):
        if not lab:
            lab = labels[i] = f"*{i + 1}"
        if lab in seen:
            k = 2
            while f"{lab}_{k}" in seen or f"{lab}_{k}" in labels:
                k += 1
            labels[i] = f"{lab}_{k}"
            renamed.append(f"{lab} -> {labels[i]}")
        seen[labels[i]] = i
    if renamed:
        warnings.warn(f"{path}: repeated POINT labels renamed: {', '.join(renamed)}.",
                      stacklevel=4)
    return labels


def _metres_per_unit(path: Path, point: dict, n_points: int) -> np.ndarray:
    """Metres per point unit (n_points,), from POINT:UNITS (millimetres if it is empty)."""
    unit_list = _strings(point, "UNITS")
    units = unit_list[0].lower() if unit_list and unit_list[0] else ""
    if not units:
        warnings.warn(f"{path}: POINT:UNITS is empty; assuming millimetres (the C3D default).",
                      stacklevel=4)
        units = "mm"
    if units not in _LENGTH_UNITS:
        raise TrajectoryFileError(
            f"{path}: POINT:UNITS is {unit_list[0]!r}; expected a length unit (mm, cm, m)."
        )
    return np.full(n_points, _LENGTH_UNITS[units])


def _quantity_kinds(point: dict, labels: list[str], to_m: np.ndarray) -> dict[str, tuple[str, str]]:
    """{label: (kind, unit)} of the non-positional POINT entries; the members of a type group
    whose unit is a length (MODELED_MARKERS) stay markers, with that unit set in `to_m`."""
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
    return kinds


def _fourth_words(path: Path, c3d, data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each sample's invalid flag, residual (point units) and camera mask, (n_points, n_frames)
    each, from the fourth words of a floating-point file (see the module notes), else as
    ezc3d decodes them; a sample with a NaN coordinate is invalid too."""
    n_points, n_frames = data.shape[1:]
    raw = _float_fourth_words(path, n_frames) if n_frames else None
    if raw is not None and raw[0].shape[1] == n_points:
        words, step = raw
        invalid = (words < 0).T
        residual = ((words & 0xFF) * step).T  # (n_points, n_frames), point units
        masks = ((words >> 8) & 0x7F).T
    else:
        residual = np.asarray(c3d["data"]["meta_points"]["residuals"], dtype=np.float64)[0]
        bits = np.asarray(c3d["data"]["meta_points"]["camera_masks"], dtype=bool)
        masks = (bits * (1 << np.arange(bits.shape[0]))[:, None, None]).sum(axis=0)
        invalid = residual < 0
    return invalid | np.isnan(data[:3]).any(axis=0), residual, masks


def _marker_samples(xyz, invalid, residual, masks, to_m) -> dict:
    """MarkerTrajectories' per-sample arguments from the markers' points (n_frames, n_markers,
    3) in point units and their invalid flags, residuals and camera masks (n_markers,
    n_frames); residuals and filled None if every valid residual is 0, camera masks and
    counts None if no camera bit is set."""
    positions = xyz * to_m[:, None]
    valid = ~invalid.T  # (n_frames, n_markers)
    residual_m = residual.T * to_m
    residuals = filled = None
    if np.any(residual_m[valid] > 0):  # the file carries residuals; 0 = computed (filled)
        residuals = np.where(valid, residual_m, np.nan)
        filled = valid & (residual_m == 0)
    camera_masks = np.where(valid, masks.T, 0)
    n_cameras = None
    if camera_masks.any():
        n_cameras = np.zeros_like(camera_masks)
        for bit in range(7):
            n_cameras += (camera_masks >> bit) & 1
    else:
        camera_masks = None
    return {"positions": positions, "residuals": residuals, "n_cameras": n_cameras,
            "filled": filled, "camera_masks": camera_masks}


def _param_copy(param: dict) -> dict:
    return {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in param.items()}


def _extras(c3d, quantity_params: set[str]) -> C3DExtras:
    """Every parameter group and POINT parameter the trajectories do not hold, and the analogs."""
    groups = {}
    for name in c3d["parameters"]:
        if name in _DROPPED_GROUPS:
            continue
        group = c3d["parameters"][name]
        kept = {}
        for key, param in group.items():
            if key == "__METADATA__":
                kept[key] = dict(param)
            elif name != "POINT" or key == "TYPE_GROUPS" or not (
                    _MANAGED_POINT.fullmatch(key) or key in quantity_params):
                kept[key] = _param_copy(param)
        groups[name] = kept
    analogs = np.asarray(c3d["data"]["analogs"], dtype=np.float64)[0].T  # (n_samples, n_channels)
    n_frames = c3d["data"]["points"].shape[2]
    ratio = analogs.shape[0] // n_frames if n_frames and analogs.shape[1] else 0
    if analogs.shape[1] and analogs.shape[0] != ratio * n_frames:
        warnings.warn(f"{len(analogs)} analog samples are not a whole number per point frame "
                      f"({n_frames} frames); the analog channels are dropped.", stacklevel=4)
        analogs, ratio = np.zeros((0, 0)), 0
    return C3DExtras(parameters=groups, analogs=analogs, samples_per_frame=ratio)


def _thaw(value):
    if isinstance(value, np.ndarray):
        return np.array(value)
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    if hasattr(value, "items"):
        return {k: _thaw(v) for k, v in value.items()}
    return value


def _strings_of(value) -> list[str]:
    return [value.strip()] if isinstance(value, str) else [str(v).strip() for v in value]


def _restore_extras(c3d, traj: MarkerTrajectories, kinds: set[str]) -> list[str]:
    """Put `traj.c3d_extras` into a fresh ezc3d object; return the TYPE_GROUPS it declared
    (plural, singular, ...) that are still present, in their order."""
    extras = traj.c3d_extras
    if extras is None:
        return []
    kept = []
    for name, group in extras.parameters.items():
        group = _thaw(group)
        if name != "POINT":
            c3d["parameters"][name] = group
            continue
        declared = _strings_of(group.pop("TYPE_GROUPS", {}).get("value", []))
        for plural, singular in zip(declared[0::2], declared[1::2]):
            if plural in kinds:
                kept += [plural, singular]
            elif plural in group:  # a positional group (MODELED_MARKERS): markers in mm
                members = [lab for lab in _strings_of(group[plural]["value"]) if lab in traj.labels]
                group[plural]["value"] = members
                if f"{singular}_UNITS" in group:
                    group[f"{singular}_UNITS"]["value"] = ["mm"]
                kept += [plural, singular]
        target = c3d["parameters"]["POINT"]
        for key, param in group.items():
            if key != "__METADATA__":
                target[key] = param
    if extras.analogs.shape[1]:
        c3d["data"]["analogs"] = extras.analogs.T[None].copy()
    return kept


def _split_labels(point_labels: list[str]) -> list[list[str]]:
    return [point_labels[k:k + _LABELS_PER_PARAMETER]
            for k in range(0, max(len(point_labels), 1), _LABELS_PER_PARAMETER)]


def write_c3d(traj: MarkerTrajectories, path: str | os.PathLike, *, axes: str = "lab") -> Path:
    """Write `traj` to a C3D file in millimetres (POINT:UNITS "mm"), atomically.

    Markers are written first, then the ``quantities`` unchanged in their own
    units with their ``POINT:<KIND>`` lists and ``<KIND>_UNITS`` parameters,
    then whatever ``c3d_extras`` holds (parameter groups, analog channels).
    Missing samples get the fourth word -1 (C3D's "invalid" flag); valid
    samples carry the residual in steps of ``|POINT:SCALE|`` mm (see the module
    notes; 0 for ``filled`` samples, and everywhere when ``residuals`` is None)
    and the camera bits ``camera_masks`` (bit k = rig camera k; 0 when the
    trajectories do not say which cameras saw the sample).

    Parameters
    ----------
    traj : MarkerTrajectories
        The trajectories to write.
    path : path-like
        Target file (``.c3d``).
    axes : {"lab", "opensim"}
        The frame of the written positions (``capture.trajectories.AXES``):
        the lab frame (Z up) or OpenSim's ground frame (Y up); recorded in
        ``POINT:X_SCREEN`` / ``Y_SCREEN``. Trajectories read from another
        system's C3D (with quantities or parameter groups) can only be written
        in their own frame.

    Returns
    -------
    Path
        The path written.
    """
    path = Path(path)
    _check_writable(traj, path)
    if axes != "lab":
        traj = traj.transformed(axes_transform(axes))
    n_frames = traj.n_frames
    names = list(traj.quantities)
    point_labels = list(traj.labels) + names
    n_points = len(point_labels)
    data, invalid = _point_block(traj, names)
    words, step = _fourth_word_values(traj, invalid)

    c3d = ezc3d.c3d()
    type_groups = _restore_extras(c3d, traj, {q.kind for q in traj.quantities.values()})
    c3d["parameters"]["POINT"]["RATE"]["value"] = [traj.rate]
    chunks = _split_labels(point_labels)
    c3d["parameters"]["POINT"]["LABELS"]["value"] = chunks[0]
    for k, chunk in enumerate(chunks[1:], start=2):
        c3d.add_parameter("POINT", f"LABELS{k}", chunk)
    c3d.add_parameter("POINT", "UNITS", ["mm"])
    screen = c3d["parameters"]["POINT"]
    if "X_SCREEN" not in screen and "Y_SCREEN" not in screen:  # a read file keeps its own
        c3d.add_parameter("POINT", "X_SCREEN", [_SCREEN[axes][0]])
        c3d.add_parameter("POINT", "Y_SCREEN", [_SCREEN[axes][1]])
    type_groups = _add_quantity_kinds(c3d, traj, names, type_groups)
    if type_groups:
        c3d.add_parameter("POINT", "TYPE_GROUPS", type_groups)
    c3d["data"]["points"] = data
    c3d["parameters"]["POINT"]["SCALE"]["value"] = [-step]
    c3d["data"]["meta_points"] = {
        "residuals": np.where(invalid, -1.0, 0.0).T[None],
        "camera_masks": np.zeros((7, n_points, n_frames), dtype=bool),
    }
    c3d["header"]["points"]["first_frame"] = traj.first_frame - 1

    def write(tmp: Path) -> None:
        c3d.write(str(tmp))
        if n_frames and n_points:
            _patch_fourth_words(tmp, words, step)

    return atomic_write(path, write)


def _check_writable(traj: MarkerTrajectories, path: Path) -> None:
    if path.suffix.lower() != ".c3d":
        raise MarkerlabError(f"Expected a .c3d path, got {str(path)!r}. Likely fix: add '.c3d'.")
    if traj.first_frame < 1:
        raise MarkerlabError(
            f"C3D frame numbers start at 1; these trajectories have first_frame="
            f"{traj.first_frame}. Likely fix: dataclasses.replace(traj, first_frame=1)."
        )
    n_frames, n_markers = traj.n_frames, traj.n_markers
    if n_frames == 0 or n_markers + len(traj.quantities) == 0:
        raise MarkerlabError(
            f"Cannot write a C3D file with {n_frames} frames and {n_markers} markers: C3D "
            f"needs at least one frame and one point. Likely cause: an empty frames()/between() "
            f"selection."
        )


def _point_block(traj: MarkerTrajectories, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """ezc3d's point data (4, n_points, n_frames): the markers in millimetres, then the
    quantities `names` in their units, 0 where invalid; and the invalid mask (n_frames,
    n_points)."""
    n_frames, n_markers = traj.n_frames, traj.n_markers
    n_points = n_markers + len(names)
    data = np.zeros((4, n_points, n_frames))
    data[3] = 1.0
    xyz = np.empty((n_frames, n_points, 3))
    xyz[:, :n_markers] = traj.positions * 1e3
    for k, name in enumerate(names):
        xyz[:, n_markers + k] = traj.quantities[name].values
    invalid = np.isnan(xyz).any(axis=-1)  # (n_frames, n_points)
    data[:3] = np.where(invalid[..., None], 0.0, xyz).transpose(2, 1, 0)
    return data, invalid


def _fourth_word_values(traj: MarkerTrajectories, invalid: np.ndarray) -> tuple[np.ndarray, float]:
    """The fourth word of every sample (n_frames, n_points), float32, per the C3D guide: -1
    invalid, else ``camera_byte << 8 | residual_byte``; and the residual step |POINT:SCALE|,
    mm (see the module notes)."""
    n_frames, n_points = invalid.shape
    n_markers = traj.n_markers
    residual_mm = np.zeros((n_frames, n_points))
    if traj.residuals is not None:
        residual_mm[:, :n_markers] = np.nan_to_num(traj.residuals * 1e3, nan=0.0)
    step = next((s for s in _RESIDUAL_STEPS if residual_mm.max(initial=0.0) <= 255 * s),
                _RESIDUAL_STEPS[-1])
    residual_byte = np.clip(np.rint(residual_mm / step), 0, 255).astype(np.int64)
    if traj.residuals is not None:  # a measured sample keeps a non-zero residual
        measured = np.zeros((n_frames, n_points), dtype=bool)
        measured[:, :n_markers] = np.isfinite(traj.residuals)
        if traj.filled is not None:
            measured[:, :n_markers] &= ~traj.filled
        residual_byte[measured] = np.maximum(residual_byte[measured], 1)
    if traj.filled is not None:
        residual_byte[:, :n_markers][traj.filled] = 0
    masks = np.zeros((n_frames, n_points), dtype=np.int64)
    if traj.camera_masks is not None:  # which cameras; a bare count has no place in the byte
        masks[:, :n_markers] = traj.camera_masks
    return np.where(invalid, -1, (masks << 8) | residual_byte).astype(np.float32), step


def _add_quantity_kinds(c3d, traj: MarkerTrajectories, names: list[str],
                        type_groups: list[str]) -> list[str]:
    """Add the POINT:<KIND> list and <KIND>_UNITS of each kind of the quantities `names`;
    returns `type_groups` (plural, singular, ...) with the kinds it did not declare added."""
    by_kind: dict[str, list[str]] = {}
    for name in names:
        by_kind.setdefault(traj.quantities[name].kind, []).append(name)
    for kind, members in by_kind.items():
        declared = dict(zip(type_groups[0::2], type_groups[1::2]))
        singular = declared.get(kind, kind[:-1] if kind.endswith("S") else kind)
        units = {traj.quantities[name].unit for name in members}
        if len(units) > 1:
            raise MarkerlabError(
                f"C3D stores one unit per kind; the {kind} quantities have {sorted(units)}."
            )
        c3d.add_parameter("POINT", kind, members)
        c3d.add_parameter("POINT", f"{singular}_UNITS", [units.pop()])
        if kind not in type_groups[0::2]:
            type_groups += [kind, singular]
    return type_groups
