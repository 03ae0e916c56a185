"""Step 2 for identical spheres (``markers.kind = "spheres"``): detect, reconstruct, label, track.

:func:`track_spheres` is what :func:`capture.app.track.track_trial` runs for a sphere session:

1. **Blobs**: every round blob of each colour group in every frame of every camera
   (:func:`capture.blobs.detect_trial_blobs`, sphere centres corrected for perspective, cached in
   ``<trial>/detections/<camera>.blobs.npz``); blobs larger than a sphere 0.4 m from the camera
   are left out.
2. **Points**: the blobs matched across cameras frame by frame and triangulated, ghosts and
   views of a blob the wrong size for the sphere rejected
   (:func:`capture.correspondence.reconstruct_frames`), then linked into tracks
   (:func:`capture.tracking3d.link_tracks`, the gates grown for frame rates below 50 Hz).
3. **Labels** (:mod:`capture.labelling_static`, :mod:`capture.labelling`): the static trial is
   labelled once, from the model's labelling template (or from ``[markers] hand_labels``),
   facing ``[markers] facing`` or else the direction the subject walks in the first dynamic
   trial (the opposite way too when that labelling is doubtful); the subject's marker geometry
   is written to ``output/labeller.json``. Every trial, the static one included, is then
   labelled with it, only the markers the trial declares worn. ArUco tags mixed with the
   spheres (``[markers.ids]``) are detected and triangulated as in a tag session
   (:mod:`capture.app.track`) and labelled by their ids; their centres are held labelled and
   pose their segments for the spheres.
4. **Trajectories**: labelled spheres, the tags' points, and the unlabelled trajectories
   ``*0``, ``*1``, ... (as Vicon writes them) go through the gap filling and low-pass filter of
   a tag session (:func:`capture.app.marker_processing.process_markers`) into the same files:
   ``<trial>/markers.c3d``, ``.trc``, ``.csv``, ``summary.json`` (with a ``labelling`` part:
   :class:`capture.labelling.LabellingReport`, and for the static trial the
   :class:`~capture.labelling.StaticQuality`), ``tracking.npz``, ``marker_quality.png``,
   ``reprojection.png``.

Units: lab metres inside, millimetres in C3D/TRC; NaN = missing.
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

import numpy as np

from capture.app.steps import (
    PipelineError,
    StepCache,
    _update_summary,
    calibration_path,
    file_fingerprint,
)
from capture.app.text import fmt_number
from capture.trajectories import MarkerTrajectories, atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["LABELLER_FILE", "out_of_step_warning", "sphere_points", "track_spheres", "walking_direction"]

log = logging.getLogger("markerlab")

#: The subject's marker geometry from the static trial, in ``output/``.
LABELLER_FILE = "labeller.json"
#: Blobs larger than a sphere this near a camera (metres) are not spheres.
NEAREST_SPHERE = 0.4


def _groups(session) -> dict:
    """The colour groups' HSV ranges, in order."""
    return dict(session.spheres.ranges)


def _max_area(session, rig) -> float:
    """Largest blob area (px^2): a sphere NEAREST_SPHERE metres from the longest-focus camera."""
    f = max(0.5 * (cam.matrix[0, 0] + cam.matrix[1, 1]) for cam in rig)
    r = f * 0.5 * session.spheres.diameter / NEAREST_SPHERE
    return float(np.pi * r * r)


def sphere_points(session, trial: str, rig, *, progress: bool = False, force: bool = False):
    """Blob tables, reconstructed points and tracks of a trial's spheres.

    Returns
    -------
    tables : list of capture.blobs.BlobTable
        One per camera of `rig`.
    tracks : capture.tracking3d.Tracks
    """
    from capture.blobs import detect_trial_blobs
    from capture.correspondence import reconstruct_frames
    from capture.tracking3d import link_tracks

    sources = session.trial_sources(trial)
    tables = detect_trial_blobs({c: sources[c] for c in rig.names}, _groups(session), cameras=rig,
                                out=session.output / trial, n_workers=session.processing.workers,
                                progress=progress, force=force, max_area=_max_area(session, rig))
    points = reconstruct_frames(rig, tables, min_cameras=session.processing.min_cameras,
                                sphere_radius=0.5 * session.spheres.diameter)
    slow = max(1.0, 50.0 / session.rate)           # gates of link_tracks are set for 50 Hz
    tracks = link_tracks(points, gate=0.03 * slow ** 2, first_gate=0.1 * slow)
    return tables, tracks


