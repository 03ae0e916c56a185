"""The tasks of the batch graph (:mod:`capture.app.batch`): the steps of ``markerlab run``, one
piece of one session each, run by Dask workers.

Every task is a plain function of small arguments (a :class:`SessionRef` naming the session
folder and the options) and of the results of the tasks it depends on. It loads the session on
the worker that runs it, calls the same step function as :func:`capture.app.pipeline.run_session`
(:func:`capture.app.calibrate.session_rig`, :func:`capture.trial_detection.detect_chunk`,
:func:`capture.app.track.track_trial`, :func:`capture.app.joint_kinematics.calibrate_model`,
:func:`capture.app.joint_kinematics.trial_kinematics`, the report), and returns a
:class:`TaskResult`: the step's value (a rig, a trial's trajectories, a calibrated model; it stays
on the workers and goes to the tasks that need it) and the :class:`TaskRecord` of this task and of
every task upstream of it. The session's report task therefore hands the batch driver the whole
story of the session: what each task did, how long it took, its log lines, and its changes to
``output/steps.json``, which only the driver writes.

A task whose step fails on the session's data (a :class:`~kinematics.validation.MarkerlabError`:
a bad video, a calibration that does not converge, markers missing) returns a failed record
instead of raising, so that Dask does not retry it; the tasks downstream of it do not run their
step and pass the failure on; the report task writes ``last_run.json`` and the report of what was
done, as ``markerlab run`` does. Anything else (a defect, a lost file system) raises, and Dask
retries the task (``retries=``); a worker that dies has its tasks run again elsewhere.

The tasks write only into their session's ``output/`` folder, every file atomically (temporary
file + rename), so a task run twice writes the same files.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from kinematics.validation import MarkerlabError

__all__ = ["SessionRef", "TaskRecord", "TaskResult", "STEP_RANK", "SessionUnreadableError"]

log = logging.getLogger("markerlab")

#: The order of the steps in the graph (a later step's record of a key supersedes an earlier one).
STEP_RANK = {"check": 0, "calibrate": 1, "detect": 2, "track": 3, "model": 4, "kinematics": 5, "report": 6}

COMMAND = "markerlab batch"

#: Errors of a session's data or files: reported, never retried.
SESSION_ERRORS = (MarkerlabError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


class SessionUnreadableError(MarkerlabError):
    """A worker cannot read (or write) a session folder: the file system is not shared."""


@dataclass(frozen=True)
class SessionRef:
    """What a task needs to find and process its session: small, sent to the workers.

    Attributes
    ----------
    root : str
        The session folder, absolute, as the batch driver sees it (the workers must see it at
        the same path).
    processing : dict
        Fields of :class:`capture.app.session.Processing` given on the command line.
    only : {None, "calibrate", "track", "kinematics"}
    force : bool
    """

    root: str
    processing: dict = field(default_factory=dict)
    only: str | None = None
    force: bool = False

    def load(self):
        """The session, loaded on this worker, detection in this process (``workers=1``)."""
        from capture.app.session import load_session

        root = Path(self.root)
        try:
            os.listdir(root)
            (root / "session.toml").stat()
        except OSError as exc:
            raise SessionUnreadableError(
                f"Worker {worker_name()} cannot read the session folder {root}: {exc.strerror or exc}. "
                "Likely fix: every worker must see the session folders at the same path as the machine "
                "running `markerlab batch` (a shared file system; docs/batch.md).") from None
        changes = dict(self.processing, workers=1)
        return load_session(root).with_processing(**changes)


@dataclass
class TaskRecord:
    """What one task did (small; it travels with the results to the batch driver).

    Attributes
    ----------
    key : str
        ``step`` or ``step/trial[/camera/start-stop]``.
    step : str
        A key of :data:`STEP_RANK`.
    status : {"done", "failed", "not run"}
        ``not run``: a task it depends on failed.
    error : str
        Why it failed ("" otherwise).
    started, seconds : float
        Start (Unix time) and duration (s) on the worker.
    worker : str
        Which worker ran it.
    task : str
        Its Dask key.
    log : list of str
        Its log lines and warnings.
    changes : dict
        Its changes to ``steps.json`` (:attr:`capture.app.steps.StepCache.changes`).
    info : dict
        Small figures of the step (frames detected, headline figures of the report...).
    """

    key: str
    step: str
    status: str = "done"
    error: str = ""
    started: float = 0.0
    seconds: float = 0.0
    worker: str = ""
    task: str = ""
    log: list = field(default_factory=list)
    changes: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


@dataclass
class TaskResult:
    """A task's value and the records of this task and of every task upstream of it."""

    value: object
    records: dict

    @property
    def failures(self) -> list[TaskRecord]:
        """The failed records, in graph order."""
        failed = [r for r in self.records.values() if r.status == "failed"]
        return sorted(failed, key=lambda r: (STEP_RANK[r.step], r.key))


