"""The demo: render a synthetic session, run the whole pipeline on it, compare with its truth.

:func:`run_demo` renders a session with :func:`synthetic_images.session.make_session`
(default: 4 cameras, 1280 x 720, calibration footage, a static and a walking trial), runs
:func:`capture.app.pipeline.run_session` on it, and measures the outputs against the truth the
renderer wrote:

- calibration, per camera: camera-centre error (mm), rotation error (the angle of
  ``R_est R_true^T``, degrees), RMS reprojection error of the calibration (px);
- markers, walking trial: RMS 3D error over every reconstructed sample of every worn
  marker point (mm; gap-filled samples included), and the percentage of frames in which
  each marker has a position;
- joints, walking trial: RMS error of every joint angle against the model applied to the
  true marker positions (degrees), over the frames that have a value, and the percentage of
  frames in which each joint has all its angles;
- labels, walking trial of identical spheres: of the markers' reconstructed samples (a
  sample within 10 mm of a marker's true position, labelled or not), the percentage carrying
  that marker's label; the samples whose label is another marker's (within 10 mm of that
  marker) and the longest run of frames a label stays on another marker.

With ``model="plugingait"`` (``markerlab demo --model plugingait``) the subject wears Plug-in
Gait's lower-body markers as tags (:mod:`synthetic_images.plugingait`) and the session names
Plug-in Gait and its subject file; the joint rows then compare Plug-in Gait's angles from the
camera-tracked markers with Plug-in Gait's angles from the true marker paths (the model
calibrated on the true static trial with the same measurements): the error of the measurement
chain, not of the model, which docs/plugingait.md validates against Vicon's own outputs.

A rerun in the same folder with the same options reuses the rendered session and the
pipeline's finished steps.
"""

from __future__ import annotations

import importlib.util
import json
import time
from pathlib import Path

import numpy as np

from capture.app.pipeline import log, write_json
from capture.app.text import fmt_number
from kinematics.validation import MarkerlabError

__all__ = ["DEMO_SESSION", "QUICK_SESSION", "compare_with_truth", "format_table", "labels_against_truth",
           "run_demo"]

#: make_session arguments of the default demo (4 cameras, 1280 x 720).
DEMO_SESSION = {"cameras": 4, "size": (1280, 720), "frames": 100, "static_frames": 5,
                "calibration_frames": 60, "seed": 0}
#: ... and of ``--quick``.
QUICK_SESSION = {"cameras": 4, "size": (960, 540), "frames": 40, "static_frames": 3,
                 "calibration_frames": 40, "seed": 0}
#: Image size of every Plug-in Gait demo (``--quick`` too): its 60 mm knee and ankle tags and 70 mm foot tags
#: are seen 45 deg off face-on, 10-14 px at 960 x 540, too small to decode in both cameras.
PLUGINGAIT_SIZE = (1280, 720)


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def labels_against_truth(session, trial: str = "walking", tol: float = 0.01) -> dict:
    """How right the labels of a synthetic trial of identical spheres are (module docstring).

    Parameters
    ----------
    session : capture.app.session.Session
        A processed synthetic session (its ``truth`` folder and ``output/<trial>``).
    trial : str
        The trial compared.
    tol : float
        Metres: a reconstructed sample within `tol` of a marker's true position is a sample of
        that marker (the nearest one when several are).

    Returns
    -------
    dict
        ``{"right_percent", "measured_samples", "right_samples", "wrong_samples",
        "longest_wrong_frames", "unlabelled_samples"}``; empty without the trial's raw labelled
        samples (``tracking.npz`` ``points_m``) or its truth.
    """
    from capture.gapfill import gap_runs
    from capture.trajectories import MarkerTrajectories
    from synthetic_images.truth import TruthFolder, read_markers

    if session.truth is None:
        return {}
    tm, npz, csv = (TruthFolder(session.truth).markers(trial), session.output / trial / "tracking.npz",
                    session.output / trial / "markers.csv")
    if not (tm.is_file() and npz.is_file() and csv.is_file()):
        return {}
    with np.load(npz) as z:
        if "points_m" not in z.files:
            return {}
        P = z["points_m"]
    names = MarkerTrajectories.from_csv(csv).labels
    labels, true = read_markers(tm)
    n = min(len(true), len(P))
    P, true = P[:n], true[:n]
    d = np.linalg.norm(P[:, :, None] - true[:, None], axis=-1)                 # (F, columns, markers)
    near = d < tol
    nearest = np.where(np.isfinite(d).any(axis=-1), np.nanargmin(np.where(np.isfinite(d), d, np.inf), axis=-1), -1)
    own = np.array([labels.index(lab) if lab in labels else -1 for lab in names])
    close = near.any(axis=-1)                                                   # a sample of some marker
    measured = np.zeros(true.shape[:2], bool)
    f, c = np.nonzero(close)
    measured[f, nearest[f, c]] = True
    labelled = own >= 0
    right_at = close & labelled[None] & (nearest == own[None])
    right = np.zeros(true.shape[:2], bool)
    f, c = np.nonzero(right_at)
    right[f, own[c]] = True
    wrong = close & labelled[None] & (nearest != own[None])
    _, start, stop = gap_runs(wrong[:, labelled]) if wrong[:, labelled].any() else (None, np.zeros(0), np.zeros(0))
    return {"right_percent": 100.0 * float(right.sum() / max(measured.sum(), 1)),
            "measured_samples": int(measured.sum()), "right_samples": int(right.sum()),
            "wrong_samples": int(wrong.sum()), "longest_wrong_frames": int((stop - start).max()) if len(start) else 0,
            "unlabelled_samples": int((close & ~labelled[None]).sum())}


