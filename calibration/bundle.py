"""Multi-camera calibration from board detections: pose graph and sparse bundle adjustment.

Works on detections only (no images): for every camera and frame, the image points of the
board corners that were found. Every stage is vectorised over views and points; the only
Python loops run over cameras, or over views in the one-off PnP initialisation.

Method
------
1. **Single-view poses.** Each view (camera, frame) with enough corners gets the board pose
   from ``cv2.solvePnP`` (IPPE for planar boards, Collins & Bartoli 2014), kept only if its
   reprojection RMS is below ``max_pnp_rms_px``.
2. **Relative camera poses.** For each camera pair, every frame both see gives one estimate of
   ``T_ci_cj = T_ci_board @ inv(T_cj_board)``; the rotations are averaged robustly (chordal L2
   mean, then the geodesic L1 median by Weiszfeld iterations in the tangent space; Hartley et
   al. 2013, "Rotation averaging"), the translations by their coordinate-wise median.
3. **Pose graph.** The maximum spanning tree over cameras, weighted by the number of shared
   views (Prim's algorithm), chains the pair poses from the first camera.
4. **Board poses.** Each frame's board pose in the rig frame from the single-view candidate
   that reprojects best into every camera seeing the frame (a mirrored planar PnP solution
   fits its own view and no other).
5. **Bundle adjustment** (Triggs et al. 2000) with ``scipy.optimize.least_squares``: method
   ``"trf"``, a robust loss (``soft_l1`` by default, scale in pixels), ``x_scale="jac"`` and a
   sparse ``jac_sparsity``, over the extrinsics of all cameras but the first, optionally their
   intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, k3 of OpenCV's model, Zhang 2000; with a weak
   Gaussian prior toward the initial values, weighed against the detections' noise, which is
   estimated from the fits themselves), every board pose (parametrised about the board's
   centroid) and, optionally, the two ends of a wand of known length per wand frame (a
   distance residual weighted against the pixel residuals). A view whose own single-view fit
   shows noisier corners than the detections' (seen at a slant, blurred) weighs less.
6. **Desynchronised views.** Unsynchronised webcams catch a moving board at slightly different
   instants: such a view fits well alone but not against the board pose the other cameras
   agree on. A frame is inconsistent when one of its views fits the adjusted board pose with
   an RMS above both ``desync_min_px`` and ``desync_ratio`` times its own single-view PnP RMS.
   With three or more views the culprit is the view whose removal leaves the others
   consistent (leave-one-out board fits, batched over frames); when none stands out, or with
   two views, all the frame's views go. The adjustment is repeated without them until no
   frame is inconsistent, and the views left out are reported. Optionally
   (``consistency_alpha``), each view is then tested against the board pose of its frame's
   other views alone, with a chi-square test of a noise model fitted to the views
   (:func:`inconsistent_views`), and the rig is calibrated again without the failures.

The first camera is the gauge: fixed at the origin of the rig frame (``T_cam0_rig = I``); the
board's known size fixes the scale.

Conventions (docs/conventions.md): pixels ``(x, y)`` = (column, row), origin at the centre of
the top-left pixel; ``x_cam = R @ x_rig + t``; ``T_A_B`` is the pose of frame B in frame A;
NaN marks an unseen point. Distances in metres.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.optimize import least_squares
from scipy.sparse.linalg import lsmr

from calibration.camera import Camera, polynomial_distortion
from kinematics.validation import MarkerlabError, check_shape

try:  # BLAS threads fight over a small machine during the many short sparse products of LSMR
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - optional
    threadpool_limits = None

__all__ = [
    "BundleError",
    "BundleResult",
    "WandObservations",
    "average_rotations",
    "board_image_points",
    "bundle_adjust",
    "detection_noise_px",
    "inconsistent_views",
    "initial_poses",
    "single_view_poses",
    "triangulate_linear",
]

#: Intrinsic parameters refined per camera, in order.
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
#: Prior standard deviations of the intrinsics in the adjustment (fx, fy relative).
DEFAULT_INTRINSIC_SIGMA = (0.01, 0.01, 5.0, 5.0, 0.02, 0.05, 0.002, 0.002, 0.1)


class BundleError(MarkerlabError):
    """The detections cannot calibrate the rig (a camera shares no view, too few points...)."""


# ---------------------------------------------------------------------------- small maths
def _rodrigues(r: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from rotation vectors (..., 3), vectorised."""
    theta2 = np.sum(r * r, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(r.shape[:-1] + (3, 3))
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) from rotation matrices (..., 3, 3) (via scipy)."""
    from scipy.spatial.transform import Rotation

    shape = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(shape + (3,))


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _invert(T: np.ndarray) -> np.ndarray:
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return _transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def _project_normalised(x, y, intr):
    """Apply OpenCV's 5-term distortion and the camera matrix; `intr` (..., 9) broadcasts."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = np.moveaxis(intr, -1, 0)
    xd, yd = polynomial_distortion(x, y, k1, k2, k3, p1, p2)[:2]
    return np.stack([fx * xd + cx, fy * yd + cy], axis=-1)


def average_rotations(R: np.ndarray, *, iterations: int = 20) -> np.ndarray:
    """Robust average of rotations: chordal L2 mean refined to the geodesic L1 median.

    Parameters
    ----------
    R : array_like of shape (N, 3, 3)
        Rotation matrices (finite, proper).
    iterations : int
        Weiszfeld iterations of the median in the tangent space.

    Returns
    -------
    ndarray of shape (3, 3)
        The chordal L2 mean (projection of the summed matrices onto SO(3) by SVD) followed by
        Weiszfeld iterations of the geodesic median (Hartley, Trumpf, Dai & Li 2013), which a
        minority of outliers (a mirrored planar PnP solution, say) does not pull away.
    """
    R = check_shape(R, "(N, 3, 3)", "R")
    if R.shape[0] == 0:
        raise BundleError("Expected at least one rotation to average, got none.")
    U, _, Vt = np.linalg.svd(R.sum(axis=0))
    M = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    for _ in range(iterations):
        v = _rotvec(np.swapaxes(M, -1, -2)[None] @ R)           # (N, 3) in the tangent at M
        d = np.linalg.norm(v, axis=-1)
        w = 1.0 / np.maximum(d, 1e-9)
        step = (w[:, None] * v).sum(axis=0) / w.sum()
        M = M @ _rodrigues(step)
        if np.linalg.norm(step) < 1e-12:
            break
    return M


# ---------------------------------------------------------------------------- inputs
def board_image_points(detections, n_points: int) -> np.ndarray:
    """Dense image points from per-frame board detections of one camera.

    Parameters
    ----------
    detections : iterable of BoardDetection or None
        One item per frame: an object with ``ids`` (K,) and ``image_points`` (K, 2) pixels, or
        None when the board was not found.
    n_points : int
        Number of board points (``len(board.object_points)``).

    Returns
    -------
    ndarray of shape (n_frames, n_points, 2)
        Pixels; NaN where a point was not detected.
    """
    rows = []
    for det in detections:
        row = np.full((n_points, 2), np.nan)
        if det is not None and len(det.ids):
            ids = np.asarray(det.ids, dtype=np.int64).reshape(-1)
            row[ids] = np.asarray(det.image_points, dtype=np.float64).reshape(-1, 2)
        rows.append(row)
    return np.array(rows).reshape(len(rows), n_points, 2)


def _intrinsics(camera: Camera) -> np.ndarray:
    if camera.model != "pinhole":
        raise BundleError(f"Camera {camera.name!r} uses the {camera.model} model; the bundle "
                          "adjustment handles OpenCV's pinhole model with up to 5 distortion "
                          "terms (k1, k2, p1, p2, k3). Calibrate it with the pinhole model.")
    d = np.zeros(5)
    n = min(camera.distortion.size, 5)
    d[:n] = camera.distortion[:n]
    if np.any(camera.distortion[5:] != 0):
        raise BundleError(f"Camera {camera.name!r} has {camera.distortion.size} distortion terms "
                          "with non-zero rational/prism/tilt terms; the bundle adjustment handles "
                          "k1, k2, p1, p2, k3 only. Re-calibrate with the 5-term model.")
    K = camera.matrix
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d])


def _camera_from(camera: Camera, intr: np.ndarray, T_cam_rig: np.ndarray) -> Camera:
    K = np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
    return dataclasses.replace(camera, matrix=K, distortion=np.array(intr[4:9]),
                               rotation=_rotvec(T_cam_rig[:3, :3]), translation=T_cam_rig[:3, 3])


