"""Bundle adjustment of unsynchronised board footage with each camera's time offset unknown.

Camera c exposes its frame k at ``times[k] + offset_c`` (``offset_0 = 0``: the first camera
is the reference). :func:`adjust_offsets` estimates the offsets together with the rig: each
camera's pose (the first camera's fixed: it is the rig frame), optionally its intrinsics, and
the board pose of every frame that two or more cameras see, by minimising the reprojection
error of each camera's corner tracks *interpolated to the frame's common instant*
(:class:`calibration.interpolation.ObservationResampler`).

Method
------
Levenberg-Marquardt with a Huber loss (iteratively reweighted), Triggs et al. 2000:

- Each camera's residuals are in units of its own noise, with the Huber loss beyond
  :data:`HUBER` standard deviations: a noisy camera weighs as little as its noise says, and
  the standard errors hold for cameras of unequal noise. The cameras' relative noise comes
  from their single-view board fits (:func:`calibration.bundle.detection_noise_px`), which
  the offsets do not affect; one common factor from the joint fit's median residual, twice
  as the fit settles.
- The residual of a corner is ``(project(camera, board pose, corner) - track(t_k - offset_c))
  / gain``, where ``gain`` is the interpolated track's noise relative to a detection's
  (:meth:`calibration.interpolation.TrackInterpolator.__call__`): a track interpolated between
  two detections averages their noise, and without this weight the cost would favour offsets
  half-way between frames. Its derivative with respect to the offset is the track's image
  velocity plus the change of the gain, both divided by the gain; without the latter term the
  iteration settles where the gain's slope balances the noise, off the minimum by up to ten
  standard errors at 0.2 px of noise.
- Cameras follow OpenCV's pinhole model with up to five distortion terms, projected with
  :func:`calibration.camera.polynomial_distortion`; their intrinsics (fx, fy, cx, cy, k1, k2,
  p1, p2, k3) are refined under the Gaussian prior of :func:`calibration.bundle.bundle_adjust`
  (``BundleSettings.intrinsic_sigma``, in the same units: the maximum a posteriori estimate). Other
  lens models are held fixed and projected by :meth:`Camera.project`.
- The board poses (6 per frame) are eliminated by the Schur complement and the camera
  parameters (rotation, translation, offset, intrinsics: 16 per camera) solved for; the board
  steps follow by back-substitution.
- Standard errors of the offsets: the inverse of the reduced normal matrix at the solution
  times the residual variance (the Gauss-Newton covariance).

Conventions (docs/conventions.md): seconds; pixels ``(x, y)`` = (column, row); NaN = not
seen; ``x_cam = R @ x_rig + t``, the rig frame is the first camera's.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.camera import Camera, polynomial_distortion
from calibration.interpolation import (
    ObservationResampler,
    frame_times,
    motion_snr,
    motion_statistics,
)
from kinematics.validation import MarkerlabError, check_shape

__all__ = ["OffsetAdjustment", "OffsetAdjustmentError", "adjust_offsets"]

#: Residuals beyond this many of their camera's standard deviations weigh linearly (Huber).
HUBER = 3.0
#: A camera's offset is observable only where its tracks' image motion carries this many
#: times the energy of the noise differentiating them adds (:func:`motion_snr`); below it the
#: standard error is infinite (a board held still). A fit to noise picks the instants where
#: the noise's slopes happen to fit, so its own curvature would not say so.
MIN_MOTION_SNR = 9.0
#: Parameters of a camera block: rotation (3), translation (3), offset (1), intrinsics (9).
N_CAM = 16
OFFSET = 6
INTRINSICS = slice(7, 16)


class OffsetAdjustmentError(MarkerlabError):
    """The footage cannot be adjusted (cameras that cannot be posed, bad inputs...)."""


@dataclass(frozen=True, eq=False)
class OffsetAdjustment:
    """Outcome of :func:`adjust_offsets`.

    Attributes
    ----------
    cameras : tuple of Camera
        The adjusted cameras in the rig frame (the first camera's), metres; a camera not in
        the adjustment keeps its initial intrinsics and an identity pose.
    offsets_s : ndarray of shape (n_cams,)
        Time offsets, seconds (the start value where not estimated).
    stderr_s : ndarray of shape (n_cams,)
        Standard errors of the estimated offsets, seconds; NaN where not estimated.
    rms_px : ndarray of shape (n_cams,)
        Reprojection RMS (2-D) of each camera's interpolated tracks, pixels; NaN if none.
    rms_uncorrected_px : ndarray of shape (n_cams,)
        The same from the adjustment with every offset 0 (NaN unless asked for).
    n_observations : ndarray of shape (n_cams,)
        Corner positions of each camera in the adjustment.
    motion_px : ndarray of shape (n_cams,)
        Median image motion of those corners, pixels per frame interval.
    T_rig_board : ndarray of shape (n_frames, 4, 4)
        The board's pose at each frame's common instant; NaN for frames not adjusted.
    along_motion : ndarray of shape (n_cams,)
        Share of each camera's residual variance along its tracks' image motion
        (:func:`calibration.interpolation.motion_statistics`: 0.5 for noise, near 1 for
        frames caught at irregular instants).
    """

    cameras: tuple
    offsets_s: np.ndarray
    stderr_s: np.ndarray
    rms_px: np.ndarray
    rms_uncorrected_px: np.ndarray
    n_observations: np.ndarray
    motion_px: np.ndarray
    T_rig_board: np.ndarray
    along_motion: np.ndarray


# ---------------------------------------------------------------------------- state
def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=-1).reshape(v.shape[:-1] + (3, 3))


@dataclass
class _State:
    """Camera rotations (C, 3, 3), translations (C, 3), offsets (C,) s and intrinsics (C, 9);
    board rotations (K, 3, 3) and centroid positions (K, 3) in the rig frame."""

    R_c: np.ndarray
    t_c: np.ndarray
    offsets: np.ndarray
    intr: np.ndarray
    R_k: np.ndarray
    p_k: np.ndarray

    def moved(self, d_cam: np.ndarray, d_board: np.ndarray) -> _State:
        """Left-multiplicative rotation updates; additive translations, offsets, intrinsics."""
        rot = Rotation.from_rotvec
        return _State(rot(d_cam[:, :3]).as_matrix() @ self.R_c, self.t_c + d_cam[:, 3:6],
                      self.offsets + d_cam[:, OFFSET], self.intr + d_cam[:, INTRINSICS],
                      rot(d_board[:, :3]).as_matrix() @ self.R_k, self.p_k + d_board[:, 3:])


def _intrinsics(camera: Camera) -> np.ndarray | None:
    """(fx, fy, cx, cy, k1, k2, p1, p2, k3), or None for a lens the adjustment cannot refine."""
    d = np.asarray(camera.distortion, float)
    if camera.model != "pinhole" or np.any(d[5:] != 0):
        return None
    dd = np.zeros(5)
    dd[: min(d.size, 5)] = d[:5]
    K = camera.matrix
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], dd[0], dd[1], dd[2], dd[3], dd[4]])


def _polynomial_projection(Xc, intr):
    """Pixels (..., 2) of camera-frame points (..., 3), d/dXc (..., 2, 3), d/d(intrinsics)
    (..., 2, 9), for OpenCV's 5-term model (intrinsics in :data:`calibration.bundle.INTRINSIC_NAMES`
    order)."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr
    z = np.where(Xc[..., 2] > 1e-9, Xc[..., 2], 1e-9)
    x, y = Xc[..., 0] / z, Xc[..., 1] / z
    xd, yd, _, j00, j01, j11 = polynomial_distortion(x, y, k1, k2, k3, p1, p2, jacobian=True)
    px = np.stack([fx * xd + cx, fy * yd + cy], axis=-1)
    Jxy = np.stack([np.stack([fx * j00, fx * j01], -1), np.stack([fy * j01, fy * j11], -1)], -2)
    iz = 1.0 / z
    dxy = np.zeros(Xc.shape[:-1] + (2, 3))
    dxy[..., 0, 0] = iz
    dxy[..., 1, 1] = iz
    dxy[..., 0, 2] = -x * iz
    dxy[..., 1, 2] = -y * iz
    r2 = x * x + y * y
    one, zero = np.ones_like(x), np.zeros_like(x)
    Ji = np.stack([
        np.stack([xd, zero, one, zero, fx * x * r2, fx * x * r2 ** 2, fx * 2 * x * y,
                  fx * (r2 + 2 * x * x), fx * x * r2 ** 3], -1),
        np.stack([zero, yd, zero, one, fy * y * r2, fy * y * r2 ** 2, fy * (r2 + 2 * y * y),
                  fy * 2 * x * y, fy * y * r2 ** 3], -1)], -2)
    return px, Jxy @ dxy, Ji


