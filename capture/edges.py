"""Sub-pixel refinement of square-tag corners by fitting the tag's four edges.

Corner-window refiners (OpenCV's ``cornerSubPix``) look at the few pixels
around each corner, where the image of a blurred, sampled corner is most
distorted; they leave a few tenths of a pixel of error and an inward bias.
Here each corner is instead the intersection of two straight lines, each
fitted to many sub-pixel edge points measured along a whole side of the tag's
outer black border, away from the corners (the approach of edge-based tag
refiners such as AprilTag's ``refine_edges`` and Olson 2011; lines and their
intersection as in Hartley & Zisserman, ch. 2).

Edge points: across each side, at ``n_along`` positions, the grey level is
sampled (bilinear interpolation) at ``n_across`` offsets along the side's
normal over ``[-h, h]``, ``h`` = 0.6 of the module size across that side
(clipped to 1.5 .. 3 px), so that the window stays inside the one-module
black border. With the inside and outside levels ``I_in``, ``I_out`` of that
side (the window ends, averaged along the side), the edge offset is the
first-moment (area) estimate

    e = h - integral_{-h}^{h} (I(s) - I_in) / (I_out - I_in) ds,

which is exact for a step edge blurred by any symmetric kernel (camera PSF,
pixel area, bilinear interpolation), and stays exact when the window cuts
the blurred profile symmetrically (level errors from a symmetric cut cancel),
so it has no inward or outward bias. A sampling line that is not quite normal
to the edge still crosses the edge where the estimate says. Two passes: a
coarse one (a third of the points) from the detector's corners, then the full one
along the lines found (up to ``max_iterations`` for a tag still moving); a tag
whose fit fails from the detector's corners (a side outside its window: OpenCV's
polygon corners can be 3 px off on small tags) is retried from ``cornerSubPix``
corners. The points of a side are fitted by a total-least-squares
line with one robust pass (points beyond 2.5 RMS residuals dropped), and
corner ``i`` is the intersection of the lines of sides ``i-1`` and ``i`` (side
``i`` runs from corner ``i`` to corner ``i+1``).

Accuracy: on exact renders of tags 20-80 px wide, tilted and with noise, the
corners are within 0.08 px RMS without inward or outward bias, and more than
twice as accurate as OpenCV's SUBPIX refinement (tests/capture/test_edges.py).
Limits: the black border is one module wide, so on small tags a blur
comparable to a module mixes in the code's edges, and the error grows with the
blur.

With lens distortion the sides are curved in the image. Given a ``camera``
(``calibration.camera.Camera``), edge points are measured in the distorted
image along the local normals, mapped to normalised undistorted coordinates
with ``camera.undistort``, fitted there by straight lines, and the corners are
mapped back to pixels through the camera's projection (the first pass fits
in pixels, the others in undistorted coordinates; on renders through a strong
barrel lens, k1 = -0.35, the corners near the image's edges stay within
0.08 px RMS, where straight lines in the image are measurably worse:
tests/capture/test_edges.py).

A compiled kernel (numba, when installed) runs the same algorithm one tag at a
time without temporary arrays; the array code remains the reference and fallback;
with a camera whose lens is OpenCV's 5-coefficient polynomial (or fewer, no
skew) the whole refinement is compiled, undistortion included (Newton's method,
each edge point started from its neighbour's solution); other lens models
measure the edge points compiled and fit in the array code.

Conventions: pixels, x = column, y = row, origin at the centre of the top-left
pixel (OpenCV); corners ``(K, 4, 2)`` in OpenCV's tag order (clockwise in the
image: top-left, top-right, bottom-right, bottom-left of the printed tag).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera import Camera, polynomial_distortion

__all__ = ["EdgeRefineSettings", "refine_tag_corners", "DEFAULT_SETTINGS"]


@dataclass(frozen=True)
class EdgeRefineSettings:
    """Settings of :func:`refine_tag_corners` (defaults are the tested ones).

    Attributes
    ----------
    n_along : int
        Edge points per side.
    n_across : int
        Grey-level samples across the edge at each point.
    window_modules : float
        Half-width of the sampling window across the edge, in modules (the
        tag's bit size); capped to ``[min_window_px, max_window_px]``.
    min_window_px, max_window_px : float
        Bounds of that half-width in pixels.
    end_margin_px : float
        Points closer than this (plus one module) to a corner are not used.
    iterations : int
        Measurement passes; each later pass samples along the previous lines.
    first_pass_along : float
        Fraction of `n_along` used by the first pass, which only has to bring
        the lines within a fraction of the window of the edges.
    first_pass_window : float
        Window widening of the first pass, so that initial corners off by
        about a module still put every edge inside the window.
    max_iterations : int
        Up to this many passes for a tag whose corners still moved by more
        than `tolerance_px` in its last pass (initial corners far off).
    tolerance_px : float
        Corner movement below which a tag counts as converged: a third of the
        smallest window, so that a tag's last sampling lines were well within
        the window of its edges (where the edge estimate is exact).
    min_contrast : float
        Sides whose inside/outside grey levels differ by less than this (in
        either direction: inverted tags are light on dark) are not used.
    max_shift_px : float
        Refined corners further than this (in module units, at least 1 px)
        from the initial ones are rejected and the initial corners kept.
    """

    n_along: int = 12
    n_across: int = 7
    window_modules: float = 0.6
    min_window_px: float = 1.5
    max_window_px: float = 3.0
    end_margin_px: float = 1.0
    iterations: int = 2
    first_pass_along: float = 0.34
    first_pass_window: float = 1.0
    max_iterations: int = 3
    tolerance_px: float = 0.5
    min_contrast: float = 10.0
    max_shift_px: float = 1.0

    @functools.cached_property
    def _kernel_record(self) -> np.ndarray:
        """These settings as the compiled kernels read them (built on first use)."""
        return _kernel_record_of(self)

    def __post_init__(self):
        from kinematics.validation import MarkerlabError

        if self.n_along < 4 or self.n_across < 4 or self.iterations < 1:
            raise MarkerlabError(f"Expected n_along >= 4, n_across >= 4 and iterations >= 1, got "
                                 f"{self.n_along}, {self.n_across}, {self.iterations}.")
        if not 0 < self.min_window_px <= self.max_window_px:
            raise MarkerlabError(f"Expected 0 < min_window_px <= max_window_px, got "
                                 f"{self.min_window_px}, {self.max_window_px}.")


DEFAULT_SETTINGS = EdgeRefineSettings()


def _sample(grey: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear grey levels at float pixel positions (any shape), via cv2.remap."""
    shape = x.shape
    mx = np.ascontiguousarray(x.reshape(-1, 1), dtype=np.float32)
    my = np.ascontiguousarray(y.reshape(-1, 1), dtype=np.float32)
    v = cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return v.reshape(shape)


def _fit_lines(px: np.ndarray, py: np.ndarray, w: np.ndarray):
    """Weighted total-least-squares lines through points (..., M); returns (a, b, c), a x + b y + c = 0."""
    sw = w.sum(-1)
    sw = np.where(sw > 0, sw, np.nan)
    mx = np.einsum("...m,...m->...", w, px) / sw
    my = np.einsum("...m,...m->...", w, py) / sw
    dx = px - mx[..., None]
    dy = py - my[..., None]
    wdx = w * dx
    sxx = np.einsum("...m,...m->...", wdx, dx)
    sxy = np.einsum("...m,...m->...", wdx, dy)
    syy = np.einsum("...m,...m->...", w * dy, dy)
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)       # direction of largest spread
    a, b = -np.sin(theta), np.cos(theta)
    return a, b, -(a * mx + b * my)


