"""Step 2, track: one trial's markers, detected, triangulated, gap-filled and filtered.

:func:`track_trial` runs marker detection in every frame of every camera
(:func:`capture.detect_trial.detect_trial`, cached in ``<trial>/detections/``), triangulation
(:func:`capture.triangulation.triangulate`), gap filling (cubic spline for short gaps,
rigid-body fill inside each tag and cluster) and a zero-lag low-pass
(:func:`capture.filtering.lowpass`) -> ``<trial>/markers.c3d``, ``.trc`` (millimetres),
``.csv`` (metres), ``<trial>/summary.json`` (markers found per frame, residuals, gaps),
``<trial>/tracking.npz``, ``<trial>/marker_quality.png``, ``<trial>/reprojection.png``.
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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from capture.app.session import Processing
from capture.app.steps import PipelineError, StepCache, _update_summary, file_fingerprint
from capture.app.text import fmt_number
from capture.trajectories import MarkerTrajectories, atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["camera_masks", "detection_arguments", "marker_summary", "process_markers", "track_inputs",
           "track_trial"]

log = logging.getLogger("markerlab")

#: The static trial's full-frame searches are completed by a search at this many times the
#: image's size (``TrialDetectionSettings.search_upsample``): a landmark tag seen edge-on and
#: far (12 x 25 px) is then decoded, at a few tens of milliseconds per searched frame.
STATIC_SEARCH_UPSAMPLE = 3

_DEFAULTS = Processing()


def _tag_groups(session, labels: Sequence[str]) -> list[list[str]]:
    """Rigid groups for rigid-body fill: each tag's centre and corners, and each cluster plate."""
    present = set(labels)
    groups = []
    for tag in session.marker_set:
        g = [lab for lab in [tag, *(f"{tag}_c{k}" for k in range(4))] if lab in present]
        if len(g) >= 4:
            groups.append(g)
    for cluster in session.clusters:
        g = [lab for tag in cluster for lab in [tag, *(f"{tag}_c{k}" for k in range(4))] if lab in present]
        if len(g) >= 4:
            groups.append(g)
    return groups


def process_markers(traj: MarkerTrajectories, *, max_gap: int = _DEFAULTS.max_gap,
                    cutoff: float | None = _DEFAULTS.cutoff,
                    rigid_groups: Sequence[Sequence[str]] = ()) -> MarkerTrajectories:
    """Gap filling then zero-lag low-pass of marker trajectories.

    Parameters
    ----------
    traj : MarkerTrajectories
        Lab metres, NaN = missing.
    max_gap : int
        Longest gap (frames) filled by the cubic spline and by rigid-body fill. A group
        fills a frame when all but one of its markers, or 10 of them (two tags' centres and
        corners), are seen there: a single tag is too small a base to place the plate's
        other tags.
    cutoff : float or None
        Low-pass cut-off, Hz (4th-order zero-lag Butterworth); None = no filtering.
    rigid_groups : sequence of sequences of labels
        Markers that move rigidly together (a tag's centre and corners, a cluster plate);
        their gaps are filled from the group's other markers first (the motion is then
        exact rather than interpolated).

    Returns
    -------
    MarkerTrajectories
        Filled samples flagged in ``filled``; NaN where nothing could fill.
    """
    from capture.filtering import lowpass, min_run_length
    from capture.gapfill import fill_gaps, rigid_body_fill

    out = traj
    for group in rigid_groups:
        group = [g for g in group if g in out.labels]
        seen_together = (~out.select(group).missing).all(axis=1).any() if len(group) >= 3 else False
        if seen_together:
            out = rigid_body_fill(out, group, max_gap=max_gap, min_markers=min(len(group) - 1, 10))
    out = fill_gaps(out, max_gap=max_gap)
    if cutoff is not None and out.n_frames >= min_run_length(4):
        nyquist = out.rate / 2
        if cutoff >= nyquist:
            raise PipelineError(f"The low-pass cut-off {cutoff:g} Hz is not below half the {out.rate:g} Hz "
                                "frame rate. Likely fix: a lower --cutoff (or --cutoff 0: no filter).")
        out = lowpass(out, cutoff)
    return out


