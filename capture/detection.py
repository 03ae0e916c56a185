"""Square-tag (ArUco / AprilTag) detection with edge-fitted sub-pixel corners.

OpenCV's :class:`cv2.aruco.ArucoDetector` (Garrido-Jurado et al. 2014) finds
the candidate quadrilaterals and decodes their ids; the corners are then
refined by fitting the tags' four outer edges (:mod:`capture.edges`), which is
unbiased and more accurate than OpenCV's corner-window (``cornerSubPix``)
refinement (:mod:`capture.edges` states the bounds its tests check).

Small tags. Below about 18 px OpenCV's decoding becomes unreliable. Two things
help (benchmarks/RESULTS_detection.md): the default detector parameters sample
each cell 8 x 8 and ignore 2 of the 8 samples next to each cell edge
(``perspectiveRemovePixelPerCell = 8``, ``perspectiveRemoveIgnoredMarginPerCell =
0.3``; OpenCV's defaults, 4 and 0.13, average whole cells, so a corner error of a
fraction of a 3 px cell mixes in the neighbouring cells), and, when searching
regions, crops whose predicted tags are smaller than ``upsample_below`` are
decoded at twice their size (bicubic). The
corners are mapped back to the original pixels (pixel-centre convention:
``x = (x' + 0.5) / 2 - 0.5``) and the edge fit runs on the original image.

Conventions: pixels, x = column, y = row, origin at the centre of the top-left
pixel (OpenCV's convention, see docs/conventions.md); corners ``(K, 4, 2)`` in
OpenCV's order: the printed tag's top-left, top-right, bottom-right and
bottom-left corners (clockwise in an unmirrored image). A tag labelled ``L``
gives the points ``L_c0 .. L_c3`` (its corners) and ``L`` (its centre, the
intersection of the diagonals, which is the image of the printed centre
under perspective, unlike the mean of the corners).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from calibration.boards import dictionary_name, get_dictionary
from calibration.images import to_grey
from capture.edges import DEFAULT_SETTINGS, EdgeRefineSettings, refine_tag_corners
from capture.tag_pattern import PATTERN_BELOW, fit_tag_patterns, tag_pattern
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "ArucoDetections",
    "DetectorSpec",
    "TagDetector",
    "default_parameters",
    "detect_aruco",
    "get_dictionary",
    "dictionary_name",
    "tag_point_labels",
    "tag_centres",
    "labelled_points",
    "points_from_detections",
    "to_grey",
    "DetectionError",
]

REFINE_METHODS = ("edges", "subpix", "none")

UPSAMPLE_FACTOR = 2
UPSAMPLE_BELOW = 22.0     # px, shortest tag side (see TagDetector)
UPSAMPLE_INTERPOLATION = cv2.INTER_CUBIC


def default_parameters() -> cv2.aruco.DetectorParameters:
    """OpenCV's detector parameters with markerlab's decoding defaults: each cell sampled 8 x 8
    pixels and its outer 2 samples on each side ignored (OpenCV's defaults: 4 x 4, none
    ignored), which decodes small tags more reliably (see the module docstring)."""
    p = cv2.aruco.DetectorParameters()
    p.perspectiveRemovePixelPerCell = 8
    p.perspectiveRemoveIgnoredMarginPerCell = 0.3
    return p


class DetectionError(MarkerlabError):
    """Bad input to tag detection (image, dictionary, options)."""


@dataclass(frozen=True)
class ArucoDetections:
    """Tags found in one image.

    Attributes
    ----------
    ids : ndarray of shape (K,), int
        Tag ids, ascending (stable for repeated ids).
    corners : ndarray of shape (K, 4, 2)
        Corners in pixels (origin at the centre of the top-left pixel), OpenCV's
        corner order.
    """

    ids: np.ndarray
    corners: np.ndarray

    def __post_init__(self):
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        corners = np.asarray(self.corners, dtype=np.float64).reshape(-1, 4, 2)
        if len(ids) != len(corners):
            raise DetectionError(f"Expected one id per tag, got {len(ids)} ids for {len(corners)} tags.")
        ids.setflags(write=False)
        corners.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "corners", corners)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def centres(self) -> np.ndarray:
        """Tag centres (K, 2), pixels: intersections of the diagonals."""
        return tag_centres(self.corners)

    @classmethod
    def empty(cls) -> ArucoDetections:
        return cls(np.zeros(0, np.int64), np.zeros((0, 4, 2)))


# ---------------------------------------------------------------------------
# detector parameters
# ---------------------------------------------------------------------------

def _copy_parameters(p: cv2.aruco.DetectorParameters | None) -> cv2.aruco.DetectorParameters:
    if p is None:
        return default_parameters()
    out = cv2.aruco.DetectorParameters()
    for name in dir(p):
        if name.startswith("_"):
            continue
        value = getattr(p, name)
        if callable(value):
            continue
        try:
            setattr(out, name, value)
        except (AttributeError, TypeError):  # read-only attribute
            pass
    return out


def parameters_fingerprint(p: cv2.aruco.DetectorParameters) -> dict:
    """The detector parameters as a plain dict (for cache metadata)."""
    out = {}
    for name in sorted(dir(p)):
        if name.startswith("_"):
            continue
        value = getattr(p, name)
        if not callable(value):
            out[name] = float(value) if isinstance(value, float) else value
    return out


# ---------------------------------------------------------------------------
# detection
# ---------------------------------------------------------------------------

def _threshold(value, name: str, what: str, zero: str) -> float:
    """`value` as a finite number >= 0, else a DetectionError naming `name`."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise DetectionError(f"Expected `{name}` to be {what} (a number, 0: {zero}), got "
                             f"{value!r}.") from None
    if not np.isfinite(number) or number < 0:
        raise DetectionError(f"Expected `{name}` to be {what} >= 0 (0 {zero}), got {number}.")
    return number


