"""Calibration targets: ChArUco boards and chessboards, with one detection interface.

Conventions (see docs/conventions.md)
-------------------------------------
- Board frame (metres), as OpenCV >= 4.6 defines it for :class:`CharucoBoard`: origin at the
  outer corner of the first (top-left, black) square of the printed image, x along the
  printed rows (to the right), y down the printed columns, z = x × y pointing into the
  printed face. Board points lie at z = 0.
- :class:`Chessboard` uses OpenCV's calibration-sample convention: origin at the first inner
  corner, inner corner ``(i, j)`` at ``(i, j, 0) * square_length``, id ``j * nx + i``; the
  outer square diagonally before corner 0 is black, as on OpenCV's pattern.
- Pixels are ``(x, y) = (column, row)`` with the origin at the centre of the top-left pixel.

Every detection is refined to sub-pixel accuracy by a saddle-point fit
(:func:`calibration.corners.refine_saddle`) with a window shaped by the board's local
homography, so that the markers' edges stay out of it; a corner whose fit fails (no saddle
there, or it would move by more than its window) is dropped rather than kept at OpenCV's
estimate, which is then usually wrong by a pixel or more (a few in a thousand on real
video). ``refine="opencv"`` reproduces OpenCV's ``cornerSubPix`` recipe instead.

``diagnose_board`` explains the most common failure of printed boards: a print that does
not match its definition (another dictionary, the pre-4.6 "legacy" layout, an inverted
print, rows and columns swapped).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import Self

import cv2
import numpy as np

from calibration.corners import refine_saddle
from calibration.images import to_grey
from kinematics.validation import MarkerlabError

__all__ = [
    "BoardDetection",
    "BoardError",
    "DictionaryError",
    "dictionary_name",
    "get_dictionary",
    "CharucoBoard",
    "Chessboard",
    "BoardDiagnosis",
    "diagnose_board",
    "DICTIONARY_NAMES",
]

#: Predefined ArUco dictionary names accepted by :class:`CharucoBoard`.
DICTIONARY_NAMES = tuple(sorted(
    n for n in dir(cv2.aruco)
    if n.startswith("DICT_") and n == n.upper() and isinstance(getattr(cv2.aruco, n), int)))

_REFINE = ("saddle", "opencv", "none")
_MIN_WINDOW_PX = 3.0  # smallest saddle-fit window half-width, pixels
# cornerSubPix settings of OpenCV's calibration test (modules/python/test/test_calibration.py)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)


class BoardError(MarkerlabError):
    """A board definition is invalid."""


# ---------------------------------------------------------------------------
# dictionaries: the one lookup of ArUco dictionaries (boards and marker tags)
# ---------------------------------------------------------------------------

class DictionaryError(BoardError):
    """A dictionary name, constant or object that OpenCV does not know."""


@functools.lru_cache(maxsize=1)
def _predefined_names() -> dict[str, int]:
    """OpenCV's predefined dictionaries, ``{"6X6_250": code, "APRILTAG_36H11": code, ...}``."""
    return {name[5:].upper(): getattr(cv2.aruco, name) for name in dir(cv2.aruco)
            if name.startswith("DICT_")}


@functools.lru_cache(maxsize=32)
def _predefined(code: int) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(code)


def _predefined_key(text: str) -> str | None:
    """``"6X6_250"`` for ``"DICT_6X6_250"``, ``"6x6_250"`` or ``" dict_6x6_250 "``; None if unknown."""
    key = text.strip().upper()
    key = key[5:] if key.startswith("DICT_") else key
    return key if key in _predefined_names() else None


def get_dictionary(dictionary) -> cv2.aruco.Dictionary:
    """An OpenCV dictionary from a name (``"DICT_6X6_250"``, ``"6x6_250"``,
    ``"apriltag_36h11"``), an OpenCV ``DICT_*`` constant, or a Dictionary.

    Raises
    ------
    DictionaryError
        An unknown name or constant, or another type.
    """
    if isinstance(dictionary, cv2.aruco.Dictionary):
        return dictionary
    if isinstance(dictionary, int | np.integer) and not isinstance(dictionary, bool):
        try:
            return cv2.aruco.getPredefinedDictionary(int(dictionary))
        except cv2.error:
            raise DictionaryError(f"Expected an OpenCV predefined dictionary constant, got {dictionary}.") from None
    if isinstance(dictionary, str):
        key = _predefined_key(dictionary)
        if key is not None:
            return _predefined(_predefined_names()[key])
        raise DictionaryError(
            f"Unknown tag dictionary {dictionary!r}. Expected one of OpenCV's predefined names, e.g. "
            f"'DICT_6X6_250' or 'DICT_APRILTAG_36h11' (known: {', '.join(sorted(_predefined_names()))}).")
    raise DictionaryError(f"Expected a dictionary name, OpenCV constant or cv2.aruco.Dictionary, "
                          f"got {type(dictionary).__name__}.")


