"""Joint-angle files: a plain CSV and OpenSim's motion (``.mot``) format.

Both hold one time column and any number of named scalar columns, one row per
frame. Angles in these files are in degrees (files are read by people and by
OpenSim); inside markerlab angles are radians (see ``docs/conventions.md``).
A missing value (NaN) is written as ``NaN`` and read back as NaN.

Every writer is atomic: the text goes to a temporary file in the same folder,
which then replaces the target with :func:`os.replace`, so an interrupted run
never leaves half a file behind.

OpenSim motion format
---------------------
As OpenSim's ``Storage`` and ``DelimFileAdapter`` read it:

- every line up to a line that is exactly ``endheader`` (surrounding blanks
  allowed) is header; lines of the form ``key=value`` are metadata, the first
  other line is the file's name;
- ``inDegrees=yes`` tells OpenSim that rotational coordinates are in degrees;
  ``DataType=double`` and ``version=3`` are what OpenSim 4's
  ``STOFileAdapter`` writes. Older files carry ``version=1`` with ``nRows``
  (the number of data rows) and ``nColumns`` (columns *including* time);
  :func:`read_mot` checks those when present. :func:`write_mot` writes the
  OpenSim 4 header: OpenSim's ``Storage`` reader keeps only the first row of
  a ``version=1`` file that has a NaN cell, silently, while it reads every row
  of a ``version=3`` file;
- a line of numbers before ``endheader`` is an error ("Missing end of header
  block");
- the next non-empty line holds the column labels, separated by tabs, and the
  first label must be ``time``; labels therefore cannot contain blanks;
- data rows follow, one per line, as many values as labels; the first empty
  line ends the data.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from kinematics.files import atomic_write_text
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "AnglesFileError",
    "read_angles_csv",
    "read_mot",
    "write_angles_csv",
    "write_mot",
]

_LABEL = re.compile(r"[^\s,]+")
_FLOAT_FMT = "{:.10g}"


class AnglesFileError(MarkerlabError):
    """An angles file (CSV or MOT) is malformed, or the data cannot be written."""


def _check_table(time, columns: Mapping[str, np.ndarray], path) -> tuple[np.ndarray, list[str], np.ndarray]:
    time = check_shape(time, "(n,)", "time")
    if not np.all(np.isfinite(time)):
        raise AnglesFileError(f"`time` for {path} has {int(np.sum(~np.isfinite(time)))} non-finite "
                              "values; every row needs a finite time. Likely fix: build time as "
                              "np.arange(n_frames) / rate.")
    if not isinstance(columns, Mapping):
        raise AnglesFileError(f"`columns` must be a mapping name -> (n,) array, got {type(columns).__name__}.")
    names = list(columns)
    data = np.empty((time.shape[0], len(names)))
    for j, name in enumerate(names):
        if not isinstance(name, str) or not _LABEL.fullmatch(name):
            raise AnglesFileError(f"Column name {name!r} for {path} is not allowed: a name must be "
                                  "non-empty text without blanks or commas (OpenSim splits labels on "
                                  "blanks). Likely fix: use names such as 'knee_r_flexion'.")
        if name == "time":
            raise AnglesFileError(f"Column name 'time' for {path} is reserved for the time column; "
                                  "pass time separately.")
        values = check_shape(columns[name], "(n,)", f"columns[{name!r}]")
        if values.shape != time.shape:
            raise AnglesFileError(f"Expected `columns[{name!r}]` to have shape {time.shape} (one "
                                  f"value per time sample), got {values.shape}.")
        data[:, j] = values
    return time, names, data


def _fmt(x: float) -> str:
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Inf" if x > 0 else "-Inf"
    return repr(float(x))


def _rows(time: np.ndarray, data: np.ndarray, sep: str) -> str:
    out = io.StringIO()
    for t, row in zip(time.tolist(), data.tolist()):
        out.write(sep.join([_fmt(t), *(_fmt(v) for v in row)]))
        out.write("\n")
    return out.getvalue()


def write_angles_csv(path, time, columns: Mapping[str, np.ndarray], *, in_degrees: bool = True) -> Path:
    """Write joint angles (or any scalar channels) to a CSV file.

    Parameters
    ----------
    path : str or Path
        Target file; replaced atomically.
    time : array_like of shape (n,)
        Time of each row, seconds; must be finite.
    columns : mapping str -> array_like of shape (n,)
        Named channels, in the order given (e.g. ``Model.angle_columns``).
        Values are written as given (degrees for angle files); NaN means
        missing and is written ``NaN``.
    in_degrees : bool
        Recorded in a first comment line ``# inDegrees=yes`` so that a reader
        knows the unit.

    Returns
    -------
    Path
        The written file.

    Notes
    -----
    Layout: ``# inDegrees=yes|no``, a header row ``time,<name>,...``, then one
    row per sample with full double precision (``repr``), so a round trip is
    exact.
    """
    path = Path(path)
    time, names, data = _check_table(time, columns, path)
    head = f"# inDegrees={'yes' if in_degrees else 'no'}\n" + ",".join(["time", *names]) + "\n"
    atomic_write_text(path, head + _rows(time, data, ","))
    return path


def read_angles_csv(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a CSV written by :func:`write_angles_csv` (or any ``time,...`` CSV).

    Parameters
    ----------
    path : str or Path
        CSV file: optional ``#`` comment lines, a header row whose first name
        is ``time``, then numeric rows (``NaN`` or an empty cell = missing).

    Returns
    -------
    time : ndarray of shape (n,)
        Seconds.
    columns : dict str -> ndarray of shape (n,)
        In file order.

    Raises
    ------
    AnglesFileError
        Missing header, first column not ``time``, ragged or non-numeric rows.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise AnglesFileError(f"Cannot read angles CSV {path}: {exc.strerror}.") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise AnglesFileError(f"{path} has no header row. Expected a first row 'time,<name>,...'.")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    if header[0] != "time":
        raise AnglesFileError(f"{path}: the first column must be 'time', got {header[0]!r}. "
                              "Likely fix: write the file with write_angles_csv.")
    rows = []
    for k, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise AnglesFileError(f"{path}, data row {k - 1}: expected {len(header)} values "
                                  f"(as many as header names), got {len(row)}.")
        rows.append(row)
    table = _parse_numbers(rows, len(header), path)
    return table[:, 0].copy(), {name: table[:, j].copy() for j, name in enumerate(header[1:], 1)}


def _parse_numbers(rows: list[list[str]], n_cols: int, path) -> np.ndarray:
    table = np.empty((len(rows), n_cols))
    for i, row in enumerate(rows):
        for j, cell in enumerate(row):
            cell = cell.strip()
            try:
                table[i, j] = float(cell) if cell else np.nan
            except ValueError:
                raise AnglesFileError(f"{path}, data row {i + 1}, column {j + 1}: {cell!r} is not a "
                                      "number.") from None
    return table


def write_mot(path, time, columns: Mapping[str, np.ndarray], in_degrees: bool = True,
              *, name: str | None = None) -> Path:
    """Write an OpenSim motion file (``.mot``), readable by OpenSim's IK/ID tools and GUI.

    Parameters
    ----------
    path : str or Path
        Target file; replaced atomically.
    time : array_like of shape (n,)
        Seconds; must be finite.
    columns : mapping str -> array_like of shape (n,)
        Named channels in order; names cannot contain blanks. NaN is written
        ``NaN`` (OpenSim parses it with ``std::stod``).
    in_degrees : bool
        Writes ``inDegrees=yes`` (True) or ``inDegrees=no``: whether the
        rotational values are degrees.
    name : str, optional
        First header line; the file's stem by default.

    Returns
    -------
    Path
        The written file.

    Notes
    -----
    Header written (OpenSim 4's, as its ``STOFileAdapter`` writes it, after a
    name line that OpenSim keeps as the table's name)::

        <name>
        inDegrees=yes
        DataType=double
        version=3
        endheader
        time<TAB>name1<TAB>name2...

    OpenSim's ``Storage`` and ``TimeSeriesTable`` both read every row of such
    a file, NaN cells as NaN; the legacy ``version=1`` header (with
    ``nRows``/``nColumns``) made ``Storage`` keep only the first row of a file
    with a NaN cell. What OpenSim can do with the file: docs/opensim.md.
    """
    path = Path(path)
    time, names, data = _check_table(time, columns, path)
    title = path.stem if name is None else str(name)
    if not title.strip() or "\n" in title or "=" in title or title.strip() == "endheader":
        raise AnglesFileError(f"MOT name line {title!r} is not allowed: it must be one non-empty "
                              "line without '=' and not 'endheader'.")
    head = (f"{title}\ninDegrees={'yes' if in_degrees else 'no'}\nDataType=double\nversion=3\n"
            "endheader\n" + "\t".join(["time", *names]) + "\n")
    atomic_write_text(path, head + _rows(time, data, "\t"))
    return path


def read_mot(path) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, str]]:
    """Read an OpenSim motion or storage file (``.mot``/``.sto``) of scalar columns.

    Parameters
    ----------
    path : str or Path
        The file, following OpenSim's header rules (module docstring).

    Returns
    -------
    time : ndarray of shape (n,)
        The ``time`` column, seconds.
    columns : dict str -> ndarray of shape (n,)
        Every other column, in file order; degrees or radians as the header's
        ``inDegrees`` says.
    header : dict str -> str
        The header's ``key=value`` pairs (e.g. ``{"inDegrees": "yes"}``) and
        the name line under the key ``"name"``.

    Raises
    ------
    AnglesFileError
        No ``endheader`` line, data before it, first label not ``time``, a row
        with the wrong number of values, or ``nRows``/``nColumns`` that
        disagree with the data.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise AnglesFileError(f"Cannot read MOT file {path}: {exc.strerror}.") from None
    header: dict[str, str] = {}
    data_line = re.compile(r"[0-9][0-9.eE+\t -]+")
    k = 0
    for k, line in enumerate(lines):
        if line.strip() == "endheader":
            break
        if data_line.fullmatch(line):
            raise AnglesFileError(f"{path}, line {k + 1}: data found before 'endheader'. "
                                  "Missing end of header block; add a line 'endheader'.")
        key, sep, value = line.partition("=")
        if sep and key.strip() and value.strip():
            header[key.strip()] = value.strip()
        elif "name" not in header and line.strip():
            header["name"] = line.strip()
    else:
        raise AnglesFileError(f"{path} has no 'endheader' line. Expected a header ending with a "
                              "line 'endheader' (OpenSim motion format).")
    body = lines[k + 1:]
    while body and not body[0].strip():
        body = body[1:]
    if not body:
        raise AnglesFileError(f"{path}: no column labels after 'endheader'.")
    labels = body[0].split()
    if labels[0] != "time":
        raise AnglesFileError(f"{path}: the first column label must be 'time', got {labels[0]!r}.")
    rows = []
    for i, line in enumerate(body[1:]):
        if not line.strip():
            break  # OpenSim stops at the first empty line
        cells = line.split()
        if len(cells) != len(labels):
            raise AnglesFileError(f"{path}, data row {i + 1}: expected {len(labels)} values (as many "
                                  f"as labels), got {len(cells)}.")
        rows.append(cells)
    table = _parse_numbers(rows, len(labels), path)
    for key, want in (("nRows", len(rows)), ("nColumns", len(labels))):
        if key in header:
            try:
                got = int(header[key])
            except ValueError:
                raise AnglesFileError(f"{path}: header {key}={header[key]!r} is not an integer.") from None
            if got != want:
                raise AnglesFileError(f"{path}: header says {key}={got} but the file has {want} "
                                      f"{'rows' if key == 'nRows' else 'columns (including time)'}.")
    return table[:, 0].copy(), {n: table[:, j].copy() for j, n in enumerate(labels[1:], 1)}, header
