"""Interpolation of sampled tracks in time, NaN-aware, never across a gap.

Unsynchronised cameras expose their frame k at ``times[k] + offset_c`` instead of the
common ``times[k]``. :func:`resample_observations` brings every camera's 2D tracks to the
common instants by interpolating each track between its own samples, and
:func:`interpolate_samples` is the kernel it uses (also for any other signal sampled at
nominal frame times, e.g. a board's motion).

Method
------
Piecewise cubic Hermite interpolation (C1), vectorised over frames and points. The slope at
each sample is the derivative, at that sample, of the Lagrange polynomial through a stencil
of valid, linked samples around it: five centred samples where the track has them (exact for
quartics, so the interpolant is exact for cubics), else four or three (off-centre near a
track's ends, exact for cubics or quadratics), else the two-sample difference. Between two samples the
interpolant uses those two samples and their slopes only. A query instant gets a value only
when the two samples around it are valid (finite) and not separated by a gap in time longer
than ``max_gap_s``; an instant that falls on a sample (to 1e-9 of the frame interval)
takes that sample as it is. So a track is never interpolated across a missing detection, a
break in the recording, or beyond its first or last sample: those instants are NaN.

Conventions (docs/conventions.md): times in seconds; pixels ``(x, y)`` = (column, row);
NaN = not seen. An offset ``offset_c`` is the exposure instant of camera c's frame k minus
the nominal ``times[k]`` (positive: the camera exposes later than the common clock).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = ["Interpolated", "ObservationResampler", "TrackInterpolator", "frame_times",
           "interpolate_samples", "motion_snr", "motion_statistics", "prediction_error",
           "resample_observations"]

#: A query instant within this fraction of the frame interval of a sample takes the sample.
_ON_SAMPLE = 1e-9
#: Stencils (first, last sample offset) of the slopes, in order of preference: the widest
#: centred one, then off-centre ones of the same order near a track's ends.
_STENCILS = ((-2, 2), (-1, 2), (-2, 1), (-1, 1), (0, 2), (-2, 0), (0, 1), (-1, 0))
#: Default longest interval (in median frame intervals) a track is interpolated across.
MAX_GAP_FRAMES = 1.5


def frame_times(n_frames: int, rate: float | None = None, times=None) -> np.ndarray:
    """Nominal instants (n_frames,) of the frames, seconds: ``times`` or ``arange(n) / rate``.

    Parameters
    ----------
    n_frames : int
        Number of frames.
    rate : float, optional
        Frames per second of a recording without breaks.
    times : array_like of shape (n_frames,), optional
        The nominal instant of each frame, seconds, strictly increasing (a time-lapse or a
        recording in bursts). Overrides `rate`.

    Raises
    ------
    MarkerlabError
        Neither given, a rate that is not positive, or times not strictly increasing.
    """
    if times is not None:
        t = check_shape(times, "(F,)", "times")
        if t.size != n_frames:
            raise MarkerlabError(f"Expected one nominal time per frame ({n_frames}), got {t.size}.")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise MarkerlabError("Expected `times` to be finite and strictly increasing (seconds); "
                                 "give each frame's nominal instant in recording order.")
        return t
    if rate is None or not (np.isfinite(rate) and rate > 0):
        raise MarkerlabError(f"Expected a frame `rate` > 0 frames per second, got {rate!r}. "
                             "Give the recording's frame rate, or each frame's time with `times`.")
    return np.arange(n_frames) / float(rate)


def _stencil_weights(t_nodes: np.ndarray, e: int) -> np.ndarray:
    """Weights (n, K) of the derivative at node `e` of the Lagrange polynomial through the K
    nodes ``t_nodes`` (n, K) (non-uniform spacing). Loops over the K stencil points only."""
    n, K = t_nodes.shape
    w = np.zeros((n, K))
    te = t_nodes[:, e]
    for j in range(K):
        if j == e:
            w[:, j] = sum(1.0 / (te - t_nodes[:, m]) for m in range(K) if m != e)
            continue
        num = np.ones(n)
        for m in range(K):
            if m not in (j, e):
                num = num * (te - t_nodes[:, m])
        den = np.ones(n)
        for m in range(K):
            if m != j:
                den = den * (t_nodes[:, j] - t_nodes[:, m])
        w[:, j] = num / den
    return w


def _slopes(values: np.ndarray, valid: np.ndarray, times: np.ndarray, link: np.ndarray,
            weights: bool = False):
    """Slope (n, ...) at every sample from the first valid stencil of `_STENCILS` (module notes);
    NaN where a sample is invalid or has no valid neighbour. With `weights`, also the weights
    (n, ..., 5) of the samples at offsets -2..2 in each slope (0 outside its stencil)."""
    n = times.size
    dt = np.median(np.diff(times)) if n > 1 else 1.0
    pad = 3
    t_pad = np.concatenate([times[0] - dt * np.arange(pad, 0, -1), times,
                            times[-1] + dt * np.arange(1, pad + 1)])
    shape = (pad,) + values.shape[1:]
    v_pad = np.concatenate([np.zeros(shape), np.where(valid, values, 0.0), np.zeros(shape)])
    ok_pad = np.concatenate([np.zeros(shape, bool), valid, np.zeros(shape, bool)])
    l_pad = np.concatenate([np.zeros(pad, bool), link, np.zeros(pad + 1, bool)])   # (n + 2 pad - 1,)
    extra = (slice(None),) + (None,) * (values.ndim - 1)

    def shifted(a, d):                       # a[i + d] for every sample i
        return a[pad + d: pad + d + n]

    def linked(d0, d1):                      # every interval between i + d0 and i + d1 linked
        out = np.ones(n, bool)
        for d in range(d0, d1):
            out &= l_pad[pad + d: pad + d + n]
        return out[extra]

    slope = np.full(values.shape, np.nan)
    filled = np.zeros(values.shape, bool)
    wts = np.zeros(values.shape + (5,)) if weights else None
    for offs in _STENCILS:
        offs = range(offs[0], offs[1] + 1)
        ok = linked(offs[0], offs[-1]) & valid & ~filled
        for d in offs:
            ok = ok & shifted(ok_pad, d)
        if ok.any():
            w = _stencil_weights(np.stack([shifted(t_pad, d) for d in offs], axis=1), -offs[0])
            s = sum(w[:, k][extra] * shifted(v_pad, d) for k, d in enumerate(offs))
            slope = np.where(ok, s, slope)
            filled |= ok
            if weights:
                for k, d in enumerate(offs):
                    wts[..., d + 2] = np.where(ok, w[:, k][extra], wts[..., d + 2])
    return (slope, wts) if weights else slope


def interpolate_samples(values, times, query, *, max_gap_s: float | None = None,
                        derivative: bool = False):
    """Values of sampled tracks at other instants (cubic Hermite, never across a gap).

    Parameters
    ----------
    values : array_like of shape (n_samples, ...)
        Samples along the first axis (e.g. ``(n_frames, n_points, 2)`` pixels); NaN = no
        sample there. Every trailing element is a track of its own.
    times : array_like of shape (n_samples,)
        Instants of the samples, seconds, strictly increasing.
    query : array_like of shape (n_query,)
        Instants wanted, seconds (any order).
    max_gap_s : float, optional
        Samples further apart than this (seconds) are not interpolated between. Default
        :data:`MAX_GAP_FRAMES` median sample intervals.
    derivative : bool
        Also return the rate of change at the query instants (units of `values` per second).

    Returns
    -------
    out : ndarray of shape (n_query, ...)
        NaN where the two samples around the instant are not both valid and linked, and
        outside ``[times[0], times[-1]]``.
    rate_of_change : ndarray of shape (n_query, ...), only if `derivative`
        NaN where `out` is NaN, and where a single isolated sample was hit exactly.
    """
    r = TrackInterpolator(values, times, max_gap_s=max_gap_s)(query, derivative=derivative)
    return (r.value, r.rate) if derivative else r.value


@dataclass(frozen=True)
class Interpolated:
    """Tracks at query instants (:class:`TrackInterpolator`), each array shaped like the
    query times followed by the tracks' trailing axes; NaN where not interpolated.

    Attributes
    ----------
    value : ndarray
        The interpolated values.
    rate : ndarray or None
        Their rate of change with the query instant, per second (with `derivative`).
    gain : ndarray or None
        Standard deviation of each value relative to a sample's, for samples with
        independent noise of equal variance: ``sqrt(sum c_j**2)`` over the interpolant's
        weights ``c_j`` on the samples (1 on a sample, about 0.84 half-way between two);
        with `noise`.
    gain_rate : ndarray or None
        Rate of change of `gain` with the query instant, per second (0 on a sample); with
        `noise` and `derivative`.
    rate_gain : ndarray or None
        Standard deviation of `rate`, per second, relative to a sample's (the noise a
        derivative of noisy samples carries even where nothing moves); with `noise` and
        `derivative`.
    """

    value: np.ndarray
    rate: np.ndarray | None = None
    gain: np.ndarray | None = None
    gain_rate: np.ndarray | None = None
    rate_gain: np.ndarray | None = None


class TrackInterpolator:
    """Sampled tracks prepared for interpolation at any instants: :func:`interpolate_samples`
    with the slopes computed once, for repeated queries (an estimate iterating on offsets).

    Parameters
    ----------
    values : array_like of shape (n_samples, ...)
        Samples along the first axis; NaN = no sample.
    times : array_like of shape (n_samples,)
        Instants of the samples, seconds, strictly increasing.
    max_gap_s : float, optional
        As in :func:`interpolate_samples`.
    """

    def __init__(self, values, times, *, max_gap_s: float | None = None):
        v = np.asarray(values, dtype=np.float64)
        t = check_shape(times, "(F,)", "times")
        if v.ndim < 1 or v.shape[0] != t.size:
            raise MarkerlabError(f"Expected `values` with one row per time ({t.size}), got shape "
                                 f"{v.shape}.")
        if t.size > 1 and np.any(np.diff(t) <= 0):
            raise MarkerlabError("Expected strictly increasing `times` (seconds).")
        self.values, self.times = v, t
        self.dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
        gap = MAX_GAP_FRAMES * self.dt if max_gap_s is None else float(max_gap_s)
        self.link = np.diff(t) <= gap
        self.valid = np.isfinite(v)
        self.slope, w = _slopes(v, self.valid, t, self.link, weights=True)
        # what the noise gain needs of the slope weights (offsets -2..2) of samples i, i + 1
        nxt = np.concatenate([w[1:], np.zeros((1,) + w.shape[1:])])
        self._gain_terms = (np.sum(w * w, axis=-1), np.sum(w[..., 1:] * nxt[..., :4], axis=-1),
                            w[..., 1], w[..., 2], w[..., 3])

    def __call__(self, query, *, derivative: bool = False, noise: bool = False) -> Interpolated:
        """The tracks at instants `query` (n_query,) s (:func:`interpolate_samples`); with
        `derivative` their rate of change, with `noise` the noise gains (:class:`Interpolated`)."""
        q = check_shape(query, "(Q,)", "query")
        v, t, n = self.values, self.times, self.times.size
        extra = (slice(None),) + (None,) * (v.ndim - 1)
        i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, max(n - 2, 0))
        j = np.minimum(i + 1, n - 1)
        h = np.where(j > i, t[j] - t[i], 1.0)
        u = (q - t[i]) / h
        tol = _ON_SAMPLE * self.dt
        inside = (q >= t[0] - tol) & (q <= t[-1] + tol)
        at_right = (j > i) & (np.abs(q - t[j]) <= tol)
        hit = np.where(at_right, j, i)
        on_sample = inside & (np.abs(q - t[hit]) <= tol)
        between = inside & ~on_sample & (j > i)
        if n > 1:
            between &= self.link[np.minimum(i, n - 2)]
        f0, f1, m0, m1 = v[i], v[j], self.slope[i], self.slope[j]
        ok = between[extra] & self.valid[i] & self.valid[j]
        uu, hh = u[extra], h[extra]
        with np.errstate(invalid="ignore"):
            val = ((2 * uu ** 3 - 3 * uu ** 2 + 1) * f0 + (uu ** 3 - 2 * uu ** 2 + uu) * hh * m0
                   + (-2 * uu ** 3 + 3 * uu ** 2) * f1 + (uu ** 3 - uu ** 2) * hh * m1)
        on = on_sample[extra] & self.valid[hit]
        out = np.where(on, v[hit], np.where(ok, val, np.nan))
        rate = None
        if derivative:
            with np.errstate(invalid="ignore"):
                d = ((6 * uu ** 2 - 6 * uu) * f0 + (3 * uu ** 2 - 4 * uu + 1) * hh * m0
                     + (-6 * uu ** 2 + 6 * uu) * f1 + (3 * uu ** 2 - 2 * uu) * hh * m1) / hh
            rate = np.where(on, self.slope[hit], np.where(ok, d, np.nan))
        if not noise:
            return Interpolated(out, rate)
        return Interpolated(out, rate, *self._gain(i, j, hit, uu, hh, ok, on, derivative))

    def _gain(self, i, j, hit, uu, hh, ok, on, derivative):
        """Noise gains of the values, their rate with the query instant, and of the rates.

        The value is ``sum_d c_d f_(i+d)`` (d = -2..3) with ``c = A w_i + B w_j (shifted by
        one) + h00 e_0 + h01 e_1`` (w: the slope weights of the two samples, A, B, h00, h01
        the Hermite basis); ``sum c_d**2`` is expanded so that only per-sample sums of the
        slope weights are gathered. The rate's weights are ``dc_d/du / h``."""
        norm2, cross, w_m1, w_0, w_p1 = self._gain_terms
        n0, n1, x, a0, a1, b0, b1 = norm2[i], norm2[j], cross[i], w_0[i], w_p1[i], w_m1[j], w_0[j]
        u = uu

        def sum_sq(A, B, h00, h01, A2, B2, g00, g01):
            """sum_d c_d c'_d for the weights (A, B, h00, h01) and (A2, B2, g00, g01)."""
            return (A * A2 * n0 + B * B2 * n1 + h00 * g00 + h01 * g01 + (A * B2 + A2 * B) * x
                    + A * (g00 * a0 + g01 * a1) + A2 * (h00 * a0 + h01 * a1)
                    + B * (g00 * b0 + g01 * b1) + B2 * (h00 * b0 + h01 * b1))

        basis = ((u ** 3 - 2 * u ** 2 + u) * hh, (u ** 3 - u ** 2) * hh,
                 2 * u ** 3 - 3 * u ** 2 + 1, -2 * u ** 3 + 3 * u ** 2)
        g2 = sum_sq(*basis, *basis)
        g = np.where(on, 1.0, np.where(ok, np.sqrt(np.maximum(g2, 0.0)), np.nan))
        if not derivative:
            return g, None, None
        dbasis = ((3 * u ** 2 - 4 * u + 1) * hh, (3 * u ** 2 - 2 * u) * hh,
                  6 * u ** 2 - 6 * u, -6 * u ** 2 + 6 * u)
        with np.errstate(invalid="ignore", divide="ignore"):
            dg = np.where(ok & ~on, sum_sq(*basis, *dbasis) / (g * hh), 0.0)
            rg = np.sqrt(np.maximum(sum_sq(*dbasis, *dbasis), 0.0)) / hh
        rg = np.where(on, np.sqrt(norm2[hit]), np.where(ok, rg, np.nan))
        return g, np.where(np.isfinite(g), dg, np.nan), rg


