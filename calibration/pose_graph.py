"""Initial poses of a camera rig from board detections: single-view PnP and the pose graph.

Works on detections only (no images): for every camera and frame, the image points of the
board corners that were found. The only Python loops run over cameras, or over views in the
one-off PnP initialisation.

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

Also here: the detections' noise from the single-view fits (:func:`detection_noise_px`),
linear triangulation (:func:`triangulate_linear`, Hartley & Zisserman 2004, section 12.2),
and the vectorised camera model of the adjustment (Rodrigues rotations, OpenCV's 5-term
distortion, the intrinsics as a vector in :data:`INTRINSIC_NAMES` order).

Conventions (docs/conventions.md): pixels ``(x, y)`` = (column, row), origin at the centre of
the top-left pixel; ``x_cam = R @ x_rig + t``; ``T_A_B`` is the pose of frame B in frame A;
NaN marks an unseen point. Distances in metres.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from calibration.camera import Camera, polynomial_distortion
from kinematics.transforms import invert
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "BundleError",
    "INTRINSIC_NAMES",
    "average_rotations",
    "board_image_points",
    "detection_noise_px",
    "initial_poses",
    "intrinsic_vector",
    "single_view_poses",
    "triangulate_linear",
]

#: Intrinsic parameters refined per camera, in order.
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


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


def intrinsic_vector(camera: Camera) -> np.ndarray:
    """The camera's intrinsics as the adjustment's vector, in :data:`INTRINSIC_NAMES` order.

    Parameters
    ----------
    camera : Camera
        A pinhole camera with up to 5 distortion terms (more are accepted when zero).

    Returns
    -------
    ndarray of shape (9,)
        fx, fy, cx, cy (pixels) and k1, k2, p1, p2, k3 (OpenCV's model; missing terms 0).

    Raises
    ------
    BundleError
        Another camera model, or non-zero rational, prism or tilt terms.
    """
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
    T_ij = T_i_b @ invert(T_j_b)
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
    intr = np.stack([intrinsic_vector(c) for c in cameras])
    cand = invert(T_cam_rig)[:, None] @ np.where(ok[..., None, None], T_cb, np.nan)   # (C, F, 4, 4)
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


# ---------------------------------------------------------------------------- triangulation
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
