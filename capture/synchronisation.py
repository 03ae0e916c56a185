"""Time offsets of unsynchronised cameras from trial markers, and 2D tracks at common instants.

Camera c exposes its frame k at ``times[k] + offset_c`` (``offset_0 = 0``: the first camera
is the reference). Given a calibrated rig, :func:`estimate_offsets_from_markers` finds each
camera's constant offset, sub-frame, with its standard error, from the markers of a trial:
the offsets at which the cameras' tracks, interpolated to common instants, triangulate best.
:func:`resample_observations` (from :mod:`calibration.interpolation`, re-exported here) then
corrects the trial's 2D observations before they are triangulated; offsets estimated from the
calibration board (:func:`calibration.synchronisation.estimate_time_offsets`) or given in
session.toml correct them the same way.

Method
------
1. **Coarse search**, one camera at a time (the others held): the robust triangulation cost
   over a grid of a quarter frame across the search range, then over an eighth of a frame
   about each camera's best, each time with a parabola through the best grid point and its
   neighbours.
2. **Gauss-Newton on the offsets with the points eliminated** (variable projection, Golub &
   Pereyra 1973): at the current offsets the tracks are resampled
   (:class:`calibration.interpolation.ObservationResampler`), triangulated
   (:func:`capture.triangulation.triangulate`, no outlier rejection) and each point refined by
   one Gauss-Newton step on the robust cost below. Each view's residual is its reprojection
   error divided by its interpolation's noise gain (an interpolated track averages the noise
   of two detections; without the weight the cost favours offsets half-way between frames),
   with a Huber loss; its derivative with respect to its camera's offset is the track's
   velocity plus the gain's change, over the gain. Each camera's residuals are in units of
   its own noise (its median residual, estimated twice), so that a noisy camera weighs as
   little as its noise says. Per point, the 3x3 normal block is
   eliminated (Schur complement), leaving a small system in the offsets; Levenberg-Marquardt
   steps, each accepted when the cost at the new offsets, re-triangulated, is lower.
3. **Standard errors**: the inverse of the reduced normal matrix times the residual
   variance (Gauss-Newton covariance).

A camera whose markers hardly move (a static trial), or that shares no point with the
others, has an offset that cannot be estimated: it is reported as such, with its markers'
image motion, and left uncorrected. Stills have no offset.

Conventions (docs/conventions.md): seconds; pixels ``(x, y)`` = (column, row); NaN = not
seen; points in lab metres.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from calibration.interpolation import (
    ObservationResampler,
    frame_times,
    motion_snr,
    motion_statistics,
    prediction_error,
    resample_observations,
)
from calibration.offset_adjustment import MIN_MOTION_SNR
from calibration.rig import CameraRig
from calibration.synchronisation import (
    MAX_STDERR_FRAMES,
    SEARCH_FRAMES,
    SynchronisationError,
    TimeOffsets,
    interpolation_notes,
)
from capture.triangulation import triangulate
from kinematics.validation import check_shape

__all__ = ["SynchronisationError", "TimeOffsets", "estimate_offsets_from_markers",
           "resample_observations"]

#: Residuals beyond this many of their camera's standard deviations weigh linearly (Huber).
HUBER = 3.0
#: Grid step of the coarse search, in frame intervals.
COARSE_STEP_FRAMES = 0.25


class _Markers:
    """Robust triangulation cost of resampled marker tracks, and its offset derivatives."""

    def __init__(self, rig, obs, times, min_cameras):
        self.rig = rig
        self.resample = ObservationResampler(obs, times=times)
        self.min_cameras = min_cameras
        self.sigma = np.ones(len(rig))                  # each camera's noise, px

    def noise(self, offsets):
        """Each camera's noise (C,) px from its median whitened residual at `offsets`, the
        points refined with the current noise (a noisy camera's error, triangulated with
        equal weights, would spread into the others')."""
        res, gain = self.linearise(offsets)[5][0], self.last_gain
        # a view's residual holds 2 - leverage of its 2 coordinates' noise: without the
        # correction, a camera estimated less noisy pulls its points nearer, and shrinks on
        e = np.sqrt(np.sum(res ** 2, axis=-1) / np.maximum(1.0 - self.leverage / 2.0, 0.05)) / gain
        out = np.ones(len(self.rig))
        for c in range(len(self.rig)):                            # loop over cameras
            ec = e[c][np.isfinite(e[c])]
            if ec.size:
                out[c] = max(float(np.median(ec)) / 1.1774, 1e-4)
        return out

    def views(self, offsets):
        """Resampled observations, velocities, gains, gain rates, and the points (F, P, 3)."""
        r = self.resample(offsets, velocity=True, noise=True)
        tri = triangulate(self.rig, r.value, min_cameras=self.min_cameras, outlier_threshold=None)
        self.rate_noise = np.nan_to_num(r.rate_gain[..., 0] / r.gain[..., 0])
        self.rate_gain = np.where(np.isfinite(r.value[..., 0]), r.rate_gain[..., 0], np.nan)
        self.velocity = np.where(np.isfinite(r.value), r.rate, np.nan)
        return (r.value, np.nan_to_num(r.rate), r.gain[..., 0], np.nan_to_num(r.gain_rate),
                tri.points)

    def residuals(self, X, obs, gain, jacobian=False):
        """Whitened residuals (C, F, P, 2) at points X, and d/dX (C, F, P, 2, 3)."""
        res = np.full(obs.shape, np.nan)
        J = np.zeros(obs.shape + (3,)) if jacobian else None
        for c, cam in enumerate(self.rig):                       # loop over cameras only
            px, Jc = cam.project(X, return_jacobian=True)
            res[c] = (px - obs[c]) / gain[c][..., None]
            if jacobian:
                J[c] = np.nan_to_num(Jc / gain[c][..., None, None])
        res[:, ~np.isfinite(X[..., 0])] = np.nan
        return res, J

    def weights(self, res):
        """Huber weights (C, F, P) (with 1 / sigma**2), cost (in squared standard
        deviations) and count of the residuals (C, F, P, 2) px."""
        e = np.sqrt(np.sum(res * res, axis=-1))
        ok = np.isfinite(e)
        z = np.where(ok, e, 0.0) / self.sigma[:, None, None]
        w = np.where(ok, np.minimum(1.0, HUBER / np.maximum(z, 1e-300)), 0.0)
        cost = np.where(z <= HUBER, z * z, 2.0 * HUBER * z - HUBER ** 2)
        return (w / self.sigma[:, None, None] ** 2, float(np.sum(np.where(ok, cost, 0.0))),
                int(ok.sum()))

    def cost(self, offsets):
        """Robust cost per residual degree of freedom at `offsets`, and the views it used."""
        obs, _, gain, _, X = self.views(offsets)
        res = self.residuals(X, obs, gain)[0]
        w, cost, n = self.weights(res)
        n_pts = int(np.isfinite(X[..., 0]).sum())
        return cost / max(2 * n - 3 * n_pts, 1), n

    def linearise(self, offsets):
        """At `offsets`: the points refined by one robust Gauss-Newton step, and the reduced
        normal matrix (C, C), gradient (C,), cost, residual count and parameter count."""
        obs, vel, gain, gain_rate, X = self.views(offsets)
        self.last_gain = gain
        res, J = self.residuals(X, obs, gain, jacobian=True)
        w = self.weights(res)[0]
        r = np.nan_to_num(res) * w[..., None]
        H = np.einsum("cfpia,cfpib->fpab", J * w[..., None, None], J)
        H += 1e-12 * np.eye(3)
        g_X = np.einsum("cfpia,cfpi->fpa", J, r)
        ok = np.isfinite(X[..., 0])
        X = np.where(ok[..., None], X - np.linalg.solve(H, g_X[..., None])[..., 0], X)
        res, J = self.residuals(X, obs, gain, jacobian=True)
        w, cost, n = self.weights(res)
        r = np.nan_to_num(res) * w[..., None]
        A = (vel + np.nan_to_num(res) * gain_rate) / gain[..., None]      # d res / d offset
        A = np.where(np.isfinite(res), A, 0.0)
        H = np.einsum("cfpia,cfpib->fpab", J * w[..., None, None], J) + 1e-12 * np.eye(3)
        B = np.einsum("cfpia,cfpi->fpac", J * w[..., None, None], A)      # (F, P, 3, C)
        a = np.einsum("cfp,cfpi,cfpi->c", w, A, A)
        Hinv = np.linalg.inv(H)
        Hinv_B = Hinv @ B
        S = np.diag(a) - np.einsum("fpac,fpad->cd", B, Hinv_B)
        # each view's leverage on its point (of its 2 coordinates' residual degrees of freedom)
        self.leverage = w * np.einsum("cfpia,fpab,cfpib->cfp", J, Hinv, J)
        g = np.einsum("cfpi,cfpi->c", A, r) - np.einsum(
            "fpac,fpa->c", Hinv_B, np.einsum("cfpia,cfpi->fpa", J, r))
        n_par = 3 * int(ok.sum())
        # the share of the offsets' information that is the velocities' noise (per unit
        # detection variance): a still marker's differentiated noise tells no offset
        noise_info = 2.0 * self.sigma ** 2 * np.einsum(
            "cfp,cfp->c", w, np.where(np.isfinite(res[..., 0]), self.rate_noise, 0.0) ** 2)
        return S, g, cost, n, n_par, (res * gain[..., None], vel, noise_info)


def _coarse(problem: _Markers, offsets, estimate, search_s, dt):
    """Offsets (C,) from a grid search per camera, the others held: a sweep over the search
    range, then one over +/- two steps of it about each camera's best, at half the step."""
    step = COARSE_STEP_FRAMES * dt
    off = np.array(offsets, float)
    for sweep in range(2):
        for c in np.flatnonzero(estimate):                          # loop over cameras
            if sweep == 0:
                grid = np.arange(-search_s, search_s + 1e-9 * dt, step)
            else:
                grid = off[c] + 0.5 * step * np.arange(-4, 5)
            costs = []
            for d in grid:
                trial = off.copy()
                trial[c] = d
                costs.append(problem.cost(trial)[0])
            costs = np.array(costs)
            if not np.isfinite(costs).any():
                continue
            k = int(np.nanargmin(costs))
            best = grid[k]
            if 0 < k < grid.size - 1:
                c0, c1, c2 = costs[k - 1: k + 2]
                den = c0 - 2 * c1 + c2
                if den > 0:
                    best += 0.5 * (c0 - c2) / den * (grid[1] - grid[0])
            off[c] = best
    return off


def _gauss_newton(problem: _Markers, offsets, free, max_iter=30):
    """Levenberg-Marquardt on the free offsets with the points eliminated; returns offsets,
    the reduced normal matrix, cost, residual and parameter counts at the solution."""
    off = np.array(offsets, float)
    lam = 1e-3
    S, g, cost, n, n_par, _ = problem.linearise(off)
    for _ in range(max_iter):
        f = np.flatnonzero(free)
        Sf = S[np.ix_(f, f)]
        while True:
            step = np.zeros_like(off)
            step[f] = np.linalg.lstsq(Sf + lam * np.diag(np.diag(Sf)), -g[f], rcond=None)[0]
            S1, g1, cost1, n1, n_par1, _ = problem.linearise(off + step)
            # the same cost per observation: views may come and go at a track's ends
            if cost1 / max(n1, 1) <= cost / max(n, 1):
                break
            lam *= 4.0
            if lam > 1e8:
                return off, S, cost, n, n_par
        off = off + step
        done = np.abs(cost - cost1) <= 1e-10 * cost
        S, g, cost, n, n_par = S1, g1, cost1, n1, n_par1
        lam = max(lam / 3.0, 1e-9)
        if done:
            break
    return off, S, cost, n, n_par


def estimate_offsets_from_markers(rig: CameraRig, observations, rate: float | None = None, *,
                                  times=None, max_offset_s: float | None = None, estimate=None,
                                  min_cameras: int = 2,
                                  max_stderr_s: float | None = None) -> TimeOffsets:
    """Each camera's constant time offset against the first, from a trial's markers.

    Parameters
    ----------
    rig : CameraRig
        The calibrated cameras, in the order of `observations`.
    observations : array_like of shape (n_cams, n_frames, n_points, 2)
        Each camera's distorted pixels of the labelled points (markers, tag corners) in its
        frame k, exposed at ``times[k] + offset_c``; NaN = not seen.
    rate : float, optional
        Frames per second (nominal frame k at ``k / rate``); or give `times`.
    times : array_like of shape (n_frames,), optional
        Nominal frame instants, seconds.
    max_offset_s : float, optional
        Search range, seconds either side of zero (default
        :data:`calibration.synchronisation.SEARCH_FRAMES` frame intervals).
    estimate : array_like of bool, shape (n_cams,), optional
        Which offsets to estimate (default every camera's but the first's, which is 0); the
        others are held at 0.
    min_cameras : int
        Fewest views for a point to be triangulated.
    max_stderr_s : float, optional
        An offset with a larger standard error is reported as not estimable (default
        :data:`calibration.synchronisation.MAX_STDERR_FRAMES` frame intervals).

    Returns
    -------
    TimeOffsets
        method "markers".

    Raises
    ------
    SynchronisationError
        Bad shapes, a rig that is not a CameraRig, fewer than 3 frames, or no point seen by
        `min_cameras` cameras.
    """
    if not isinstance(rig, CameraRig):
        raise SynchronisationError(f"Expected `rig` to be a CameraRig, got {type(rig).__name__}.")
    obs = check_shape(observations, "(C, F, P, 2)", "observations",
                      hint="Give (n_cams, n_frames, n_points, 2) pixels with NaN for unseen points.")
    n_cams, n_frames = obs.shape[:2]
    if n_cams != len(rig):
        raise SynchronisationError(f"Expected observations of the rig's {len(rig)} cameras "
                                   f"{list(rig.names)}, got {n_cams}.")
    if n_frames < 3:
        raise SynchronisationError(f"Expected 3 or more frames to estimate time offsets, got "
                                   f"{n_frames}. A still image has no time offset.")
    t = frame_times(n_frames, rate, times)
    dt = float(np.median(np.diff(t)))
    est = np.ones(n_cams, bool) if estimate is None else np.asarray(estimate, bool).copy()
    prediction = prediction_error(obs, times=t)
    interpolable = interpolation_notes(rig.names, prediction, np.full(n_cams, np.nan))[0]
    est &= interpolable
    est[0] = False
    problem = _Markers(rig, obs, t, min_cameras)
    zero = np.zeros(n_cams)
    obs0, vel0, gain0, _, X0 = problem.views(zero)
    if not np.isfinite(X0[..., 0]).any():
        raise SynchronisationError(f"No point is seen by {min_cameras} or more cameras in any "
                                   "frame: the observations cannot synchronise the cameras.")
    res0 = problem.residuals(X0, obs0, gain0)[0] * gain0[..., None]
    for _ in range(3):
        problem.sigma = problem.noise(zero)
    search = SEARCH_FRAMES * dt if max_offset_s is None else float(max_offset_s)
    off = _coarse(problem, zero, est, search, dt)
    for _ in range(2):             # each camera's noise as the residuals at the offsets show it
        for _ in range(3):
            problem.sigma = problem.noise(off)
        off, S, cost, n, n_par = _gauss_newton(problem, off, est)
    result = _result(problem, rig, off, S, cost, n, n_par, est, res0, vel0, dt, max_stderr_s)
    track_notes = interpolation_notes(rig.names, prediction, result.along_motion)[1]
    return dataclasses.replace(result, notes=tuple(track_notes) + result.notes,
                               prediction_px=prediction)


def _result(problem, rig, off, S, cost, n, n_par, est, res0, vel0, dt, max_stderr_s):
    """TimeOffsets with standard errors, RMS with and without the offsets, and notes."""
    n_cams = len(rig)
    f = np.flatnonzero(est)
    stderr = np.full(n_cams, np.nan)
    stderr[0] = 0.0
    res, vel, noise_info = problem.linearise(off)[5]
    if f.size:
        sigma2 = cost / max(2 * n - n_par - f.size, 1)
        info = 1.0 / np.diag(np.linalg.pinv(S[np.ix_(f, f)])) - sigma2 * noise_info[f]
        stderr[f] = np.where(info > 0, np.sqrt(sigma2 / np.where(info > 0, info, 1.0)), np.inf)
        # a fit to noise picks the instants where the noise's slopes happen to fit: below
        # this the markers do not move enough to tell an offset, whatever its curvature says
        snr = motion_snr(problem.velocity, problem.rate_gain, problem.sigma)
        stderr[f] = np.where(snr[f] >= MIN_MOTION_SNR, stderr[f], np.inf)
    rms, n_obs, motion, along = motion_statistics(res, vel, dt)
    rms0 = motion_statistics(res0, vel0, dt)[0]
    limit = MAX_STDERR_FRAMES * dt if max_stderr_s is None else float(max_stderr_s)
    estimable = np.isfinite(stderr) & (stderr <= limit)
    estimable[0] = True
    notes = []
    for c in range(1, n_cams):
        if estimable[c] or not est[c]:
            continue
        moved = (f"its {int(n_obs[c])} views of markers another camera sees moved a median "
                 f"{motion[c]:.2f} px per frame")
        why = (f"{moved}, no more than the detections' noise shows" if not np.isfinite(stderr[c])
               else f"{1e3 * off[c]:+.2f} +/- {1e3 * stderr[c]:.2f} ms, over the "
                    f"{1e3 * limit:.2f} ms limit; {moved}")
        notes.append(f"camera {rig.names[c]!r}: time offset not estimable from the markers: {why}. "
                     "Use a trial with movement (walking), or the calibration board's footage, or "
                     "give the offset")
    return TimeOffsets(rig.names, np.where(est | (np.arange(n_cams) == 0), off, 0.0), stderr,
                       estimable, "markers", 1.0 / dt, motion, rms, rms0, n_obs, tuple(notes),
                       along_motion=along)