class ObservationResampler:
    """Every camera's 2D tracks prepared for :func:`resample_observations` at any offsets.

    Parameters
    ----------
    observations, rate, times, max_gap_s
        As in :func:`resample_observations`.
    """

    def __init__(self, observations, rate: float | None = None, *, times=None,
                 max_gap_s: float | None = None):
        obs = check_shape(observations, "(C, F, P, 2)", "observations",
                          hint="Give (n_cams, n_frames, n_points, 2) pixels with NaN for unseen "
                          "points.")
        self.n_cams, n_frames = obs.shape[:2]
        self.times = frame_times(n_frames, rate, times)
        # a point is seen when both coordinates are: both NaN otherwise
        obs = np.where(np.all(np.isfinite(obs), axis=-1, keepdims=True), obs, np.nan)
        self.tracks = [TrackInterpolator(obs[c], self.times, max_gap_s=max_gap_s)
                       for c in range(self.n_cams)]

    def __call__(self, offsets_s, *, velocity: bool = False, noise: bool = False) -> Interpolated:
        """The observations at the common instants for offsets (n_cams,) s: each field of the
        :class:`Interpolated` is (n_cams, n_frames, n_points, 2) (pixels; velocities in
        pixels per second)."""
        if hasattr(offsets_s, "correction_s"):
            offsets_s = offsets_s.correction_s
        off = np.asarray(offsets_s, dtype=np.float64)
        if off.shape != (self.n_cams,) or not np.all(np.isfinite(off)):
            raise MarkerlabError(f"Expected one finite time offset (seconds) per camera "
                                 f"({self.n_cams}), got {np.ravel(off).tolist()}.")
        parts = [track(self.times - off[c], derivative=velocity, noise=noise)
                 for c, track in enumerate(self.tracks)]          # loop over cameras only
        fields = {}
        for name in ("value", "rate", "gain", "gain_rate", "rate_gain"):
            got = [getattr(p, name) for p in parts]
            fields[name] = None if got[0] is None else np.stack(got)
        return Interpolated(**fields)


