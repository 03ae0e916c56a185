"""Step 1, calibrate: the session's cameras and the lab frame, and the camera-layout figure.

:func:`calibrate_session` estimates the cameras' intrinsics and poses from the calibration
footage and the floor-board stills in one bundle adjustment
(:func:`calibration.rig_calibration.calibrate_rig` with ``floor_views``: the floor board sets
the lab frame) -> ``output/calibration.toml`` (anipose format, lab metres,
``[metadata] units = "m"``), ``calibration.json`` (errors per camera),
``calibration_errors.png``; :func:`draw_layout` -> ``camera_layout.png``. Unsynchronised
cameras: their time offsets (given in session.toml, or estimated from the board's motion) correct
the board's tracks before the adjustment (:mod:`capture.app.synchronisation`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from capture.app.steps import PipelineError, StepCache, _newest_mtime, file_fingerprint, write_json
from capture.trajectories import MarkerTrajectories
from kinematics.validation import MarkerlabError

__all__ = ["calibrate_session", "draw_layout", "session_rig"]

log = logging.getLogger("markerlab")


def calibrate_session(session, *, progress: bool = True, force: bool = False, cache: StepCache | None = None):
    """Calibrate the session's cameras and set the lab frame from the floor board.

    Parameters
    ----------
    session : capture.app.session.Session
    progress : bool
        Show progress bars.
    force : bool
        Calibrate again even if ``output/calibration.toml`` is up to date.
    cache : StepCache, optional

    Returns
    -------
    CameraRig
        The calibrated cameras in the lab frame (metres), in session order.

    Notes
    -----
    ``output/calibration.toml`` is reused when the step record matches, or, without a
    record, when the file is newer than every calibration video and floor image (a rig
    calibrated elsewhere and copied in).
    """
    from calibration.rig import CameraRig

    out = session.output
    out.mkdir(parents=True, exist_ok=True)
    cache = cache or StepCache(out)
    target = out / "calibration.toml"
    inputs = {"calibration": file_fingerprint(session.calibration_dir),
              "floor": file_fingerprint(session.floor_dir),
              "cameras": list(session.cameras),
              "board": session.calibration_board_spec, "floor_board": session.floor_board_spec}
    if session.time_offsets or session.calibration_times is not None:
        inputs["timing"] = {"time_offsets": session.time_offsets,
                            "times": file_fingerprint(session.calibration_times)
                            if session.calibration_times is not None else None}
    if not force and target.is_file():
        if cache.fresh("calibrate", inputs):
            log.info("calibrate: %s is up to date, reusing it", target)
            return _load_rig(target, session)
        if "calibrate" not in cache.steps and target.stat().st_mtime > _newest_mtime(
                [session.calibration_dir, session.floor_dir]):
            log.info("calibrate: %s is newer than the calibration footage, reusing it", target)
            return _load_rig(target, session)

    import cv2

    from calibration.rig_calibration import CameraWithoutBoardError, calibrate_rig
    from capture.app.preflight import calibration_source
    from capture.app.synchronisation import calibration_synchronisation, calibration_timing

    t0 = time.perf_counter()
    sources = session.calibration_sources()
    if session.processing.common_frames:  # the frames every camera has, if their counts differ
        multi = calibration_source(session, common_frames=True)
        if any(len(multi[c]) != len(multi) for c in multi.names):
            sources = {c: multi.camera_frames(c) for c in multi.names}
    floor_views = {}
    for name, path in session.floor_images().items():
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise PipelineError(f"Cannot read the floor image of camera {name!r}: {path}. "
                                "Likely fix: re-export it as PNG.")
        floor_views[name] = img
    log.info("calibrate: %d cameras from %s", len(sources), session.calibration_dir)
    # the floor board joins the bundle adjustment as one more (static) view, seen by every
    # camera: it fixes the lab frame and links cameras that share few views of the moving board
    try:
        rig, report = calibrate_rig(sources, session.calibration_board, floor_views=floor_views,
                                    floor_board=session.floor_board, progress=progress,
                                    **calibration_timing(session))
    except CameraWithoutBoardError as exc:
        if len(exc.cameras) >= len(session.cameras) - 1:
            raise
        names = " ".join(f"--exclude-camera {c}" for c in exc.cameras)
        listed = ", ".join(f'"{c}"' for c in exc.cameras)
        raise PipelineError(f"{exc} To go on without {'them' if len(exc.cameras) > 1 else 'it'}: {names} "
                            f"(or exclude_cameras = [{listed}] in {session.path}).") from None
    rig = CameraRig([rig[name] for name in session.cameras])
    quality = _calibration_quality(report, rig)
    quality["excluded_cameras"] = list(session.excluded)
    quality.update(calibration_synchronisation(report))
    rig.save(target, metadata={"error": quality["rms_px"], "adjusted": True, "session": session.name})
    outputs = [target, write_json(out / "calibration.json", quality),
               _calibration_error_plot(out, report, quality)]
    cache.record("calibrate", inputs, outputs)
    log.info("calibrate: done in %.1f s, RMS reprojection %.3f px -> %s", time.perf_counter() - t0,
             quality["rms_px"], target)
    return rig


def session_rig(session, *, only: str | None = None, calibration=None, cache: StepCache | None = None,
                progress: bool = True, force: bool = False):
    """The rig the session's trials are tracked with, as ``markerlab run`` gets it.

    Parameters
    ----------
    session : capture.app.session.Session
    only : {None, "calibrate", "track"}
        The step asked for: ``"track"`` takes ``output/calibration.toml`` as it is when there
        is one (and never calibrates again with `force`).
    calibration : str or Path, optional
        A calibration file to use instead of calibrating.
    cache, progress, force
        As :func:`calibrate_session`.

    Returns
    -------
    CameraRig
        In session order, lab metres.
    """
    target = session.output / "calibration.toml"
    if calibration is not None:
        return _load_rig(Path(calibration), session)
    if only == "track" and target.is_file():
        return _load_rig(target, session)
    return calibrate_session(session, progress=progress, force=force and only != "track", cache=cache)


def _load_rig(path: Path, session):
    from calibration.rig import CameraRig

    rig = CameraRig.load(path)
    missing = [c for c in session.cameras if c not in rig]
    if missing:
        raise PipelineError(f"{path} has no camera {', '.join(map(repr, missing))} of {session.path}; it "
                            f"has {', '.join(rig.names)}. Likely fix: delete {path} to calibrate again, "
                            "or fix the camera names in session.toml.")
    return CameraRig([rig[name] for name in session.cameras])


def _calibration_quality(report, rig) -> dict:
    """Per-camera calibration quality from a :class:`RigCalibrationReport`, as plain JSON."""
    per_camera = {}
    for cam in rig:
        per_camera[cam.name] = {
            "rms_px": report.per_camera_rms_px.get(cam.name), "views": report.views_per_camera.get(cam.name),
            "fx_px": float(cam.matrix[0, 0]), "fy_px": float(cam.matrix[1, 1]),
            "cx_px": float(cam.matrix[0, 2]), "cy_px": float(cam.matrix[1, 2]),
            "size": list(cam.size), "centre_m": cam.center.tolist(),
        }
    for name, reasons in getattr(report, "degenerate_views", {}).items():
        if name in per_camera:
            per_camera[name]["degenerate_views"] = dict(reasons)
    return {"units": {"position": "m", "errors": "px"}, "rms_px": float(report.rms_px), "cameras": per_camera,
            "frames": report.n_frames, "desynchronised_views": len(report.desynchronised),
            "warnings": list(report.warnings), "summary": report.summary()}


def _calibration_error_plot(out: Path, report, quality: dict) -> Path:
    """Per camera: the per-view RMS of its intrinsic fit (box) and its bundle-adjustment RMS."""
    from capture.app.plots import plot_reprojection_errors

    intrinsics = getattr(report, "intrinsics", {}) or {}
    errors, marks = {}, {}
    for name, cam in quality["cameras"].items():
        rep = intrinsics.get(name)
        errors[name] = np.asarray(rep.per_view_rms_px) if rep is not None else np.array([cam["rms_px"] or np.nan])
        marks[name] = cam["rms_px"]
    return plot_reprojection_errors(errors, out / "calibration_errors.png", marks=marks, marks_label="bundle RMS",
                                    title="calibration: per-view RMS of each camera (box), bundle RMS (diamond)")


def draw_layout(session, rig, *, cache: StepCache | None = None) -> Path:
    """``output/camera_layout.png``: the cameras and the capture volume the markers span.

    The volume is the bounding box of every tracked marker of every trial (lab metres);
    redrawn only when the calibration or a trial's markers changed.
    """
    from calibration.plots import plot_camera_layout

    cache = cache or StepCache(session.output)
    target = session.output / "camera_layout.png"
    csvs = [session.output / t / "markers.csv" for t in session.trials]
    inputs = {"calibration": file_fingerprint(session.output / "calibration.toml"),
              "markers": [file_fingerprint(p) for p in csvs]}
    if cache.fresh("layout", inputs):
        return target
    clouds = []
    for csv in csvs:
        if csv.is_file():
            try:
                clouds.append(MarkerTrajectories.from_csv(csv).positions[::5].reshape(-1, 3))
            except MarkerlabError:
                pass
    points = np.concatenate(clouds) if clouds else None
    volume = None
    if points is not None and np.isfinite(points).all(axis=1).any():
        pts = points[np.isfinite(points).all(axis=1)]
        volume = np.stack([pts.min(axis=0), pts.max(axis=0)])
    plot_camera_layout(rig, target, volume=volume, points=points,
                       title="cameras and capture volume (lab frame, dashed: box of the tracked markers)")
    cache.record("layout", inputs, [target])
    return target
