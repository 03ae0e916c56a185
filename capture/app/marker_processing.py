"""Marker trajectories of a tracked trial: gap filling and filtering, the summary, the files.

The parts of the track step (:mod:`capture.app.track`) that every kind of marker shares:
:func:`process_markers` (rigid-body and spline gap filling, zero-lag low-pass),
:func:`marker_summary` (coverage, gaps, residuals, reprojection errors for ``summary.json``),
:func:`read_tracked` (a tracked trial's trajectories read back), and the triangulation of
tag observations in blocks of frames (:func:`triangulate_frames`, with each point's 3D
residual, :func:`residual_m`) and their rigid groups (:func:`tag_groups`).

Units: lab metres inside (docs/conventions.md), millimetres in C3D/TRC; NaN = missing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from capture.app.session import Processing
from capture.app.steps import PipelineError
from capture.trajectories import MarkerTrajectories
from kinematics.validation import MarkerlabError

__all__ = ["marker_summary", "process_markers", "read_tracked", "residual_m", "tag_groups", "triangulate_frames"]

_DEFAULTS = Processing()


def tag_groups(session, labels: Sequence[str]) -> list[list[str]]:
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


def residual_m(rig, tri, points: np.ndarray) -> np.ndarray:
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


def triangulate_frames(rig, observations: np.ndarray, min_cameras: int, *, progress: bool,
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


def read_tracked(out: Path) -> MarkerTrajectories:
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