class _Problem:
    """Residuals and Jacobians of the adjustment, dense over (camera, frame, point)."""

    def __init__(self, cameras, img, obj, times, frames, active, prior_sigma):
        self.lens = [Camera(c.name, c.size, c.matrix, c.distortion, np.zeros(3), np.zeros(3),
                            model=c.model) for c in cameras]
        self.polynomial = np.array([_intrinsics(c) is not None for c in cameras])
        self.resample = ObservationResampler(img, times=times)
        self.centroid = obj.mean(axis=0)
        self.q = obj - self.centroid
        self.frames = frames
        self.active = active
        self.prior_sigma = prior_sigma                     # (C, 9) or None
        self.intr0 = None

    def evaluate(self, s: _State, jacobian: bool = False, whiten: bool = True):
        """Residuals (C, K, P, 2) px (NaN = no observation), divided by their interpolation's
        noise gain unless not `whiten`; with `jacobian` also the camera (C, K, P, 2, 16) and
        board (C, K, P, 2, 6) Jacobians and the image velocities (C, K, P, 2) px/s."""
        r = self.resample(s.offsets, velocity=jacobian, noise=True)
        f = self.frames
        obs = r.value[:, f]
        inv = 1.0 / r.gain[:, f][..., :1] if whiten else np.ones(obs.shape[:3] + (1,))
        vel = np.zeros(obs.shape)
        if jacobian:
            vel, gain_rate = np.nan_to_num(r.rate[:, f]), np.nan_to_num(r.gain_rate[:, f])
            self.rate_noise = np.nan_to_num(r.rate_gain[:, f][..., 0] * inv[..., 0])
            self.rate_gain = np.where(np.isfinite(obs[..., 0]), r.rate_gain[:, f][..., 0], np.nan)
            self.velocity = np.where(np.isfinite(obs), r.rate[:, f], np.nan)
        a = np.einsum("kij,pj->kpi", s.R_k, self.q)                      # (K, P, 3)
        X = a + s.p_k[:, None]
        res = np.full(obs.shape, np.nan)
        Jc = np.zeros(obs.shape + (N_CAM,)) if jacobian else None
        Jb = np.zeros(obs.shape + (6,)) if jacobian else None
        for c in np.flatnonzero(self.active):                           # loop over cameras
            RX = X @ s.R_c[c].T
            if self.polynomial[c]:
                px, Jp, Ji = _polynomial_projection(RX + s.t_c[c], s.intr[c])
            else:
                (px, Jp), Ji = self.lens[c].project(RX + s.t_c[c], return_jacobian=True), None
            res[c] = (px - obs[c]) * inv[c]
            if not jacobian:
                continue
            Jp = Jp * inv[c][..., None]
            Jc[c, ..., :3] = -Jp @ _skew(RX)
            Jc[c, ..., 3:6] = Jp
            # d/d(offset) of (projection - track) / gain: the track's velocity, and the gain's
            # change (interpolating nearer a detection makes the track noisier)
            Jc[c, ..., OFFSET] = (vel[c] + np.nan_to_num(res[c]) * gain_rate[c] * whiten) * inv[c]
            if Ji is not None:
                Jc[c, ..., INTRINSICS] = Ji * inv[c][..., None]
            M = Jp @ s.R_c[c]
            Jb[c, ..., :3] = -M @ _skew(a)
            Jb[c, ..., 3:] = M
        res[~self.active] = np.nan
        if jacobian:
            Jc, Jb = np.nan_to_num(Jc), np.nan_to_num(Jb)
        return (res, Jc, Jb, vel) if jacobian else res

    def prior(self, s: _State):
        """The intrinsics prior (in the cost's units: squared standard deviations): its cost
        and its (C, 16) gradient and diagonal Hessian."""
        g = np.zeros((len(self.lens), N_CAM))
        h = np.zeros((len(self.lens), N_CAM))
        if self.prior_sigma is None:
            return 0.0, g, h
        w = 1.0 / self.prior_sigma ** 2
        d = s.intr - self.intr0
        g[:, INTRINSICS], h[:, INTRINSICS] = w * d, w
        return float(np.sum(w * d * d)), g, h

    def normal_equations(self, res, Jc, Jb, w):
        """Blocks U (C, 16, 16), V (K, 6, 6), W (C, K, 16, 6) and gradients (C, 16), (K, 6)."""
        C, K, P = res.shape[:3]
        sw = np.sqrt(w)[..., None, None]
        A = (Jc * sw).reshape(C, K, 2 * P, N_CAM)                   # weighted Jacobians
        B = (Jb * sw).reshape(C, K, 2 * P, 6)
        r = (np.nan_to_num(res) * np.sqrt(w)[..., None]).reshape(C, K, 2 * P)
        At = np.swapaxes(A, -1, -2)
        W = At @ B                                                  # (C, K, 16, 6)
        U = np.swapaxes(A.reshape(C, K * 2 * P, N_CAM), 1, 2) @ A.reshape(C, K * 2 * P, N_CAM)
        Bk = np.swapaxes(B, 0, 1).reshape(K, C * 2 * P, 6)
        V = np.swapaxes(Bk, 1, 2) @ Bk
        gc = (At @ r[..., None])[..., 0].sum(axis=1)
        gb = (np.swapaxes(B, -1, -2) @ r[..., None])[..., 0].sum(axis=0)
        return U, V, W, gc, gb


