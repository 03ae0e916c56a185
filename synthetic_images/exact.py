"""Exact renders of single planar patterns with known true geometry: tags, discs and boards.

These are the reference instruments of the detection and corner tests and benchmarks: small
and unhurried, but each pixel is a known integral of an ideal pattern, so the true corner and
centre positions are known exactly. The full scene renderer (cameras, lenses, a moving
subject) is :mod:`synthetic_images.render`.

Pixel coordinates follow OpenCV: x = column, y = row, origin at the centre of the top-left
pixel; a pixel covers the square ``[x - 0.5, x + 0.5) x [y - 0.5, y + 0.5)``.

What is rendered, and how:

* **Square tags** (:func:`render_tags`): ArUco tags (:func:`tag_bits`) drawn through a
  homography ``H`` from tag coordinates, the unit square of the whole printed marker with its
  border (``(0, 0)`` top-left, ``(1, 0)`` top-right, ``(1, 1)`` bottom-right, ``(0, 1)``
  bottom-left: OpenCV's corner order), to pixels. Each pixel is the mean of
  ``supersample x supersample`` point samples on a regular grid over its square, each mapped
  back through ``H⁻¹`` (inverse mapping) and given the colour of the module it falls in, so a
  pixel is the area average of the ideal pattern in steps of ``1 / supersample**2`` of the
  contrast, and the true corners are exactly ``H @ (corner, 1)`` (:func:`tag_corners`). A lens
  can be added: ``H`` then maps to an undistorted plane and the samples are taken there.
* **Discs and shaded spheres** (:func:`render_discs`): filled circles, flat or darkened towards
  the rim like a Lambertian sphere lit from the camera, area-averaged the same way; the
  silhouette's centre is the disc's centre.
* **Calibration boards** (:func:`render_board`): a :class:`~calibration.boards.CharucoBoard`
  or :class:`~calibration.boards.Chessboard` seen through a board-plane homography
  (:func:`board_homography`, :func:`board_view`). The cell colours come from OpenCV's own
  board image generated at one pixel per "module" (the largest length that divides the
  square, the marker gap and the marker bits: :func:`board_cells`), so the pattern is
  OpenCV's exactly and its edges are analytic. Each pixel is the mean of ``supersample**2``
  sub-samples, stratified and jittered independently per pixel (seeded), so its value is an
  unbiased estimate of the exact area integral: a regular grid would quantise edges to
  ``1 / supersample`` px in a pattern that repeats from pixel to pixel and bias corner
  positions by up to ``1 / (2 supersample)`` px, while jitter turns that into small
  independent noise. The true corners are :func:`board_corners`.
* **Spheres through a lens** (:func:`render_spheres`): spheres seen by a
  :class:`~calibration.camera.Camera`, its distortion included. Every sub-pixel sample is
  back-projected through the camera (``Camera.undistort``) and its ray intersected with the
  spheres analytically, so a sphere's silhouette is the true section of its tangent cone,
  distorted by the lens: the shift of the silhouette's centre away from the image of the
  sphere's centre (perspective) and the lens distortion are both in the image, as a real camera
  records them. :func:`sphere_outline` is that silhouette's exact outline (the projected
  tangent circle) and :func:`polygon_centroid_area` its centroid and area: the references of
  the sphere-centre correction (:func:`capture.blobs.correct_sphere_centres`).
"""

from __future__ import annotations

import math
from fractions import Fraction

import cv2
import numpy as np

from calibration.boards import CharucoBoard, Chessboard
from synthetic_images.render import RenderError

__all__ = [
    "UNIT_SQUARE", "board_cells", "board_corners", "board_homography", "board_view", "homography_to",
    "polygon_centroid_area", "project_board", "random_tag_corners", "render_board", "render_discs",
    "render_spheres", "render_tags", "sphere_outline", "tag_bits", "tag_corners",
]

#: The tag's corners in tag coordinates (4, 2), OpenCV's order (clockwise from the top-left).
UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


# --------------------------------------------------------------------------- tags and discs


def tag_bits(dictionary, tag_id: int, border_bits: int = 1) -> np.ndarray:
    """The tag's modules as a boolean array of shape (n, n), True = white, border included.

    Parameters
    ----------
    dictionary : cv2.aruco.Dictionary or int
        The dictionary, or the id of one of OpenCV's predefined dictionaries.
    tag_id : int
        The tag's id in the dictionary.
    border_bits : int
        Width of the black border, in modules.
    """
    if isinstance(dictionary, int):
        dictionary = cv2.aruco.getPredefinedDictionary(dictionary)
    n = dictionary.markerSize + 2 * border_bits
    img = cv2.aruco.generateImageMarker(dictionary, int(tag_id), n, borderBits=border_bits)
    return img > 127