def compare_with_truth(session, trial: str = "walking") -> dict:
    """Errors of a processed synthetic session against its truth (see the module docstring).

    Returns
    -------
    dict
        ``{"calibration": {camera: {"position_mm", "rotation_deg", "reprojection_px"}},
        "markers": {"rms_mm", "coverage", "measured"}, "joints": {joint: {angle: rms_deg}},
        "joint_coverage": {joint: percent}}``; coverage and measured are percentages of frames
        per marker label, joint_coverage of frames in which a joint has every angle.
    """
    from calibration.rig import CameraRig
    from capture.trajectories import MarkerTrajectories
    from kinematics.io import read_angles_csv
    from synthetic_images.truth import TruthFolder, read_angles, read_markers, read_rig

    out = session.output
    result: dict = {"calibration": {}, "markers": {}, "joints": {}, "joint_coverage": {}}
    if session.truth is None:
        return result
    labels = labels_against_truth(session, trial)
    if labels:
        result["labels"] = labels
    truth = TruthFolder(session.truth)
    cal_file = out / "calibration.toml"
    if cal_file.is_file() and truth.rig.is_file():
        est, true = CameraRig.load(cal_file), read_rig(truth.rig)
        quality = json.loads((out / "calibration.json").read_text()) if (out / "calibration.json").is_file() else {}
        for cam in true:
            if cam.name not in est:
                continue
            e = est[cam.name]
            result["calibration"][cam.name] = {
                "position_mm": 1000.0 * float(np.linalg.norm(e.center - cam.center)),
                "rotation_deg": _rotation_angle_deg(e.rotation_matrix, cam.rotation_matrix),
                "reprojection_px": quality.get("cameras", {}).get(cam.name, {}).get("rms_px"),
            }
    tm = truth.markers(trial)
    mm = out / trial / "markers.csv"
    if tm.is_file() and mm.is_file():
        labels, true_pos = read_markers(tm)
        traj = MarkerTrajectories.from_csv(mm)
        common = [lab for lab in labels if lab in traj.labels]
        n = min(len(true_pos), traj.n_frames)
        est = traj.select(common).positions[:n]
        ref = true_pos[:n, [labels.index(lab) for lab in common]]
        err = np.linalg.norm(est - ref, axis=-1)
        ok = np.isfinite(err)
        measured = None
        tracking = out / trial / "tracking.npz"
        if tracking.is_file():
            with np.load(tracking) as z:
                m = z["measured"][:n]
            measured = {lab: 100.0 * float(m[:, traj.labels.index(lab)].mean()) for lab in common}
        result["markers"] = {
            "rms_mm": 1000.0 * float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else None,
            "median_mm": 1000.0 * float(np.median(err[ok])) if ok.any() else None,
            "coverage": {lab: 100.0 * float(ok[:, k].mean()) for k, lab in enumerate(common)},
            "measured": measured,
        }
    ta, ea = truth.angles(trial), out / trial / "angles.csv"
    if ta.is_file() and ea.is_file():
        _, true_cols = read_angles(ta)
        _, est_cols = read_angles_csv(ea)
        if session.model.is_plugingait:
            from kinematics.plugingait import JOINTS as joints
        else:
            from kinematics.model import load_model

            joints = load_model(session.model_path).joints
        for joint in joints.values():
            per, valued = {}, None
            for angle, col in zip(joint.angles, joint.columns):
                if col in true_cols and col in est_cols:
                    n = min(len(true_cols[col]), len(est_cols[col]))
                    d = est_cols[col][:n] - true_cols[col][:n]
                    ok = np.isfinite(d)
                    valued = ok if valued is None else valued & ok
                    per[angle] = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else None
            result["joints"][joint.name] = per
            if valued is not None:
                result["joint_coverage"][joint.name] = 100.0 * float(valued.mean())
    return result


