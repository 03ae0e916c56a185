"""Printed patterns as exact textures: ArUco tags, ChArUco boards, plates, uniform colours.

A :class:`Texture` is a piecewise-constant image on a rectilinear grid of breakpoints in a
plate's local frame (metres: ``u`` along the printed rows, ``v`` down the printed columns,
OpenCV's board frame). Its box-filtered value over any axis-aligned box is exact, from a
summed-area table (Crow 1984) evaluated bilinearly inside a cell, which is how the renderer
(:mod:`synthetic_images.render`) prefilters prints. The ArUco bit layouts are OpenCV's own
(``cv2.aruco.generateImageMarker``, ``cv2.aruco.CharucoBoard``).

References
----------
Crow FC (1984). Summed-area tables for texture mapping. SIGGRAPH Comput Graph 18(3):207-212.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "INK",
    "PAPER",
    "RenderError",
    "Texture",
    "charuco_texture",
    "compose_textures",
    "marker_bits",
    "tag_texture",
    "uniform_texture",
]

#: Grey level of a printed white (paper) and black (ink), before shading, 0..1.
PAPER = 0.93
INK = 0.07


class RenderError(MarkerlabError):
    """A scene or render request is invalid."""


@dataclass(frozen=True, eq=False)
class Texture:
    """A piecewise-constant image on a rectilinear grid, box-filtered exactly.

    Parameters
    ----------
    xs : array_like of shape (nx + 1,)
        Increasing breakpoints along the local u axis, metres.
    ys : array_like of shape (ny + 1,)
        Increasing breakpoints along the local v axis, metres.
    colour : array_like of shape (ny, nx, 3)
        BGR reflectance 0..1 of each cell.
    alpha : array_like of shape (ny, nx), optional
        Coverage 0..1 of each cell (1 = opaque); outside the grid everything is transparent.

    Notes
    -----
    :meth:`sample` returns the mean of premultiplied colour and of alpha over an axis-aligned
    box, computed from the summed-area table (Crow 1984). The integral of a piecewise-constant
    function is bilinear inside each cell, so the result is exact for any box size.
    """

    xs: np.ndarray
    ys: np.ndarray
    colour: np.ndarray
    alpha: np.ndarray | None = None

    def __post_init__(self):
        xs = np.asarray(self.xs, dtype=np.float64)
        ys = np.asarray(self.ys, dtype=np.float64)
        colour = np.asarray(self.colour, dtype=np.float64)
        if xs.ndim != 1 or ys.ndim != 1 or xs.size < 2 or ys.size < 2:
            raise RenderError("Expected `xs` and `ys` to be 1-D breakpoint arrays of length >= 2, "
                              f"got shapes {xs.shape}, {ys.shape}.")
        if np.any(np.diff(xs) <= 0) or np.any(np.diff(ys) <= 0):
            raise RenderError("Expected strictly increasing breakpoints `xs` and `ys`; sort them "
                              "and remove duplicates.")
        colour = check_shape(colour, f"({ys.size - 1}, {xs.size - 1}, 3)", "colour")
        alpha = (np.ones(colour.shape[:2]) if self.alpha is None
                 else check_shape(self.alpha, f"({ys.size - 1}, {xs.size - 1})", "alpha"))
        for name, value in (("xs", xs), ("ys", ys), ("colour", colour), ("alpha", alpha)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(u_min, u_max, v_min, v_max)`` of the grid, metres."""
        return float(self.xs[0]), float(self.xs[-1]), float(self.ys[0]), float(self.ys[-1])

    @cached_property
    def _mono(self):
        """(base colour (3,), grey (ny, nx)) when the texture is opaque and one colour scaled
        by a grey level (prints, floors): then one channel is integrated instead of four."""
        if not np.all(self.alpha == 1.0):
            return None
        flat = self.colour.reshape(-1, 3)
        base = flat[np.argmax(flat.sum(axis=1))]
        if not np.any(base > 0):
            return None
        grey = self.colour @ base / float(base @ base)
        if not np.allclose(grey[..., None] * base, self.colour, atol=1e-12):
            return None
        return base, grey

    @cached_property
    def _table(self) -> np.ndarray:
        """(ny, nx, 4, k): per cell, [corner integral, d/du, d/dv, d2/dudv] of k channels
        (premultiplied B, G, R and alpha; or the grey level alone for a mono texture)."""
        mono = self._mono
        if mono is not None:
            c = mono[1][..., None]
        else:
            c = np.concatenate([self.colour * self.alpha[..., None], self.alpha[..., None]], axis=-1)
        k = c.shape[-1]
        wx = np.diff(self.xs)
        wy = np.diff(self.ys)
        cell = c * wx[None, :, None] * wy[:, None, None]
        node = np.zeros((c.shape[0] + 1, c.shape[1] + 1, k))
        node[1:, 1:] = cell.cumsum(0).cumsum(1)
        # integral over v of column i from ys[0] to ys[j] (the d/du slope at node (j, i))
        col = np.zeros((c.shape[0] + 1, c.shape[1], k))
        col[1:] = (c * wy[:, None, None]).cumsum(0)
        row = np.zeros((c.shape[0], c.shape[1] + 1, k))
        row[:, 1:] = (c * wx[None, :, None]).cumsum(1)
        return np.ascontiguousarray(np.stack([node[:-1, :-1], col[:-1], row[:, :-1], c], axis=2))

    def sample(self, u, v, hu, hv) -> np.ndarray:
        """Box-filtered premultiplied BGR and alpha, (..., 4), over ``[u ± hu] × [v ± hv]``.

        Parameters
        ----------
        u, v : ndarray
            Box centres in the local frame, metres. NaN gives NaN.
        hu, hv : ndarray
            Half-widths of the box, metres (> 0).
        """
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        hu = np.maximum(np.asarray(hu, dtype=np.float64), 1e-9)
        hv = np.maximum(np.asarray(hv, dtype=np.float64), 1e-9)
        xs, ys = self.xs, self.ys
        # the integral F(u, v) from the grid origin is bilinear inside a cell (exact)
        uu = np.clip(np.stack([u - hu, u + hu]), xs[0], xs[-1])          # (2, ...)
        vv = np.clip(np.stack([v - hv, v + hv]), ys[0], ys[-1])
        i = np.clip(np.searchsorted(xs, uu, side="right") - 1, 0, xs.size - 2)
        j = np.clip(np.searchsorted(ys, vv, side="right") - 1, 0, ys.size - 2)
        a = uu - xs[i]
        b = vv - ys[j]
        table = self._table
        total = 0.0
        for sj, sign_j in ((0, -1.0), (1, 1.0)):
            for si, sign_i in ((0, -1.0), (1, 1.0)):
                g = table[j[sj], i[si]]                               # (..., 4, k)
                aa = a[si][..., None]
                bb = b[sj][..., None]
                f = g[..., 0, :] + aa * g[..., 1, :] + bb * (g[..., 2, :] + aa * g[..., 3, :])
                total = total + (sign_i * sign_j) * f
        area = (4.0 * hu * hv)[..., None]
        mono = self._mono
        if mono is None:
            return total / area
        grey = total / area
        cover = ((uu[1] - uu[0]) * (vv[1] - vv[0]))[..., None] / area
        return np.concatenate([grey * mono[0], cover], axis=-1)

    def lookup(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Point value: (colour (..., 3), alpha (...)) of the cell holding (u, v); 0 outside."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        i = np.searchsorted(self.xs, u, side="right") - 1
        j = np.searchsorted(self.ys, v, side="right") - 1
        inside = (i >= 0) & (i < self.xs.size - 1) & (j >= 0) & (j < self.ys.size - 1)
        ic = np.clip(i, 0, self.xs.size - 2)
        jc = np.clip(j, 0, self.ys.size - 2)
        colour = np.where(inside[..., None], self.colour[jc, ic], 0.0)
        alpha = np.where(inside, self.alpha[jc, ic], 0.0)
        return colour, alpha


def uniform_texture(extent, colour) -> Texture:
    """One opaque colour over ``extent = (u_min, u_max, v_min, v_max)`` metres."""
    u0, u1, v0, v1 = extent
    return Texture([u0, u1], [v0, v1], np.broadcast_to(np.asarray(colour, float), (1, 1, 3)))


def compose_textures(base: Texture, layers) -> Texture:
    """Lay textures over a base (e.g. tags printed on a plate).

    Parameters
    ----------
    base : Texture
        The plate.
    layers : iterable of (Texture, (du, dv))
        Each texture shifted by ``(du, dv)`` metres in the base's frame, painted in order.

    Returns
    -------
    Texture
        On the union of all breakpoints (clipped to the base), exact: no resampling.
    """
    layers = list(layers)
    xs = [base.xs] + [t.xs + d[0] for t, d in layers]
    ys = [base.ys] + [t.ys + d[1] for t, d in layers]
    xs = np.unique(np.concatenate(xs))
    ys = np.unique(np.concatenate(ys))
    xs = xs[(xs >= base.xs[0]) & (xs <= base.xs[-1])]
    ys = ys[(ys >= base.ys[0]) & (ys <= base.ys[-1])]
    cu = 0.5 * (xs[1:] + xs[:-1])
    cv = 0.5 * (ys[1:] + ys[:-1])
    U, V = np.meshgrid(cu, cv)
    colour, alpha = base.lookup(U, V)
    for tex, (du, dv) in layers:
        c, a = tex.lookup(U - du, V - dv)
        colour = c * a[..., None] + colour * (1.0 - a[..., None])
        alpha = a + alpha * (1.0 - a)
    return Texture(xs, ys, colour, alpha)


def _cells_texture(bits: np.ndarray, xs, ys) -> Texture:
    grey = np.where(np.asarray(bits) > 0, PAPER, INK)
    return Texture(xs, ys, np.repeat(grey[..., None], 3, axis=-1))


def _dictionary(dictionary):
    if isinstance(dictionary, str):
        if not hasattr(cv2.aruco, dictionary):
            raise RenderError(f"Expected an OpenCV ArUco dictionary name such as 'DICT_4X4_50', got "
                              f"{dictionary!r}.")
        dictionary = getattr(cv2.aruco, dictionary)
    if isinstance(dictionary, int | np.integer):
        return cv2.aruco.getPredefinedDictionary(int(dictionary))
    return dictionary


def marker_bits(dictionary, marker_id: int) -> np.ndarray:
    """(b + 2, b + 2) cells of an ArUco marker with its one-cell black border, 1 = white.

    Taken from ``cv2.aruco.generateImageMarker`` at one pixel per cell, so the bit layout
    (and its orientation: cell (0, 0) at the marker's corner 0) is OpenCV's.
    """
    d = _dictionary(dictionary)
    n = d.markerSize + 2
    if not 0 <= marker_id < len(d.bytesList):
        raise RenderError(f"Expected a marker id in 0..{len(d.bytesList) - 1} for this dictionary, "
                          f"got {marker_id}.")
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)
    return (img > 127).astype(np.uint8)


