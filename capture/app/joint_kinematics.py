"""Step 3, kinematics: the model calibrated on the static trial, joint kinematics of each trial.

:func:`kinematics_session` calibrates the model on the static trial (CAST, Cappozzo et al.
1995, for a model file; hip centres and foot offsets for Plug-in Gait; the model is chosen and
reloaded by :mod:`kinematics.registry`) -> ``output/model_calibration.toml``; for every
dynamic trial the segment poses, joint angles (degrees in the files) and joint translations ->
``<trial>/angles.mot``, ``angles.csv``, ``poses.npz``, the ``kinematics`` part of
``summary.json``, ``<trial>/angles.png``. :func:`kinematics_from_files` does the same for
marker files of any system (C3D, TRC, CSV).

Units: lab metres inside (docs/conventions.md), degrees in angle files; NaN = missing.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture.app.session import Processing
from capture.app.steps import (
    PipelineError,
    StepCache,
    _update_summary,
    file_fingerprint,
    write_json,
)
from capture.app.track import _read_tracked, process_markers
from capture.trajectories import MarkerTrajectories, atomic_write
from kinematics.model import MAX_ROTATION_DILUTION
from kinematics.validation import MarkerlabError

__all__ = [
    "Kinematics",
    "calibrate_model",
    "compute_kinematics",
    "kinematics_from_files",
    "kinematics_session",
    "load_calibrated_model",
    "read_markers",
    "trial_kinematics",
    "write_kinematics",
]

log = logging.getLogger("markerlab")

_DEFAULTS = Processing()


def load_calibrated_model(model, static: MarkerTrajectories, *, subject=None, where: str = "the static trial"):
    """Calibrate the model named by `model` on static-trial markers (:mod:`kinematics.registry`).

    Parameters
    ----------
    model : str, Path or None
        ``"default"`` / None, ``"plugingait"``, or a model TOML file.
    static : MarkerTrajectories
    subject : kinematics.plugingait.Subject, optional
        Plug-in Gait's measurements.
    where : str
        The static trial, as messages name it.

    Raises
    ------
    MissingMarkersError
        The static trial lacks markers the model needs (named, with `where` in the message), or
        was recorded with another marker set (ForeignMarkerSetError: its labels listed).
    """
    from kinematics.registry import choose_model

    return choose_model(model).calibrate(static, subject=subject, where=where)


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
    unposed_diluted : dict segment -> int
        Frames left without a pose because the segment's seen cluster markers fix its
        orientation too imprecisely (:meth:`kinematics.model.CalibratedModel.diluted_frames`).
    """

    times: np.ndarray
    poses: dict
    angles: dict
    translations: dict
    joints: dict = field(default_factory=dict)
    unposed_diluted: dict = field(default_factory=dict)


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
    diluted = model.diluted_frames(traj) if hasattr(model, "diluted_frames") else {}
    unposed = {seg: int((weak & np.isnan(poses[seg][:, 0, 0])).sum()) for seg, weak in diluted.items()}
    return Kinematics(np.asarray(traj.times), poses, angles, translations, joints,
                      {seg: n for seg, n in unposed.items() if n})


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
                                           for s, T in kin.poses.items()},
               "unposed_diluted_frames": dict(kin.unposed_diluted)}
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


def _cameras_behind(session, static_traj: MarkerTrajectories) -> str:
    """Which cameras of the static trial detected the markers the model lacks, and the cameras
    its checks flagged (:func:`capture.app.camera_checks.explain_missing`)."""
    from capture.app.camera_checks import explain_missing

    have = {lab: np.isfinite(static_traj.positions[:, j]).all(axis=-1).mean()
            for j, lab in enumerate(static_traj.labels)}
    try:
        needed = session.model.markers()
    except MarkerlabError:
        return ""
    missing = [m for m in needed if have.get(m, 0.0) < 0.5]
    return explain_missing(session.output / session.static_trial, missing) if missing else ""