# ---------------------------------------------------------------------------- solver
def _huber(res, sigma):
    """Weights (C, K, P) (0 where no observation) and cost of residuals (C, K, P, 2) pixels,
    for each camera's noise `sigma` (C,) px: the Huber loss of the residuals in standard
    deviations, beyond :data:`HUBER` of them linear. The weights include 1 / sigma**2."""
    e = np.sqrt(np.sum(res * res, axis=-1))
    ok = np.isfinite(e)
    z = np.where(ok, e, 0.0) / sigma[:, None, None]
    w = np.where(ok, np.where(z <= HUBER, 1.0, HUBER / np.maximum(z, 1e-300)), 0.0)
    cost = np.where(z <= HUBER, z * z, 2.0 * HUBER * z - HUBER * HUBER)
    return w / sigma[:, None, None] ** 2, float(np.sum(np.where(ok, cost, 0.0)))


def _reduced(U, V, W, gc, gb, free, lam):
    """Schur complement on the board poses: the step (C, 16), (K, 6) at damping `lam`, and
    the reduced normal matrix of the free camera parameters (in `free`'s order)."""
    def diag(A):
        return A * np.eye(A.shape[-1])

    Vd = V + lam * diag(V)
    Vd = Vd + (1e-12 * (np.trace(V, axis1=1, axis2=2) + 1e-6))[:, None, None] * np.eye(6)
    Vinv = np.linalg.inv(Vd)
    Y = np.einsum("ckab,kbd->ckad", W, Vinv)
    n_cams, n_k = W.shape[:2]
    flat = (N_CAM * n_cams, 6 * n_k)
    S = -(np.swapaxes(Y, 1, 2).reshape(flat) @ np.swapaxes(W, 1, 2).reshape(flat).T)
    for c in range(n_cams):                                         # loop over cameras
        S[N_CAM * c: N_CAM * (c + 1), N_CAM * c: N_CAM * (c + 1)] += U[c] + lam * diag(U[c])
    rhs = (-gc + np.einsum("ckad,kd->ca", Y, gb)).ravel()
    f = free.ravel()
    S_f = S[np.ix_(f, f)]
    d_cam = np.zeros(N_CAM * n_cams)
    if f.any():
        scale = np.sqrt(np.maximum(np.diag(S_f), 1e-300))
        try:
            step = np.linalg.solve(S_f / np.outer(scale, scale), rhs[f] / scale)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(S_f / np.outer(scale, scale), rhs[f] / scale, rcond=None)[0]
        d_cam[f] = step / scale
    d_cam = d_cam.reshape(n_cams, N_CAM)
    d_board = -np.einsum("kab,kb->ka", Vinv, gb + np.einsum("ckab,ca->kb", W, d_cam))
    return d_cam, d_board, S_f


