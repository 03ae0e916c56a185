"""The sessions of a batch and its results: finding the sessions, each session's outcome, the
batch summary (``batch_summary.json`` and ``.csv``) of :mod:`capture.app.batch`."""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from capture.app.steps import markerlab_version, write_json
from kinematics.files import atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["BatchError", "BatchResult", "SessionOutcome", "find_sessions", "write_summary"]

SUMMARY_COLUMNS = ["session", "name", "status", "failed_step", "error", "seconds", "calibrate_s", "detect_s",
                   "track_s", "kinematics_s", "report_s", "tasks", "trials", "calibration_rms_px",
                   "coverage_percent", "residual_mm_median"]


class BatchError(MarkerlabError):
    """The batch cannot start: no session found, or no scheduler to run on."""


# =========================================================================== sessions


def find_sessions(paths: Iterable) -> list[Path]:
    """The session folders named by `paths`, in order, each once.

    Each path is a session folder (holding ``session.toml``), a folder of sessions (every
    folder below it that holds a ``session.toml``, in natural order; not searched below a
    session), or a text file listing such paths, one a line (relative to the file's folder;
    blank lines and ``#`` comments skipped).

    Raises
    ------
    BatchError
        A path that does not exist, or no session at all.
    """
    from capture.sources import natural_sort_key

    found: list[Path] = []

    def add(path: Path, listed_in: Path | None = None) -> None:
        if path.is_file() and path.name == "session.toml":
            path = path.parent
        if path.is_dir():
            if (path / "session.toml").is_file():
                found.append(path.resolve())
                return
            below = []
            for root, dirs, files in os.walk(path):
                dirs[:] = sorted((d for d in dirs if not d.startswith(".") and d != "output"), key=natural_sort_key)
                if "session.toml" in files:
                    below.append(Path(root).resolve())
                    dirs[:] = []
            if not below:
                raise BatchError(f"No session in {path}: no session.toml in it or in any folder below it. "
                                 "Likely fix: give session folders, a folder of them, or a text file "
                                 "listing them.")
            found.extend(sorted(below, key=lambda p: natural_sort_key(str(p))))
        elif path.is_file():
            for line in path.read_text(encoding="utf-8").splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    p = Path(line).expanduser()
                    add(p if p.is_absolute() else path.parent / p, path)
        else:
            where = f" (listed in {listed_in})" if listed_in else ""
            raise BatchError(f"No such session folder or list of sessions: {path}{where}.")

    for p in paths:
        add(Path(p).expanduser())
    unique = list(dict.fromkeys(found))
    if not unique:
        raise BatchError("No session given. Likely fix: markerlab batch SESSION [SESSION ...] (session "
                         "folders, folders of sessions, or text files listing them).")
    return unique


# =========================================================================== results


@dataclass
class SessionOutcome:
    """How one session of the batch went.

    Attributes
    ----------
    path : Path
    name : str
    status : {"ok", "failed"}
    step, error : str
        The first failed step (``"load"``, ``"check"``, ``"calibrate"``, ``"track/walk"``...)
        and why; empty when ok.
    started, seconds : float
        Start (Unix time) and wall time (s) from taking the lock to the end of the report.
    step_seconds : dict step -> float
        Seconds of work per step, summed over its tasks.
    tasks : int
        Tasks of the session's graph.
    figures : dict
        Headline figures (:func:`capture.app.batch_tasks.headline_figures`).
    records : dict
        The task records (:class:`capture.app.batch_tasks.TaskRecord`) by key.
    """

    path: Path
    name: str = ""
    status: str = "failed"
    step: str = ""
    error: str = ""
    started: float = 0.0
    seconds: float = 0.0
    step_seconds: dict = field(default_factory=dict)
    tasks: int = 0
    figures: dict = field(default_factory=dict)
    records: dict = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def row(self) -> dict:
        """One row of ``batch_summary.csv``."""
        fig = self.figures or {}
        trials = [t for t in (fig.get("trials") or {}).values() if t.get("frames")]
        cov = [t["coverage_percent"] for t in trials if t.get("coverage_percent") is not None]
        res = sorted(t["residual_mm_median"] for t in trials if t.get("residual_mm_median") is not None)
        row = {"session": str(self.path), "name": self.name, "status": self.status, "failed_step": self.step,
               "error": self.error, "seconds": round(self.seconds, 3), "tasks": self.tasks,
               "trials": len(trials), "calibration_rms_px": fig.get("calibration_rms_px"),
               "coverage_percent": sum(cov) / len(cov) if cov else None,
               "residual_mm_median": res[len(res) // 2] if res else None}
        for step in ("calibrate", "detect", "track", "kinematics", "report"):
            extra = self.step_seconds.get("model", 0.0) if step == "kinematics" else 0.0
            value = self.step_seconds.get(step)
            row[f"{step}_s"] = None if value is None else round(value + extra, 3)
        return row

    def as_json(self) -> dict:
        row = self.row()
        row.update({"started": self.started, "step_seconds": self.step_seconds, "figures": self.figures})
        return row


@dataclass
class BatchResult:
    """The outcome of :func:`run_batch`.

    Attributes
    ----------
    sessions : list of SessionOutcome
        In the order given.
    seconds : float
        Wall time of the batch.
    tasks : int
        Tasks run.
    workers : int
        Dask workers when the batch started.
    scheduler, dashboard : str
        The scheduler's address and its dashboard's ("" when there is none).
    summary : Path or None
        ``batch_summary.json`` (``.csv`` beside it).
    """

    sessions: list
    seconds: float = 0.0
    tasks: int = 0
    workers: int = 0
    scheduler: str = ""
    dashboard: str = ""
    summary: Path | None = None

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.sessions)


def write_summary(path, result: BatchResult) -> Path:
    """``batch_summary.json`` at `path` and ``batch_summary.csv`` beside it: every session's
    status, failed step and reason, timings and headline figures."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, {"markerlab": markerlab_version(), "scheduler": result.scheduler,
                      "workers": result.workers, "seconds": result.seconds, "tasks": result.tasks,
                      "ok": sum(s.ok for s in result.sessions),
                      "failed": sum(not s.ok for s in result.sessions),
                      "units": {"seconds": "s", "calibration_rms": "px", "coverage": "% of marker samples "
                                "measured", "residual": "mm"},
                      "sessions": [s.as_json() for s in result.sessions]})

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=SUMMARY_COLUMNS)
            w.writeheader()
            for s in result.sessions:
                w.writerow({k: "" if v is None else v for k, v in s.row().items()})

    atomic_write(path.with_suffix(".csv"), write_csv)
    return path
