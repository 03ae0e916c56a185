"""Sub-frame time offsets of unsynchronised cameras, from a calibration board's motion.

Camera c exposes its frame k at ``times[k] + offset_c``; the first camera is the reference
(``offset_0 = 0``). :func:`estimate_time_offsets` estimates every other camera's constant
offset, with its standard error, from board footage, and
:func:`calibration.interpolation.resample_observations` then brings each camera's 2D tracks to
the common instants before the rig is calibrated (and, with the same offsets, before trial
markers are triangulated).

Method
------
1. **Undistortion** of every camera's corner tracks with its (approximate) intrinsics.
2. **Epipolar consistency.** The corners two synchronised cameras see in all their shared
   frames lie on one epipolar geometry; a time offset moves one camera's corners along the
   board's motion, off it. For every pair, camera b's undistorted tracks are interpolated to
   camera a's exposure instants shifted by d (a grid of a tenth of a frame over the search
   range, :class:`calibration.interpolation.TrackInterpolator`), a fundamental matrix is
   fitted to the correspondences (normalised 8-point method, Hartley 1997, reweighted), and
   the soft-L1 cost of their Sampson distances measured; a parabola through the best grid
   point gives d = offset_b - offset_a. It needs no camera pose, and intrinsics only to
   undistort (their errors bend the geometry alike at every shift).
3. **Graph.** The pairwise shifts are combined by weighted least squares over the graph of
   pairs (offset_0 = 0), dropping pairs that disagree by more than four standard errors.
4. **Joint refinement** (:func:`calibration.offset_adjustment.adjust_offsets`, a bundle
   adjustment whose observations are interpolated in time): the offsets are estimated
   together with the camera poses, their intrinsics (under a prior) and the board
   pose of every frame seen by two or more cameras, by Levenberg-Marquardt with a Huber loss
   on the reprojection error of each camera's corner tracks interpolated to the frame's
   common instant. The derivative of a residual with respect to its camera's offset is the
   track's image velocity there. The board poses are eliminated by the Schur complement
   (Triggs et al. 2000), the camera poses and offsets solved for; the offsets' standard
   errors come from the inverse of the reduced normal matrix at the solution, scaled by the
   residual variance (the Gauss-Newton covariance).

Offsets that cannot be estimated: a camera whose board views overlap no other camera's
moving board views, or whose offset's standard error exceeds ``max_stderr_s`` (a board
held still: its image motion is given in the note), is reported as not estimable and left
uncorrected (``TimeOffsets.correction_s`` is 0 for it). A still image (a floor board's one
view per camera) has no time axis and no offset; it is neither estimated nor resampled.

Conventions (docs/conventions.md): seconds; pixels ``(x, y)`` = (column, row); NaN = not
seen; ``x_cam = R @ x_rig + t``, the rig frame is the first camera's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from calibration.interpolation import frame_times, prediction_error, resample_observations
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "SynchronisationError",
    "TimeOffsets",
    "interpolation_notes",
    "estimate_time_offsets",
    "resample_observations",
]

#: Default search range of the offsets, in frame intervals either side of zero.
SEARCH_FRAMES = 3.0
#: A camera's offset is not estimable when its standard error exceeds this many frame intervals.
MAX_STDERR_FRAMES = 0.1
#: A camera is named desynchronised when its offset exceeds 3 standard errors and this many
#: frame intervals.
DESYNC_FRAMES = 0.05
#: A camera whose tracks, predicted from the frames either side, miss by more than this
#: (pixels, median) cannot be interpolated: the scene moves too far between its frames.
MAX_PREDICTION_PX = 10.0
#: A camera whose tracks predict this many times worse than the others' median (and by over
#: 1 px) is named as rough: its frames may be irregular in time.
ROUGH_RATIO = 3.0
#: A rough camera whose residuals have more than this share of their variance along the image
#: motion is named as irregular in time rather than noisy.
ALONG_JITTER = 0.7
#: An estimated offset within this many standard errors of 0 is not corrected.
SIGNIFICANT = 3.0
#: Nor is one under this many frame intervals: 0.1 ms at 50 frames/s, which moves a marker at
#: 1 m/s by 0.1 mm, while resampling loses each track's first and last sample and those beside
#: its gaps. Precise tracks make even a few hundredths of a millisecond significant.
MIN_CORRECTION_FRAMES = 0.005
#: Fewest point correspondences for a pair of cameras to be timed against each other.
MIN_CORRESPONDENCES = 200


class SynchronisationError(MarkerlabError):
    """The footage cannot synchronise the cameras (no shared motion, bad offsets...)."""


# ---------------------------------------------------------------------------- result
@dataclass(frozen=True, eq=False)
class TimeOffsets:
    """Constant time offsets of a rig's cameras against the first camera.

    Attributes
    ----------
    cameras : tuple of str
        Camera names, in rig order.
    offsets_s : ndarray of shape (n_cams,)
        Exposure instant of each camera's frame k minus that of the first camera's frame k,
        seconds (positive: the camera exposes later). 0 for the first camera; NaN where no
        estimate exists.
    stderr_s : ndarray of shape (n_cams,)
        Standard error of each offset, seconds (0 for the first camera and for given
        offsets); NaN where not estimated.
    estimable : ndarray of bool, shape (n_cams,)
        Whether the offset was estimated with a standard error under the limit.
    method : str
        "board" (calibration footage), "markers" (trial markers and a calibrated rig) or
        "given" (known offsets, e.g. from session.toml).
    rate : float
        Nominal frames per second of the footage (median over its frame intervals).
    motion_px : ndarray of shape (n_cams,)
        Median image motion of the tracks the estimate used, pixels per frame interval.
    rms_px : ndarray of shape (n_cams,)
        Reprojection RMS (2-D) of each camera's tracks with the offsets applied, pixels.
    rms_uncorrected_px : ndarray of shape (n_cams,)
        The same with every offset 0 (the footage as recorded), pixels.
    n_observations : ndarray of shape (n_cams,)
        Points (corner or marker positions) of each camera in the estimate.
    along_motion : ndarray of shape (n_cams,)
        Share of each camera's residual variance along its tracks' image motion
        (:func:`calibration.interpolation.motion_statistics`): 0.5 for isotropic noise, near
        1 when its frames are caught at irregular instants.
    prediction_px : ndarray of shape (n_cams,)
        How smooth each camera's tracks are: the median error of predicting every other frame
        from the frames either side (:func:`calibration.interpolation.prediction_error`),
        pixels.
    notes : tuple of str
        Why a camera's offset could not be estimated, naming it and the figures.
    """

    cameras: tuple
    offsets_s: np.ndarray
    stderr_s: np.ndarray
    estimable: np.ndarray
    method: str
    rate: float
    motion_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rms_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rms_uncorrected_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_observations: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    notes: tuple = ()
    prediction_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    along_motion: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        n = len(self.cameras)
        set_ = object.__setattr__
        set_(self, "cameras", tuple(str(c) for c in self.cameras))
        for name, dtype in (("offsets_s", float), ("stderr_s", float), ("estimable", bool),
                            ("motion_px", float), ("rms_px", float),
                            ("rms_uncorrected_px", float), ("n_observations", int),
                            ("prediction_px", float), ("along_motion", float)):
            a = np.asarray(getattr(self, name), dtype=dtype)
            if a.size == 0:
                a = np.zeros(n, dtype) if dtype is bool or dtype is int else np.full(n, np.nan)
            if a.shape != (n,):
                raise SynchronisationError(f"Expected `{name}` with one value per camera ({n}), "
                                           f"got shape {a.shape}.")
            a = a.copy()
            a.setflags(write=False)
            set_(self, name, a)
        set_(self, "notes", tuple(self.notes))

    @classmethod
    def given(cls, cameras, offsets_s, rate: float) -> TimeOffsets:
        """Known offsets (seconds, one per camera, or a dict {name: seconds} with the
        cameras not named at 0), e.g. from session.toml's ``[cameras] time_offsets``."""
        cameras = tuple(cameras)
        if isinstance(offsets_s, dict):
            unknown = sorted(set(offsets_s) - set(cameras))
            if unknown:
                raise SynchronisationError(f"Time offsets given for cameras {unknown} that are "
                                           f"not in the rig {list(cameras)}.")
            offsets_s = [float(offsets_s.get(c, 0.0)) for c in cameras]
        off = np.asarray(offsets_s, dtype=float)
        if off.shape != (len(cameras),) or not np.all(np.isfinite(off)):
            raise SynchronisationError(f"Expected one finite time offset (seconds) per camera "
                                       f"{list(cameras)}, got {offsets_s!r}.")
        return cls(cameras, off, np.zeros(len(cameras)), np.ones(len(cameras), bool), "given",
                   float(rate))

    @property
    def correction_s(self) -> np.ndarray:
        """The offsets to correct with (n_cams,), seconds: 0 where not estimable, and where an
        estimate is within :data:`SIGNIFICANT` standard errors of 0 or under
        :data:`MIN_CORRECTION_FRAMES` frame intervals (a camera in step stays as recorded:
        resampling it would only lose a track's first or last sample). Given offsets are
        corrected whatever their size."""
        se = np.where(np.isfinite(self.stderr_s), self.stderr_s, 0.0)
        floor = 0.0 if self.method == "given" else MIN_CORRECTION_FRAMES / self.rate
        use = (self.estimable & np.isfinite(self.offsets_s)
               & (np.abs(self.offsets_s) > np.maximum(SIGNIFICANT * se, floor)))
        return np.where(use, self.offsets_s, 0.0)

    def offset(self, name: str) -> float:
        """The offset of camera `name`, seconds."""
        return float(self.offsets_s[self.cameras.index(name)])

    @property
    def desynchronised(self) -> tuple:
        """Cameras whose offset exceeds 3 standard errors and :data:`DESYNC_FRAMES` frames."""
        se = np.where(np.isfinite(self.stderr_s), self.stderr_s, 0.0)
        limit = np.maximum(3.0 * se, DESYNC_FRAMES / self.rate)
        bad = self.estimable & (np.abs(self.correction_s) > limit)
        return tuple(c for c, b in zip(self.cameras, bad) if b)

    def summary(self) -> str:
        """A few lines: each camera's offset in ms, its uncertainty, the RMS it leaves."""
        lines = [f"time offsets ({self.method}, {self.rate:g} frames/s; against {self.cameras[0]}):"]
        for k, name in enumerate(self.cameras):
            if self.estimable[k]:
                o = f"{1e3 * self.offsets_s[k]:+.2f} +/- {1e3 * self.stderr_s[k]:.2f} ms"
            else:
                o = "not estimable"
            rms = ""
            if np.isfinite(self.rms_px[k]):
                rms = (f", RMS {self.rms_px[k]:.3f} px (uncorrected "
                       f"{self.rms_uncorrected_px[k]:.3f} px)")
            flag = " (desynchronised)" if name in self.desynchronised else ""
            smooth = (f", tracks predict to {self.prediction_px[k]:.2f} px"
                      if np.isfinite(self.prediction_px[k]) else "")
            lines.append(f"  {name}: {o}{flag}{rms}{smooth}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def warnings(self) -> list:
        """What a report warns about: each desynchronised camera with its offset, uncertainty
        and where the offset came from (naming the camera), then the :attr:`notes`."""
        source = {"board": "estimated from the calibration board's motion",
                  "markers": "estimated from the trial's markers",
                  "given": "as given"}.get(self.method, self.method)
        out = []
        for name in self.desynchronised:
            k = self.cameras.index(name)
            o, se = self.offsets_s[k], self.stderr_s[k]
            pm = f" +/- {1e3 * se:.2f}" if np.isfinite(se) and se > 0 else ""
            out.append(f"camera {name!r} is out of step: its frames are exposed {1e3 * o:+.2f}{pm} ms "
                       f"({o * self.rate:+.2f} frames) from {self.cameras[0]!r}'s ({source}); its "
                       "2D tracks are resampled to the common instants")
        return out + list(self.notes)

    @classmethod
    def from_dict(cls, d: dict) -> TimeOffsets:
        """The offsets :meth:`as_dict` wrote (None read as NaN).

        Raises
        ------
        SynchronisationError
            A table without the keys :meth:`as_dict` writes.
        """
        def arr(key, dtype=float):
            return np.array([np.nan if v is None else v for v in d.get(key, [])], dtype=dtype)

        try:
            return cls(tuple(d["cameras"]), arr("offsets_s"), arr("stderr_s"),
                       np.array(d["estimable"], bool), str(d["method"]), float(d["rate"]),
                       arr("motion_px"), arr("rms_px"), arr("rms_uncorrected_px"),
                       np.array(d.get("n_observations", []), int), tuple(d.get("notes", ())),
                       arr("prediction_px"), arr("along_motion"))
        except (KeyError, TypeError, ValueError) as exc:
            raise SynchronisationError(f"Expected time offsets as TimeOffsets.as_dict writes them, "
                                       f"got {sorted(d) if isinstance(d, dict) else d!r} ({exc}).") from None

    def as_dict(self) -> dict:
        """Plain values for JSON reports (seconds; NaN as None)."""
        def clean(a):
            return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, float)]
        return {"cameras": list(self.cameras), "offsets_s": clean(self.offsets_s),
                "stderr_s": clean(self.stderr_s), "estimable": self.estimable.tolist(),
                "method": self.method, "rate": self.rate, "motion_px": clean(self.motion_px),
                "rms_px": clean(self.rms_px), "rms_uncorrected_px": clean(self.rms_uncorrected_px),
                "n_observations": self.n_observations.tolist(),
                "prediction_px": clean(self.prediction_px),
                "along_motion": clean(self.along_motion),
                "desynchronised": list(self.desynchronised), "notes": list(self.notes)}