def kinematics_session(session, trials: Sequence[str], tracked: Mapping[str, MarkerTrajectories], *,
                       cache: StepCache | None = None, force: bool = False) -> dict:
    """Calibrate the model on the static trial, then joint kinematics of each dynamic trial.

    :func:`calibrate_model` then :func:`trial_kinematics` for each trial (the batch graph runs
    them as separate tasks).

    Parameters
    ----------
    session : capture.app.session.Session
    trials : sequence of str
        Dynamic trials to process.
    tracked : mapping trial -> MarkerTrajectories
        Tracked markers of the static trial and of `trials` (read from output/ if absent).

    Returns
    -------
    dict trial -> Kinematics
        The trials computed (those up to date are left out).
    """
    cache = cache or StepCache(session.output)
    model = calibrate_model(session, tracked.get(session.static_trial), cache=cache, force=force)
    results = {}
    for trial in trials:
        kin = trial_kinematics(session, trial, model, tracked.get(trial), cache=cache, force=force)
        if kin is not None:
            results[trial] = kin
    return results


def calibrate_model(session, static: MarkerTrajectories | None = None, *, cache: StepCache | None = None,
                    force: bool = False):
    """The session's model calibrated on its static trial -> ``output/model_calibration.toml``.

    Parameters
    ----------
    session : capture.app.session.Session
    static : MarkerTrajectories, optional
        The static trial's tracked markers, lab metres, NaN = missing (default: read from
        ``output/<static>/``).
    cache, force
        As :func:`capture.app.calibrate.calibrate_session`; the file is reused while the
        static trial's markers and the model file are unchanged.

    Returns
    -------
    CalibratedModel
    """
    cache = cache or StepCache(session.output)
    static_name = session.static_trial
    static_csv = session.output / static_name / "markers.csv"
    if static is None and not static_csv.is_file():
        raise PipelineError(f"The static trial {static_name!r} has not been tracked ({static_csv} is missing). "
                            f"Likely fix: run `markerlab track {session.root} --trial {static_name}` first.")
    model_file = session.output / "model_calibration.toml"
    from kinematics.model import MissingMarkersError
    from kinematics.registry import load_calibration, plugingait_subject

    choice = session.model
    inputs = {"static": file_fingerprint(static_csv),
              "model": file_fingerprint(choice.path) if session.model_path else choice.spec}
    if session.subject_path is not None:
        inputs["subject"] = file_fingerprint(session.subject_path)
    if not force and cache.fresh("model", inputs):
        return load_calibration(model_file)
    static_traj = static or _read_tracked(session.output / static_name)
    subject = plugingait_subject(subject_file=session.subject_path) if choice.is_plugingait else None
    try:
        model = load_calibrated_model(session.model_file, static_traj, subject=subject,
                                      where=f"static trial {static_name!r} ({session.trial_dir(static_name)})")
    except MissingMarkersError as exc:
        raise type(exc)(f"{exc} {_cameras_behind(session, static_traj)}".strip()) from None
    model.save(model_file)
    cache.record("model", inputs, [model_file])
    log.info("kinematics: model %r calibrated on static trial %r -> %s", model.name, static_name, model_file)
    return model


