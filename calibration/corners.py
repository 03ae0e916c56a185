"""Sub-pixel refinement of board corners by a saddle-point fit.

Conventions (see docs/conventions.md)
-------------------------------------
Pixels are ``(x, y) = (column, row)`` with the origin at the centre of the top-left
pixel, as OpenCV. NaN in an initial corner means "no estimate" and gives NaN out.

Method
------
Around an X-junction of a chessboard (two straight edges crossing), the blurred image is
point-symmetric about the junction: ``I(c + d) = I(c - d)``. A quadratic surface
``f(u) = a u_x^2 + b u_x u_y + c u_y^2 + d u_x + e u_y + g`` fitted by weighted least squares,
with weights symmetric about the current estimate, has zero linear terms exactly when the
estimate is the junction, and its stationary point is then the junction. So the junction is the fixed point of "fit the quadratic, move to its saddle
point, re-centre the window" (Lucchese & Mitra 2002, "Using saddle points for subpixel feature
detection in camera calibration targets"; Chen & Zhang 2005). It is exact for any
symmetric blur and any perspective (edges stay straight), unlike the gradient-orthogonality
condition of ``cv2.cornerSubPix``, which the nearby edges of ChArUco markers pull off the
corner by about 0.2 px on small squares.

The window is a parallelogram spanned by the board's local axes in the image (the columns
of a per-corner 2 x 2 matrix, pixels per window half-width), so that it covers the same
part of the board at any tilt and keeps marker edges out. The fit uses the pixels
themselves (no interpolation, whose phase-dependent error would break the symmetry), each
weighted by a smooth cos^2 taper of its window coordinates, on a lightly smoothed image:
with a band-limited image and a smooth weight the weighted sums over pixel centres equal
their continuous integrals closely, so the symmetry argument holds. All corners are
fitted at once (batched 6 x 6 normal equations); there is no Python loop over corners.

Uneven ink and lighting
-----------------------
A printed corner is two levels, ink and paper, and neither is flat on a real print: toner
density drifts across each square (on OpenCV's ChArUco tutorial photos the black squares
brighten by 3-4 grey levels per square, the same way in the board's frame in all four
views) and the lighting has its own slope. A slope ``g`` of the mean of the two levels adds
a linear term to the window, which the fit reads as a shift of about
``g * half_width**2 / (2.6 contrast)`` (the cos^2 taper, sharp edges), of opposite sign at the two colourings of a
chessboard corner (the saddle's sign flips, the slope does not): no lens or pose can absorb
that. So after a first fit the ink and the paper each get a plane (pixels well inside the
two dark and the two bright quadrants, more than two blur widths from the fitted edges,
with smooth weights), the slope of their mean is pooled over all corners (median, in window
units: a slope per corner would be as noisy as the fit itself, and the print's and the
lighting's slopes vary little over a board), subtracted from the samples, and the fit is
iterated again. A difference of the two slopes (contrast varying) moves every corner the
same way in the board's frame, as a shift of the board's origin would, which the pose
absorbs; it is left alone. With even lighting the pooled slope is zero up to noise. Windows
with too few flat pixels (small squares, where the shift, growing with the window's area, is
small anyway) do not count, and fewer than four counting corners skip the second pass.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from calibration.images import to_grey
from kinematics.validation import MarkerlabError, check_shape

__all__ = ["refine_saddle"]

#: Fewest corners whose level slopes are pooled for the second pass (see the module notes).
MIN_POOLED = 4
#: :func:`calibration.images.to_grey` under its former name here.
to_gray = to_grey


def _taper(u: np.ndarray) -> np.ndarray:
    """Window weights at window coordinates `u` (..., 2): a smooth separable bump,
    cos^2 in each coordinate, zero outside [-1, 1]^2 and with a continuous slope there."""
    inside = np.all(np.abs(u) < 1.0, axis=-1)
    w = (np.cos(0.5 * np.pi * u[..., 0]) * np.cos(0.5 * np.pi * u[..., 1])) ** 2
    return np.where(inside, w, 0.0)


def _fit(gray, c, idx, box, Jinv):
    """Samples, window coordinates, weights of the windows of corners `idx` at `c[idx]`."""
    h, w_img = gray.shape
    base = np.round(c[idx])                                                # (k, 2)
    px = base[:, None, :] + box[None]                                      # (k, N, 2) pixel centres
    xi = np.clip(px[..., 0], 0, w_img - 1).astype(np.intp)
    yi = np.clip(px[..., 1], 0, h - 1).astype(np.intp)
    samples = gray[yi, xi].astype(np.float64)                              # (k, N)
    u = (px - c[idx, None, :]) @ Jinv[idx].transpose(0, 2, 1)              # (k, N, 2) window coords
    return samples, u, _taper(u)


def _quadratic(samples, u, wts):
    """Weighted least-squares coefficients (k, 6) of ``a ux^2 + b ux uy + c uy^2 + d ux +
    e uy + g`` and whether the normal equations were regular (k,)."""
    ux, uy = u[..., 0], u[..., 1]
    A = np.stack([ux * ux, ux * uy, uy * uy, ux, uy, np.ones_like(ux)], axis=-1)  # (k, N, 6)
    Aw = A * wts[..., None]
    AwT = Aw.transpose(0, 2, 1)
    M = AwT @ A                                                            # (k, 6, 6)
    rhs = (AwT @ samples[..., None])[..., 0]                               # (k, 6)
    good = np.abs(np.linalg.det(M)) > 1e-12 * np.einsum("kii->k", M) ** 6
    coef = np.zeros((len(samples), 6))
    coef[good] = np.linalg.solve(M[good], rhs[good][..., None])[..., 0]
    return coef, good


def _ramp(x):
    """0 below 0, 1 above 1, a smooth step between (continuous slope)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _level_planes(samples, u, wts, coef, Jinv, edge_px):
    """Planes ``level + slope . u`` (k, 2, 3: ink, paper; constant and two slopes) fitted
    to the pixels of the dark and of the bright quadrants of each window, and the weight
    (k, 2) behind each. The quadrants are those of the fitted saddle, whose zero lines are
    the edges; pixels within `edge_px` pixels of an edge are left out, those beyond twice
    that kept, with a smooth step between so that the weights stay band-limited like the
    image. The weights are returned as a fraction of the window's."""
    a, b, cc = coef[:, 0], coef[:, 1], coef[:, 2]
    # zero lines of a ux^2 + b ux uy + c uy^2 = l1 (e1.u)^2 + l2 (e2.u)^2, l1 > 0 > l2
    lam, vec = np.linalg.eigh(np.stack([np.stack([a, 0.5 * b], -1),
                                        np.stack([0.5 * b, cc], -1)], -2))
    l2, l1 = lam[:, 0], lam[:, 1]
    e2, e1 = vec[:, :, 0], vec[:, :, 1]
    r1 = np.sqrt(np.maximum(l1, 0.0))[:, None]
    r2 = np.sqrt(np.maximum(-l2, 0.0))[:, None]
    n1, n2 = r1 * e1 - r2 * e2, r1 * e1 + r2 * e2                          # q = (n1.u)(n2.u)
    n1 /= np.maximum(np.linalg.norm(n1, axis=1, keepdims=True), 1e-300)
    n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-300)
    # pixel distance to the line n.u = 0 is |n.u| / |J^-T n|
    t1 = np.einsum("knj,kj->kn", u, n1)
    t2 = np.einsum("knj,kj->kn", u, n2)
    g1 = np.linalg.norm(np.einsum("kji,kj->ki", Jinv, n1), axis=1)[:, None] * edge_px
    g2 = np.linalg.norm(np.einsum("kji,kj->ki", Jinv, n2), axis=1)[:, None] * edge_px
    away = _ramp(np.abs(t1) / g1 - 1.0) * _ramp(np.abs(t2) / g2 - 1.0)
    bright = t1 * t2 > 0.0
    P = np.concatenate([np.ones_like(u[..., :1]), u], axis=-1)             # (k, N, 3)
    planes = np.zeros((len(samples), 2, 3))
    weight = np.zeros((len(samples), 2))
    for j, side in enumerate((~bright, bright)):
        w = wts * away * side
        Pw = P * w[..., None]
        M = Pw.transpose(0, 2, 1) @ P                                      # (k, 3, 3)
        rhs = (Pw.transpose(0, 2, 1) @ samples[..., None])[..., 0]
        good = np.linalg.det(M) > 1e-9 * np.maximum(np.einsum("kii->k", M), 1e-300) ** 3
        planes[good, j] = np.linalg.solve(M[good], rhs[good][..., None])[..., 0]
        weight[:, j] = np.where(good, w.sum(axis=1), 0.0) / np.maximum(wts.sum(axis=1), 1e-300)
    return planes, weight