def interpolation_notes(names, prediction_px, along_motion):
    """Which cameras' tracks can be interpolated, and notes on those that cannot or are rough.

    Parameters
    ----------
    names : sequence of str
        Camera names, in rig order.
    prediction_px : array_like of shape (n_cams,)
        :func:`calibration.interpolation.prediction_error` of each camera, pixels.
    along_motion : array_like of shape (n_cams,)
        Share of each camera's residual variance along its image motion
        (:func:`calibration.interpolation.motion_statistics`); NaN where unknown.

    Returns
    -------
    interpolable : ndarray of bool, shape (n_cams,)
        False for a camera (other than the first, which is never interpolated) whose tracks
        predict worse than :data:`MAX_PREDICTION_PX`: its offset is neither estimated nor
        corrected.
    notes : list of str
        For those, and for a camera whose tracks predict :data:`ROUGH_RATIO` times worse than
        the others' (and by over 1 px): its frames irregular in time when its residuals lie
        along the motion (over :data:`ALONG_JITTER` of their variance), else noisier.
    """
    p = np.asarray(prediction_px, float)
    along = np.asarray(along_motion, float)
    interpolable = ~(p > MAX_PREDICTION_PX)
    interpolable[0] = True
    notes = []
    for k, name in enumerate(names):
        others = np.delete(p, k)
        typical = float(np.nanmedian(others)) if np.isfinite(others).any() else np.nan
        if k > 0 and not interpolable[k]:
            notes.append(f"camera {name!r}: its tracks cannot be interpolated in time: predicted "
                         f"from the frames either side they miss by a median {p[k]:.1f} px (over "
                         f"{MAX_PREDICTION_PX:g} px; the scene moves too far between frames, as in "
                         "a time-lapse). Its offset is not corrected; record at a higher frame rate "
                         "or in bursts of consecutive frames")
        elif p[k] > max(ROUGH_RATIO * typical, 1.0):
            rough = (f"camera {name!r}: its tracks are rougher than the other cameras' "
                     f"({p[k]:.2f} px against {typical:.2f} px predicting every other frame)")
            if along[k] > ALONG_JITTER:
                notes.append(f"{rough}, and its residuals lie along the image motion "
                             f"({100 * along[k]:.0f} % of their variance): its frames are caught "
                             "at irregular instants (jitter, dropped frames), which one constant "
                             "offset does not correct")
            elif np.isfinite(along[k]):
                notes.append(f"{rough}, its residuals not along the motion "
                             f"({100 * along[k]:.0f} % of their variance): its detections are "
                             "noisier (blur, focus, compression, a small image of the board)")
            else:
                notes.append(f"{rough}: noisier detections, or frames irregular in time")
    return interpolable, notes


