"""Corners of small tags from a fit of the whole decoded pattern to the image.

On a tag a few pixels per module wide, the edge fit (:mod:`capture.edges`) is biased by the
code behind the border: its window across an outer edge reaches within a blur width of the
first row of bits, so a side with light bits behind it is measured differently from one with
dark bits, and each tag's corners carry a constant error of their own (0.10 px RMS per
coordinate on noiseless renders of 13 px tags blurred by 0.6 px, against 0.004 px at 30 px).
Such an error is the same in every frame a tag is seen alike, so no residual and no
smoothing over time reveals it.

Here the decoded pattern itself is the model (direct image alignment of a known template, as
in Lucas & Kanade 1981 and the model-based refinement of fiducials, e.g. Bergamasco et al.
2011): the tag's cells, its one-module quiet zone and the surround beyond are each a constant
grey level, the print is mapped into the image by the homography of its four corners, and the
image is that print blurred by a Gaussian of unknown width ``sigma`` (the lens, defocus and the
pixel's own area together). Across a straight edge the blurred print depends only on the blur's
marginal along the edge's normal; in tag coordinates that is ``sigma * |grad u|``, so the
model is separable in the tag's axes,

    L(u, v) = X(u)^T B Y(v),     X_i(u) = Phi((x_{i+1} - u) / s_u) - Phi((x_i - u) / s_u),

with ``B`` the light cells (quiet zone and light bits), and the grey level is

    I = g + a S + b L,     S = (sum_i X_i)(sum_j Y_j)  (the tag with its quiet zone),

``g`` the surround, ``a`` and ``b`` the level steps (either sign: inverted tags fit alike).
The 12 unknowns (8 corner coordinates, ``sigma``, ``g``, ``a``, ``b``) are found by
Gauss-Newton on the pixels over the tag and its quiet zone, from the edge fit's corners; one
robust pass drops pixels beyond 3 RMS residuals (a partial occlusion, a specular spot). It is
exact on straight edges for any tag size, and only approximates the blur where two cell edges
meet.

On the same noiseless renders the corners are within 0.01-0.02 px of the truth at every id
(tests/capture/test_tag_pattern.py). The fit costs a few milliseconds per frame of 40 small
tags, so the detector applies it only below ``pattern_below`` pixels per module, where the edge
fit is biased.

Conventions: pixels, x = column, y = row, origin at the centre of the top-left pixel (OpenCV);
corners ``(K, 4, 2)`` in OpenCV's order; ``bits`` (K, n, n) True = light, the border included.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtr

from capture.tag_pattern_kernels import fit_kernel

__all__ = ["fit_tag_patterns", "tag_pattern", "PATTERN_BELOW"]

#: Pixels per module below which the detector fits the whole pattern (the edge fit's bias per
#: coordinate: 0.10 px at 2.2 px per module, 0.02 at 3.3, 0.004 at 5; tests/capture).
PATTERN_BELOW = 4.0

_SQRT_2PI = np.sqrt(2.0 * np.pi)
_N_PARAMS = 12


def tag_pattern(dictionary, tag_ids, border_bits: int = 1) -> np.ndarray:
    """The printed modules (K, n, n) of tags `tag_ids` of `dictionary`, True = light."""
    n = dictionary.markerSize + 2 * border_bits
    out = np.zeros((len(tag_ids), n, n), bool)
    for k, i in enumerate(np.asarray(tag_ids).ravel()):
        out[k] = cv2.aruco.generateImageMarker(dictionary, int(i), n, borderBits=border_bits) > 127
    return out


def _homographies(c: np.ndarray) -> np.ndarray:
    """(K, 3, 3) maps of the unit square onto the quadrilaterals `c` (K, 4, 2) (Heckbert 1989)."""
    x0, x1, x2, x3 = (c[:, i, 0] for i in range(4))
    y0, y1, y2, y3 = (c[:, i, 1] for i in range(4))
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    den = np.where(den != 0, den, np.nan)
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    H = np.empty((len(c), 3, 3))
    H[:, 0] = np.stack([x1 - x0 + g * x1, x3 - x0 + h * x3, x0], -1)
    H[:, 1] = np.stack([y1 - y0 + g * y1, y3 - y0 + h * y3, y0], -1)
    H[:, 2] = np.stack([g, h, np.ones_like(g)], -1)
    return H


def _tag_coordinates(c: np.ndarray, px: np.ndarray, py: np.ndarray, n: int):
    """Tag coordinates (u, v) in modules of pixels (px, py) (K, P), and |grad u|, |grad v|."""
    G = np.linalg.inv(_homographies(c))                                  # image -> unit square
    w0 = G[:, 0, 0, None] * px + G[:, 0, 1, None] * py + G[:, 0, 2, None]
    w1 = G[:, 1, 0, None] * px + G[:, 1, 1, None] * py + G[:, 1, 2, None]
    w2 = G[:, 2, 0, None] * px + G[:, 2, 1, None] * py + G[:, 2, 2, None]
    u, v = w0 / w2, w1 / w2
    gu = n * np.hypot(G[:, 0, 0, None] - u * G[:, 2, 0, None], G[:, 0, 1, None] - u * G[:, 2, 1, None]) / np.abs(w2)
    gv = n * np.hypot(G[:, 1, 0, None] - v * G[:, 2, 0, None], G[:, 1, 1, None] - v * G[:, 2, 1, None]) / np.abs(w2)
    return n * u, n * v, gu, gv


def _axis(t: np.ndarray, s: np.ndarray, n: int):
    """Cell weights along one tag axis: X (K, P, n + 2) for the quiet zone, the n modules and the
    quiet zone, their derivatives by t and by s, and their sum with its derivatives."""
    edges = np.arange(-1.0, n + 2.0)                                     # n + 3 cell edges
    z = (edges - t[..., None]) / s[..., None]
    Phi = ndtr(z)
    phi = np.exp(-0.5 * z * z) / _SQRT_2PI
    d_t = -phi / s[..., None]
    d_s = d_t * z
    X, X_t, X_s = np.diff(Phi, axis=-1), np.diff(d_t, axis=-1), np.diff(d_s, axis=-1)
    tot = Phi[..., -1] - Phi[..., 0]
    tot_t = d_t[..., -1] - d_t[..., 0]
    tot_s = d_s[..., -1] - d_s[..., 0]
    return X, X_t, X_s, tot, tot_t, tot_s


def _model(c, sigma, levels, px, py, light, n):
    """Model grey levels (K, P) and their derivatives by u, v and sigma."""
    u, v, gu, gv = _tag_coordinates(c, px, py, n)
    su = np.maximum(sigma[:, None] * gu, 1e-3)
    sv = np.maximum(sigma[:, None] * gv, 1e-3)
    X, X_u, X_s, Xt, Xt_u, Xt_s = _axis(u, su, n)
    Y, Y_v, Y_s, Yt, Yt_v, Yt_s = _axis(v, sv, n)
    PY = np.einsum("kij,kpj->kpi", light, Y)
    XP = np.einsum("kpi,kij->kpj", X, light)
    L = np.einsum("kpi,kpi->kp", X, PY)
    L_u = np.einsum("kpi,kpi->kp", X_u, PY)
    L_v = np.einsum("kpj,kpj->kp", XP, Y_v)
    L_sig = np.einsum("kpi,kpi->kp", X_s, PY) * gu + np.einsum("kpj,kpj->kp", XP, Y_s) * gv
    S = Xt * Yt
    S_u, S_v = Xt_u * Yt, Xt * Yt_v
    S_sig = Xt_s * gu * Yt + Xt * Yt_s * gv
    g, a, b = (levels[:, i, None] for i in range(3))
    model = g + a * S + b * L
    return model, a * S_u + b * L_u, a * S_v + b * L_v, a * S_sig + b * L_sig, S, L, u, v


def _pixels(grey: np.ndarray, c: np.ndarray, n: int, max_box: int):
    """Integer pixels over each tag and its quiet zone: px, py (K, P), their grey levels and a
    mask (inside the image and within the quiet zone's outer edge)."""
    H = _homographies(c)
    q = np.array([[-1.0, -1.0], [n + 1.0, -1.0], [n + 1.0, n + 1.0], [-1.0, n + 1.0]]) / n
    qh = np.c_[q, np.ones(4)] @ H.transpose(0, 2, 1)                    # (K, 4, 3)
    outline = qh[..., :2] / qh[..., 2:]
    lo = np.floor(np.nanmin(outline, axis=1)).astype(int)
    hi = np.ceil(np.nanmax(outline, axis=1)).astype(int)
    side = int(min(max_box, max(1, (hi - lo).max(initial=1) + 1)))
    off = np.arange(side)
    gx, gy = np.meshgrid(off, off)
    px = (lo[:, 0, None] + gx.ravel()).astype(np.float64)
    py = (lo[:, 1, None] + gy.ravel()).astype(np.float64)
    h, w = grey.shape
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    vals = grey[np.clip(py, 0, h - 1).astype(int), np.clip(px, 0, w - 1).astype(int)].astype(np.float64)
    u, v, _, _ = _tag_coordinates(c, px, py, n)
    reach = n + 0.9
    mask = inside & (u > -0.9) & (u < reach) & (v > -0.9) & (v < reach)
    return px, py, vals, mask


def fit_tag_patterns(grey: np.ndarray, corners, bits, *, sigma0: float = 0.7,
                     iterations: int = 8, tol_px: float = 5e-3, max_shift_modules: float = 1.5,
                     max_box: int = 64, min_contrast: float = 10.0, backend: str = "auto"):
    """Corners of tags refined by fitting each one's whole printed pattern to the image.

    Parameters
    ----------
    grey : ndarray of shape (H, W)
        Grey image.
    corners : ndarray of shape (K, 4, 2)
        Starting corners (the edge fit's), pixels, OpenCV's order, within a fraction of a
        module of the truth.
    bits : ndarray of shape (K, n, n)
        Each tag's printed modules, True = light, the black border included
        (:func:`tag_pattern`).
    sigma0 : float
        Starting blur, pixels (the pixel's area included).
    iterations : int
        Gauss-Newton steps at most (one robust re-weighting after the third).
    tol_px : float
        A tag stops when its corners move less than this.
    max_shift_modules : float
        A fit that moves a corner further than this (in modules) from its start, or that
        ends with a contrast under `min_contrast` grey levels or a blur over
        1.5 modules, keeps its starting corners.
    max_box : int
        Largest pixel box side fitted (tags and quiet zones larger than that are cut).
    min_contrast : float
        Grey levels between light and dark cells below which a fit is not kept.
    backend : {"auto", "numpy"}
        ``"auto"`` runs the compiled kernel (:mod:`capture.tag_pattern_kernels`, the same
        algorithm tag by tag); ``"numpy"`` the array code, the reference.

    Returns
    -------
    corners : ndarray of shape (K, 4, 2)
    sigma : ndarray of shape (K,)
        The fitted blur, pixels (NaN where the fit was not kept).
    """
    c0 = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    bits = np.asarray(bits, bool)
    K = len(c0)
    if K == 0:
        return c0.copy(), np.zeros(0)
    n = bits.shape[-1]
    light = np.ones((K, n + 2, n + 2))
    light[:, 1:-1, 1:-1] = bits.transpose(0, 2, 1)      # [u cell, v cell]; bits are [row, column]
    if backend != "numpy" and fit_kernel is not None:
        g = grey if grey.dtype in (np.uint8, np.float32) else grey.astype(np.float32)
        out, sigma = np.empty_like(c0), np.empty(K)
        fit_kernel(np.ascontiguousarray(g), np.ascontiguousarray(c0), light, float(sigma0),
                   int(iterations), float(tol_px), float(max_shift_modules), int(max_box),
                   float(min_contrast), out, sigma)
        return out, sigma
    px, py, vals, mask = _pixels(grey, c0, n, max_box)
    w = mask.astype(np.float64)
    c = c0.copy()
    sigma = np.full(K, float(sigma0))
    # starting levels: linear least squares with the starting geometry
    _, _, _, _, S, L, _, _ = _model(c, sigma, np.zeros((K, 3)), px, py, light, n)
    A = np.stack([np.ones_like(S), S, L], -1)
    levels = _weighted_solve(A, vals, w, 1e-9)
    eps = 1e-3
    active = np.ones(K, bool)
    rms0 = None
    for it in range(iterations):
        model, I_u, I_v, I_sig, S, L, u, v = _model(c, sigma, levels, px, py, light, n)
        r = vals - model
        if rms0 is None:
            rms0 = _rms(r, w)
        if it == 3:           # robust pass: pixels far off the model are left out
            w = w * (np.abs(r) <= 3.0 * np.maximum(_rms(r, w), 0.5)[:, None])
        J = np.empty(r.shape + (_N_PARAMS,))
        flat = c.reshape(K, 8)
        for m in range(8):    # d(u, v) / d(corner coordinate) by finite differences
            cp = flat.copy()
            cp[:, m] += eps
            up, vp, _, _ = _tag_coordinates(cp.reshape(K, 4, 2), px, py, n)
            J[..., m] = I_u * (up - u) / eps + I_v * (vp - v) / eps
        J[..., 8] = I_sig
        J[..., 9] = 1.0
        J[..., 10] = S
        J[..., 11] = L
        step = _weighted_solve(J, r, w, 1e-6)
        step[~active] = 0.0
        c = c + step[:, :8].reshape(K, 4, 2)
        sigma = np.maximum(sigma + step[:, 8], 0.15)
        levels = levels + step[:, 9:]
        move = np.abs(step[:, :8]).max(-1)
        active &= ~(move < tol_px)
        if not active.any() and it >= 3:
            break
    rms = _rms(vals - _model(c, sigma, levels, px, py, light, n)[0], mask.astype(np.float64))
    module = np.linalg.norm(c0 - np.roll(c0, -1, axis=1), axis=-1).mean(-1) / n
    shift = np.linalg.norm(c - c0, axis=-1).max(-1)
    contrast = np.abs(levels[:, 2])
    ok = (np.isfinite(c).all(axis=(1, 2)) & (shift <= max_shift_modules * module)
          & (contrast >= min_contrast) & (sigma <= 1.5 * module) & (rms <= rms0)
          & (mask.sum(-1) >= 12 * n))
    out = np.where(ok[:, None, None], c, c0)
    return out, np.where(ok, sigma, np.nan)


def _rms(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted RMS of residuals (K, P) per tag."""
    return np.sqrt((w * r * r).sum(-1) / np.maximum(w.sum(-1), 1.0))


def _weighted_solve(J: np.ndarray, r: np.ndarray, w: np.ndarray, damping: float) -> np.ndarray:
    """Per tag, the least-squares solution of J x = r with pixel weights w (damped normal equations)."""
    Jw = J * w[..., None]
    N = np.einsum("kpi,kpj->kij", Jw, J)
    g = np.einsum("kpi,kp->ki", Jw, r)
    d = np.einsum("kii->ki", N)
    N = N + damping * (d[..., None] * np.eye(N.shape[-1]) + 1e-12 * np.eye(N.shape[-1]))
    try:
        return np.linalg.solve(N, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.zeros_like(g)
        for k in range(len(N)):
            out[k] = np.linalg.lstsq(N[k], g[k], rcond=None)[0]
        return out