def trial_kinematics(session, trial: str, model, traj: MarkerTrajectories | None = None, *,
                     cache: StepCache | None = None, force: bool = False) -> Kinematics | None:
    """Joint kinematics of one dynamic trial -> ``output/<trial>/angles.mot``, ``angles.csv``,
    ``poses.npz``, ``angles.png`` and the ``kinematics`` part of its ``summary.json``.

    Parameters
    ----------
    session : capture.app.session.Session
    trial : str
    model : CalibratedModel
        From :func:`calibrate_model` (saved as ``output/model_calibration.toml``).
    traj : MarkerTrajectories, optional
        The trial's tracked markers, lab metres, NaN = missing (default: read from
        ``output/<trial>/``).
    cache, force
        As :func:`calibrate_model`; the step is skipped while the trial's markers and the
        model calibration file are unchanged.

    Returns
    -------
    Kinematics or None
        None when the trial's kinematics were up to date.
    """
    cache = cache or StepCache(session.output)
    out = session.output / trial
    key = f"kinematics/{trial}"
    t_inputs = {"markers": file_fingerprint(out / "markers.csv"),
                "model": file_fingerprint(session.output / "model_calibration.toml")}
    if not force and cache.fresh(key, t_inputs):
        log.info("kinematics %s: up to date", trial)
        return None
    traj = traj or _read_tracked(out)
    kin = compute_kinematics(model, traj)
    files, summary = write_kinematics(out, kin, truth=_truth_angles(session, trial),
                                      title=f"{trial}: joint angles (deg)")
    files.append(_update_summary(out / "summary.json", {"kinematics": summary}))
    cache.update_output(f"track/{trial}", out / "summary.json")
    cache.record(key, t_inputs, files)
    for seg, n in kin.unposed_diluted.items():
        log.info("kinematics %s: segment %s has no pose in %d frame%s: its markers seen there fix its "
                 "orientation over %gx less precisely than its whole cluster", trial, seg, n,
                 "" if n == 1 else "s", MAX_ROTATION_DILUTION)
    log.info("kinematics %s: %d frames, %d angles -> %s", trial, len(kin.times), len(kin.angles), out)
    return kin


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
                          cutoff: float | None | str = "auto", subject=None, marker_diameter: float | None = None,
                          flat_foot: bool | None = None) -> tuple[Kinematics, Path]:
    """Joint kinematics of a marker file from any system: fill, filter, calibrate, angles.

    Parameters
    ----------
    markers : str or Path
        The dynamic trial (C3D, TRC or markerlab CSV).
    static : str or Path
        The static trial in the same format family, with every landmark of the model.
    model : str or Path, optional
        ``"default"`` (or None: the lower-limb model shipped with markerlab), ``"plugingait"``
        (Vicon Plug-in Gait from the raw markers), or a model TOML file.
    out : str or Path, optional
        Output folder (default: ``<markers stem>_kinematics`` next to the markers file).
    max_gap
        As :func:`process_markers`.
    cutoff : float, None or "auto"
        Low-pass cut-off of the marker paths, Hz; None = no filter. ``"auto"``: none for
        Plug-in Gait (another system's paths come filtered, and Vicon's angles were computed from
        them as stored), the pipeline's default for the other models.
    subject : str or Path, optional
        Plug-in Gait: a subject file; without it the measurements come from the static C3D's
        PROCESSING group (:func:`kinematics.registry.plugingait_subject`).
    marker_diameter : float, optional
        Plug-in Gait with PROCESSING measurements: marker diameter, metres (default 14 mm).
    flat_foot : bool, optional
        Plug-in Gait with PROCESSING measurements: the flat-foot option (default off).

    Returns
    -------
    (Kinematics, Path)
        The kinematics and the output folder, holding angles.mot, angles.csv (degrees),
        poses.npz, angles.png, model_calibration.toml and summary.json.
    """
    from kinematics.model import MissingMarkersError
    from kinematics.registry import choose_model, plugingait_subject

    choice = choose_model(model)
    if cutoff == "auto":
        cutoff = None if choice.is_plugingait else _DEFAULTS.cutoff
    mpath = Path(markers)
    out = mpath.parent / f"{mpath.stem}_kinematics" if out is None else Path(out)
    traj = read_markers(mpath)
    static_traj = read_markers(static)
    traj = process_markers(traj, max_gap=max_gap, cutoff=cutoff)
    static_traj = process_markers(static_traj, max_gap=max_gap, cutoff=cutoff)
    where = f"static file {static}"
    subj = None
    if choice.is_plugingait:
        extras = static_traj.c3d_extras
        subj = plugingait_subject(subject_file=subject, marker_diameter=marker_diameter, flat_foot=flat_foot,
                                  processing=extras.parameters.get("PROCESSING") if extras else None,
                                  source=where)
    cal = choice.calibrate(static_traj, subject=subj, where=where)
    try:
        kin = compute_kinematics(cal, traj)
    except MissingMarkersError as exc:
        raise MissingMarkersError(f"markers file {mpath}: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    cal.save(out / "model_calibration.toml")
    _, summary = write_kinematics(out, kin, title=f"{mpath.name}: joint angles (deg)")
    write_json(out / "summary.json", {"markers_file": str(mpath), "static_file": str(static),
                                      "model": cal.name, "frames": traj.n_frames, "rate_hz": traj.rate,
                                      "cutoff_hz": cutoff, "kinematics": summary})
    return kin, out