def _levenberg_marquardt(problem: _Problem, s: _State, free, sigma, *, tol=1e-8, max_iter=50):
    """Minimise the Huber cost (plus the intrinsics prior) over the free camera parameters and
    every board pose, until an iteration lowers it by under `tol` of itself (iteratively
    reweighted: where many residuals lie beyond the Huber threshold convergence is linear, and a
    loose `tol` is what a starting or a comparison fit needs)."""
    res, Jc, Jb, _ = problem.evaluate(s, jacobian=True)
    lam = 1e-4
    for _ in range(max_iter):
        w, _ = _huber(res, sigma)
        U, V, W, gc, gb = problem.normal_equations(res, Jc, Jb, w)
        p0, pg, ph = problem.prior(s)
        U = U + ph[:, :, None] * np.eye(N_CAM)
        gc = gc + pg
        while True:
            d_cam, d_board, _ = _reduced(U, V, W, gc, gb, free, lam)
            trial = s.moved(d_cam, d_board)
            res_t = problem.evaluate(trial)
            common = (np.isfinite(res[..., 0]) & np.isfinite(res_t[..., 0]))[..., None]
            c0 = _huber(np.where(common, res, np.nan), sigma)[1] + p0
            c1 = _huber(np.where(common, res_t, np.nan), sigma)[1] + problem.prior(trial)[0]
            if c1 <= c0:
                break
            lam *= 4.0
            if lam > 1e12:
                return s
        s, lam = trial, max(lam / 10.0, 1e-12)
        res, Jc, Jb, _ = problem.evaluate(s, jacobian=True)
        if c0 - c1 <= tol * c0:
            break
    return s