def homography_to(corners_px) -> np.ndarray:
    """Homography (3, 3) from tag coordinates (the unit square) to the given image corners.

    Parameters
    ----------
    corners_px : array_like of shape (4, 2)
        The tag's corners in pixels, OpenCV's order.
    """
    return cv2.getPerspectiveTransform(UNIT_SQUARE.astype(np.float32),
                                       np.asarray(corners_px, np.float32)).astype(np.float64)


def random_tag_corners(rng, center, width, *, tilt=0.35, rotation=None) -> np.ndarray:
    """Corners (4, 2), pixels, of a tag about `width` px wide, rotated and seen obliquely.

    The square is rotated in plane, then tilted out of plane by up to `tilt` radians about a
    random axis and seen through a pinhole at four widths' distance, which gives a general
    perspective quadrilateral in OpenCV's (clockwise) corner order.

    Parameters
    ----------
    rng : numpy.random.Generator
    center : array_like of shape (2,)
        Where the tag's centre is seen, pixels.
    width : float
        The tag's side before the tilt, pixels.
    tilt : float
        Largest out-of-plane tilt, radians.
    rotation : float, optional
        In-plane rotation, radians; uniform in [-pi, pi) when None.
    """
    rot = rng.uniform(-np.pi, np.pi) if rotation is None else rotation
    sq = (UNIT_SQUARE - 0.5) * width
    c, s = np.cos(rot), np.sin(rot)
    sq = sq @ np.array([[c, s], [-s, c]])
    axis = rng.uniform(-np.pi, np.pi)
    ang = rng.uniform(-tilt, tilt)
    a = np.array([np.cos(axis), np.sin(axis), 0.0])
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K
    f = 4.0 * width                      # viewing distance: strong but plausible perspective
    p = np.c_[sq, np.zeros(4)] @ R.T + [0, 0, f]
    proj = f * p[:, :2] / p[:, 2:]
    return proj + np.asarray(center, float)