def walking_direction(tracks, *, min_travel: float = 0.3) -> np.ndarray | None:
    """Horizontal unit vector (3,) of the way the subject travels in a trial (the centroid of the
    points in its last fifth minus its first fifth), or None when it travels less than
    `min_travel` metres (a treadmill, a trial standing)."""
    pts = tracks.points
    if not len(pts) or pts.n_frames < 5:
        return None
    k = max(pts.n_frames // 5, 1)
    first = pts.points[pts.frame < k]
    last = pts.points[pts.frame >= pts.n_frames - k]
    if not len(first) or not len(last):
        return None
    d = np.median(last, axis=0) - np.median(first, axis=0)
    d[2] = 0.0
    n = np.linalg.norm(d)
    return d / n if n >= min_travel else None


def _facing(session, rig, progress: bool) -> tuple[np.ndarray, bool]:
    """The direction the subject faces in the static trial, and whether it was given."""
    if session.spheres.facing is not None:
        return np.r_[session.spheres.facing, 0.0], True
    for trial in session.trials:
        if trial == session.static_trial:
            continue
        _, tracks = sphere_points(session, trial, rig, progress=progress)
        d = walking_direction(tracks)
        if d is not None:
            log.info("track %s: the subject walks towards (%.2f, %.2f) in trial %r", session.static_trial,
                     d[0], d[1], trial)
            return d, False
    raise PipelineError(
        f"{session.path}: the direction the subject faces in the static trial {session.static_trial!r} is "
        "needed to label its spheres, and no dynamic trial shows the subject walking. Likely fix: add "
        "facing = [x, y] (the lab direction the subject faces) to [markers].")


def _tags(session, trial: str, rig, calibration_file, *, progress: bool, force: bool):
    """The tags of a sphere session with tags: their points (centres and corners) as
    MarkerTrajectories (residuals, camera counts) and the triangulation (for view errors), or
    (None, None) without tags. Their 2D tracks are resampled to the common instants as a tag
    session's are (:func:`capture.app.synchronisation.synchronise_trial`)."""
    from capture.app.marker_processing import residual_m, triangulate_frames
    from capture.app.synchronisation import synchronise_trial
    from capture.trial_detection import detect_trial

    tags = session.worn(session.marker_set, trial)
    if not tags:
        return None, None
    det = detect_trial(session.trial_sources(trial), tags, session.dictionary, out=session.output / trial,
                       cameras=rig, progress=progress, n_workers=session.processing.workers, force=force)
    cam_rig = rig if list(rig.names) == list(det.cameras) else type(rig)([rig[c] for c in det.cameras])
    observations, _ = synchronise_trial(session, trial, det.observations, det.labels, det.cameras, cam_rig,
                                        calibration_file)
    tri = triangulate_frames(cam_rig, observations, session.processing.min_cameras, progress=progress)
    traj = MarkerTrajectories(det.labels, session.rate, tri.points, residuals=residual_m(cam_rig, tri, tri.points),
                              n_cameras=tri.n_cameras)
    return traj, tri


def _labeller(session, rig, model, static_tracks, tag_traj, *, progress: bool):
    """Label the static trial: the subject's marker geometry (CalibratedLabeller)."""
    from capture.labelling_static import label_static

    spheres = session.spheres
    groups = spheres.groups_of(_sphere_labels(session, model))
    fixed = None
    if tag_traj is not None:
        centres = [k for k in tag_traj.labels if k in session.marker_set]
        fixed = tag_traj.select(centres)
    hand = None
    if spheres.hand_labels is not None:
        path = spheres.hand_labels
        read = {".c3d": MarkerTrajectories.from_c3d, ".trc": MarkerTrajectories.from_trc}.get(
            path.suffix.lower(), MarkerTrajectories.from_csv)
        hand = read(path)
        log.info("track %s: labelled from %s (hand labels)", session.static_trial, spheres.hand_labels)
        return label_static(model, static_tracks, hand_labels=hand, marker_groups=groups, fixed=fixed,
                            extra_segments=_extra_segments(model))
    forward, given = _facing(session, rig, progress)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)         # a doubtful labelling is said below
        labeller = label_static(model, static_tracks, forward=forward, marker_groups=groups, fixed=fixed)
        if not labeller.quality.sure and not given:        # facing the other way along the walkway?
            try:
                other = label_static(model, static_tracks, forward=-forward, marker_groups=groups, fixed=fixed)
            except MarkerlabError:
                other = None
            if other is not None and (other.quality.sure or
                                      max(other.quality.landmark_rms.values()) <
                                      max(labeller.quality.landmark_rms.values())):
                labeller = other
    return labeller