# ---------------------------------------------------------------------------- initialisation
def single_view_poses(camera: Camera, image_points, object_points, *, min_points: int = 4):
    """Board pose in the camera for every frame, from that view alone (PnP).

    Parameters
    ----------
    camera : Camera
        Intrinsics used (its pose is ignored).
    image_points : array_like of shape (n_frames, n_points, 2)
        Pixels; NaN = point not detected.
    object_points : array_like of shape (n_points, 3)
        Board points in the board frame, metres.
    min_points : int
        Views with fewer detected points get no pose.

    Returns
    -------
    T_cam_board : ndarray of shape (n_frames, 4, 4)
        NaN for frames without a pose.
    rms_px : ndarray of shape (n_frames,)
        Reprojection RMS of each single-view fit, pixels; NaN without a pose.

    Notes
    -----
    Planar boards use ``cv2.SOLVEPNP_IPPE`` (both planar solutions are tried and the one with the
    smaller error kept), then Levenberg-Marquardt refinement (``cv2.solvePnPRefineLM``).
    """
    img = check_shape(image_points, "(F, P, 2)", "image_points")
    obj = check_shape(object_points, "(P, 3)", "object_points")
    n_frames = img.shape[0]
    planar = np.ptp(obj[:, 2]) < 1e-9
    K = np.asarray(camera.matrix)
    dist = np.asarray(camera.distortion)
    T = np.full((n_frames, 4, 4), np.nan)
    rms = np.full(n_frames, np.nan)
    seen = np.all(np.isfinite(img), axis=-1)
    counts = seen.sum(axis=1)
    for f in np.flatnonzero(counts >= max(min_points, 4)):    # one-off initialisation per view
        o = obj[seen[f]]
        p = img[f, seen[f]]
        flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_ITERATIVE
        try:
            n_sol, rvecs, tvecs, errs = cv2.solvePnPGeneric(o, p, K, dist, flags=flag)
        except cv2.error:
            continue
        if n_sol == 0:
            continue
        best = int(np.argmin(np.asarray(errs).ravel()))
        rvec, tvec = rvecs[best].copy(), tvecs[best].copy()
        rvec, tvec = cv2.solvePnPRefineLM(o, p, K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(o, rvec, tvec, K, dist)
        if tvec[2, 0] <= 0:
            continue
        rms[f] = np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=-1)))
        T[f] = _transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return T, rms


def detection_noise_px(pnp_rms_px, n_points) -> float:
    """Standard deviation of the detections' pixel noise from single-view PnP fits.

    Parameters
    ----------
    pnp_rms_px : array_like of shape (...)
        Reprojection RMS (2-D error) of single-view fits, pixels; NaN = view not posed.
    n_points : array_like of shape (...)
        Points of each view.

    Returns
    -------
    float
        Per-coordinate standard deviation, pixels, pooled over the views with 6 or more
        points: ``sqrt(sum(n rms^2) / sum(2 n - 6))`` (a pose fit to n points absorbs 6 of
        the 2 n coordinates' degrees of freedom), leaving out views whose own estimate is
        over three times the median (a board blurred by motion). NaN when no view qualifies.
    """
    rms = np.asarray(pnp_rms_px, dtype=np.float64)
    n = np.asarray(n_points, dtype=np.float64)
    ok = np.isfinite(rms) & (n >= 6)
    if not ok.any():
        return float("nan")
    rms, n = rms[ok], n[ok]
    each = rms * np.sqrt(n / (2.0 * n - 6.0))
    keep = each <= 3.0 * np.median(each)
    return float(np.sqrt(np.sum(n[keep] * rms[keep] ** 2) / np.sum(2.0 * n[keep] - 6.0)))


def _pair_pose(T_i_b: np.ndarray, T_j_b: np.ndarray) -> np.ndarray:
    """Robust T_ci_cj from per-frame board poses (F, 4, 4) seen by both cameras."""
    T_ij = T_i_b @ _invert(T_j_b)
    R = average_rotations(T_ij[:, :3, :3])
    t = np.median(T_ij[:, :3, 3], axis=0)
    return _transform(R, t)


def initial_poses(cameras, image_points, object_points, *, min_points: int = 4,
                  max_pnp_rms_px: float = 3.0):
    """Initial camera and board poses from the pose graph of single-view PnP solutions.

    Parameters
    ----------
    cameras : sequence of Camera
        Initial intrinsics, one per camera, in the order of `image_points`.
    image_points : array_like of shape (n_cams, n_frames, n_points, 2)
        Board points per camera and frame, pixels; NaN = unseen.
    object_points : array_like of shape (n_points, 3)
        Board points in the board frame, metres.
    min_points : int
        Fewest detected points for a view to be used.
    max_pnp_rms_px : float
        Views whose single-view PnP RMS exceeds this (pixels) are left out.

    Returns
    -------
    T_cam_rig : ndarray of shape (n_cams, 4, 4)
        Camera poses; the rig frame is the first camera's frame.
    T_rig_board : ndarray of shape (n_frames, 4, 4)
        Board pose per frame; NaN for frames no camera could pose.
    T_cam_board : ndarray of shape (n_cams, n_frames, 4, 4)
        Single-view PnP poses; NaN where not posed.
    pnp_rms_px : ndarray of shape (n_cams, n_frames)
        Single-view PnP RMS, pixels; NaN where not posed.

    Raises
    ------
    BundleError
        A camera shares no posed view with any other camera, or the cameras fall into groups
        that share no view; the message names them.
    """
    img = check_shape(image_points, "(C, F, P, 2)", "image_points")
    obj = check_shape(object_points, "(P, 3)", "object_points")
    n_cams, n_frames = img.shape[:2]
    if len(cameras) != n_cams:
        raise BundleError(f"Expected one camera per row of `image_points` ({n_cams}), "
                          f"got {len(cameras)} cameras.")
    T_cb = np.full((n_cams, n_frames, 4, 4), np.nan)
    rms = np.full((n_cams, n_frames), np.nan)
    for c, cam in enumerate(cameras):
        T_cb[c], rms[c] = single_view_poses(cam, img[c], obj, min_points=min_points)
    ok = np.isfinite(rms) & (rms <= max_pnp_rms_px)
    names = [cam.name for cam in cameras]
    for c in range(n_cams):
        if not ok[c].any():
            raise BundleError(
                f"Camera {names[c]!r} has no usable board view (none with {min_points}+ corners and "
                f"a PnP error under {max_pnp_rms_px} px). Check that it films the board, that the "
                "board definition (squares, dictionary, inverted) matches the print, and its "
                "intrinsics.")
    shared = ok.astype(np.int64) @ ok.T.astype(np.int64)
    np.fill_diagonal(shared, 0)
    for c in range(n_cams):
        if n_cams > 1 and shared[c].max() == 0:
            raise BundleError(
                f"Camera {names[c]!r} shares no board view with any other camera (it sees the board "
                f"in {int(ok[c].sum())} frames, but never while another camera does). Move the board "
                "where it and a neighbouring camera both see it, or leave the camera out.")
    # maximum spanning tree (Prim) from the first camera, by number of shared views
    T_cam_rig = np.full((n_cams, 4, 4), np.nan)
    T_cam_rig[0] = np.eye(4)
    in_tree = {0}
    while len(in_tree) < n_cams:
        best = None
        for p in in_tree:
            for c in range(n_cams):
                if c not in in_tree and shared[p, c] > 0 and (best is None or shared[p, c] > best[0]):
                    best = (shared[p, c], p, c)
        if best is None:
            missing = [names[c] for c in range(n_cams) if c not in in_tree]
            raise BundleError(
                f"Cameras {missing} share no board view with camera {names[0]!r} or any camera "
                "linked to it; the rig splits into unconnected groups. Record board views that "
                "both groups see.")
        _, p, c = best
        both = ok[p] & ok[c]
        T_c_p = _pair_pose(T_cb[c, both], T_cb[p, both])
        T_cam_rig[c] = T_c_p @ T_cam_rig[p]
        in_tree.add(c)
    # board poses: per frame, the single-view candidate that reprojects best into every camera
    # that sees the frame (a mirrored planar PnP solution fits its own view but no other)
    intr = np.stack([_intrinsics(c) for c in cameras])
    cand = _invert(T_cam_rig)[:, None] @ np.where(ok[..., None, None], T_cb, np.nan)   # (C, F, 4, 4)
    seen = np.all(np.isfinite(img), axis=-1) & ok[..., None]                          # (C, F, P)
    X_rig = np.einsum("cfij,pj->cfpi", cand[..., :3, :3], obj) + cand[:, :, None, :3, 3]
    err = np.zeros((n_cams, n_frames))                   # candidate camera x frame
    for k in range(n_cams):                              # loop over cameras only
        Xk = np.einsum("ij,cfpj->cfpi", T_cam_rig[k, :3, :3], X_rig) + T_cam_rig[k, :3, 3]
        z = np.where(Xk[..., 2] > 1e-6, Xk[..., 2], np.nan)
        px = _project_normalised(Xk[..., 0] / z, Xk[..., 1] / z, intr[k])
        d2 = np.sum((px - img[k][None]) ** 2, axis=-1)
        d2 = np.where(seen[k][None], np.nan_to_num(d2, nan=1e12), 0.0)
        err += np.minimum(d2, 1e12).sum(axis=-1)
    err = np.where(ok, err, np.inf)
    pick = np.argmin(err, axis=0)
    T_rig_board = cand[pick, np.arange(n_frames)]
    T_rig_board[~ok.any(axis=0)] = np.nan
    return T_cam_rig, T_rig_board, T_cb, np.where(ok, rms, np.nan)