def refine_saddle(image, corners, axes, *, sigma: float = 1.0,
                  max_iterations: int = 20, tol_px: float = 1e-3,
                  max_shift: float = 1.0, min_contrast: float = 4.0,
                  even_levels: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Refine corner estimates to the saddle point of the local image intensity.

    Parameters
    ----------
    image : ndarray of shape (H, W), (H, W, 3) or (H, W, 4)
        The image the corners were found in (grey or BGR(A); made 8-bit grey by
        :func:`calibration.images.to_grey`).
    corners : array_like of shape (K, 2)
        Initial corner estimates, pixels (origin at the centre of the top-left pixel).
        NaN rows are returned as NaN and not ok.
    axes : array_like of shape (K, 2, 2) or (K,) or scalar
        Window half-axes per corner, pixels: column 0 is the image vector from the corner
        to the window's edge along the board's x, column 1 along its y (from a local
        homography). A scalar or (K,) array is an axis-aligned square of that half-width.
        The window should stay inside the region around the corner that holds only the two
        crossing edges (for ChArUco, the gap between the corner and the markers' borders).
    sigma : float
        Standard deviation (pixels) of the Gaussian smoothing applied before the fit; 0
        disables it.
    max_iterations : int
        Re-centring iterations (of each of the two passes).
    tol_px : float
        Stop once no corner moves by more than this (pixels).
    max_shift : float
        A corner whose total move exceeds `max_shift` window half-widths, or whose fitted
        surface is not a saddle, is not ok.
    min_contrast : float
        Smallest saddle strength ``sqrt(b^2 / 4 - a c)`` (grey levels per squared window
        half-width) that counts as a corner; flat or noise-only windows fall below it.
    even_levels : bool
        Take out the slope of the mean of the ink and paper levels (pooled over the
        corners, in window units) and fit again (see the module notes); False is the plain
        fit, which assumes both levels flat over each window. The second pass costs about
        as much as the first.

    Returns
    -------
    refined : ndarray of shape (K, 2)
        Refined corners, pixels; the initial estimate where not ok, NaN where the input is NaN.
    ok : ndarray of shape (K,), bool
        The fit converged to a saddle within `max_shift` of the start.
    """
    gray = to_grey(image)
    c0 = check_shape(corners, "(K, 2)", "corners")
    K = len(c0)
    J = np.asarray(axes, dtype=np.float64)
    if J.ndim <= 1:
        J = np.broadcast_to(J, (K,))[:, None, None] * np.eye(2)
    J = check_shape(J, "(K, 2, 2)", "axes")
    if len(J) != K:
        raise MarkerlabError(f"Expected one window per corner ({K}), got {len(J)} in `axes`.")
    Jinv = np.linalg.inv(np.where(np.isfinite(J), J, np.eye(2)))
    finite = np.all(np.isfinite(c0), axis=1) & np.all(np.isfinite(J), axis=(1, 2))
    # pixel box holding every window: half-size = largest extent of any window
    extent = np.abs(J).sum(axis=2)                         # (K, 2) half-extent in x, y (px)
    R = int(np.ceil(np.max(extent[finite], initial=1.0))) + 1
    # smooth only the part of the image around the corners (plus the blur's reach)
    origin = np.zeros(2)
    if finite.any():
        pad = R + int(np.ceil(4 * sigma)) + 2 + int(np.ceil(max_shift * np.max(extent[finite])))
        lo = np.maximum(np.floor(c0[finite].min(axis=0)) - pad, 0).astype(int)
        hi = np.minimum(np.ceil(c0[finite].max(axis=0)) + pad + 1,
                        [gray.shape[1], gray.shape[0]]).astype(int)
        if np.all(hi > lo):
            gray = gray[lo[1]:hi[1], lo[0]:hi[0]]
            origin = lo.astype(np.float64)
    gray = gray.astype(np.float32)
    if sigma > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), sigma)
    c0 = c0 - origin
    d = np.arange(-R, R + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    box = np.stack([dx.ravel(), dy.ravel()], axis=-1).astype(np.float64)   # (N, 2)
    c = np.where(finite[:, None], c0, 0.0)
    saddle = np.zeros(K, dtype=bool)
    coef_all = np.zeros((K, 6))
    slope = None           # (2,) pooled slope of the mean level, grey per window half-width
    for pass_ in range(2 if even_levels else 1):
        active = finite & (saddle if pass_ else True)
        for _ in range(max_iterations):
            if not active.any():
                break
            idx = np.flatnonzero(active)
            samples, u, wts = _fit(gray, c, idx, box, Jinv)
            if slope is not None:
                samples = samples - u @ slope
            coef, good = _quadratic(samples, u, wts)
            a, b, cc, dd, e, _g = coef.T
            det = 4.0 * a * cc - b * b
            is_saddle = good & (det < -4.0 * min_contrast ** 2)
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (-2.0 * cc * dd + b * e) / det
                sy = (b * dd - 2.0 * a * e) / det
            step_u = np.stack([sx, sy], axis=-1)
            step_u = np.where(is_saddle[:, None] & np.isfinite(step_u), step_u, 0.0)
            # damp: never step further than half a window at once
            norm = np.linalg.norm(step_u, axis=1)
            step_u *= np.minimum(1.0, 0.5 / np.maximum(norm, 1e-300))[:, None]
            step_px = (J[idx] @ step_u[..., None])[..., 0]
            c[idx] += step_px
            saddle[idx] = is_saddle
            coef_all[idx] = coef
            moved = np.linalg.norm(step_px, axis=1)
            active[idx] = is_saddle & (moved > tol_px)
        if pass_ == 0 and even_levels:
            slope = _pooled_slope(gray, c, finite & saddle, box, Jinv, J, coef_all, sigma)
            if slope is None:
                break
    half = np.sqrt(np.abs(np.linalg.det(J)))
    shift = np.linalg.norm(c - np.where(finite[:, None], c0, 0.0), axis=1)
    ok = finite & saddle & (shift <= max_shift * half)
    refined = np.where(ok[:, None], c, c0) + origin
    refined[~finite] = np.nan
    return refined, ok


def _pooled_slope(gray, c, use, box, Jinv, J, coef, sigma):
    """The slope (2,) of the mean of the ink and paper levels, window units, pooled (median)
    over the corners in `use`; None when fewer than `MIN_POOLED` corners give both planes."""
    idx = np.flatnonzero(use)
    if len(idx) == 0:
        return None
    samples, u, wts = _fit(gray, c, idx, box, Jinv)
    # pixels within 2 blur widths of an edge (image blur ~0.7 px and the smoothing) left out,
    # those beyond 4 kept: the levels are flat there
    planes, weight = _level_planes(samples, u, wts, coef[idx], Jinv[idx],
                                   2.0 * math.sqrt(sigma ** 2 + 0.5))
    # windows too small to hold flat pixels on both levels do not count; one corner's or a
    # few corners' slopes would add more noise than they take bias out
    ok = np.all(weight > 0.05, axis=1) & (planes[:, 1, 0] > planes[:, 0, 0])
    if ok.sum() < MIN_POOLED:
        return None
    return np.median(0.5 * (planes[ok, 0, 1:] + planes[ok, 1, 1:]), axis=0)