@dataclass
class TagDetector:
    """A reusable tag detector: OpenCV's ArucoDetector plus edge refinement.

    Parameters
    ----------
    dictionary : str, int or cv2.aruco.Dictionary
        E.g. ``"DICT_6X6_250"`` or ``"DICT_APRILTAG_36h11"``.
    inverted : bool
        Also find tags printed light on dark (OpenCV's ``detectInvertedMarker``).
    refine : {"edges", "subpix", "none"}
        ``"edges"`` fits the four edges (:func:`capture.edges.refine_tag_corners`);
        ``"subpix"`` is OpenCV's CORNER_REFINE_SUBPIX; ``"none"`` keeps the
        detector's polygon corners.
    parameters : cv2.aruco.DetectorParameters, optional
        Copied; its ``cornerRefinementMethod`` is set from `refine`. Default:
        :func:`default_parameters`.
    camera : calibration.camera.Camera, optional
        With lens distortion, the edges are fitted in undistorted coordinates.
    edge_settings : EdgeRefineSettings
    upsample_below : float
        In :meth:`detect_raw_regions`, regions whose smallest predicted tag side is
        below this many pixels are decoded at twice their size; 0 never upsamples
        (the default's choice: benchmarks/RESULTS_detection.md).
    search_upsample : int
        :meth:`detect_raw_full` completes the search at the image's resolution with one of
        the image resized by this factor (bicubic), for tags too small to decode at their own
        size (a 60 mm tag seen edge-on from 4 m: 12 x 25 px); 1 never does. It costs the
        factor squared in pixels, so it suits short trials (the static one).
    pattern_below : float
        With ``refine="edges"`` and the tags' ids known (:meth:`refine_corners`), tags under
        this many pixels per module are then fitted as a whole decoded pattern
        (:func:`capture.tag_pattern.fit_tag_patterns`), which removes the bias that the code
        behind the border gives the edge fit of small tags; 0 never does.
    """

    dictionary: object = "DICT_6X6_250"
    inverted: bool = False
    refine: str = "edges"
    parameters: cv2.aruco.DetectorParameters | None = None
    camera: object = None
    edge_settings: EdgeRefineSettings = field(default_factory=lambda: DEFAULT_SETTINGS)
    upsample_below: float = UPSAMPLE_BELOW
    search_upsample: int = 1
    pattern_below: float = PATTERN_BELOW

    def __post_init__(self):
        if self.refine not in REFINE_METHODS:
            raise DetectionError(f"Expected `refine` to be one of {REFINE_METHODS}, got {self.refine!r}.")
        self.upsample_below = _threshold(self.upsample_below, "upsample_below",
                                         "a tag side in pixels", "never upsamples")
        self.pattern_below = _threshold(self.pattern_below, "pattern_below", "pixels per module",
                                        "never fits the pattern")
        if not isinstance(self.search_upsample, (int, np.integer)) or not 1 <= self.search_upsample <= 4:
            raise DetectionError(f"Expected `search_upsample` to be a whole factor 1..4 (1: never), "
                                 f"got {self.search_upsample!r}.")
        self._dictionary = get_dictionary(self.dictionary)
        p = _copy_parameters(self.parameters)
        p.detectInvertedMarker = bool(self.inverted or p.detectInvertedMarker)
        p.cornerRefinementMethod = (cv2.aruco.CORNER_REFINE_SUBPIX if self.refine == "subpix"
                                    else cv2.aruco.CORNER_REFINE_NONE)
        self._parameters = p
        self._detector = cv2.aruco.ArucoDetector(self._dictionary, p)
        self._pattern_of: dict[int, np.ndarray] = {}      # tag id -> its printed modules

    @property
    def marker_size(self) -> int:
        return int(self._dictionary.markerSize)

    def settings(self) -> dict:
        """Everything that changes the detections, as plain values (for cache metadata)."""
        return {
            "dictionary": dictionary_name(self._dictionary),
            "inverted": bool(self.inverted),
            "refine": self.refine,
            "parameters": parameters_fingerprint(self._parameters),
            "edge_settings": {k: getattr(self.edge_settings, k)
                              for k in self.edge_settings.__dataclass_fields__},
            "camera": None if self.camera is None else getattr(self.camera, "name", "camera"),
            "upsample_below": self.upsample_below,
            "upsample": [UPSAMPLE_FACTOR, "cubic"],
            # only when used, so that the caches of other detections stay valid
            **({"search_upsample": int(self.search_upsample)} if self.search_upsample > 1 else {}),
            **({"pattern_below": float(self.pattern_below), "pattern_fit": 1}
               if self.refine == "edges" and self.pattern_below > 0 else {}),
        }

    def detect_raw(self, grey: np.ndarray, offset=(0, 0)):
        """OpenCV detection only: ids (K,) and unrefined corners (K, 4, 2), shifted by `offset`."""
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None or len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 4, 2))
        c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
        if offset[0] or offset[1]:
            c = c + np.asarray(offset, np.float64)
        return np.asarray(ids, np.int64).reshape(-1), c

    def detect_raw_full(self, grey: np.ndarray):
        """:meth:`detect_raw` on the whole image, completed (``search_upsample`` > 1) by the
        tags only a search of the upsampled image decodes: ids (K,), unrefined corners
        (K, 4, 2) in the image's pixels."""
        ids, corners = self.detect_raw(grey)
        s = int(self.search_upsample)
        if s <= 1:
            return ids, corners
        big = cv2.resize(grey, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        up_ids, up_c = self.detect_raw(big)
        new = ~np.isin(up_ids, ids)
        if not new.any():
            return ids, corners
        return (np.concatenate([ids, up_ids[new]]),
                np.concatenate([corners, _from_scaled(up_c[new], s, (0, 0))]))

    def refine_corners(self, grey: np.ndarray, corners: np.ndarray, ids=None) -> np.ndarray:
        """Apply the edge refinement (when ``refine="edges"``) to corners (K, 4, 2); given the
        tags' `ids` (K,), tags under ``pattern_below`` pixels per module are then fitted as
        their whole pattern."""
        if self.refine != "edges" or len(corners) == 0:
            return corners
        border = int(self._parameters.markerBorderBits)
        corners = refine_tag_corners(grey, corners, self.marker_size, border_bits=border,
                                     camera=self.camera, settings=self.edge_settings)
        if ids is None or self.pattern_below <= 0:
            return corners
        n = self.marker_size + 2 * border
        module = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=-1).min(-1) / n
        small = np.flatnonzero(module < self.pattern_below)
        if len(small) == 0:
            return corners
        fitted, _ = fit_tag_patterns(grey, corners[small], self._patterns(np.asarray(ids)[small], border))
        corners = corners.copy()
        corners[small] = fitted
        return corners

    def _patterns(self, ids, border: int) -> np.ndarray:
        """The printed modules (K, n, n) of tags `ids`, each made once per detector."""
        missing = [int(i) for i in ids if int(i) not in self._pattern_of]
        if missing:
            self._pattern_of.update(zip(missing, tag_pattern(self._dictionary, missing, border)))
        return np.stack([self._pattern_of[int(i)] for i in ids])

    def detect(self, image, regions: Sequence[Sequence[int]] | None = None,
               tag_sizes: Sequence[float] | None = None) -> ArucoDetections:
        """Detect tags in `image` (grey or BGR), optionally only inside `regions`.

        Parameters
        ----------
        image : ndarray of shape (H, W) or (H, W, 3)
        regions : list of (x0, y0, x1, y1), optional
            Pixel boxes (x1, y1 exclusive) to search instead of the whole
            image; a tag found in two overlapping boxes is kept once.
        tag_sizes : list of float, optional
            With `regions`: the smallest tag side (pixels) expected in each; regions
            below ``upsample_below`` are decoded at twice their size.
        """
        grey = to_grey(image)
        if regions is None:
            ids, corners = self.detect_raw_full(grey)
        else:
            ids, corners = self.detect_raw_regions(grey, regions, tag_sizes=tag_sizes)
        corners = self.refine_corners(grey, corners, ids)
        order = np.argsort(ids, kind="stable")
        return ArucoDetections(ids[order], corners[order])

    def detect_raw_regions(self, grey, regions, pad: int = 6, tag_sizes=None):
        """OpenCV detection inside pixel boxes (x0, y0, x1, y1): ids (K,) and unrefined corners
        (K, 4, 2) in full-image pixels, all boxes in one detector call on a mosaic of the crops.

        OpenCV's detector has a fixed cost per call of about as much as a 300 x 300
        image, so the crops are packed (shelf packing, each crop extended by `pad`
        replicated pixels) into one small image and detected together; each tag is
        mapped back through the offset (and scale) of the tile holding its centre.

        Parameters
        ----------
        tag_sizes : sequence of float, optional
            The smallest tag side (pixels) expected in each region; regions below
            ``upsample_below`` are put into the mosaic at twice their size (bicubic)
            and their corners mapped back (``x = (x' + 0.5) / 2 - 0.5``).
        """
        h, w = grey.shape
        if tag_sizes is not None and len(tag_sizes) != len(regions):
            raise DetectionError(f"Expected one tag size per region, got {len(tag_sizes)} sizes for "
                                 f"{len(regions)} regions.")
        crops, scales = [], []
        for k, box in enumerate(regions):
            x0, y0, x1, y1 = (int(round(v)) for v in box)
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, w), min(y1, h)
            if x1 - x0 >= 8 and y1 - y0 >= 8:
                crops.append((x0, y0, x1, y1))
                small = tag_sizes is not None and tag_sizes[k] < self.upsample_below
                scales.append(UPSAMPLE_FACTOR if small else 1)
        if not crops:
            return np.zeros(0, np.int64), np.zeros((0, 4, 2))
        images = []
        for (x0, y0, x1, y1), s in zip(crops, scales):
            img = grey[y0:y1, x0:x1]
            if s != 1:
                img = cv2.resize(img, None, fx=s, fy=s, interpolation=UPSAMPLE_INTERPOLATION)
            images.append(img)
        if len(crops) == 1:
            ids, c = self.detect_raw(images[0])
            return ids, _from_scaled(c, scales[0], crops[0][:2])
        # shelf packing, tallest first, rows about as wide as the mosaic is tall
        sizes = [(im.shape[1] + 2 * pad, im.shape[0] + 2 * pad) for im in images]
        order = sorted(range(len(crops)), key=lambda i: -sizes[i][1])
        area = sum(a * b for a, b in sizes)
        row_w = max(max(a for a, _ in sizes), int(np.sqrt(area) * 1.2))
        place = [None] * len(crops)
        x = y = row_h = 0
        for i in order:
            cw, ch = sizes[i]
            if x > 0 and x + cw > row_w:
                x, y, row_h = 0, y + row_h, 0
            place[i] = (x, y)
            x += cw
            row_h = max(row_h, ch)
        mw = max(px + sizes[i][0] for i, (px, _) in enumerate(place))
        mh = max(py + sizes[i][1] for i, (_, py) in enumerate(place))
        mosaic = np.full((mh, mw), int(np.median(grey[::16, ::16])), np.uint8)
        for i, img in enumerate(images):
            px, py = place[i]
            tile = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
            mosaic[py:py + tile.shape[0], px:px + tile.shape[1]] = tile
        ids, c = self.detect_raw(mosaic)
        if len(ids) == 0:
            return ids, c
        tiles = np.array([(px, py, px + sizes[i][0], py + sizes[i][1]) for i, (px, py) in enumerate(place)],
                         float)
        cen = c.mean(1)
        inside = ((cen[:, None, 0] >= tiles[None, :, 0]) & (cen[:, None, 0] < tiles[None, :, 2])
                  & (cen[:, None, 1] >= tiles[None, :, 1]) & (cen[:, None, 1] < tiles[None, :, 3]))
        tile_of = np.where(inside.any(1), inside.argmax(1), -1)
        keep = tile_of >= 0
        ids, c, tile_of = ids[keep], c[keep], tile_of[keep]
        # mosaic pixel (px + pad, py + pad) of tile i is pixel (0, 0) of crop i at scale s_i,
        # and crop pixel x' at scale s is frame pixel x0 + (x' + 0.5) / s - 0.5
        start = np.array([(place[i][0] + pad, place[i][1] + pad) for i in range(len(crops))], float)
        frame0 = np.array([(x0, y0) for x0, y0, _, _ in crops], float)
        scale = np.array(scales, float)
        c = _from_scaled(c - start[tile_of][:, None, :], scale[tile_of][:, None, None],
                         frame0[tile_of][:, None, :])
        if len(ids) > 1:   # the same tag seen from two overlapping boxes
            cen = c.mean(1)
            keep = np.ones(len(ids), bool)
            for i in range(len(ids)):
                if keep[i]:
                    dup = (ids == ids[i]) & (np.linalg.norm(cen - cen[i], axis=1) < 3.0)
                    dup[: i + 1] = False
                    keep &= ~dup
            ids, c = ids[keep], c[keep]
        return ids, c


