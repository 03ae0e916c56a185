"""A small exact renderer of planar boards, for tests: true corner positions are known.

Each pixel is the mean of ``supersample ** 2`` sub-samples, stratified and jittered
independently per pixel (seeded), so each pixel's value is an unbiased estimate of the
exact area integral: a regular sub-sample grid would quantise edges to 1/supersample px in
a pattern that repeats from pixel to pixel and biases corner positions by up to
1/(2 supersample) px, while jitter turns that into small independent noise. Each sub-sample is
mapped back to the board plane through the inverse homography and takes the colour of the
board cell it falls in. The cell colours come from OpenCV's own board image, generated at
one pixel per "module" (the largest length that divides the square, the marker gap and the
marker bits), so the pattern is OpenCV's exactly and its edges are analytic. Pixel centres
are at integer coordinates (OpenCV's convention).
"""

from __future__ import annotations

import math
from fractions import Fraction

import cv2
import numpy as np

from calibration.boards import CharucoBoard, Chessboard


def _module(board: CharucoBoard) -> tuple[float, int, int]:
    """(module length in metres, modules per square, modules per marker)."""
    bits = board.cv_dictionary.markerSize + 2
    sq = Fraction(board.square_length).limit_denominator(100000)
    mk = Fraction(board.marker_length).limit_denominator(100000)
    bit = mk / bits
    gap = (sq - mk) / 2
    # the module: greatest common divisor of square, gap and bit as fractions
    m = math.gcd(sq.numerator * bit.denominator * gap.denominator,
                 bit.numerator * sq.denominator * gap.denominator,
                 gap.numerator * sq.denominator * bit.denominator)
    m = Fraction(m, sq.denominator * bit.denominator * gap.denominator)
    n_sq = sq / m
    if n_sq.denominator != 1 or n_sq > 200:
        raise ValueError(f"board lengths {board.square_length}, {board.marker_length} have no "
                         "small common module; pick lengths that are multiples of one unit")
    return float(m), int(n_sq), int(mk / m)