# ---------------------------------------------------------------------------- wand
@dataclass(frozen=True)
class WandObservations:
    """A wand of known length waved through the volume.

    Parameters
    ----------
    image_points : array_like of shape (n_cams, n_frames, 2, 2)
        Pixels of the wand's two ends (axis 2: end A, end B) per camera and frame, in the
        cameras' order; NaN = end not seen.
    length : float
        Distance between the two ends, metres.
    """

    image_points: np.ndarray
    length: float

    def __post_init__(self):
        pts = check_shape(self.image_points, "(C, F, 2, 2)", "image_points",
                          hint="Give (n_cams, n_frames, 2 ends, 2 pixel coordinates), NaN = unseen.")
        pts = pts.copy()
        pts.setflags(write=False)
        object.__setattr__(self, "image_points", pts)
        if not (np.isfinite(self.length) and self.length > 0):
            raise BundleError(f"Expected the wand `length` to be a positive distance in metres, "
                              f"got {self.length!r}.")


def triangulate_linear(cameras, image_points) -> np.ndarray:
    """Linear (DLT) triangulation from undistorted rays, vectorised over points.

    Parameters
    ----------
    cameras : sequence of Camera
        Calibrated cameras, in the order of `image_points`.
    image_points : array_like of shape (n_cams, ..., 2)
        Pixels; NaN = unseen.

    Returns
    -------
    ndarray of shape (..., 3)
        Points in the cameras' common frame, metres; NaN where fewer than two cameras see the
        point (Hartley & Zisserman 2004, section 12.2, on normalised coordinates).
    """
    img = check_shape(image_points, "(..., 2)", "image_points")
    if img.ndim < 2 or img.shape[0] != len(cameras):
        raise BundleError(f"Expected `image_points` of shape (n_cams, ..., 2) with n_cams = "
                          f"{len(cameras)}, got {img.shape}.")
    shape = img.shape[1:-1]
    flat = img.reshape(len(cameras), -1, 2)
    A = np.zeros((flat.shape[1], 2 * len(cameras), 4))
    seen = np.zeros((len(cameras), flat.shape[1]), bool)
    for c, cam in enumerate(cameras):
        xy = cam.undistort(flat[c])
        s = np.all(np.isfinite(xy), axis=-1)
        seen[c] = s
        P = cam.T_cam_lab[:3]
        xy0 = np.where(s[:, None], xy, 0.0)
        rows_x = xy0[:, :1] * P[2] - P[0]
        rows_y = xy0[:, 1:] * P[2] - P[1]
        A[:, 2 * c] = np.where(s[:, None], rows_x, 0.0)
        A[:, 2 * c + 1] = np.where(s[:, None], rows_y, 0.0)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1]
    with np.errstate(invalid="ignore", divide="ignore"):
        p = X[:, :3] / X[:, 3:]
    p[seen.sum(axis=0) < 2] = np.nan
    return p.reshape(shape + (3,))


# ---------------------------------------------------------------------------- adjustment
@dataclass(frozen=True)
class BundleResult:
    """Outcome of :func:`bundle_adjust`.

    Attributes
    ----------
    cameras : tuple of Camera
        Refined cameras posed in the rig frame (the first camera's frame).
    T_rig_board : ndarray of shape (n_frames, 4, 4)
        Adjusted board pose per frame; NaN for frames not used.
    view_rms_px : ndarray of shape (n_cams, n_frames)
        Reprojection RMS of each view against the adjusted board pose, pixels; NaN where the
        view was not used (including left-out desynchronised views).
    pnp_rms_px : ndarray of shape (n_cams, n_frames)
        Single-view PnP RMS with the final intrinsics, pixels; NaN where not posed.
    rms_px : ndarray of shape (n_cams,)
        Reprojection RMS per camera over the views used, pixels.
    views_used : ndarray of shape (n_cams,)
        Number of views per camera in the final adjustment.
    desynchronised : tuple of (camera name, frame index)
        Views left out as inconsistent across cameras.
    wand_lengths : ndarray of shape (n_wand_frames,) or None
        Wand length per wand frame triangulated with the final cameras, metres; NaN where an
        end is seen by fewer than two cameras.
    n_iterations : int
        Total residual evaluations over all rounds of the adjustment.
    seconds : float
        Wall time of the adjustment.
    noise_px : float
        Per-coordinate standard deviation of the detection noise the intrinsics prior was
        weighed against, pixels (given, or estimated by :func:`detection_noise_px`).
    """

    cameras: tuple
    T_rig_board: np.ndarray
    view_rms_px: np.ndarray
    pnp_rms_px: np.ndarray
    rms_px: np.ndarray
    views_used: np.ndarray
    desynchronised: tuple
    wand_lengths: np.ndarray | None
    n_iterations: int
    seconds: float
    noise_px: float = float("nan")


class _Problem:
    """Parameter packing, vectorised residuals and the Jacobian sparsity of one adjustment."""

    def __init__(self, img, obj, use, n_cams, refine_intrinsics, fixed, wand, wand_weight,
                 prior=None, view_weight=None):
        self.prior = prior if refine_intrinsics else None      # (intr0 (C, 9), sigma (C, 9))
        self.obj = obj
        self.n_cams = n_cams
        self.refine_intrinsics = refine_intrinsics
        self.frames = np.flatnonzero(use.any(axis=0))                 # frames with a board pose
        frame_slot = np.full(use.shape[1], -1)
        frame_slot[self.frames] = np.arange(self.frames.size)
        c, f, p = np.nonzero(use[:, :, None] & np.all(np.isfinite(img), axis=-1))
        self.obs_cam, self.obs_board, self.obs_point = c, frame_slot[f], p
        self.obs_frame = f
        self.observed = img[c, f, p]
        # each view's residuals weighed by its precision relative to the detections' (1 for
        # most; less for a view whose own fit shows noisier corners)
        self.obs_weight = (np.ones(c.size) if view_weight is None
                           else np.asarray(view_weight, dtype=np.float64)[c, f])
        self.free_cams = np.array([k for k in range(n_cams) if k not in fixed], dtype=np.int64)
        self.cam_slot = np.full(n_cams, -1)
        self.cam_slot[self.free_cams] = np.arange(self.free_cams.size)
        n_intr = 9 if refine_intrinsics else 0
        self.o_ext = 0
        self.o_intr = 6 * self.free_cams.size
        self.o_board = self.o_intr + n_intr * n_cams
        self.o_wand = self.o_board + 6 * self.frames.size
        self.wand = wand
        self.wand_weight = wand_weight
        if wand is not None:
            wc, wf, we = np.nonzero(np.all(np.isfinite(wand["pixels"]), axis=-1))
            self.w_cam, self.w_frame, self.w_end = wc, wf, we
            self.w_observed = wand["pixels"][wc, wf, we]
            self.n_wand = wand["pixels"].shape[1]
        else:
            self.n_wand = 0
        self.n_params = self.o_wand + 6 * self.n_wand

    def pack(self, ext, intr, boards, wand_pts):
        parts = [ext[self.free_cams].ravel()]
        if self.refine_intrinsics:
            parts.append(intr.ravel())
        parts.append(boards[self.frames].ravel())
        if self.n_wand:
            parts.append(wand_pts.ravel())
        return np.concatenate(parts)

    def unpack(self, x, ext0, intr0):
        ext = ext0.copy()
        ext[self.free_cams] = x[: self.o_intr].reshape(-1, 6)
        intr = x[self.o_intr: self.o_board].reshape(self.n_cams, 9) if self.refine_intrinsics else intr0
        boards = x[self.o_board: self.o_wand].reshape(-1, 6)
        wand_pts = x[self.o_wand:].reshape(self.n_wand, 2, 3) if self.n_wand else None
        return ext, intr, boards, wand_pts

    def board_residuals(self, ext, intr, boards):
        Rc = _rodrigues(ext[:, :3])
        Rb = _rodrigues(boards[:, :3])
        X = np.einsum("nij,nj->ni", Rb[self.obs_board], self.obj[self.obs_point]) + boards[self.obs_board, 3:]
        Xc = np.einsum("nij,nj->ni", Rc[self.obs_cam], X) + ext[self.obs_cam, 3:]
        return self._pixels(Xc, intr[self.obs_cam]) - self.observed

    @staticmethod
    def _pixels(Xc, intr):
        z = Xc[:, 2]
        z = np.where(z > 1e-9, z, 1e-9)       # keeps the residual finite if a step overshoots
        return _project_normalised(Xc[:, 0] / z, Xc[:, 1] / z, intr)

    def residuals(self, x, ext0, intr0):
        ext, intr, boards, wand_pts = self.unpack(x, ext0, intr0)
        r = [(self.board_residuals(ext, intr, boards) * self.obs_weight[:, None]).ravel()]
        if self.prior is not None:
            r.append(((intr - self.prior[0]) / self.prior[1]).ravel())
        if self.n_wand:
            Rc = _rodrigues(ext[:, :3])
            X = wand_pts[self.w_frame, self.w_end]
            Xc = np.einsum("nij,nj->ni", Rc[self.w_cam], X) + ext[self.w_cam, 3:]
            r.append((self._pixels(Xc, intr[self.w_cam]) - self.w_observed).ravel())
            d = np.linalg.norm(wand_pts[:, 0] - wand_pts[:, 1], axis=-1)
            r.append(self.wand_weight * (d - self.wand["length"]))
        return np.concatenate(r)

    def sparsity(self):
        rows, cols = [], []

        def block(res_rows, col_start, width):
            # res_rows: (n,) first residual row of each 2-row observation
            rr = (res_rows[:, None, None] + np.arange(2)[None, :, None]) + 0 * np.arange(width)[None, None, :]
            cc = col_start[:, None, None] + np.arange(width)[None, None, :] + 0 * rr
            rows.append(rr.ravel())
            cols.append(cc.ravel())

        n_obs = self.obs_cam.size
        r0 = 2 * np.arange(n_obs)
        free = self.cam_slot[self.obs_cam] >= 0
        block(r0[free], self.o_ext + 6 * self.cam_slot[self.obs_cam[free]], 6)
        if self.refine_intrinsics:
            block(r0, self.o_intr + 9 * self.obs_cam, 9)
        block(r0, self.o_board + 6 * self.obs_board, 6)
        n_rows = 2 * n_obs
        if self.n_wand:
            w0 = n_rows + 2 * np.arange(self.w_cam.size)
            free = self.cam_slot[self.w_cam] >= 0
            block(w0[free], self.o_ext + 6 * self.cam_slot[self.w_cam[free]], 6)
            if self.refine_intrinsics:
                block(w0, self.o_intr + 9 * self.w_cam, 9)
            block(w0, self.o_wand + 6 * self.w_frame + 3 * self.w_end, 3)
            n_rows += 2 * self.w_cam.size
            d0 = n_rows + np.arange(self.n_wand)
            rows.append(np.repeat(d0, 6))
            cols.append((self.o_wand + 6 * np.arange(self.n_wand)[:, None] + np.arange(6)).ravel())
            n_rows += self.n_wand
        if self.prior is not None:
            # the prior rows come right after the board rows in `residuals`: shift the others
            n_prior = 9 * self.n_cams
            board_rows = 2 * n_obs
            rows = [np.where(rr >= board_rows, rr + n_prior, rr) for rr in rows]
            rows.append(board_rows + np.arange(n_prior))
            cols.append(self.o_intr + np.arange(n_prior))
            n_rows += n_prior
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        return scipy.sparse.csr_matrix((np.ones(r.size, dtype=np.int8), (r, c)),
                                       shape=(n_rows, self.n_params))