def render_tags(size, tags, *, supersample: int = 8, background: float = 255.0,
                dark: float = 0.0, light: float = 255.0, margin: float = 0.0,
                to_plane=None, from_plane=None) -> np.ndarray:
    """Render tags into a float64 grey image of shape ``(height, width)``.

    Parameters
    ----------
    size : (int, int)
        Image (width, height) in pixels.
    tags : list of (bits, H)
        `bits` (n, n) bool (True = light, as :func:`tag_bits`), `H` (3, 3) homography from tag
        coordinates to pixels (or to the lens's undistorted plane, with `to_plane`).
    supersample : int
        Point samples per pixel side.
    background, dark, light : float
        Grey levels of the image outside the tags, of the dark and of the light modules.
    margin : float
        White quiet zone around each tag, in tag widths (drawn in `light`).
    to_plane, from_plane : callable, optional
        Lens distortion: `H` then maps tag coordinates to an undistorted plane (e.g.
        normalised camera coordinates); ``to_plane(px (N, 2)) -> (N, 2)`` takes pixel samples
        there and ``from_plane`` maps plane points to pixels.

    Returns
    -------
    ndarray of shape (height, width), float64
    """
    w, h = size
    img = np.full((h, w), float(background))
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    for bits, H in tags:
        n = bits.shape[0]
        Hinv = np.linalg.inv(H)
        outline = UNIT_SQUARE * (1 + 2 * margin) - margin
        if from_plane is not None:     # a dense outline: sides are curved in the image
            tt = np.linspace(0, 1, 33)[:, None]
            outline = np.concatenate([a + tt * (b - a) for a, b in zip(outline, np.roll(outline, -1, 0))])
        q = np.c_[outline, np.ones(len(outline))] @ H.T
        q = q[:, :2] / q[:, 2:]
        if from_plane is not None:
            q = np.asarray(from_plane(q))
        x0, y0 = np.maximum(np.floor(q.min(0)) - 1, 0).astype(int)
        x1, y1 = np.minimum(np.ceil(q.max(0)) + 2, [w, h]).astype(int)
        if x1 <= x0 or y1 <= y0:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(float)
        sx = xs[..., None, None] + offs[None, :]            # (rows, cols, S, S)
        sy = ys[..., None, None] + offs[:, None]
        if to_plane is not None:
            sx, sy = np.broadcast_arrays(sx, sy)
            shape = sx.shape
            pl = np.asarray(to_plane(np.stack([sx.ravel(), sy.ravel()], -1)))
            sx, sy = pl[:, 0].reshape(shape), pl[:, 1].reshape(shape)
        den = Hinv[2, 0] * sx + Hinv[2, 1] * sy + Hinv[2, 2]
        u = (Hinv[0, 0] * sx + Hinv[0, 1] * sy + Hinv[0, 2]) / den
        v = (Hinv[1, 0] * sx + Hinv[1, 1] * sy + Hinv[1, 2]) / den
        inside = (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
        in_margin = (u >= -margin) & (u < 1 + margin) & (v >= -margin) & (v < 1 + margin)
        col = np.clip((u * n).astype(int), 0, n - 1)
        row = np.clip((v * n).astype(int), 0, n - 1)
        val = np.where(bits[row, col], light, dark)
        patch = img[y0:y1, x0:x1]
        base = np.broadcast_to(patch[..., None, None], val.shape)
        samples = np.where(inside, val, np.where(in_margin, light, base))
        img[y0:y1, x0:x1] = samples.mean(axis=(2, 3))
    return img


def tag_corners(H, from_plane=None) -> np.ndarray:
    """True corners (4, 2), pixels, of a tag drawn through `H` (OpenCV's order).

    Parameters
    ----------
    H : array_like of shape (3, 3)
        Homography from tag coordinates to pixels (or to the undistorted plane).
    from_plane : callable, optional
        The lens's map from the undistorted plane to pixels, as in :func:`render_tags`.
    """
    q = np.c_[UNIT_SQUARE, np.ones(4)] @ np.asarray(H).T
    q = q[:, :2] / q[:, 2:]
    return q if from_plane is None else np.asarray(from_plane(q))


def render_discs(size, discs, *, background=(128, 128, 128), supersample: int = 8,
                 shading: float = 0.0, base=None) -> np.ndarray:
    """Render filled discs (or shaded spheres) into a float64 BGR image (height, width, 3).

    Parameters
    ----------
    size : (int, int)
        Image (width, height) in pixels.
    discs : list of (center (2,), radius, bgr (3,))
        Centre in pixels, radius in pixels, colour on 0..255.
    background : (3,) float
        BGR colour of the image outside the discs.
    supersample : int
        Point samples per pixel side.
    shading : float
        0 draws flat discs; > 0 darkens towards the rim like a Lambertian sphere lit from the
        camera: colour * (1 - shading * (1 - cos)), cos = sqrt(1 - r²/R²). The silhouette
        centre stays the disc centre.
    base : ndarray of shape (height, width, 3), optional
        Image to draw on instead of a uniform `background`.

    Returns
    -------
    ndarray of shape (height, width, 3), float64
    """
    w, h = size
    img = np.empty((h, w, 3))
    img[:] = np.asarray(background, float) if base is None else base
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    for center, radius, bgr in discs:
        cx, cy = center
        x0, y0 = max(int(np.floor(cx - radius)) - 1, 0), max(int(np.floor(cy - radius)) - 1, 0)
        x1, y1 = min(int(np.ceil(cx + radius)) + 2, w), min(int(np.ceil(cy + radius)) + 2, h)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(float)
        sx = xs[..., None, None] + offs[None, :] - cx
        sy = ys[..., None, None] + offs[:, None] - cy
        r2 = (sx ** 2 + sy ** 2) / radius ** 2
        inside = r2 < 1.0
        cos = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
        gain = 1.0 - shading * (1.0 - cos)
        patch = img[y0:y1, x0:x1]
        col = np.asarray(bgr, float)
        samples = np.where(inside[..., None], gain[..., None] * col,
                           patch[:, :, None, None, :])
        img[y0:y1, x0:x1] = samples.mean(axis=(2, 3))
    return img


# --------------------------------------------------------------------------- boards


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
        raise RenderError(f"board lengths {board.square_length}, {board.marker_length} have no "
                          "small common module; pick lengths that are multiples of one unit")
    return float(m), int(n_sq), int(mk / m)


def board_cells(board) -> tuple[np.ndarray, float, tuple[float, float]]:
    """The board's colour lookup image (one pixel per module), module length and its origin.

    Parameters
    ----------
    board : CharucoBoard or Chessboard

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
        raise RenderError("OpenCV's board image is not uniform per module; the board's lengths do "
                          "not align with its module: pick lengths that are multiples of one unit")
    if board.inverted:
        cells = 255 - cells
    return np.ascontiguousarray(cells), module, (0.0, 0.0)


def board_homography(matrix, rotation_matrix, translation) -> np.ndarray:
    """Homography (3, 3) from the board plane (x, y, metres) to pixels, pinhole without distortion.

    ``x_cam = R @ x_board + t``; ``H = K [r1 r2 t]``.

    Parameters
    ----------
    matrix : array_like of shape (3, 3)
        Camera matrix K, pixels.
    rotation_matrix : array_like of shape (3, 3)
        R, board to camera.
    translation : array_like of shape (3,)
        t, metres.
    """
    K = np.asarray(matrix, float)
    R = np.asarray(rotation_matrix, float)
    t = np.asarray(translation, float)
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def project_board(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Board points (..., 2), metres, to pixels (..., 2) through the homography `H` (3, 3)."""
    X = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1) @ H.T
    return X[..., :2] / X[..., 2:]


