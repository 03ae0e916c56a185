"""Coloured-marker detection: HSV thresholds, blob filters, sub-pixel centroids.

Each named colour is a range in OpenCV's HSV space (hue 0..180, saturation and
value 0..255); a hue range whose low end is above its high end wraps through
0 (red). Pixels in range form connected blobs; blobs are filtered by area and
circularity ``4 pi A / P^2`` (1 for a disc), and the largest blob of each
colour is that colour's marker, labelled by the colour's name.

Centroids: a blob's silhouette is filled (specular highlights are holes in
the colour mask), and its centre is the first moment of an anti-aliased
coverage weight: 1 inside, and in the one-pixel band around the boundary the
fraction ``alpha`` of marker colour in the pixel, from unmixing the pixel's
BGR between the blob's inner colour and the local background colour
(``p = alpha m + (1 - alpha) b``, least squares). For an area-sampled disc the
weighted centroid is its centre to a few hundredths of a pixel, against a few
tenths for the binary mask's centroid (image moments: Hu 1962; coverage
unmixing as in alpha matting, Porter & Duff 1984).

Conventions: pixels, x = column, y = row, origin at the centre of the top-left
pixel (OpenCV); images are BGR uint8 (or floats on 0..255).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from kinematics.validation import MarkerlabError

__all__ = [
    "ColourRange",
    "ColourMarkers",
    "DEFAULT_COLOURS",
    "detect_colour_markers",
    "learn_colour_range",
]


class ColourError(MarkerlabError):
    """Bad input to colour-marker detection."""


@dataclass(frozen=True)
class ColourRange:
    """An HSV box in OpenCV's units.

    Attributes
    ----------
    hue : (low, high)
        0..180; ``low > high`` wraps through 0 (red: ``(170, 10)``).
    saturation : (low, high)
        0..255.
    value : (low, high)
        0..255.
    """

    hue: tuple[float, float]
    saturation: tuple[float, float] = (90.0, 255.0)
    value: tuple[float, float] = (60.0, 255.0)

    def __post_init__(self):
        for name, (lo, hi), top in (("hue", self.hue, 180), ("saturation", self.saturation, 255),
                                    ("value", self.value, 255)):
            if not (0 <= lo <= top and 0 <= hi <= top):
                raise ColourError(f"Expected the {name} range within 0..{top}, got ({lo}, {hi}).")
            if name != "hue" and lo > hi:
                raise ColourError(f"Expected the {name} range as (low, high), got ({lo}, {hi}).")

    def mask(self, hsv: np.ndarray) -> np.ndarray:
        """uint8 mask (H, W), 255 where the HSV image (uint8, OpenCV units) is in range."""
        (h0, h1), (s0, s1), (v0, v1) = self.hue, self.saturation, self.value
        lo = np.array([np.ceil(h0), np.ceil(s0), np.ceil(v0)])
        if h0 <= h1:
            return cv2.inRange(hsv, lo, np.array([np.floor(h1), np.floor(s1), np.floor(v1)]))
        m1 = cv2.inRange(hsv, lo, np.array([180, np.floor(s1), np.floor(v1)]))
        m2 = cv2.inRange(hsv, np.array([0, lo[1], lo[2]]), np.array([np.floor(h1), np.floor(s1), np.floor(v1)]))
        return cv2.bitwise_or(m1, m2)


#: Ranges for the usual printable / painted marker colours (OpenCV hue 0..180).
DEFAULT_COLOURS: dict[str, ColourRange] = {
    "red": ColourRange((172, 8)),
    "orange": ColourRange((9, 20)),
    "yellow": ColourRange((21, 34)),
    "green": ColourRange((40, 80)),
    "cyan": ColourRange((86, 97)),
    "blue": ColourRange((104, 128)),
    "magenta": ColourRange((140, 165)),
}


@dataclass(frozen=True)
class ColourMarkers:
    """Coloured markers found in one image.

    Attributes
    ----------
    labels : list of str
        Colour names, one marker each (the largest valid blob of that colour).
    centres : ndarray of shape (n, 2)
        Sub-pixel centres in pixels, origin at the centre of the top-left pixel.
    areas : ndarray of shape (n,)
        Coverage-weighted areas, px².
    circularities : ndarray of shape (n,)
        ``4 pi A / P^2`` of the filled blob outline (about 0.9 for digital discs).
    n_candidates : dict of str -> int
        Valid blobs per colour (> 1 means the label went to the largest of several).
    """

    labels: list[str]
    centres: np.ndarray
    areas: np.ndarray
    circularities: np.ndarray
    n_candidates: dict[str, int]

    @property
    def points(self) -> dict[str, np.ndarray]:
        """``{colour: centre (2,)}``."""
        return {lab: self.centres[i] for i, lab in enumerate(self.labels)}

    def __len__(self) -> int:
        return len(self.labels)


def _as_bgr8(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ColourError(f"Expected a BGR colour image of shape (H, W, 3), got shape {img.shape}. "
                          "Colour markers cannot be found in a grey image.")
    if img.dtype == np.uint8:
        return img
    if np.issubdtype(img.dtype, np.floating):
        if not np.isfinite(img).all():
            raise ColourError("Expected a finite image, got NaN or infinite pixels.")
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return np.clip(img, 0, 255).astype(np.uint8)


def _resolve(colours) -> dict[str, ColourRange]:
    if isinstance(colours, str):
        colours = [colours]
    if isinstance(colours, Mapping):
        out = {}
        for k, v in colours.items():
            if not isinstance(v, ColourRange):
                raise ColourError(f"Expected a ColourRange for colour {k!r}, got {type(v).__name__}.")
            out[str(k)] = v
        return out
    out = {}
    for name in colours:
        if name not in DEFAULT_COLOURS:
            raise ColourError(f"Unknown colour {name!r}. Known colours: {', '.join(DEFAULT_COLOURS)}; "
                              "for another colour pass {name: ColourRange(...)}, e.g. from learn_colour_range.")
        out[name] = DEFAULT_COLOURS[name]
    return out


def _blob_centre(bgr: np.ndarray, filled: np.ndarray, x0: int, y0: int):
    """Coverage-weighted centroid and area of one filled blob (mask `filled` of a crop at (x0, y0))."""
    k3 = np.ones((3, 3), np.uint8)
    inner = cv2.erode(filled, k3)
    grown = cv2.dilate(filled, k3)
    outer = cv2.dilate(grown, k3) & ~grown
    crop = bgr.astype(np.float64)
    m = np.median(crop[(inner if inner.any() else filled) > 0], axis=0)
    b = np.median(crop[outer > 0], axis=0) if outer.any() else np.zeros(3)
    d = m - b
    dd = float(d @ d)
    band = (grown > 0) & (inner == 0)
    w = (inner > 0).astype(np.float64)
    if dd > 1.0:
        alpha = np.clip(((crop - b) @ d) / dd, 0.0, 1.0)
        w[band] = alpha[band]
    else:
        w[band] = (filled[band] > 0)
    ys, xs = np.mgrid[0:filled.shape[0], 0:filled.shape[1]]
    area = w.sum()
    cx = (w * xs).sum() / area + x0
    cy = (w * ys).sum() / area + y0
    return np.array([cx, cy]), area


def _candidate_boxes(hsv: np.ndarray, ranges: Mapping[str, ColourRange], pad: int,
                     max_regions: int = 256) -> list[tuple[int, int, int, int]]:
    """Disjoint boxes (x0, y0, x1, y1) holding every pixel saturated and bright enough for any
    colour, so that the per-colour masks are computed on small crops rather than whole frames
    (the whole frame when the scene is too colourful for crops to pay off)."""
    h, w = hsv.shape[:2]
    s_min = min(r.saturation[0] for r in ranges.values())
    v_min = min(r.value[0] for r in ranges.values())
    cand = cv2.inRange(hsv, np.array([0.0, np.ceil(s_min), np.ceil(v_min)]), np.array([180.0, 255.0, 255.0]))
    found, _ = cv2.findContours(cand, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not found:
        return []
    if len(found) > max_regions:
        return [(0, 0, w, h)]
    stats = np.array([cv2.boundingRect(c) for c in found]).reshape(-1, 4)
    x0 = np.maximum(stats[:, 0] - pad, 0)
    y0 = np.maximum(stats[:, 1] - pad, 0)
    x1 = np.minimum(stats[:, 0] + stats[:, 2] + pad, w)
    y1 = np.minimum(stats[:, 1] + stats[:, 3] + pad, h)
    boxes = [list(b) for b in zip(x0.tolist(), y0.tolist(), x1.tolist(), y1.tolist())]
    merged = True
    while merged and len(boxes) > 1:           # union overlapping boxes until none overlap
        merged = False
        out: list[list[int]] = []
        for b in boxes:
            for o in out:
                if b[0] < o[2] and o[0] < b[2] and b[1] < o[3] and o[1] < b[3]:
                    o[:] = [min(o[0], b[0]), min(o[1], b[1]), max(o[2], b[2]), max(o[3], b[3])]
                    merged = True
                    break
            else:
                out.append(b)
        boxes = out
    return [tuple(b) for b in boxes]


def detect_colour_markers(image, colours: Sequence[str] | Mapping[str, ColourRange] = tuple(DEFAULT_COLOURS),
                          *, min_area: float = 12.0, max_area: float | None = None,
                          min_circularity: float = 0.6, open_px: int = 1) -> ColourMarkers:
    """Find one coloured marker per colour.

    Parameters
    ----------
    image : ndarray of shape (H, W, 3)
        BGR image, uint8 (floats are rounded to 0..255).
    colours : sequence of names or mapping name -> ColourRange
        Names from :data:`DEFAULT_COLOURS`, or ranges (e.g. from
        :func:`learn_colour_range`).
    min_area, max_area : float
        Blob area bounds in px² (of the filled colour mask).
    min_circularity : float
        Minimum ``4 pi A / P^2`` of the blob outline; digital discs score
        about 0.85-0.92, a 3:1 rectangle 0.59.
    open_px : int
        Radius of the morphological opening that removes speckle from the
        colour mask before blobs are formed (0: none).

    Returns
    -------
    ColourMarkers
        Labels are colour names, in the order given; colours with no valid
        blob are absent.
    """
    bgr = _as_bgr8(image)
    ranges = _resolve(colours)
    if min_area < 0 or (max_area is not None and max_area < min_area):
        raise ColourError(f"Expected 0 <= min_area <= max_area, got {min_area}, {max_area}.")
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    h, w = hsv.shape[:2]
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1)) \
        if open_px > 0 else None
    boxes = _candidate_boxes(hsv, ranges, pad=open_px + 3)
    labels, centres, areas, circs, counts = [], [], [], [], {}
    for name, rng in ranges.items():
        contours = []
        for x0, y0, x1, y1 in boxes:
            mask = rng.mask(hsv[y0:y1, x0:x1])
            if kernel is not None:
                mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
            found, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(x0, y0))
            contours.extend(found)
        best = None
        n_valid = 0
        for c in contours:
            area = cv2.contourArea(c) + 0.5 * cv2.arcLength(c, True)   # pixel-centre outline -> pixel area
            if area < min_area or (max_area is not None and area > max_area):
                continue
            perim = cv2.arcLength(c, True) + np.pi                      # outline through pixel edges
            circ = 4 * np.pi * area / perim ** 2
            if circ < min_circularity:
                continue
            n_valid += 1
            if best is None or area > best[0]:
                best = (area, c, circ)
        counts[name] = n_valid
        if best is None:
            continue
        _, c, circ = best
        x, y, bw, bh = cv2.boundingRect(c)
        x0, y0 = max(x - 3, 0), max(y - 3, 0)
        x1, y1 = min(x + bw + 3, w), min(y + bh + 3, h)
        filled = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.drawContours(filled, [c - [x0, y0]], -1, 255, thickness=cv2.FILLED)
        centre, area_w = _blob_centre(bgr[y0:y1, x0:x1], filled, x0, y0)
        labels.append(name)
        centres.append(centre)
        areas.append(area_w)
        circs.append(min(circ, 1.0))
    return ColourMarkers(labels, np.array(centres, float).reshape(-1, 2), np.array(areas, float),
                         np.array(circs, float), counts)


def learn_colour_range(samples_bgr, *, hue_margin: float = 6.0, saturation_margin: float = 40.0,
                       value_margin: float = 50.0) -> ColourRange:
    """An HSV range from a few sample pixels of a marker (e.g. a few clicks on it).

    Parameters
    ----------
    samples_bgr : array_like of shape (..., 3)
        BGR sample pixels, uint8 or floats on 0..255; at least 3.
    hue_margin, saturation_margin, value_margin : float
        Widening beyond the samples' spread (hue in OpenCV units of 2 degrees).

    Returns
    -------
    ColourRange
        Hue: the samples' circular mean ± (largest deviation + margin),
        wrapping through 0 when needed; saturation and value: the samples'
        2nd..98th percentiles widened by the margins (value up to 255, for
        highlights).

    Raises
    ------
    ColourError
        Too few samples, or unsaturated samples (grey, white or black), whose
        hue means nothing.
    """
    s = np.asarray(samples_bgr, dtype=np.float64)
    if s.ndim < 1 or s.shape[-1] != 3:
        raise ColourError(f"Expected BGR samples of shape (..., 3), got shape {s.shape}.")
    s = s.reshape(-1, 3)
    if len(s) < 3:
        raise ColourError(f"Expected at least 3 sample pixels, got {len(s)}; click a few points on the marker.")
    if not np.isfinite(s).all():
        raise ColourError("Expected finite sample pixels, got NaN or infinite values.")
    hsv = cv2.cvtColor(np.clip(np.rint(s), 0, 255).astype(np.uint8)[None], cv2.COLOR_BGR2HSV)[0].astype(float)
    hue, sat, val = hsv.T
    if np.median(sat) < 40:
        raise ColourError(f"The samples are nearly unsaturated (median saturation {np.median(sat):.0f} of 255): "
                          "grey, white or black pixels have no reliable hue. Click on the coloured marker, "
                          "or use a more saturated colour.")
    ang = hue * (2 * np.pi / 180)
    mean = np.arctan2(np.sin(ang).mean(), np.cos(ang).mean()) * 180 / (2 * np.pi) % 180
    dev = (hue - mean + 90) % 180 - 90
    half = np.abs(dev).max() + hue_margin
    if half >= 90:
        raise ColourError("The samples' hues spread over half the colour circle; they are not one colour.")
    lo, hi = (mean - half) % 180, (mean + half) % 180
    s_lo, s_hi = np.percentile(sat, [2, 98])
    v_lo = np.percentile(val, 2)
    return ColourRange((float(lo), float(hi)),
                       (float(max(s_lo - saturation_margin, 0)), float(min(s_hi + saturation_margin, 255))),
                       (float(max(v_lo - value_margin, 0)), 255.0))
