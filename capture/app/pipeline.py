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
   camera (:func:`capture.detect_trial.detect_trial`, cached in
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

Resuming
--------
Each finished step is recorded in ``output/steps.json`` with a fingerprint of its inputs
(sizes and modification times of the files it read, and the parameters it used) and the
list of files it wrote. A rerun skips a step whose fingerprint is unchanged and whose
outputs all still exist; anything else runs again, and so do the steps downstream of it
(their fingerprints include their inputs' files). Detection is additionally cached per
camera by :mod:`capture.detect_trial`.

Units and conventions: lab metres inside (docs/conventions.md), millimetres in C3D/TRC,
degrees in angle files and reports; NaN = missing.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from capture.app.session import Processing
from capture.trajectories import MarkerTrajectories, atomic_write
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

_DEFAULTS = Processing()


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


# =========================================================================== small helpers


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

    Notes
    -----
    A step is identified by a key (``"calibrate"``, ``"track/walk"``...). :meth:`fresh` is
    True when the step was recorded with the same input fingerprint (any JSON value) and
    every output it listed still exists with the size and modification time recorded.
    """

    def __init__(self, out):
        self.out = Path(out)
        self.path = self.out / STEPS_FILE
        data = _read_json(self.path)
        self.steps: dict = data.get("steps", {}) if data.get("version") == STEPS_VERSION else {}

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
        self.steps[key] = {"inputs": _jsonable(inputs), "outputs": outs, "version": _VERSION,
                           "finished": time.time()}
        self._save()

    def update_output(self, key: str, path: Path) -> None:
        """Record that a later step rewrote `path`, an output of step `key`, on purpose (as the
        kinematics step adds its part to the trial's summary.json): `key` stays up to date."""
        rec = self.steps.get(key)
        rel = str(Path(path).relative_to(self.out))
        if rec is not None and rel in rec.get("outputs", {}):
            rec["outputs"][rel] = file_fingerprint(Path(path))
            self._save()

    def forget(self, key: str) -> None:
        """Drop the record of step `key` (it will run again)."""
        if self.steps.pop(key, None) is not None:
            self._save()

    def _save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        write_json(self.path, {"version": STEPS_VERSION, "steps": self.steps})


# =========================================================================== calibrate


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
    if not force and target.is_file():
        if cache.fresh("calibrate", inputs):
            log.info("calibrate: %s is up to date, reusing it", target)
            return _load_rig(target, session)
        if "calibrate" not in cache.steps and target.stat().st_mtime > _newest_mtime(
                [session.calibration_dir, session.floor_dir]):
            log.info("calibrate: %s is newer than the calibration footage, reusing it", target)
            return _load_rig(target, session)

    import cv2

    from calibration.rig_calibration import calibrate_rig

    t0 = time.perf_counter()
    sources = session.calibration_sources()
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
    rig, report = calibrate_rig(sources, session.calibration_board, floor_views=floor_views,
                                floor_board=session.floor_board, progress=progress)
    rig = CameraRig([rig[name] for name in session.cameras])
    quality = _calibration_quality(report, rig)
    rig.save(target, metadata={"error": quality["rms_px"], "adjusted": True, "session": session.name})
    outputs = [target, write_json(out / "calibration.json", quality),
               _calibration_error_plot(out, report, quality)]
    cache.record("calibrate", inputs, outputs)
    log.info("calibrate: done in %.1f s, RMS reprojection %.3f px -> %s", time.perf_counter() - t0,
             quality["rms_px"], target)
    return rig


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


# =========================================================================== track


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


def _triangulate_frames(rig, observations: np.ndarray, min_cameras: int, *, progress: bool,
                        block: int = 500) -> _Triangulated:
    """:func:`capture.triangulation.triangulate` in blocks of frames, with a progress bar."""
    from capture.triangulation import triangulate

    n = observations.shape[1]
    starts = range(0, n, block)
    if progress and n > block:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="triangulating", unit="block", leave=False)
    parts = [triangulate(rig, observations[:, s:s + block], min_cameras=min_cameras) for s in starts]
    if not parts:
        parts = [triangulate(rig, observations, min_cameras=min_cameras)]
    return _Triangulated(np.concatenate([p.points for p in parts], axis=0),
                         np.concatenate([p.n_cameras for p in parts], axis=0),
                         np.concatenate([p.used for p in parts], axis=1),
                         np.concatenate([p.view_error for p in parts], axis=1))


def track_trial(session, trial: str, rig, *, progress: bool = True, force: bool = False,
                cache: StepCache | None = None, calibration_file=None) -> MarkerTrajectories:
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

    Returns
    -------
    MarkerTrajectories
        Lab metres after gap filling and low-pass filtering, with residuals (metres) and
        camera counts of the measured samples.

    Raises
    ------
    PipelineError
        No marker was triangulated in any frame.
    """
    from capture.app.plots import plot_marker_quality, plot_reprojection_errors
    from capture.detect_trial import detect_trial

    out = session.output / trial
    out.mkdir(parents=True, exist_ok=True)
    cache = cache or StepCache(session.output)
    sources = session.trial_sources(trial)
    calib_file = session.output / "calibration.toml" if calibration_file is None else Path(calibration_file)
    inputs = {"videos": {c: file_fingerprint(p) for c, p in sources.items()},
              "calibration": file_fingerprint(calib_file), "markers": session.marker_spec,
              "processing": session.processing_spec}
    files = [out / "markers.c3d", out / "markers.trc", out / "markers.csv", out / "summary.json"]
    key = f"track/{trial}"
    if not force and cache.fresh(key, inputs):
        log.info("track %s: up to date", trial)
        return _read_tracked(out)

    t0 = time.perf_counter()
    proc = session.processing
    det = detect_trial(sources, session.worn(session.marker_set, trial), session.dictionary, out=out,
                       colours=session.worn(session.colours, trial) or None, cameras=rig, progress=progress,
                       n_workers=proc.workers, force=force)
    labels = det.labels
    log.info("track %s: detected %d points in %d frames of %d cameras (%.1f s)", trial, len(labels),
             det.observations.shape[1], len(det.cameras), time.perf_counter() - t0)
    cam_rig = rig if list(rig.names) == list(det.cameras) else type(rig)([rig[c] for c in det.cameras])
    tri = _triangulate_frames(cam_rig, det.observations, proc.min_cameras, progress=progress)
    points = tri.points
    measured = np.isfinite(points[..., 0])
    if not measured.any():
        raise PipelineError(
            f"Trial {trial!r} ({session.trial_dir(trial)}): no marker was seen by {proc.min_cameras} or "
            f"more cameras in any frame, so nothing could be triangulated. Likely fix: check that the "
            f"videos show the markers, and the marker dictionary ({session.dictionary}) and tag ids in "
            f"{session.path}.")
    raw = MarkerTrajectories(labels, session.rate, points, residuals=_residual_m(cam_rig, tri, points),
                             n_cameras=tri.n_cameras)
    traj = process_markers(raw, max_gap=proc.max_gap, cutoff=proc.cutoff,
                           rigid_groups=_tag_groups(session, labels))
    written = [traj.to_c3d(files[0]), traj.to_trc(files[1]), traj.to_csv(files[2])]
    np_save = out / "tracking.npz"
    atomic_write(np_save, lambda tmp: np.savez_compressed(tmp, measured=measured,
                                                          residual_m=np.asarray(raw.residuals),
                                                          view_error_px=tri.view_error,
                                                          n_cameras=tri.n_cameras))
    summary = marker_summary(traj, measured, tri.view_error, det.cameras)
    summary["trial"] = trial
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
             _fmt(summary["residual_mm"]["median"]), time.perf_counter() - t0)
    return traj


def _fmt(v, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _read_tracked(out: Path) -> MarkerTrajectories:
    """The trajectories of a tracked trial: positions from the CSV (exact), the rest from C3D."""
    csv = MarkerTrajectories.from_csv(out / "markers.csv")
    try:
        c3d = MarkerTrajectories.from_c3d(out / "markers.c3d")
    except MarkerlabError:
        return csv
    extra = {}
    if c3d.labels == csv.labels and c3d.n_frames == csv.n_frames:
        extra = {"residuals": c3d.residuals, "n_cameras": c3d.n_cameras, "filled": c3d.filled}
    return replace(csv, **{k: v for k, v in extra.items() if v is not None})


def _update_summary(path: Path, part: dict, *, replace_all: bool = False) -> Path:
    data = {} if replace_all else _read_json(path)
    data.update(part)
    return write_json(path, data)


# =========================================================================== kinematics


def load_calibrated_model(model_path, static: MarkerTrajectories, *, where: str = "the static trial"):
    """Read the model and calibrate it on static-trial markers (CAST static offsets).

    Raises
    ------
    MissingMarkersError
        The static trial lacks landmarks or cluster markers the model needs (named, with
        `where` in the message).
    """
    from kinematics.model import MissingMarkersError, load_model

    model = load_model(model_path)
    try:
        return model.calibrate(static)
    except MissingMarkersError as exc:
        raise MissingMarkersError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Kinematics:
    """Segment poses, joint angles and joint translations of one trial.

    Attributes
    ----------
    times : ndarray of shape (n,)
        Seconds.
    poses : dict segment -> ndarray of shape (n, 4, 4)
        ``T_lab_skel``, lab metres; NaN where the segment could not be posed.
    angles : dict column -> ndarray of shape (n,)
        ``<joint>_<angle>`` in degrees, clinical signs applied.
    translations : dict joint -> ndarray of shape (n, 3)
        Distal origin in the proximal skeletal frame, metres.
    joints : dict joint -> tuple of 3 column names
    """

    times: np.ndarray
    poses: dict
    angles: dict
    translations: dict
    joints: dict = field(default_factory=dict)


def compute_kinematics(model, traj: MarkerTrajectories) -> Kinematics:
    """Segment poses (landmarks, or clusters + CAST offsets), joint angles and translations.

    Parameters
    ----------
    model : CalibratedModel
    traj : MarkerTrajectories
        Lab metres, NaN = missing.
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames are reported in the summary
        poses = model.skeletal_poses(traj)
        angles = model.angle_table(poses, degrees=True)
        translations = model.joint_translations(poses)
    joints = {name: tuple(j.columns) for name, j in model.joints.items()}
    return Kinematics(np.asarray(traj.times), poses, angles, translations, joints)


def write_kinematics(out: Path, kin: Kinematics, *, name: str = "angles", truth=None,
                     title: str = "") -> tuple[list[Path], dict]:
    """Write angles.mot, angles.csv (degrees), poses.npz and angles.png; return (files, summary)."""
    from capture.app.plots import plot_joint_angles
    from kinematics.io import write_angles_csv, write_mot

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    columns = dict(kin.angles)
    for joint, tr in kin.translations.items():
        for k, axis in enumerate("xyz"):
            columns[f"{joint}_t{axis}"] = tr[:, k]
    angles_only = dict(kin.angles)
    files = [write_mot(out / f"{name}.mot", kin.times, angles_only, in_degrees=True, name=name),
             write_angles_csv(out / f"{name}.csv", kin.times, angles_only, in_degrees=True)]
    arrays = {f"T_lab_{seg}": T for seg, T in kin.poses.items()}
    arrays.update({f"translation_{j}": t for j, t in kin.translations.items()})
    arrays["time"] = kin.times
    files.append(atomic_write(out / "poses.npz", lambda tmp: np.savez_compressed(tmp, **arrays)))
    truth_times = truth_table = None
    if truth is not None:
        truth_times, truth_table = truth
    files.append(plot_joint_angles(kin.times, kin.angles, out / f"{name}.png", joints=kin.joints,
                                   truth=truth_table, truth_times=truth_times, title=title))
    summary = {"units": {"angles": "deg", "translations": "m"}, "angles": {}, "translations": {},
               "segments_posed_fraction": {s: float(np.isfinite(T[:, 0, 0]).mean()) if len(T) else 0.0
                                           for s, T in kin.poses.items()}}
    for col, v in kin.angles.items():
        f = v[np.isfinite(v)]
        summary["angles"][col] = ({"min": float(f.min()), "max": float(f.max()), "range": float(np.ptp(f)),
                                   "mean": float(f.mean()), "valid_fraction": f.size / max(len(v), 1)}
                                  if f.size else {"min": None, "max": None, "range": None, "mean": None,
                                                  "valid_fraction": 0.0})
    for joint, tr in kin.translations.items():
        ok = np.isfinite(tr).all(axis=1)
        summary["translations"][joint] = {"mean_m": tr[ok].mean(axis=0).tolist() if ok.any() else None}
    return files, summary


def _truth_angles(session, trial: str):
    path = session.truth_angles(trial)
    if path is None or not path.is_file():
        return None
    from kinematics.io import read_angles_csv

    try:
        return read_angles_csv(path)
    except MarkerlabError:
        return None


def kinematics_session(session, trials: Sequence[str], tracked: Mapping[str, MarkerTrajectories], *,
                       cache: StepCache | None = None, force: bool = False) -> dict:
    """Calibrate the model on the static trial, then joint kinematics of each dynamic trial.

    Parameters
    ----------
    session : capture.app.session.Session
    trials : sequence of str
        Dynamic trials to process.
    tracked : mapping trial -> MarkerTrajectories
        Tracked markers of the static trial and of `trials` (read from output/ if absent).
    """
    cache = cache or StepCache(session.output)
    static = session.static_trial
    static_csv = session.output / static / "markers.csv"
    if static not in tracked and not static_csv.is_file():
        raise PipelineError(f"The static trial {static!r} has not been tracked ({static_csv} is missing). "
                            f"Likely fix: run `markerlab track {session.root} --trial {static}` first.")
    model_file = session.output / "model_calibration.toml"
    model_src = session.model_path
    inputs = {"static": file_fingerprint(static_csv), "model": file_fingerprint(model_src) if model_src
              else "default"}
    from kinematics.model import CalibratedModel

    if not force and cache.fresh("model", inputs):
        model = CalibratedModel.load(model_file)
    else:
        static_traj = tracked.get(static) or _read_tracked(session.output / static)
        model = load_calibrated_model(model_src, static_traj,
                                      where=f"static trial {static!r} ({session.trial_dir(static)})")
        model.save(model_file)
        cache.record("model", inputs, [model_file])
        log.info("kinematics: model %r calibrated on static trial %r -> %s", model.name, static, model_file)
    results = {}
    for trial in trials:
        out = session.output / trial
        csv = out / "markers.csv"
        key = f"kinematics/{trial}"
        t_inputs = {"markers": file_fingerprint(csv), "model": file_fingerprint(model_file)}
        if not force and cache.fresh(key, t_inputs):
            log.info("kinematics %s: up to date", trial)
            continue
        traj = tracked.get(trial) or _read_tracked(out)
        kin = compute_kinematics(model, traj)
        files, summary = write_kinematics(out, kin, truth=_truth_angles(session, trial),
                                          title=f"{trial}: joint angles (deg)")
        files.append(_update_summary(out / "summary.json", {"kinematics": summary}))
        cache.update_output(f"track/{trial}", out / "summary.json")
        cache.record(key, t_inputs, files)
        results[trial] = kin
        log.info("kinematics %s: %d frames, %d angles -> %s", trial, len(kin.times), len(kin.angles), out)
    return results


# =========================================================================== whole session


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
    out = session.output
    out.mkdir(parents=True, exist_ok=True)
    cache = StepCache(out)
    seconds: dict[str, float] = {}
    result = {"rig": None, "trajectories": {}, "kinematics": {}, "seconds": seconds}

    def step(name):
        if on_step is not None:
            on_step(name)
        return time.perf_counter()

    try:
        rig = _run_steps(session, only, chosen, calibration, cache, result, step, progress=progress,
                         force=force)
    except MarkerlabError:
        try:  # the report of what was done, then the error
            _finish(session, None, cache)
        except (MarkerlabError, OSError) as exc:
            log.warning("report not written: %s", exc)
        raise
    t = step("report")
    result["report"] = _finish(session, rig, cache)
    seconds["report"] = time.perf_counter() - t
    return result


def _run_steps(session, only, chosen, calibration, cache, result, step, *, progress, force):
    """The steps of :func:`run_session`; returns the rig (or None)."""
    seconds, out = result["seconds"], session.output
    rig = None
    if only in (None, "calibrate", "track"):
        t = step("calibrate")
        if calibration is not None:
            rig = _load_rig(Path(calibration), session)
        elif only == "track" and (out / "calibration.toml").is_file():
            rig = _load_rig(out / "calibration.toml", session)
        else:
            rig = calibrate_session(session, progress=progress, force=force and only != "track", cache=cache)
        seconds["calibrate"] = time.perf_counter() - t
        result["rig"] = rig
    if only in (None, "track"):
        t = step("track")
        order = [session.static_trial] + [x for x in chosen if x != session.static_trial] \
            if only is None or session.static_trial in chosen else chosen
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


# =========================================================================== marker files


def read_markers(path) -> MarkerTrajectories:
    """Read marker trajectories from a C3D, TRC or markerlab CSV file (by suffix)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"No such marker file: {p}")
    suffix = p.suffix.lower()
    if suffix == ".c3d":
        return MarkerTrajectories.from_c3d(p)
    if suffix == ".trc":
        return MarkerTrajectories.from_trc(p)
    if suffix == ".csv":
        return MarkerTrajectories.from_csv(p)
    raise PipelineError(f"Cannot read {p}: expected a .c3d, .trc or .csv marker file, got {suffix!r}.")


def kinematics_from_files(markers, static, *, model=None, out=None, max_gap: int = _DEFAULTS.max_gap,
                          cutoff: float | None = _DEFAULTS.cutoff) -> tuple[Kinematics, Path]:
    """Joint kinematics of a marker file from any system: fill, filter, calibrate, angles.

    Parameters
    ----------
    markers : str or Path
        The dynamic trial (C3D, TRC or markerlab CSV).
    static : str or Path
        The static trial in the same format family, with every landmark of the model.
    model : str or Path, optional
        Model TOML file (default: the lower-limb model shipped with markerlab).
    out : str or Path, optional
        Output folder (default: ``<markers stem>_kinematics`` next to the markers file).
    max_gap, cutoff
        As :func:`process_markers`.

    Returns
    -------
    (Kinematics, Path)
        The kinematics and the output folder, holding angles.mot, angles.csv (degrees),
        poses.npz, angles.png, model_calibration.toml and summary.json.
    """
    mpath = Path(markers)
    out = mpath.parent / f"{mpath.stem}_kinematics" if out is None else Path(out)
    traj = read_markers(mpath)
    static_traj = read_markers(static)
    traj = process_markers(traj, max_gap=max_gap, cutoff=cutoff)
    static_traj = process_markers(static_traj, max_gap=max_gap, cutoff=cutoff)
    cal = load_calibrated_model(model, static_traj, where=f"static file {static}")
    kin = compute_kinematics(cal, traj)
    out.mkdir(parents=True, exist_ok=True)
    cal.save(out / "model_calibration.toml")
    _, summary = write_kinematics(out, kin, title=f"{mpath.name}: joint angles (deg)")
    write_json(out / "summary.json", {"markers_file": str(mpath), "static_file": str(static),
                                      "frames": traj.n_frames, "rate_hz": traj.rate,
                                      "kinematics": summary})
    return kin, out