# ---------------------------------------------------------------------------- coarse offsets
def _epipolar_errors(xa, xb, iterations: int = 4):
    """Sampson distances (G, N) (normalised image units) of correspondences ``xa``, ``xb``
    (G, N, 2) (NaN = none) to the fundamental matrix fitted to each of the G sets: the
    normalised 8-point method (Hartley 1997) by iteratively reweighted least squares with
    Cauchy weights (rank 2 not enforced: the distances only compare shifts)."""
    ok = np.isfinite(xa[..., 0]) & np.isfinite(xb[..., 0])
    one = np.ones(ok.shape + (1,))
    ha = np.where(ok[..., None], np.concatenate([xa, one], axis=-1), 0.0)
    hb = np.where(ok[..., None], np.concatenate([xb, one], axis=-1), 0.0)
    A = (hb[..., :, None] * ha[..., None, :]).reshape(ok.shape + (9,))
    w = ok.astype(float)
    for _ in range(iterations):
        M = np.einsum("gni,gn,gnj->gij", A, w, A)
        F = np.linalg.eigh(M)[1][..., 0].reshape(-1, 3, 3)
        Fa = np.einsum("gij,gnj->gni", F, ha)
        Fb = np.einsum("gji,gnj->gni", F, hb)
        num = np.einsum("gni,gni->gn", hb, Fa)
        den = Fa[..., 0] ** 2 + Fa[..., 1] ** 2 + Fb[..., 0] ** 2 + Fb[..., 1] ** 2
        e = np.where(ok, np.abs(num) / np.sqrt(np.maximum(den, 1e-300)), np.nan)
        with np.errstate(invalid="ignore"):
            s = np.nanmedian(np.where(ok.any(axis=1, keepdims=True), e, 0.0), axis=1,
                             keepdims=True) / 0.6745
        w = np.where(ok, 1.0 / (1.0 + (e / np.maximum(2.0 * s, 1e-12)) ** 2), 0.0)
    return e


