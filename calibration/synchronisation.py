"""Sub-frame time offsets of unsynchronised cameras, from a calibration board's motion.

Camera c exposes its frame k at ``times[k] + offset_c``; the first camera is the reference
(``offset_0 = 0``). :func:`estimate_time_offsets` estimates every other camera's constant
offset, with its standard error, from board footage, and
:func:`calibration.interpolation.resample_observations` then brings each camera's 2D tracks to
the common instants before the rig is calibrated (and, with the same offsets, before trial
markers are triangulated).

Method
------
1. **Single-view poses.** Each view's board pose in its camera (PnP with the camera's
   intrinsics, :func:`calibration.bundle.single_view_poses`).
2. **Motion signals.** For each camera, the board's motion between consecutive frames in the
   board's own frame: the rotation vector of ``R_k^T R_(k+1)`` and ``R_k^T (p_(k+1) - p_k)``
   (p the board centroid), per second. Both are the same whatever the camera's pose (the
   camera's rotation and position cancel), so every camera sees the same signal, shifted in
   time by its offset.
3. **Sub-frame cross-correlation.** For every pair of cameras whose signals overlap, the shift
   that best maps one signal onto the other (a grid of a tenth of a frame over the search
   range, then a bounded scalar minimisation of the robust cost; the second signal is
   interpolated by :func:`calibration.interpolation.interpolate_samples`), each component
   weighed by the signals' noise (from their third differences). The pairwise shifts are
   combined by weighted least squares over the graph of pairs (offset_0 = 0), dropping pairs
   that disagree by more than four standard errors.
4. **Joint refinement** (a bundle adjustment whose observations are interpolated in time):
   the offsets are estimated together with the camera poses (intrinsics held) and the board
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

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from calibration.interpolation import (
    frame_times,
    interpolate_samples,
    resample_observations,
)
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "SynchronisationError",
    "TimeOffsets",
    "board_motion_signals",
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
#: Fewest overlapping motion samples for a pair of cameras to be cross-correlated.
MIN_OVERLAP = 6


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

    def __post_init__(self):
        n = len(self.cameras)
        set_ = object.__setattr__
        set_(self, "cameras", tuple(str(c) for c in self.cameras))
        for name, dtype in (("offsets_s", float), ("stderr_s", float), ("estimable", bool),
                            ("motion_px", float), ("rms_px", float),
                            ("rms_uncorrected_px", float), ("n_observations", int)):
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
        """The offsets to correct with (n_cams,), seconds: 0 where not estimable."""
        return np.where(self.estimable & np.isfinite(self.offsets_s), self.offsets_s, 0.0)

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
            lines.append(f"  {name}: {o}{flag}{rms}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)

    def as_dict(self) -> dict:
        """Plain values for JSON reports (seconds; NaN as None)."""
        def clean(a):
            return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, float)]
        return {"cameras": list(self.cameras), "offsets_s": clean(self.offsets_s),
                "stderr_s": clean(self.stderr_s), "estimable": self.estimable.tolist(),
                "method": self.method, "rate": self.rate, "motion_px": clean(self.motion_px),
                "rms_px": clean(self.rms_px), "rms_uncorrected_px": clean(self.rms_uncorrected_px),
                "n_observations": self.n_observations.tolist(),
                "desynchronised": list(self.desynchronised), "notes": list(self.notes)}


# ---------------------------------------------------------------------------- motion signals
def board_motion_signals(T_cam_board, times, *, centroid=None, max_gap_s: float | None = None):
    """The board's motion between consecutive frames, in its own frame: pose-invariant.

    Parameters
    ----------
    T_cam_board : array_like of shape (n_frames, 4, 4)
        The board's pose in one camera per frame; NaN where not posed.
    times : array_like of shape (n_frames,)
        Nominal frame instants, seconds.
    centroid : array_like of shape (3,), optional
        The board point whose velocity is taken (board frame, metres; default the origin).
    max_gap_s : float, optional
        Consecutive frames further apart than this are not differenced (default 1.5 median
        frame intervals).

    Returns
    -------
    signal : ndarray of shape (n_frames - 1, 6)
        Angular velocity (rad/s) and velocity of `centroid` (m/s), both in the board frame at
        the earlier frame, between frames j and j + 1; NaN where either is not posed.
    mid_times : ndarray of shape (n_frames - 1,)
        Nominal instants of the samples (midpoints of the frame pairs), seconds.
    """
    T = check_shape(T_cam_board, "(F, 4, 4)", "T_cam_board")
    t = check_shape(times, "(F,)", "times")
    if t.size != T.shape[0]:
        raise SynchronisationError(f"Expected one time per pose ({T.shape[0]}), got {t.size}.")
    c = np.zeros(3) if centroid is None else np.asarray(centroid, float)
    R, p = T[:, :3, :3], T[:, :3, 3] + T[:, :3, :3] @ c
    dt = np.diff(t)
    gap = 1.5 * np.median(dt) if max_gap_s is None else max_gap_s
    ok = np.isfinite(T[:-1, 0, 0]) & np.isfinite(T[1:, 0, 0]) & (dt <= gap)
    sig = np.full((t.size - 1, 6), np.nan)
    if ok.any():
        Ra, Rb = R[:-1][ok], R[1:][ok]
        rel = np.swapaxes(Ra, 1, 2) @ Rb
        sig[ok, :3] = Rotation.from_matrix(rel).as_rotvec() / dt[ok, None]
        sig[ok, 3:] = np.einsum("nji,nj->ni", Ra, p[1:][ok] - p[:-1][ok]) / dt[ok, None]
    return sig, 0.5 * (t[:-1] + t[1:])


def _signal_noise(sig: np.ndarray) -> np.ndarray:
    """Per-component noise (6,) of a motion signal: the robust spread of its third
    differences (white pose noise: a first difference's variance is 1/10 of its third's)."""
    d3 = np.diff(sig, n=2, axis=0)
    d3 = d3[np.all(np.isfinite(d3), axis=1)]
    if len(d3) < 3:
        return np.full(6, np.nan)
    return 1.4826 * np.median(np.abs(d3 - np.median(d3, axis=0)), axis=0) / np.sqrt(10.0)


def _pair_shift(sig_a, sig_b, mid, weight, search_s, step_s):
    """Shift d (s) with sig_b(tau) ~ sig_a(tau + d), its standard error and the overlap.

    Grid search over [-search_s, search_s], then a bounded scalar minimisation around the
    best grid point, of the mean soft-L1 cost of the weighted component differences."""
    grid = np.arange(-search_s, search_s + 0.5 * step_s, step_s)
    have_b = np.all(np.isfinite(sig_b), axis=1)
    if have_b.sum() < MIN_OVERLAP:
        return np.nan, np.nan, 0

    def residuals(shifts):
        q = (mid[have_b][None, :] + np.asarray(shifts)[:, None]).ravel()
        a = interpolate_samples(sig_a, mid, q).reshape(len(shifts), -1, 6)
        return (sig_b[have_b][None] - a) * weight

    def cost(shifts):
        z2 = np.sum(residuals(shifts) ** 2, axis=-1)
        n = np.isfinite(z2).sum(axis=1)
        c = np.nansum(2.0 * (np.sqrt(1.0 + z2) - 1.0), axis=1) / np.maximum(n, 1)
        return np.where(n >= MIN_OVERLAP, c, np.inf), n

    costs, _ = cost(grid)
    if not np.isfinite(costs).any():
        return np.nan, np.nan, 0
    g = int(np.argmin(costs))
    lo, hi = grid[max(g - 1, 0)], grid[min(g + 1, grid.size - 1)]
    best = minimize_scalar(lambda d: float(cost([d])[0][0]), bounds=(lo, hi), method="bounded",
                           options={"xatol": 1e-4 * step_s}).x
    # standard error from the curvature of the (non-robust) sum of squares on the samples the
    # best shift uses, scaled by its reduced chi-square
    h = 0.5 * step_s
    r = residuals([best - h, best, best + h])
    use = np.all(np.isfinite(r), axis=(0, 2))
    n_use = int(use.sum())
    if n_use < MIN_OVERLAP:
        return np.nan, np.nan, n_use
    q = np.sum(r[:, use] ** 2, axis=(1, 2))
    curv = (q[0] - 2.0 * q[1] + q[2]) / h ** 2
    s2 = q[1] / max(6 * n_use - 1, 1)
    stderr = np.sqrt(2.0 * s2 / curv) if curv > 0 else np.inf
    return float(best), float(stderr), n_use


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


def _coarse_offsets(cameras, img, obj, times, search_s, min_points):
    """Offsets and standard errors (n_cams,) from the cross-correlation of motion signals."""
    from calibration.bundle import single_view_poses

    n_cams = len(cameras)
    centroid = obj.mean(axis=0)
    sigs, noise = [], []
    mid = None
    for c, cam in enumerate(cameras):                  # one-off PnP per view
        T = single_view_poses(cam, img[c], obj, min_points=min_points)[0]
        s, mid = board_motion_signals(T, times, centroid=centroid)
        sigs.append(s)
        noise.append(_signal_noise(s))
    dt = float(np.median(np.diff(times)))
    pairs = []
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            var = noise[a] ** 2 + noise[b] ** 2
            if not np.all(np.isfinite(var) & (var > 0)):
                continue
            d, se, _ = _pair_shift(sigs[a], sigs[b], mid, 1.0 / np.sqrt(var), search_s, 0.1 * dt)
            pairs.append((a, b, d, se))
    return _graph_offsets(n_cams, pairs)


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
    coarse, coarse_se = _coarse_offsets(cameras, img, obj, t, search, min_points)
    n = np.zeros(n_cams, int)
    rms = rms0 = motion = np.full(n_cams, np.nan)
    offsets, stderr = coarse, coarse_se
    linked = np.isfinite(coarse)
    if refine:
        from calibration.offset_adjustment import OffsetAdjustmentError, adjust_offsets

        try:
            adj = adjust_offsets(img, cameras, obj, np.where(linked, coarse, 0.0), times=t,
                                 refine_intrinsics=refine_intrinsics, min_points=min_points)
        except OffsetAdjustmentError as exc:
            raise SynchronisationError(f"Cannot synchronise the cameras: {exc}") from exc
        offsets, stderr, linked = adj.offsets_s, adj.stderr_s, np.isfinite(adj.offsets_s)
        rms, rms0, n, motion = (adj.rms_px, adj.rms_uncorrected_px, adj.n_observations,
                                adj.motion_px)
    return _finish(names, offsets, stderr, linked, limit, dt, rms, rms0, n, motion)


def _finish(names, offsets, stderr, linked, limit, dt, rms, rms0, n, motion) -> TimeOffsets:
    """The result, with a note on every camera whose offset is not estimable."""
    notes = []
    estimable = linked & np.isfinite(stderr) & (stderr <= limit)
    estimable[0] = True
    stderr = np.array(stderr, float)
    stderr[0] = 0.0
    for k in range(1, len(names)):
        if estimable[k]:
            continue
        if not linked[k]:
            notes.append(f"camera {names[k]!r}: no time offset estimated; its board views overlap "
                         f"no moving board views of the cameras linked to {names[0]!r}. Film the "
                         "board moving where it and a neighbouring camera both see it")
        else:
            moved = f"{motion[k]:.2f} px" if np.isfinite(motion[k]) else "an unknown amount"
            notes.append(f"camera {names[k]!r}: time offset not estimable: "
                         f"{1e3 * offsets[k]:+.2f} +/- {1e3 * stderr[k]:.2f} ms, over the "
                         f"{1e3 * limit:.2f} ms limit; the board moved a median {moved} per frame "
                         f"in its {int(n[k])} shared points. Move the board more (it must move "
                         "while two cameras see it), or give the offset")
    return TimeOffsets(names, offsets, stderr, estimable, "board", 1.0 / dt, motion, rms, rms0,
                       n, tuple(notes))
