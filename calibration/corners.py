"""Sub-pixel refinement of board corners by a saddle-point fit.

Conventions (see docs/conventions.md)
-------------------------------------
Pixels are ``(x, y) = (column, row)`` with the origin at the centre of the top-left
pixel, as OpenCV. NaN in an initial corner means "no estimate" and gives NaN out.

Method
------
Around an X-junction of a chessboard (two straight edges crossing), the blurred image is
point-symmetric about the junction: ``I(c + d) = I(c - d)``. A quadratic surface
``f(u) = a u_x^2 + b u_x u_y + c u_y^2 + d u_x + e u_y + g`` fitted by weighted least squares
to samples taken on a grid that is symmetric about the current estimate has zero linear
terms exactly when the estimate is the junction, and its stationary point is then the
junction. So the junction is the fixed point of "fit the quadratic, move to its saddle
point, re-sample" (Lucchese & Mitra 2002, "Using saddle points for subpixel feature
detection in camera calibration targets"; Chen & Zhang 2005). It is exact for any
symmetric blur and any perspective (edges stay straight), unlike the gradient-orthogonality
condition of ``cv2.cornerSubPix``, which the nearby edges of ChArUco markers pull off the
corner by about 0.2 px on small squares.

The window is a parallelogram spanned by the board's local axes in the image (the columns
of a per-corner 2 x 2 matrix, pixels per window half-width), so that it covers the same
part of the board at any tilt and keeps marker edges out. Every corner uses the same
normalised sample grid, so the least-squares fit is one fixed (6, N) matrix applied to all
corners at once; the image is sampled for all corners in one ``cv2.remap`` call. There is
no Python loop over corners.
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


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised sample grid (N, 2) in [-1, 1]^2, symmetric about 0, and its weights (N,)."""
    t = np.linspace(-1.0, 1.0, n)
    ux, uy = np.meshgrid(t, t)
    u = np.stack([ux.ravel(), uy.ravel()], axis=-1)
    # separable cos^2-like taper: smooth, symmetric, zero at the window's edge
    w = (np.cos(0.5 * np.pi * u[:, 0]) * np.cos(0.5 * np.pi * u[:, 1])) ** 2 + 1e-3
    return u, w


def _fit_matrix(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(6, N) matrix mapping samples to quadratic coefficients (a, b, c, d, e, g)."""
    A = np.stack([u[:, 0] ** 2, u[:, 0] * u[:, 1], u[:, 1] ** 2, u[:, 0], u[:, 1],
                  np.ones(len(u))], axis=-1)
    Aw = A * w[:, None]
    return np.linalg.solve(A.T @ Aw, Aw.T)


def refine_saddle(image, corners, axes, *, sigma: float = 0.8, grid: int = 9,
                  max_iterations: int = 20, tol_px: float = 1e-3,
                  max_shift: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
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
    grid : int
        Samples per window side (odd, at least 5).
    max_iterations : int
        Re-centring iterations.
    tol_px : float
        Stop once no corner moves by more than this (pixels).
    max_shift : float
        A corner whose total move exceeds `max_shift` window half-widths, or whose fitted
        surface is not a saddle, is not ok.

    Returns
    -------
    refined : ndarray of shape (K, 2)
        Refined corners, pixels; the initial estimate where not ok, NaN where the input is NaN.
    ok : ndarray of shape (K,), bool
        The fit converged to a saddle within `max_shift` of the start.
    """
    gray = to_gray(image).astype(np.float32)
    c0 = check_shape(corners, "(K, 2)", "corners")
    K = len(c0)
    J = np.asarray(axes, dtype=np.float64)
    if J.ndim <= 1:
        J = np.broadcast_to(J, (K,))[:, None, None] * np.eye(2)
    J = check_shape(J, "(K, 2, 2)", "axes")
    if len(J) != K:
        raise MarkerlabError(f"Expected one window per corner ({K}), got {len(J)} in `axes`.")
    if grid < 5 or grid % 2 == 0:
        raise MarkerlabError(f"Expected `grid` to be an odd number >= 5, got {grid}.")
    if sigma > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), sigma)
    u, w = _grid(grid)
    P = _fit_matrix(u, w)                                  # (6, N)
    offsets = np.einsum("kij,nj->kni", J, u)               # (K, N, 2) pixels
    finite = np.all(np.isfinite(c0), axis=1) & np.all(np.isfinite(J), axis=(1, 2))
    c = np.where(finite[:, None], c0, 0.0)
    active = finite.copy()
    saddle = np.zeros(K, dtype=bool)
    for _ in range(max_iterations):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        pts = (c[idx, None, :] + offsets[idx]).astype(np.float32)   # (k, N, 2)
        samples = cv2.remap(gray, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE).astype(np.float64)  # (k, N)
        a, b, cc, d, e, _g = (samples @ P.T).T
        det = 4.0 * a * cc - b * b
        is_saddle = det < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            sx = (-2.0 * cc * d + b * e) / det
            sy = (b * d - 2.0 * a * e) / det
        step_u = np.stack([sx, sy], axis=-1)
        step_u = np.where(is_saddle[:, None] & np.isfinite(step_u), step_u, 0.0)
        # damp: never step further than half a window at once
        norm = np.linalg.norm(step_u, axis=1)
        step_u *= np.minimum(1.0, 0.5 / np.maximum(norm, 1e-300))[:, None]
        step_px = np.einsum("kij,kj->ki", J[idx], step_u)
        c[idx] += step_px
        saddle[idx] = is_saddle
        moved = np.linalg.norm(step_px, axis=1)
        still = is_saddle & (moved > tol_px)
        active[idx] = still
    half = np.sqrt(np.abs(np.linalg.det(J)))
    shift = np.linalg.norm(c - np.where(finite[:, None], c0, 0.0), axis=1)
    ok = finite & saddle & (shift <= max_shift * half)
    refined = np.where(ok[:, None], c, c0)
    refined[~finite] = np.nan
    return refined, ok