def _extra_segments(model) -> dict:
    """The template's segments of markers the model does not use (e.g. the trochanters)."""
    from capture.marker_template import LabellingTemplate, TemplateError

    try:
        return dict(LabellingTemplate.for_model(model).segments)
    except TemplateError:
        return {}


def _sphere_labels(session, model) -> list[str]:
    """The session's sphere labels: the template's markers (and the model's) that are not tags."""
    from capture.marker_template import LabellingTemplate, TemplateError, segment_markers

    labels = [m for v in segment_markers(model).values() for m in v]
    try:
        labels += [m for m in LabellingTemplate.for_model(model).labels if m not in labels]
    except TemplateError:
        pass
    if session.spheres.colour is None:
        labels += [m for m in session.spheres.colours if m not in labels]
    return [m for m in labels if m not in session.marker_set]


def _model(session):
    """The session's model (kinematics.model.Model) whose segments the spheres are labelled on."""
    choice = session.model
    return choice.model()


def _view_errors(rig, tables, tracks, rows: np.ndarray) -> np.ndarray:
    """(n_cams, n_frames, n_columns) pixel distance of each sample's projection from the blob it
    was reconstructed from (`rows`: its row of ``tracks.points``, -1 none); NaN = not seen."""
    pts = tracks.points
    err = np.full((len(rig),) + rows.shape, np.nan)
    f, col = np.nonzero(rows >= 0)
    r = rows[f, col]
    for c, (cam, t) in enumerate(zip(rig, tables)):
        v = pts.views[r, c]
        has = v >= 0
        err[c, f[has], col[has]] = np.linalg.norm(cam.project(pts.points[r[has]]) - t.centres[v[has]], axis=1)
    return err


def _track_inputs(session, trial: str, static: bool, labeller_file: Path, calib_file: Path) -> dict:
    """What the track step of a sphere trial depends on, for its cache record."""
    sources = session.trial_sources(trial)
    inputs = {"videos": {c: file_fingerprint(p) for c, p in sources.items()},
              "calibration": file_fingerprint(calib_file), "markers": session.marker_spec,
              "processing": session.processing_spec, "model": session.model_file,
              "hand_labels": file_fingerprint(session.spheres.hand_labels) if session.spheres.hand_labels else None}
    if static and session.spheres.facing is None and session.spheres.hand_labels is None:
        inputs["walking"] = {t: {c: file_fingerprint(p) for c, p in session.trials[t].items()}
                             for t in session.trials if t != trial}
    if not static:
        inputs["labeller"] = file_fingerprint(labeller_file)
    return inputs


def _trial_tracks(session, trial: str, rig, t0: float, *, progress: bool, force: bool):
    """The trial's blob tables and tracks (:func:`sphere_points`); PipelineError if no sphere
    was reconstructed."""
    proc = session.processing
    tables, tracks = sphere_points(session, trial, rig, progress=progress, force=force)
    if not len(tracks.points):
        raise PipelineError(
            f"Trial {trial!r} ({session.trial_dir(trial)}): no sphere was matched in {proc.min_cameras} or more "
            f"cameras in any frame. Likely fix: check that the videos show the spheres and that their colour "
            f"groups in {session.path} ([markers] colours) are the spheres' colours.")
    log.info("track %s: %d blobs in %d cameras, %d points, %d tracks (%.1f s)", trial,
             sum(len(t) for t in tables), len(tables), len(tracks.points), tracks.n_tracks,
             time.perf_counter() - t0)
    return tables, tracks


def _trial_labeller(session, trial: str, rig, model, tracks, tag_traj, labeller_file: Path, *, static: bool,
                    progress: bool):
    """The subject's CalibratedLabeller: from the static trial (labelled and saved), else read
    from `labeller_file`; and the files written."""
    from capture.labelling import CalibratedLabeller

    written = []
    if static:
        labeller = _labeller(session, rig, model, tracks, tag_traj, progress=progress)
        written.append(labeller.save(labeller_file))
        (log.info if labeller.quality.sure else log.warning)("track %s: %s", trial, labeller.quality.summary())
    else:
        if not labeller_file.is_file():
            raise PipelineError(f"Trial {trial!r}: the static trial {session.static_trial!r} has not been "
                                f"labelled ({labeller_file} is missing). Likely fix: run `markerlab track "
                                f"{session.root} --trial {session.static_trial}` first.")
        labeller = CalibratedLabeller.load(labeller_file)
    return labeller, written


