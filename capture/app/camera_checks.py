"""Per-camera checks of a tracked trial: a camera that saw little, or whose views disagree.

A camera blank for a whole trial, out of focus or knocked out of its calibrated pose does not
stop the pipeline: the other cameras still triangulate, and only the coverage (94 % falling to
49 %) or the residuals show that something is wrong. After each trial is tracked,
:func:`check_cameras` compares each camera with the others and with its calibration, and
names the ones that stand out, with their numbers:

- **detections**: marker points it found in the trial's images. None, or fewer than
  :data:`FEW_SHARE` of the median of the other cameras (a blank, covered or unfocused
  camera), is flagged.
- **observations**: its detections used in a triangulation (seen by another camera too, and
  not rejected as an outlier). Fewer than :data:`FEW_SHARE` of its own detections, when the
  other cameras use most of theirs, is flagged: its points disagree with the others' (a camera
  moved since calibration, frames out of step) or nobody else sees them.
- **reprojection RMS**: RMS image distance between its observations and the triangulated
  points, pixels. A point seen by two cameras splits the error of one between both, so the
  blame is found by pairs: the RMS of the views of every pair of cameras that triangulated
  points together; a pair is off when its RMS is more than :data:`RMS_RATIO` times its
  cameras' reference and more than :data:`RMS_FLOOR_PX`. The reference is a camera's
  calibration RMS when known (``calibration.json``), otherwise the RMS of the best-agreeing
  pair of the trial. The camera in the most off pairs is flagged, then the one in most of the
  off pairs left, until every off pair has a flagged camera (a greedy set cover): a camera
  shifted by a few pixels puts all its pairs off, and its partners, whose other pairs agree,
  are cleared. Two cameras that share only each other and disagree are both flagged.

The flags go into the trial's ``summary.json`` (``cameras``) and the report; the warnings
name the trial, the camera and the numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from kinematics.validation import check_shape

__all__ = ["FEW_SHARE", "MIN_PAIR_POINTS", "RMS_FLOOR_PX", "RMS_RATIO", "CameraCheck", "check_cameras",
           "explain_missing", "lost_by"]

#: A camera with fewer detections (observations) than this share of the reference is flagged.
FEW_SHARE = 0.25
#: A camera whose reprojection RMS is this many times its reference is flagged...
RMS_RATIO = 3.0
#: ... when it is also above this many pixels (well-calibrated cameras reach a few tenths).
RMS_FLOOR_PX = 0.5
#: Fewest shared points for a pair of cameras to be judged.
MIN_PAIR_POINTS = 20


@dataclass(frozen=True)
class CameraCheck:
    """What :func:`check_cameras` found for one camera in one trial.

    Attributes
    ----------
    camera : str
    detections : int
        Marker points detected in the trial (all frames).
    observations : int
        Detections used in a triangulation.
    rms_px : float or None
        Reprojection RMS of the observations, pixels (None without observations).
    reference_rms_px : float or None
        What the RMS of its pairs is compared with: its calibration RMS, or the RMS of the
        trial's best-agreeing pair of cameras (None when neither is known).
    reference : str
        ``"calibration"`` or ``"best pair"``.
    flags : tuple of str
        ``"no detections"``, ``"few detections"``, ``"few observations"``,
        ``"high reprojection RMS"``; empty for a camera that does not stand out.
    message : str
        The warning (empty when not flagged).
    """

    camera: str
    detections: int
    observations: int
    rms_px: float | None
    reference_rms_px: float | None
    reference: str
    flags: tuple = ()
    message: str = ""

    def as_json(self) -> dict:
        """Plain JSON for summary.json."""
        out = asdict(self)
        out["flags"] = list(self.flags)
        return out


def check_cameras(cameras: Sequence[str], detected, view_error_px, *, trial: str,
                  calibration_rms_px: Mapping[str, float | None] | None = None) -> list[CameraCheck]:
    """Flag the cameras of a tracked trial that saw little or disagree (module notes).

    Parameters
    ----------
    cameras : sequence of str
        Camera names, in the order of the first axis of the arrays.
    detected : array_like of bool, shape (n_cams, n_frames, n_points)
        Where each camera detected each point (before triangulation).
    view_error_px : array_like, shape (n_cams, n_frames, n_points)
        Image distance of each view used in a triangulation to the triangulated point's
        projection, pixels; NaN where the view was not used.
    trial : str
        The trial, for messages.
    calibration_rms_px : mapping camera -> float or None, optional
        Each camera's reprojection RMS in its calibration, pixels (None or absent: unknown).

    Returns
    -------
    list of CameraCheck
        One per camera, in order.
    """
    cameras = [str(c) for c in cameras]
    det = np.asarray(detected, dtype=bool)
    if det.ndim != 3 or det.shape[0] != len(cameras):
        raise ValueError(f"Expected `detected` of shape ({len(cameras)}, n_frames, n_points), got {det.shape}.")
    err = check_shape(view_error_px, "(C, F, P)", "view_error_px")
    if err.shape != det.shape:
        raise ValueError(f"Expected `view_error_px` of shape {det.shape}, got {err.shape}.")
    calibration_rms_px = dict(calibration_rms_px or {})
    n_det = det.sum(axis=(1, 2))
    used = np.isfinite(err)
    n_obs = used.sum(axis=(1, 2))
    sq = np.where(used, err, 0.0).reshape(len(cameras), -1) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.where(n_obs > 0, np.sqrt(sq.sum(axis=1) / n_obs), np.nan)
    pairs = _pairs(err)
    blamed, ref_of = _blame(cameras, pairs, calibration_rms_px)
    n_frames = det.shape[1]
    med_det = {k: float(np.median(np.delete(n_det, k))) if len(cameras) > 1 else float(n_det[k])
               for k in range(len(cameras))}
    blind = [cameras[k] for k in range(len(cameras))
             if n_det[k] == 0 or (med_det[k] > 0 and n_det[k] < FEW_SHARE * med_det[k])]
    out = []
    for k, cam in enumerate(cameras):
        others = [j for j in range(len(cameras)) if j != k]
        share = n_obs[others] / np.maximum(n_det[others], 1) if others else np.array([1.0])
        ref, reference = ref_of[k]
        flags, said = [], []
        if n_det[k] == 0:
            flags.append("no detections")
            said.append(f"detected no marker in {n_frames} frames (the other cameras: median "
                        f"{med_det[k]:.0f} points): it may be blank, covered, out of focus or pointed "
                        "elsewhere")
        elif cam in blind:
            flags.append("few detections")
            said.append(f"detected {int(n_det[k])} marker points in {n_frames} frames, "
                        f"{100 * n_det[k] / med_det[k]:.0f} % of the other cameras' median "
                        f"({med_det[k]:.0f}): check its images (blank, covered, out of focus, "
                        "overexposed)")
        if n_det[k] > 0 and n_obs[k] < FEW_SHARE * n_det[k] and np.median(share) >= 2 * FEW_SHARE:
            flags.append("few observations")
            others_blind = [b for b in blind if b != cam]
            why = (f"the camera(s) sharing its view of them saw little ({', '.join(others_blind)}), or its "
                   "points disagree with the other cameras'" if others_blind else
                   "its points disagree with the other cameras' (moved since the calibration? frames out "
                   "of step?), or no other camera sees them")
            said.append(f"{int(n_obs[k])} of its {int(n_det[k])} detections were used in a triangulation "
                        f"({100 * n_obs[k] / n_det[k]:.0f} %; the other cameras: median "
                        f"{100 * float(np.median(share)):.0f} %): {why}")
        if k in blamed:
            flags.append("high reprojection RMS")
            off = ", ".join(f"{cameras[j]} {r:.2f} px" for j, r in blamed[k])
            good = [f"{cameras[a]}-{cameras[b]} {r:.2f} px" for (a, b), (r, n) in pairs.items()
                    if k not in (a, b) and n >= MIN_PAIR_POINTS and r <= max(RMS_RATIO * ref, RMS_FLOOR_PX)]
            against = 'its calibration' if reference == 'calibration' else 'the best-agreeing pair'
            if rms[k] > ref:
                own = (f"reprojection RMS {rms[k]:.2f} px over {int(n_obs[k])} observations, "
                       f"{rms[k] / ref:.1f} x {against} ({ref:.2f} px); with {off}")
            else:     # the weights put the points on its rays: its pairs show the disagreement
                own = (f"with {off} against {ref:.2f} px in {against} (its own views fit at "
                       f"{rms[k]:.2f} px: the triangulation leans on them)")
            said.append("its views disagree with the other cameras': " + own
                        + (f", while {', '.join(good[:3])} agree" if good else "")
                        + ". It has moved or been refocused since the calibration, its frames are out of "
                        "step, or its images are scaled (check its resolution)")
        message = f"trial {trial!r}: camera {cam!r}: " + "; ".join(said) + "." if said else ""
        out.append(CameraCheck(cam, int(n_det[k]), int(n_obs[k]),
                               float(rms[k]) if np.isfinite(rms[k]) else None,
                               float(ref) if ref is not None else None, reference, tuple(flags), message))
    return out


def _pairs(err: np.ndarray) -> dict:
    """``{(a, b): (RMS px, shared points)}`` of every pair of cameras that triangulated points
    together: the RMS over both cameras' views of those points."""
    used = np.isfinite(err)
    out = {}
    for a in range(err.shape[0]):              # loops over cameras; points vectorised
        for b in range(a + 1, err.shape[0]):
            both = used[a] & used[b]
            n = int(both.sum())
            if n:
                out[(a, b)] = (float(np.sqrt((np.mean(err[a][both] ** 2) + np.mean(err[b][both] ** 2)) / 2)), n)
    return out