def _pair_shift(xa, track_b, times, search_s, step_s, min_points: int = MIN_CORRESPONDENCES):
    """Shift d (s) = offset_b - offset_a at which camera b's tracks, interpolated to camera
    a's exposure instants, agree best with one epipolar geometry; its standard error and
    the correspondences used. (NaN, NaN, n) with fewer than `min_points` correspondences.

    Parameters
    ----------
    xa : ndarray of shape (F, P, 2)
        Camera a's undistorted normalised image points; NaN = not seen.
    track_b : TrackInterpolator
        Camera b's undistorted normalised image points, (F, P, 2) per sample.

    The cost of a shift is the mean soft-L1 Sampson distance of the correspondences to
    their fitted fundamental matrix, scaled by the smallest median distance over the grid
    (the detections' noise); a grid of `step_s` over the search range, then a parabola
    through the best grid point. Synchronised cameras see every frame's correspondences on
    one epipolar geometry; an offset moves camera b's points along the board's motion, off
    it. Distortion left by approximate intrinsics bends the geometry the same at every shift.
    """
    near = np.isfinite(xa[..., 0]).sum(axis=1) >= 4
    frames = np.flatnonzero(near)
    if frames.size == 0:
        return np.nan, np.nan, 0
    grid = np.arange(-search_s, search_s + 0.5 * step_s, step_s)

    def errors(shifts):
        out = []
        for chunk in np.array_split(np.asarray(shifts, float), max(1, len(shifts) // 8)):
            q = track_b((times[frames][None] - chunk[:, None]).ravel()).value
            xb = q.reshape((len(chunk), frames.size) + xa.shape[1:]).reshape(len(chunk), -1, 2)
            xa_g = np.broadcast_to(xa[frames].reshape(1, -1, 2), xb.shape)
            out.append(_epipolar_errors(xa_g, xb))
        return np.concatenate(out)

    e = errors(grid)
    n = np.isfinite(e).sum(axis=1)
    if n.max(initial=0) < min_points:
        return np.nan, np.nan, int(n.max(initial=0))
    with np.errstate(invalid="ignore"):
        med = np.where(n >= min_points, np.nanmedian(np.where(n[:, None] > 0, e, 0.0), axis=1),
                       np.inf)
    sigma = max(float(med.min()), 1e-12) / 0.6745
    z2 = (e / sigma) ** 2
    m = np.isfinite(z2).sum(axis=1)
    costs = np.where(m >= min_points,
                     np.nansum(2.0 * (np.sqrt(1.0 + z2) - 1.0), axis=1) / np.maximum(m, 1), np.inf)
    g = int(np.argmin(costs))
    best = float(grid[g])
    if 0 < g < grid.size - 1 and np.all(np.isfinite(costs[g - 1: g + 2])):
        c0, c1, c2 = costs[g - 1: g + 2]
        if c0 - 2 * c1 + c2 > 0:
            best += 0.5 * (c0 - c2) / (c0 - 2 * c1 + c2) * step_s
    # standard error: curvature of the robust sum at the best shift, on the correspondences
    # it uses, scaled by its reduced value
    h = 0.5 * step_s
    e3 = errors([best - h, best, best + h])
    use = np.all(np.isfinite(e3), axis=0)
    r = np.sum(2.0 * (np.sqrt(1.0 + (e3[:, use] / sigma) ** 2) - 1.0), axis=1)
    curv = (r[0] - 2.0 * r[1] + r[2]) / h ** 2
    dof = max(int(use.sum()) - 8, 1)
    stderr = np.sqrt(2.0 * max(r[1] / dof, 1.0) / curv) if curv > 0 else np.inf
    return best, float(stderr), int(use.sum())


def _graph_offsets(n_cams, pairs):
    """Offsets (n_cams,) with offset_0 = 0 from pairwise differences [(a, b, d, se)] by weighted
    least squares, dropping the worst pair while it disagrees by over 4 standard errors;
    NaN for cameras not linked to camera 0. Returns offsets and their standard errors."""
    pairs = [p for p in pairs if np.isfinite(p[2]) and np.isfinite(p[3]) and p[3] > 0]
    off = np.full(n_cams, np.nan)
    se = np.full(n_cams, np.nan)
    off[0], se[0] = 0.0, 0.0
    while pairs:
        linked = {0}
        grown = True
        while grown:                                   # cameras reachable from camera 0
            grown = False
            for a, b, _, _ in pairs:
                if (a in linked) != (b in linked):
                    linked |= {a, b}
                    grown = True
        free = sorted(linked - {0})
        use = [p for p in pairs if p[0] in linked and p[1] in linked]
        if not free:
            return off, se
        col = {c: i for i, c in enumerate(free)}
        A = np.zeros((len(use), len(free)))
        y = np.array([p[2] for p in use])
        w = np.array([1.0 / p[3] for p in use])
        for i, (a, b, _, _) in enumerate(use):
            if b in col:
                A[i, col[b]] += 1.0
            if a in col:
                A[i, col[a]] -= 1.0
        x, *_ = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)
        z = np.abs(A @ x - y) * w
        if z.max() > 4.0 and len(use) > len(free):
            pairs.remove(use[int(np.argmax(z))])
            continue
        cov = np.linalg.pinv((A * w[:, None]).T @ (A * w[:, None]))
        off[free] = x
        se[free] = np.sqrt(np.diag(cov))
        return off, se
    return off, se


def _coarse_offsets(cameras, img, times, search_s):
    """Offsets and standard errors (n_cams,) from the pairs' epipolar consistency."""
    from calibration.interpolation import TrackInterpolator

    norm = [cam.undistort(img[c]) for c, cam in enumerate(cameras)]
    tracks = [TrackInterpolator(x, times) for x in norm]
    dt = float(np.median(np.diff(times)))
    pairs = []
    for a in range(len(cameras)):                       # loop over camera pairs
        for b in range(a + 1, len(cameras)):
            d, se, _ = _pair_shift(norm[a], tracks[b], times, search_s, 0.1 * dt)
            pairs.append((a, b, d, se))
    return _graph_offsets(len(cameras), pairs)


def _object_points(board) -> np.ndarray:
    obj = getattr(board, "object_points", board)
    return check_shape(obj, "(P, 3)", "board", hint="Give the board (CharucoBoard, Chessboard) or "
                       "its object points (n_points, 3), metres.")


def estimate_time_offsets(image_points, cameras, board, rate: float | None = None, *, times=None,
                          max_offset_s: float | None = None, refine: bool = True,
                          refine_intrinsics: bool = True, min_points: int = 4,
                          max_stderr_s: float | None = None) -> TimeOffsets:
    """Each camera's constant time offset against the first, from a moving board's footage.

    Parameters
    ----------
    image_points : array_like of shape (n_cams, n_frames, n_points, 2)
        Detected board points per camera and frame (as ``calibration.bundle.board_image_points``
        gives them), distorted pixels; NaN = not detected. Video frames only: a still (the
        floor board's view) has no offset.
    cameras : sequence of Camera, or CameraRig
        One per row of `image_points`, in order: their intrinsics are used (poses ignored).
    board : CharucoBoard, Chessboard or array_like of shape (n_points, 3)
        The board, or its points in the board frame (metres).
    rate : float, optional
        Frames per second (nominal frame k at ``k / rate``); or give `times`.
    times : array_like of shape (n_frames,), optional
        Nominal instant of each frame, seconds (a time-lapse, a recording in bursts).
    max_offset_s : float, optional
        Search range of the cross-correlation, seconds either side of zero (default
        :data:`SEARCH_FRAMES` frame intervals).
    refine : bool
        Refine the offsets jointly with the rig geometry (module notes, step 4); False gives
        the cross-correlation's offsets alone.
    refine_intrinsics : bool
        Refine the cameras' intrinsics in that adjustment too (under the prior of
        :func:`calibration.bundle.bundle_adjust`): intrinsics from a camera's own views are a
        little off, and the offsets would absorb some of it.
    min_points : int
        Fewest points of a view for its pose to be used.
    max_stderr_s : float, optional
        An offset with a larger standard error is not estimable (default
        :data:`MAX_STDERR_FRAMES` frame intervals).

    Returns
    -------
    TimeOffsets
        method "board"; ``correction_s`` is what :func:`resample_observations` corrects by.

    Raises
    ------
    SynchronisationError
        Bad inputs (shapes, cameras, times), or the first camera shares no moving board view
        with any other camera.
    """
    img = check_shape(image_points, "(C, F, P, 2)", "image_points",
                      hint="Give (n_cams, n_frames, n_points, 2) pixels with NaN for unseen points.")
    cameras = list(cameras)
    obj = _object_points(board)
    n_cams, n_frames = img.shape[:2]
    if len(cameras) != n_cams or img.shape[2] != obj.shape[0]:
        raise SynchronisationError(
            f"Expected one camera per row of `image_points` ({n_cams}) and one board point per "
            f"column ({obj.shape[0]}), got {len(cameras)} cameras and {img.shape[2]} points.")
    t = frame_times(n_frames, rate, times)
    dt = float(np.median(np.diff(t))) if n_frames > 1 else np.nan
    if n_frames < 3:
        raise SynchronisationError(f"Expected board footage of 3 or more frames to estimate time "
                                   f"offsets, got {n_frames}. A still image has no time offset.")
    img = np.where(np.all(np.isfinite(img), axis=-1, keepdims=True), img, np.nan)
    search = SEARCH_FRAMES * dt if max_offset_s is None else float(max_offset_s)
    limit = MAX_STDERR_FRAMES * dt if max_stderr_s is None else float(max_stderr_s)
    names = tuple(c.name for c in cameras)
    prediction = prediction_error(img, times=t)
    interpolable, track_notes = interpolation_notes(names, prediction, np.full(n_cams, np.nan))
    if not interpolable[1:].any():          # a time-lapse: no camera's tracks can be shifted
        none = np.r_[0.0, np.full(n_cams - 1, np.nan)]
        return TimeOffsets(names, none, none, np.eye(n_cams, dtype=bool)[0], "board", 1.0 / dt,
                           notes=tuple(track_notes), prediction_px=prediction)
    coarse, coarse_se = _coarse_offsets(cameras, img, t, search)
    coarse = np.where(interpolable, coarse, np.where(np.isfinite(coarse), 0.0, np.nan))
    n = np.zeros(n_cams, int)
    rms = rms0 = motion = along = np.full(n_cams, np.nan)
    offsets, stderr = coarse, coarse_se
    linked = np.isfinite(coarse)
    if refine:
        from calibration.offset_adjustment import OffsetAdjustmentError, adjust_offsets

        try:
            adj = adjust_offsets(img, cameras, obj, np.where(linked, coarse, 0.0), times=t,
                                 estimate=interpolable, refine_intrinsics=refine_intrinsics,
                                 min_points=min_points)
        except OffsetAdjustmentError as exc:
            raise SynchronisationError(f"Cannot synchronise the cameras: {exc}") from exc
        offsets, stderr, linked = adj.offsets_s, adj.stderr_s, np.isfinite(adj.offsets_s)
        rms, rms0, n, motion, along = (adj.rms_px, adj.rms_uncorrected_px, adj.n_observations,
                                       adj.motion_px, adj.along_motion)
    stderr = np.where(interpolable, stderr, np.inf)
    result = _finish(names, offsets, stderr, linked, limit, dt, rms, rms0, n, motion,
                     skip=~interpolable)
    track_notes = interpolation_notes(names, prediction, along)[1]
    return dataclasses.replace(result, notes=tuple(track_notes) + result.notes,
                               prediction_px=prediction, along_motion=along)


def _finish(names, offsets, stderr, linked, limit, dt, rms, rms0, n, motion,
            skip=None) -> TimeOffsets:
    """The result, with a note on every camera whose offset is not estimable (but those in
    `skip`, noted already)."""
    notes = []
    estimable = linked & np.isfinite(stderr) & (stderr <= limit)
    estimable[0] = True
    stderr = np.array(stderr, float)
    stderr[0] = 0.0
    for k in range(1, len(names)):
        if estimable[k] or (skip is not None and skip[k]):
            continue
        if not linked[k]:
            notes.append(f"camera {names[k]!r}: no time offset estimated; its board views overlap "
                         f"no moving board views of the cameras linked to {names[0]!r}. Film the "
                         "board moving where it and a neighbouring camera both see it")
        else:
            moved = (f"the board moved a median {motion[k]:.2f} px per frame in its "
                     f"{int(n[k])} shared corner positions" if n[k] else "")
            if not np.isfinite(stderr[k]):
                why = f"{moved}, no more than the detections' noise shows"
            else:
                why = (f"{1e3 * offsets[k]:+.2f} +/- {1e3 * stderr[k]:.2f} ms, over the "
                       f"{1e3 * limit:.2f} ms limit" + (f"; {moved}" if moved else ""))
            notes.append(f"camera {names[k]!r}: time offset not estimable: {why}. Move the board "
                         "more (it must move while two cameras see it), or give the offset")
    return TimeOffsets(names, offsets, stderr, estimable, "board", 1.0 / dt, motion, rms, rms0,
                       n, tuple(notes))