def _effective_noise_px(problem, ext, intr, boards, wand_pts, white_px: float,
                        loss: str = "linear", loss_scale_px: float = 1.0) -> float:
    """Noise scale (pixels) to weigh the intrinsics prior against, from the residuals.

    The detections' white noise ``white_px`` (what the single-view fits show) plus error
    shared by all the points of a view, which the single-view fits absorb: a desynchronised
    camera, rolling shutter, a board caught moving. A shared error is one error per view, not
    one per point, so its per-coordinate variance ``s**2`` counts ``n`` times (n = mean points
    per view): the returned scale is ``sqrt(white**2 + n * s**2)``.

    ``s**2`` is measured from the views' mean residual vectors (view-level offsets) on the
    linearised adjustment. The residuals are ``r = (I - H) e``, H the (robust-loss weighted)
    hat matrix of the adjustment's Jacobian, prior rows included, and the errors
    ``e = A s + w``: A spreads an offset ``s_v`` over the points of view v, w is independent
    noise of the view's own scatter about its mean (per coordinate, at least the detections'
    noise). The views' mean residuals ``m = M r`` (M averages per view) then have the
    covariance ``C + s**2 G G^T`` with ``G = M (I - H) A`` and
    ``C = M (I - H) D (I - H)^T M^T``, D = diag of the independent variances. The board
    poses and cameras absorb most offsets (a frame of two views keeps about one of its four
    offset coordinates, the one across the epipolar lines); G says what is left. ``s**2``
    is the root of the Gaussian likelihood's score with the coordinates taken as independent,
    ``sum g (m**2 - c - s**2 g) / (c + s**2 g)**2 = 0`` (c, g: diagonals of C and G G^T),
    found by fixed-point iteration from 0, and 0 when the views' offsets are no larger than
    their own noise predicts. So a view with large but independent residuals (corners seen
    at a slant) adds nothing, and weighs little, while a desynchronised view (the whole board
    displaced) adds its displacement.
    """
    from scipy.optimize._numdiff import approx_derivative

    n_obs = problem.obs_cam.size
    if n_obs == 0:
        return float("nan")
    x = problem.pack(ext, intr, boards, wand_pts)
    J = approx_derivative(problem.residuals, x, sparsity=problem.sparsity(),
                          args=(ext, intr)).tocsr()
    # the robust loss weighs each residual as iteratively reweighted least squares does
    weight = _loss_weight(problem.residuals(x, ext, intr), loss, loss_scale_px)
    Jb = J[: 2 * n_obs]                                # board rows: observation-major, (x, y)
    WJ = scipy.sparse.diags(weight[: 2 * n_obs]) @ Jb
    res = (problem.board_residuals(ext, intr, boards[problem.frames])
           * problem.obs_weight[:, None]).ravel()
    key = problem.obs_cam * (int(problem.obs_frame.max()) + 1) + problem.obs_frame
    _, view, n = np.unique(key, return_inverse=True, return_counts=True)
    n_views = n.size
    cols = 2 * np.repeat(view, 2) + np.tile([0, 1], n_obs)          # (view, coordinate)
    A = scipy.sparse.csr_matrix((np.ones(2 * n_obs), (np.arange(2 * n_obs), cols)),
                                shape=(2 * n_obs, 2 * n_views))
    inv_n = 1.0 / np.repeat(n, 2)
    mean = (A.T @ res) * inv_n
    dev = res - A @ mean
    scatter = np.bincount(view, (dev * dev).reshape(-1, 2).sum(axis=-1))
    var_v = scatter / (2.0 * np.maximum(n - 1, 1))
    var_rows = np.maximum(np.repeat(var_v[view], 2), white_px ** 2)
    MJ = (scipy.sparse.diags(inv_n) @ (A.T @ Jb)).toarray()          # (2V, params)
    N = (J.T @ scipy.sparse.diags(weight) @ J).toarray()
    N[np.diag_indices_from(N)] += 1e-12 * np.trace(N) / N.shape[0]
    try:
        Y = scipy.linalg.solve(N, MJ.T, assume_a="pos").T            # M J N^-1
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
        Y = np.linalg.lstsq(N, MJ.T, rcond=None)[0].T
    G = np.eye(2 * n_views) - Y @ (WJ.T @ A).toarray()
    g = np.sum(G * G, axis=1)
    # diag(C) = diag(M D M^T) - 2 diag(Y J^T W D M^T) + diag(Y J^T W D W J Y^T)
    D = scipy.sparse.diags(var_rows)
    JWDM = (WJ.T @ D @ A).toarray() * inv_n                          # (params, 2V)
    c = ((A.T @ var_rows) * inv_n ** 2 - 2.0 * np.sum(Y * JWDM.T, axis=1)
         + np.sum((Y @ (WJ.T @ D @ WJ).toarray()) * Y, axis=1))
    m2 = mean * mean
    shared_var = 0.0
    for _ in range(_NOISE_ITERATIONS):
        w = g / (c + shared_var * g) ** 2
        info = float(np.sum(w * g))
        if not info > 0:
            break
        new = max(float(np.sum(w * (m2 - c))) / info, 0.0)
        done = abs(new - shared_var) <= 1e-4 * new
        shared_var = new
        if done:
            break
    return float(np.sqrt(white_px ** 2 + n_obs / n_views * shared_var))