def _from_scaled(corners, scale, origin):
    """Pixels of a crop resized by `scale` (cv2.resize's convention: destination pixel x'
    samples source pixel (x' + 0.5) / scale - 0.5) -> pixels of the image the crop starts at
    `origin` (x0, y0) of."""
    return (corners + 0.5) / scale - 0.5 + np.asarray(origin, np.float64)


@dataclass(frozen=True)
class DetectorSpec:
    """A picklable description of a :class:`TagDetector` (OpenCV objects cannot be pickled),
    for worker processes: :meth:`of` describes one, :meth:`build` makes it again."""

    dictionary: object          # name, or (markerSize, maxCorrectionBits, bytesList) for custom ones
    inverted: bool
    refine: str
    parameters: dict
    edge_settings: dict
    camera: object
    upsample_below: float = UPSAMPLE_BELOW
    search_upsample: int = 1
    pattern_below: float = PATTERN_BELOW

    @classmethod
    def of(cls, det: TagDetector) -> DetectorSpec:
        d = det._dictionary
        name = dictionary_name(d)
        dic = name if not name.startswith("custom_") else (int(d.markerSize), int(d.maxCorrectionBits),
                                                          np.asarray(d.bytesList).copy())
        return cls(dic, det.inverted, det.refine, parameters_fingerprint(det._parameters),
                   asdict(det.edge_settings), det.camera, det.upsample_below, det.search_upsample,
                   det.pattern_below)

    def build(self) -> TagDetector:
        if isinstance(self.dictionary, tuple):
            size, corr, blist = self.dictionary
            d = cv2.aruco.Dictionary(blist, size, corr)
        else:
            d = get_dictionary(self.dictionary)
        p = cv2.aruco.DetectorParameters()
        for k, v in self.parameters.items():
            try:
                setattr(p, k, v)
            except (AttributeError, TypeError):
                pass
        return TagDetector(d, inverted=self.inverted, refine=self.refine, parameters=p,
                           camera=self.camera, edge_settings=EdgeRefineSettings(**self.edge_settings),
                           upsample_below=self.upsample_below, search_upsample=self.search_upsample,
                           pattern_below=self.pattern_below)