def marker_summary(traj: MarkerTrajectories, measured: np.ndarray, reprojection_px: np.ndarray | None = None,
                   cameras: Sequence[str] = ()) -> dict:
    """Marker coverage, residuals and gaps of a tracked trial, as plain JSON.

    Parameters
    ----------
    traj : MarkerTrajectories
        After gap filling (``filled`` marks filled samples); residuals in metres.
    measured : ndarray of bool of shape (n_frames, n_markers)
        Where each marker was triangulated (before filling).
    reprojection_px : ndarray of shape (n_cams, n_frames, n_markers), optional
        Pixel error of every view at its triangulated point (NaN = not seen).
    cameras : sequence of str
        Camera names of the first axis of `reprojection_px`.
    """
    from capture.gapfill import gap_runs

    missing_raw = ~measured
    marker, start, stop = gap_runs(missing_raw)
    interior = (start > 0) & (stop < traj.n_frames)
    res_mm = None if traj.residuals is None else 1000.0 * np.asarray(traj.residuals)
    per_marker = {}
    for j, label in enumerate(traj.labels):
        mine = marker == j
        r = res_mm[:, j] if res_mm is not None else np.zeros(0)
        r = r[np.isfinite(r)]
        per_marker[label] = {
            "measured_fraction": float(measured[:, j].mean()) if traj.n_frames else 0.0,
            "final_fraction": float((~traj.missing[:, j]).mean()) if traj.n_frames else 0.0,
            "gaps": int((mine & interior).sum()),
            "longest_gap_frames": int((stop[mine] - start[mine]).max()) if mine.any() else 0,
            "residual_mm_median": float(np.median(r)) if r.size else None,
            "residual_mm_p95": float(np.percentile(r, 95)) if r.size else None,
            "mean_cameras": (float(np.mean(traj.n_cameras[measured[:, j], j])) if traj.n_cameras is not None
                             and measured[:, j].any() else None),
        }
    per_frame = measured.sum(axis=1)
    all_res = res_mm[np.isfinite(res_mm)] if res_mm is not None else np.zeros(0)
    summary = {
        "frames": traj.n_frames, "rate_hz": traj.rate, "markers": traj.n_markers,
        "units": {"residual": "mm", "reprojection": "px"},
        "markers_per_frame": {"min": int(per_frame.min()) if per_frame.size else 0,
                              "median": float(np.median(per_frame)) if per_frame.size else 0.0,
                              "max": int(per_frame.max()) if per_frame.size else 0,
                              "series": per_frame.tolist()},
        "measured_fraction": float(measured.mean()) if measured.size else 0.0,
        "filled_samples": int(np.asarray(traj.filled).sum()) if traj.filled is not None else 0,
        "missing_samples": int(traj.missing.sum()),
        "gaps": int(interior.sum()),
        "residual_mm": {"median": float(np.median(all_res)) if all_res.size else None,
                        "p95": float(np.percentile(all_res, 95)) if all_res.size else None},
        "per_marker": per_marker,
    }
    if reprojection_px is not None:
        cams = {}
        for k, name in enumerate(cameras):
            e = reprojection_px[k]
            e = e[np.isfinite(e)]
            cams[name] = {"rms_px": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
                          "median_px": float(np.median(e)) if e.size else None,
                          "observations": int(e.size)}
        summary["reprojection"] = cams
    return summary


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


def _residual_m(rig, tri, points: np.ndarray) -> np.ndarray:
    """3D residual per point: RMS over the views used of the pixel error times depth / focal.

    The distance from the point to each camera's ray through its observation is, to first
    order, ``pixel_error * z_cam / f`` (metres); its RMS over the views used is what C3D
    files store as a point's residual. Shape (...) metres; NaN where the point is NaN.
    """
    out2 = np.zeros(points.shape[:-1])
    for k, cam in enumerate(rig):
        z = points @ cam.rotation_matrix[2] + cam.translation[2]
        f = 0.5 * (cam.matrix[0, 0] + cam.matrix[1, 1])
        d = np.where(tri.used[k], tri.view_error[k] * z / f, 0.0)
        out2 += d ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.sqrt(out2 / tri.n_cameras)
    return np.where(tri.n_cameras > 0, r, np.nan)


@dataclass(frozen=True)
class _Triangulated:
    points: np.ndarray        # (n_frames, n_points, 3) lab metres
    n_cameras: np.ndarray     # (n_frames, n_points)
    used: np.ndarray          # (n_cams, n_frames, n_points)
    view_error: np.ndarray    # (n_cams, n_frames, n_points) px
    pixel_noise: np.ndarray   # (n_cams,) px, estimated from the trial