def worker_name() -> str:
    """This Dask worker's address (or host and process id outside a worker)."""
    try:
        from distributed import get_worker

        return f"{get_worker().address} ({socket.gethostname()})"
    except (ImportError, ValueError):
        return f"{socket.gethostname()} pid {os.getpid()}"


def _current_task() -> str:
    """The Dask key of the task running in this thread ("" outside a worker)."""
    try:
        from distributed import get_worker

        return str(get_worker().get_current_task())
    except (ImportError, ValueError):
        return ""


class _Lines(logging.Handler):
    """Collects the ``markerlab`` log records of one thread."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.thread = threading.get_ident()
        self.lines: list[str] = []
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))

    def emit(self, record):
        if record.thread == self.thread:
            self.lines.append(self.format(record))


def run_task(key: str, step: str, ref: SessionRef, upstream: tuple, work: Callable) -> TaskResult:
    """Run ``work(session, cache, *values)`` as the task `key` of step `step`.

    `upstream` holds the :class:`TaskResult` of the tasks it depends on; their values are
    passed to `work` and their records are carried on. The step cache is the session's
    ``steps.json`` with the upstream tasks' changes applied, and saves nothing.
    """
    _one_opencv_thread()
    records: dict = {}
    for res in upstream:
        records.update(res.records)
    rec = TaskRecord(key, step, started=time.time(), worker=worker_name(), task=_current_task())
    if step != "report" and any(r.status != "done" for r in records.values()):
        rec.status = "not run"
        records[key] = rec
        return TaskResult(None, records)
    handler = _Lines()
    logger = logging.getLogger("markerlab")
    level, propagate = logger.level, logger.propagate
    logger.addHandler(handler)
    logger.propagate = False        # the lines go to the driver, not to the worker's stderr
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    t0 = time.perf_counter()
    value = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("default")
            try:
                session = ref.load()
                cache = _task_cache(session.output, records)
                args = [records] if step == "report" else [res.value for res in upstream]
                value = work(session, cache, *args)
                rec.changes = dict(cache.changes)
                if isinstance(value, _WithInfo):
                    rec.info, value = value.info, value.value
            except SESSION_ERRORS as exc:
                rec.status, rec.error = "failed", str(exc)
                logger.error("%s: %s", key, exc)
        handler.lines += [f"{time.strftime('%Y-%m-%d %H:%M:%S')} WARNING warning: {w.message}" for w in caught]
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        logger.propagate = propagate
    rec.seconds = time.perf_counter() - t0
    rec.log = handler.lines
    records[key] = rec
    return TaskResult(value if rec.status == "done" else None, records)


def _one_opencv_thread() -> None:
    """OpenCV on one thread in this worker: Dask runs one task per worker thread, and OpenCV's
    own pool (one thread per core by default) on top of it would oversubscribe the cores, as the
    Dask nanny's OMP/MKL/OPENBLAS_NUM_THREADS=1 prevents for the numeric libraries."""
    import cv2

    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)


@dataclass(frozen=True)
class _WithInfo:
    """A step's value with small figures for its record."""

    value: object
    info: dict


def _task_cache(out: Path, records: Mapping):
    from capture.app.steps import StepCache

    cache = StepCache(out, autosave=False)
    for rec in sorted(records.values(), key=lambda r: STEP_RANK[r.step]):
        cache.merge(rec.changes)
    cache.changes = {}
    return cache


# =========================================================================== the steps


def trials_of(session, only: str | None) -> tuple[list[str], list[str]]:
    """The trials to track and the dynamic trials to compute kinematics of, for `only`."""
    trials = list(session.trials)
    track = trials if only in (None, "track") else []
    kin = [t for t in trials if t != session.static_trial] if only in (None, "kinematics") else []
    return track, kin