def format_table(summary: dict) -> str:
    """The demo's comparison with the truth as plain text."""
    lines = [f"markerlab demo: {summary.get('seconds', float('nan')):.0f} s"]
    if summary.get("notes"):
        lines += [f"note: {n}" for n in summary["notes"]]
    cal = summary.get("calibration", {})
    if cal:
        lines += ["", "calibration         centre (mm)  rotation (deg)  reprojection (px)"]
        for cam, v in cal.items():
            lines.append(f"  {cam:16s} {fmt_number(v.get('position_mm'), 2):>11s}  {fmt_number(v.get('rotation_deg'), 4):>14s}"
                         f"  {fmt_number(v.get('reprojection_px'), 3):>17s}")
    m = summary.get("markers", {})
    if m:
        cov = m.get("coverage", {}) or {}
        centres = {k: v for k, v in cov.items() if "_c" not in k}
        lines += ["", f"markers (walking)   RMS {fmt_number(m.get('rms_mm'), 3)} mm, median {fmt_number(m.get('median_mm'), 3)} mm "
                      f"over every reconstructed sample",
                  "  % of frames with a position (tag centres / spheres):"]
        row = []
        for lab, v in centres.items():
            row.append(f"{lab} {v:5.1f}")
            if len(row) == 6:
                lines.append("    " + "  ".join(row))
                row = []
        if row:
            lines.append("    " + "  ".join(row))
    labels = summary.get("labels", {})
    if labels:
        lines += ["", f"labels (walking)    {fmt_number(labels.get('right_percent'), 2)} % of the markers' "
                      f"{labels.get('measured_samples')} reconstructed samples carry the right label; "
                      f"{labels.get('wrong_samples')} another marker's (longest {labels.get('longest_wrong_frames')} "
                      f"frames); {labels.get('unlabelled_samples')} left unlabelled"]
    joints = summary.get("joints", {})
    if joints:
        cover = summary.get("joint_coverage", {}) or {}
        if summary.get("model") == "plugingait":
            lines += ["", "Plug-in Gait angles (walking): tracked markers against the true marker paths, "
                          "RMS (deg); % of frames with a value"]
        else:
            lines += ["", "joint angles (walking), RMS error (deg); % of frames with a value"]
        width = max(9, *(len(j) for j in joints))
        for j, per in joints.items():
            lines.append(f"  {j:{width}s}" + "".join(f"  {a:>18s} {fmt_number(v, 3):>6s}" for a, v in per.items())
                         + (f"  {cover[j]:5.1f} %" if j in cover else ""))
    return "\n".join(lines)