def resample_observations(observations, rate: float | None, offsets_s, *, times=None,
                          max_gap_s: float | None = None, velocity: bool = False):
    """Every camera's 2D observations at the common instants, from its own exposure instants.

    Parameters
    ----------
    observations : array_like of shape (n_cams, n_frames, n_points, 2)
        Distorted pixels of each point in each camera's frame k, exposed at
        ``times[k] + offsets_s[c]``; NaN (either coordinate) = not seen.
    rate : float or None
        Frames per second (nominal ``times[k] = k / rate``); None when `times` is given.
    offsets_s : array_like of shape (n_cams,), or TimeOffsets
        Each camera's time offset, seconds (module notes). A :class:`TimeOffsets` gives its
        correction (offsets of cameras it could not estimate are 0: left as recorded).
    times : array_like of shape (n_frames,), optional
        Nominal instants of the frames, seconds, for a time-lapse or a recording in bursts.
    max_gap_s : float, optional
        Longest interval between two samples of a track interpolated across (default 1.5
        median frame intervals: a track is never interpolated across a missing detection).
    velocity : bool
        Also return each track's rate of change at the common instants.

    Returns
    -------
    resampled : ndarray of shape (n_cams, n_frames, n_points, 2)
        Pixels at the common instants ``times[k]``; NaN where the camera's track cannot be
        interpolated there (a gap, a missing neighbour, or before its first / after its last
        sample). A camera whose offset is 0 comes back unchanged.
    velocity_px_s : ndarray of shape (n_cams, n_frames, n_points, 2), only if `velocity`
        Pixels per second; NaN where `resampled` is NaN or no neighbour gives a slope.

    Notes
    -----
    Stills (a floor board's one view per camera) have no time axis and no offset: do not
    pass them here.
    """
    r = ObservationResampler(observations, rate, times=times, max_gap_s=max_gap_s)(
        offsets_s, velocity=velocity)
    return (r.value, r.rate) if velocity else r.value