def _view_weights(pnp_rms_px, n_points, white_px: float) -> np.ndarray:
    """Weight (n_cams, n_frames) of each view's residuals: the detections' noise over the
    view's own, as far as the view's own fit proves it noisier.

    The per-coordinate noise of a view's single-view PnP fit (which absorbs 6 of its 2 n
    coordinates) is estimated with ``dof = 2 n - 6`` degrees of freedom; the weight is
    ``min(1, white / sigma_low)`` with ``sigma_low`` its lower one-sided confidence bound
    (``_VIEW_NOISE_CONFIDENCE``, chi-square). A view of noisier corners (seen at a slant,
    blurred) then weighs as its precision says (maximum likelihood with one noise level per
    view), a view of a few points whose scatter is only by chance above the detections' keeps
    weight 1, and no view weighs more than 1. Views of 4 or fewer points, and views not
    posed, keep weight 1.
    """
    from scipy.stats import chi2

    rms = np.asarray(pnp_rms_px, dtype=np.float64)
    n = np.asarray(n_points, dtype=np.float64)
    dof = 2.0 * n - 6.0
    ok = np.isfinite(rms) & (dof > 0) & (rms > 0)
    w = np.ones(rms.shape)
    var_low = n[ok] * rms[ok] ** 2 / chi2.ppf(_VIEW_NOISE_CONFIDENCE, dof[ok])
    w[ok] = np.minimum(white_px / np.sqrt(var_low), 1.0)
    return w


def _loss_weight(res, loss: str, scale: float) -> np.ndarray:
    """Weights rho'(z), z = (res / scale)**2, of residuals under scipy's robust losses."""
    z = (res / scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z * z)
    return np.ones_like(z)


def _view_rms(problem, ext, intr, boards, shape):
    res = problem.board_residuals(ext, intr, boards[problem.frames])
    sq = np.sum(res * res, axis=-1)
    total = np.zeros(shape)
    count = np.zeros(shape)
    np.add.at(total, (problem.obs_cam, problem.obs_frame), sq)
    np.add.at(count, (problem.obs_cam, problem.obs_frame), 1)
    with np.errstate(invalid="ignore"):
        return np.sqrt(total / count)


_LSMR_TOL = 1e-8
#: Relative finite-difference step in the whitened variables (scipy's default is sqrt(eps),
#: 1.5e-8). A whitened unit moves the residuals by about 1 px in norm (a block's standard
#: deviation at 1 px of noise). With the default step the Jacobian is noisy enough (the
#: first-order optimality stalls near 1e-4) that the trust-region ratio test keeps failing
#: once the cost has settled, and a solve spent 5-15 evaluations on steps changing the cost
#: by under 1e-10 of itself; 1e-5 of a unit is still far inside the quadratic range
#: (benchmarks/RESULTS_calibration.md: same errors to 0.02 mm).
_DIFF_STEP = 1e-5
#: Residual evaluations of one whitened solve before the whitening is recomputed, and in all.
_RESTART_NFEV = 40
_MAX_NFEV = 1000
#: Noise (pixels) the prior is weighed against in the first round when it is estimated.
_FIRST_ROUND_NOISE_PX = 1.0
#: Fixed-point iterations of the estimate of the error shared by a view's points.
_NOISE_ITERATIONS = 50
#: Confidence with which a view's own fit must show it noisier before it weighs less.
_VIEW_NOISE_CONFIDENCE = 0.99
#: Smallest detection noise (pixels) the prior is weighed against.
_MIN_NOISE_PX = 1e-3


def _board_pixels(ext_c, intr_c, obj_c, boards):
    """Pixels (F, P, 2) of the centred board points for board poses (F, 6) in one camera."""
    R = _rodrigues(boards[:, :3])
    X = np.einsum("fij,pj->fpi", R, obj_c) + boards[:, None, 3:]
    Xc = X @ _rodrigues(ext_c[:3]).T + ext_c[3:]
    z = np.where(Xc[..., 2] > 1e-9, Xc[..., 2], 1e-9)
    return _project_normalised(Xc[..., 0] / z, Xc[..., 1] / z, intr_c)


def _frame_rms(ext_c, intr_c, obj_c, img_c, boards, frames):
    """RMS (n,) of one camera's views `frames` (mask over F) against board poses (F, 6)."""
    d = _board_pixels(ext_c, intr_c, obj_c, boards[frames]) - img_c[frames]
    with np.errstate(invalid="ignore"):
        return np.sqrt(np.nanmean(np.sum(d * d, axis=-1), axis=-1))


def _fit_boards(ext, intr, obj_c, img, mask, boards0, frames, iterations=6):
    """Board poses (F, 6) of `frames` fitted to the views in `mask` (C, F), cameras fixed.

    Damped Gauss-Newton, batched over frames (finite-difference Jacobian of six columns).
    """
    b = boards0.copy()
    idx = np.flatnonzero(frames)
    sub = b[idx]
    m = mask[:, idx]                                                # (C, n)

    def residual(bb):
        r = np.stack([_board_pixels(ext[c], intr[c], obj_c, bb) - img[c, idx]
                      for c in range(len(ext))], axis=1)            # (n, C, P, 2)
        r = np.where(m.T[:, :, None, None] & np.isfinite(r), r, 0.0)
        return r.reshape(len(idx), -1)

    h = 1e-6
    for _ in range(iterations):
        r0 = residual(sub)
        J = np.stack([(residual(sub + h * np.eye(6)[j]) - r0) / h for j in range(6)], axis=-1)
        A = np.einsum("nmi,nmj->nij", J, J) + 1e-9 * np.eye(6)
        g = np.einsum("nmi,nm->ni", J, r0)
        sub = sub - np.linalg.solve(A, g[..., None])[..., 0]
    b[idx] = sub
    return b



def _leave_one_out(ext, intr, obj_c, img, use, boards, frames):
    """For each camera k with used views in `frames` (F,): (k, its frames, the other cameras'
    used views, their board poses (F, 6) fitted without camera k). Loops over cameras only."""
    for k in range(len(ext)):
        test = use[k] & frames
        if not test.any():
            continue
        others = use.copy()
        others[k] = False
        yield k, test, others, _fit_boards(ext, intr, obj_c, img, others, boards, test)


def _pose_jacobians(ext_c, intr_c, obj_c, boards, h=1e-6):
    """Pixels (F, P, 2) of board poses (F, 6) in one camera and their Jacobian (F, P, 2, 6)."""
    p0 = _board_pixels(ext_c, intr_c, obj_c, boards)
    J = np.stack([(_board_pixels(ext_c, intr_c, obj_c, boards + h * np.eye(6)[j]) - p0) / h
                  for j in range(6)], axis=-1)
    return p0, J


