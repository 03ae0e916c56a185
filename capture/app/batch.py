"""``markerlab batch``: many sessions as one Dask task graph, on one machine or a cluster.

The steps are those of ``markerlab run`` (:func:`capture.app.pipeline.run_session`), cut
finer so that the work spreads over the workers (docs/batch.md). Per session:

```
check ──► calibrate ──► detect (trial, camera, chunk) ... ──► track (trial) ──┬──► model ──► kinematics (trial) ──► report
                                                                              └─────────────────────┘
```

* ``check`` (one task): a worker loads the session, checks that it can write ``output/`` and
  that every video opens, and plans the detection chunks of each trial
  (:func:`capture.trial_detection.detection_chunks`, which depends on the trial only).
* ``calibrate`` (one task): :func:`capture.app.calibrate.session_rig`.
* ``detect`` (per trial, camera and chunk of at most
  :data:`capture.trial_detection.CHUNK_FRAMES` frames): :func:`capture.trial_detection.detect_chunk`
  writes the chunk into the trial's detection cache (atomically), so one long trial spreads
  over the workers, and a chunk is the unit of retry and of resumption.
* ``track`` (per trial): :func:`capture.app.track.track_trial`, which finds every chunk in the
  cache, then triangulates, fills and filters.
* ``model`` (one task, on the static trial) and ``kinematics`` (per dynamic trial).
* ``report`` (one task): ``last_run.json``, the camera layout, ``report.html``.

A session of ``T`` trials (one static) and ``C`` cameras, trials of at most
:data:`~capture.trial_detection.CHUNK_FRAMES` frames, is ``1 + 1 + T·C + T + 1 + (T-1) + 1`` tasks.

Large values (a rig, a trial's trajectories, a calibrated model) stay on the workers and go
from the task that made them to the tasks that need them; the detections go through the
session's ``output/`` files. The driver (this process) receives the plan of each session and,
from its report task, the small records of all its tasks (:mod:`capture.app.batch_tasks`); it
is the only writer of ``steps.json`` and ``markerlab.log``, and holds each session's lock
(:class:`capture.app.lock.SessionLock`) while the session is processed. The workers must see
the session folders at the same paths as the driver (a shared file system): this is checked on
every worker before a session's tasks are scheduled.
"""

from __future__ import annotations

import functools
import logging
import os
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from capture.app import batch_tasks as tasks
from capture.app.batch_results import (
    BatchError,
    BatchResult,
    SessionOutcome,
    find_sessions,
    write_summary,
)
from capture.app.batch_tasks import STEP_RANK, SessionRef, TaskResult
from capture.app.steps import StepCache, markerlab_version
from kinematics.validation import MarkerlabError

__all__ = ["BatchError", "BatchResult", "SessionOutcome", "find_sessions", "run_batch"]

log = logging.getLogger("markerlab")

#: Each session's log (``output/markerlab.log``, as the command line writes it for ``markerlab run``).
LOG_FILE = "markerlab.log"

#: Retries of a task that raised an unexpected error (a worker that dies is handled by the
#: scheduler, which runs its tasks again elsewhere).
RETRIES = 2

# =========================================================================== the driver


@dataclass
class _Job:
    """One session in the driver."""

    index: int
    outcome: SessionOutcome
    ref: SessionRef
    session: object = None
    lock: object = None
    check: object = None
    report: object = None
    pending: set = field(default_factory=set)
    tasks: int = 0
    t0: float = 0.0
    finished: bool = False


