"""The pipeline's time offsets: which offsets correct the calibration and each trial, and what
the outputs say about them.

Cameras that are not synchronised expose their frame k at ``k / rate + offset_c``. The
pipeline corrects a constant offset per camera (against the first camera) by resampling each
camera's 2D tracks to the common instants (:func:`calibration.interpolation.resample_observations`):

- **calibrate**: the offsets given in session.toml (``[cameras] time_offsets``, seconds), or
  else estimated from the calibration board's motion
  (:func:`calibration.synchronisation.estimate_time_offsets`, inside
  :func:`calibration.rig_calibration.calibrate_rig`). Board footage filmed as a time-lapse
  cannot be interpolated in time; the offsets are then left to the trials.
  ``calibration.json`` holds them (``time_offsets``, :meth:`TimeOffsets.as_dict`).
- **track**: the offsets given in session.toml; else the board's, when it timed every camera;
  else, for a trial with movement, estimated from the trial's own markers with the calibrated
  rig (:func:`capture.synchronisation.estimate_offsets_from_markers`, on the tag centres); a
  static trial tells no offset (its markers hardly move), and is corrected by what the board
  gave, if anything. The trial's ``summary.json`` holds the offsets used (``time_offsets``).

Warnings name each desynchronised camera with its offset and standard error, and each camera
whose offset could not be estimated, with the figures (:meth:`TimeOffsets.warnings`).

Conventions (docs/conventions.md): seconds; pixels; NaN = not seen.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from kinematics.validation import MarkerlabError

__all__ = ["calibration_synchronisation", "calibration_timing", "synchronise_trial"]

log = logging.getLogger("markerlab")

#: Key of the offsets in ``calibration.json`` and in a trial's ``summary.json``.
KEY = "time_offsets"


def calibration_timing(session) -> dict:
    """The synchronisation arguments of :func:`calibration.rig_calibration.calibrate_rig` for
    the session: ``time_offsets`` (the given offsets, or "estimate") and the calibration
    frames' ``times`` (``[cameras] calibration_times``) or ``rate``."""
    from capture.app.session import read_frame_times

    timing = {"time_offsets": dict(session.time_offsets) if session.time_offsets else "estimate"}
    if session.calibration_times is not None:
        timing["times"] = read_frame_times(session.calibration_times)
    else:
        timing["rate"] = session.rate
    return timing


def calibration_synchronisation(report) -> dict:
    """What ``calibration.json`` says of the offsets of a :class:`RigCalibrationReport`:
    ``{"time_offsets": TimeOffsets.as_dict() or None, "warnings": [...]}``.

    The warnings are the report's. When the board's footage timed no camera (a time-lapse,
    a board held still) its notes are logged rather than warned about: the trials' markers
    then time the cameras, and their summaries say what they found.
    """
    offsets = report.time_offsets
    warnings = list(report.warnings)
    if offsets is None:
        return {KEY: None, "warnings": warnings}
    if offsets.method == "board" and not offsets.estimable[1:].any():
        for note in offsets.notes:
            log.info("calibrate: %s", note)
        log.info("calibrate: the calibration footage cannot time the cameras; the trials' markers will")
        warnings = [w for w in warnings if w not in offsets.notes]
    else:
        log.info("calibrate: %s", offsets.summary())
    return {KEY: offsets.as_dict(), "warnings": warnings}


def _board_offsets(calibration_file: Path, cameras):
    """The board's offsets in the ``calibration.json`` beside `calibration_file`, when they
    timed every one of `cameras` (in that order); else None."""
    from calibration.synchronisation import SynchronisationError, TimeOffsets

    try:
        data = json.loads(Path(calibration_file).with_name("calibration.json").read_text(encoding="utf-8"))
        offsets = TimeOffsets.from_dict(data[KEY])
    except (OSError, ValueError, KeyError, TypeError, SynchronisationError):
        return None
    if list(offsets.cameras) != list(cameras) or offsets.method == "given":
        return None
    return offsets


def _centres(labels) -> np.ndarray:
    """Columns of the points that are not tag corners (tag centres, spheres)."""
    return np.array([not (len(lab) > 3 and lab[-3:-1] == "_c" and lab[-1] in "0123") for lab in labels])


def synchronise_trial(session, trial: str, observations, labels, cameras, rig, calibration_file):
    """A trial's 2D observations at the common instants, and what the trial's summary says.

    Parameters
    ----------
    session : capture.app.session.Session
    trial : str
    observations : ndarray of shape (n_cams, n_frames, n_points, 2)
        Each camera's detections, pixels; NaN = not seen.
    labels : sequence of str
        The points' labels (tag centres ``L``, corners ``L_c0``...).
    cameras : sequence of str
        Camera names of the first axis, in rig order.
    rig : CameraRig
        The calibrated cameras, in that order.
    calibration_file : Path
        The calibration the trial is tracked with (``calibration.json`` beside it holds the
        board's offsets).

    Returns
    -------
    observations : ndarray of shape (n_cams, n_frames, n_points, 2)
        Resampled where an offset is corrected (NaN where a track cannot be interpolated: its
        first or last frame, a gap), else the input.
    summary : dict or None
        ``TimeOffsets.as_dict()`` with ``"warnings"`` (for the markers' estimate or given
        offsets) and ``"source"``; None when nothing could time the cameras.
    """
    from calibration.interpolation import resample_observations
    from calibration.synchronisation import SynchronisationError, TimeOffsets
    from capture.synchronisation import estimate_offsets_from_markers

    names = list(cameras)
    rate = session.rate
    offsets, source = None, None
    static = trial == session.static_trial
    if session.time_offsets:
        offsets, source = TimeOffsets.given(names, dict(session.time_offsets), rate), "session.toml"
    else:
        board = _board_offsets(calibration_file, names)
        if board is not None and (static or board.estimable.all()):
            offsets, source = board, "calibration"
        elif not static and observations.shape[1] >= 3:
            keep = _centres(labels)
            try:
                offsets = estimate_offsets_from_markers(rig, observations[:, :, keep], rate)
                source = f"markers of {trial}"
            except SynchronisationError as exc:
                log.warning("track %s: the markers cannot time the cameras: %s", trial, exc)
                return observations, None
        elif board is not None:
            offsets, source = board, "calibration"
    if offsets is None:
        return observations, None
    summary = {**offsets.as_dict(), "source": source,
               "warnings": offsets.warnings() if source != "calibration" else []}
    for w in summary["warnings"]:
        log.warning("track %s: %s", trial, w)
    if not np.any(offsets.correction_s):
        return observations, summary
    try:
        out = resample_observations(observations, rate, offsets)
    except MarkerlabError as exc:
        log.warning("track %s: the observations cannot be resampled (%s); they are used as recorded",
                    trial, exc)
        return observations, summary
    log.info("track %s: 2D tracks resampled to the common instants (%s: %s ms)", trial, source,
             ", ".join(f"{n} {1e3 * o:+.2f}" for n, o in zip(names, offsets.correction_s)))
    return out, summary