def run_demo(out="markerlab-demo", *, markers: str = "aruco", colours: int = 1, quick: bool = False,
             progress: bool = True, json_summary: bool = False, axes: str = "lab", log_to=None,
             model: str = "default") -> dict:
    """Render (or reuse) a synthetic session in `out`, process it, and compare with its truth.

    Parameters
    ----------
    out : str or Path
        Demo folder; the session is rendered into ``out/session``.
    markers : {"aruco", "colour", "spheres"}
        Landmark markers as ArUco tags or coloured spheres (the clusters are tags), or identical
        spheres on every marker, labelled from the model and the static trial.
    colours : int
        ``"spheres"``: colour groups, 1 (white spheres) to 4.
    quick : bool
        A smaller session (:data:`QUICK_SESSION`).
    progress : bool
        Progress bars.
    json_summary : bool
        Also write ``out/summary.json``.
    axes : {"lab", "opensim"}
        Axes of the marker files for other tools (``Processing.axes``).
    log_to : callable, optional
        Called with the session's output folder once the session is rendered, before the
        pipeline runs (the command line starts ``output/markerlab.log`` there, as ``run``).
    model : {"default", "plugingait"}
        The marker set and model (:class:`synthetic_images.session.SessionSpec` ``model``);
        Plug-in Gait's session is rendered at :data:`PLUGINGAIT_SIZE`, with ArUco tags.

    Returns
    -------
    dict
        ``{"seconds", "model", "calibration", "markers", "joints", "table", "session", "output",
        "report", "notes", "ok"}``; ``ok`` is False when a step failed (the notes say which
        and why; what was measured before is still reported).
    """
    from capture.app.pipeline import run_session
    from capture.app.report import write_report
    from capture.app.session import load_session
    from synthetic_images.session import make_session
    from synthetic_images.truth import TruthFolder

    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folder = out / "session"
    params = dict(QUICK_SESSION if quick else DEMO_SESSION, markers=markers)
    if markers == "spheres":
        params["colours"] = int(colours)
    if model != "default":
        params.update(model=model, size=PLUGINGAIT_SIZE if model == "plugingait" else params["size"])
    stamp = out / "demo.json"
    previous = json.loads(stamp.read_text()) if stamp.is_file() else None
    wanted = json.loads(json.dumps(params))
    if previous != wanted or not (folder / "session.toml").is_file():
        log.info("demo: rendering %d cameras at %d x %d into %s", params["cameras"], *params["size"], folder)
        stamp.unlink(missing_ok=True)
        make_session(folder, overwrite=True, progress=progress, **params)
        write_json(stamp, wanted)
    else:
        log.info("demo: reusing the session rendered in %s", folder)
    t_render = time.perf_counter() - t0
    session = load_session(folder)
    if axes != "lab":
        session = session.with_processing(axes=axes)
    if log_to is not None:
        log_to(session.output)
        log.info("markerlab demo: session %s (rendered in %.1f s)", session.path, t_render)
    notes = []
    calibration = None
    if importlib.util.find_spec("calibration.rig_calibration") is None:
        calibration = TruthFolder(session.truth).rig
        notes.append("multi-camera calibration is not available in this installation: the pipeline used the "
                     "TRUE calibration, so the calibration rows show no error")
    seconds = {"render": t_render}
    steps: list[str] = []

    def attempt(calibration_file) -> bool:
        try:
            seconds.update(run_session(session, progress=progress, calibration=calibration_file,
                                       on_step=steps.append)["seconds"])
            return True
        except MarkerlabError as exc:
            if steps[-1] == "calibrate" and calibration_file is None:
                # measure the rest of the pipeline all the same, and say so
                notes.append(f"calibration failed ({exc}); the pipeline used the TRUE calibration, so "
                             "the calibration rows show no error")
            else:
                notes.append(f"the pipeline stopped: {exc}")
            log.warning("demo: %s", notes[-1])
            return False

    ok = attempt(calibration)
    if not ok and calibration is None and steps[-1] == "calibrate":
        attempt(TruthFolder(session.truth).rig)
    summary = compare_with_truth(session)
    summary["seconds"] = time.perf_counter() - t0
    summary["model"] = session.model.spec
    summary["seconds_per_step"] = seconds
    summary["notes"] = notes
    summary["ok"] = ok
    write_json(session.output / "truth_comparison.json", summary)
    report = write_report(session)
    summary["table"] = format_table(summary)
    if json_summary:
        write_json(out / "summary.json", {k: summary[k] for k in ("seconds", "model", "calibration", "markers",
                                                                  "labels", "joints", "joint_coverage",
                                                                  "seconds_per_step", "notes", "ok")
                                          if k in summary})
    summary["session"] = folder
    summary["output"] = session.output
    summary["report"] = report
    return summary