@functools.lru_cache(maxsize=8)
def _profile_weights(n: int) -> np.ndarray:
    """(n, 3) weights: trapezoid sum over [-1, 1] in steps, mean of the two inner, two outer samples."""
    W = np.zeros((n, 3), np.float32)
    W[:, 0] = 1.0
    W[[0, -1], 0] = 0.5
    W[:2, 1] = 0.5
    W[-2:, 2] = 0.5
    return W


def _edge_points(grey, p0, p1, n_modules: int, settings: EdgeRefineSettings, n_along: int,
                 widen: float = 1.0):
    """Sub-pixel edge points along each side.

    p0, p1 : (K, 4, 2) ends of each side (side i from corner i to corner i+1).
    Returns x, y (K, 4, M) edge points and valid (K, 4, M).
    """
    s = settings
    d = p1 - p0
    length = np.hypot(d[..., 0], d[..., 1])                          # (K, 4)
    safe = np.where(length > 0, length, 1.0)
    nx, ny = d[..., 1] / safe, -d[..., 0] / safe                      # outward normal (clockwise quad)
    # Module size across each side (the tag's extent normal to it) sets the window: under strong
    # foreshortening it differs from the module size along the side, which sets the end margins.
    mid_opp = 0.5 * (np.roll(p0, -2, axis=1) + np.roll(p1, -2, axis=1))
    across = np.abs((mid_opp[..., 0] - p0[..., 0]) * nx + (mid_opp[..., 1] - p0[..., 1]) * ny)
    h = np.clip(s.window_modules * across / n_modules, s.min_window_px, s.max_window_px) * widen  # (K, 4)
    margin = np.minimum((length / n_modules + s.end_margin_px) / safe, 0.3)  # fraction of the side
    t = margin[..., None] + (1 - 2 * margin[..., None]) * np.linspace(0.0, 1.0, n_along)
    bx = p0[..., 0, None] + t * d[..., 0, None]                       # (K, 4, M)
    by = p0[..., 1, None] + t * d[..., 1, None]
    v = np.linspace(-1.0, 1.0, s.n_across)
    ox = ((h * nx)[..., None] * v).astype(np.float32)                  # (K, 4, S)
    oy = ((h * ny)[..., None] * v).astype(np.float32)
    sx = bx.astype(np.float32)[..., None] + ox[..., None, :]          # (K, 4, M, S)
    sy = by.astype(np.float32)[..., None] + oy[..., None, :]
    k4 = sx.shape[0] * 4
    prof = cv2.remap(grey, sx.reshape(k4, -1), sy.reshape(k4, -1), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    prof = prof.reshape(-1, s.n_across).astype(np.float32)
    q = (prof @ _profile_weights(s.n_across)).reshape(sx.shape[:3] + (3,))   # (K, 4, M, 3)
    lev = q[..., 1:].mean(axis=-2)                                     # (K, 4, 2) in, out
    contrast = lev[..., 1] - lev[..., 0]
    ok_side = np.abs(contrast) > s.min_contrast       # either polarity (inverted tags)
    c = np.where(ok_side, contrast, 1.0)
    # integral of (I - I_in) / (I_out - I_in) over [-h, h], with sample spacing 2h / (S - 1)
    frac_int = (q[..., 0] - (s.n_across - 1) * lev[..., 0, None]) / c[..., None]
    e = h[..., None] * (1.0 - frac_int * (2.0 / (s.n_across - 1)))     # (K, 4, M)
    valid = ok_side[..., None] & (np.abs(e) < h[..., None])
    return bx + e * nx[..., None], by + e * ny[..., None], valid


def _robust_weights(x, y, w, lines, floor):
    """Drop points further than 2.5 RMS residuals (at least `floor`) from their line."""
    a, b, c = lines
    r2 = (a[..., None] * x + b[..., None] * y + c[..., None]) ** 2
    n = np.maximum(w.sum(-1, keepdims=True), 1.0)
    ms = (w * r2).sum(-1, keepdims=True) / n
    return w * (r2 <= np.maximum(6.25 * ms, floor ** 2))


def _intersect(lines):
    """Corner i = intersection of lines i-1 and i; lines (a, b, c) each (K, 4)."""
    L = np.stack(lines, axis=-1)                       # (K, 4, 3)
    P = np.cross(np.roll(L, 1, axis=1), L)             # (K, 4, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        return P[..., :2] / P[..., 2:]


def _refine_once(grey, corners, marker_size: int, *, border_bits: int = 1,
                       camera=None, settings: EdgeRefineSettings = DEFAULT_SETTINGS,
                       backend: str = "auto") -> np.ndarray:
    """One refinement from the given corners (see :func:`refine_tag_corners`); also returns
    which tags failed (K,) bool and kept their corners."""
    corners = np.asarray(corners, dtype=np.float64)
    if corners.size == 0:
        return corners.reshape(0, 4, 2), np.zeros(0, bool)
    if grey.dtype not in (np.uint8, np.float32):
        grey = grey.astype(np.float32)
    s = settings
    n_modules = marker_size + 2 * border_bits
    compiled = _kernel is not None and backend != "numpy"
    if compiled:
        grey = np.ascontiguousarray(grey)
        if camera is None:
            return _refine_compiled(grey, corners, n_modules, s)
        if s.iterations < 2:
            lens = None
        elif isinstance(camera, Camera):        # frozen, read-only arrays: its lens is fixed
            lens = _by_identity(camera, _polynomial_lens)
        else:
            lens = _polynomial_lens(camera)
        if lens is not None:
            return _refine_compiled(grey, corners, n_modules, s, lens)
    side = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=-1)
    module = side.mean(-1) / n_modules                                  # (K,)
    current = corners
    # With a camera, the first of several passes fits in pixels (a side's curvature is far
    # inside the window) and the `iterations - 1` others in undistorted coordinates.
    n_passes = s.iterations
    active = np.ones(len(corners), bool)      # tags still moving (extra passes up to max_iterations)
    n_good = np.zeros(len(corners), int)
    for it in range(max(n_passes, s.max_iterations + n_passes - s.iterations)):
        if it >= n_passes and not active.any():
            break
        p0 = current
        p1 = np.roll(current, -1, axis=1)
        widen = s.first_pass_window if (it == 0 and s.iterations > 1) else 1.0
        if compiled:
            ex, ey, valid = _edge_points_kernel(grey, np.ascontiguousarray(current), float(n_modules),
                                                _n_along(s, it), float(widen), s._kernel_record)
        else:
            ex, ey, valid = _edge_points(grey, p0, p1, n_modules, s, _n_along(s, it), widen)
        undistorted = camera is not None and (it > 0 or s.iterations == 1)
        if undistorted:
            und = np.asarray(camera.undistort(np.stack([ex, ey], -1)), dtype=np.float64)
            fx, fy = und[..., 0], und[..., 1]
        else:
            fx, fy = ex, ey
        w = valid.astype(np.float64)
        lines = _fit_lines(fx, fy, w)
        floor = 0.02 / float(np.asarray(camera.matrix)[0, 0]) if undistorted else 0.02
        w = _robust_weights(fx, fy, w, lines, floor)
        lines = _fit_lines(fx, fy, w)
        new = _intersect(lines)
        if undistorted:
            new = _project_normalised(camera, new)
        good = (w.sum(-1) >= 4).all(-1) & np.isfinite(new).all(axis=(-1, -2))
        if it >= n_passes:
            good &= active
        move = np.where(good, np.linalg.norm(np.where(good[:, None, None], new, current) - current,
                                             axis=-1).max(-1), 0.0)
        current = np.where(good[:, None, None], new, current)
        n_good += good
        active = move >= s.tolerance_px
    shift = np.linalg.norm(current - corners, axis=-1).max(-1)
    ok = (shift <= np.maximum(s.max_shift_px * module, 1.0)) & (n_good > 0)
    return np.where(ok[:, None, None], current, corners), ~ok