def inconsistent_views(ext, intr, obj_c, img, use, boards, white_px, *,
                       alpha: float = 0.01, refits: int = 4):
    """Views (C, F) inconsistent with their frame's other views, and the offset scale (px).

    Each used view of a frame seen by two or more cameras is tested against the board pose
    fitted to the frame's other views alone (cameras fixed), so that a displaced view cannot
    hide behind its share of the joint fit. Its residuals against that pose are modelled as
    Gaussian: the detections' white noise ``white_px`` per coordinate (a float, or (C, F) for
    each view's own: a slanted or blurred board's corners are noisier), one offset per view
    shared by all its points (variance ``s**2`` per coordinate: rolling shutter, a board
    caught moving), and the uncertainty of the other views' pose (their information under
    the same model, projected into the view). ``s**2`` is the maximum likelihood estimate
    over the tested views, refitted without those beyond the bound (`refits` times at most).
    A view is inconsistent when the chi-square probability of its residuals (2 n degrees of
    freedom: a displaced view fits the others' pose with the wrong shape as well as in the
    wrong place) is below ``alpha / (views tested)`` (Bonferroni). Per frame only the least
    consistent view is flagged; with two views, which cannot be told apart, both are.

    Parameters
    ----------
    ext, intr : ndarray of shape (C, 6) and (C, 9)
        Each camera's rotation vector and translation (x_cam = R x_rig + t), and its
        intrinsics in :data:`INTRINSIC_NAMES` order.
    obj_c : ndarray of shape (P, 3)
        The board's points about their centroid, metres.
    img : ndarray of shape (C, F, P, 2)
        Detected pixels, NaN unseen.
    use : ndarray of bool, shape (C, F)
        The views in the adjustment; only they are tested, and only against each other.
    boards : ndarray of shape (F, 6)
        Board poses (rotation vector, centroid position in the rig frame) to start the
        leave-one-out fits from.
    alpha : float
        Family-wise significance level.

    Returns
    -------
    bad : ndarray of bool, shape (C, F)
    s_px : float
        The fitted offset scale (per coordinate), pixels; NaN when no view could be tested.
    """
    from scipy.optimize import minimize_scalar
    from scipy.stats import chi2

    n_cams, n_frames, n_pts = img.shape[:3]
    w2_view = np.broadcast_to(np.asarray(white_px, dtype=np.float64) ** 2, use.shape)
    multi = use.sum(axis=0) >= 2
    seen_all = np.isfinite(img[..., 0]) & use[..., None]             # (C, F, P)
    # per test (camera k, frame f): residuals, Jacobian, and the other views' normal blocks
    rows_d, rows_J, rows_m, rows_G, rows_a, rows_n, rows_w, rows_cf = [], [], [], [], [], [], [], []
    for k, test, others, b_k in _leave_one_out(ext, intr, obj_c, img, use, boards, multi):
        b_k = b_k[test]
        idx = np.flatnonzero(test)
        p0, J = _pose_jacobians(ext[k], intr[k], obj_c, b_k)
        m = seen_all[k, idx]                                          # (T, P)
        d = np.where(m[..., None], img[k, idx] - p0, 0.0)
        J = np.where(m[..., None, None], J, 0.0)
        G = np.zeros((idx.size, n_cams, 6, 6))
        a = np.zeros((idx.size, n_cams, 2, 6))
        n = np.zeros((idx.size, n_cams))
        w2 = np.ones((idx.size, n_cams))
        for u in range(n_cams):
            if u == k:
                continue
            mu = seen_all[u, idx] & others[u, idx][:, None]
            if not mu.any():
                continue
            Ju = np.where(mu[..., None, None], _pose_jacobians(ext[u], intr[u], obj_c, b_k)[1],
                          0.0)
            G[:, u] = np.einsum("tpci,tpcj->tij", Ju, Ju)
            a[:, u] = Ju.sum(axis=1)
            n[:, u] = mu.sum(axis=1)
            w2[:, u] = w2_view[u, idx]
        rows_d.append(d.reshape(idx.size, -1))
        rows_J.append(J.reshape(idx.size, -1, 6))
        rows_m.append(np.repeat(m, 2, axis=1))
        rows_G.append(G)
        rows_a.append(np.einsum("tcki,tckj->tcij", a, a))
        rows_n.append(n)
        rows_w.append(np.concatenate([w2_view[k, idx][:, None], w2], axis=1))
        rows_cf.append(np.stack([np.full(idx.size, k), idx], axis=1))
    bad = np.zeros((n_cams, n_frames), bool)
    if not rows_d:
        return bad, float("nan")
    d = np.concatenate(rows_d)                                        # (T, 2P)
    J = np.concatenate(rows_J)                                        # (T, 2P, 6)
    mask = np.concatenate(rows_m).astype(np.float64)                  # (T, 2P)
    G = np.concatenate(rows_G)
    aa = np.concatenate(rows_a)
    n_u = np.concatenate(rows_n)
    w2_all = np.concatenate(rows_w)
    w2, w2_u = w2_all[:, 0], w2_all[:, 1:]                             # the view's, the others'
    cf = np.concatenate(rows_cf)
    n_t = mask.sum(axis=1) / 2.0
    # A spreads a view's offset over its points' (x, y) coordinates
    A = np.tile(np.eye(2), (n_pts, 1))[None] * mask[..., None]        # (T, 2P, 2)

    def covariance(s2):
        # the others' information: (G - s2 / (w2 + n s2) a^T a) / w2 per view (Woodbury)
        info = np.sum((G - (s2 / (w2_u + n_u * s2))[..., None, None] * aa)
                      / w2_u[..., None, None], axis=1)
        P = np.linalg.inv(info + 1e-12 * np.eye(6))
        S = (w2[:, None, None] * mask[:, :, None] * np.eye(mask.shape[1])
             + s2 * A @ np.swapaxes(A, 1, 2)
             + J @ P @ np.swapaxes(J, 1, 2))
        return S + (1.0 - mask)[:, :, None] * np.eye(mask.shape[1])    # unseen rows: 1

    def chi_square(s2):
        S = covariance(s2)
        q = np.einsum("ti,ti->t", d, np.linalg.solve(S, d[..., None])[..., 0])
        return q, np.linalg.slogdet(S)[1]

    def nll(log_s2, subset):
        q, logdet = chi_square(np.exp(log_s2))
        return 0.5 * float(np.sum((logdet + q)[subset]))

    bound = alpha / len(d)
    subset = np.ones(len(d), bool)
    for _ in range(refits):
        log_s2 = minimize_scalar(nll, bounds=(np.log(1e-6), np.log(25.0)), args=(subset,),
                                 method="bounded").x
        p = chi2.sf(chi_square(np.exp(log_s2))[0], 2.0 * n_t)
        keep = p >= bound
        if np.array_equal(keep, subset):
            break
        subset = keep
    for f in np.unique(cf[:, 1]):
        rows = np.flatnonzero(cf[:, 1] == f)
        worst = rows[np.argmin(p[rows])]
        if p[worst] < bound:
            flag = rows if rows.size == 2 else [worst]
            bad[cf[flag, 0], f] = True
    return bad, float(np.sqrt(np.exp(log_s2)))


def _rms_outliers(problem, cameras, ext, intr, obj, obj_c, img, use, boards,
                  desync_min_px: float, desync_ratio: float, min_points: int) -> np.ndarray:
    """Views (C, F) of frames where a view fits the joint board pose much worse than alone."""
    n_cams, n_frames = use.shape
    # a frame is inconsistent when one of its views fits the joint board pose much worse
    # than it fits alone
    view_rms = _view_rms(problem, ext, intr, boards, (n_cams, n_frames))
    multi = use.sum(axis=0) >= 2
    cand = use & multi[None] & np.isfinite(view_rms) & (view_rms > desync_min_px)
    if not cand.any():
        return cand
    cams_now = [_camera_from(cameras[c], intr[c], np.eye(4)) for c in range(n_cams)]
    alone = np.full((n_cams, n_frames), np.nan)
    for c in range(n_cams):
        frames = np.flatnonzero(cand[c])
        sub = np.full_like(img[c], np.nan)
        sub[frames] = img[c, frames]
        alone[c, frames] = single_view_poses(cams_now[c], sub, obj, min_points=min_points)[1][frames]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(cand, view_rms / np.nan_to_num(alone, nan=np.inf), 0.0)
    frames_bad = (ratio > desync_ratio).any(axis=0)
    # the culprit: with three or more views, the view whose removal leaves the others
    # consistent (leave-one-out; the joint pose is dragged toward a displaced view and
    # spreads its error over all, so the largest joint residual can point at a good view).
    # When no view stands out (the others' RMS without it under `desync_ratio` / 2 times
    # that without any other view), or with two views, every view of the frame goes.
    bad = np.zeros_like(cand)
    bad[:, frames_bad] = use[:, frames_bad]
    three = frames_bad & (use.sum(axis=0) >= 3)
    if three.any():
        rest = np.full((n_cams, n_frames), np.inf)
        for k, test, others, b_k in _leave_one_out(ext, intr, obj_c, img, use, boards, three):
            sq = np.zeros(n_frames)
            n = np.zeros(n_frames)
            for j in np.flatnonzero(others[:, test].any(axis=1)):
                d = _board_pixels(ext[j], intr[j], obj_c, b_k[test]) - img[j, test]
                e = np.sum(d * d, axis=-1)
                ok = np.isfinite(e) & others[j, test][:, None]
                sq[test] += np.where(ok, e, 0.0).sum(axis=-1)
                n[test] += ok.sum(axis=-1)
            with np.errstate(invalid="ignore", divide="ignore"):
                rest[k, test] = np.sqrt(sq[test] / n[test])
        order = np.sort(rest, axis=0)
        clear = three & (order[0] * desync_ratio / 2 < order[1])
        culprit = np.argmin(rest, axis=0)
        bad[:, clear] = False
        bad[culprit[clear], np.flatnonzero(clear)] = True
    return bad


def _parameter_blocks(problem) -> list[np.ndarray]:
    """Column indices of each camera's extrinsics and intrinsics, board pose and wand frame."""
    out = [6 * k + np.arange(6) for k in range(problem.free_cams.size)]
    if problem.refine_intrinsics:
        out += [problem.o_intr + 9 * k + np.arange(9) for k in range(problem.n_cams)]
    out += [problem.o_board + 6 * k + np.arange(6) for k in range(problem.frames.size)]
    out += [problem.o_wand + 6 * k + np.arange(6) for k in range(problem.n_wand)]
    return out


def _block_whitening(problem, x0, ext, intr, sparsity):
    """Block-Jacobi preconditioner P = blockdiag((J_b^T J_b)^(-1/2)) at the start point.

    Adjusting ``y`` with ``x = x0 + P y`` decorrelates the parameters within each block (a
    board's rotation and translation, a camera's focal length and distortion), which the
    diagonal scaling of ``x_scale="jac"`` cannot; LSMR then needs far fewer iterations per
    step. P is block diagonal, so the whitened Jacobian stays as sparse (a residual touching
    part of a block touches all of it). Returns P and the Jacobian J at x0.
    """
    from scipy.optimize._numdiff import approx_derivative

    J = approx_derivative(problem.residuals, x0, sparsity=sparsity, args=(ext, intr))
    JtJ = (J.T @ J).toarray()
    rows, cols, vals = [], [], []
    for block in _parameter_blocks(problem):                 # small blocks; loop is fine
        A = JtJ[np.ix_(block, block)]
        w, V = np.linalg.eigh(A)
        w = np.maximum(w, 1e-18)
        P = (V / np.sqrt(w)) @ V.T
        r, c = np.meshgrid(block, block, indexing="ij")
        rows.append(r.ravel())
        cols.append(c.ravel())
        vals.append(P.ravel())
    P = scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                shape=(x0.size, x0.size))
    return P, J