def render_board(board, H, size, *, supersample: int = 8, background: int | None = None,
                 blur_sigma: float = 0.0, noise_sigma: float = 0.0, rng=None,
                 black: float = 20.0, white: float = 230.0) -> np.ndarray:
    """Render `board` seen through homography `H` into a (height, width) uint8 image.

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    H : ndarray of shape (3, 3)
        Board (x, y) metres -> pixels.
    size : (int, int)
        Image (width, height) in pixels.
    supersample : int
        Sub-samples per pixel side (box-filter pixel integration).
    background : int, optional
        Lookup value outside the board (default white, black for inverted ChArUco).
    blur_sigma, noise_sigma : float
        Optional Gaussian blur (pixels) and additive Gaussian noise (grey levels).
    rng : numpy.random.Generator, optional
        Source of the noise (seeded with 0 when None); the sub-sample jitter has its own seed.
    black, white : float
        Grey levels of the printed black and white.

    Returns
    -------
    ndarray of shape (height, width), uint8
    """
    w, h = size
    cells, module, (ox, oy) = board_cells(board)
    if background is None:
        background = 0 if getattr(board, "inverted", False) else 255
    rows, cols = cells.shape
    Hinv = np.linalg.inv(H)
    # bounding box of the board (with one module of margin) in the image
    corners = np.array([[ox, oy], [ox + cols * module, oy], [ox + cols * module, oy + rows * module],
                        [ox, oy + rows * module]])
    pc = project_board(H, corners)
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


def board_corners(board, H) -> np.ndarray:
    """Exact pixel positions (P, 2) of every board corner, in id order, through `H` (3, 3)."""
    return project_board(H, np.asarray(board.object_points)[:, :2])