def tag_texture(dictionary, marker_id: int, tag_size: float, *, border: float | None = None,
                inverted: bool = False) -> Texture:
    """A printed ArUco tag centred on its local origin.

    Parameters
    ----------
    dictionary : str, int or cv2.aruco.Dictionary
        The ArUco dictionary.
    marker_id : int
        Marker id.
    tag_size : float
        Side of the black square (the marker including its black border), metres.
    border : float, optional
        Width of the white quiet zone around it, metres (default one bit cell).
    inverted : bool
        White-on-black print.

    Returns
    -------
    Texture
        Extent ``±(tag_size / 2 + border)``; the marker's corner k (OpenCV order: top-left,
        top-right, bottom-right, bottom-left of the print) is at
        ``(∓ tag_size / 2, ∓ tag_size / 2)`` in the order (-,-), (+,-), (+,+), (-,+).
    """
    bits = marker_bits(dictionary, marker_id)
    n = bits.shape[0]
    cell = tag_size / n
    border = cell if border is None else float(border)
    edges = -tag_size / 2 + cell * np.arange(n + 1)
    if border > 0:
        edges = np.concatenate([[-tag_size / 2 - border], edges, [tag_size / 2 + border]])
        bits = np.pad(bits, 1, constant_values=1)
    if inverted:
        bits = 1 - bits
    return _cells_texture(bits, edges, edges)