def _blame(cameras: Sequence[str], pairs: dict, calibration_rms_px: Mapping) -> tuple[dict, list]:
    """The cameras to flag for disagreeing views (module notes), ``{k: [(partner, pair RMS)]}``,
    and each camera's reference ``(RMS px or None, "calibration" | "best pair")``."""
    judged = {ab: r for ab, (r, n) in pairs.items() if n >= MIN_PAIR_POINTS}
    best = min(judged.values()) if judged else None
    ref_of = []
    for cam in cameras:
        r = calibration_rms_px.get(cam)
        ref_of.append((float(r), "calibration") if r is not None and np.isfinite(r) and r > 0
                      else (best, "best pair"))
    off = {}
    for (a, b), r in judged.items():
        refs = [ref_of[a][0], ref_of[b][0]]
        if any(x is None for x in refs):
            continue
        if r > max(RMS_RATIO * max(refs), RMS_FLOOR_PX):
            off[(a, b)] = r
    blamed: dict = {}
    left = dict(off)
    while left:                                  # greedy set cover of the off pairs
        count = {}
        for a, b in left:
            count[a] = count.get(a, 0) + 1
            count[b] = count.get(b, 0) + 1
        top = max(count.values())
        for k in [k for k, c in count.items() if c == top]:
            blamed[k] = [(b if a == k else a, r) for (a, b), r in off.items() if k in (a, b)]
        left = {ab: r for ab, r in left.items() if not (set(ab) & set(blamed))}
    return blamed, ref_of


