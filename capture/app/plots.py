"""Figures of a processed session, written as PNG files (matplotlib, no global state).

Every function draws one figure on its own :class:`matplotlib.figure.Figure` (never
``pyplot``, so nothing leaks between calls or threads and no display is needed) and writes
it atomically (temporary file + rename) to the path given.

- :func:`plot_joint_angles`: every joint angle over time, in degrees, with the truth
  (synthetic sessions) dashed on top when given.
- :func:`plot_marker_quality`: per marker, the 3D residual over time and a map of the frames
  where it was measured, filled or missing.
- :func:`plot_reprojection_errors`: per camera, the distribution of reprojection errors in
  pixels.

Conventions (docs/conventions.md): lab metres, Z up; times in seconds; angles in the
figures in degrees; residuals shown in millimetres.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from capture.trajectories import MarkerTrajectories, atomic_write

__all__ = [
    "plot_joint_angles",
    "plot_marker_quality",
    "plot_reprojection_errors",
]

_DPI = 90
_CORNER = re.compile(r"_c[0-3]$")


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=_DPI, layout="constrained")


def _save(fig, path) -> Path:
    return atomic_write(Path(path), lambda tmp: fig.savefig(tmp, format="png", dpi=_DPI))


def plot_joint_angles(times, angles: Mapping[str, np.ndarray], path, *, joints: Mapping[str, Sequence[str]],
                      truth: Mapping[str, np.ndarray] | None = None, truth_times=None,
                      title: str = "") -> Path:
    """Joint angles over time, one row per joint, one column per angle.

    Parameters
    ----------
    times : array_like of shape (n,)
        Seconds.
    angles : mapping column -> array_like of shape (n,)
        Angle columns ``<joint>_<angle>`` in degrees; NaN = not computed.
    path : str or Path
        PNG file to write.
    joints : mapping joint -> sequence of 3 column names
        Layout: the rows and columns of the grid (e.g. ``{j.name: j.columns}`` of a model).
    truth : mapping column -> array_like of shape (m,), optional
        True angles in degrees (synthetic sessions), drawn dashed.
    truth_times : array_like of shape (m,), optional
        Times of `truth`, seconds (default: `times`).
    title : str
        Figure title.

    Returns
    -------
    Path
    """
    times = np.asarray(times, dtype=float)
    truth_times = times if truth_times is None else np.asarray(truth_times, dtype=float)
    names = list(joints)
    fig = _figure(10.0, 1.9 * max(1, len(names)) + 0.4)
    axes = fig.subplots(max(1, len(names)), 3, squeeze=False, sharex=True)
    for r, joint in enumerate(names):
        for c, column in enumerate(joints[joint]):
            ax = axes[r, c]
            if column in angles:
                ax.plot(times, np.asarray(angles[column], dtype=float), color="C0", lw=1.2,
                        label="measured")
            if truth is not None and column in truth:
                ax.plot(truth_times, np.asarray(truth[column], dtype=float), color="k", lw=0.9,
                        ls="--", label="truth")
            ax.set_title(column, fontsize=9)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel("deg", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    if truth is not None:
        axes[0, 0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def plot_marker_quality(traj: MarkerTrajectories, path, *, measured: np.ndarray | None = None,
                        title: str = "") -> Path:
    """Marker residuals over time and a map of measured / filled / missing samples.

    Parameters
    ----------
    traj : MarkerTrajectories
        The trajectories; ``residuals`` (metres) are shown in millimetres when present,
        ``filled`` marks gap-filled samples.
    path : str or Path
        PNG file to write.
    measured : ndarray of bool of shape (n_frames, n_markers), optional
        Where markers were measured before gap filling (default: not missing and not filled).
        The map shows tag centres and spheres only (a tag's corners ``L_c0..L_c3`` are seen
        with it); the residual band covers every point.
    title : str

    Returns
    -------
    Path
    """
    n, m = traj.n_frames, traj.n_markers
    filled = np.zeros((n, m), bool) if traj.filled is None else np.asarray(traj.filled)
    if measured is None:
        measured = ~traj.missing & ~filled
    state = np.where(measured, 2, np.where(~traj.missing, 1, 0))  # 2 measured, 1 filled, 0 missing
    # a tag's corners share its fate: map the tag centres (and spheres) only
    rows = [j for j, lab in enumerate(traj.labels) if not _CORNER.search(lab)] or list(range(m))
    state, names, m = state[:, rows], [traj.labels[j] for j in rows], len(rows)
    fig = _figure(10.0, 3.0 + 0.12 * m)
    top, bottom = fig.subplots(2, 1, height_ratios=[1.0, max(1.0, 0.05 * m)])
    t = traj.times
    if traj.residuals is not None and np.isfinite(traj.residuals).any():
        res_mm = 1000.0 * np.asarray(traj.residuals)
        lo, med, hi = (_nan_rows_percentile(res_mm, q) for q in (5, 50, 95))
        top.fill_between(t, lo, hi, color="C0", alpha=0.25, label="5-95 % of markers")
        top.plot(t, med, color="C0", lw=1.2, label="median")
        top.legend(fontsize=7, loc="upper right")
    else:
        top.text(0.5, 0.5, "no residuals recorded", ha="center", va="center", transform=top.transAxes)
    top.set_ylabel("residual (mm)", fontsize=8)
    top.set_xlabel("time (s)", fontsize=8)
    top.tick_params(labelsize=7)
    top.grid(alpha=0.3)
    from matplotlib.colors import ListedColormap

    cmap = ListedColormap(["#d62728", "#ffbf00", "#2ca02c"])
    extent = (t[0] if n else 0.0, t[-1] if n else 1.0, m - 0.5, -0.5)
    bottom.imshow(state.T, aspect="auto", interpolation="nearest", cmap=cmap, vmin=0, vmax=2,
                  extent=extent)
    bottom.set_yticks(range(m))
    bottom.set_yticklabels(names, fontsize=max(3, min(7, 400 // max(m, 1))))
    bottom.set_xlabel("time (s)   green measured, amber gap-filled, red missing", fontsize=8)
    bottom.tick_params(axis="x", labelsize=7)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def _nan_rows_percentile(a: np.ndarray, q: float) -> np.ndarray:
    out = np.full(a.shape[0], np.nan)
    ok = np.isfinite(a).any(axis=1)
    if ok.any():
        out[ok] = np.nanpercentile(a[ok], q, axis=1)
    return out


def plot_reprojection_errors(errors: Mapping[str, np.ndarray], path, *, title: str = "",
                             unit: str = "px", marks: Mapping[str, float | None] | None = None,
                             marks_label: str = "RMS") -> Path:
    """Distribution of reprojection errors per camera (box plot with the RMS marked).

    Parameters
    ----------
    errors : mapping camera -> array_like of any shape
        Reprojection errors in pixels; NaN ignored.
    path : str or Path
        PNG file to write.
    title : str
    unit : str
        Axis unit.
    marks : mapping camera -> float, optional
        One value per camera drawn as a diamond (default: the RMS of its errors).
    marks_label : str
        Legend of the diamonds.

    Returns
    -------
    Path
    """
    names = list(errors)
    data = [np.asarray(errors[n], dtype=float).ravel() for n in names]
    data = [d[np.isfinite(d)] for d in data]
    fig = _figure(max(4.0, 1.1 * len(names) + 2.0), 3.4)
    ax = fig.subplots()
    shown = [d if d.size else np.array([np.nan]) for d in data]
    ax.boxplot(shown, showfliers=False)
    ax.set_xticks(range(1, len(names) + 1), names, fontsize=8)
    if marks is None:
        dots = [float(np.sqrt(np.mean(d ** 2))) if d.size else np.nan for d in data]
    else:
        dots = [np.nan if marks.get(n) is None else float(marks[n]) for n in names]
    ax.plot(range(1, len(names) + 1), dots, "D", color="C3", ms=5, label=marks_label)
    ax.set_ylabel(f"reprojection error ({unit})", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)