def _noise(problem: _Problem, s: _State) -> np.ndarray:
    """Each camera's noise (C,), px per coordinate: its detections' noise relative to the
    others' (``problem.relative_noise``, from its single-view fits, which neither the other
    cameras nor the offsets affect) times one factor for all, from the median residual of the
    joint fit in those units (Rayleigh). Noise estimated from each camera's joint residuals
    alone is not identifiable on real footage: a camera weighed as less noisy pulls the
    boards to itself and its residuals shrink on (caliscope: cam_1 0.29 px, cam_0 0.89)."""
    res = problem.evaluate(s)
    rel = problem.relative_noise
    e = np.sqrt(np.sum(res * res, axis=-1)) / rel[:, None, None]
    e = e[np.isfinite(e)]
    k = float(np.median(e)) / 1.1774 if e.size else 1.0
    return np.maximum(k * rel, 1e-4)


# ---------------------------------------------------------------------------- entry point
def _start(cameras, img, obj, times, offsets, active, min_points):
    """Initial state from the pose graph of the footage resampled at `offsets`: camera poses
    and the board pose of every frame that two or more active cameras see."""
    from calibration.bundle import BundleError, detection_noise_px, initial_poses

    idx = np.flatnonzero(active)
    img_r = ObservationResampler(img, times=times)(offsets).value[idx]
    try:
        T_cam_rig, T_rig_board, _, pnp_rms = initial_poses([cameras[c] for c in idx], img_r, obj,
                                                           min_points=min_points)
    except BundleError as exc:
        raise OffsetAdjustmentError(f"Cannot pose the cameras: {exc}") from exc
    views = (np.isfinite(img_r[..., 0]).sum(axis=-1) >= min_points).sum(axis=0)
    frames = np.flatnonzero(np.isfinite(T_rig_board[:, 0, 0]) & (views >= 2))
    n_cams = len(cameras)
    R_c = np.tile(np.eye(3), (n_cams, 1, 1))
    t_c = np.zeros((n_cams, 3))
    R_c[idx], t_c[idx] = T_cam_rig[:, :3, :3], T_cam_rig[:, :3, 3]
    T = T_rig_board[frames]
    p_k = T[:, :3, 3] + T[:, :3, :3] @ obj.mean(axis=0)
    intr = np.stack([_intrinsics(c) if _intrinsics(c) is not None else np.zeros(9)
                     for c in cameras])
    # each camera's detection noise from its single-view fits, relative to the others'
    noise = np.ones(n_cams)
    for k, c in enumerate(idx):                                     # loop over cameras
        n_seen = np.isfinite(img_r[k, ..., 0]).sum(axis=-1)
        noise[c] = detection_noise_px(pnp_rms[k], n_seen)
    ok = np.isfinite(noise) & (noise > 0)
    noise = np.where(ok, noise, np.median(noise[ok]) if ok.any() else 1.0)
    state = _State(R_c, t_c, np.array(offsets, float), intr, T[:, :3, :3].copy(), p_k)
    return state, frames, noise / np.median(noise)