def prediction_error(observations, rate: float | None = None, *, times=None,
                     max_gap_s: float | None = None) -> np.ndarray:
    """How well each camera's tracks interpolate: the median error of predicting every other
    sample from the samples either side of it.

    Parameters
    ----------
    observations : array_like of shape (n_cams, n_frames, n_points, 2)
        Pixels; NaN = not seen.
    rate, times, max_gap_s
        As in :func:`resample_observations` (gaps are judged at the double spacing).

    Returns
    -------
    ndarray of shape (n_cams,)
        Median 2-D error, pixels, of the interpolant through the even samples at the odd ones
        and through the odd at the even (NaN where no sample can be predicted). It holds the
        detections' noise (white noise: about 1.5 times a sample's per-coordinate noise) and the
        interpolation error at twice the frame interval, which for smooth motion is some 16
        times (the interpolant's fourth-order error) the error half-way between two frames.
        A camera whose tracks are rougher than the others' may have frames irregular in time;
        tracks predicted tens of pixels off (a time-lapse) cannot be interpolated at all.
    """
    obs = check_shape(observations, "(C, F, P, 2)", "observations")
    t = frame_times(obs.shape[1], rate, times)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    gap = 2.0 * (MAX_GAP_FRAMES * dt if max_gap_s is None else float(max_gap_s))
    obs = np.where(np.all(np.isfinite(obs), axis=-1, keepdims=True), obs, np.nan)
    out = np.full(obs.shape[0], np.nan)
    for c in range(obs.shape[0]):                        # loop over cameras only
        errors = []
        for first in (0, 1):
            if t[first::2].size < 2 or t[1 - first::2].size < 1:
                continue
            track = TrackInterpolator(obs[c, first::2], t[first::2], max_gap_s=gap)
            d = track(t[1 - first::2]).value - obs[c, 1 - first::2]
            errors.append(np.linalg.norm(d, axis=-1).ravel())
        e = np.concatenate(errors) if errors else np.zeros(0)
        e = e[np.isfinite(e)]
        if e.size:
            out[c] = float(np.median(e))
    return out