def _warm_offset(problem, x0, ext, intr, P, J) -> np.ndarray:
    """Start point of a warm whitened solve: a constant shift of length |Gauss-Newton step|.

    scipy's "trf" takes its first trust radius from the norm of the (scaled) start point, 1
    when it is zero, and doubles it at most once per iteration. From a previous solution (a
    later round, the prior reweighed; a restart) the remaining correction is a long move along
    weakly observed directions (intrinsics against all board poses, ~50-100 whitened units)
    with a nearly quadratic cost, which from radius 1 takes 6-8 evaluations of doubling alone.
    Shifting the whitened variables by a constant vector whose length is that of the
    Gauss-Newton step (one LSMR solve, robust loss left out) lets the first step be the
    Gauss-Newton step; a step too long is cut by the trust region at one evaluation each.
    (The whitened Jacobian's columns have unit norm at x0, so the scaled norm scipy takes is
    about the same.) Side effects of the shift: the finite-difference steps, relative to
    ``max(1, |y|)``, and the ``xtol`` test, relative to ``|y|``, grow with it.
    """
    f = problem.residuals(x0, ext, intr)
    step = lsmr((J @ P).tocsr(), -f, atol=_LSMR_TOL, btol=_LSMR_TOL)[0]
    length = float(np.linalg.norm(step))
    if not np.isfinite(length) or length == 0.0:
        return np.zeros_like(x0)
    return np.full_like(x0, length / np.sqrt(x0.size))


def _solve(problem, x0, ext, intr, loss, loss_scale_px, max_nfev, warm=False):
    """least_squares ("trf", robust loss, sparse FD Jacobian, x_scale="jac") on whitened blocks.

    The whitening is that of the start point; when a run stops on its evaluation budget
    (``_RESTART_NFEV``) rather than on convergence, it is recomputed where the run stopped and
    the solve restarted from there, which keeps a long, curved valley (weakly observed
    intrinsics) from costing thousands of steps in stale variables.

    ``warm``: x0 is a previous solution (a later round); the first trust radius is then the
    length of the Gauss-Newton step (:func:`_warm_offset`), as for every restart.
    """
    sparsity = problem.sparsity()

    def run(x_start, budget, warm_start):
        P, J = _block_whitening(problem, x_start, ext, intr, sparsity)
        # a residual touching one column of a block (the intrinsics prior) touches the whole
        # block in the whitened variables
        sparsity_y = (sparsity.astype(np.float64) @ abs(P) != 0).astype(np.int8)
        y0 = (_warm_offset(problem, x_start, ext, intr, P, J) if warm_start
              else np.zeros_like(x_start))

        def fun(y, ext, intr):
            return problem.residuals(x_start + P @ (y - y0), ext, intr)

        sol = least_squares(fun, y0, jac_sparsity=sparsity_y, method="trf",
                            loss=loss, f_scale=loss_scale_px, x_scale="jac", args=(ext, intr),
                            max_nfev=budget, diff_step=_DIFF_STEP,
                            tr_options={"atol": _LSMR_TOL, "btol": _LSMR_TOL})
        sol.x = x_start + P @ (sol.x - y0)
        return sol

    def restarted():
        x, nfev, warm_start = x0, 0, warm
        total = max_nfev if max_nfev is not None else _MAX_NFEV
        while True:
            budget = min(_RESTART_NFEV, total - nfev)
            sol = run(x, budget, warm_start)
            nfev += sol.nfev
            x = sol.x
            warm_start = True
            if sol.status != 0 or nfev >= total:
                sol.nfev = nfev
                return sol

    with _one_blas_thread():
        return restarted()


