"""Step 2, track: one trial's markers, detected, triangulated, gap-filled and filtered.

:func:`track_trial` runs marker detection in every frame of every camera
(:func:`capture.trial_detection.detect_trial`, cached in ``<trial>/detections/``), triangulation
(:func:`capture.triangulation.triangulate`), gap filling (cubic spline for short gaps,
rigid-body fill inside each tag and cluster) and a zero-lag low-pass
(:func:`capture.filtering.lowpass`) -> ``<trial>/markers.c3d``, ``.trc`` (millimetres),
``.csv`` (metres), ``<trial>/summary.json`` (markers found per frame, residuals, gaps),
``<trial>/tracking.npz``, ``<trial>/marker_quality.png``, ``<trial>/reprojection.png``; the
filling, filtering and summary every kind of marker shares are in
:mod:`capture.app.marker_processing`. A session of identical spheres (``markers.kind =
"spheres"``) is detected, reconstructed and labelled by
:func:`capture.app.track_spheres.track_spheres` instead, into the same files.
Unsynchronised cameras: each camera's detections are resampled to the common instants before
triangulation, with the time offsets of :func:`capture.app.synchronisation.synchronise_trial`.

The trial's sources are opened through :func:`capture.app.preflight.trial_source` (frame counts
checked, or the common frames used with ``Processing.common_frames``). After triangulation every
camera is checked (:func:`capture.app.camera_checks.check_cameras`): one that detected nothing
or little, whose detections the others do not confirm, or whose reprojection RMS is far above
its calibration's is warned about by name and flagged in ``summary.json`` (``cameras``).

Units: lab metres inside (docs/conventions.md), millimetres in C3D/TRC; NaN = missing.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from capture.app.marker_processing import marker_summary, process_markers
from capture.app.marker_processing import read_tracked as _read_tracked
from capture.app.marker_processing import residual_m as _residual_m
from capture.app.marker_processing import tag_groups as _tag_groups
from capture.app.marker_processing import triangulate_frames as _triangulate_frames
from capture.app.steps import (
    PipelineError,
    StepCache,
    _update_summary,
    calibration_path,
    file_fingerprint,
)
from capture.app.text import fmt_number
from capture.trajectories import MarkerTrajectories, atomic_write

__all__ = ["camera_masks", "detection_arguments", "marker_summary", "process_markers", "track_inputs",
           "track_trial"]

log = logging.getLogger("markerlab")

#: The static trial's full-frame searches are completed by a search at this many times the
#: image's size (``TrialDetectionSettings.search_upsample``): a landmark tag seen edge-on and
#: far (12 x 25 px) is then decoded, at a few tens of milliseconds per searched frame.
STATIC_SEARCH_UPSAMPLE = 3


def camera_masks(used: np.ndarray, cameras: Sequence[str], rig_order: Sequence[str]) -> np.ndarray:
    """C3D camera masks: bit k set where camera k of the rig (its order) gave a view.

    Parameters
    ----------
    used : ndarray of bool of shape (n_cams, n_frames, n_points)
        Which camera's view each triangulated point used (``Triangulation.used``).
    cameras : sequence of str
        The cameras of the first axis of `used`.
    rig_order : sequence of str
        The rig's camera names in order: the bit of each camera (C3D has 7 camera bits, so
        cameras after the seventh have none).

    Returns
    -------
    ndarray of int of shape (n_frames, n_points)
        0..127; 0 where no camera saw the point.
    """
    order = list(rig_order)
    masks = np.zeros(used.shape[1:], dtype=np.int64)
    for k, name in enumerate(cameras):
        bit = order.index(name)
        if bit < 7:
            masks |= used[k].astype(np.int64) << bit
    return masks



def track_inputs(session, trial: str, calibration_file=None) -> dict:
    """What the track step of `trial` depends on, as recorded in ``steps.json``: the
    fingerprints of its videos and of the calibration file, the marker set and the processing
    parameters that change results (not the number of workers).

    Parameters
    ----------
    session : capture.app.session.Session
    trial : str
    calibration_file : str or Path, optional
        The calibration the trial is tracked with (default ``output/calibration.toml``).
    """
    sources = session.trial_sources(trial)
    calib_file = calibration_path(session, calibration_file)
    return {"videos": {c: file_fingerprint(p) for c, p in sources.items()},
            "calibration": file_fingerprint(calib_file), "markers": session.marker_spec,
            "processing": session.processing_spec,
            **({"time_offsets": session.time_offsets} if session.time_offsets else {})}


def detection_arguments(session, trial: str, rig) -> dict:
    """The arguments of :func:`capture.trial_detection.detect_trial` for `trial`: its sources,
    the tags and colours worn in it, the dictionary, the cameras (for the edge fit) and the
    cache folder. The sources are checked as the run's preflight checks them. The static
    trial, short and the one that must show every landmark, is also searched at
    :data:`STATIC_SEARCH_UPSAMPLE` times its resolution for tags too small to decode.
    :func:`track_trial` and the batch graph's detection chunks
    (:func:`capture.trial_detection.detect_chunk`) both use them, so they share one cache."""
    from capture.app.preflight import trial_source

    sources = trial_source(session, trial, common_frames=session.processing.common_frames)
    args = {"sources": sources, "marker_set": session.worn(session.marker_set, trial),
            "dictionary": session.dictionary, "out": session.output / trial,
            "colours": session.worn(session.colours, trial) or None, "cameras": rig}
    if trial == session.static_trial:
        args["search_upsample"] = STATIC_SEARCH_UPSAMPLE
    return args


def track_trial(session, trial: str, rig, *, progress: bool = True, force: bool = False,
                cache: StepCache | None = None, calibration_file=None,
                force_detection: bool | None = None) -> MarkerTrajectories:
    """Detect, triangulate, gap-fill and filter one trial; write its marker files.

    Parameters
    ----------
    session : capture.app.session.Session
    trial : str
        Trial name (a folder of ``trials/``).
    rig : CameraRig
        Calibrated cameras, in session order.
    progress, force, cache
        As :func:`calibrate_session`.
    calibration_file : str or Path, optional
        The file `rig` was read from, for the step's fingerprint (default
        ``output/calibration.toml``).
    force_detection : bool, optional
        Detect again although the detection cache is valid (default: `force`). The batch
        graph, whose chunk tasks have just detected the trial, passes False.

    Returns
    -------
    MarkerTrajectories
        Lab metres after gap filling and low-pass filtering, with residuals (metres), camera
        counts and camera masks (bit k = rig camera k) of the measured samples. The C3D and
        TRC files are written in ``session.processing.axes``.

    Raises
    ------
    PipelineError
        No marker was triangulated in any frame.
    """
    if session.marker_kind == "spheres":                 # identical spheres: detected, then labelled
        from capture.app.track_spheres import track_spheres

        return track_spheres(session, trial, rig, progress=progress, force=force, cache=cache,
                             calibration_file=calibration_file)
    from capture.app.camera_checks import check_cameras
    from capture.app.synchronisation import synchronise_trial
    from capture.kernels import prepare_kernels
    from capture.trial_detection import detect_trial

    out = session.output / trial
    out.mkdir(parents=True, exist_ok=True)
    cache = cache or StepCache(session.output)
    calib_file = calibration_path(session, calibration_file)
    inputs = track_inputs(session, trial, calibration_file)
    key = f"track/{trial}"
    if not force and cache.fresh(key, inputs):
        log.info("track %s: up to date", trial)
        return _read_tracked(out)

    t0 = time.perf_counter()
    proc = session.processing
    prepare_kernels(notice=log.info)  # before the detection workers start: compiled once, if need be
    det = detect_trial(**detection_arguments(session, trial, rig), progress=progress, n_workers=proc.workers,
                       force=force if force_detection is None else force_detection)
    labels = det.labels
    log.info("track %s: detected %d points in %d frames of %d cameras (%.1f s)", trial, len(labels),
             det.observations.shape[1], len(det.cameras), time.perf_counter() - t0)
    cam_rig = rig if list(rig.names) == list(det.cameras) else type(rig)([rig[c] for c in det.cameras])
    observations, timing = synchronise_trial(session, trial, det.observations, labels, det.cameras, cam_rig,
                                             calib_file)
    tri = _triangulate_frames(cam_rig, observations, proc.min_cameras, progress=progress)
    points = tri.points
    measured = np.isfinite(points[..., 0])
    detected = np.isfinite(det.observations[..., 0])
    checks = check_cameras(det.cameras, detected, tri.view_error, trial=trial,
                           calibration_rms_px=_calibration_rms(calib_file))
    for c in checks:
        if c.message:
            warnings.warn(c.message, stacklevel=2)
    if not measured.any():
        raise PipelineError(
            f"Trial {trial!r} ({session.trial_dir(trial)}): no marker was seen by {proc.min_cameras} or "
            f"more cameras in any frame, so nothing could be triangulated. Likely fix: check that the "
            f"videos show the markers, and the marker dictionary ({session.dictionary}) and tag ids in "
            f"{session.path}.")
    raw = MarkerTrajectories(labels, session.rate, points, residuals=_residual_m(cam_rig, tri, points),
                             n_cameras=tri.n_cameras,
                             camera_masks=camera_masks(tri.used, det.cameras, rig.names))
    traj = process_markers(raw, max_gap=proc.max_gap, cutoff=proc.cutoff,
                           rigid_groups=_tag_groups(session, labels))
    written, summary = _write_tracked(session, trial, traj, raw, tri, det, checks, timing, t0)
    cache.record(key, inputs, written)
    log.info("track %s: %d markers, %.0f %% of samples measured, median residual %s mm (%.1f s)",
             trial, traj.n_markers, 100 * summary["measured_fraction"],
             fmt_number(summary["residual_mm"]["median"]), time.perf_counter() - t0)
    return traj


def _write_tracked(session, trial: str, traj: MarkerTrajectories, raw: MarkerTrajectories, tri, det, checks,
                   timing, t0: float) -> tuple[list, dict]:
    """The track step's files of a tag trial: markers.c3d, .trc, .csv (after filling and
    filtering), tracking.npz, summary.json (with the camera checks and the time offsets) and
    the two figures; the files written and the summary's ``markers`` part."""
    from capture.app.plots import plot_marker_quality, plot_reprojection_errors

    out, proc = session.output / trial, session.processing
    measured = np.isfinite(tri.points[..., 0])
    detected = np.isfinite(det.observations[..., 0])
    labels = det.labels
    written = [traj.to_c3d(out / "markers.c3d", axes=proc.axes), traj.to_trc(out / "markers.trc", axes=proc.axes),
               traj.to_csv(out / "markers.csv")]
    np_save = out / "tracking.npz"
    atomic_write(np_save, lambda tmp: np.savez_compressed(tmp, measured=measured,
                                                          residual_m=np.asarray(raw.residuals),
                                                          view_error_px=tri.view_error,
                                                          n_cameras=tri.n_cameras, detected=detected,
                                                          labels=np.asarray(labels, dtype=str),
                                                          cameras=np.asarray(det.cameras, dtype=str)))
    summary = marker_summary(traj, measured, tri.view_error, det.cameras)
    for name, noise in zip(det.cameras, tri.pixel_noise):     # estimated from this trial
        summary["reprojection"][name]["noise_px"] = float(noise)
    summary["trial"] = trial
    summary["cameras"] = {c.camera: c.as_json() for c in checks}
    summary["flagged_cameras"] = [c.camera for c in checks if c.flags]
    summary["excluded_cameras"] = list(session.excluded)
    summary["axes"] = {"markers.c3d": proc.axes, "markers.trc": proc.axes, "markers.csv": "lab"}
    summary["time_offsets"] = timing
    summary["seconds"] = time.perf_counter() - t0
    _update_summary(out / "summary.json", {"trial": trial, "markers": summary}, replace_all=True)
    written += [out / "summary.json", np_save]
    written.append(plot_marker_quality(traj, out / "marker_quality.png", measured=measured,
                                       title=f"{trial}: marker residuals and gaps"))
    written.append(plot_reprojection_errors({c: tri.view_error[k] for k, c in enumerate(det.cameras)},
                                            out / "reprojection.png",
                                            title=f"{trial}: marker reprojection error per camera"))
    return written, summary


def _calibration_rms(calib_file: Path) -> dict:
    """Each camera's reprojection RMS in its calibration (the ``calibration.json`` the
    calibrate step wrote beside `calib_file`), pixels; empty when there is none."""
    import json

    quality = Path(calib_file).with_name("calibration.json")
    try:
        data = json.loads(quality.read_text(encoding="utf-8"))
        return {name: cam.get("rms_px") for name, cam in data.get("cameras", {}).items()}
    except (OSError, ValueError, AttributeError):
        return {}