def _stderr(problem, s, free, sigma):
    """Standard errors (C,) of the free offsets (Gauss-Newton covariance at the solution) and
    the image velocities (C, K, P, 2) there."""
    res, Jc, Jb, vel = problem.evaluate(s, jacobian=True)
    w, _ = _huber(res, sigma)
    U, V, W, gc, gb = problem.normal_equations(res, Jc, Jb, w)
    U = U + problem.prior(s)[2][:, :, None] * np.eye(N_CAM)
    S_f = _reduced(U, V, W, gc, gb, free, 0.0)[2]
    n_res = 2 * int(np.isfinite(res[..., 0]).sum())
    n_par = 6 * len(problem.frames) + int(free.sum())
    r = np.nan_to_num(res) * np.sqrt(w)[..., None]
    sigma2 = float(np.sum(r * r)) / max(n_res - n_par, 1)
    cov = np.linalg.pinv(S_f)
    where = np.flatnonzero(free.ravel())
    stderr = np.full(len(problem.lens), np.nan)
    snr = motion_snr(problem.velocity, problem.rate_gain, sigma)
    for c in np.flatnonzero(free[:, OFFSET]):
        if not snr[c] >= MIN_MOTION_SNR:
            stderr[c] = np.inf          # the board's motion is within the noise: no offset
            continue
        k = int(np.flatnonzero(where == N_CAM * c + OFFSET)[0])
        # the offset's information (given the other parameters) comes from the tracks'
        # velocities, which carry the detections' noise, differentiated: without taking out
        # its share a still board would seem to tell the offset as well as a moving one
        info = 1.0 / cov[k, k] - 2.0 * sigma2 * sigma[c] ** 2 * float(
            np.sum(w[c] * problem.rate_noise[c] ** 2))
        stderr[c] = np.sqrt(sigma2 / info) if info > 0 else np.inf
    return stderr, vel


def adjust_offsets(image_points, cameras, object_points, offsets_s, rate: float | None = None, *,
                   times=None, estimate=None, refine_intrinsics: bool = True,
                   intrinsic_sigma=None, min_points: int = 4,
                   compare_uncorrected: bool = True) -> OffsetAdjustment:
    """Adjust a rig and its cameras' time offsets to unsynchronised board footage.

    Parameters
    ----------
    image_points : array_like of shape (n_cams, n_frames, n_points, 2)
        Detected board points per camera and frame, distorted pixels; NaN = not detected.
    cameras : sequence of Camera
        Initial intrinsics, one per row of `image_points` (poses ignored).
    object_points : array_like of shape (n_points, 3)
        The board's points in its own frame, metres.
    offsets_s : array_like of shape (n_cams,)
        Start offsets, seconds (the first camera's is held: it is the time reference).
    rate : float, optional
        Frames per second; or give `times`.
    times : array_like of shape (n_frames,), optional
        Nominal frame instants, seconds.
    estimate : array_like of bool, shape (n_cams,), optional
        Which cameras' offsets to estimate (default all but the first); the others are held
        at `offsets_s`. A camera that shares no view with the first camera's group takes no
        part (its row of the result is NaN).
    refine_intrinsics : bool
        Refine the intrinsics of pinhole cameras (up to 5 distortion terms) under a prior.
    intrinsic_sigma : array_like of shape (9,), optional
        The prior's standard deviations (default ``calibration.bundle.BundleSettings().intrinsic_sigma``;
        fx, fy relative).
    min_points : int
        Fewest points of a view for the pose graph.
    compare_uncorrected : bool
        Also adjust with every offset 0, for ``rms_uncorrected_px``.

    Returns
    -------
    OffsetAdjustment

    Raises
    ------
    OffsetAdjustmentError
        Bad shapes, or the pose graph cannot pose the cameras (named in the message).
    """
    img = check_shape(image_points, "(C, F, P, 2)", "image_points")
    obj = check_shape(object_points, "(P, 3)", "object_points")
    cameras = list(cameras)
    n_cams, n_frames = img.shape[:2]
    if len(cameras) != n_cams or img.shape[2] != obj.shape[0]:
        raise OffsetAdjustmentError(f"Expected {n_cams} cameras and {obj.shape[0]} board points, "
                                    f"got {len(cameras)} cameras and {img.shape[2]} points.")
    t = frame_times(n_frames, rate, times)
    img = np.where(np.all(np.isfinite(img), axis=-1, keepdims=True), img, np.nan)
    off = np.asarray(offsets_s, float).copy()
    est = np.ones(n_cams, bool) if estimate is None else np.asarray(estimate, bool).copy()
    est[0] = False
    views = np.isfinite(img[..., 0]).sum(axis=-1) >= min_points
    active = _linked(views)
    s, frames, relative_noise = _start(cameras, img, obj, t, off, active, min_points)
    sigma = None
    if refine_intrinsics:
        from calibration.bundle import BundleSettings

        sig = np.array(BundleSettings().intrinsic_sigma if intrinsic_sigma is None
                       else intrinsic_sigma, float)
        sigma = np.broadcast_to(sig, (n_cams, 9)).copy()
        sigma[:, :2] *= np.maximum(np.abs(s.intr[:, :2]), 1.0)
    problem = _Problem(cameras, img, obj, t, frames, active, sigma)
    problem.intr0 = s.intr.copy()
    problem.relative_noise = relative_noise
    free = np.zeros((n_cams, N_CAM), bool)
    free[active, :6] = True
    free[0, :6] = False
    geometry = free.copy()
    free[:, OFFSET] = est & active
    if refine_intrinsics:
        free[:, INTRINSICS] = (active & problem.polynomial)[:, None]
    # poses first; then everything, roughly, and again with the cameras' noise as the residuals
    # then show it (the first is that of misfits the offsets and intrinsics then explain)
    s = _levenberg_marquardt(problem, s, geometry, _noise(problem, s), tol=1e-5, max_iter=15)
    s = _levenberg_marquardt(problem, s, free, _noise(problem, s), tol=1e-4, max_iter=10)
    sigma = _noise(problem, s)
    s = _levenberg_marquardt(problem, s, free, sigma)
    return _result(problem, s, free, sigma, cameras, active, n_frames, compare_uncorrected,
                   float(np.median(np.diff(t))))