def charuco_texture(squares, square_length: float, marker_length: float, dictionary, *,
                    legacy: bool = False, inverted: bool = False, margin: float | None = None
                    ) -> Texture:
    """The printed face of an OpenCV ChArUco board, in OpenCV's board frame.

    The layout (which squares hold which marker, legacy or not) is read from
    ``cv2.aruco.CharucoBoard.getObjPoints``: markers sit in the white squares, every other
    square is black. The board origin is the outer corner of the first square; x right,
    y down the print.

    Parameters
    ----------
    squares : (int, int)
        Squares ``(nx, ny)``.
    square_length, marker_length : float
        Metres.
    dictionary : str, int or cv2.aruco.Dictionary
    legacy : bool
        OpenCV's pre-4.6 layout (``setLegacyPattern``).
    inverted : bool
        Negative print (white squares and markers on black) of the squares area.
    margin : float, optional
        White paper margin around the squares, metres (default half a square).
    """
    d = _dictionary(dictionary)
    nx, ny = int(squares[0]), int(squares[1])
    board = cv2.aruco.CharucoBoard((nx, ny), float(square_length), float(marker_length), d)
    board.setLegacyPattern(bool(legacy))
    obj = np.array(board.getObjPoints(), dtype=np.float64).reshape(-1, 4, 3)
    ids = np.array(board.getIds()).reshape(-1)
    sl = float(square_length)
    margin = 0.5 * sl if margin is None else float(margin)
    cells = d.markerSize + 2
    cell = float(marker_length) / cells
    xs = [np.arange(nx + 1) * sl]
    ys = [np.arange(ny + 1) * sl]
    for corners in obj:
        xs.append(corners[0, 0] + cell * np.arange(cells + 1))
        ys.append(corners[0, 1] + cell * np.arange(cells + 1))
    xs.append([-margin, nx * sl + margin])
    ys.append([-margin, ny * sl + margin])
    xs = np.unique(np.round(np.concatenate(xs), 12))
    ys = np.unique(np.round(np.concatenate(ys), 12))
    cu = 0.5 * (xs[1:] + xs[:-1])
    cv_ = 0.5 * (ys[1:] + ys[:-1])
    U, V = np.meshgrid(cu, cv_)
    value = np.ones(U.shape)                     # 1 = white
    inside = (U > 0) & (U < nx * sl) & (V > 0) & (V < ny * sl)
    sq_i = np.floor(U / sl).astype(int)
    sq_j = np.floor(V / sl).astype(int)
    white_square = np.zeros((ny, nx), dtype=bool)
    for corners in obj:
        cx, cy = corners.mean(axis=0)[:2]
        white_square[int(cy // sl), int(cx // sl)] = True
    sq_white = white_square[np.clip(sq_j, 0, ny - 1), np.clip(sq_i, 0, nx - 1)]
    value = np.where(inside & ~sq_white, 0.0, value)
    for k, corners in enumerate(obj):
        bits = marker_bits(d, int(ids[k]))
        x0, y0 = corners[0, 0], corners[0, 1]
        bi = np.floor((U - x0) / cell).astype(int)
        bj = np.floor((V - y0) / cell).astype(int)
        m = (bi >= 0) & (bi < cells) & (bj >= 0) & (bj < cells)
        value = np.where(m, bits[np.clip(bj, 0, cells - 1), np.clip(bi, 0, cells - 1)], value)
    if inverted:
        value = np.where(inside, 1.0 - value, value)
    return _cells_texture(value, xs, ys)