def dictionary_name(dictionary) -> str:
    """A stable name for a dictionary: its predefined name, or a content hash for custom ones."""
    if isinstance(dictionary, str):
        key = _predefined_key(dictionary)
        if key is not None:
            return "DICT_" + key
    d = get_dictionary(dictionary)
    digest = hashlib.sha1(np.ascontiguousarray(d.bytesList).tobytes()).hexdigest()[:12]
    for name, code in _predefined_names().items():
        ref = _predefined(code)
        if ref.markerSize == d.markerSize and ref.bytesList.shape == d.bytesList.shape and \
                np.array_equal(ref.bytesList, d.bytesList):
            return "DICT_" + name
    return f"custom_{d.markerSize}x{d.markerSize}_{len(d.bytesList)}_{digest}"


def _dictionary_name(dictionary) -> str:
    """Canonical name ("DICT_4X4_50") of a board's dictionary, given by name or cv2 constant:
    one of :data:`DICTIONARY_NAMES` (the ArUco dictionaries a ChArUco board can use)."""
    if isinstance(dictionary, str):
        key = _predefined_key(dictionary)
        if key is not None and "DICT_" + key in DICTIONARY_NAMES:
            return "DICT_" + key
        raise DictionaryError(
            f"Expected `dictionary` to be one of OpenCV's predefined dictionaries "
            f"({', '.join(DICTIONARY_NAMES[:4])}, ...), got {dictionary!r}. Names look like "
            "'DICT_4X4_50': marker bits x bits, then the number of markers.")
    if isinstance(dictionary, int | np.integer) and not isinstance(dictionary, bool):
        for n in DICTIONARY_NAMES:
            if getattr(cv2.aruco, n) == int(dictionary):
                return n
    raise DictionaryError(f"Expected `dictionary` as a name like 'DICT_4X4_50' or a cv2.aruco.DICT_* "
                          f"constant, got {dictionary!r}.")