def run_batch(sessions: Sequence, *, scheduler: str | None = None, workers: int | None = None,
              only: str | None = None, force: bool = False, processing: dict | None = None,
              summary=None, progress: bool = True, client=None, retries: int = RETRIES,
              say: Callable[[str], None] | None = None) -> BatchResult:
    """Process many sessions on Dask: ``markerlab run``'s steps as one task graph.

    Parameters
    ----------
    sessions : sequence of str or Path
        Session folders, folders of sessions, or text files listing them (:func:`find_sessions`).
    scheduler : str, optional
        A Dask scheduler's address (``tcp://host:8786``) or scheduler file (``.json``);
        None starts a local cluster of `workers` processes on this machine.
    workers : int, optional
        Worker processes of the local cluster (default: the cores); ignored with `scheduler`.
    only : {None, "calibrate", "track", "kinematics"}
        One step only, as ``markerlab run --only``.
    force : bool
        Rerun every step even if up to date.
    processing : dict, optional
        Fields of :class:`capture.app.session.Processing` (``min_cameras``, ``max_gap``,
        ``cutoff``) for every session.
    summary : str or Path, optional
        Where to write ``batch_summary.json`` (and ``.csv`` beside it); None writes none.
    progress : bool
        A progress bar over the whole batch (tasks done / total, sessions done).
    client : distributed.Client, optional
        Run on this client's cluster (then `scheduler` and `workers` are ignored).
    retries : int
        Retries of a task that raised an unexpected error.
    say : callable, optional
        Called with a line per session finished, and the dashboard address (default: log).

    Returns
    -------
    BatchResult
        ``.ok`` is True when every session succeeded.
    """
    if only not in (None, "calibrate", "track", "kinematics"):
        raise BatchError(f"--only must be calibrate, track or kinematics, got {only!r}.")
    roots = find_sessions(sessions)
    say = say or log.info
    t0 = time.perf_counter()
    own_client = client is None
    cluster = None
    if own_client:
        client, cluster = _connect(scheduler, workers)
    try:
        result = BatchResult([], scheduler=str(client.scheduler.address),
                             workers=len(client.nthreads()),
                             dashboard=_dashboard(client))
        if result.dashboard:
            say(f"Dask dashboard: {result.dashboard}")
        driver = _Driver(client, roots, SessionRef("", dict(processing or {}), only, force), retries, progress,
                         say, result, summary)
        driver.run()
        result.seconds = time.perf_counter() - t0
        if summary is not None:
            result.summary = write_summary(summary, result)
        return result
    finally:
        if own_client:
            client.close()
            if cluster is not None:
                cluster.close()


def _connect(scheduler: str | None, workers: int | None):
    """A client of the scheduler given, or of a new local cluster (one thread per worker)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise BatchError("markerlab batch needs Dask: pip install 'markerlab[batch]' (dask[distributed]).") \
            from None
    if scheduler:
        try:
            if scheduler.endswith(".json") and Path(scheduler).is_file():
                return Client(scheduler_file=scheduler, timeout="30s"), None
            return Client(scheduler, timeout="30s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise BatchError(f"Cannot reach the Dask scheduler {scheduler}: {exc}. Likely fix: start it "
                             "(`dask scheduler`) and give its address, tcp://HOST:8786.") from None
    n = int(workers) if workers else (os.cpu_count() or 1)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":8787",
                           silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def _dashboard(client) -> str:
    """The scheduler's dashboard address ("" without one), with a hint when its plots need bokeh."""
    import importlib.util

    try:
        if not client.scheduler_info().get("services", {}).get("dashboard"):
            return ""
        link = client.dashboard_link
    except (AttributeError, KeyError, ValueError):
        return ""
    return link if importlib.util.find_spec("bokeh") is not None else f"{link} (pip install bokeh for its plots)"


