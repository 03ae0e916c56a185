"""Tests of board views against the other cameras' views of the same frame.

Unsynchronised webcams catch a moving board at slightly different instants: such a view fits
well alone but not against the board pose the other cameras agree on. Two tests find them,
both run by :func:`calibration.bundle.bundle_adjust`:

- **The RMS test** (:func:`rms_outliers`, every round of the adjustment). A frame is
  inconsistent when one of its views fits the adjusted board pose with an RMS above both
  ``desync_min_px`` and ``desync_ratio`` times its own single-view PnP RMS. With three or more
  views the culprit is the view whose removal leaves the others consistent (leave-one-out
  board fits, batched over frames); when none stands out, or with two views, all the frame's
  views go.
- **The chi-square test** (:func:`inconsistent_views`, optional: ``consistency_alpha``). Each
  view is tested against the board pose of its frame's other views alone, with a Gaussian
  noise model fitted to the views (white noise, one offset per view, the uncertainty of the
  others' pose) and a Bonferroni bound over the views tested.

Both take the cameras and board poses as parameter vectors: per camera a rotation vector and
translation ``ext`` (6,) (``x_cam = R x_rig + t``) and intrinsics ``intr`` (9,) in
:data:`calibration.pose_graph.INTRINSIC_NAMES` order; per frame a board pose (6,), rotation
vector and the position of the board's centroid in the rig frame, for board points given
about their centroid. Pixels ``(x, y)`` = (column, row), origin at the centre of the top-left
pixel; NaN marks an unseen point (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.pose_graph import (
    _camera_from,
    _project_normalised,
    _rodrigues,
    single_view_poses,
)

__all__ = [
    "board_pixels",
    "board_pixels_jacobian",
    "fit_board_poses",
    "inconsistent_views",
    "rms_outliers",
    "view_offsets",
]


def board_pixels(ext_c, intr_c, obj_c, boards):
    """The board's points as one camera sees them, for board poses given as vectors.

    Parameters
    ----------
    ext_c, intr_c : ndarray of shape (6,) and (9,)
        The camera's parameter vectors (module notes).
    obj_c : ndarray of shape (P, 3)
        The board's points about their centroid, metres.
    boards : ndarray of shape (F, 6)
        Board poses: rotation vector and the centroid's position in the rig frame (metres).

    Returns
    -------
    ndarray of shape (F, P, 2)
        Pixels (OpenCV's model with distortion); a point behind the camera is projected as
        if 1e-9 m in front of it (finite, far off).
    """
    R = _rodrigues(boards[:, :3])
    X = np.einsum("fij,pj->fpi", R, obj_c) + boards[:, None, 3:]
    Xc = X @ _rodrigues(ext_c[:3]).T + ext_c[3:]
    z = np.where(Xc[..., 2] > 1e-9, Xc[..., 2], 1e-9)
    return _project_normalised(Xc[..., 0] / z, Xc[..., 1] / z, intr_c)


def fit_board_poses(ext, intr, obj_c, img, mask, boards0, frames, iterations: int = 6):
    """Board poses fitted to the views of some cameras, the cameras fixed.

    Gauss-Newton (normal equations damped by 1e-9), batched over frames, with a
    finite-difference Jacobian of the six pose parameters; least squares in pixels.

    Parameters
    ----------
    ext, intr : ndarray of shape (C, 6) and (C, 9)
        The cameras' parameter vectors (module notes).
    obj_c : ndarray of shape (P, 3)
        The board's points about their centroid, metres.
    img : ndarray of shape (C, F, P, 2)
        Detected pixels, NaN unseen.
    mask : ndarray of bool, shape (C, F)
        The views to fit to.
    boards0 : ndarray of shape (F, 6)
        Start poses (rotation vector, centroid position in the rig frame, metres).
    frames : ndarray of bool, shape (F,)
        The frames to fit; each needs views in `mask` that pin its pose.
    iterations : int
        Gauss-Newton steps.

    Returns
    -------
    ndarray of shape (F, 6)
        `boards0` with the poses of `frames` fitted.
    """
    b = boards0.copy()
    idx = np.flatnonzero(frames)
    sub = b[idx]
    m = mask[:, idx]                                                # (C, n)

    def residual(bb):
        r = np.stack([board_pixels(ext[c], intr[c], obj_c, bb) - img[c, idx]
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
        yield k, test, others, fit_board_poses(ext, intr, obj_c, img, others, boards, test)


def view_offsets(ext, intr, obj_c, img, use, boards, camera: int, *, min_others: int = 2):
    """One camera's detections against the board poses the other cameras' views give.

    A desynchronised camera catches a moving board at other instants than the rest of the
    rig: its views are displaced against the board pose the others agree on, by offsets its
    own calibration residuals (over the views kept) do not show. Each detected view of
    `camera` in a frame with at least `min_others` used views of other cameras is compared
    with the board pose fitted to those views alone (:func:`fit_board_poses`, cameras fixed),
    whether the view was used or left out.

    Parameters
    ----------
    ext, intr : ndarray of shape (C, 6) and (C, 9)
        The cameras' parameter vectors (module notes).
    obj_c : ndarray of shape (P, 3)
        The board's points about their centroid, metres.
    img : ndarray of shape (C, F, P, 2)
        Detected pixels, NaN unseen.
    use : ndarray of bool, shape (C, F)
        The views in the adjustment.
    boards : ndarray of shape (F, 6)
        Board poses to start the fits from (rotation vector, centroid position, metres).
    camera : int
        The camera tested.
    min_others : int
        Fewest used views of other cameras a frame needs.

    Returns
    -------
    ndarray of shape (n_views, P, 2)
        Detected minus predicted pixels of each tested view, pixels; NaN where unseen.
    """
    others = use.copy()
    others[camera] = False
    test = (np.isfinite(img[camera, ..., 0]).sum(axis=-1) >= 4) & (others.sum(axis=0) >= min_others)
    if not test.any():
        return np.zeros((0,) + img.shape[2:])
    b = fit_board_poses(ext, intr, obj_c, img, others, boards, test)
    idx = np.flatnonzero(test)
    return img[camera, idx] - board_pixels(ext[camera], intr[camera], obj_c, b[idx])


def board_pixels_jacobian(ext_c, intr_c, obj_c, boards, h: float = 1e-6):
    """:func:`board_pixels` and its Jacobian with respect to the board poses.

    Parameters
    ----------
    ext_c, intr_c, obj_c, boards
        As :func:`board_pixels`.
    h : float
        Forward-difference step of each pose parameter (radians, metres).

    Returns
    -------
    pixels : ndarray of shape (F, P, 2)
    jacobian : ndarray of shape (F, P, 2, 6)
        Pixels per unit of each pose parameter (forward differences).
    """
    p0 = board_pixels(ext_c, intr_c, obj_c, boards)
    J = np.stack([(board_pixels(ext_c, intr_c, obj_c, boards + h * np.eye(6)[j]) - p0) / h
                  for j in range(6)], axis=-1)
    return p0, J


def inconsistent_views(ext, intr, obj_c, img, use, boards, white_px, *,
                       alpha: float = 0.01, refits: int = 4, frames=None):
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
    frames : ndarray of bool, shape (F,), optional
        The frames whose views are tested (default all): a board that did not move (a floor
        board's stills) cannot be caught at another instant, and is not.

    Returns
    -------
    bad : ndarray of bool, shape (C, F)
    s_px : float
        The fitted offset scale (per coordinate), pixels; NaN when no view could be tested.
    """
    tests = _tested_views(ext, intr, obj_c, img, use, boards, white_px, frames)
    bad = np.zeros(use.shape, bool)
    if tests is None:
        return bad, float("nan")
    bound = alpha / len(tests.d)
    log_s2, p = _offset_scale(tests, bound, refits)
    for f in np.unique(tests.cf[:, 1]):
        rows = np.flatnonzero(tests.cf[:, 1] == f)
        worst = rows[np.argmin(p[rows])]
        if p[worst] < bound:
            flag = rows if rows.size == 2 else [worst]
            bad[tests.cf[flag, 0], f] = True
    return bad, float(np.sqrt(np.exp(log_s2)))


@dataclass(frozen=True)
class _ViewTests:
    """The T views tested by :func:`inconsistent_views`, each against the board pose of its
    frame's other views, stacked over tests (pixels; P board points, C cameras).

    d : (T, 2P) residuals against that pose, 0 where unseen; J : (T, 2P, 6) their Jacobian
    with respect to the pose; mask : (T, 2P) 1 where seen; A : (T, 2P, 2) spreads a view's
    offset over its seen coordinates; G : (T, C, 6, 6) and aa : (T, C, 6, 6) each other
    view's normal block and the outer product of its summed Jacobian; n_u : (T, C) its
    points; w2 : (T,) and w2_u : (T, C) the white noise variances of the tested and the other
    views; cf : (T, 2) the tested (camera, frame).
    """

    d: np.ndarray
    J: np.ndarray
    mask: np.ndarray
    A: np.ndarray
    G: np.ndarray
    aa: np.ndarray
    n_u: np.ndarray
    w2: np.ndarray
    w2_u: np.ndarray
    cf: np.ndarray

    @property
    def n_points(self) -> np.ndarray:
        """Points seen (T,) of each tested view."""
        return self.mask.sum(axis=1) / 2.0


def _camera_tests(k, test, others, b_k, ext, intr, obj_c, img, seen_all, w2_view):
    """The rows of :class:`_ViewTests` of camera k's views in `test` (F,), against the board
    poses `b_k` (F, 6) fitted to the `others` (C, F) views; a dict of the fields."""
    n_cams = len(ext)
    b_k = b_k[test]
    idx = np.flatnonzero(test)
    p0, J = board_pixels_jacobian(ext[k], intr[k], obj_c, b_k)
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
        Ju = np.where(mu[..., None, None], board_pixels_jacobian(ext[u], intr[u], obj_c, b_k)[1],
                      0.0)
        G[:, u] = np.einsum("tpci,tpcj->tij", Ju, Ju)
        a[:, u] = Ju.sum(axis=1)
        n[:, u] = mu.sum(axis=1)
        w2[:, u] = w2_view[u, idx]
    return {"d": d.reshape(idx.size, -1), "J": J.reshape(idx.size, -1, 6),
            "mask": np.repeat(m, 2, axis=1), "G": G, "aa": np.einsum("tcki,tckj->tcij", a, a),
            "n_u": n, "w2": np.concatenate([w2_view[k, idx][:, None], w2], axis=1),
            "cf": np.stack([np.full(idx.size, k), idx], axis=1)}


def _tested_views(ext, intr, obj_c, img, use, boards, white_px, frames=None) -> _ViewTests | None:
    """Every used view of a frame (of `frames` (F,), default all) seen by two or more cameras,
    against the board pose of the frame's other views (leave-one-out fits, cameras fixed);
    None when there is none."""
    n_pts = img.shape[2]
    w2_view = np.broadcast_to(np.asarray(white_px, dtype=np.float64) ** 2, use.shape)
    multi = use.sum(axis=0) >= 2
    if frames is not None:
        multi &= np.asarray(frames, bool)
    seen_all = np.isfinite(img[..., 0]) & use[..., None]             # (C, F, P)
    rows = [_camera_tests(k, test, others, b_k, ext, intr, obj_c, img, seen_all, w2_view)
            for k, test, others, b_k in _leave_one_out(ext, intr, obj_c, img, use, boards, multi)]
    if not rows:
        return None
    cat = {key: np.concatenate([r[key] for r in rows]) for key in rows[0]}
    mask = cat["mask"].astype(np.float64)                             # (T, 2P)
    w2_all = cat["w2"]
    return _ViewTests(
        d=cat["d"], J=cat["J"], mask=mask,
        # A spreads a view's offset over its points' (x, y) coordinates
        A=np.tile(np.eye(2), (n_pts, 1))[None] * mask[..., None],       # (T, 2P, 2)
        G=cat["G"], aa=cat["aa"], n_u=cat["n_u"],
        w2=w2_all[:, 0], w2_u=w2_all[:, 1:],                           # the view's, the others'
        cf=cat["cf"])


def _covariance(t: _ViewTests, s2: float) -> np.ndarray:
    """Covariance (T, 2P, 2P) of each tested view's residuals at offset variance `s2`: white
    noise, the shared offset, and the other views' pose uncertainty; unseen rows are 1."""
    # the others' information: (G - s2 / (w2 + n s2) a^T a) / w2 per view (Woodbury)
    info = np.sum((t.G - (s2 / (t.w2_u + t.n_u * s2))[..., None, None] * t.aa)
                  / t.w2_u[..., None, None], axis=1)
    P = np.linalg.inv(info + 1e-12 * np.eye(6))
    S = (t.w2[:, None, None] * t.mask[:, :, None] * np.eye(t.mask.shape[1])
         + s2 * t.A @ np.swapaxes(t.A, 1, 2)
         + t.J @ P @ np.swapaxes(t.J, 1, 2))
    return S + (1.0 - t.mask)[:, :, None] * np.eye(t.mask.shape[1])    # unseen rows: 1


def _chi_square(t: _ViewTests, s2: float):
    """Each tested view's chi-square statistic (T,) and log-determinant (T,) at `s2`."""
    S = _covariance(t, s2)
    q = np.einsum("ti,ti->t", t.d, np.linalg.solve(S, t.d[..., None])[..., 0])
    return q, np.linalg.slogdet(S)[1]


def _offset_scale(t: _ViewTests, bound: float, refits: int):
    """The maximum likelihood log offset variance over the views within `bound`, refitted
    without those beyond it (`refits` times at most), and each view's chi-square p (T,)."""
    from scipy.optimize import minimize_scalar
    from scipy.stats import chi2

    def nll(log_s2, subset):
        q, logdet = _chi_square(t, np.exp(log_s2))
        return 0.5 * float(np.sum((logdet + q)[subset]))

    subset = np.ones(len(t.d), bool)
    for _ in range(refits):
        log_s2 = minimize_scalar(nll, bounds=(np.log(1e-6), np.log(25.0)), args=(subset,),
                                 method="bounded").x
        p = chi2.sf(_chi_square(t, np.exp(log_s2))[0], 2.0 * t.n_points)
        keep = p >= bound
        if np.array_equal(keep, subset):
            break
        subset = keep
    return log_s2, p


def rms_outliers(view_rms, cameras, ext, intr, obj, obj_c, img, use, boards,
                 desync_min_px: float, desync_ratio: float, min_points: int, *,
                 frames=None) -> np.ndarray:
    """Views (C, F) of frames where a view fits the joint board pose much worse than alone.

    Parameters
    ----------
    view_rms : ndarray of shape (C, F)
        Reprojection RMS of each view against the adjusted board pose, pixels; NaN where the
        view is not in the adjustment.
    cameras : sequence of Camera
        The cameras (their names and models; intrinsics from `intr`).
    ext, intr : ndarray of shape (C, 6) and (C, 9)
        The adjusted cameras' parameter vectors (module notes).
    obj, obj_c : ndarray of shape (P, 3)
        The board's points in its own frame, and about their centroid, metres.
    img : ndarray of shape (C, F, P, 2)
        Detected pixels, NaN unseen.
    use : ndarray of bool, shape (C, F)
        The views in the adjustment.
    boards : ndarray of shape (F, 6)
        Adjusted board poses (module notes).
    desync_min_px, desync_ratio : float
        A view is suspect when its RMS is above ``desync_min_px`` (pixels) and above
        ``desync_ratio`` times the RMS of its own single-view PnP fit.
    min_points : int
        Fewest points of a view for its single-view fit.
    frames : ndarray of bool, shape (F,), optional
        The frames tested (default all): a board that did not move (a floor board's stills)
        cannot be caught at another instant, and its views are never left out.

    Returns
    -------
    ndarray of bool, shape (C, F)
        The views to leave out: the culprit of each inconsistent frame, or all its views
        when the leave-one-out fits cannot tell (module notes).
    """
    n_cams, n_frames = use.shape
    # a frame is inconsistent when one of its views fits the joint board pose much worse
    # than it fits alone
    multi = use.sum(axis=0) >= 2
    if frames is not None:
        multi &= np.asarray(frames, bool)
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
                d = board_pixels(ext[j], intr[j], obj_c, b_k[test]) - img[j, test]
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