def _dictionary_capacity(name: str) -> tuple[int, int]:
    """(marker bits per side, number of markers) of a predefined dictionary."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(d.markerSize), int(d.bytesList.shape[0])


def _pair(value, what: str, hint: str) -> tuple[int, int]:
    try:
        a, b = value
    except (TypeError, ValueError):
        raise BoardError(f"Expected `{what}` to be a pair of integers (nx, ny), got {value!r}. {hint}") from None
    if not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (a, b)):
        raise BoardError(f"Expected `{what}` to be a pair of integers (nx, ny), got {value!r}. {hint}")
    return int(a), int(b)


def _positive_length(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise BoardError(f"Expected `{what}` to be a length in metres, got {value!r}.") from None
    if not (np.isfinite(v) and v > 0):
        raise BoardError(f"Expected `{what}` to be a positive length in metres, got {value!r}.")
    if v > 2.0:
        raise BoardError(
            f"Expected `{what}` in metres, got {v} (more than 2 m). The likely cause is a length "
            f"given in millimetres or centimetres; write {v / 1000:g} for {v:g} mm.")
    return v


@dataclass(frozen=True, eq=False)
class BoardDetection:
    """The corners of one board found in one image.

    Parameters
    ----------
    ids : ndarray of shape (K,), int
        Board point ids (indices into the board's ``object_points``), ascending.
    object_points : ndarray of shape (K, 3)
        The same points in the board frame, metres (z = 0).
    image_points : ndarray of shape (K, 2)
        Their sub-pixel image positions, pixels (origin at the centre of the top-left pixel).
    marker_ids : ndarray of shape (M,), int
        ArUco markers found (ChArUco boards; empty for chessboards).
    marker_corners : ndarray of shape (M, 4, 2)
        Their corners, pixels, OpenCV order.
    """

    ids: np.ndarray
    object_points: np.ndarray
    image_points: np.ndarray
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    marker_corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))

    def __post_init__(self):
        set_ = object.__setattr__
        for name, dtype in (("ids", np.int64), ("object_points", np.float64),
                            ("image_points", np.float64), ("marker_ids", np.int64),
                            ("marker_corners", np.float64)):
            a = np.array(getattr(self, name), dtype=dtype, copy=True)
            a.setflags(write=False)
            set_(self, name, a)
        set_(self, "ids", self.ids.reshape(-1))
        set_(self, "object_points", self.object_points.reshape(-1, 3))
        set_(self, "image_points", self.image_points.reshape(-1, 2))
        set_(self, "marker_ids", self.marker_ids.reshape(-1))
        set_(self, "marker_corners", self.marker_corners.reshape(-1, 4, 2))
        if not (len(self.ids) == len(self.object_points) == len(self.image_points)):
            raise BoardError(f"BoardDetection arrays disagree in length: ids {len(self.ids)}, "
                             f"object_points {len(self.object_points)}, image_points {len(self.image_points)}.")

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def empty(cls) -> BoardDetection:
        """A detection with no corners (the board was not found)."""
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2)))


# ---------------------------------------------------------------------------- refinement
def _local_axes(obj_xy: np.ndarray, img: np.ndarray, at_xy: np.ndarray,
                half_width: float) -> np.ndarray | None:
    """Per-point 2x2 window axes (pixels) from a homography fitted to board-image pairs.

    Column k is the image displacement of a board step of `half_width` metres along board
    axis k, at each point of `at_xy` (the Jacobian of the homography times the half-width).
    """
    if len(obj_xy) < 4:
        return None
    H, _ = cv2.findHomography(obj_xy.astype(np.float64), img.astype(np.float64), 0)
    if H is None or not np.all(np.isfinite(H)):
        return None
    X = np.column_stack([at_xy, np.ones(len(at_xy))]) @ H.T       # (K, 3)
    w = X[:, 2]
    if np.any(np.abs(w) < 1e-12):
        return None
    p = X[:, :2] / w[:, None]
    # d p / d (X, Y) = (H[:2, :2] - p H[2, :2]) / w
    Jac = (H[None, :2, :2] - p[:, :, None] * H[None, 2, :2][:, None, :]) / w[:, None, None]
    return Jac * half_width


def _refine(gray, corners, obj_xy, ids, board, fit_obj, fit_img, method, sigma):
    """Refine (K, 2) `corners` with `method`; returns (refined, ok)."""
    K = len(corners)
    if K == 0 or method == "none":
        return corners, np.ones(K, bool)
    if method == "opencv":
        c = corners.astype(np.float32).reshape(-1, 1, 2).copy()
        c = cv2.cornerSubPix(gray, c, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
        return c.reshape(-1, 2).astype(np.float64), np.ones(K, bool)
    half, half_max = board._window_half_width
    axes = _local_axes(fit_obj, fit_img, obj_xy, half)
    if axes is None:  # too few points for a homography: a square window of the floor size
        axes = np.full(K, _MIN_WINDOW_PX)
    else:
        # each axis at least _MIN_WINDOW_PX long for a stable fit, but never past `half_max`
        length = np.linalg.norm(axes, axis=1)                     # (K, 2) pixels per axis
        grow = np.clip(_MIN_WINDOW_PX / np.maximum(length, 1e-9), 1.0, half_max / half)
        axes = axes * grow[:, None, :]
    return refine_saddle(gray, corners, axes, sigma=sigma)


def _consistent_corners(grid: np.ndarray, img: np.ndarray, *, reach: int = 3,
                        min_neighbours: int = 4) -> np.ndarray:
    """Mask (K,) of corners that agree with their neighbours: each corner against the
    homography of the corners within `reach` squares of it (itself left out; lens distortion
    is negligible over so small a patch). A corner more than 0.08 squares (at least 0.5 px)
    off is a wrong one -- a saddle fit caught by a marker's edge, or interpolated from a
    wrong marker, on a small or steeply slanted board. Corners with fewer than
    `min_neighbours` neighbours are kept unchecked."""
    K = len(grid)
    ok = np.ones(K, bool)
    if K <= min_neighbours:
        return ok
    # (four neighbours give an exact homography: the corner itself is the check)
    d = np.abs(grid[:, None, :] - grid[None, :, :]).max(axis=-1)
    near = (d <= reach + 1e-6) & ~np.eye(K, dtype=bool)
    for k in np.flatnonzero(near.sum(axis=1) >= min_neighbours):
        nb = np.flatnonzero(near[k])
        H, _ = cv2.findHomography(grid[nb], img[nb], 0)
        if H is None or not np.all(np.isfinite(H)):
            continue
        q = np.array([[grid[k, 0], grid[k, 1], 1.0], [grid[k, 0] + 1.0, grid[k, 1], 1.0],
                      [grid[k, 0], grid[k, 1] + 1.0, 1.0]]) @ H.T
        q = q[:, :2] / q[:, 2:]
        square = 0.5 * (np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[0]))
        ok[k] = np.linalg.norm(q[0] - img[k]) <= max(0.5, 0.08 * square)
    return ok


# ---------------------------------------------------------------------------- boards
class _BoardDefinition:
    """What the board classes share: pickling of the definition only, and :meth:`replace`.

    The boards are frozen dataclasses compared and hashed by their fields (the dataclass's
    ``__eq__`` and ``__hash__``); the OpenCV objects they cache on first use (dictionary,
    board, detectors) cannot be pickled and are made again after unpickling.
    """

    def __getstate__(self):
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def __setstate__(self, state):
        for k, v in state.items():
            object.__setattr__(self, k, v)

    def replace(self, **changes) -> Self:
        """A copy with some fields changed, validated again."""
        return dataclasses.replace(self, **changes)

    def window_axes(self, object_points, image_points) -> np.ndarray | None:
        """Window axes of the saddle fit at detected corners, from the homography they give.

        For :func:`calibration.corners.refine_saddle` on corners found another way. The
        windows of :meth:`detect` are these, with the homography fitted to the markers'
        corners as well on a ChArUco board, and widened where shorter than 3 px.

        Parameters
        ----------
        object_points : array_like of shape (K, 3)
            The corners in the board frame, metres (z = 0).
        image_points : array_like of shape (K, 2)
            Their positions in the image, pixels.

        Returns
        -------
        ndarray of shape (K, 2, 2) or None
            Column k of each 2 x 2 matrix is the image displacement (pixels) of a step of the
            board's preferred window half-width along board axis k, by the Jacobian of the
            homography fitted to the K pairs. None with fewer than 4 corners or a degenerate
            homography.
        """
        xy = np.asarray(object_points, dtype=np.float64)[:, :2]
        half, _ = self._window_half_width
        return _local_axes(xy, np.asarray(image_points, dtype=np.float64), xy, half)


@dataclass(frozen=True, eq=True)
class CharucoBoard(_BoardDefinition):
    """A ChArUco board: a chessboard with ArUco markers in its white squares (OpenCV layout).

    Parameters
    ----------
    squares : (int, int)
        Number of squares ``(nx, ny)`` along the board's x (printed rows) and y.
    square_length : float
        Side of a chessboard square, metres.
    marker_length : float
        Side of a marker (including its black border), metres; less than `square_length`.
    dictionary : str or int
        Predefined ArUco dictionary, by name (``"DICT_4X4_50"``) or ``cv2.aruco`` constant;
        stored as its name.
    inverted : bool
        The print is white-on-black (black squares and markers printed white).
    legacy : bool
        The layout of boards made before OpenCV 4.6 (``setLegacyPattern``): for an even
        number of rows the chessboard pattern starts with a white square.

    Attributes
    ----------
    object_points : ndarray of shape ((nx - 1) * (ny - 1), 3)
        The inner corners in the board frame, metres; row i is corner id i.
    """

    squares: tuple[int, int]
    square_length: float
    marker_length: float
    dictionary: str = "DICT_4X4_50"
    inverted: bool = False
    legacy: bool = False

    def __post_init__(self):
        nx, ny = _pair(self.squares, "squares", "Count squares, not inner corners: a board "
                       "with 5 x 7 squares has 4 x 6 inner corners.")
        if nx < 2 or ny < 2 or nx * ny < 5:
            raise BoardError(f"Expected at least 2 squares each way (and 5 in all), got {(nx, ny)}.")
        sl = _positive_length(self.square_length, "square_length")
        ml = _positive_length(self.marker_length, "marker_length")
        if not ml < sl:
            raise BoardError(f"Expected `marker_length` ({ml}) to be less than `square_length` "
                             f"({sl}); they may be swapped.")
        name = _dictionary_name(self.dictionary)
        bits, capacity = _dictionary_capacity(name)
        n_markers = (nx * ny) // 2
        if n_markers > capacity:
            raise BoardError(f"A {nx} x {ny} ChArUco board needs {n_markers} markers but {name} has "
                             f"{capacity}; use a larger dictionary (e.g. DICT_{bits}X{bits}_1000).")
        set_ = object.__setattr__
        set_(self, "squares", (nx, ny))
        set_(self, "square_length", sl)
        set_(self, "marker_length", ml)
        set_(self, "dictionary", name)
        set_(self, "inverted", bool(self.inverted))
        set_(self, "legacy", bool(self.legacy))

    # --- OpenCV objects
    @cached_property
    def cv_dictionary(self):
        """The ``cv2.aruco.Dictionary``."""
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    @cached_property
    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        b = cv2.aruco.CharucoBoard(self.squares, self.square_length, self.marker_length,
                                   self.cv_dictionary)
        b.setLegacyPattern(self.legacy)
        return b

    @cached_property
    def _detector(self):
        params = cv2.aruco.DetectorParameters()
        cparams = cv2.aruco.CharucoParameters()
        cparams.tryRefineMarkers = False        # done in _markers, with a check
        return cv2.aruco.CharucoDetector(self.cv_board, cparams, params)

    @cached_property
    def _marker_detector(self):
        return cv2.aruco.ArucoDetector(self.cv_dictionary, cv2.aruco.DetectorParameters(),
                                       cv2.aruco.RefineParameters())

    def _markers(self, gray):
        """Marker corners (M, 1, 4, 2) float32 and ids (M, 1), or None.

        The first pass is OpenCV's; then OpenCV looks again, where the board layout puts them,
        for the markers it missed (``refineDetectedMarkers``), most of a small or
        foreshortened board's (a floor board seen at a grazing angle in a small image). A
        marker found that way is kept only if it agrees with a homography
        fitted (RANSAC) to all the markers: from a pose guessed off two or three markers it
        can take a wrong candidate 15 px away.
        """
        det = self._marker_detector
        corners, ids, rejected = det.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return None, None
        first = set(np.asarray(ids).ravel().tolist())
        corners, ids, _, _ = det.refineDetectedMarkers(gray, self.cv_board, corners, ids, rejected)
        ids = np.asarray(ids).reshape(-1)
        img = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
        new = np.array([i not in first for i in ids.tolist()])
        if new.any() and len(ids) >= 4:
            board_ids = np.asarray(self.cv_board.getIds()).reshape(-1)
            obj = self.marker_object_points[np.searchsorted(board_ids, ids)][..., :2]
            side = np.median(np.linalg.norm(np.diff(img, axis=1), axis=-1))
            tol = max(3.0, 0.3 * side)
            H, _ = cv2.findHomography(obj.reshape(-1, 2), img.reshape(-1, 2), cv2.RANSAC, tol)
            if H is not None and np.all(np.isfinite(H)):
                X = np.concatenate([obj, np.ones(obj.shape[:2] + (1,))], axis=-1) @ H.T
                off = np.linalg.norm(X[..., :2] / X[..., 2:] - img, axis=-1).max(axis=1)
                keep = ~new | (off < tol)
                img, ids = img[keep], ids[keep]
        return (tuple(c.reshape(1, 4, 2).astype(np.float32) for c in img),
                ids.reshape(-1, 1).astype(np.int32))

    @cached_property
    def object_points(self) -> np.ndarray:
        p = np.array(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        p.setflags(write=False)
        return p

    @cached_property
    def marker_object_points(self) -> np.ndarray:
        """Marker corners (n_markers, 4, 3) in the board frame, metres, OpenCV corner order."""
        p = np.array(self.cv_board.getObjPoints(), dtype=np.float64).reshape(-1, 4, 3)
        p.setflags(write=False)
        return p

    @property
    def n_markers(self) -> int:
        return len(self.cv_board.getIds())

    @property
    def _window_half_width(self) -> tuple[float, float]:
        """Preferred and largest half-width (metres) of the corner window: most of the gap
        between the corner and the markers; at most the gap plus part of the markers' black
        border (still point-symmetric about the corner) when the gap is only a few pixels."""
        gap = 0.5 * (self.square_length - self.marker_length)
        bit = self.marker_length / (self.cv_dictionary.markerSize + 2)
        return 0.8 * gap, min(gap + 0.6 * bit, 0.4 * self.square_length)

    def describe(self) -> str:
        """One line naming every parameter (for margins of prints and messages)."""
        nx, ny = self.squares
        flags = [f for f, on in (("inverted", self.inverted), ("legacy layout", self.legacy)) if on]
        return (f"ChArUco {nx} x {ny} squares, square {self.square_length * 1000:g} mm, marker "
                f"{self.marker_length * 1000:g} mm, {self.dictionary}"
                + (", " + ", ".join(flags) if flags else ""))

    # --- detection
    def detect(self, image, *, refine: str = "saddle", sigma: float = 1.0) -> BoardDetection:
        """Find the board's inner corners in one image.

        Parameters
        ----------
        image : ndarray of shape (H, W), (H, W, 3) or (H, W, 4)
            Grey or BGR(A) frame, made 8-bit grey by :func:`calibration.images.to_grey`.
        refine : {"saddle", "opencv", "none"}
            Sub-pixel refinement: the saddle-point fit (default), OpenCV's ``cornerSubPix``
            as run inside ``CharucoDetector``, or none beyond that.
        sigma : float
            Smoothing (pixels) before the saddle fit.

        Returns
        -------
        BoardDetection
            K corners (K = 0 when the board is not found), ids ascending.
        """
        if refine not in _REFINE:
            raise MarkerlabError(f"Expected `refine` to be one of {_REFINE}, got {refine!r}.")
        gray = to_grey(image)
        if self.inverted:
            gray = 255 - gray
        return self._detect_gray(gray, refine, sigma)

    def _detect_gray(self, gray, refine="saddle", sigma=1.0) -> BoardDetection:
        m_corners, m_ids = self._markers(gray)
        if m_ids is None or len(m_ids) == 0:
            return BoardDetection.empty()
        ch_corners, ch_ids, _, _ = self._detector.detectBoard(gray, markerCorners=m_corners,
                                                              markerIds=m_ids)
        m_ids = np.asarray(m_ids).reshape(-1).astype(np.int64)
        m_corners = np.asarray(m_corners, dtype=np.float64).reshape(-1, 4, 2)
        if ch_ids is None or len(ch_ids) == 0:
            return BoardDetection(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 2)),
                                  m_ids, m_corners)
        ids = np.asarray(ch_ids).reshape(-1).astype(np.int64)
        img = np.asarray(ch_corners, dtype=np.float64).reshape(-1, 2)
        order = np.argsort(ids)
        ids, img = ids[order], img[order]
        obj = self.object_points[ids]
        if refine != "opencv":
            board_ids = np.asarray(self.cv_board.getIds()).reshape(-1)
            pos = np.searchsorted(board_ids, m_ids)
            known = (pos < len(board_ids)) & (board_ids[np.minimum(pos, len(board_ids) - 1)] == m_ids)
            fit_obj = np.concatenate([obj[:, :2],
                                      self.marker_object_points[pos[known]][..., :2].reshape(-1, 2)])
            fit_img = np.concatenate([img, m_corners[known].reshape(-1, 2)])
            img, ok = _refine(gray, img, obj[:, :2], ids, self, fit_obj, fit_img, refine, sigma)
            ids, obj, img = ids[ok], obj[ok], img[ok]
        ok = _consistent_corners(obj[:, :2] / self.square_length, img)
        ids, obj, img = ids[ok], obj[ok], img[ok]
        return BoardDetection(ids, obj, img, m_ids, m_corners)


@dataclass(frozen=True, eq=True)
class Chessboard(_BoardDefinition):
    """A plain chessboard, described by its inner corners.

    Parameters
    ----------
    inner_corners : (int, int)
        Inner corners ``(nx, ny)`` along the board's x (printed rows) and y; the board has
        ``(nx + 1) x (ny + 1)`` squares. OpenCV's sample board is ``(9, 6)``.
    square_length : float
        Side of a square, metres.

    Attributes
    ----------
    object_points : ndarray of shape (nx * ny, 3)
        Inner corner ``(i, j)`` at ``(i, j, 0) * square_length``, row ``j * nx + i``.

    Notes
    -----
    Detections are put in a canonical order: not mirrored (board x to the image's right
    when y is down, seen from the front) and, when the board's colouring tells the ends
    apart (one of nx + 1, ny + 1 even), with the black outer square before corner 0. When
    both are odd a 180-degree turn of the board cannot be seen and the order may flip
    between views of strongly rotated boards.
    """

    inner_corners: tuple[int, int]
    square_length: float

    def __post_init__(self):
        nx, ny = _pair(self.inner_corners, "inner_corners",
                       "Count inner corners, not squares: OpenCV's 10 x 7-square sample board is (9, 6).")
        if nx < 2 or ny < 2:
            raise BoardError(f"Expected at least 2 inner corners each way, got {(nx, ny)}.")
        object.__setattr__(self, "inner_corners", (nx, ny))
        object.__setattr__(self, "square_length", _positive_length(self.square_length, "square_length"))

    @cached_property
    def object_points(self) -> np.ndarray:
        nx, ny = self.inner_corners
        j, i = np.mgrid[0:ny, 0:nx]
        p = np.stack([i.ravel(), j.ravel(), np.zeros(nx * ny)], axis=-1) * self.square_length
        p = p.astype(np.float64)
        p.setflags(write=False)
        return p

    @property
    def squares(self) -> tuple[int, int]:
        return self.inner_corners[0] + 1, self.inner_corners[1] + 1

    @property
    def _window_half_width(self) -> tuple[float, float]:
        return 0.35 * self.square_length, 0.4 * self.square_length

    def describe(self) -> str:
        nx, ny = self.inner_corners
        return (f"chessboard {nx} x {ny} inner corners ({nx + 1} x {ny + 1} squares), "
                f"square {self.square_length * 1000:g} mm")

    def detect(self, image, *, refine: str = "saddle", sigma: float = 1.0,
               flags: int | None = None) -> BoardDetection:
        """Find the board's inner corners in one image.

        Parameters
        ----------
        image : ndarray of shape (H, W), (H, W, 3) or (H, W, 4)
            Grey or BGR(A) frame, made 8-bit grey by :func:`calibration.images.to_grey`.
        refine : {"saddle", "opencv", "none"}
            Sub-pixel refinement: the saddle-point fit (default); ``"opencv"`` is the recipe
            of OpenCV's calibration test, ``cornerSubPix`` with a (5, 5) window and criteria
            (EPS + COUNT, 30, 0.1); ``"none"`` keeps ``findChessboardCorners``' corners.
        sigma : float
            Smoothing (pixels) before the saddle fit.
        flags : int, optional
            ``cv2.findChessboardCorners`` flags (default: OpenCV's defaults,
            ADAPTIVE_THRESH + NORMALIZE_IMAGE).

        Returns
        -------
        BoardDetection
            The ``nx * ny`` corners in canonical order (less any whose saddle fit failed),
            or K = 0 when the board is not found.
        """
        if refine not in _REFINE:
            raise MarkerlabError(f"Expected `refine` to be one of {_REFINE}, got {refine!r}.")
        gray = to_grey(image)
        nx, ny = self.inner_corners
        if flags is None:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, (nx, ny), flags=flags)
        if not found or corners is None:
            return BoardDetection.empty()
        img = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        img = self._canonical_order(gray, img)
        obj = self.object_points
        img, ok = _refine(gray, img, obj[:, :2], None, self, obj[:, :2], img, refine, sigma)
        return BoardDetection(np.arange(nx * ny)[ok], obj[ok], img[ok])

    def _canonical_order(self, gray, img) -> np.ndarray:
        """Reorder (nx*ny, 2) corners: not mirrored, black outer square before corner 0."""
        nx, ny = self.inner_corners
        grid = img.reshape(ny, nx, 2)
        candidates = [grid, grid[::-1, ::-1], grid[:, ::-1], grid[::-1, :]]
        if nx == ny:
            t = grid.transpose(1, 0, 2)
            candidates += [t, t[::-1, ::-1], t[:, ::-1], t[::-1, :]]
        best, best_score = grid, -np.inf
        for g in candidates:
            dx = g[0, 1] - g[0, 0]
            dy = g[1, 0] - g[0, 0]
            handed = dx[0] * dy[1] - dx[1] * dy[0]
            if handed <= 0:
                continue
            # the outer square diagonally before corner 0 should be black: compare it with
            # its neighbour along x (the other colour)
            before = g[0, 0] - 0.5 * dx - 0.5 * dy
            beside = g[0, 0] + 0.5 * dx - 0.5 * dy
            score = _sample(gray, beside) - _sample(gray, before)  # black before -> positive
            if score > best_score:
                best, best_score = g, score
        return np.ascontiguousarray(best.reshape(-1, 2))


def _sample(gray: np.ndarray, p: np.ndarray) -> float:
    """Mean grey level in a 3x3 patch at pixel `p` (clamped to the image)."""
    h, w = gray.shape
    x = int(np.clip(round(p[0]), 1, w - 2))
    y = int(np.clip(round(p[1]), 1, h - 2))
    return float(gray[y - 1:y + 2, x - 1:x + 2].mean())


# ---------------------------------------------------------------------------- diagnosis
@dataclass(frozen=True)
class BoardDiagnosis:
    """What :func:`diagnose_board` found.

    Parameters
    ----------
    board : CharucoBoard or Chessboard
        The definition that was checked.
    n_corners : int
        Corners found with it.
    n_markers : int
        ArUco markers of its dictionary found (ChArUco only).
    fits : bool
        The definition fits the image (most of the board's corners are found, or as many as
        any variant finds).
    best : CharucoBoard or Chessboard or None
        The variant that finds the most corners, if it is not `board` itself.
    best_corners : int
        Corners found with `best`.
    message : str
        Human-readable explanation with the likely fix.
    """

    board: object
    n_corners: int
    n_markers: int
    fits: bool
    best: object | None
    best_corners: int
    message: str

    def __str__(self) -> str:
        return self.message


def _variants(board):
    """(label, board) pairs of the common misprints of `board`."""
    out = []
    if isinstance(board, CharucoBoard):
        nx, ny = board.squares
        out.append(("the legacy (pre-OpenCV 4.6) layout" if not board.legacy else "the current layout",
                    board.replace(legacy=not board.legacy)))
        out.append(("an inverted (white-on-black) print" if not board.inverted else "a normal (black-on-white) print",
                    board.replace(inverted=not board.inverted)))
        if nx != ny:
            out.append((f"rows and columns swapped ({ny} x {nx} squares)", board.replace(squares=(ny, nx))))
            out.append((f"rows and columns swapped ({ny} x {nx} squares) with the other layout",
                        board.replace(squares=(ny, nx), legacy=not board.legacy)))
        for name in sorted(DICTIONARY_NAMES, key=_dictionary_capacity):
            if name == board.dictionary:
                continue
            try:
                out.append((f"dictionary {name}", board.replace(dictionary=name)))
            except BoardError:
                continue
    else:
        nx, ny = board.inner_corners
        if nx != ny:
            out.append((f"rows and columns swapped ({ny} x {nx} inner corners)",
                        board.replace(inner_corners=(ny, nx))))
        for dx, dy in ((-1, -1), (-1, 0), (0, -1), (1, 0), (0, 1)):
            if nx + dx >= 2 and ny + dy >= 2:
                label = f"{nx + dx} x {ny + dy} inner corners"
                if (dx, dy) == (-1, -1):
                    label += " (squares counted instead of inner corners)"
                out.append((label, board.replace(inner_corners=(nx + dx, ny + dy))))
    return out


def _count_markers(gray: np.ndarray, dictionary_names, inverted: bool) -> dict[str, int]:
    """Number of markers found per dictionary (ignoring the board layout)."""
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = True
    counts = {}
    for name in dictionary_names:
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)), params)
        _c, ids, _r = det.detectMarkers(gray)
        counts[name] = 0 if ids is None else len(ids)
    return counts


def diagnose_board(image, board) -> BoardDiagnosis:
    """Check whether an image of a printed board fits its definition, and say what fits better.

    Tries the board as defined, then its common misprints: the legacy layout, an inverted
    print, rows and columns swapped, another dictionary of the same marker family (ChArUco);
    swapped or miscounted inner corners (chessboard). The variant that finds the most
    corners is named with the fix.

    Parameters
    ----------
    image : ndarray of shape (H, W), (H, W, 3) or (H, W, 4)
        One image showing the board (grey or BGR(A), as :func:`calibration.images.to_grey`
        takes).
    board : CharucoBoard or Chessboard
        The definition to check.

    Returns
    -------
    BoardDiagnosis
        Its ``message`` (also ``str(diagnosis)``) is the explanation.
    """
    if not isinstance(board, CharucoBoard | Chessboard):
        raise MarkerlabError(f"Expected a CharucoBoard or Chessboard, got {type(board).__name__}.")
    gray = to_grey(image)
    n_total = len(board.object_points)

    def count(b):
        d = b.detect(gray, refine="none")
        return len(d), len(d.marker_ids)

    n0, m0 = count(board)
    fits_fully = n0 >= max(4, int(0.5 * n_total))
    if fits_fully:
        return BoardDiagnosis(board, n0, m0, True, None, n0,
                              f"The image fits the definition: {n0} of {n_total} corners found"
                              + (f" ({m0} markers)" if isinstance(board, CharucoBoard) else "")
                              + f" with {board.describe()}.")
    variants = _variants(board)
    if isinstance(board, CharucoBoard):
        # only dictionaries whose markers are actually present are worth a full detection
        counts = _count_markers(gray, DICTIONARY_NAMES, True)
        present = {n for n, c in counts.items() if c >= 2}
        variants = [(label, b) for label, b in variants
                    if b.dictionary == board.dictionary or b.dictionary in present]
    best_label, best_board, best_n = None, None, n0
    for label, b in variants:
        n, _m = count(b)
        if n > best_n:
            best_label, best_board, best_n = label, b, n
    # combined misprints: legacy + inverted, other dictionary + inverted/legacy
    if best_board is None and isinstance(board, CharucoBoard):
        for label, b in variants:
            for extra_label, extra in _variants(b)[:2]:
                n, _m = count(extra)
                if n > best_n:
                    best_label, best_board, best_n = f"{label} and {extra_label}", extra, n
    head = (f"With {board.describe()}: {n0} of {n_total} corners"
            + (f", {m0} markers" if isinstance(board, CharucoBoard) else "") + " found.")
    if best_board is not None:
        msg = (f"{head} The print looks like {best_label}: {best_n} of {len(best_board.object_points)} "
               f"corners are found with {best_board.describe()}. Fix the board definition "
               "(or reprint the board) so they match.")
        return BoardDiagnosis(board, n0, m0, False, best_board, best_n, msg)
    if isinstance(board, CharucoBoard) and m0 == 0:
        present = [f"{n} ({c})" for n, c in sorted(counts.items(), key=lambda kv: -kv[1]) if c > 0][:3]
        hint = (" Markers of other dictionaries were seen: " + ", ".join(present) + "." if present
                else " No ArUco markers of any dictionary were seen: is the board in view, sharp and lit?")
    elif n0 > 0:
        hint = " The board is only partly visible or blurred; the definition itself may be right."
    else:
        hint = " No variant of the definition finds the board: is it in view, sharp and lit?"
    return BoardDiagnosis(board, n0, m0, n0 > 0, None, n0, head + hint)