@functools.lru_cache(maxsize=16)
def _cached_detector(dictionary_key, inverted, refine) -> TagDetector:
    return TagDetector(dictionary_key, inverted=inverted, refine=refine)


def detect_aruco(image, dictionary, *, inverted: bool = False, refine: str = "edges",
                 parameters: cv2.aruco.DetectorParameters | None = None, camera=None,
                 edge_settings: EdgeRefineSettings = DEFAULT_SETTINGS) -> ArucoDetections:
    """Detect ArUco / AprilTag tags and refine their corners.

    Parameters
    ----------
    image : ndarray of shape (H, W) or (H, W, 3)
        Grey or BGR image (uint8; floats are rounded to 0..255).
    dictionary : str, int or cv2.aruco.Dictionary
        Tag family, e.g. ``"DICT_6X6_250"``, ``"DICT_APRILTAG_36h11"``.
    inverted : bool
        Also find tags printed light on dark.
    refine : {"edges", "subpix", "none"}
        Corner refinement: edge fitting (default, see :mod:`capture.edges`),
        OpenCV's CORNER_REFINE_SUBPIX, or none.
    parameters : cv2.aruco.DetectorParameters, optional
        OpenCV's detector parameters (copied; the corner refinement method is
        set from `refine`). Default: :func:`default_parameters`.
    camera : calibration.camera.Camera, optional
        Fit the edges in this camera's undistorted coordinates (lens distortion).
    edge_settings : EdgeRefineSettings

    Returns
    -------
    ArucoDetections
        ``ids`` (K,) ascending and ``corners`` (K, 4, 2) in pixels, origin at
        the centre of the top-left pixel, OpenCV's corner order.

    Examples
    --------
    >>> det = detect_aruco(image, "DICT_6X6_250")          # doctest: +SKIP
    >>> det.ids, det.corners.shape                         # doctest: +SKIP
    """
    if parameters is None and camera is None and edge_settings is DEFAULT_SETTINGS \
            and isinstance(dictionary, (str, int, np.integer)):
        key = dictionary if isinstance(dictionary, str) else int(dictionary)
        detector = _cached_detector(key, bool(inverted), refine)
    else:
        detector = TagDetector(dictionary, inverted=inverted, refine=refine, parameters=parameters,
                               camera=camera, edge_settings=edge_settings)
    return detector.detect(image)


