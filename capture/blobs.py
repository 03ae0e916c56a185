"""Identical spheres in images: many blobs per colour group, sub-pixel centres, merged blobs split.

A sphere marker set has a few colour groups (one colour for all markers, or 1 to 4 colours
each shared by many markers; for retro-reflective markers under ring lights, one group of
bright blobs on a dark image). In every image each group's pixels (an HSV range, as
:class:`capture.colour.ColourRange`) form connected blobs, and **every** round blob is a
marker candidate, kept with its group index; which marker it is is decided later, in 3D
(:mod:`capture.correspondence`, :mod:`capture.labelling`).

Centres
-------
- A round blob's centre is a coverage-weighted centroid, as in :mod:`capture.colour`: its
  silhouette filled, and each pixel of the boundary band weighted by the fraction of marker
  colour in it, from unmixing the pixel between the marker's and the background's colours
  (``p = alpha m + (1 - alpha) b``, least squares; Porter & Duff 1984). A sphere is shaded:
  its rim is darker on the side away from the light, so ``m`` and ``b`` are taken locally, the
  mean colour of the blob's inner pixels and of the background ring within two pixels of each
  band pixel; one colour for the whole blob would weigh the dark side's rim too little and move
  the centre towards the light by a few tenths of a pixel. A few hundredths of a pixel for an
  area-sampled disc.
- **Perspective correction.** A sphere's silhouette is the section of the cone of rays
  tangent to it, an ellipse whose centre is not the image of the sphere's centre: for a sphere
  of angular radius ``alpha`` seen at ``theta`` off the optical axis, the ellipse centre lies at
  ``tan(theta) cos^2(theta) / (cos^2(theta) - sin^2(alpha))`` from the principal point on the
  normalised image plane, the centre's image at ``tan(theta)``, and the ellipse's area is
  ``pi sin^2(alpha) cos(alpha) / (cos^2(theta) - sin^2(alpha))^(3/2)`` (the section of a right
  circular cone; e.g. Hartley & Zisserman 2004, sec. 8.3 on the image of a sphere).
  :func:`correct_sphere_centres` solves these two relations for ``theta`` and ``alpha`` from a
  blob's undistorted centre and its area (scaled by the lens's local Jacobian), and moves the
  centre back along the radial direction. The shift grows with the sphere's angular size and
  its distance from the image centre: about 0.01 px for a 25 mm sphere 4 m away at the image
  edge, 0.1-0.3 px at 1 m.
- **Outline.** A group's pixels (an HSV range) give a blob; its outline is then where the
  pixels are at least half marker colour (unmixed as above): the colour mask's outline is
  blocky where colour is sampled coarser than the image (video's 4:2:0 chroma), the pixels'
  colours are not.
- **Chroma.** Video stores colour at half the resolution of brightness (4:2:0, ITU-R BT.601)
  and decoders upsample it in blocks, so the outline of a red or blue sphere, whose contrast
  is mostly colour, is blocky and fails the roundness test. A saturated group (its range's
  saturation starts above 0) is found, outlined and centred in the image with its chroma
  (YCrCb Cr and Cb) smoothed by a Gaussian of :data:`CHROMA_SIGMA` px, the brightness
  untouched; white and bright groups use the image as it is.
- **Merged blobs** (two spheres touching or overlapping in the image, one behind the other)
  are not round. A blob below ``min_circularity`` is split when its outline has exactly two
  concavities deep enough (``cv2.convexityDefects``): the outline is cut there and a circle is
  fitted by least squares to each arc (Kasa 1976); each arc is an unoccluded part of a
  sphere's silhouette, so its circle's centre is that sphere's image centre whichever sphere
  is in front. A blob that cannot be split so (three or more spheres, arcs that are not
  circular, a smear) is rejected: a marker missed in one view costs less than a false centre.
  So is a sphere partly hidden by a limb or a plate, whose outline is the occluder's edge
  there: a chord inside the circle fitted to the outline.

References: Kasa I (1976) A circle fitting procedure and its error analysis, IEEE Trans.
Instrum. Meas. 25:8-14. Hartley R, Zisserman A (2004) Multiple View Geometry, 2nd ed.
Porter T, Duff T (1984) Compositing digital images, SIGGRAPH Comput. Graph. 18:253-259.

Conventions: pixels, x = column, y = row, origin at the centre of the top-left pixel
(OpenCV); images are BGR uint8 (floats on 0..255 are rounded; a grey image is taken as
grey BGR). Missing is NaN.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera import Camera
from capture.colour import DEFAULT_COLOURS, ColourRange
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "SPHERE_COLOURS",
    "BlobError",
    "BlobTable",
    "Blobs",
    "correct_sphere_centres",
    "detect_blobs",
    "detect_trial_blobs",
]


class BlobError(MarkerlabError):
    """Bad input to sphere-blob detection."""


#: Colour groups for sphere markers: the painted colours of :data:`capture.colour.DEFAULT_COLOURS`,
#: ``white`` (unsaturated and light: white spheres under room light, their shaded side
#: included, against a darker background) and ``bright`` (any colour, very bright:
#: retro-reflective spheres under ring lights, on a dark image).
#: Gaussian sigma (px) of the chroma smoothing of saturated groups (module docstring): the
#: 2 x 2 blocks of 4:2:0 chroma blend into a round outline.
CHROMA_SIGMA = 0.8

SPHERE_COLOURS: dict[str, ColourRange] = {
    **DEFAULT_COLOURS,
    "white": ColourRange((0, 180), (0, 60), (110, 255)),
    "bright": ColourRange((0, 180), (0, 255), (170, 255)),
}


@dataclass(frozen=True, eq=False)
class Blobs:
    """Sphere blobs found in one image.

    Attributes
    ----------
    centres : ndarray of shape (n, 2)
        Sub-pixel centres, pixels (perspective-corrected when a camera was given).
    radii : ndarray of shape (n,)
        Radius of each blob, pixels (``sqrt(area / pi)``, or the fitted circle's for a split blob).
    areas : ndarray of shape (n,)
        Coverage-weighted area, px² (``pi radius^2`` for a split blob).
    group : ndarray of int of shape (n,)
        Index into `groups` of each blob's colour group.
    split : ndarray of bool of shape (n,)
        True for the centres of a merged blob that was split (less precise: a circle fitted
        to part of the outline).
    groups : tuple of str
        The colour group names, in the order asked.
    n_rejected : int
        Merged or irregular blobs rejected.
    """

    centres: np.ndarray
    radii: np.ndarray
    areas: np.ndarray
    group: np.ndarray
    split: np.ndarray
    groups: tuple[str, ...]
    n_rejected: int = 0

    def __post_init__(self):
        for name in ("centres", "radii", "areas", "group", "split"):
            getattr(self, name).setflags(write=False)

    def __len__(self) -> int:
        return len(self.group)


@dataclass(frozen=True, eq=False)
class BlobTable:
    """The blobs of one camera over a trial: one row per blob, frames in ascending order.

    Parameters
    ----------
    frame : array_like of int of shape (K,)
        Frame index (0-based) of each blob.
    centres : array_like of shape (K, 2)
        Distorted pixel centres ``(x, y)``; rows with NaN are dropped.
    group : array_like of int of shape (K,), optional
        Colour group index of each blob (default all 0).
    radii : array_like of shape (K,), optional
        Blob radii, pixels (NaN = unknown).
    groups : sequence of str
        Colour group names; ``group`` indexes it.
    n_frames : int, optional
        Frames in the trial (default: last frame + 1).

    Notes
    -----
    Rows are sorted by frame (stably) when built, so that a row index is the blob's identity
    in :class:`capture.correspondence.FramePoints`.
    """

    frame: np.ndarray
    centres: np.ndarray
    group: np.ndarray | None = None
    radii: np.ndarray | None = None
    groups: tuple[str, ...] = ("spheres",)
    n_frames: int | None = None

    def __post_init__(self):
        c = check_shape(self.centres, "(K, 2)", "centres")
        frame = np.asarray(self.frame)
        if frame.shape != (len(c),) or (frame.size and not np.issubdtype(frame.dtype, np.integer)):
            raise BlobError(f"Expected `frame` to be {len(c)} integers (one per blob), got shape "
                            f"{frame.shape} of {frame.dtype}.")
        group = np.zeros(len(c), np.int64) if self.group is None else np.asarray(self.group)
        radii = np.full(len(c), np.nan) if self.radii is None else np.asarray(self.radii, float)
        if group.shape != (len(c),) or radii.shape != (len(c),):
            raise BlobError(f"Expected `group` and `radii` with one value per blob ({len(c)}), got "
                            f"shapes {group.shape} and {radii.shape}.")
        groups = tuple(self.groups)
        if len(c) and (group.min() < 0 or group.max() >= len(groups)):
            raise BlobError(f"Expected group indices in 0..{len(groups) - 1} (groups {groups}), "
                            f"got {group.min()}..{group.max()}.")
        if len(c) and frame.min() < 0:
            raise BlobError(f"Expected frame indices >= 0, got {frame.min()}.")
        keep = np.isfinite(c).all(axis=1)
        order = np.argsort(frame[keep], kind="stable")
        n = int(frame.max()) + 1 if frame.size else 0
        n_frames = n if self.n_frames is None else int(self.n_frames)
        if n_frames < n:
            raise BlobError(f"Expected `n_frames` >= {n} (the last blob is in frame {n - 1}), got "
                            f"{self.n_frames}.")
        for name, value in (("frame", frame[keep][order].astype(np.int64)),
                            ("centres", c[keep][order]), ("group", group[keep][order].astype(np.int64)),
                            ("radii", radii[keep][order])):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "groups", groups)
        object.__setattr__(self, "n_frames", n_frames)

    def __len__(self) -> int:
        return len(self.frame)

    @classmethod
    def from_frames(cls, blobs: Sequence[Blobs], groups: Sequence[str] | None = None) -> BlobTable:
        """Stack the :class:`Blobs` of consecutive frames (frame k = ``blobs[k]``)."""
        if groups is None:
            groups = blobs[0].groups if blobs else ("spheres",)
        for k, b in enumerate(blobs):
            if tuple(b.groups) != tuple(groups):
                raise BlobError(f"Frame {k} has colour groups {b.groups}, expected {tuple(groups)}; "
                                "detect every frame with the same groups.")
        frame = np.repeat(np.arange(len(blobs)), [len(b) for b in blobs])
        return cls(frame, _cat([b.centres for b in blobs], (0, 2)),
                   _cat([b.group for b in blobs], (0,), np.int64),
                   _cat([b.radii for b in blobs], (0,)), tuple(groups), len(blobs))

    def frame_slices(self) -> np.ndarray:
        """Row ranges per frame: ``rows[f]:rows[f + 1]`` are frame f's blobs, (n_frames + 1,)."""
        return np.searchsorted(self.frame, np.arange(self.n_frames + 1))


def _cat(arrays, empty_shape, dtype=np.float64) -> np.ndarray:
    """Concatenate `arrays` as `dtype` (an empty array of `empty_shape` when there are none)."""
    return np.concatenate(arrays).astype(dtype) if arrays else np.zeros(empty_shape, dtype)


# --------------------------------------------------------------------------- perspective

def _lab_on_ray(camera: Camera, xy: np.ndarray) -> np.ndarray:
    """Lab points (..., 3) at unit depth on the rays of normalised points xy (..., 2)."""
    p_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return (p_cam - camera.translation) @ camera.rotation_matrix


def _silhouettes(camera: Camera, xy: np.ndarray, sin_a: np.ndarray, n: int = 48):
    """Centroids (m, 2) and areas (m,) in distorted pixels of the silhouettes of spheres whose
    centres are on the rays of normalised points xy (m, 2), of angular radius asin(sin_a) (m,):
    the tangent circle of each (at unit distance) projected through the lens, as a polygon."""
    R = camera.rotation_matrix
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ R           # ray directions, lab
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = np.cross(d, R[1])                                                 # R[1]: camera y in lab
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(d, a)
    cos_a = np.sqrt(1.0 - sin_a ** 2)
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.cos(t)[None, :, None] * a[:, None] + np.sin(t)[None, :, None] * b[:, None]
    pts = camera.center + d[:, None] * cos_a[:, None, None] ** 2 + (sin_a * cos_a)[:, None, None] * ring
    uv = camera.project(pts)                                              # (m, n, 2)
    x, y = uv[..., 0], uv[..., 1]
    xn, yn = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    cross = x * yn - xn * y
    area = cross.sum(axis=1) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.stack([((x + xn) * cross).sum(axis=1), ((y + yn) * cross).sum(axis=1)], axis=1) / (6 * area[:, None])
    return c, np.abs(area)


def correct_sphere_centres(camera: Camera, centres, areas, *, iterations: int = 3) -> np.ndarray:
    """Image of each sphere's centre from its silhouette's centroid and area.

    Parameters
    ----------
    camera : Camera
        The camera that took the image (lens model included).
    centres : array_like of shape (n, 2)
        Silhouette centroids, distorted pixels (e.g. coverage-weighted centroids); NaN = none.
    areas : array_like of shape (n,)
        Silhouette areas, px².
    iterations : int
        Refinements of the model silhouette (each halves the error many times over).

    Returns
    -------
    ndarray of shape (n, 2)
        The projection of each sphere's centre, distorted pixels; NaN where the input is NaN
        or the blob is too large to be a sphere in front of the camera.

    Notes
    -----
    Finds the sphere (direction of its centre, angular radius) whose silhouette, projected
    through the camera's lens, has the measured centroid and area: starting from the closed
    form of the module docstring on the undistorted centre, each iteration projects the model
    silhouette (its tangent circle, a 48-gon) and moves the centre by the centroid's residual
    and the angular radius by the square root of the area ratio. Through a distorting lens the
    silhouette's centroid also moves with the distortion's curvature across the blob, an effect
    as large as the perspective shift near the image corners; the model includes both.
    """
    c = check_shape(centres, "(n, 2)", "centres")
    a = np.asarray(areas, dtype=np.float64).reshape(-1)
    if a.shape != (len(c),):
        raise BlobError(f"Expected one area per centre ({len(c)}), got shape {np.shape(areas)}.")
    out = np.full_like(c, np.nan)
    ok = np.isfinite(c).all(axis=1) & (a > 0)
    if not ok.any():
        return out
    m = camera.undistort(c[ok], tol_px=1e-6)
    good = np.isfinite(m).all(axis=1)
    m, aa, cc, idx = m[good], a[ok][good], c[ok][good], np.flatnonzero(ok)[good]
    _, J = camera.project(_lab_on_ray(camera, m), return_jacobian=True)
    J_xy = J @ camera.rotation_matrix.T[:, :2]                    # d pixel / d normalised (n, 2, 2)
    area_n = aa / np.abs(np.linalg.det(J_xy))                     # silhouette area, normalised plane
    cos2 = 1.0 / (1.0 + (m ** 2).sum(axis=1))
    sin_a = np.sqrt(np.clip(area_n / np.pi * cos2 ** 1.5, 0.0, 0.25))   # small-angle start
    px = cc.copy()                                                # the centre's image, pixels
    xy = m
    for _ in range(int(iterations)):
        c_model, a_model = _silhouettes(camera, xy, sin_a)
        px = px + (cc - c_model)
        sin_a = np.clip(sin_a * np.sqrt(aa / a_model), 0.0, 0.5)
        xy = camera.undistort(px, tol_px=1e-6)
    bad = ~np.isfinite(xy).all(axis=1)
    px[bad] = np.nan
    out[idx] = px
    return out


# --------------------------------------------------------------------------- detection

def _as_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3:
        raise BlobError(f"Expected a BGR image (H, W, 3) or a grey image (H, W), got shape {img.shape}.")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if np.issubdtype(img.dtype, np.floating) and not np.isfinite(img).all():
        raise BlobError("Expected a finite image, got NaN or infinite pixels.")
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _resolve_groups(groups) -> dict[str, ColourRange]:
    if isinstance(groups, str):
        groups = [groups]
    if isinstance(groups, Mapping):
        out = {}
        for k, v in groups.items():
            if not isinstance(v, ColourRange):
                raise BlobError(f"Expected a ColourRange for colour group {k!r}, got {type(v).__name__}.")
            out[str(k)] = v
        return out
    out = {}
    for name in groups:
        if name not in SPHERE_COLOURS:
            raise BlobError(f"Unknown colour group {name!r}. Known: {', '.join(SPHERE_COLOURS)}; for "
                            "another colour pass {name: ColourRange(...)}, e.g. from "
                            "capture.colour.learn_colour_range.")
        out[name] = SPHERE_COLOURS[name]
    if not out:
        raise BlobError("Expected at least one colour group, got none.")
    return out


def _fit_circle(pts: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle (Kasa 1976) through points (n, 2): centre, radius, RMS residual."""
    m = pts.mean(axis=0)
    q = pts - m                                   # centred: well conditioned normal equations
    A = np.column_stack([q, np.ones(len(q))])
    b = -(q ** 2).sum(axis=1)
    try:
        sol = np.linalg.solve(A.T @ A, A.T @ b)
    except np.linalg.LinAlgError:
        return m, np.nan, np.inf
    centre = -0.5 * sol[:2]
    r2 = centre @ centre - sol[2]
    if not r2 > 0:
        return centre + m, np.nan, np.inf
    r = float(np.sqrt(r2))
    res = np.hypot(*(q - centre).T) - r
    return centre + m, r, float(np.sqrt(np.mean(res ** 2)))


def _round_enough(rms: float, inward: float, radius: float) -> bool:
    """Whether an outline's circle-fit residuals (px: RMS, and the farthest inside the circle)
    are those of one digital disc of `radius`: about 0.2-0.3 px RMS and 0.7 px inside from
    pixel quantisation. Two merged discs give 0.7 px RMS and more; a disc with a part hidden
    behind a limb (its outline a chord there) 0.4 px and more, and its chord 1 px or more inside
    the fitted circle."""
    return rms <= 0.36 + 0.01 * radius and inward >= -(0.8 + 0.02 * radius)


def _split_merged(contour: np.ndarray, radius_eq: float):
    """Split the outline of two merged discs at its two deepest concavities.

    Returns a list of two (centre (2,), radius) or None when the outline is not two discs.
    """
    if len(contour) < 12:
        return None
    hull = cv2.convexHull(contour, returnPoints=False)
    try:
        defects = cv2.convexityDefects(contour, np.sort(hull, axis=0))
    except cv2.error:
        return None
    if defects is None:
        return None
    defects = defects.reshape(-1, 4)
    depth = defects[:, 3] / 256.0
    deep = defects[depth > max(0.6, 0.1 * radius_eq)]
    if len(deep) != 2:
        return None
    i, j = sorted(int(k) for k in deep[:, 2])
    pts = contour[:, 0].astype(np.float64)
    trim = 1                                          # the cusps belong to neither circle cleanly
    arcs = (pts[i + trim:j + 1 - trim], np.concatenate([pts[j + trim:], pts[:max(i + 1 - trim, 0)]]))
    out = []
    for arc in arcs:
        if len(arc) < 5:
            return None
        centre, r, rms = _fit_circle(arc)
        if not (np.isfinite(r) and rms < 0.5 + 0.05 * r and 0.2 * radius_eq < r < 1.2 * radius_eq):
            return None
        out.append((centre, r + 0.5))     # contour through boundary pixel centres: 0.5 px inside
    return out


def _box_mean(values: np.ndarray, weight: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of `values` (h, w, 3) over `weight` (h, w) in size x size windows, and the
    weight in each window."""
    k = (size, size)
    den = cv2.boxFilter(weight, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    num = cv2.boxFilter(values * weight[..., None], -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den[..., None], den


def _sphere_centre(bgr: np.ndarray, filled: np.ndarray, x0: int, y0: int):
    """Coverage-weighted centroid and area of one filled blob (mask `filled` of a crop at (x0,
    y0)), the boundary band unmixed between the local inner and background colours (module
    docstring)."""
    k3 = np.ones((3, 3), np.uint8)
    inner = cv2.erode(filled, k3)
    grown = cv2.dilate(filled, k3, iterations=2)
    outer = cv2.dilate(grown, k3) & ~grown
    crop = bgr.astype(np.float32)
    inside = inner if inner.any() else filled
    m_all = np.median(crop[inside > 0], axis=0)
    b_all = np.median(crop[outer > 0], axis=0) if outer.any() else np.zeros(3, np.float32)
    m, b = m_all, b_all
    for size in (5, 3):                      # the nearest inner and background pixels
        mk, nm = _box_mean(crop, (inside > 0).astype(np.float32), size)
        bk, nb = _box_mean(crop, (outer > 0).astype(np.float32), size)
        m = np.where(nm[..., None] > 0, mk, m)
        b = np.where(nb[..., None] > 0, bk, b)
    d = m - b
    dd = np.einsum("ijk,ijk->ij", d, d)
    band = (grown > 0) & (inner == 0)
    w = (inner > 0).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        alpha = np.clip(np.einsum("ijk,ijk->ij", crop - b, d) / dd, 0.0, 1.0)
    w[band] = np.where(dd[band] > 1.0, alpha[band], filled[band] > 0)
    ys, xs = np.mgrid[0:filled.shape[0], 0:filled.shape[1]]
    area = w.sum()
    cx = (w * xs).sum() / area + x0
    cy = (w * ys).sum() / area + y0
    return np.array([cx, cy]), area


def _chroma_smoothed(bgr: np.ndarray) -> np.ndarray:
    """`bgr` (H, W, 3) uint8 with its chroma (YCrCb Cr, Cb) smoothed by a Gaussian of
    :data:`CHROMA_SIGMA` px and its brightness (Y) kept."""
    y, cr, cb = cv2.split(cv2.cvtColor(bgr, cv2.COLOR_BGR2YCrCb))
    cr, cb = (cv2.GaussianBlur(ch, (0, 0), CHROMA_SIGMA) for ch in (cr, cb))
    return cv2.cvtColor(cv2.merge((y, cr, cb)), cv2.COLOR_YCrCb2BGR)


def _refined(crop: np.ndarray, filled: np.ndarray):
    """The blob's outline (contour, crop coordinates) and filled mask where its pixels are at
    least half marker colour (unmixed between the blob's and the background's median colours):
    the colour mask's outline is blocky where the colour is sampled coarser than the image
    (video's 4:2:0 chroma), the brightness is not. None when the blob has no contrast."""
    k3 = np.ones((3, 3), np.uint8)
    inner = cv2.erode(filled, k3)
    near = cv2.dilate(filled, k3, iterations=2)
    ring = cv2.dilate(near, k3) & ~near
    if not ring.any():
        return None
    img = crop.astype(np.float32)
    m = np.median(img[(inner if inner.any() else filled) > 0], axis=0)
    b = np.median(img[ring > 0], axis=0)
    d = m - b
    dd = float(d @ d)
    if dd < 100.0:
        return None
    mask = ((((img - b) @ d) / dd >= 0.5) & (near > 0)).astype(np.uint8) * 255
    found, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not found:
        return None
    c = max(found, key=cv2.contourArea)
    out = np.zeros_like(filled)
    cv2.drawContours(out, [c], -1, 255, thickness=cv2.FILLED)
    return c, out


def _outline_shape(c: np.ndarray) -> tuple[float, float, float, float, float]:
    """Pixel area, circularity ``4 pi A / P^2``, and the fitted circle's radius, RMS residual
    and farthest residual inside it (px), of the outline `c` (contour, pixel centres)."""
    arc = cv2.arcLength(c, True)
    area = cv2.contourArea(c) + 0.5 * arc              # pixel-centre outline -> pixel area
    circ = min(4 * np.pi * area / (arc + np.pi) ** 2, 1.0)
    if len(c) < 5:
        return area, circ, 0.0, 0.0, 0.0
    outline = c[:, 0].astype(np.float64)
    centre_fit, r_fit, rms = _fit_circle(outline)
    inward = float((np.hypot(*(outline - centre_fit).T) - r_fit).min()) if np.isfinite(r_fit) else 0.0
    return area, circ, r_fit, rms, inward


def _blob_centres(bgr, contour, min_circularity, split):
    """Centres (m, 2), radii, areas and split flag of the blob outlined by `contour` (m = 1 or
    2), or None when it is rejected. The blob is round when its unmixed outline is, or (a
    small blob, whose unmixed outline loses its partly covered pixels) its colour mask's."""
    h, w = bgr.shape[:2]
    x, y, bw, bh = cv2.boundingRect(contour)
    x0, y0, x1, y1 = max(x - 4, 0), max(y - 4, 0), min(x + bw + 4, w), min(y + bh + 4, h)
    filled = np.zeros((y1 - y0, x1 - x0), np.uint8)
    c = contour - [x0, y0]
    cv2.drawContours(filled, [c], -1, 255, thickness=cv2.FILLED)
    better = _refined(bgr[y0:y1, x0:x1], filled)
    for c_try, filled_try in ([better] if better is not None else []) + [(c, filled)]:
        area, circ, r_fit, rms, inward = _outline_shape(c_try)
        if circ >= min_circularity and _round_enough(rms, inward, r_fit):
            centre, area_w = _sphere_centre(bgr[y0:y1, x0:x1], filled_try, x0, y0)
            return centre[None], np.array([np.sqrt(area_w / np.pi)]), np.array([area_w]), False
    if not split:
        return None
    parts = _split_merged(c, np.sqrt(area / np.pi))
    if parts is None:
        return None
    centres = np.array([p[0] for p in parts]) + [x0, y0]
    radii = np.array([p[1] for p in parts])
    return centres, radii, np.pi * radii ** 2, True


def detect_blobs(image, groups: Sequence[str] | Mapping[str, ColourRange] = ("white",), *,
                 camera: Camera | None = None, min_area: float = 4.0, max_area: float | None = None,
                 min_circularity: float = 0.8, split: bool = True) -> Blobs:
    """Find every sphere blob of each colour group in one image.

    Parameters
    ----------
    image : ndarray of shape (H, W, 3) or (H, W)
        BGR image, uint8 (floats are rounded to 0..255); a grey image for bright markers.
    groups : sequence of names or mapping name -> ColourRange
        Colour groups: names from :data:`SPHERE_COLOURS` (e.g. ``["white"]``, ``["bright"]``,
        ``["red", "green", "blue"]``) or HSV ranges.
    camera : Camera, optional
        The camera that took the image: centres then get the sphere's perspective
        correction (:func:`correct_sphere_centres`).
    min_area, max_area : float
        Blob area bounds, px² (of the filled blob; a merged blob's area counts once).
    min_circularity : float
        ``4 pi A / P^2`` below which a blob is taken as merged (digital discs of radius 3 px
        and more score 0.85 or more; two touching discs about 0.6).
    split : bool
        Split merged blobs of two spheres (see the module docstring); False rejects them.

    Returns
    -------
    Blobs
        Every blob of every group, group by group in the order asked.
    """
    bgr = _as_image(image)
    ranges = _resolve_groups(groups)
    if min_area < 0 or (max_area is not None and max_area < min_area):
        raise BlobError(f"Expected 0 <= min_area <= max_area, got {min_area}, {max_area}.")
    if not 0 < min_circularity <= 1:
        raise BlobError(f"Expected 0 < min_circularity <= 1, got {min_circularity}.")
    images = {}                                        # saturated -> (image, its HSV)
    centres, radii, areas, group, was_split = [], [], [], [], []
    rejected = 0
    for g, rng in enumerate(ranges.values()):
        saturated = rng.saturation[0] > 0
        if saturated not in images:
            img = _chroma_smoothed(bgr) if saturated else bgr
            images[saturated] = (img, cv2.cvtColor(img, cv2.COLOR_BGR2HSV))
        img, hsv = images[saturated]
        found, _ = cv2.findContours(rng.mask(hsv), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for contour in found:                         # blobs of one image and group
            area = cv2.contourArea(contour) + 0.5 * cv2.arcLength(contour, True)
            if area < min_area or (max_area is not None and area > max_area):
                continue
            got = _blob_centres(img, contour, min_circularity, split)
            if got is None:
                rejected += 1
                continue
            c, r, a, s = got
            centres.append(c)
            radii.append(r)
            areas.append(a)
            group.append(np.full(len(c), g))
            was_split.append(np.full(len(c), s))
    c = _cat(centres, (0, 2))
    a = _cat(areas, (0,))
    if camera is not None and len(c):
        corrected = correct_sphere_centres(camera, c, a)
        c = np.where(np.isfinite(corrected), corrected, c)
    return Blobs(c, _cat(radii, (0,)), a, _cat(group, (0,), np.int64), _cat(was_split, (0,), bool),
                 tuple(ranges), rejected)


# --------------------------------------------------------------------------- whole trials

BLOB_CACHE_VERSION = 1


def _camera_meta(camera) -> object:
    if camera is None:
        return None
    return {"matrix": np.asarray(camera.matrix).tolist(), "distortion": np.asarray(camera.distortion).tolist(),
            "rotation": np.asarray(camera.rotation).tolist(), "translation": np.asarray(camera.translation).tolist(),
            "model": getattr(camera, "model", None)}


def _blob_meta(source, offset: int, n: int, camera, ranges, options) -> str:
    import json
    from dataclasses import asdict

    return json.dumps({"version": BLOB_CACHE_VERSION, "source": source.fingerprint(), "offset": int(offset),
                       "n_frames": int(n), "camera": _camera_meta(camera),
                       "groups": {k: asdict(v) for k, v in ranges.items()}, "options": dict(options)},
                      sort_keys=True, default=str)


def _camera_blob_table(task) -> tuple[str, dict]:
    """One camera's blobs over frames offset .. offset + n of its source (a worker's task)."""
    name, source, offset, n, camera, ranges, options = task
    cv2.setNumThreads(1)
    found = [detect_blobs(frame, ranges, camera=camera, **options) for frame in source.frames(offset, offset + n)]
    if len(found) != n:
        raise BlobError(f"Camera {name!r}: read {len(found)} frames of {source.path}, expected {n}.")
    t = BlobTable.from_frames(found, tuple(ranges))
    return name, {"frame": t.frame, "centres": t.centres, "group": t.group, "radii": t.radii}


def detect_trial_blobs(sources, groups: Sequence[str] | Mapping[str, ColourRange], *, cameras=None,
                       out=None, n_workers: int | None = None, progress: bool = False, force: bool = False,
                       **options) -> list[BlobTable]:
    """The sphere blobs of every frame of every camera of a trial.

    Parameters
    ----------
    sources : MultiCameraSource, or mapping camera name -> video file / image folder
        The trial's cameras, frame-synchronised, in order.
    groups : sequence of names or mapping name -> ColourRange
        Colour groups (as :func:`detect_blobs`).
    cameras : CameraRig or mapping name -> Camera, optional
        Each camera's model, for the sphere-centre correction (:func:`correct_sphere_centres`).
    out : path, optional
        A trial's output folder: each camera's blobs are cached in
        ``out/detections/<camera>.blobs.npz`` (atomically), with what they depend on (the
        recording's size and modification time, the camera model, the colour ranges, the
        options); a rerun with the same reads the cache.
    n_workers : int, optional
        Worker processes, one camera each (default: all cores; 1 = this process).
    progress : bool
        A progress bar (per camera).
    force : bool
        Detect again, ignoring the cache.
    **options
        Keywords of :func:`detect_blobs` (``min_area``, ``max_area``, ``min_circularity``, ``split``).

    Returns
    -------
    list of BlobTable
        One per camera, in the order of `sources`.
    """
    import os
    from pathlib import Path

    from capture.sources import MultiCameraSource, camera_model
    from capture.workers import run_pooled
    from kinematics.files import atomic_write

    multi = sources if isinstance(sources, MultiCameraSource) else MultiCameraSource(sources)
    ranges = _resolve_groups(groups)
    n = len(multi)
    names = multi.names

    tasks, meta, tables = [], {}, {}
    cache = Path(out) / "detections" if out is not None else None
    for name in names:
        cam = camera_model(cameras, name, BlobError)
        meta[name] = _blob_meta(multi[name], multi.offsets[name], n, cam, ranges, options)
        path = cache / f"{name}.blobs.npz" if cache is not None else None
        if path is not None and path.is_file() and not force:
            try:
                with np.load(path) as z:
                    if str(z["meta"]) == meta[name]:
                        tables[name] = {k: z[k] for k in ("frame", "centres", "group", "radii")}
                        continue
            except (OSError, ValueError, KeyError):
                pass
        tasks.append((name, multi[name], multi.offsets[name], n, cam, ranges, dict(options)))
    bar = None
    if progress and tasks:
        from kinematics.progress import progress_bar

        bar = progress_bar(total=len(tasks), desc="detecting spheres", unit="camera", leave=False)

    def keep(result):
        name, arrays = result
        tables[name] = arrays
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
            atomic_write(cache / f"{name}.blobs.npz",
                         lambda tmp: np.savez_compressed(tmp, meta=np.array(meta[name]), **arrays))
        if bar is not None:
            bar.update(1)

    try:
        workers = (os.cpu_count() or 1) if n_workers is None else max(1, int(n_workers))
        if workers == 1 or len(tasks) <= 1:
            for task in tasks:
                keep(_camera_blob_table(task))
        else:
            run_pooled(min(workers, len(tasks)), _camera_blob_table, tasks, keep)
    finally:
        if bar is not None:
            bar.close()
    return [BlobTable(tables[k]["frame"], tables[k]["centres"], tables[k]["group"], tables[k]["radii"],
                      tuple(ranges), n) for k in names]
