"""Exact test renders of square tags and coloured discs, with known true geometry.

A tag is drawn through a homography ``H`` that maps tag coordinates (the unit
square of the whole marker, border included: ``(0, 0)`` is the top-left corner
of the printed pattern, ``(1, 0)`` the top-right, ``(1, 1)`` the bottom-right,
``(0, 1)`` the bottom-left, OpenCV's corner order) to image pixels, with the
origin at the centre of the top-left pixel (OpenCV's convention). Each pixel
is the mean of ``supersample x supersample`` point samples spread uniformly
over its square (inverse mapping), so the image is the area average of the
ideal pattern to within ``1 / supersample**2`` grey levels, and the true
corners are exactly ``H @ (corner, 1)``.

This renderer exists for tests and benchmarks only: it is small, slow-ish and
exact. The full scene renderer is ``synthetic_images``.
"""

from __future__ import annotations

import cv2
import numpy as np

UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def tag_bits(dictionary, tag_id: int, border_bits: int = 1) -> np.ndarray:
    """The tag's modules as a boolean (n, n) array, True = white, border included."""
    if isinstance(dictionary, int):
        dictionary = cv2.aruco.getPredefinedDictionary(dictionary)
    n = dictionary.markerSize + 2 * border_bits
    img = cv2.aruco.generateImageMarker(dictionary, int(tag_id), n, borderBits=border_bits)
    return img > 127


def homography_to(corners_px) -> np.ndarray:
    """Homography (3, 3) from tag coordinates (unit square) to the given image corners (4, 2)."""
    return cv2.getPerspectiveTransform(UNIT_SQUARE.astype(np.float32),
                                       np.asarray(corners_px, np.float32)).astype(np.float64)


def random_tag_corners(rng, center, width, *, tilt=0.35, rotation=None) -> np.ndarray:
    """Corners (4, 2) of a tag about `width` px wide, rotated and seen obliquely.

    The square is rotated in plane, then tilted out of plane by up to `tilt`
    radians about a random axis and seen through a pinhole, which gives a
    general perspective quadrilateral in OpenCV's (clockwise) corner order.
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
    size : (width, height)
        Image size in pixels.
    tags : list of (bits, H)
        `bits` (n, n) bool (True = light), `H` (3, 3) homography from tag
        coordinates to pixels.
    margin : float
        White quiet zone around each tag, in tag widths (drawn in `light`).
    to_plane, from_plane : callable, optional
        Lens distortion: `H` then maps tag coordinates to an undistorted plane
        (e.g. normalised camera coordinates); ``to_plane(px (N, 2)) -> (N, 2)``
        takes pixel samples there and ``from_plane`` maps plane points to pixels.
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
    """True corners (4, 2) in pixels of a tag drawn through `H`, OpenCV's order."""
    q = np.c_[UNIT_SQUARE, np.ones(4)] @ np.asarray(H).T
    q = q[:, :2] / q[:, 2:]
    return q if from_plane is None else np.asarray(from_plane(q))


def render_discs(size, discs, *, background=(128, 128, 128), supersample: int = 8,
                 shading: float = 0.0, base=None) -> np.ndarray:
    """Render filled discs (or shaded spheres) into a float64 BGR image (height, width, 3).

    Parameters
    ----------
    discs : list of (center (2,), radius, bgr (3,))
        Centre in pixels (origin at the centre of the top-left pixel), radius in px.
    shading : float
        0 draws flat discs; > 0 darkens towards the rim like a Lambertian sphere
        lit from the camera: colour * (1 - shading * (1 - cos)), cos = sqrt(1 - r²/R²).
        The silhouette centre stays the disc centre.
    base : ndarray (height, width, 3), optional
        Image to draw on instead of a uniform `background`.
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
