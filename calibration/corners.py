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
"""

from __future__ import annotations

import cv2
import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = ["refine_saddle", "to_gray"]


def to_gray(image) -> np.ndarray:
    """The image as a single-channel uint8 array (BGR or BGRA colour is converted).

    Parameters
    ----------
    image : ndarray of shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
        8-bit, 16-bit or float (0..1 or 0..255) image.

    Returns
    -------
    ndarray of shape (H, W), uint8
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype != np.uint8:
            img = _as_uint8(img)
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    if img.ndim != 2:
        raise MarkerlabError(
            f"Expected an image of shape (H, W) or (H, W, 3), got {img.shape}. "
            "Pass one video frame at a time (a (n_frames, H, W, 3) stack is a list of frames).")
    return np.ascontiguousarray(_as_uint8(img))


def _as_uint8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if img.dtype == bool:
        return img.astype(np.uint8) * 255
    f = np.asarray(img, dtype=np.float64)
    finite = f[np.isfinite(f)]
    scale = 255.0 if finite.size and finite.max() <= 1.0 else 1.0
    return np.clip(np.nan_to_num(f) * scale + 0.5, 0, 255).astype(np.uint8)


def _taper(u: np.ndarray) -> np.ndarray:
    """Window weights at window coordinates `u` (..., 2): a smooth separable bump,
    cos^2 in each coordinate, zero outside [-1, 1]^2 and with a continuous slope there."""
    inside = np.all(np.abs(u) < 1.0, axis=-1)
    w = (np.cos(0.5 * np.pi * u[..., 0]) * np.cos(0.5 * np.pi * u[..., 1])) ** 2
    return np.where(inside, w, 0.0)


def refine_saddle(image, corners, axes, *, sigma: float = 1.0,
                  max_iterations: int = 20, tol_px: float = 1e-3,
                  max_shift: float = 1.0, min_contrast: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Refine corner estimates to the saddle point of the local image intensity.

    Parameters
    ----------
    image : ndarray of shape (H, W) or (H, W, 3)
        The image the corners were found in.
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
        Re-centring iterations.
    tol_px : float
        Stop once no corner moves by more than this (pixels).
    max_shift : float
        A corner whose total move exceeds `max_shift` window half-widths, or whose fitted
        surface is not a saddle, is not ok.
    min_contrast : float
        Smallest saddle strength ``sqrt(b^2 / 4 - a c)`` (grey levels per squared window
        half-width) that counts as a corner; flat or noise-only windows fall below it.

    Returns
    -------
    refined : ndarray of shape (K, 2)
        Refined corners, pixels; the initial estimate where not ok, NaN where the input is NaN.
    ok : ndarray of shape (K,), bool
        The fit converged to a saddle within `max_shift` of the start.
    """
    gray = to_gray(image)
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
    h, w_img = gray.shape
    c = np.where(finite[:, None], c0, 0.0)
    active = finite.copy()
    saddle = np.zeros(K, dtype=bool)
    for _ in range(max_iterations):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        base = np.round(c[idx])                                            # (k, 2)
        px = base[:, None, :] + box[None]                                  # (k, N, 2) pixel centres
        xi = np.clip(px[..., 0], 0, w_img - 1).astype(np.intp)
        yi = np.clip(px[..., 1], 0, h - 1).astype(np.intp)
        samples = gray[yi, xi].astype(np.float64)                          # (k, N)
        u = (px - c[idx, None, :]) @ Jinv[idx].transpose(0, 2, 1)          # (k, N, 2) window coords
        wts = _taper(u)                                                    # (k, N)
        ux, uy = u[..., 0], u[..., 1]
        A = np.stack([ux * ux, ux * uy, uy * uy, ux, uy, np.ones_like(ux)], axis=-1)  # (k, N, 6)
        Aw = A * wts[..., None]
        AwT = Aw.transpose(0, 2, 1)
        M = AwT @ A                                                        # (k, 6, 6)
        rhs = (AwT @ samples[..., None])[..., 0]                           # (k, 6)
        good = np.abs(np.linalg.det(M)) > 1e-12 * np.einsum("kii->k", M) ** 6
        coef = np.zeros((len(idx), 6))
        coef[good] = np.linalg.solve(M[good], rhs[good][..., None])[..., 0]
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
        moved = np.linalg.norm(step_px, axis=1)
        active[idx] = is_saddle & (moved > tol_px)
    half = np.sqrt(np.abs(np.linalg.det(J)))
    shift = np.linalg.norm(c - np.where(finite[:, None], c0, 0.0), axis=1)
    ok = finite & saddle & (shift <= max_shift * half)
    refined = np.where(ok[:, None], c, c0) + origin
    refined[~finite] = np.nan
    return refined, ok