def lost_by(cameras: Sequence[str], detected, labels: Sequence[str], missing: Sequence[str]) -> dict:
    """Which cameras detected each of the `missing` markers, and in how many frames.

    Parameters
    ----------
    cameras : sequence of str
    detected : array_like of bool, shape (n_cams, n_frames, n_points)
        Detections, points in the order of `labels`.
    labels : sequence of str
        The point labels.
    missing : sequence of str
        The markers asked about (those not in `labels` count as seen by none).

    Returns
    -------
    dict label -> dict camera -> int
        Frames in which each camera detected the marker (cameras with 0 left out).
    """
    det = np.asarray(detected, dtype=bool)
    index = {lab: j for j, lab in enumerate(labels)}
    out = {}
    for lab in missing:
        j = index.get(lab)
        per = det[:, :, j].sum(axis=1) if j is not None else np.zeros(len(cameras), int)
        out[lab] = {cam: int(n) for cam, n in zip(cameras, per) if n > 0}
    return out


def explain_missing(trial_output, missing: Sequence[str]) -> str:
    """A sentence naming the cameras behind markers a tracked trial lacks, or "".

    Parameters
    ----------
    trial_output : str or Path
        The trial's output folder, holding ``tracking.npz`` (``detected``, ``labels``,
        ``cameras``) and ``summary.json`` (``cameras``), as :func:`capture.app.track.track_trial`
        writes them.
    missing : sequence of str
        The markers a later step found missing.

    Returns
    -------
    str
        Which cameras detected each missing marker (grouped), and the cameras the trial's
        checks flagged, with their numbers; "" when the files are not there.
    """
    import json
    from pathlib import Path

    folder = Path(trial_output)
    try:
        with np.load(folder / "tracking.npz") as data:
            detected = data["detected"]
            labels, cameras = [str(x) for x in data["labels"]], [str(x) for x in data["cameras"]]
    except (OSError, KeyError, ValueError):
        return ""
    try:
        flagged = {name: c for name, c in json.loads((folder / "summary.json").read_text(encoding="utf-8"))
                   .get("markers", {}).get("cameras", {}).items() if c.get("flags")}
    except (OSError, ValueError, AttributeError):
        flagged = {}
    groups: dict[tuple, list[str]] = {}
    for lab, per in lost_by(cameras, detected, labels, missing).items():
        groups.setdefault(tuple(per), []).append(lab)
    parts = []
    for cams, labs in groups.items():
        names = ", ".join(labs)
        if not cams:
            parts.append(f"{names} {'was' if len(labs) == 1 else 'were'} detected by no camera")
        elif len(cams) == 1:
            parts.append(f"{names} {'was' if len(labs) == 1 else 'were'} detected by {cams[0]} only (a marker "
                         "needs two cameras)")
        else:
            parts.append(f"{names} {'was' if len(labs) == 1 else 'were'} detected by {' and '.join(cams)}, "
                         "whose views of it disagree")
    text = "; ".join(parts)
    # the cameras that saw little or disagree; "few observations" alone follows from another's
    causes = {name: [f for f in c["flags"] if f != "few observations"] for name, c in flagged.items()}
    causes = {name: f for name, f in causes.items() if f}
    if causes:
        text += ("; " if text else "") + "the likely cause: " + "; ".join(
            f"camera {name!r} ({', '.join(f)} in this trial)" for name, f in causes.items())
    return (text[0].upper() + text[1:] + ".") if text else ""