def _label_spheres(session, trial: str, labeller, tracks, tag_traj):
    """The trial labelled (:func:`capture.labelling.label_trial`, the markers the trial wears and
    the tags' centres held): trajectories, report and each sample's row of ``tracks.points``;
    the labelling's warnings logged."""
    from capture.labelling import label_trial

    worn = [k for k in session.worn({k: 0 for k in labeller.labels}, trial) if k in labeller.labels]
    fixed = None
    if tag_traj is not None:
        fixed = tag_traj.select([k for k in tag_traj.labels if k in labeller.fixed])
        worn = sorted(set(worn) | set(fixed.labels), key=labeller.labels.index)
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        labelled, report, rows = label_trial(labeller, tracks, rate=session.rate, labels=worn, fixed=fixed,
                                             with_rows=True)
    for w in caught:
        log.warning("track %s: %s", trial, w.message)
    return labelled, report, rows


def _save_tracking(path: Path, raw: MarkerTrajectories, measured, view_error) -> Path:
    """``tracking.npz``: which samples were measured, the raw points (m), residuals (m), view
    errors (px) and camera counts."""
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, measured=measured, points_m=raw.positions,
                                                       residual_m=np.asarray(raw.residuals),
                                                       view_error_px=view_error,
                                                       n_cameras=np.asarray(raw.n_cameras)))
    return path


def _summary_part(trial: str, rig, tables, tracks, traj, measured, view_error, report, labeller, *,
                  static: bool, axes: str, t0: float) -> dict:
    """The trial's part of ``summary.json``: its markers' summary and its labelling."""
    from capture.app.marker_processing import marker_summary

    summary = marker_summary(traj, measured, view_error, list(rig.names))
    summary["trial"] = trial
    summary["axes"] = {"markers.c3d": axes, "markers.trc": axes, "markers.csv": "lab"}
    summary["seconds"] = time.perf_counter() - t0
    part = {"trial": trial, "markers": summary, "labelling": report.as_dict()}
    part["labelling"]["blobs"] = {name: int(len(t)) for name, t in zip(rig.names, tables)}
    part["labelling"]["points"] = int(len(tracks.points))
    if static:
        part["labelling"]["static"] = labeller.quality.as_dict()
        part["labelling"]["static"]["summary"] = labeller.quality.summary()
    return part