def motion_statistics(residuals, velocity, frame_interval_s: float):
    """Per-camera statistics of reprojection residuals of moving tracks.

    Parameters
    ----------
    residuals : array_like of shape (n_cams, ..., 2)
        Reprojection residuals, pixels; NaN = none.
    velocity : array_like of shape (n_cams, ..., 2)
        The tracks' image velocities there, pixels per second.
    frame_interval_s : float
        The frame interval, seconds.

    Returns
    -------
    rms_px : ndarray of shape (n_cams,)
        RMS of the 2-D residuals; NaN without any.
    count : ndarray of int, shape (n_cams,)
        Residuals counted.
    motion_px : ndarray of shape (n_cams,)
        Median image motion per frame interval of those tracks, pixels.
    along_motion : ndarray of shape (n_cams,)
        Share of the residuals' variance along the image motion, over tracks moving more than
        half a pixel per frame: 0.5 for isotropic noise, near 1 when the camera's frames are
        caught at the wrong instants (timing jitter); NaN without moving tracks.
    """
    res = np.asarray(residuals, float)
    vel = np.asarray(velocity, float)
    n_cams = res.shape[0]
    res, vel = res.reshape(n_cams, -1, 2), vel.reshape(n_cams, -1, 2)
    e2 = np.sum(res * res, axis=-1)
    ok = np.isfinite(e2)
    n = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.where(ok, e2, 0.0).sum(axis=1) / n)
        speed = np.linalg.norm(vel, axis=-1)
        moving = ok & (speed * frame_interval_s > 0.5)
        along = np.where(moving, np.sum(res * vel, axis=-1) ** 2 / np.where(moving, speed, 1.0) ** 2,
                         0.0)
        share = along.sum(axis=1) / np.where(moving, e2, 0.0).sum(axis=1)
    motion = np.array([np.median(speed[c][ok[c]]) * frame_interval_s if ok[c].any() else np.nan
                       for c in range(n_cams)])
    return rms, n, motion, np.where(moving.any(axis=1), share, np.nan)