# ---------------------------------------------------------------------------
# labelled points
# ---------------------------------------------------------------------------

def tag_centres(corners) -> np.ndarray:
    """Centres (..., 2) of tags with corners (..., 4, 2): the intersection of the diagonals.

    Under perspective the printed centre maps to the diagonals' intersection,
    not to the mean of the corners. NaN corners give NaN centres.
    """
    c = check_shape(corners, "(..., 4, 2)", "corners")
    h = np.concatenate([c, np.ones(c.shape[:-1] + (1,))], axis=-1)
    d1 = np.cross(h[..., 0, :], h[..., 2, :])
    d2 = np.cross(h[..., 1, :], h[..., 3, :])
    p = np.cross(d1, d2)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = p[..., :2] / p[..., 2:]
    return np.where(np.abs(p[..., 2:]) > 1e-12, out, np.nan)


def tag_point_labels(marker_set: Mapping[str, int]) -> list[str]:
    """Point labels given by a tag marker set: ``L, L_c0, L_c1, L_c2, L_c3`` per tag label ``L``."""
    out = []
    for label in marker_set:
        out += [label] + [f"{label}_c{i}" for i in range(4)]
    return out


def _check_marker_set(marker_set: Mapping[str, int]) -> dict[str, int]:
    if not isinstance(marker_set, Mapping):
        raise DetectionError(f"Expected the marker set as a mapping {{label: tag_id}}, "
                             f"got {type(marker_set).__name__}.")
    ids = {}
    for label, tag in marker_set.items():
        try:
            tid = int(tag)
        except (TypeError, ValueError):
            raise DetectionError(f"Expected an integer tag id for marker {label!r}, got {tag!r}.") from None
        ids[str(label)] = tid
    seen: dict[int, str] = {}
    for label, tid in ids.items():
        if tid in seen:
            raise DetectionError(f"Tag id {tid} is given to two markers, {seen[tid]!r} and {label!r}; "
                                 "each tag must be printed once in a marker set.")
        seen[tid] = label
    return ids


