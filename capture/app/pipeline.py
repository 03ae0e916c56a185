"""The session pipeline: calibrate the cameras, track every trial, compute joint kinematics.

Steps and their outputs (all under the session's ``output/`` folder, every file written
atomically: temporary file + rename):

1. **calibrate** (:func:`calibrate_session`): the cameras' intrinsics and poses from the
   calibration footage and the floor-board stills in one bundle adjustment
   (:func:`calibration.rig_calibration.calibrate_rig` with ``floor_views``: the floor board
   sets the lab frame) -> ``calibration.toml`` (anipose format,
   lab metres, ``[metadata] units = "m"``), ``calibration.json`` (errors per camera),
   ``camera_layout.png``, ``calibration_errors.png``.
2. **track** (:func:`track_trial`), per trial: marker detection in every frame of every
   camera (:func:`capture.trial_detection.detect_trial`, cached in
   ``<trial>/detections/``), triangulation (:func:`capture.triangulation.triangulate`),
   gap filling (cubic spline for short gaps, rigid-body fill inside each tag and cluster),
   zero-lag low-pass (:func:`capture.filtering.lowpass`) -> ``<trial>/markers.c3d``,
   ``.trc`` (millimetres), ``.csv`` (metres), ``<trial>/summary.json`` (markers found per
   frame, residuals, gaps), ``<trial>/marker_quality.png``, ``<trial>/reprojection.png``.
3. **kinematics** (:func:`kinematics_session`): the model is calibrated on the static trial
   (CAST, Cappozzo et al. 1995; :meth:`kinematics.model.Model.calibrate`) ->
   ``model_calibration.toml``; for every dynamic trial the segment poses, joint angles
   (degrees in the files) and joint translations -> ``<trial>/angles.mot``, ``angles.csv``,
   ``poses.npz``, the ``kinematics`` part of ``summary.json``, ``<trial>/angles.png``.
4. **report**: ``report.html`` (:mod:`capture.app.report`), rebuilt after every run.

Before the first step, every recording the run will read is opened and checked
(:func:`capture.app.preflight.preflight`: image sizes against the calibration, frame counts,
incomplete files), so that a mistake in them stops the run before any work.

The steps live in their own modules, which ``markerlab run`` (:func:`run_session`) and
``markerlab batch`` (:mod:`capture.app.batch`) both call: :mod:`capture.app.steps` (the step
record), :mod:`capture.app.calibrate`, :mod:`capture.app.track`,
:mod:`capture.app.joint_kinematics`. Every name of ``__all__`` is importable from here.

Resuming
--------
Each finished step is recorded in ``output/steps.json`` with a fingerprint of its inputs
(sizes and modification times of the files it read, and the parameters it used) and the
list of files it wrote. A rerun skips a step whose fingerprint is unchanged and whose
outputs all still exist; anything else runs again, and so do the steps downstream of it
(their fingerprints include their inputs' files). Detection is additionally cached per
camera by :mod:`capture.trial_detection`.

Units and conventions: lab metres inside (docs/conventions.md), millimetres in C3D/TRC,
degrees in angle files and reports; NaN = missing.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from capture.app.calibrate import _load_rig, calibrate_session, draw_layout, session_rig
from capture.app.joint_kinematics import (
    Kinematics,
    compute_kinematics,
    kinematics_from_files,
    kinematics_session,
    load_calibrated_model,
    read_markers,
    write_kinematics,
)
from capture.app.lock import SessionLock
from capture.app.steps import (
    PipelineError,
    StepCache,
    file_fingerprint,
    markerlab_version,
    write_json,
)
from capture.app.track import marker_summary, process_markers, track_trial
from kinematics.validation import MarkerlabError

__all__ = [
    "PipelineError",
    "StepCache",
    "Kinematics",
    "calibrate_session",
    "compute_kinematics",
    "draw_layout",
    "file_fingerprint",
    "kinematics_from_files",
    "kinematics_session",
    "load_calibrated_model",
    "marker_summary",
    "markerlab_version",
    "process_markers",
    "read_markers",
    "run_session",
    "track_trial",
    "write_json",
    "write_kinematics",
]

log = logging.getLogger("markerlab")


def run_session(session, *, only: str | None = None, trials: Sequence[str] | None = None,
                progress: bool = True, force: bool = False, calibration=None,
                on_step: Callable[[str], None] | None = None) -> dict:
    """Run the pipeline on a session: calibrate, track, kinematics, report.

    Parameters
    ----------
    session : capture.app.session.Session
    only : {"calibrate", "track", "kinematics"}, optional
        Run one step only (the earlier steps' outputs must exist).
    trials : sequence of str, optional
        Trials to track and process (default: all; the static trial is always tracked
        before kinematics).
    progress : bool
        Progress bars.
    force : bool
        Rerun steps even when up to date.
    calibration : str or Path, optional
        Use this calibration file instead of calibrating.
    on_step : callable, optional
        Called with each step name as it starts.

    Returns
    -------
    dict
        ``{"rig": CameraRig, "trajectories": {trial: MarkerTrajectories},
        "kinematics": {trial: Kinematics}, "report": Path, "seconds": {step: float}}``.

    Raises
    ------
    SessionLockedError
        Another run holds the session's lock (:mod:`capture.app.lock`): one run per session
        at a time.
    """
    if only not in (None, "calibrate", "track", "kinematics"):
        raise PipelineError(f"--only must be calibrate, track or kinematics, got {only!r}.")
    chosen = list(session.trials) if trials is None else list(trials)
    if only in (None, "track"):  # every video is there before anything runs
        for t in set(chosen) | ({session.static_trial} if only is None else set()):
            session.trial_sources(t)
    else:
        for t in chosen:
            session.check_trial(t)
    with SessionLock(session.output, command=f"markerlab {only or 'run'}"):
        return _run_locked(session, only, chosen, calibration, progress=progress, force=force,
                           on_step=on_step)


def _run_locked(session, only, chosen, calibration, *, progress, force, on_step) -> dict:
    """:func:`run_session` once the session's lock is held."""
    out = session.output
    cache = StepCache(out)
    seconds: dict[str, float] = {}
    result = {"rig": None, "trajectories": {}, "kinematics": {}, "seconds": seconds}

    current = {"step": None}
    command = f"markerlab {only or 'run'}"

    def step(name):
        current["step"] = name
        if on_step is not None:
            on_step(name)
        return time.perf_counter()

    try:
        rig = _run_steps(session, only, chosen, calibration, cache, result, step, progress=progress,
                         force=force)
    except MarkerlabError as exc:
        _record_run(out, command, "failed", current["step"], str(exc))
        try:  # the report of what was done, then the error
            _finish(session, None, cache)
        except (MarkerlabError, OSError) as err:
            log.warning("report not written: %s", err)
        raise
    except BaseException as exc:  # interrupted, terminated, or a defect: said in the next report
        _record_run(out, command, "interrupted" if not isinstance(exc, Exception) else "failed",
                    current["step"], f"{type(exc).__name__}: {exc}" if isinstance(exc, Exception) else "")
        raise
    t = step("report")
    _record_run(out, command, "ok", None, "")
    result["report"] = _finish(session, rig, cache)
    seconds["report"] = time.perf_counter() - t
    return result


def _record_run(out: Path, command: str, status: str, step: str | None, error: str) -> None:
    """``output/last_run.json``: how the run ended (``ok``, ``failed`` or ``interrupted``), in
    which step and why; the report shows it."""
    from capture.app.report import LAST_RUN_FILE

    try:
        write_json(out / LAST_RUN_FILE, {"status": status, "command": command, "step": step,
                                         "error": error, "finished": time.time()})
    except OSError as exc:
        log.warning("could not record how the run ended in %s: %s", out / LAST_RUN_FILE, exc)


def _run_steps(session, only, chosen, calibration, cache, result, step, *, progress, force):
    """The steps of :func:`run_session`; returns the rig (or None)."""
    from capture.app.preflight import preflight

    seconds, out = result["seconds"], session.output
    rig = None
    order = []
    if only in (None, "track"):
        order = [session.static_trial] + [x for x in chosen if x != session.static_trial] \
            if only is None or session.static_trial in chosen else chosen
    if only in (None, "calibrate", "track"):
        t = step("check")
        given = None
        if calibration is not None:
            given = Path(calibration)
        elif only == "track" and (out / "calibration.toml").is_file():
            given = out / "calibration.toml"
        if given is not None:
            rig = session_rig(session, only=only, calibration=given)
        preflight(session, order, calibrate=given is None, rig=rig, rig_file=given,
                  common_frames=session.processing.common_frames)
        seconds["check"] = time.perf_counter() - t
        t = step("calibrate")
        if rig is None:
            rig = session_rig(session, only=only, cache=cache, progress=progress, force=force)
        seconds["calibrate"] = time.perf_counter() - t
        result["rig"] = rig
    if only in (None, "track"):
        t = step("track")
        for trial in order:
            result["trajectories"][trial] = track_trial(session, trial, rig, progress=progress, force=force,
                                                        cache=cache, calibration_file=calibration)
        seconds["track"] = time.perf_counter() - t
    if only in (None, "kinematics"):
        t = step("kinematics")
        dynamic = [x for x in chosen if x != session.static_trial]
        result["kinematics"] = kinematics_session(session, dynamic, result["trajectories"], cache=cache,
                                                  force=force)
        seconds["kinematics"] = time.perf_counter() - t
    return rig


def _finish(session, rig, cache) -> Path:
    """Camera layout (when there is a calibration) and report.html from what output/ holds."""
    from capture.app.report import write_report

    calib = session.output / "calibration.toml"
    if rig is None and calib.is_file():
        try:
            rig = _load_rig(calib, session)
        except MarkerlabError:
            rig = None
    if rig is not None:
        draw_layout(session, rig, cache=cache)
    return write_report(session)