def _linked(views) -> np.ndarray:
    """Cameras (C,) linked to the first through views (C, F) shared with another camera."""
    shared = views.astype(int) @ views.T.astype(int) > 0
    np.fill_diagonal(shared, False)
    linked = np.zeros(len(views), bool)
    linked[0] = True
    while True:
        grown = linked | shared[linked].any(axis=0)
        if np.array_equal(grown, linked):
            return linked if shared[0].any() else np.eye(len(views), dtype=bool)[0]
        linked = grown


def _result(problem, s, free, sigma, cameras, active, n_frames, compare, dt) -> OffsetAdjustment:
    stderr, vel = _stderr(problem, s, free, sigma)
    rms, n_obs, motion, along = motion_statistics(problem.evaluate(s, whiten=False), vel, dt)
    rms0 = np.full(len(cameras), np.nan)
    if compare:
        zero = dataclasses.replace(s, offsets=np.zeros(len(cameras)))
        held = free.copy()
        held[:, OFFSET] = False
        zero = _levenberg_marquardt(problem, zero, held, sigma, tol=1e-5, max_iter=8)
        rms0 = motion_statistics(problem.evaluate(zero, whiten=False), vel, dt)[0]
    out = []
    for c, cam in enumerate(cameras):
        K, d = cam.matrix, cam.distortion
        if problem.polynomial[c] and active[c]:
            i = s.intr[c]
            K = np.array([[i[0], 0.0, i[2]], [0.0, i[1], i[3]], [0.0, 0.0, 1.0]])
            d = i[4:9]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = s.R_c[c], s.t_c[c]
        out.append(Camera.from_T_cam_lab(cam.name, cam.size, K, d, T, model=cam.model))
    T_rb = np.full((n_frames, 4, 4), np.nan)
    T_rb[problem.frames] = np.eye(4)
    T_rb[problem.frames, :3, :3] = s.R_k
    T_rb[problem.frames, :3, 3] = s.p_k - s.R_k @ problem.centroid
    offsets = np.where(active, s.offsets, np.nan)
    return OffsetAdjustment(tuple(out), offsets, np.where(active, stderr, np.nan),
                            np.where(active, rms, np.nan), np.where(active, rms0, np.nan),
                            np.where(active, n_obs, 0), np.where(active, motion, np.nan), T_rb,
                            np.where(active, along, np.nan))