def labelled_points(detections: ArucoDetections, marker_set: Mapping[str, int]) -> dict[str, np.ndarray]:
    """Map detections to labelled image points.

    Parameters
    ----------
    detections : ArucoDetections
    marker_set : mapping of label -> tag id
        E.g. ``{"RTH1": 10, "RTH2": 11}``.

    Returns
    -------
    dict of label -> ndarray (2,)
        For each tag found exactly once: ``L`` (centre, diagonals'
        intersection) and ``L_c0 .. L_c3`` (corners, OpenCV's order), pixels.
        Tags not found, or found more than once (ambiguous), are absent.
    """
    ids = _check_marker_set(marker_set)
    out: dict[str, np.ndarray] = {}
    centres = detections.centres
    for label, tid in ids.items():
        hit = np.flatnonzero(detections.ids == tid)
        if len(hit) != 1:
            continue
        k = hit[0]
        out[label] = centres[k]
        for i in range(4):
            out[f"{label}_c{i}"] = detections.corners[k, i]
    return out


def points_from_detections(ids, corners, marker_set: Mapping[str, int], labels: Sequence[str]) -> np.ndarray:
    """Image points for `labels` from tag detections, NaN where unseen.

    Parameters
    ----------
    ids : ndarray of shape (..., K), int
        Tag ids; ``-1`` pads a slot with no tag.
    corners : ndarray of shape (..., K, 4, 2)
        Corners in pixels.
    marker_set : mapping of label -> tag id
    labels : sequence of str
        Point labels (``L`` or ``L_cI``); labels not given by the marker set
        stay NaN.

    Returns
    -------
    ndarray of shape (..., len(labels), 2)
        Pixels; NaN where the tag is not seen or seen more than once.
    """
    ids_map = _check_marker_set(marker_set)
    ids = np.asarray(ids, np.int64)
    corners = np.asarray(corners, np.float64)
    batch = ids.shape[:-1]
    out = np.full(batch + (len(labels), 2), np.nan)
    if ids.shape[-1] == 0:
        return out
    centres = tag_centres(corners)                                     # (..., K, 2)
    pts = np.concatenate([centres[..., None, :], corners], axis=-2)    # (..., K, 5, 2)
    for j, label in enumerate(labels):
        base, _, suffix = label.rpartition("_c")
        if base and suffix in ("0", "1", "2", "3") and base in ids_map:
            tag_label, slot = base, 1 + int(suffix)
        elif label in ids_map:
            tag_label, slot = label, 0
        else:
            continue
        match = ids == ids_map[tag_label]                              # (..., K)
        once = match.sum(-1) == 1
        k = np.argmax(match, axis=-1)
        val = np.take_along_axis(pts[..., slot, :], k[..., None, None], axis=-2)[..., 0, :]
        out[..., j, :] = np.where(once[..., None], val, np.nan)
    return out