def _triangulate_frames(rig, observations: np.ndarray, min_cameras: int, *, progress: bool,
                        block: int = 500) -> _Triangulated:
    """:func:`capture.triangulation.triangulate` in blocks of frames, with a progress bar.

    Each camera's pixel noise is estimated from the trial (``pixel_noise="estimate"``: on
    every frame of a trial of one block, else on `block` frames spread evenly over it) and
    weights every block.
    """
    from capture.triangulation import triangulate

    n = observations.shape[1]
    sample = observations[:, np.linspace(0, n - 1, min(n, block)).astype(int)] if n else observations
    first = triangulate(rig, sample, min_cameras=min_cameras, pixel_noise="estimate")
    noise = first.pixel_noise
    starts = range(0, n, block)
    if progress and n > block:
        from kinematics.progress import progress_bar

        starts = progress_bar(starts, desc="triangulating", unit="block", leave=False)
    parts = ([first] if n <= block else
             [triangulate(rig, observations[:, s:s + block], min_cameras=min_cameras,
                          pixel_noise=noise) for s in starts])
    return _Triangulated(np.concatenate([p.points for p in parts], axis=0),
                         np.concatenate([p.n_cameras for p in parts], axis=0),
                         np.concatenate([p.used for p in parts], axis=1),
                         np.concatenate([p.view_error for p in parts], axis=1), noise)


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
    calib_file = session.output / "calibration.toml" if calibration_file is None else Path(calibration_file)
    return {"videos": {c: file_fingerprint(p) for c, p in sources.items()},
            "calibration": file_fingerprint(calib_file), "markers": session.marker_spec,
            "processing": session.processing_spec,
            **({"time_offsets": session.time_offsets} if session.time_offsets else {})}


def detection_arguments(session, trial: str, rig) -> dict:
    """The arguments of :func:`capture.detect_trial.detect_trial` for `trial`: its sources,
    the tags and colours worn in it, the dictionary, the cameras (for the edge fit) and the
    cache folder. The sources are checked as the run's preflight checks them. The static
    trial, short and the one that must show every landmark, is also searched at
    :data:`STATIC_SEARCH_UPSAMPLE` times its resolution for tags too small to decode.
    :func:`track_trial` and the batch graph's detection chunks
    (:func:`capture.detect_trial.detect_chunk`) both use them, so they share one cache."""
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
    from capture.app.camera_checks import check_cameras
    from capture.app.plots import plot_marker_quality, plot_reprojection_errors
    from capture.app.synchronisation import synchronise_trial
    from capture.detect_trial import detect_trial
    from capture.kernels import prepare_kernels

    out = session.output / trial
    out.mkdir(parents=True, exist_ok=True)
    cache = cache or StepCache(session.output)
    calib_file = session.output / "calibration.toml" if calibration_file is None else Path(calibration_file)
    inputs = track_inputs(session, trial, calibration_file)
    files = [out / "markers.c3d", out / "markers.trc", out / "markers.csv", out / "summary.json"]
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
    written = [traj.to_c3d(files[0], axes=proc.axes), traj.to_trc(files[1], axes=proc.axes),
               traj.to_csv(files[2])]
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
    written += [files[3], np_save]
    written.append(plot_marker_quality(traj, out / "marker_quality.png", measured=measured,
                                       title=f"{trial}: marker residuals and gaps"))
    written.append(plot_reprojection_errors({c: tri.view_error[k] for k, c in enumerate(det.cameras)},
                                            out / "reprojection.png",
                                            title=f"{trial}: marker reprojection error per camera"))
    cache.record(key, inputs, written)
    log.info("track %s: %d markers, %.0f %% of samples measured, median residual %s mm (%.1f s)",
             trial, traj.n_markers, 100 * summary["measured_fraction"],
             fmt_number(summary["residual_mm"]["median"]), time.perf_counter() - t0)
    return traj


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


def _read_tracked(out: Path) -> MarkerTrajectories:
    """The trajectories of a tracked trial: positions from the CSV (exact), the rest from C3D."""
    csv = MarkerTrajectories.from_csv(out / "markers.csv")
    try:
        c3d = MarkerTrajectories.from_c3d(out / "markers.c3d")
    except MarkerlabError:
        return csv
    extra = {}
    if c3d.labels == csv.labels and c3d.n_frames == csv.n_frames:
        extra = {"residuals": c3d.residuals, "n_cameras": c3d.n_cameras, "filled": c3d.filled,
                 "camera_masks": c3d.camera_masks}
    return replace(csv, **{k: v for k, v in extra.items() if v is not None})