def refine_tag_corners(grey, corners, marker_size: int, *, border_bits: int = 1,
                       camera=None, settings: EdgeRefineSettings = DEFAULT_SETTINGS,
                       backend: str = "auto") -> np.ndarray:
    """Refine tag corners by fitting lines to the tag's four outer edges.

    Parameters
    ----------
    grey : ndarray of shape (H, W)
        Grey image (uint8 or float32).
    corners : ndarray of shape (K, 4, 2)
        Initial corners in pixels (origin at the centre of the top-left
        pixel), OpenCV's tag order (clockwise in the image), within about a
        module of the truth.
    marker_size : int
        Bits per side of the tag's code (6 for a 6x6 dictionary).
    border_bits : int
        Width of the black border in bits.
    camera : calibration.camera.Camera, optional
        With lens distortion: edges are fitted as straight lines in its
        normalised undistorted coordinates (``camera.undistort``) and the
        corners mapped back with its projection.
    settings : EdgeRefineSettings
    backend : {"auto", "numpy"}
        ``"auto"`` uses the compiled kernels when numba is installed (same
        algorithm; with a camera whose lens is not OpenCV's polynomial, only the
        edge points are measured compiled); ``"numpy"`` always uses the
        vectorised array code.

    Returns
    -------
    ndarray of shape (K, 4, 2)
        Refined corners in pixels. A tag whose refinement fails from the
        given corners (a side too far off for its window: OpenCV's polygon
        corners are sometimes 3 px off on small tags) is retried from
        ``cornerSubPix`` corners; if that fails too (low contrast, too few
        edge points, a corner moving more than ``max_shift_px`` modules), it
        keeps its initial corners.
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.size == 0:
        return corners.reshape(0, 4, 2)
    out, failed = _refine_once(grey, corners, marker_size, border_bits=border_bits, camera=camera,
                               settings=settings, backend=backend)
    if np.count_nonzero(failed):
        # cornerSubPix needs its start inside the image
        g = np.asarray(grey)
        h, w = g.shape[:2]
        failed &= ((corners[..., 0] >= 0) & (corners[..., 0] <= w - 1) & (corners[..., 1] >= 0)
                   & (corners[..., 1] <= h - 1)).all(axis=1)
    if np.count_nonzero(failed):
        g = g if g.dtype in (np.uint8, np.float32) else g.astype(np.float32)
        start = corners[failed].reshape(-1, 1, 2).astype(np.float32)
        module = np.linalg.norm(corners[failed] - np.roll(corners[failed], -1, 1), axis=-1).mean()
        module /= marker_size + 2 * border_bits
        win = int(np.clip(round(0.6 * module), 2, 5))
        cv2.cornerSubPix(g, start, (win, win), (-1, -1),
                         (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
        start = start.reshape(-1, 4, 2).astype(np.float64)
        retry, again = _refine_once(grey, start, marker_size, border_bits=border_bits, camera=camera,
                                    settings=settings, backend=backend)
        ok = ~again
        sel = np.flatnonzero(failed)
        out[sel[ok]] = retry[ok]
    return out


def _n_along(s: EdgeRefineSettings, iteration: int) -> int:
    if iteration == 0 and s.iterations > 1:
        return max(4, int(round(s.first_pass_along * s.n_along)))
    return max(4, s.n_along)


def _project_normalised(camera, xy: np.ndarray) -> np.ndarray:
    """Normalised undistorted camera coordinates (..., 2) -> distorted pixels (..., 2)."""
    T_cam_lab = np.asarray(camera.T_cam_lab, dtype=np.float64)
    R, t = T_cam_lab[:3, :3], T_cam_lab[:3, 3]
    p_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    p_lab = (p_cam - t) @ R                      # R.T @ (p_cam - t), row vectors
    return np.asarray(camera.project(p_lab), dtype=np.float64)


# ---------------------------------------------------------------------------
# Compiled kernels (numba, optional): the same algorithm as the array code
# above, one tag at a time, without temporary arrays. Used when numba is
# installed (with a camera whose lens is not OpenCV's polynomial, only the
# edge-point measurement); the array code is the reference (tests check that
# both agree) and the fallback.
# ---------------------------------------------------------------------------

try:  # pragma: no cover - exercised when numba is installed
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None


#: The settings as the compiled kernels read them: one record (a 0-d array of this dtype:
#: numba dispatches on an array as fast as on scalars), filled and read by field name, so
#: that no argument order has to match. ``n_along`` and ``n_along_first`` are the edge points
#: per side of the later passes and of the first, ``iterations`` is at least 1; the other
#: fields are those of EdgeRefineSettings.
_KERNEL_RECORD = np.dtype([
    ("n_along", np.int64), ("n_along_first", np.int64), ("n_across", np.int64),
    ("window_modules", np.float64), ("min_window_px", np.float64), ("max_window_px", np.float64),
    ("end_margin_px", np.float64), ("iterations", np.int64), ("min_contrast", np.float64),
    ("max_shift_px", np.float64), ("first_pass_window", np.float64), ("max_iterations", np.int64),
    ("tolerance_px", np.float64),
])


def _kernel_record_of(s: EdgeRefineSettings) -> np.ndarray:
    """The read-only _KERNEL_RECORD record of settings `s`."""
    record = np.zeros((), _KERNEL_RECORD)
    iterations = max(1, s.iterations)
    for name in _KERNEL_RECORD.names:
        if name not in ("n_along", "n_along_first", "iterations"):
            record[name] = getattr(s, name)
    record["iterations"] = iterations
    record["n_along"] = _n_along(s, 1)
    record["n_along_first"] = _n_along(s, 0) if iterations > 1 else _n_along(s, 1)
    record.flags.writeable = False
    return record


def _bilinear_source(grey, qx, qy):
    """Bilinear grey level at (qx, qy), which must lie in [0, W - 1) x [0, H - 1)."""
    ix = int(qx)
    iy = int(qy)
    fx = qx - ix
    fy = qy - iy
    v00 = np.float64(grey[iy, ix])
    v01 = np.float64(grey[iy, ix + 1])
    v10 = np.float64(grey[iy + 1, ix])
    v11 = np.float64(grey[iy + 1, ix + 1])
    top = v00 + (v01 - v00) * fx
    return top + (v10 + (v11 - v10) * fx - top) * fy


def _bilinear_clamped_source(grey, qx, qy, wmax, hmax):
    """Bilinear grey level at (qx, qy) moved to the nearest point of [0, wmax] x [0, hmax]."""
    return _bilinear(grey, min(max(qx, 0.0), wmax), min(max(qy, 0.0), hmax))


def _measure_side_source(grey, x0, y0, x1, y1, xo, yo, n_modules, n_along, n_across, window_modules,
                         min_w, max_w, end_margin, min_contrast, widen, xs, ys, ok, trap_sum):
    """Edge points of the side (x0, y0) -> (x1, y1) of a tag whose opposite side has midpoint
    (xo, yo); fills xs, ys, ok[:n_along]. Returns False if the side has no usable contrast."""
    H, W = grey.shape
    dx, dy = x1 - x0, y1 - y0
    length = np.hypot(dx, dy)
    if length <= 0:
        return False
    nx, ny = dy / length, -dx / length
    across = abs((xo - x0) * nx + (yo - y0) * ny)
    h = min(max(window_modules * across / n_modules, min_w), max_w) * widen
    margin = min((length / n_modules + end_margin) / length, 0.3)
    step = 2.0 * h / (n_across - 1)
    sx_step = step * nx
    sy_step = step * ny
    # fast path: every sample of this side lies inside the image (no clamping)
    inside = (min(x0, x1) - h - 1.0 >= 0 and min(y0, y1) - h - 1.0 >= 0
              and max(x0, x1) + h + 1.0 <= W - 2 and max(y0, y1) + h + 1.0 <= H - 2)
    dt = (1.0 - 2.0 * margin) / (n_along - 1)
    lev_in = 0.0
    lev_out = 0.0
    wmax = W - 1.001
    hmax = H - 1.001
    last_s = n_across - 1
    for m in range(n_along):
        t = margin + dt * m
        bx = x0 + t * dx
        by = y0 + t * dy
        px = bx - h * nx
        py = by - h * ny
        if inside:
            first = _bilinear(grey, px, py)
            second = _bilinear(grey, px + sx_step, py + sy_step)
            pen = _bilinear(grey, px + (last_s - 1) * sx_step, py + (last_s - 1) * sy_step)
            last = _bilinear(grey, px + last_s * sx_step, py + last_s * sy_step)
            trap = second + pen
            for s in range(2, last_s - 1):
                trap += _bilinear(grey, px + s * sx_step, py + s * sy_step)
        else:
            first = _bilinear_clamped(grey, px, py, wmax, hmax)
            second = _bilinear_clamped(grey, px + sx_step, py + sy_step, wmax, hmax)
            pen = _bilinear_clamped(grey, px + (last_s - 1) * sx_step,
                                    py + (last_s - 1) * sy_step, wmax, hmax)
            last = _bilinear_clamped(grey, px + last_s * sx_step, py + last_s * sy_step, wmax, hmax)
            trap = second + pen
            for s in range(2, last_s - 1):
                trap += _bilinear_clamped(grey, px + s * sx_step, py + s * sy_step, wmax, hmax)
        lev_in += first + second
        lev_out += last + pen
        xs[m] = bx          # base point; the edge offset is added below
        ys[m] = by
        trap_sum[m] = trap + 0.5 * (first + last)   # trapezoid rule over the n_across samples
    lev_in /= 2.0 * n_along
    lev_out /= 2.0 * n_along
    contrast = lev_out - lev_in
    if abs(contrast) <= min_contrast:
        for m in range(n_along):
            ok[m] = False
        return False
    for m in range(n_along):
        frac_int = (trap_sum[m] - (n_across - 1) * lev_in) / contrast
        e = h * (1.0 - frac_int * (2.0 / (n_across - 1)))
        ok[m] = abs(e) < h
        xs[m] += e * nx
        ys[m] += e * ny
    return True


def _edge_points_kernel_source(grey, p, n_modules, n_along, widen, settings):
    """Edge points (K, 4, n_along) of every side of every tag (corners `p` (K, 4, 2)), for the
    settings record `settings` (see _KERNEL_RECORD)."""
    ks = settings[()]
    n_across = ks.n_across
    window_modules = ks.window_modules
    min_w = ks.min_window_px
    max_w = ks.max_window_px
    end_margin = ks.end_margin_px
    min_contrast = ks.min_contrast
    K = p.shape[0]
    xs = np.empty((K, 4, n_along))
    ys = np.empty((K, 4, n_along))
    ok = np.zeros((K, 4, n_along), np.bool_)
    trap_sum = np.empty(n_along)
    for k in range(K):
        for i in range(4):
            j = (i + 1) % 4
            xo = 0.5 * (p[k, (i + 2) % 4, 0] + p[k, (i + 3) % 4, 0])
            yo = 0.5 * (p[k, (i + 2) % 4, 1] + p[k, (i + 3) % 4, 1])
            _measure_side(grey, p[k, i, 0], p[k, i, 1], p[k, j, 0], p[k, j, 1], xo, yo, n_modules,
                          n_along=n_along, n_across=n_across, window_modules=window_modules,
                          min_w=min_w, max_w=max_w, end_margin=end_margin,
                          min_contrast=min_contrast, widen=widen, xs=xs[k, i], ys=ys[k, i],
                          ok=ok[k, i], trap_sum=trap_sum)
    return xs, ys, ok


def _undistort_point_source(lens, u, v, x, y):
    """Normalised undistorted coordinates of the distorted pixel (u, v) through the polynomial
    lens `lens` = (fx, fy, cx, cy, k1, k2, k3, p1, p2), from the guess (x, y): Newton's method
    on the pixel residual (Camera.undistort's) until a step from within 0.01 px. Returns
    (ok, x, y, i00, i01, i10, i11): ok is False beyond the lens model's fold (radial factor
    or Jacobian determinant <= 0) or without convergence; (i00, i01, i10, i11) is the inverse
    pixel Jacobian d(x, y)/d(u, v) there, from which the next point along a side gets its
    guess. Validity is decided by comparisons only (the kernels are compiled with fast-math,
    under which NaN tests may be optimised away)."""
    fx, fy, cx, cy = lens[0], lens[1], lens[2], lens[3]
    k1, k2, k3, p1, p2 = lens[4], lens[5], lens[6], lens[7], lens[8]
    for _ in range(50):
        xd, yd, rad, d00, d01, d11 = _distort(x, y, k1, k2, k3, p1, p2, True)
        ru = fx * xd + cx - u
        rv = fy * yd + cy - v
        j00 = fx * d00
        j01 = fx * d01
        j10 = fy * d01
        j11 = fy * d11
        det = j00 * j11 - j01 * j10
        if not (det > 0 and rad > 0):
            break
        inv = 1.0 / det
        # within 0.01 px Newton's step leaves an error of the order of the lens map's curvature
        # (1e-3 - 5e-3 / px for strong barrel lenses) times its square: under 1e-6 px
        done = abs(ru) <= 1e-2 and abs(rv) <= 1e-2
        x -= (j11 * ru - j01 * rv) * inv
        y -= (j00 * rv - j10 * ru) * inv
        if done:
            return True, x, y, j11 * inv, -j01 * inv, -j10 * inv, j00 * inv
        if not (abs(x) < 1e3 and abs(y) < 1e3):
            break                               # diverging
    return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


def _kernel_source(grey, corners, n_modules, settings, lens, px_passes, out, failed):
    """Refined corners into `out` (K, 4, 2) and which tags failed into `failed` (K,), for the
    settings record `settings` (see _KERNEL_RECORD). Passes from `px_passes` on fit the lines in the normalised
    undistorted coordinates of the polynomial lens `lens` (see _undistort_point_source) and
    map the corners back through it; without a lens, `px_passes` is at least the number of
    passes.

    One function, not split into helpers: its passes' parts (side fit, line fit,
    undistortion, intersection) as separate inlined functions make the compiled code slower
    (benchmarks/detection.py --refine-only). The settings are read from the record once, here,
    into locals, and handed to _measure_side by keyword: read inside the loops, fast-math
    compiles them to code that rounds differently.
    """
    ks = settings[()]
    n_along_max = ks.n_along
    n_along_first = ks.n_along_first
    n_across = ks.n_across
    window_modules = ks.window_modules
    min_w = ks.min_window_px
    max_w = ks.max_window_px
    end_margin = ks.end_margin_px
    iterations = ks.iterations
    min_contrast = ks.min_contrast
    max_shift = ks.max_shift_px
    first_window = ks.first_pass_window
    max_iterations = ks.max_iterations
    tolerance = ks.tolerance_px
    K = corners.shape[0]
    H, W = grey.shape
    out[:] = corners
    failed[:] = True
    if H < 2 or W < 2:
        return
    xs = np.empty(n_along_max)
    ys = np.empty(n_along_max)
    ok = np.empty(n_along_max, np.bool_)
    trap_sum = np.empty(n_along_max)
    lines = np.empty((4, 3))
    cur = np.empty((4, 2))
    new = np.empty((4, 2))
    for k in range(K):
        for i in range(4):
            cur[i, 0] = corners[k, i, 0]
            cur[i, 1] = corners[k, i, 1]
        perim = 0.0
        for i in range(4):
            j = (i + 1) % 4
            perim += np.hypot(cur[j, 0] - cur[i, 0], cur[j, 1] - cur[i, 1])
        module = perim / 4.0 / n_modules
        last_move = 0.0
        n_ok = 0
        for it in range(max(iterations, max_iterations)):
            if it >= iterations and last_move < tolerance:
                break                   # converged: extra passes only for tags still moving
            n_along = n_along_first if it == 0 else n_along_max
            widen = first_window if (it == 0 and iterations > 1) else 1.0
            last_move = 0.0
            good = True
            for i in range(4):
                j = (i + 1) % 4
                xo = 0.5 * (cur[(i + 2) % 4, 0] + cur[(i + 3) % 4, 0])
                yo = 0.5 * (cur[(i + 2) % 4, 1] + cur[(i + 3) % 4, 1])
                if not _measure_side(grey, cur[i, 0], cur[i, 1], cur[j, 0], cur[j, 1], xo, yo, n_modules,
                                     n_along=n_along, n_across=n_across, window_modules=window_modules,
                                     min_w=min_w, max_w=max_w, end_margin=end_margin,
                                     min_contrast=min_contrast, widen=widen, xs=xs, ys=ys, ok=ok,
                                     trap_sum=trap_sum):
                    good = False
                    break
                floor = 0.02
                if it >= px_passes:             # edge points to undistorted coordinates
                    floor = 0.02 / lens[0]
                    gx = (xs[0] - lens[2]) / lens[0]      # first guess: no distortion
                    gy = (ys[0] - lens[3]) / lens[1]
                    pu = xs[0]
                    pv = ys[0]
                    i00 = 1.0 / lens[0]
                    i11 = 1.0 / lens[1]
                    i01 = i10 = 0.0
                    for m in range(n_along):
                        if ok[m]:
                            # guess: the previous point's solution moved by the local inverse
                            du = xs[m] - pu
                            dv = ys[m] - pv
                            pu = xs[m]
                            pv = ys[m]
                            good_m, x, y, j00, j01, j10, j11 = _undistort_point(
                                lens, xs[m], ys[m], gx + i00 * du + i01 * dv, gy + i10 * du + i11 * dv)
                            ok[m] = good_m
                            if good_m:
                                xs[m] = x
                                ys[m] = y
                                gx, gy, i00, i01, i10, i11 = x, y, j00, j01, j10, j11
                # weighted total least squares, then one robust pass
                a = b = c = 0.0
                for rnd in range(2):
                    sw = 0.0
                    sx = 0.0
                    sy = 0.0
                    for m in range(n_along):
                        if ok[m]:
                            sw += 1.0
                            sx += xs[m]
                            sy += ys[m]
                    if sw < 4:
                        good = False
                        break
                    cx, cy = sx / sw, sy / sw
                    sxx = syy = sxy = 0.0
                    for m in range(n_along):
                        if ok[m]:
                            ddx, ddy = xs[m] - cx, ys[m] - cy
                            sxx += ddx * ddx
                            syy += ddy * ddy
                            sxy += ddx * ddy
                    # direction of largest spread: the principal eigenvector of the scatter
                    # matrix, in the form without cancellation for either sign of sxx - syy
                    dd = sxx - syy
                    rr = np.sqrt(dd * dd + 4.0 * sxy * sxy)
                    if dd >= 0:
                        ux, uy = dd + rr, 2.0 * sxy
                    else:
                        ux, uy = 2.0 * sxy, rr - dd
                    un = np.sqrt(ux * ux + uy * uy)
                    if un > 0:
                        a, b = -uy / un, ux / un
                    else:
                        a, b = 0.0, 1.0
                    c = -(a * cx + b * cy)
                    if rnd == 0:
                        ms = 0.0
                        for m in range(n_along):
                            if ok[m]:
                                r = a * xs[m] + b * ys[m] + c
                                ms += r * r
                        thr = max(6.25 * ms / sw, floor * floor)
                        for m in range(n_along):
                            if ok[m]:
                                r = a * xs[m] + b * ys[m] + c
                                ok[m] = r * r <= thr
                if not good:
                    break
                lines[i, 0], lines[i, 1], lines[i, 2] = a, b, c
            if not good:
                continue            # this pass failed: keep the corners, try the next pass
            for i in range(4):
                h = (i + 3) % 4
                pa, pb, pc = lines[h, 0], lines[h, 1], lines[h, 2]
                qa, qb, qc = lines[i, 0], lines[i, 1], lines[i, 2]
                z = pa * qb - pb * qa
                if abs(z) < 1e-12:
                    good = False
                    break
                new[i, 0] = (pb * qc - pc * qb) / z
                new[i, 1] = (pc * qa - pa * qc) / z
            if good and it >= px_passes:        # corners back to distorted pixels
                for i in range(4):
                    xd, yd, rad, _, _, _ = _distort(new[i, 0], new[i, 1], lens[4], lens[5], lens[6],
                                                    lens[7], lens[8], False)
                    new[i, 0] = lens[0] * xd + lens[2]
                    new[i, 1] = lens[1] * yd + lens[3]
                    good = good and rad > 0            # not beyond the lens model's fold
            if good:
                for i in range(4):
                    last_move = max(last_move, np.hypot(new[i, 0] - cur[i, 0], new[i, 1] - cur[i, 1]))
                cur[:, :] = new
                n_ok += 1
        shift = 0.0
        for i in range(4):
            shift = max(shift, np.hypot(cur[i, 0] - corners[k, i, 0], cur[i, 1] - corners[k, i, 1]))
        if n_ok > 0 and shift <= max(max_shift * module, 1.0):
            failed[k] = False
            for i in range(4):
                out[k, i, 0] = cur[i, 0]
                out[k, i, 1] = cur[i, 1]


if _numba is not None:  # pragma: no branch
    _jit = _numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
    _bilinear = _numba.njit(nogil=True, error_model="numpy", fastmath=True,
                            inline="always")(_bilinear_source)
    _bilinear_clamped = _numba.njit(nogil=True, error_model="numpy", fastmath=True,
                                    inline="always")(_bilinear_clamped_source)
    _measure_side = _numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True,
                                inline="always")(_measure_side_source)
    _distort = _numba.njit(nogil=True, error_model="numpy", fastmath=True,
                           inline="always")(polynomial_distortion)
    _undistort_point = _numba.njit(nogil=True, error_model="numpy", fastmath=True,
                                   inline="always")(_undistort_point_source)
    _edge_points_kernel = _jit(_edge_points_kernel_source)
    _kernel = _jit(_kernel_source)
else:  # pragma: no cover
    _bilinear = _bilinear_clamped = _measure_side = _distort = _undistort_point = None
    _edge_points_kernel = _kernel = None


#: Per-camera results for calibration cameras (frozen, but unhashable: arrays inside), looked
#: up by identity: id -> (camera, value).
_BY_IDENTITY: dict = {}


def _by_identity(obj, make):
    hit = _BY_IDENTITY.get(id(obj))
    if hit is not None and hit[0] is obj:
        return hit[1]
    value = make(obj)
    if len(_BY_IDENTITY) >= 64:
        _BY_IDENTITY.clear()
    _BY_IDENTITY[id(obj)] = (obj, value)          # the reference keeps the id from being reused
    return value


_NO_LENS = np.zeros(9)


def _refine_compiled(grey, corners, n_modules, s: EdgeRefineSettings, lens=None) -> np.ndarray:
    """The compiled kernel; `lens` (fx, fy, cx, cy, k1, k2, k3, p1, p2): the first pass in
    pixels, the others in the lens's undistorted coordinates (as the array code)."""
    if not corners.flags.c_contiguous:
        corners = np.ascontiguousarray(corners)
    # outputs are passed in: returning arrays would box them in Python code inside the call,
    # where a Ctrl-C's KeyboardInterrupt surfaces as a SystemError
    out, failed = np.empty_like(corners), np.empty(len(corners), np.bool_)
    _kernel(grey, corners, float(n_modules), s._kernel_record,
            _NO_LENS if lens is None else lens, 1 << 30 if lens is None else 1, out, failed)
    return out, failed


def _polynomial_lens(camera):
    """(fx, fy, cx, cy, k1, k2, k3, p1, p2) of a pinhole camera without skew whose distortion
    is OpenCV's 5-coefficient polynomial (or fewer), else None (the array code handles it)."""
    if getattr(camera, "model", "pinhole") != "pinhole":
        return None
    K = camera.matrix
    d = camera.distortion
    if len(d) not in (0, 4, 5) or K[0][1] != 0 or K[2][2] != 1:
        return None
    k1, k2, p1, p2, k3 = (list(d) + [0.0] * 5)[:5]
    return np.array([K[0][0], K[1][1], K[0][2], K[1][2], k1, k2, k3, p1, p2], dtype=np.float64)
