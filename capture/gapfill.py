"""Gap filling of marker trajectories: cubic spline and rigid-body fill.

Both functions take and return :class:`~capture.trajectories.MarkerTrajectories`
(positions in lab metres, NaN = missing; see docs/conventions.md). They only
ever replace NaN samples, never change a measured one, and record what they
filled in the ``filled`` mask (OR-ed with any earlier mask; the result always
has a ``filled`` mask). A filled sample
has no residual (NaN) and no camera count (0): it was not measured.

- :func:`fill_gaps` bridges short gaps in time with an interpolating cubic
  spline through each marker's measured samples (not-a-knot end conditions,
  de Boor 1978), evaluated only inside gaps of at most ``max_gap`` frames that
  have measured samples on both sides; it never extrapolates past the first or
  last sample of a marker.
- :func:`rigid_body_fill` fills a marker from the other markers of the same
  rigid cluster, what Vicon Nexus calls rigid-body fill: the cluster's
  reference geometry is estimated from the frames where every marker is seen
  (generalised Procrustes mean: each complete frame is fitted to the current
  mean and the aligned frames averaged), each frame's pose is fitted to the
  markers seen in it by least squares (Söderkvist & Wedin 1993, through
  :func:`kinematics.frames.fit_pose`), and the missing markers are moved in
  from the reference with that pose. It works at the start and end of a trial
  too, since it does not interpolate in time.

References
----------
de Boor C (1978). A Practical Guide to Splines. Springer.
Söderkvist I, Wedin P-Å (1993). Determining the movements of the skeleton using
well-configured markers. J Biomech 26(12):1473-1477.
Gower JC (1975). Generalized Procrustes analysis. Psychometrika 40:33-51.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from scipy.interpolate import CubicSpline

from capture.trajectories import MarkerTrajectories
from kinematics.frames import fit_pose
from kinematics.validation import MarkerlabError

__all__ = ["fill_gaps", "gap_runs", "rigid_body_fill"]


def gap_runs(missing: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every run of consecutive True values in a (n_frames, n_markers) mask.

    Parameters
    ----------
    missing : ndarray of bool, shape (n_frames, n_markers)
        True where a sample is missing.

    Returns
    -------
    marker, start, stop : ndarray of int, shape (n_runs,)
        Run ``k`` covers frames ``start[k]:stop[k]`` of column ``marker[k]``;
        runs are ordered by marker, then by frame.
    """
    missing = np.asarray(missing, dtype=bool)
    n_markers = missing.shape[1]
    padded = np.zeros((missing.shape[0] + 2, n_markers), dtype=np.int8)
    padded[1:-1] = missing
    edges = np.diff(padded, axis=0).T  # (n_markers, n_frames + 1)
    m_start, start = np.nonzero(edges == 1)
    _, stop = np.nonzero(edges == -1)
    return m_start, start, stop


def _with_filled(traj: MarkerTrajectories, positions: np.ndarray,
                 new: np.ndarray) -> MarkerTrajectories:
    filled = new if traj.filled is None else (traj.filled | new)
    if not new.any():
        return replace(traj, filled=filled)
    residuals = None if traj.residuals is None else np.where(new, np.nan, traj.residuals)
    n_cameras = None if traj.n_cameras is None else np.where(new, 0, traj.n_cameras)
    masks = None if traj.camera_masks is None else np.where(new, 0, traj.camera_masks)
    return replace(traj, positions=positions, filled=filled, residuals=residuals,
                   n_cameras=n_cameras, camera_masks=masks)


def fill_gaps(traj: MarkerTrajectories, *, max_gap: int = 10) -> MarkerTrajectories:
    """Fill short gaps of every marker with an interpolating cubic spline.

    Parameters
    ----------
    traj : MarkerTrajectories
        Positions in lab metres, NaN = missing.
    max_gap : int
        Longest gap filled, in frames (missing samples in a row); longer gaps
        stay NaN. Default 10 frames (0.1 s at 100 Hz).

    Returns
    -------
    MarkerTrajectories
        A copy with the gaps of at most `max_gap` frames that lie between two
        measured samples filled and flagged in ``filled``. Gaps at the start
        or end of a marker's data are never filled (no extrapolation), nor is
        a marker with fewer than 2 measured samples.

    Notes
    -----
    One spline per marker passes through all its measured samples
    (``scipy.interpolate.CubicSpline``, not-a-knot ends, x = frame index) and
    is evaluated at the gap frames only; a cubic polynomial motion is
    reproduced exactly. The loop runs over markers with fillable gaps; gap
    detection and evaluation are vectorised over frames.
    """
    if isinstance(max_gap, bool) or not float(max_gap).is_integer() or max_gap < 0:
        raise MarkerlabError(f"Expected `max_gap` to be a whole number of frames >= 0, "
                             f"got {max_gap!r}.")
    max_gap = int(max_gap)
    missing = traj.missing
    marker, start, stop = gap_runs(missing)
    interior = (start > 0) & (stop < traj.n_frames) & (stop - start <= max_gap)
    marker, start, stop = marker[interior], start[interior], stop[interior]
    positions = traj.positions.copy()
    new = np.zeros(missing.shape, dtype=bool)
    lengths = stop - start
    for m in np.unique(marker):
        sel = marker == m
        # all frames of this marker's fillable gaps, without a loop over gaps
        run_len = lengths[sel]
        offsets = np.arange(run_len.sum()) - np.repeat(np.cumsum(run_len) - run_len, run_len)
        frames = np.repeat(start[sel], run_len) + offsets
        valid = np.flatnonzero(~missing[:, m])
        spline = CubicSpline(valid, positions[valid, m], axis=0, bc_type="not-a-knot")
        positions[frames, m] = spline(frames)
        new[frames, m] = True
    return _with_filled(traj, positions, new)