def board_view(board, *, px_per_square: float, tilt_deg: float, size=(960, 540), tilt_axis_deg=0.0,
               roll_deg: float = 0.0, focal: float = 800.0, center_offset=(0.0, 0.0)):
    """A board seen at a tilt, scaled so that a square spans about `px_per_square` px.

    The board centre is on the optical axis (plus `center_offset` pixels); the board is
    rotated by `tilt_deg` about an in-plane axis at `tilt_axis_deg` from its x axis, and by
    `roll_deg` about its normal.

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    px_per_square : float
        A square's side in the image at the board's centre, pixels.
    tilt_deg, tilt_axis_deg, roll_deg : float
        Degrees.
    size : (int, int)
        Image (width, height) in pixels.
    focal : float
        Focal length, pixels.
    center_offset : (float, float)
        Principal point's offset from the image centre, pixels.

    Returns
    -------
    H : ndarray of shape (3, 3)
        Board plane (metres) to pixels.
    K : ndarray of shape (3, 3)
    R : ndarray of shape (3, 3)
        Board to camera.
    t : ndarray of shape (3,)
        Metres.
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
    return board_homography(K, R, t), K, R, t


# --------------------------------------------------------------------------- spheres through a lens


def render_spheres(camera, spheres, *, background=(40, 40, 40), supersample: int = 6,
                   noise: float = 0.0, seed: int = 0, shading: float = 0.3, light=None,
                   ambient: float = 0.6) -> np.ndarray:
    """Render spheres seen by a camera (its lens model included) into a uint8 BGR image.

    Parameters
    ----------
    camera : calibration.camera.Camera
        Intrinsics, distortion and pose; the image has the camera's size.
    spheres : list of (centre (3,), radius, bgr (3,))
        Centre in lab metres, radius in metres, colour on 0..255. Nearer spheres hide farther
        ones (painter's order).
    background : (3,) float
        BGR colour of the image outside the spheres, 0..255.
    supersample : int
        Point samples per pixel side (each back-projected through the lens).
    noise : float
        Standard deviation of Gaussian noise added to every pixel, grey levels.
    seed : int
        Seed of the noise.
    shading : float
        Lambertian darkening towards the rim, lit from the camera: colour * (1 - shading *
        (1 - cos)), cos the cosine between the surface normal and the ray; the silhouette is
        unchanged.
    light : array_like of shape (3,), optional
        Lit instead by a directional light (lab unit vector towards it) and an ambient term:
        colour * (ambient + (1 - ambient) max(0, n . light)), n the surface normal; the side
        away from the light is darker, as under a lab's lights.
    ambient : float
        The ambient share with `light`.

    Returns
    -------
    ndarray of shape (height, width, 3), uint8
    """
    w, h = camera.size
    img = np.empty((h, w, 3))
    img[:] = np.asarray(background, float)
    C = camera.center
    order = sorted(range(len(spheres)), key=lambda k: -np.linalg.norm(spheres[k][0] - C))
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    for k in order:                                      # far to near: painter's order
        S, r, bgr = spheres[k]
        S = np.asarray(S, float)
        u, v = camera.project(S)
        dist = np.linalg.norm(S - C)
        f = camera.matrix[0, 0]
        rad = 1.6 * f * r / np.sqrt(max(dist ** 2 - r ** 2, 1e-12)) + 3
        x0, y0 = max(int(u - rad), 0), max(int(v - rad), 0)
        x1, y1 = min(int(u + rad) + 2, w), min(int(v + rad) + 2, h)
        if x1 <= x0 or y1 <= y0:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(float)
        sx, sy = np.broadcast_arrays(xs[..., None, None] + offs[None, :],
                                     ys[..., None, None] + offs[:, None])
        xy = camera.undistort(np.stack([sx.reshape(-1), sy.reshape(-1)], axis=-1), tol_px=1e-9)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ camera.rotation_matrix
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        q = S - C
        along = d @ q
        miss2 = q @ q - along ** 2
        hit = (along > 0) & (miss2 < r * r)
        cos = np.sqrt(np.clip(1.0 - miss2 / (r * r), 0.0, 1.0))
        if light is None:
            gain = (1.0 - shading * (1.0 - cos))[:, None] * np.asarray(bgr, float)
        else:
            hit_point = C + d * (along - r * cos)[:, None]          # first intersection
            n = (hit_point - S) / r
            lam = np.clip(n @ (np.asarray(light, float) / np.linalg.norm(light)), 0.0, None)
            gain = (ambient + (1.0 - ambient) * lam)[:, None] * np.asarray(bgr, float)
        patch = img[y0:y1, x0:x1]
        base = np.broadcast_to(patch[:, :, None, None, :], sx.shape + (3,)).reshape(-1, 3)
        samples = np.where(hit[:, None], gain, base).reshape(sx.shape + (3,))
        img[y0:y1, x0:x1] = samples.mean(axis=(2, 3))
    if noise:
        img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def sphere_outline(camera, centre, radius, n: int = 4096) -> np.ndarray:
    """The exact outline of a sphere's silhouette: its tangent circle projected through the lens.

    Parameters
    ----------
    camera : calibration.camera.Camera
    centre : array_like of shape (3,)
        Sphere centre, lab metres.
    radius : float
        Metres.
    n : int
        Points on the outline.

    Returns
    -------
    ndarray of shape (n, 2)
        Distorted pixels, in order round the outline.

    Notes
    -----
    The rays from the camera centre ``C`` tangent to a sphere of radius ``r`` at distance ``D``
    touch it on a circle of radius ``r cos(alpha)`` centred ``D - r sin(alpha)`` from ``C``
    along the axis, ``sin(alpha) = r / D``.
    """
    C = camera.center
    q = np.asarray(centre, float) - C
    D = np.linalg.norm(q)
    axis = q / D
    a = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(axis, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    sin_a = radius / D
    cos_a = np.sqrt(1 - sin_a ** 2)
    centre_t = C + axis * (D - radius * sin_a)
    rho = radius * cos_a
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = centre_t + rho * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    return camera.project(pts)


def polygon_centroid_area(poly) -> tuple[np.ndarray, float]:
    """Centroid and area of a closed polygon (shoelace formulas).

    Parameters
    ----------
    poly : array_like of shape (n, 2)
        Vertices in order (either orientation), pixels.

    Returns
    -------
    centroid : ndarray of shape (2,)
        Pixels.
    area : float
        Pixels squared.
    """
    x, y = np.asarray(poly, float).T
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    cx = ((x + xn) * cross).sum() / (6 * area)
    cy = ((y + yn) * cross).sum() / (6 * area)
    return np.array([cx, cy]), abs(area)