def motion_snr(velocity, rate_gain, noise_px) -> np.ndarray:
    """How far each camera's image motion stands above the noise its differentiation carries.

    Parameters
    ----------
    velocity : array_like of shape (n_cams, ..., 2)
        Tracks' rates of change, pixels per second; NaN = none.
    rate_gain : array_like of shape (n_cams, ...)
        Their noise gains (:attr:`Interpolated.rate_gain`), per second.
    noise_px : array_like of shape (n_cams,)
        Each camera's detection noise per coordinate, pixels.

    Returns
    -------
    ndarray of shape (n_cams,)
        ``sum |v|**2 / sum 2 (noise * rate_gain)**2`` over the tracks: about 1 for tracks that
        do not move (their velocities are differentiated noise), large for moving ones; NaN
        without tracks. A time offset is only observable where it is well above 1.
    """
    v = np.asarray(velocity, float)
    g = np.asarray(rate_gain, float)
    n_cams = v.shape[0]
    v2 = np.sum(v * v, axis=-1).reshape(n_cams, -1)
    noise2 = (2.0 * (np.asarray(noise_px, float)[:, None] * g.reshape(n_cams, -1)) ** 2)
    ok = np.isfinite(v2) & np.isfinite(noise2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok.any(axis=1), np.where(ok, v2, 0.0).sum(axis=1)
                        / np.where(ok, noise2, 0.0).sum(axis=1), np.nan)