def _cluster_reference(cluster: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Procrustes mean shape (M, 3) of the complete frames of a (F, M, 3) cluster."""
    complete = cluster[~np.isnan(cluster).any(axis=(1, 2))]
    reference = complete[0] - complete[0].mean(axis=0)
    for _ in range(iterations):
        T = fit_pose(reference, complete)  # (K, 4, 4) T_lab_ref
        R, t = T[:, :3, :3], T[:, :3, 3]
        # express every complete frame in the reference frame: R^T (p - t)
        aligned = np.einsum("kji,kmj->kmi", R, complete - t[:, None, :])
        reference = aligned.mean(axis=0)
        reference -= reference.mean(axis=0)
    return reference


def rigid_body_fill(
    traj: MarkerTrajectories,
    cluster_labels: Sequence[str],
    *,
    fill: Sequence[str] | None = None,
    reference: np.ndarray | None = None,
    max_gap: int | None = None,
    min_markers: int = 3,
    max_rms: float | None = None,
) -> MarkerTrajectories:
    """Fill missing markers of a rigid cluster from the cluster's other markers.

    Parameters
    ----------
    traj : MarkerTrajectories
        Positions in lab metres, NaN = missing.
    cluster_labels : sequence of str
        The markers of one rigid cluster (a plate, or markers on one segment
        that move rigidly), at least 3 plus the ones to fill.
    fill : sequence of str, optional
        The markers to fill, a subset of `cluster_labels`; default all of them.
    reference : array_like of shape (M, 3), optional
        The cluster geometry in any frame of its own, metres, in the order of
        `cluster_labels` (e.g. from a static trial). Default: estimated from
        the frames of `traj` where every cluster marker is seen (Procrustes
        mean).
    max_gap : int, optional
        Longest gap filled, in frames; default None fills gaps of any length.
    min_markers : int
        Fewest seen cluster markers a frame needs for its pose (>= 3, not
        collinear); frames with fewer stay missing.
    max_rms : float, optional
        Largest RMS distance (metres) between the fitted reference and the
        markers seen in a frame; frames that fit worse (a marker knocked,
        mislabelled or swapped) are not filled. Default None: no check.
        With exactly 3 seen markers the fit is nearly exact whatever their
        geometry, so the check needs 4 or more to catch anything.

    Returns
    -------
    MarkerTrajectories
        A copy where each missing sample of a `fill` marker, in a frame whose
        pose could be fitted, is set to ``T_lab_cluster @ reference`` and
        flagged in ``filled``.

    Raises
    ------
    MarkerlabError
        Unknown labels, fewer than 3 cluster markers, or no frame with the
        whole cluster seen when `reference` is not given.
    """
    labels = list(cluster_labels)
    if isinstance(cluster_labels, str) or len(labels) < 3:
        raise MarkerlabError(
            f"A rigid cluster needs at least 3 markers, got {cluster_labels!r}. Likely fix: "
            f"list the cluster's markers, e.g. ['SAC1', 'SAC2', 'SAC3', 'RPSI']."
        )
    if len(set(labels)) != len(labels):
        raise MarkerlabError(f"`cluster_labels` repeats a marker: {labels}.")
    targets = labels if fill is None else list(fill)
    stray = [lab for lab in targets if lab not in labels]
    if stray:
        raise MarkerlabError(f"`fill` markers {stray} are not in `cluster_labels` {labels}.")
    if min_markers < 3:
        raise MarkerlabError(f"Expected `min_markers` >= 3 (a pose needs 3 markers), got "
                             f"{min_markers}.")
    cols = np.array([traj.index(lab) for lab in labels], dtype=np.intp)
    cluster = traj.positions[:, cols]  # (F, M, 3)
    seen = ~np.isnan(cluster[..., 0])
    if reference is None:
        if not seen.all(axis=1).any():
            raise MarkerlabError(
                f"No frame has all of {labels} seen, so the cluster geometry cannot be "
                f"estimated. Likely fix: pass `reference=` (e.g. from the static trial) or "
                f"leave out a marker that is never seen with the others."
            )
        reference = _cluster_reference(cluster)
    else:
        reference = np.asarray(reference, dtype=np.float64)
        if reference.shape != (len(labels), 3):
            raise MarkerlabError(f"Expected `reference` of shape ({len(labels)}, 3), one row "
                                 f"per cluster marker, got {reference.shape}.")

    target_cols = np.array([labels.index(lab) for lab in targets], dtype=np.intp)
    need = ~seen[:, target_cols]  # (F, n_targets) samples to fill
    if max_gap is not None:
        marker, start, stop = gap_runs(need)
        too_long = (stop - start) > int(max_gap)
        for k in np.flatnonzero(too_long):
            need[start[k]:stop[k], marker[k]] = False
    frames = np.flatnonzero(need.any(axis=1) & (seen.sum(axis=1) >= min_markers))
    positions = traj.positions.copy()
    new = np.zeros(traj.missing.shape, dtype=bool)
    if frames.size == 0:
        return _with_filled(traj, positions, new)
    T, rms = fit_pose(reference, cluster[frames], return_residual=True)  # (K, 4, 4) T_lab_cluster
    if max_rms is not None:
        T[~(rms <= max_rms)] = np.nan  # NaN rms (unposable) fails too
    predicted = np.einsum("kij,mj->kmi", T[:, :3, :3], reference) + T[:, None, :3, 3]
    for j, c in enumerate(target_cols):
        rows = need[frames, j] & np.isfinite(predicted[:, c, 0])
        positions[frames[rows], cols[c]] = predicted[rows, c]
        new[frames[rows], cols[c]] = True
    return _with_filled(traj, positions, new)