class _Driver:
    """Submits each session's tasks as the session starts, follows them, ends the session."""

    def __init__(self, client, roots, options: SessionRef, retries, progress, say, result, summary):
        from distributed import as_completed

        self.client, self.roots, self.options = client, roots, options
        self.retries, self.say, self.result, self.summary = retries, say, result, summary
        self.token = uuid.uuid4().hex[:8]
        self.count = 0
        self.done = as_completed([], with_results=False)
        self.owner: dict = {}            # future key -> job
        self.jobs = [_Job(i, SessionOutcome(root), SessionRef(str(root), options.processing, options.only,
                                                              options.force)) for i, root in enumerate(roots)]
        result.sessions = [j.outcome for j in self.jobs]
        self.queue = list(self.jobs)
        self.active: list[_Job] = []
        self.unreadable = self._unreadable()
        self._counted = (-1e9, 4)
        self.bar = None
        if progress:
            from kinematics.progress import progress_bar

            self.bar = progress_bar(total=0, desc="markerlab batch", unit="task")

    # ------------------------------------------------------------------ loop
    def run(self) -> None:
        try:
            self._start_more()
            for fut in self.done:
                job = self.owner.pop(fut.key, None)
                self.result.tasks += 1
                if self.bar is not None:
                    self.bar.update(1)
                if job is None:
                    continue
                job.pending.discard(fut)
                if fut is job.check:
                    self._checked(job, fut)
                elif fut is job.report:
                    self._reported(job, fut)
                self._start_more()
        except BaseException as exc:
            for job in list(self.active):
                self._abandon(job, exc)
            raise
        finally:
            if self.bar is not None:
                self.bar.close()

    def _limit(self) -> int:
        """Sessions in flight: enough to keep every worker busy while a session calibrates
        (the workers counted again every 10 s: an adaptive cluster grows and shrinks)."""
        now = time.monotonic()
        if now - self._counted[0] > 10.0:
            try:
                n = len(self.client.nthreads())
            except (OSError, ValueError):
                n = 1
            self._counted = (now, max(4, 2 * n))
        return self._counted[1]

    def _start_more(self) -> None:
        while self.queue and len(self.active) < self._limit():
            self._start(self.queue.pop(0))
        if self.bar is not None:
            ended = [j for j in self.jobs if j.finished]
            failed = sum(not j.outcome.ok for j in ended)
            self.bar.set_postfix_str(f"sessions {len(ended)}/{len(self.jobs)} done, {failed} failed")

    # ------------------------------------------------------------------ one session
    def _start(self, job: _Job) -> None:
        from capture.app.lock import SessionLock
        from capture.app.session import load_session

        out = job.outcome
        out.started = time.time()
        job.t0 = time.perf_counter()
        try:
            session = load_session(job.ref.root)
            if job.ref.processing:
                session = session.with_processing(**job.ref.processing)
            _check_cutoff(session)
            out.name = session.name
            if job.ref.root in self.unreadable:
                raise tasks.SessionUnreadableError(self.unreadable[job.ref.root])
            job.session = session
            job.lock = SessionLock(session.output, command=tasks.COMMAND)
            job.lock.__enter__()
        except tasks.SESSION_ERRORS as exc:
            job.lock = None
            self._fail(job, "load", str(exc))
            return
        self.active.append(job)
        job.check = self._submit(job, "check", "check", (), functools.partial(tasks.check_step, only=job.ref.only))

    def _checked(self, job: _Job, fut) -> None:
        res = self._result(job, fut)
        if res is None:
            return
        failures = res.failures
        if failures:
            job.outcome.records = res.records
            self._fail(job, failures[0].key, failures[0].error, res.records)
            return
        self._submit_graph(job, res)

    def _submit_graph(self, job: _Job, check) -> None:
        """The session's tasks after the check (see the module docstring)."""
        ref, plan = job.ref, check.value
        p = functools.partial
        cal = None
        if plan["calibrate"]:
            cal = self._submit(job, "calibrate", "calibrate", (check,),
                               p(tasks.calibrate_step, only=ref.only, force=ref.force))
        tracked = {}
        for trial, tp in plan["track"].items():
            chunks = [self._submit(job, "detect", f"detect/{trial}/{cam}/{s}-{e}", (check, cal),
                                   p(tasks.detect_step, trial=trial, camera=cam, chunk=(s, e), force=ref.force))
                      for cam in tp["cameras"] for s, e in tp["chunks"]]
            tracked[trial] = self._submit(job, "track", f"track/{trial}", (check, cal, *chunks),
                                          p(tasks.track_step, trial=trial, force=ref.force))
        last = [cal] if cal is not None else [check]
        last += list(tracked.values())
        if plan["kinematics"]:
            static = tracked.get(plan["static"])
            model = self._submit(job, "model", "model", (static,) if static is not None else (check,),
                                 p(_model_from, work=tasks.model_step, with_static=static is not None,
                                   force=ref.force))
            last.append(model)
            for trial in plan["kinematics"]:
                traj = tracked.get(trial)
                up = (model, traj) if traj is not None else (model,)
                last.append(self._submit(job, "kinematics", f"kinematics/{trial}", up,
                                         p(_kinematics_from, trial=trial, with_traj=traj is not None,
                                           force=ref.force)))
        job.report = self._submit(job, "report", "report", tuple(last), tasks.report_step)

    def _submit(self, job: _Job, step: str, key: str, upstream: tuple, work: Callable):
        self.count += 1
        dask_key = f"{step}-{self.token}-{job.index}-{self.count}"
        priority = (len(self.jobs) - job.index) * 10 + STEP_RANK[step]
        fut = self.client.submit(tasks.run_task, key, step, job.ref, tuple(u for u in upstream if u is not None),
                                 work, key=dask_key, retries=self.retries, priority=priority, pure=False)
        self.owner[fut.key] = job
        job.pending.add(fut)
        job.tasks += 1
        if self.bar is not None:
            self.bar.total += 1
        self.done.add(fut)
        return fut

    def _result(self, job: _Job, fut) -> TaskResult | None:
        """The future's result; on an error (after its retries) the session fails with it."""
        if fut.status == "finished":
            return fut.result()
        exc = fut.exception() if fut.status == "error" else None
        reason = f"{type(exc).__name__}: {exc}" if exc is not None else f"task {fut.key} was {fut.status}"
        self._fail(job, "task", reason)
        return None

    def _reported(self, job: _Job, fut) -> None:
        res = self._result(job, fut)
        if res is not None:
            self._finish(job, res)

    def _finish(self, job: _Job, res: TaskResult) -> None:
        """The session's records: steps.json, markerlab.log, its outcome; then the lock."""
        out, session = job.outcome, job.session
        records = res.records
        out.records = records
        cache = StepCache(session.output, autosave=False)
        for rec in sorted(records.values(), key=lambda r: STEP_RANK[r.step]):
            cache.merge(rec.changes)
        cache.save()
        self._write_log(job, records)
        for rec in records.values():
            out.step_seconds[rec.step] = out.step_seconds.get(rec.step, 0.0) + rec.seconds
        report = records.get("report")
        out.figures = report.info if report is not None else {}
        failures = res.failures
        if failures:
            out.status, out.step, out.error = "failed", failures[0].key, failures[0].error
        else:
            out.status = "ok"
        self._end(job)

    def _fail(self, job: _Job, step: str, error: str, records: dict | None = None) -> None:
        """The session failed before its report task (it could not be loaded or checked, or a
        task raised after its retries): record it in the session, as run_session does."""
        out = job.outcome
        out.status, out.step, out.error = "failed", step, error
        if job.session is not None and job.lock is not None:
            from capture.app.pipeline import _finish, _record_run

            _record_run(job.session.output, tasks.COMMAND, "failed", step, error)
            self._write_log(job, records or {}, extra=[f"ERROR {tasks.COMMAND}: error: {error}"])
            try:
                _finish(job.session, None, StepCache(job.session.output))
            except (MarkerlabError, OSError) as err:
                log.warning("%s: report not written: %s", job.outcome.path, err)
        self._end(job)

    def _abandon(self, job: _Job, exc: BaseException) -> None:
        """The batch stopped (interrupted) while `job` was in flight."""
        from capture.app.pipeline import _record_run

        self.client.cancel(list(job.pending))
        status = "interrupted" if not isinstance(exc, Exception) else "failed"
        _record_run(job.session.output, tasks.COMMAND, status, None, f"{type(exc).__name__}: {exc}")
        job.outcome.status, job.outcome.step, job.outcome.error = "failed", "", status
        self._release(job)

    def _end(self, job: _Job) -> None:
        out = job.outcome
        out.seconds = time.perf_counter() - job.t0
        out.tasks = job.tasks
        job.finished = True
        if job.pending:
            self.client.cancel(list(job.pending))
            for f in job.pending:
                self.owner.pop(f.key, None)
            job.pending.clear()
        self._release(job)
        job.check = job.report = None
        self.say(_line(out))
        if self.summary is not None:
            try:
                write_summary(self.summary, self.result)
            except OSError as exc:
                log.warning("could not write %s: %s", self.summary, exc)

    def _release(self, job: _Job) -> None:
        if job in self.active:
            self.active.remove(job)
        if job.lock is not None:
            job.lock.__exit__(None, None, None)
            job.lock = None

    def _write_log(self, job: _Job, records: dict, extra: Sequence[str] = ()) -> None:
        """Append the tasks' log lines (graph order) to the session's ``output/markerlab.log``."""
        lines = [f"{time.strftime('%Y-%m-%d %H:%M:%S')} INFO markerlab {markerlab_version()} batch: session "
                 f"{job.session.path}"]
        for rec in sorted(records.values(), key=lambda r: (STEP_RANK[r.step], r.started)):
            lines += rec.log
        lines += list(extra)
        try:
            with open(job.session.output / LOG_FILE, "a", encoding="utf-8") as fh:
                fh.write("\n".join(lines) + "\n")
        except OSError as exc:
            log.warning("could not write the log of %s: %s", job.session.path, exc)

    def _unreadable(self) -> dict:
        """Sessions some worker cannot read: ``{root: reason}`` (checked on every worker)."""
        roots = [str(r) for r in self.roots]
        try:
            seen = self.client.run(_cannot_read, roots)
        except (OSError, ValueError):
            return {}
        bad: dict = {}
        for worker, missing in seen.items():
            for root, why in missing.items():
                bad.setdefault(root, []).append(f"{worker} ({why})")
        return {root: (f"The session folder {root} cannot be read by the Dask worker(s) {', '.join(w)}. "
                       "Likely fix: every worker must see the session folders at the same path as the "
                       "machine running `markerlab batch` (a shared file system; docs/batch.md).")
                for root, w in bad.items()}


