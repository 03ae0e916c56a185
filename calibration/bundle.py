"""Multi-camera calibration from board detections: pose graph and sparse bundle adjustment.

Works on detections only (no images): for every camera and frame, the image points of the
board corners that were found. Every stage is vectorised over views and points; the only
Python loops run over cameras, or over views in the one-off PnP initialisation. Steps 1-4
below live in :mod:`calibration.pose_graph`, the least-squares problem and its solver of step
5 in :mod:`calibration.adjustment`, the view tests of step 6 in :mod:`calibration.view_tests`;
their public names are importable from here as well.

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

import time
from dataclasses import dataclass

import numpy as np

from calibration.adjustment import (
    _FIRST_ROUND_NOISE_PX,
    _MIN_NOISE_PX,
    _effective_noise_px,
    _one_blas_thread,
    _Problem,
    _solve,
    _view_rms,
    _view_weights,
)
from calibration.pose_graph import (
    INTRINSIC_NAMES,
    BundleError,
    _camera_from,
    _intrinsics,
    _rodrigues,
    _rotvec,
    _transform,
    average_rotations,
    board_image_points,
    detection_noise_px,
    initial_poses,
    single_view_poses,
    triangulate_linear,
)
from calibration.view_tests import inconsistent_views, rms_outliers
from kinematics.validation import check_shape

__all__ = [
    "BundleError",
    "BundleResult",
    "INTRINSIC_NAMES",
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

#: Prior standard deviations of the intrinsics in the adjustment (fx, fy relative).
DEFAULT_INTRINSIC_SIGMA = (0.01, 0.01, 5.0, 5.0, 0.02, 0.05, 0.002, 0.002, 0.1)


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
            view_rms = _view_rms(problem, ext, intr, boards, (n_cams, n_frames))
            bad = rms_outliers(view_rms, cameras, ext, intr, obj, obj_c, img_k, use, boards,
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