def _one_blas_thread():
    """One BLAS thread (many short products; threads fight over a small machine)."""
    import contextlib

    if threadpool_limits is None:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def bundle_adjust(cameras, image_points, object_points, *, refine_intrinsics: bool = True,
                  wand: WandObservations | None = None, wand_weight: float = 1000.0,
                  loss: str = "soft_l1", loss_scale_px: float = 1.0, min_points: int = 4,
                  max_pnp_rms_px: float = 3.0, find_desynchronised: bool = True,
                  desync_min_px: float = 1.0, desync_ratio: float = 3.0,
                  consistency_alpha: float | None = None, max_rounds: int = 5,
                  intrinsic_sigma=DEFAULT_INTRINSIC_SIGMA, noise_px: float | None = None,
                  max_nfev: int | None = None, weigh_views: bool = True) -> BundleResult:
    """Calibrate a camera rig from board detections: pose graph, then sparse bundle adjustment.

    Parameters
    ----------
    cameras : sequence of Camera
        Initial cameras (their intrinsics are used, their poses ignored), in the order of
        `image_points`. Pinhole model, up to 5 distortion terms.
    image_points : array_like of shape (n_cams, n_frames, n_points, 2)
        Detected board points per camera and (synchronised) frame, pixels; NaN = not detected.
    object_points : array_like of shape (n_points, 3)
        The board's points in its own frame, metres.
    refine_intrinsics : bool
        Also refine fx, fy, cx, cy, k1, k2, p1, p2, k3 of every camera.
    wand : WandObservations, optional
        Wand frames to include; each adds the two ends (rig frame) as unknowns, their
        reprojection residuals, and ``wand_weight * (|A - B| - length)``.
    wand_weight : float
        Weight of the wand-length residual, pixels per metre (1000: an error of 1 mm weighs
        as much as 1 px of reprojection error).
    loss : str
        Robust loss of ``scipy.optimize.least_squares`` ("soft_l1", "huber", "cauchy",
        "linear").
    loss_scale_px : float
        Residual (pixels) beyond which the robust loss grows sub-quadratically.
    min_points : int
        Fewest detected points for a view to be used.
    max_pnp_rms_px : float
        Views whose single-view PnP RMS exceeds this (pixels) are left out from the start.
    find_desynchronised : bool
        Detect, leave out and report views inconsistent across cameras (see module notes).
    desync_min_px, desync_ratio : float
        A frame seen by two or more cameras is inconsistent when one of its views has an RMS
        against the adjusted board pose above ``desync_min_px`` (pixels) and above
        ``desync_ratio`` times its single-view PnP RMS; its culprit view (or all its views,
        when the leave-one-out test cannot tell) is left out (module notes, step 6).
    consistency_alpha : float, optional
        After the adjustment, test each view against the board pose of its frame's other views
        (:func:`inconsistent_views`, chi-square at this family-wise level, Bonferroni over the
        views tested), leave the inconsistent ones out as desynchronised too, and calibrate
        once more from the start. None (default): the RMS test only. The kept views then
        agree better (caliscope's webcams at 0.01: 63 of 207 views left out instead of 47,
        the board's stretch 0.25 mm instead of 0.52), but on a desynchronised synthetic rig
        the cameras come out no closer to the truth on average, so it is not the default
        (benchmarks/RESULTS_calibration.md).
    max_rounds : int
        Adjustment rounds at most (each after leaving out newly found desynchronised views).
    intrinsic_sigma : array_like of shape (9,) or (n_cams, 9), or None
        Standard deviations of a Gaussian prior holding the refined intrinsics near their
        initial values, in the order fx, fy (relative: 0.01 = 1 %), cx, cy (pixels), k1, k2,
        p1, p2, k3. It keeps cameras that see the board in few views, or in part of the image
        only, from trading focal length and distortion for pose. Each parameter adds the
        residual ``noise_px * (value - initial) / sigma``: with the pixel residuals in units of
        the detection noise this is the maximum a posteriori estimate, so the prior weighs as
        much against sub-pixel detections (a rendered board, 0.02 px) as against webcam ones
        (0.3 px), and well-observed intrinsics move as far as the data say. None: no prior.
    noise_px : float, optional
        Per-coordinate standard deviation of the detection noise, pixels. When not given it
        is estimated from each round's residuals (the first round holding the intrinsics as
        if the noise were 1 px): the white noise of the single-view PnP fits
        (:func:`detection_noise_px`) plus the error shared by a view's points (desynchronised
        cameras, rolling shutter), measured from the views' mean residuals and counted once
        per view rather than once per point (:func:`_effective_noise_px`); the adjustment is
        repeated while the estimate moves by more than 25 % (within `max_rounds`).
    max_nfev : int, optional
        Cap on residual evaluations per round (scipy's default otherwise).
    weigh_views : bool
        Weigh each view's residuals by the detections' noise over the view's own, where its
        single-view fit proves it noisier (:func:`_view_weights`: corners seen at a slant,
        a blurred board); False: every point weighs alike.

    Returns
    -------
    BundleResult

    Raises
    ------
    BundleError
        A camera has no usable view or shares none with the others (named in the message).
    """
    t_start = time.perf_counter()
    cameras = tuple(cameras)
    img = check_shape(image_points, "(C, F, P, 2)", "image_points",
                      hint="Give (n_cams, n_frames, n_points, 2) pixels with NaN for unseen points.")
    obj = check_shape(object_points, "(P, 3)", "object_points")
    if img.shape[2] != obj.shape[0]:
        raise BundleError(f"Expected `image_points` to have one column per board point "
                          f"({obj.shape[0]}), got {img.shape[2]}.")
    n_cams, n_frames = img.shape[:2]
    names = [c.name for c in cameras]
    intr0 = np.stack([_intrinsics(c) for c in cameras])
    sig = None
    if refine_intrinsics and intrinsic_sigma is not None:
        sig = np.broadcast_to(np.asarray(intrinsic_sigma, dtype=np.float64), (n_cams, 9)).copy()
        sig[:, :2] *= intr0[:, :2]                 # focal sigmas are relative
        if not np.all(sig > 0):
            raise BundleError(f"Expected positive `intrinsic_sigma`, got {intrinsic_sigma!r}.")
    if noise_px is not None and not (np.isfinite(noise_px) and noise_px > 0):
        raise BundleError(f"Expected a positive `noise_px` (pixels), got {noise_px!r}.")
    # board poses are adjusted about the board's centroid, which decouples their rotation from
    # their translation (far better conditioned normal equations, fewer LSMR iterations)
    centroid = obj.mean(axis=0)
    obj_c = obj - centroid

    def adjust(excluded, intr, noise_px):
        """Pose graph and adjustment rounds without the views `excluded` (C, F), from the
        initial intrinsics `intr` (C, 9) and the given noise (None: estimated)."""
        img_k = np.where(excluded[..., None, None], np.nan, img)
        T_cam_rig, T_rig_board, _, pnp_rms = initial_poses(
            cameras, img_k, obj, min_points=min_points, max_pnp_rms_px=max_pnp_rms_px)
        estimate_noise = noise_px is None
        n_seen = np.all(np.isfinite(img_k), axis=-1).sum(axis=-1)
        white_px = detection_noise_px(pnp_rms, n_seen)
        # floor: exact (noise-free) projections would otherwise switch the prior off
        white_px = max(white_px, _MIN_NOISE_PX) if np.isfinite(white_px) else 1.0
        view_weight = None
        if weigh_views:
            view_weight = _view_weights(pnp_rms, n_seen, white_px)
        if estimate_noise:
            # the first round holds the intrinsics firmly (as if the detections had 1 px of noise),
            # so that views not yet found desynchronised cannot drag them; later rounds weigh the
            # prior against the noise the residuals show
            noise_px = max(_FIRST_ROUND_NOISE_PX, white_px)
        prior_center = intr.copy()
        prior = None if sig is None else (prior_center, sig / noise_px)
        ext = np.concatenate([_rotvec(T_cam_rig[:, :3, :3]), T_cam_rig[:, :3, 3]], axis=1)
        boards = np.zeros((n_frames, 6))
        posed = np.all(np.isfinite(T_rig_board.reshape(n_frames, -1)), axis=1)
        boards[posed, :3] = _rotvec(T_rig_board[posed, :3, :3])
        boards[posed, 3:] = T_rig_board[posed, :3, 3]
        use = np.isfinite(pnp_rms) & posed[None]
        boards[posed, 3:] += np.einsum("fij,j->fi", T_rig_board[posed, :3, :3], centroid)

        wand_data = None
        wand_pts = None
        if wand is not None:
            if wand.image_points.shape[0] != n_cams:
                raise BundleError(f"Expected wand observations for {n_cams} cameras, got "
                                  f"{wand.image_points.shape[0]}.")
            cams0 = [_camera_from(cameras[c], intr[c], T_cam_rig[c]) for c in range(n_cams)]
            ends = triangulate_linear(cams0, wand.image_points)        # (F, 2, 3)
            good = np.all(np.isfinite(ends.reshape(ends.shape[0], -1)), axis=1)
            wand_pts = ends[good]
            wand_data = {"pixels": np.asarray(wand.image_points)[:, good], "length": wand.length}

        desync: list[tuple[int, int]] = []
        nfev = 0
        for _round in range(max_rounds):
            problem = _Problem(img_k, obj_c, use, n_cams, refine_intrinsics, {0}, wand_data, wand_weight,
                               prior, view_weight)
            x0 = problem.pack(ext, intr, boards, wand_pts)
            sol = _solve(problem, x0, ext, intr, loss, loss_scale_px, max_nfev, warm=_round > 0)
            nfev += sol.nfev
            ext, intr, b, wp = problem.unpack(sol.x, ext, intr)
            boards[problem.frames] = b
            if wp is not None:
                wand_pts = wp
            # the noise the prior is weighed against: the adjustment's own residual scale
            # (model errors included), estimated again until it settles
            noise_changed = False
            if estimate_noise and prior is not None:
                with _one_blas_thread():
                    new_noise = _effective_noise_px(problem, ext, intr, boards, wand_pts, white_px,
                                                    loss, loss_scale_px)
                if np.isfinite(new_noise) and abs(np.log(new_noise / noise_px)) > np.log(1.25):
                    noise_px = max(new_noise, _MIN_NOISE_PX)
                    prior = (prior_center, sig / noise_px)
                    noise_changed = True
            if not find_desynchronised:
                if noise_changed:
                    continue
                break
            bad = _rms_outliers(problem, cameras, ext, intr, obj, obj_c, img_k, use, boards,
                                desync_min_px, desync_ratio, min_points)
            if not bad.any():
                if noise_changed:
                    continue
                break
            desync.extend(zip(*np.nonzero(bad)))
            use = use & ~bad
        view_noise = white_px if view_weight is None else white_px / view_weight
        return ext, intr, boards, use, desync, nfev, noise_px, view_noise

    # views inconsistent with the other cameras' pose of their frame are left out, and the rig
    # is calibrated once more from the start: the RMS test's choices, made against a rig those
    # views had dragged, are made again. One test, not a loop: testing the survivors again
    # against the offset scale of the survivors alone would cut into consistent views.
    excluded = np.zeros((n_cams, n_frames), bool)
    ext, intr, boards, use, desync, nfev, noise_est, view_noise = adjust(excluded, intr0, noise_px)
    if find_desynchronised and consistency_alpha is not None:
        excluded = inconsistent_views(ext, intr, obj_c, img, use, boards, view_noise,
                                      alpha=consistency_alpha)[0]
        if excluded.any():
            try:
                ext, intr, boards, use, desync, n_eval, noise_est, view_noise = adjust(
                    excluded, intr0, noise_px)
            except BundleError as exc:
                raise BundleError(
                    f"Without the {int(excluded.sum())} views the consistency test found "
                    f"inconsistent across cameras: {exc} Calibrate without the test "
                    "(consistency_alpha=None), or record views the cameras share in step."
                ) from exc
            nfev += n_eval
    noise_px = noise_est
    desync = sorted(set(desync) | set(zip(*np.nonzero(excluded))))

    problem = _Problem(img, obj_c, use, n_cams, refine_intrinsics, {0}, None, wand_weight)
    view_rms = _view_rms(problem, ext, intr, boards, (n_cams, n_frames))
    T_cam = _transform(_rodrigues(ext[:, :3]), ext[:, 3:])
    out_cams = tuple(_camera_from(cameras[c], intr[c], T_cam[c]) for c in range(n_cams))
    pnp_final = np.full((n_cams, n_frames), np.nan)
    for c in range(n_cams):
        pnp_final[c] = single_view_poses(out_cams[c], img[c], obj, min_points=min_points)[1]
    res = problem.board_residuals(ext, intr, boards[problem.frames])
    sq = np.sum(res * res, axis=-1)
    tot = np.bincount(problem.obs_cam, sq, minlength=n_cams)
    cnt = np.bincount(problem.obs_cam, minlength=n_cams)
    with np.errstate(invalid="ignore"):
        rms_cam = np.sqrt(tot / cnt)
    T_rb = np.full((n_frames, 4, 4), np.nan)
    fr = problem.frames
    R_fr = _rodrigues(boards[fr, :3])
    T_rb[fr] = _transform(R_fr, boards[fr, 3:] - R_fr @ centroid)
    wand_lengths = None
    if wand is not None:
        ends = triangulate_linear(out_cams, wand.image_points)
        wand_lengths = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1)
    desync_named = tuple(sorted((names[c], int(f)) for c, f in desync))
    return BundleResult(
        cameras=out_cams, T_rig_board=T_rb, view_rms_px=view_rms, pnp_rms_px=pnp_final,
        rms_px=rms_cam, views_used=use.sum(axis=1), desynchronised=desync_named,
        wand_lengths=wand_lengths, n_iterations=nfev, seconds=time.perf_counter() - t_start,
        noise_px=float(noise_px))