def _cannot_read(roots: Sequence[str]) -> dict:
    """On a worker: the roots it cannot read, with the reason."""
    import socket

    out = {}
    for root in roots:
        try:
            os.listdir(root)
            (Path(root) / "session.toml").stat()
        except OSError as exc:
            out[root] = f"{socket.gethostname()}: {exc.strerror or exc}"
    return out


def _model_from(session, cache, *values, work, with_static, force):
    static = values[0] if with_static else None
    return work(session, cache, static, force=force)


def _kinematics_from(session, cache, model, *values, trial, with_traj, force):
    return tasks.kinematics_step(session, cache, model, values[0] if with_traj else None, trial=trial, force=force)


def _check_cutoff(session) -> None:
    cutoff = session.processing.cutoff
    if cutoff is not None and cutoff >= session.rate / 2:
        raise MarkerlabError(f"The low-pass cut-off {cutoff:g} Hz is not below half the {session.rate:g} Hz "
                             f"frame rate of {session.path}. Likely fix: a lower --cutoff (or --cutoff 0: no "
                             "filter).")


def _line(out: SessionOutcome) -> str:
    """One line per finished session for the console."""
    from capture.app.text import fmt_number

    row = out.row()
    if out.ok:
        return (f"{out.path}: ok in {out.seconds:.1f} s (calibration {fmt_number(row['calibration_rms_px'])} px, "
                f"coverage {fmt_number(row['coverage_percent'])} %, residual {fmt_number(row['residual_mm_median'])}"
                " mm)")
    return f"{out.path}: FAILED at {out.step or 'start'}: {out.error}"