def cell_image(board) -> tuple[np.ndarray, float, tuple[float, float]]:
    """Board colour lookup image (one pixel per module), module length and its origin.

    Returns
    -------
    cells : ndarray of shape (rows, cols), uint8
    module : float
        Metres per lookup pixel.
    origin : (float, float)
        Board-frame (x, y) of the lookup image's top-left corner, metres.
    """
    if isinstance(board, Chessboard):
        nx, ny = board.squares
        j, i = np.mgrid[0:ny, 0:nx]
        cells = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
        s = board.square_length
        return cells, s, (-s, -s)
    module, n_sq, _ = _module(board)
    nx, ny = board.squares
    k = 4  # render OpenCV's image at 4 px per module, then take module centres
    img = board.cv_board.generateImage((nx * n_sq * k, ny * n_sq * k), marginSize=0, borderBits=1)
    cells = img[k // 2::k, k // 2::k]
    blocks = img.reshape(ny * n_sq, k, nx * n_sq, k)
    if not (blocks.min(axis=(1, 3)) == blocks.max(axis=(1, 3))).all():
        raise ValueError("OpenCV's board image is not uniform per module; lengths do not align")
    if board.inverted:
        cells = 255 - cells
    return np.ascontiguousarray(cells), module, (0.0, 0.0)


def homography(matrix, rotation_matrix, translation) -> np.ndarray:
    """Board plane (x, y, metres) to pixels for a pinhole camera without distortion.

    ``x_cam = R @ x_board + t``; ``H = K [r1 r2 t]``.
    """
    K = np.asarray(matrix, float)
    R = np.asarray(rotation_matrix, float)
    t = np.asarray(translation, float)
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Board points (..., 2) metres to pixels (..., 2) through `H`."""
    X = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1) @ H.T
    return X[..., :2] / X[..., 2:]


def render(board, H, size, *, supersample: int = 8, background: int | None = None,
           blur_sigma: float = 0.0, noise_sigma: float = 0.0, rng=None,
           black: float = 20.0, white: float = 230.0) -> np.ndarray:
    """Render `board` seen through homography `H` into a (height, width) uint8 image.

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    H : ndarray of shape (3, 3)
        Board (x, y) metres -> pixels.
    size : (int, int)
        (width, height).
    supersample : int
        Sub-samples per pixel side (box-filter pixel integration).
    background : int, optional
        Lookup value outside the board (default white, black for inverted ChArUco).
    blur_sigma, noise_sigma : float
        Optional Gaussian blur (pixels) and additive Gaussian noise (grey levels).
    black, white : float
        Grey levels of the printed black and white.
    """
    w, h = size
    cells, module, (ox, oy) = cell_image(board)
    if background is None:
        background = 0 if getattr(board, "inverted", False) else 255
    rows, cols = cells.shape
    Hinv = np.linalg.inv(H)
    # bounding box of the board (with one module of margin) in the image
    corners = np.array([[ox, oy], [ox + cols * module, oy], [ox + cols * module, oy + rows * module],
                        [ox, oy + rows * module]])
    pc = project(H, corners)
    x0 = int(max(0, np.floor(pc[:, 0].min()) - 2))
    x1 = int(min(w, np.ceil(pc[:, 0].max()) + 3))
    y0 = int(max(0, np.floor(pc[:, 1].min()) - 2))
    y1 = int(min(h, np.ceil(pc[:, 1].max()) + 3))
    out = np.full((h, w), float(background))
    if x1 > x0 and y1 > y0:
        s = supersample
        jitter = np.random.default_rng(12345)
        acc = np.zeros((y1 - y0, x1 - x0))
        xs = np.arange(x0, x1, dtype=float)
        ys = np.arange(y0, y1, dtype=float)
        for i in range(s):  # a loop over sub-sample groups, vectorised over pixels
            # stratified jitter: sub-sample (i, j) uniform in its cell, independently per pixel
            shape = (len(ys), len(xs), s)
            X = xs[None, :, None] + (np.arange(s) + jitter.random(shape)) / s - 0.5
            Y = ys[:, None, None] + (i + jitter.random(shape)) / s - 0.5
            q = Hinv[:, 0, None, None, None] * X + Hinv[:, 1, None, None, None] * Y \
                + Hinv[:, 2, None, None, None]
            bx = q[0] / q[2]
            by = q[1] / q[2]
            ci = np.floor((bx - ox) / module).astype(np.int64)
            cj = np.floor((by - oy) / module).astype(np.int64)
            inside = (ci >= 0) & (ci < cols) & (cj >= 0) & (cj < rows)
            val = np.where(inside, cells[np.clip(cj, 0, rows - 1), np.clip(ci, 0, cols - 1)],
                           background).astype(float)
            acc += val.sum(axis=-1)
        out[y0:y1, x0:x1] = acc / (s * s)
    out = black + (white - black) * out / 255.0
    if blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma)
    if noise_sigma > 0:
        rng = np.random.default_rng(0) if rng is None else rng
        out = out + rng.normal(0.0, noise_sigma, out.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def true_corners(board, H) -> np.ndarray:
    """Exact pixel positions (P, 2) of every board corner, in id order."""
    return project(H, np.asarray(board.object_points)[:, :2])


def view(board, *, px_per_square: float, tilt_deg: float, size=(960, 540), tilt_axis_deg=0.0,
         roll_deg: float = 0.0, focal: float = 800.0, center_offset=(0.0, 0.0)):
    """Homography of a board seen at a tilt, scaled so a square spans ~`px_per_square` px.

    The board centre is on the optical axis (plus `center_offset` pixels); it is rotated by
    `tilt_deg` about an in-plane axis at `tilt_axis_deg` from its x axis, and by `roll_deg`
    about its normal.
    """
    w, h = size
    K = np.array([[focal, 0, (w - 1) / 2 + center_offset[0]], [0, focal, (h - 1) / 2 + center_offset[1]],
                  [0, 0, 1]])
    distance = focal * board.square_length / px_per_square
    a = math.radians(tilt_axis_deg)
    axis = np.array([math.cos(a), math.sin(a), 0.0]) * math.radians(tilt_deg)
    R_tilt, _ = cv2.Rodrigues(axis)
    R_roll, _ = cv2.Rodrigues(np.array([0, 0, math.radians(roll_deg)]))
    R = R_tilt @ R_roll
    nx, ny = board.squares
    centre = np.array([nx * board.square_length / 2, ny * board.square_length / 2, 0.0])
    if isinstance(board, Chessboard):
        centre -= np.array([board.square_length, board.square_length, 0.0])
    t = np.array([0.0, 0.0, distance]) - R @ centre
    return homography(K, R, t), K, R, t