def track_spheres(session, trial: str, rig, *, progress: bool = True, force: bool = False,
                  cache: StepCache | None = None, calibration_file=None) -> MarkerTrajectories:
    """Detect, reconstruct, label, gap-fill and filter one trial of identical spheres.

    Parameters
    ----------
    session : capture.app.session.Session
        ``markers.kind = "spheres"``.
    trial : str
    rig : CameraRig
        Calibrated cameras, in session order.
    progress, force, cache, calibration_file
        As :func:`capture.app.track.track_trial`.

    Returns
    -------
    MarkerTrajectories
        The labelled spheres (every label the static trial gave), the tags' points, then the
        unlabelled trajectories ``*0``, ``*1``, ...: lab metres after gap filling and low-pass
        filtering, with residuals (metres) and camera counts of the measured samples.

    Raises
    ------
    StaticLabellingError
        The static trial could not be labelled (the message names the segments and how to
        label a frame by hand).
    PipelineError
        Nothing was reconstructed, or a dynamic trial is tracked before the static one.
    """
    from capture.app.marker_processing import process_markers, read_tracked, tag_groups
    from capture.app.plots import plot_marker_quality, plot_reprojection_errors

    out = session.output / trial
    out.mkdir(parents=True, exist_ok=True)
    cache = cache or StepCache(session.output)
    static = trial == session.static_trial
    labeller_file = session.output / LABELLER_FILE
    calib_file = calibration_path(session, calibration_file)
    inputs = _track_inputs(session, trial, static, labeller_file, calib_file)
    files = [out / "markers.c3d", out / "markers.trc", out / "markers.csv", out / "summary.json"]
    key = f"track/{trial}"
    if not force and cache.fresh(key, inputs):
        log.info("track %s: up to date", trial)
        return read_tracked(out)

    t0 = time.perf_counter()
    proc = session.processing
    model = _model(session)
    tables, tracks = _trial_tracks(session, trial, rig, t0, progress=progress, force=force)
    warning = out_of_step_warning(session, trial, rig.names, calib_file)
    if warning:
        warnings.warn(warning, stacklevel=2)
    tag_traj, tag_tri = _tags(session, trial, rig, calib_file, progress=progress, force=force)
    labeller, written = _trial_labeller(session, trial, rig, model, tracks, tag_traj, labeller_file,
                                        static=static, progress=progress)
    labelled, report, rows = _label_spheres(session, trial, labeller, tracks, tag_traj)
    # the spheres' columns (the tags' come from their own triangulation, with their corners)
    keep = [k for k in labelled.labels if k not in labeller.fixed]
    spheres = labelled.select(keep)
    sphere_rows = rows[:, [labelled.labels.index(k) for k in keep]]
    raw = spheres if tag_traj is None else _join(tag_traj, spheres)
    measured = np.isfinite(raw.positions[..., 0])
    traj = process_markers(raw, max_gap=proc.max_gap, cutoff=proc.cutoff, rigid_groups=tag_groups(session, raw.labels))
    written += [traj.to_c3d(files[0], axes=proc.axes), traj.to_trc(files[1], axes=proc.axes),
                traj.to_csv(files[2])]
    view_error = _view_errors(rig, tables, tracks, sphere_rows)
    if tag_tri is not None:                                  # the tags' columns come first
        view_error = np.concatenate([tag_tri.view_error, view_error], axis=2)
    np_save = _save_tracking(out / "tracking.npz", raw, measured, view_error)
    part = _summary_part(trial, rig, tables, tracks, traj, measured, view_error, report, labeller,
                         static=static, axes=proc.axes, t0=t0)
    _update_summary(out / "summary.json", part, replace_all=True)
    written += [files[3], np_save]
    written.append(plot_marker_quality(traj, out / "marker_quality.png", measured=measured,
                                       title=f"{trial}: marker residuals and gaps"))
    written.append(plot_reprojection_errors({c: view_error[k] for k, c in enumerate(rig.names)},
                                            out / "reprojection.png",
                                            title=f"{trial}: marker reprojection error per camera"))
    cache.record(key, inputs, written)
    log.info("track %s: %d spheres labelled (%.1f %% of %d points; %d unlabelled trajectories, %d swaps "
             "corrected), median residual %s mm (%.1f s)", trial, len(keep) - report.unlabelled_tracks,
             100 * report.labelled_fraction, report.n_samples, report.unlabelled_tracks, report.swaps_corrected,
             fmt_number(part["markers"]["residual_mm"]["median"]), time.perf_counter() - t0)
    return traj


def out_of_step_warning(session, trial: str, cameras, calibration_file) -> str:
    """The warning for a sphere trial filmed by cameras out of step ("" when they are in step).

    Identical spheres are matched between cameras frame by frame, before they have an identity
    over time, so their detections are not resampled to the common instants as tags' tracks are:
    each camera's offset (session.toml's ``time_offsets``, else the calibration board's) moves a
    sphere by its speed times the offset. The warning names the cameras, their offsets and what
    that is at 1 m/s.
    """
    from calibration.synchronisation import SynchronisationError, TimeOffsets
    from capture.app.synchronisation import _board_offsets

    names = list(cameras)
    if session.time_offsets:
        try:
            offsets = TimeOffsets.given(names, dict(session.time_offsets), session.rate)
        except (SynchronisationError, TypeError, ValueError):
            return ""
    else:
        offsets = _board_offsets(calibration_file, names)
    if offsets is None:
        return ""
    late = [(n, o) for n, o in zip(names, offsets.correction_s) if o != 0.0]
    if not late:
        return ""
    worst = max(abs(o) for _, o in late)
    listed = ", ".join(f"{n!r} {1e3 * o:+.2f} ms" for n, o in late)
    return (f"trial {trial!r}: cameras out of step ({listed} from {names[0]!r}); identical spheres are "
            "matched between cameras frame by frame, so their detections are used as recorded (tags' tracks "
            f"are resampled): a sphere moving at 1 m/s is placed up to {1e3 * worst:.0f} mm off along its path. "
            "Likely fix: synchronise the cameras (a shared trigger, or a recording started on one clock), or "
            "put tags on the segments that move fast")


def _join(a: MarkerTrajectories, b: MarkerTrajectories) -> MarkerTrajectories:
    """Columns of `a` then of `b` (same frames and rate)."""
    return MarkerTrajectories(list(a.labels) + list(b.labels), a.rate,
                              np.concatenate([a.positions, b.positions], axis=1),
                              residuals=np.concatenate([np.asarray(a.residuals), np.asarray(b.residuals)], axis=1),
                              n_cameras=np.concatenate([np.asarray(a.n_cameras), np.asarray(b.n_cameras)], axis=1))
