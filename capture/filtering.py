"""Zero-lag low-pass filtering of marker trajectories.

:func:`lowpass` is the Butterworth filter run forward and backward (zero phase
lag), the usual smoothing of marker paths before differentiation or joint
angles (Winter 2009, section 3.4.4). Conventions, stated once:

- ``order`` is the **effective** order of the whole zero-lag filter. The
  forward-backward pass squares the magnitude response, doubling the order,
  so each pass uses a Butterworth of order ``order / 2`` (``order`` must be
  even): the default ``order=4`` is the classic "fourth-order zero-lag
  Butterworth", a second-order filter applied twice.
- ``cutoff`` is the -3 dB frequency of the whole zero-lag filter when
  ``correct_cutoff=True`` (the default): the double pass would otherwise put
  -6 dB at the design frequency, so the per-pass design frequency is raised
  by Winter's correction, ``tan(pi fc' / fs) = tan(pi fc / fs) / (sqrt(2) - 1)
  ** (1 / order)`` (the bilinear-transform form of Winter's factor). With
  ``correct_cutoff=False`` the per-pass filter is designed at ``cutoff`` itself
  (-6 dB there overall), as ``filtfilt(butter(order / 2, cutoff))`` does.
- Missing samples (NaN) are never filtered across: each marker is filtered
  separately over each continuous run of measured (or filled) samples, so a
  gap never smears into its neighbours. A run too short for the filter's
  edge padding (``scipy.signal.sosfiltfilt``'s default; fewer than
  :func:`min_run_length` samples, 10 for order 4) is left as it is.
- Non-positional ``quantities`` (angles, forces...) are left unchanged.

Reference: Winter DA (2009). Biomechanics and Motor Control of Human Movement,
4th ed., Wiley, ch. 3.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy.signal import butter, sosfiltfilt

from capture.gapfill import gap_runs
from capture.trajectories import MarkerTrajectories
from kinematics.validation import MarkerlabError

__all__ = ["butterworth_sos", "lowpass", "min_run_length"]


def butterworth_sos(cutoff: float, rate: float, order: int = 4, *,
                    correct_cutoff: bool = True) -> np.ndarray:
    """Second-order sections of ONE pass of the zero-lag low-pass filter.

    Parameters
    ----------
    cutoff : float
        Cut-off frequency in Hz of the whole (forward-backward) filter.
    rate : float
        Sampling rate in Hz.
    order : int
        Effective order of the zero-lag filter (even; each pass is order / 2).
    correct_cutoff : bool
        Place -3 dB of the double pass at `cutoff` (Winter's correction).

    Returns
    -------
    sos : ndarray of shape (order // 4 + order % 4 // 2, 6)
        For ``scipy.signal.sosfiltfilt``.
    """
    if isinstance(order, bool) or not float(order).is_integer() or order < 2 or order % 2:
        raise MarkerlabError(
            f"Expected `order` to be an even integer >= 2 (the effective order after the "
            f"forward-backward pass), got {order!r}. Likely fix: order=4 for the usual "
            f"fourth-order zero-lag Butterworth."
        )
    nyquist = rate / 2.0
    if not (math.isfinite(cutoff) and 0 < cutoff < nyquist):
        raise MarkerlabError(
            f"Expected 0 < cutoff < {nyquist:g} Hz (half the {rate:g} Hz sampling rate), "
            f"got {cutoff!r}."
        )
    per_pass = int(order) // 2
    design = float(cutoff)
    if correct_cutoff:
        warped = math.tan(math.pi * cutoff / rate) / (math.sqrt(2.0) - 1.0) ** (1.0 / (2 * per_pass))
        design = math.atan(warped) * rate / math.pi
    return butter(per_pass, design, btype="low", fs=rate, output="sos")


def min_run_length(order: int = 4) -> int:
    """Shortest run of samples :func:`lowpass` filters for this effective order."""
    sos = butterworth_sos(1.0, 100.0, order)
    # sosfiltfilt's default padlen; it needs more samples than that
    trim = min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * (2 * len(sos) + 1 - trim) + 1


def lowpass(traj: MarkerTrajectories, cutoff: float = 6.0, order: int = 4, *,
            correct_cutoff: bool = True) -> MarkerTrajectories:
    """Zero-lag Butterworth low-pass of every marker, run by run.

    Parameters
    ----------
    traj : MarkerTrajectories
        Positions in lab metres; NaN = missing.
    cutoff : float
        Cut-off frequency in Hz (default 6 Hz, Winter's choice for walking),
        the -3 dB point of the whole zero-lag filter (see the module notes).
    order : int
        Effective order after the forward-backward pass (even, default 4: a
        second-order Butterworth run forward then backward).
    correct_cutoff : bool
        Apply Winter's correction so that `cutoff` is the -3 dB frequency of the
        double pass (default True).

    Returns
    -------
    MarkerTrajectories
        A copy with filtered positions. NaN samples stay NaN; each continuous
        run of non-NaN samples is filtered on its own (``scipy.signal.
        sosfiltfilt`` with its default odd-extension padding), so samples on
        one side of a gap never influence the other; runs shorter than
        :func:`min_run_length` (10 samples for order 4) are returned unchanged.
        Residuals, camera counts and the filled mask are kept.

    Notes
    -----
    Markers without any gap are filtered together in one call; markers with
    gaps are filtered run by run (a loop over runs, vectorised over frames and
    coordinates).
    """
    sos = butterworth_sos(cutoff, traj.rate, order, correct_cutoff=correct_cutoff)
    shortest = min_run_length(order)
    positions = traj.positions.copy()
    missing = traj.missing
    complete = ~missing.any(axis=0)
    if complete.any() and traj.n_frames >= shortest:
        cols = np.flatnonzero(complete)
        block = positions[:, cols].reshape(traj.n_frames, -1)
        positions[:, cols] = sosfiltfilt(sos, block, axis=0).reshape(traj.n_frames, -1, 3)
    gappy = np.flatnonzero(~complete)
    if gappy.size:
        marker, start, stop = gap_runs(~missing[:, gappy])
        long_enough = (stop - start) >= shortest
        for m, s, e in zip(marker[long_enough], start[long_enough], stop[long_enough]):
            col = gappy[m]
            positions[s:e, col] = sosfiltfilt(sos, positions[s:e, col], axis=0)
    return replace(traj, positions=positions)