def check_step(session, cache, *, only: str | None):
    """What the graph of the session needs, checked on a worker: the folders can be read and
    ``output/`` written, every video to track exists and opens; returns the trials to track with
    their cameras and detection chunks, and the trials to compute kinematics of."""
    from capture.sources import MultiCameraSource
    from capture.trial_detection import detection_chunks

    out = session.output
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".markerlab-batch-probe-{os.getpid()}"
        probe.write_text("", encoding="utf-8")
        probe.unlink()
    except OSError as exc:
        raise SessionUnreadableError(
            f"Worker {worker_name()} cannot write into {out}: {exc.strerror or exc}. Likely fix: the workers "
            "need write access to every session's output/ folder (docs/batch.md).") from None
    track, kin = trials_of(session, only)
    if only is None:
        track = [session.static_trial] + [t for t in track if t != session.static_trial]
    else:
        for t in kin:
            session.check_trial(t)
    plan = {}
    for trial in track:
        source = MultiCameraSource(session.trial_sources(trial))
        plan[trial] = {"cameras": source.names, "frames": len(source),
                       "chunks": detection_chunks(len(source))}
    return {"track": plan, "kinematics": kin, "static": session.static_trial,
            "calibrate": only in (None, "calibrate", "track")}


def calibrate_step(session, cache, plan, *, only, force):
    """The rig, as ``markerlab run`` gets it (:func:`capture.app.calibrate.session_rig`)."""
    from capture.app.calibrate import session_rig

    return session_rig(session, only=only, cache=cache, progress=False, force=force)


def detect_step(session, cache, plan, rig, *, trial, camera, chunk, force):
    """One chunk of one camera into the trial's detection cache, unless the trial's track step
    is up to date (then ``markerlab run`` would not detect either)."""
    from capture.app.track import detection_arguments, track_inputs
    from capture.trial_detection import detect_chunk

    if not force and cache.fresh(f"track/{trial}", track_inputs(session, trial)):
        return _WithInfo(None, {"frames": 0, "up_to_date": True})
    t0, c0 = time.perf_counter(), time.process_time()
    part = detect_chunk(**detection_arguments(session, trial, rig), camera=camera, chunk=chunk, force=force)
    return _WithInfo(None, {"frames": chunk[1] - chunk[0], "up_to_date": part is None,
                            "detect_seconds": time.perf_counter() - t0,
                            "detect_cpu_seconds": time.process_time() - c0})


def track_step(session, cache, plan, rig, *chunks, trial, force):
    """Triangulation, gap filling and filtering of the trial from its cached detections."""
    from capture.app.track import track_trial

    return track_trial(session, trial, rig, progress=False, force=force, cache=cache, force_detection=False)


def model_step(session, cache, static, *, force):
    """The model calibrated on the static trial (its trajectories, or None: read from output/)."""
    from capture.app.joint_kinematics import calibrate_model

    return calibrate_model(session, static, cache=cache, force=force)


def kinematics_step(session, cache, model, traj, *, trial, force):
    """The joint kinematics of one dynamic trial."""
    from capture.app.joint_kinematics import trial_kinematics

    trial_kinematics(session, trial, model, traj, cache=cache, force=force)
    return None


def report_step(session, cache, records: Mapping):
    """How the run ended (``last_run.json``: the first failure of the session's tasks, if
    any), the camera layout and ``report.html``, as :func:`capture.app.pipeline.run_session`
    ends; returns the session's headline figures (:func:`headline_figures`)."""
    from capture.app.pipeline import _finish, _record_run

    failed = sorted((r for r in records.values() if r.status == "failed"),
                    key=lambda r: (STEP_RANK[r.step], r.key))
    if failed:
        _record_run(session.output, COMMAND, "failed", failed[0].key, failed[0].error)
        try:  # the report of what was done, then the error
            _finish(session, None, cache)
        except (MarkerlabError, OSError) as err:
            log.warning("report not written: %s", err)
    else:
        _record_run(session.output, COMMAND, "ok", None, "")
        _finish(session, None, cache)
    return _WithInfo(None, headline_figures(session))


def headline_figures(session) -> dict:
    """Calibration RMS (px), and per trial its frames, coverage (% of marker samples measured)
    and median marker residual (mm), read from the session's output/ (None where missing)."""
    import json

    def read(path):
        try:
            return json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}

    out = session.output
    figures = {"calibration_rms_px": read(out / "calibration.json").get("rms_px"), "trials": {}}
    for trial in session.trials:
        markers = read(out / trial / "summary.json").get("markers") or {}
        frac = markers.get("measured_fraction")
        figures["trials"][trial] = {"frames": markers.get("frames"),
                                    "coverage_percent": None if frac is None else 100.0 * frac,
                                    "residual_mm_median": (markers.get("residual_mm") or {}).get("median")}
    return figures
