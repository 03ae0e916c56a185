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

import dataclasses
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
    _rodrigues,
    _rotvec,
    _transform,
    average_rotations,
    board_image_points,
    detection_noise_px,
    initial_poses,
    intrinsic_vector,
    single_view_poses,
    triangulate_linear,
)
from calibration.view_tests import (
    board_pixels,
    board_pixels_jacobian,
    fit_board_poses,
    inconsistent_views,
    rms_outliers,
)
from kinematics.validation import check_shape

__all__ = [
    "BundleError",
    "BundleResult",
    "BundleSettings",
    "INTRINSIC_NAMES",
    "WandObservations",
    "average_rotations",
    "board_image_points",
    "board_pixels",
    "board_pixels_jacobian",
    "bundle_adjust",
    "detection_noise_px",
    "fit_board_poses",
    "inconsistent_views",
    "initial_poses",
    "intrinsic_vector",
    "rms_outliers",
    "single_view_poses",
    "triangulate_linear",
]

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



@dataclass(frozen=True)
class BundleSettings:
    """Options of :func:`bundle_adjust`; the defaults of the adjustment live here.

    Parameters
    ----------
    refine_intrinsics : bool
        Also refine fx, fy, cx, cy, k1, k2, p1, p2, k3 of every camera.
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
        once more from the start. None (default): the RMS test only. The test keeps the
        views that agree with each other, which is a property of the views kept, not of the
        cameras: on a desynchronised synthetic rig with known truth it does not bring the
        cameras closer to the truth, so it is not the default (``benchmarks/calibration.py
        desynchronised`` compares both).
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
        per view rather than once per point (:func:`calibration.adjustment._effective_noise_px`);
        the adjustment is repeated while the estimate moves by more than 25 % (within
        `max_rounds`).
    max_nfev : int, optional
        Cap on residual evaluations per round (scipy's default otherwise).
    weigh_views : bool
        Weigh each view's residuals by the detections' noise over the view's own, where its
        single-view fit proves it noisier (:func:`calibration.adjustment._view_weights`:
        corners seen at a slant, a blurred board); False: every point weighs alike.
    still_frames : tuple of int
        Frames of a board that did not move (the floor board's stills): no instant to be out
        of step with, so the desynchronisation tests never leave their views out.

    Raises
    ------
    BundleError
        `noise_px` given but not a positive number of pixels.
    """

    refine_intrinsics: bool = True
    wand_weight: float = 1000.0
    loss: str = "soft_l1"
    loss_scale_px: float = 1.0
    min_points: int = 4
    max_pnp_rms_px: float = 3.0
    find_desynchronised: bool = True
    desync_min_px: float = 1.0
    desync_ratio: float = 3.0
    consistency_alpha: float | None = None
    max_rounds: int = 5
    intrinsic_sigma: object = (0.01, 0.01, 5.0, 5.0, 0.02, 0.05, 0.002, 0.002, 0.1)
    noise_px: float | None = None
    max_nfev: int | None = None
    weigh_views: bool = True
    still_frames: tuple = ()

    def __post_init__(self):
        if self.noise_px is not None and not (np.isfinite(self.noise_px) and self.noise_px > 0):
            raise BundleError(f"Expected a positive `noise_px` (pixels), got {self.noise_px!r}.")

    @classmethod
    def of(cls, settings: BundleSettings | None = None, **options) -> BundleSettings:
        """`settings` (default: the defaults) with the fields named in `options` changed.

        Raises
        ------
        TypeError
            An option that is not a field, naming the fields.
        """
        base = cls() if settings is None else settings
        unknown = sorted(set(options) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise TypeError(f"Unknown bundle adjustment option(s) {unknown}; expected fields of "
                            f"BundleSettings: {[f.name for f in dataclasses.fields(cls)]}.")
        return dataclasses.replace(base, **options) if options else base


@dataclass(frozen=True)
class _Start:
    """The pose graph's rig as the adjustment's parameter vectors, and the views' noise.

    ext : (C, 6) rotation vectors and translations of the cameras (``x_cam = R x_rig + t``);
    boards : (F, 6) board poses about the board's centroid, zero where not posed;
    use : (C, F) views posed; T_cam_rig : (C, 4, 4); white_px : the detections' white noise
    per coordinate (pixels, from the single-view fits); view_weight : (C, F) or None, each
    view's weight (:func:`calibration.adjustment._view_weights`).
    """

    ext: np.ndarray
    boards: np.ndarray
    use: np.ndarray
    T_cam_rig: np.ndarray
    white_px: float
    view_weight: np.ndarray | None


@dataclass(frozen=True)
class _AdjustmentRound:
    """One calibration from the pose graph: the rounds of adjustment until no view is left out.

    ext : (C, 6), intr : (C, 9), boards : (F, 6) the adjusted parameter vectors; use : (C, F)
    the views in the last round; desynchronised : (camera, frame) indices left out by the RMS
    test; n_evaluations : residual evaluations; noise_px : the noise the intrinsics prior was
    last weighed against; view_noise_px : float or (C, F), each view's white noise (pixels,
    the detections' over the view's weight).
    """

    ext: np.ndarray
    intr: np.ndarray
    boards: np.ndarray
    use: np.ndarray
    desynchronised: list
    n_evaluations: int
    noise_px: float
    view_noise_px: object


def _checked_inputs(image_points, object_points):
    """`image_points` (C, F, P, 2) and `object_points` (P, 3) as float arrays, checked."""
    img = check_shape(image_points, "(C, F, P, 2)", "image_points",
                      hint="Give (n_cams, n_frames, n_points, 2) pixels with NaN for unseen points.")
    obj = check_shape(object_points, "(P, 3)", "object_points")
    if img.shape[2] != obj.shape[0]:
        raise BundleError(f"Expected `image_points` to have one column per board point "
                          f"({obj.shape[0]}), got {img.shape[2]}.")
    return img, obj


def _prior_sigma(settings: BundleSettings, intr0: np.ndarray) -> np.ndarray | None:
    """Standard deviations (C, 9) of the intrinsics prior in absolute units, or None (no prior).

    The focal lengths' sigmas of ``settings.intrinsic_sigma`` are relative to `intr0` (C, 9).
    """
    if not settings.refine_intrinsics or settings.intrinsic_sigma is None:
        return None
    sig = np.broadcast_to(np.asarray(settings.intrinsic_sigma, dtype=np.float64),
                          intr0.shape).copy()
    sig[:, :2] *= intr0[:, :2]                 # focal sigmas are relative
    if not np.all(sig > 0):
        raise BundleError(f"Expected positive `intrinsic_sigma`, got {settings.intrinsic_sigma!r}.")
    return sig


def _initial_state(cameras, img, obj, settings: BundleSettings) -> _Start:
    """The pose graph (:func:`initial_poses`) as parameter vectors, and the views' noise.

    Board poses are parametrised about the board's centroid, which decouples their rotation
    from their translation (far better conditioned normal equations, fewer LSMR iterations).
    """
    n_frames = img.shape[1]
    centroid = obj.mean(axis=0)
    T_cam_rig, T_rig_board, _, pnp_rms = initial_poses(
        cameras, img, obj, min_points=settings.min_points,
        max_pnp_rms_px=settings.max_pnp_rms_px)
    n_seen = np.all(np.isfinite(img), axis=-1).sum(axis=-1)
    white_px = detection_noise_px(pnp_rms, n_seen)
    # floor: exact (noise-free) projections would otherwise switch the prior off
    white_px = max(white_px, _MIN_NOISE_PX) if np.isfinite(white_px) else 1.0
    view_weight = _view_weights(pnp_rms, n_seen, white_px) if settings.weigh_views else None
    ext = np.concatenate([_rotvec(T_cam_rig[:, :3, :3]), T_cam_rig[:, :3, 3]], axis=1)
    boards = np.zeros((n_frames, 6))
    posed = np.all(np.isfinite(T_rig_board.reshape(n_frames, -1)), axis=1)
    boards[posed, :3] = _rotvec(T_rig_board[posed, :3, :3])
    boards[posed, 3:] = T_rig_board[posed, :3, 3]
    use = np.isfinite(pnp_rms) & posed[None]
    boards[posed, 3:] += np.einsum("fij,j->fi", T_rig_board[posed, :3, :3], centroid)
    return _Start(ext, boards, use, T_cam_rig, white_px, view_weight)


def _wand_start(cameras, intr, T_cam_rig, wand: WandObservations | None):
    """The wand's pixels and its ends' start points (rig frame), from the pose graph's rig.

    Returns ``(None, None)`` without a wand; otherwise ``{"pixels": (C, W, 2, 2), "length"}``
    and the linearly triangulated ends (W, 2, 3) of the W frames with both ends triangulated.
    """
    if wand is None:
        return None, None
    n_cams = len(cameras)
    if wand.image_points.shape[0] != n_cams:
        raise BundleError(f"Expected wand observations for {n_cams} cameras, got "
                          f"{wand.image_points.shape[0]}.")
    cams0 = [_camera_from(cameras[c], intr[c], T_cam_rig[c]) for c in range(n_cams)]
    ends = triangulate_linear(cams0, wand.image_points)        # (F, 2, 3)
    good = np.all(np.isfinite(ends.reshape(ends.shape[0], -1)), axis=1)
    return {"pixels": np.asarray(wand.image_points)[:, good], "length": wand.length}, ends[good]


def _reestimated_noise(problem, ext, intr, boards, wand_pts, white_px, noise_px,
                       settings: BundleSettings) -> float | None:
    """The noise (pixels) to weigh the prior against after a round, or None if it settled.

    The adjustment's own residual scale (model errors included,
    :func:`calibration.adjustment._effective_noise_px`); a change under 25 % counts as settled.
    """
    with _one_blas_thread():
        new_noise = _effective_noise_px(problem, ext, intr, boards, wand_pts, white_px,
                                        settings.loss, settings.loss_scale_px)
    if np.isfinite(new_noise) and abs(np.log(new_noise / noise_px)) > np.log(1.25):
        return max(new_noise, _MIN_NOISE_PX)
    return None


def _adjust(cameras, img, obj, excluded, intr, sig, settings: BundleSettings,
            wand: WandObservations | None, tested=None) -> _AdjustmentRound:
    """Pose graph and adjustment rounds without the views `excluded` (C, F), from the initial
    intrinsics `intr` (C, 9) and the prior's sigmas `sig` (C, 9) or None.

    Each round adjusts the views in use, re-estimates the noise the prior is weighed against
    (when ``settings.noise_px`` is None) and leaves out the views the RMS test finds
    (:func:`calibration.view_tests.rms_outliers`, in the frames `tested` (F,), default all);
    the rounds stop when neither changes, or after ``settings.max_rounds``.
    """
    s = settings
    n_cams, n_frames = img.shape[:2]
    obj_c = obj - obj.mean(axis=0)
    img_k = np.where(excluded[..., None, None], np.nan, img)
    start = _initial_state(cameras, img_k, obj, s)
    ext, boards, use = start.ext, start.boards, start.use
    estimate_noise = s.noise_px is None
    # the first round holds the intrinsics firmly (as if the detections had 1 px of noise),
    # so that views not yet found desynchronised cannot drag them; later rounds weigh the
    # prior against the noise the residuals show
    noise_px = max(_FIRST_ROUND_NOISE_PX, start.white_px) if estimate_noise else s.noise_px
    prior_center = intr.copy()
    prior = None if sig is None else (prior_center, sig / noise_px)
    wand_data, wand_pts = _wand_start(cameras, intr, start.T_cam_rig, wand)
    desync: list[tuple[int, int]] = []
    nfev = 0
    for _round in range(s.max_rounds):
        problem = _Problem(img_k, obj_c, use, n_cams, s.refine_intrinsics, {0}, wand_data,
                           s.wand_weight, prior, start.view_weight)
        x0 = problem.pack(ext, intr, boards, wand_pts)
        sol = _solve(problem, x0, ext, intr, s.loss, s.loss_scale_px, s.max_nfev,
                     warm=_round > 0)
        nfev += sol.nfev
        ext, intr, b, wp = problem.unpack(sol.x, ext, intr)
        boards[problem.frames] = b
        if wp is not None:
            wand_pts = wp
        noise_changed = False
        if estimate_noise and prior is not None:
            new_noise = _reestimated_noise(problem, ext, intr, boards, wand_pts, start.white_px,
                                           noise_px, s)
            if new_noise is not None:
                noise_px = new_noise
                prior = (prior_center, sig / noise_px)
                noise_changed = True
        bad = None
        if s.find_desynchronised:
            view_rms = _view_rms(problem, ext, intr, boards, (n_cams, n_frames))
            bad = rms_outliers(view_rms, cameras, ext, intr, obj, obj_c, img_k, use, boards,
                               s.desync_min_px, s.desync_ratio, s.min_points, frames=tested)
            bad[:, list(s.still_frames)] = False
        if bad is None or not bad.any():
            if noise_changed:
                continue
            break
        desync.extend(zip(*np.nonzero(bad)))
        use = use & ~bad
    view_noise = start.white_px if start.view_weight is None else start.white_px / start.view_weight
    return _AdjustmentRound(ext, intr, boards, use, desync, nfev, noise_px, view_noise)


def _adjust_consistent(cameras, img, obj, intr0, sig, settings: BundleSettings,
                       wand: WandObservations | None, tested=None):
    """The calibration, and again without the views the chi-square test finds inconsistent.

    Views inconsistent with the other cameras' pose of their frame
    (:func:`inconsistent_views`, when ``settings.consistency_alpha`` is set) are left out, and
    the rig is calibrated once more from the start: the RMS test's choices, made against a rig
    those views had dragged, are made again. One test, not a loop: testing the survivors again
    against the offset scale of the survivors alone would cut into consistent views.

    Returns the last :class:`_AdjustmentRound`, the views (C, F) the test left out, and the
    residual evaluations of both calibrations.
    """
    n_cams, n_frames = img.shape[:2]
    excluded = np.zeros((n_cams, n_frames), bool)
    adj = _adjust(cameras, img, obj, excluded, intr0, sig, settings, wand, tested)
    nfev = adj.n_evaluations
    if settings.find_desynchronised and settings.consistency_alpha is not None:
        obj_c = obj - obj.mean(axis=0)
        excluded = inconsistent_views(adj.ext, adj.intr, obj_c, img, adj.use, adj.boards,
                                      adj.view_noise_px, alpha=settings.consistency_alpha,
                                      frames=tested)[0]
        excluded[:, list(settings.still_frames)] = False
        if excluded.any():
            try:
                adj = _adjust(cameras, img, obj, excluded, intr0, sig, settings, wand, tested)
            except BundleError as exc:
                raise BundleError(
                    f"Without the {int(excluded.sum())} views the consistency test found "
                    f"inconsistent across cameras: {exc} Calibrate without the test "
                    "(consistency_alpha=None), or record views the cameras share in step."
                ) from exc
            nfev += adj.n_evaluations
    return adj, excluded, nfev


def _result(cameras, img, obj, adj: _AdjustmentRound, excluded, nfev: int,
            settings: BundleSettings, wand: WandObservations | None,
            t_start: float) -> BundleResult:
    """The :class:`BundleResult` of an adjustment: cameras, board poses, per-view and
    per-camera RMS, single-view RMS with the final intrinsics, and the wand's lengths."""
    n_cams, n_frames = img.shape[:2]
    centroid = obj.mean(axis=0)
    obj_c = obj - centroid
    ext, intr, boards, use = adj.ext, adj.intr, adj.boards, adj.use
    desync = sorted(set(adj.desynchronised) | set(zip(*np.nonzero(excluded))))
    problem = _Problem(img, obj_c, use, n_cams, settings.refine_intrinsics, {0}, None,
                       settings.wand_weight)
    view_rms = _view_rms(problem, ext, intr, boards, (n_cams, n_frames))
    T_cam = _transform(_rodrigues(ext[:, :3]), ext[:, 3:])
    out_cams = tuple(_camera_from(cameras[c], intr[c], T_cam[c]) for c in range(n_cams))
    pnp_final = np.full((n_cams, n_frames), np.nan)
    for c in range(n_cams):
        pnp_final[c] = single_view_poses(out_cams[c], img[c], obj,
                                         min_points=settings.min_points)[1]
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
    names = [c.name for c in cameras]
    desync_named = tuple(sorted((names[c], int(f)) for c, f in desync))
    return BundleResult(
        cameras=out_cams, T_rig_board=T_rb, view_rms_px=view_rms, pnp_rms_px=pnp_final,
        rms_px=rms_cam, views_used=use.sum(axis=1), desynchronised=desync_named,
        wand_lengths=wand_lengths, n_iterations=nfev, seconds=time.perf_counter() - t_start,
        noise_px=float(adj.noise_px))


def bundle_adjust(cameras, image_points, object_points, *, wand: WandObservations | None = None,
                  settings: BundleSettings | None = None, still_frames=(), **options) -> BundleResult:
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
    wand : WandObservations, optional
        Wand frames to include; each adds the two ends (rig frame) as unknowns, their
        reprojection residuals, and ``wand_weight * (|A - B| - length)``.
    settings : BundleSettings, optional
        The adjustment's options (default: ``BundleSettings()``).
    still_frames : sequence of int
        Frames of a board that did not move (a floor board's stills, one view per camera):
        the desynchronisation tests never leave their views out, since a still board cannot
        be caught at another instant (module notes, step 6).
    **options
        Fields of :class:`BundleSettings` to change, e.g. ``refine_intrinsics=False``,
        ``consistency_alpha=0.01``, ``noise_px=0.3``.

    Returns
    -------
    BundleResult

    Raises
    ------
    BundleError
        A camera has no usable view or shares none with the others (named in the message).
    TypeError
        An option that is not a field of :class:`BundleSettings`.
    """
    t_start = time.perf_counter()
    settings = BundleSettings.of(settings, **options)
    cameras = tuple(cameras)
    img, obj = _checked_inputs(image_points, object_points)
    intr0 = np.stack([intrinsic_vector(c) for c in cameras])
    sig = _prior_sigma(settings, intr0)
    tested = np.ones(img.shape[1], bool)
    tested[np.asarray(still_frames, dtype=int)] = False
    adj, excluded, nfev = _adjust_consistent(cameras, img, obj, intr0, sig, settings, wand, tested)
    return _result(cameras, img, obj, adj, excluded, nfev, settings, wand, t_start)
