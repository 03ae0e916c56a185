"""The record of finished steps and the small file helpers every pipeline step uses.

Each finished step is recorded in ``output/steps.json`` (:class:`StepCache`) with a fingerprint
of its inputs (:func:`file_fingerprint`: sizes and modification times of the files it read, and
the parameters it used) and the list of files it wrote. A rerun skips a step whose fingerprint
is unchanged and whose outputs all still exist; anything else runs again, and so do the steps
downstream of it (their fingerprints include their inputs' files). JSON files are written
atomically (:func:`write_json`: temporary file + rename).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from capture.trajectories import atomic_write
from kinematics.validation import MarkerlabError

__all__ = [
    "PipelineError",
    "STEPS_FILE",
    "StepCache",
    "calibration_path",
    "file_fingerprint",
    "markerlab_version",
    "write_json",
]

log = logging.getLogger("markerlab")


def markerlab_version() -> str:
    """The installed markerlab version ("unknown" in a source tree that is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("markerlab")
    except PackageNotFoundError:  # a source tree that is not installed
        return "unknown"


_VERSION = markerlab_version()
STEPS_FILE = "steps.json"
STEPS_VERSION = 1


class PipelineError(MarkerlabError):
    """A step of the pipeline cannot proceed with what the session provides."""


def write_json(path, data) -> Path:
    """Write `data` as indented JSON, atomically; NaN and inf become null."""
    text = json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n"
    return atomic_write(Path(path), lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _jsonable(value):
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if np.isfinite(v) else None
    if isinstance(value, Path):
        return str(value)
    return value


def _read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def calibration_path(session, calibration_file=None) -> Path:
    """The calibration a trial is tracked with: `calibration_file`, else ``output/calibration.toml``."""
    return session.output / "calibration.toml" if calibration_file is None else Path(calibration_file)


def file_fingerprint(path) -> object:
    """What identifies a file or folder on disk: sizes and modification times (ns).

    A folder gives ``{relative path: [size, mtime_ns]}`` of every file below it (hidden files
    and ``output/`` excluded); a missing path gives None.
    """
    p = Path(path)
    if p.is_file():
        st = p.stat()
        return [st.st_size, st.st_mtime_ns]
    if p.is_dir():
        out = {}
        for root, dirs, files in os.walk(p):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            for f in sorted(files):
                if f.startswith("."):
                    continue
                q = Path(root) / f
                st = q.stat()
                out[str(q.relative_to(p))] = [st.st_size, st.st_mtime_ns]
        return out
    return None


def _newest_mtime(paths: Iterable[Path]) -> float:
    newest = 0.0
    for p in paths:
        p = Path(p)
        if p.is_file():
            newest = max(newest, p.stat().st_mtime)
        elif p.is_dir():
            for root, _, files in os.walk(p):
                for f in files:
                    newest = max(newest, (Path(root) / f).stat().st_mtime)
    return newest


class StepCache:
    """The record of finished steps, ``<out>/steps.json``.

    Parameters
    ----------
    out : str or Path
        The session's output folder.
    autosave : bool
        Write ``steps.json`` after every change (default). False keeps the changes in
        :attr:`changes` only, for one process to gather and save: the tasks of the batch
        graph run in other processes and hand their changes to the batch driver, the only
        writer of the file.

    Notes
    -----
    A step is identified by a key (``"calibrate"``, ``"track/walk"``...). :meth:`fresh` is
    True when the step was recorded with the same input fingerprint (any JSON value) and
    every output it listed still exists with the size and modification time recorded.
    """

    def __init__(self, out, *, autosave: bool = True):
        self.out = Path(out)
        self.path = self.out / STEPS_FILE
        self.autosave = autosave
        data = _read_json(self.path)
        self.steps: dict = data.get("steps", {}) if data.get("version") == STEPS_VERSION else {}
        #: Records set (a dict) or dropped (None) since this cache was read, by key.
        self.changes: dict = {}

    def fresh(self, key: str, inputs) -> bool:
        """Whether step `key` finished with these `inputs` (and this markerlab version) and its
        outputs are intact."""
        rec = self.steps.get(key)
        if rec is None or rec.get("inputs") != _jsonable(inputs) or rec.get("version") != _VERSION:
            return False
        return all(file_fingerprint(self.out / rel) == fp for rel, fp in rec.get("outputs", {}).items())

    def record(self, key: str, inputs, outputs: Iterable[Path]) -> None:
        """Record step `key` as finished with `inputs`, having written `outputs`."""
        outs = {}
        for p in outputs:
            p = Path(p)
            outs[str(p.relative_to(self.out))] = file_fingerprint(p)
        self._set(key, {"inputs": _jsonable(inputs), "outputs": outs, "version": _VERSION,
                        "finished": time.time()})

    def update_output(self, key: str, path: Path) -> None:
        """Record that a later step rewrote `path`, an output of step `key`, on purpose (as the
        kinematics step adds its part to the trial's summary.json): `key` stays up to date."""
        rec = self.steps.get(key)
        rel = str(Path(path).relative_to(self.out))
        if rec is not None and rel in rec.get("outputs", {}):
            rec = dict(rec, outputs=dict(rec["outputs"], **{rel: file_fingerprint(Path(path))}))
            self._set(key, rec)

    def forget(self, key: str) -> None:
        """Drop the record of step `key` (it will run again)."""
        if key in self.steps:
            self._set(key, None)

    def merge(self, changes) -> None:
        """Take in the :attr:`changes` of another cache of the same folder (records set, or
        dropped when None), and save them when `autosave`."""
        autosave, self.autosave = self.autosave, False
        try:
            for key, rec in dict(changes).items():
                self._set(key, rec)
        finally:
            self.autosave = autosave
        if autosave and changes:
            self.save()

    def save(self) -> None:
        """Write ``steps.json`` (atomically)."""
        self.out.mkdir(parents=True, exist_ok=True)
        write_json(self.path, {"version": STEPS_VERSION, "steps": self.steps})

    def _set(self, key: str, rec: dict | None) -> None:
        if rec is None:
            self.steps.pop(key, None)
        else:
            self.steps[key] = rec
        self.changes[key] = rec
        if self.autosave:
            self.save()


def _update_summary(path: Path, part: dict, *, replace_all: bool = False) -> Path:
    data = {} if replace_all else _read_json(path)
    data.update(part)
    return write_json(path, data)
