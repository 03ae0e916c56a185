"""Printable calibration boards and tag sheets.

Boards as vector PDF (:func:`save_board` with a ``.pdf`` path): the squares and the markers'
cells are filled paths at their exact positions in millimetres, so the file and the memory
used do not depend on the board's size or a resolution. The board lies on a *sheet*: the
board, a quiet margin round it (``margin_mm``) and a band below it with the board's definition
(every parameter, so a print can always be matched to its definition later) and a ruler bar
of 100 mm. On a chosen paper (``paper="A4"``, ``"A3"``, ``"letter"``, ...; :data:`PAPERS`) the
sheet is printed on one page when it fits the paper's printable area, else cut into tiles:

- each page holds one tile of the sheet, inside a frame of crop marks (its corners), with a
  band of *registration marks* (black discs with a white cross) in the page margin: one on
  every cut line, top and bottom (vertical cuts) or left and right (horizontal cuts);
- neighbouring tiles overlap by ``overlap_mm``; the cut line runs down the middle of the
  overlap. To assemble: cut each tile along its left and top cut lines (through the
  registration marks' centres, continued by the crop marks), lay it on its neighbours so
  that the half discs complete the discs on the sheet below, and tape;
- every page carries its place (row and column, "tile 2-3 of 5 x 6"), the board's
  definition and a 100 mm ruler bar: print at 100 % ("actual size", no fit-to-page) and
  measure the bar;
- the first page is a map of the tiles over the sheet.

PNG output (:func:`board_image`) stays a raster at a given printer resolution (pixels per
inch), for viewing or for printers that take images. Inverted (white-on-black) boards are
drawn inverted, margin included, so the board is surrounded by the dark quiet zone that
inverted detection needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.boards import CharucoBoard, Chessboard, get_dictionary
from calibration.pdf import Drawing, PdfDocument
from kinematics.files import atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["PAPERS", "BoardPrint", "board_image", "board_print", "save_board", "tag_sheet", "tag_pages",
           "save_tag_sheet"]

MM_PER_INCH = 25.4

#: Paper sizes, millimetres (width, height) in portrait.
PAPERS = {"A5": (148.0, 210.0), "A4": (210.0, 297.0), "A3": (297.0, 420.0), "A2": (420.0, 594.0),
          "A1": (594.0, 841.0), "A0": (841.0, 1189.0), "letter": (215.9, 279.4),
          "legal": (215.9, 355.6), "tabloid": (279.4, 431.8)}
#: Layout of a printed page, millimetres: the edge most printers cannot print, the band of
#: registration marks outside the tile, the label band under it, the diameter of a
#: registration mark, and the ruler bar's length.
PAGE = {"edge": 6.0, "marks": 10.0, "label": 14.0, "mark_diameter": 5.0, "ruler": 100.0}
_SHEET_BAND = 22.0  # mm under the board: two lines of text and the ruler


def _px(length_m: float, dpi: float) -> float:
    return length_m * 1000.0 / MM_PER_INCH * dpi


def _pattern(board, dpi: float) -> np.ndarray:
    """The board pattern alone (uint8, black 0 / white 255, not inverted) at `dpi`."""
    nx, ny = board.squares
    w = int(round(_px(nx * board.square_length, dpi)))
    h = int(round(_px(ny * board.square_length, dpi)))
    if isinstance(board, CharucoBoard):
        img = board.cv_board.generateImage((w, h), marginSize=0, borderBits=1)
        return np.asarray(img, dtype=np.uint8)
    # chessboard: square edges at the nearest pixel to their exact positions
    xs = np.round(_px(board.square_length, dpi) * np.arange(nx + 1)).astype(int)
    ys = np.round(_px(board.square_length, dpi) * np.arange(ny + 1)).astype(int)
    col = np.searchsorted(xs, np.arange(w) + 0.5) - 1
    row = np.searchsorted(ys, np.arange(h) + 0.5) - 1
    black = (row[:, None] + col[None, :]) % 2 == 0  # the top-left square is black
    return np.where(black, 0, 255).astype(np.uint8)


def board_image(board, dpi: float = 300, margin_mm: float = 15.0) -> np.ndarray:
    """The board drawn at its physical size, with its definition printed in the margin.

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    dpi : float
        Printer pixels per inch. The board spans ``squares * square_length`` metres, i.e.
        ``squares * square_length / 0.0254 * dpi`` pixels (rounded to whole pixels).
    margin_mm : float
        White (black for inverted boards) margin around the board, millimetres; the text
        goes in the bottom margin, which is at least 12 mm.

    Returns
    -------
    ndarray of shape (H, W), uint8
    """
    if not isinstance(board, CharucoBoard | Chessboard):
        raise MarkerlabError(f"Expected a CharucoBoard or Chessboard, got {type(board).__name__}.")
    if not (np.isfinite(dpi) and 30 <= dpi <= 2400):
        raise MarkerlabError(f"Expected `dpi` between 30 and 2400 pixels per inch, got {dpi}.")
    if not (np.isfinite(margin_mm) and margin_mm >= 5):
        raise MarkerlabError(f"Expected `margin_mm` >= 5 (a quiet zone around the board), got {margin_mm}.")
    pattern = _pattern(board, dpi)
    m = int(round(margin_mm / MM_PER_INCH * dpi))
    bottom = max(m, int(round(12 / MM_PER_INCH * dpi)))
    h, w = pattern.shape
    page = np.full((h + m + bottom, w + 2 * m), 255, np.uint8)
    page[m:m + h, m:m + w] = pattern
    lines = [board.describe(),
             f"print at 100% (actual size), {dpi:g} dpi; check: one square = "
             f"{board.square_length * 1000:g} mm; board {w / dpi * MM_PER_INCH:.1f} x "
             f"{h / dpi * MM_PER_INCH:.1f} mm"]
    _write_lines(page, lines, x0=m, y0=m + h, height=bottom, width=w)
    if getattr(board, "inverted", False):
        page = 255 - page
    return page


def _write_lines(page: np.ndarray, lines: list[str], *, x0: int, y0: int, height: int, width: int):
    """Write text lines into the band ``[y0, y0 + height)`` of `page`, fitted to `width`."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    line_h = height / (len(lines) + 1)
    (tw, th), _ = cv2.getTextSize(max(lines, key=len), font, 1.0, 1)
    scale = min(0.55 * line_h / th, 0.98 * width / tw)
    thickness = max(1, int(round(scale * 1.5)))
    for i, line in enumerate(lines):
        y = int(y0 + (i + 1) * line_h)
        cv2.putText(page, line, (x0, y), font, scale, 0, thickness, cv2.LINE_AA)


def save_board(board, path, dpi: float = 300, margin_mm: float = 15.0, *, paper=None,
               overlap_mm: float = 10.0) -> Path:
    """Write a board as vector PDF (:func:`board_print`) or as a PNG raster (:func:`board_image`).

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    path : str or Path
        ``.pdf`` (vector) or ``.png`` (raster, resolution recorded). Written atomically.
    dpi : float
        PNG only: printer pixels per inch.
    margin_mm : float
        Quiet margin round the board, millimetres.
    paper : str or (float, float), optional
        PDF only: a name of :data:`PAPERS` or (width, height) mm; the sheet on one page if it
        fits, else tiles (module notes). None: one page exactly the sheet's size (for a
        plotter or a print shop).
    overlap_mm : float
        Overlap of neighbouring tiles, millimetres.

    Returns
    -------
    Path
    """
    path = Path(path)
    if path.suffix.lower() == ".pdf":
        return board_print(board, path, paper=paper, margin_mm=margin_mm, overlap_mm=overlap_mm).path
    if paper is not None:
        raise MarkerlabError(f"Pages of a paper size are PDF only; got {path.name!r}. Likely fix: "
                             "write a .pdf, or omit the paper for one PNG image of the whole board.")
    return _save_page(board_image(board, dpi=dpi, margin_mm=margin_mm), path, dpi)


# ---------------------------------------------------------------------------- vector boards


def _ink_rects(board) -> list[tuple[float, float, float, float]]:
    """The board's black areas as rectangles (x, y, w, h), millimetres from its top-left
    corner (x right, y down, as OpenCV draws it): the black squares and, for ChArUco boards,
    each marker's black cells merged along rows."""
    nx, ny = board.squares
    sq = board.square_length * 1000.0
    rects = []
    if isinstance(board, CharucoBoard):
        corners = np.asarray(board.marker_object_points)[:, :, :2] * 1000.0  # (M, 4, 2) mm
        with_marker = {(int(np.floor(c[:, 0].mean() / sq)), int(np.floor(c[:, 1].mean() / sq)))
                       for c in corners}
        black = [(i, j) for j in range(ny) for i in range(nx) if (i, j) not in with_marker]
        d = board.cv_dictionary
        cells = d.markerSize + 2
        for marker_id, c in zip(np.asarray(board.cv_board.getIds()).ravel(), corners):
            bits = cv2.aruco.generateImageMarker(d, int(marker_id), cells) < 128  # (cells, cells)
            x0, y0 = c[0]
            size = (c[1, 0] - c[0, 0]) / cells
            for r in range(cells):
                row = np.concatenate([[False], bits[r], [False]])
                starts = np.flatnonzero(~row[:-1] & row[1:])
                stops = np.flatnonzero(row[:-1] & ~row[1:])
                rects += [(x0 + a * size, y0 + r * size, (b - a) * size, size) for a, b in zip(starts, stops)]
    else:
        black = [(i, j) for j in range(ny) for i in range(nx) if (i + j) % 2 == 0]  # top-left black
    rects += [(i * sq, j * sq, sq, sq) for i, j in black]
    return rects


def _ruler(drawing: Drawing, x: float, y: float, length: float) -> None:
    """A ruler bar `length` mm long from (x, y) (its top-left corner): 10 mm blocks, black and
    white alternately inside a black frame, with a label."""
    height = 3.0
    drawing.grey(0.0)
    drawing.rects((x + k, y, min(10.0, length - k), height) for k in np.arange(0.0, length, 20.0))
    drawing.lines([(x, y, x + length, y), (x, y + height, x + length, y + height),
                   (x, y - 1.0, x, y + height + 1.0), (x + length, y - 1.0, x + length, y + height + 1.0)],
                  width=0.1)
    drawing.text(x + length + 2.0, y + height, f"{length:g} mm: measure to check the print's scale", 2.8)


def _sheet(board, margin_mm: float) -> tuple[Drawing, float, float]:
    """The sheet (board, margin, definition band with the ruler) as a drawing; its size, mm."""
    nx, ny = board.squares
    w_board, h_board = nx * board.square_length * 1000.0, ny * board.square_length * 1000.0
    width, height = w_board + 2 * margin_mm, h_board + margin_mm + max(margin_mm, _SHEET_BAND)
    inverted = bool(getattr(board, "inverted", False))
    d = Drawing()
    d.grey(0.0 if inverted else 1.0).rects([(0.0, 0.0, width, height)])
    d.grey(1.0 if inverted else 0.0)
    d.rects((margin_mm + x, margin_mm + y, w, h) for x, y, w, h in _ink_rects(board))
    y = margin_mm + h_board
    d.text(margin_mm, y + 5.0, board.describe(), 3.2)
    d.text(margin_mm, y + 9.5, f"print at 100 % (actual size); one square = {board.square_length * 1000:g} mm; "
                               f"board {w_board:.1f} x {h_board:.1f} mm", 2.8)
    if not inverted:
        _ruler(d, margin_mm, y + 13.0, next((n for n in (PAGE["ruler"], 50.0, 20.0) if n <= w_board / 2), 10.0))
    return d, width, height


@dataclass(frozen=True)
class BoardPrint:
    """What :func:`board_print` wrote.

    Attributes
    ----------
    path : Path
        The PDF.
    paper : (float, float)
        Page size, millimetres (width, height, as printed: landscape when wider); the sheet's
        size for a single exact-size page.
    grid : (int, int)
        Tiles (rows, columns); (1, 1) for a single page.
    sheet : (float, float)
        The sheet's size (board, margins, definition band), millimetres.
    tiles : tuple of (row, column, x, y, width, height)
        Each tile's part of the sheet, millimetres from the sheet's top-left corner.
    pages : int
        Pages in the file (the tiles and, when tiled, the map first).
    """

    path: Path
    paper: tuple[float, float]
    grid: tuple[int, int]
    sheet: tuple[float, float]
    tiles: tuple
    pages: int

    def describe(self) -> str:
        rows, cols = self.grid
        w, h = self.paper
        if rows * cols == 1:
            return f"one page of {w:g} x {h:g} mm"
        return (f"{self.pages} pages of {w:g} x {h:g} mm: a map, then {rows} rows x {cols} columns "
                f"of tiles")


def _paper_size(paper) -> tuple[float, float]:
    if isinstance(paper, str):
        key = {k.lower(): k for k in PAPERS}.get(paper.strip().lower())
        if key is None:
            raise MarkerlabError(f"Unknown paper {paper!r}; expected one of {', '.join(PAPERS)} or "
                                 "(width, height) in mm.")
        return PAPERS[key]
    try:
        w, h = (float(v) for v in paper)
    except (TypeError, ValueError):
        raise MarkerlabError(f"Expected a paper name or (width, height) in mm, got {paper!r}.") from None
    if not (50 <= w <= 5000 and 50 <= h <= 5000):
        raise MarkerlabError(f"Expected a paper of 50 to 5000 mm each way, got {w:g} x {h:g} mm.")
    return w, h


def _plan(sheet_w, sheet_h, paper, overlap) -> tuple[tuple[float, float], tuple[float, float], int, int]:
    """Page size (oriented) and tile size of the orientation needing fewer pages; (rows, cols)."""
    frame = 2 * (PAGE["edge"] + PAGE["marks"])
    best = None
    for w, h in (paper, paper[::-1]):
        tile_w, tile_h = w - frame, h - frame - PAGE["label"]
        if tile_w <= overlap + 20 or tile_h <= overlap + 20:
            continue
        if sheet_w <= tile_w and sheet_h <= tile_h:
            cols = rows = 1
        else:
            cols = max(1, int(np.ceil((sheet_w - overlap) / (tile_w - overlap))))
            rows = max(1, int(np.ceil((sheet_h - overlap) / (tile_h - overlap))))
        if best is None or rows * cols < best[2] * best[3]:
            best = ((w, h), (tile_w, tile_h), rows, cols)
    if best is None:
        raise MarkerlabError(f"A page of {paper[0]:g} x {paper[1]:g} mm leaves no room for a tile "
                             f"with {overlap:g} mm overlap. Likely fix: a larger paper.")
    return best


def _registration_mark(d: Drawing, x: float, y: float) -> None:
    r = PAGE["mark_diameter"] / 2
    d.grey(0.0).circle(x, y, r)
    d.grey(1.0).lines([(x - r, y, x + r, y), (x, y - r, x, y + r)], width=0.35)
    d.grey(0.0)


def board_print(board, path, *, paper=None, margin_mm: float = 15.0, overlap_mm: float = 10.0) -> BoardPrint:
    """Write a board as a vector PDF: one page, or tiles of a paper size (module notes).

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    path : str or Path
        The ``.pdf`` written (atomically).
    paper : str or (float, float), optional
        A name of :data:`PAPERS` or (width, height) mm. None: one page exactly the sheet's
        size.
    margin_mm : float
        Quiet margin round the board (white; black for inverted boards), millimetres, >= 5.
    overlap_mm : float
        Overlap of neighbouring tiles, millimetres (5 to 50).

    Returns
    -------
    BoardPrint
    """
    if not isinstance(board, CharucoBoard | Chessboard):
        raise MarkerlabError(f"Expected a CharucoBoard or Chessboard, got {type(board).__name__}.")
    if not (np.isfinite(margin_mm) and margin_mm >= 5):
        raise MarkerlabError(f"Expected `margin_mm` >= 5 (a quiet zone around the board), got {margin_mm}.")
    if not (np.isfinite(overlap_mm) and 5 <= overlap_mm <= 50):
        raise MarkerlabError(f"Expected `overlap_mm` between 5 and 50 mm, got {overlap_mm}.")
    path = Path(path)
    if path.suffix.lower() != ".pdf":
        raise MarkerlabError(f"Expected a .pdf output path, got {path.name!r}.")
    drawing, sheet_w, sheet_h = _sheet(board, margin_mm)
    doc = PdfDocument()
    if paper is None:
        doc.add_page(sheet_w, sheet_h, drawing)
        doc.save(path)
        return BoardPrint(path, (sheet_w, sheet_h), (1, 1), (sheet_w, sheet_h),
                          ((0, 0, 0.0, 0.0, sheet_w, sheet_h),), 1)
    (page_w, page_h), (tile_w, tile_h), rows, cols = _plan(sheet_w, sheet_h, _paper_size(paper), overlap_mm)
    doc.add_form("Sheet", sheet_w, sheet_h, drawing)
    inset = PAGE["edge"] + PAGE["marks"]
    if rows * cols == 1:  # fits: centred in the page's tile area, ruler and label below
        x0, y0 = (page_w - sheet_w) / 2, inset + (tile_h - sheet_h) / 2
        d = Drawing().form("Sheet", x0, y0)
        _page_label(d, board, page_w, page_h, "one page")
        doc.add_page(page_w, page_h, d)
        doc.save(path)
        return BoardPrint(path, (page_w, page_h), (1, 1), (sheet_w, sheet_h),
                          ((0, 0, 0.0, 0.0, sheet_w, sheet_h),), 1)
    step_x, step_y = tile_w - overlap_mm, tile_h - overlap_mm
    tiles = tuple((r, c, c * step_x, r * step_y, tile_w, tile_h) for r in range(rows) for c in range(cols))
    doc.add_page(page_w, page_h, _tile_map(board, margin_mm, page_w, page_h, sheet_w, sheet_h, tiles, rows, cols))
    cut = overlap_mm / 2
    for r, c, sx, sy, _, _ in tiles:
        d = Drawing().form("Sheet", inset - sx, inset - sy, clip=(inset, inset, tile_w, tile_h))
        d.grey(0.0)
        left, top, right, bottom = inset, inset, inset + tile_w, inset + tile_h
        # crop marks: the tile's corners, in the mark band
        arm = 4.0
        d.lines([seg for x, y, sx_, sy_ in ((left, top, -1, -1), (right, top, 1, -1), (left, bottom, -1, 1),
                                              (right, bottom, 1, 1))
                 for seg in ((x + sx_ * 1.0, y, x + sx_ * (1.0 + arm), y), (x, y + sy_ * 1.0, x, y + sy_ * (1.0 + arm)))],
                width=0.2)
        band_top, band_bottom = top - PAGE["marks"] / 2, bottom + PAGE["marks"] / 2
        band_left, band_right = left - PAGE["marks"] / 2, right + PAGE["marks"] / 2
        # registration marks on the cut lines: middle of each overlap, on both tiles sharing it
        if c > 0:
            for y in (band_top, band_bottom):
                _registration_mark(d, left + cut, y)
        if c < cols - 1:
            for y in (band_top, band_bottom):
                _registration_mark(d, right - cut, y)
        if r > 0:
            for x in (band_left, band_right):
                _registration_mark(d, x, top + cut)
        if r < rows - 1:
            for x in (band_left, band_right):
                _registration_mark(d, x, bottom - cut)
        _page_label(d, board, page_w, page_h,
                    f"tile {r + 1}-{c + 1} of {rows} x {cols} (row-column); cut along the marks' centres "
                    f"on the {_sides(r, c)} and lay it over its neighbours")
        doc.add_page(page_w, page_h, d)
    doc.save(path)
    return BoardPrint(path, (page_w, page_h), (rows, cols), (sheet_w, sheet_h), tiles, doc.n_pages)


def _sides(r: int, c: int) -> str:
    sides = [s for s, on in (("left", c > 0), ("top", r > 0)) if on]
    return " and ".join(sides) if sides else "(no side: the first tile stays whole)"


def _page_label(d: Drawing, board, page_w: float, page_h: float, where: str) -> None:
    """The label band at the bottom of a page: its place, the board, the ruler bar."""
    x = PAGE["edge"] + PAGE["marks"]
    y = page_h - PAGE["edge"] - PAGE["label"]
    d.grey(0.0)
    d.text(x, y + 3.5, where, 2.8)
    d.text(x, y + 7.5, board.describe() + "; print at 100 % (actual size, no fit-to-page)", 2.5)
    _ruler(d, x, y + 9.5, next((n for n in (PAGE["ruler"], 50.0, 20.0) if n <= page_w - 2 * x - 70.0), 10.0))


def _tile_map(board, margin, page_w, page_h, sheet_w, sheet_h, tiles, rows, cols) -> Drawing:
    """The first page: the sheet drawn small with the tiles' outlines and names."""
    inset = PAGE["edge"] + PAGE["marks"]
    avail_w, avail_h = page_w - 2 * inset, page_h - 2 * inset - PAGE["label"] - 20.0
    scale = min(avail_w / sheet_w, avail_h / sheet_h)
    d = Drawing()
    d.grey(0.0).text(inset, inset + 5.0, f"Page map: {rows} x {cols} tiles (rows x columns) of the board below",
                     4.0)
    d.text(inset, inset + 11.0, "Cut each tile along the registration marks on its left and top, lay it over "
                                "its neighbours so the half discs match, tape.", 2.8)
    top = inset + 18.0
    d.lines([(inset, top, inset + sheet_w * scale, top), (inset, top + sheet_h * scale,
             inset + sheet_w * scale, top + sheet_h * scale), (inset, top, inset, top + sheet_h * scale),
             (inset + sheet_w * scale, top, inset + sheet_w * scale, top + sheet_h * scale)], width=0.3)
    d.grey(0.6)
    d.rects((inset + (margin + x) * scale, top + (margin + y) * scale, w * scale, h * scale)
            for x, y, w, h in _ink_rects(board))
    d.grey(0.0)
    for r, c, x, y, w, h in tiles:
        x0, y0 = inset + x * scale, top + y * scale
        x1, y1 = inset + min(x + w, sheet_w) * scale, top + min(y + h, sheet_h) * scale
        d.lines([(x0, y0, x1, y0), (x0, y0, x0, y1)], width=0.25)
        d.text(x0 + 1.0, y0 + 4.0, f"{r + 1}-{c + 1}", 3.0)
    _page_label(d, board, page_w, page_h, "page map")
    return d


def _save_page(image: np.ndarray, path, dpi: float) -> Path:
    """A grey page as PNG (resolution recorded) or PDF (exact page size), written atomically."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("png", "pdf"):
        raise MarkerlabError(f"Expected a .png or .pdf output path, got {path.name!r}.")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = image.shape
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(image, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
    ax.set_axis_off()
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp: Path) -> None:
        if fmt == "png":
            import matplotlib.image

            matplotlib.image.imsave(tmp, image, cmap="gray", vmin=0, vmax=255, dpi=dpi, format="png")
        else:
            fig.savefig(tmp, format="pdf", dpi=dpi)

    return atomic_write(path, write)


def tag_sheet(dictionary: str, tags, *, dpi: float = 300, border_mm: float = 10.0,
              margin_mm: float = 10.0, columns: int = 4) -> np.ndarray:
    """A printable sheet of ArUco tags, each at its exact size with its label and id below it.

    Parameters
    ----------
    dictionary : str
        OpenCV dictionary name, e.g. ``"DICT_4X4_50"``.
    tags : sequence of (label, id, size_m)
        Each tag's label, id and black-square side (metres).
    dpi : float
        Printer resolution, pixels per inch.
    border_mm : float
        White quiet zone printed round each tag (the detector needs it).
    margin_mm : float
        Page margin.
    columns : int
        Tags per row.

    Returns
    -------
    ndarray of shape (H, W), uint8
    """
    tags = [(str(label), int(i), float(size)) for label, i, size in tags]
    if not tags:
        raise MarkerlabError("Expected at least one tag to print, got none.")
    d = get_dictionary(dictionary)
    for label, i, size in tags:
        if not 0 <= i < len(d.bytesList):
            raise MarkerlabError(f"Tag {label!r}: id {i} is not in {dictionary} (ids 0..{len(d.bytesList) - 1}).")
        if not 0.005 <= size <= 0.5:
            raise MarkerlabError(f"Tag {label!r}: expected a size in metres (0.005..0.5), got {size!r}.")
    border, margin = _px(border_mm / 1000, dpi), _px(margin_mm / 1000, dpi)
    cell = max(_px(size, dpi) for _, _, size in tags) + 2 * border
    text_h = int(round(0.25 * cell))
    cols = max(1, min(int(columns), len(tags)))
    rows = -(-len(tags) // cols)
    page = np.full((int(2 * margin + rows * (cell + text_h)), int(2 * margin + cols * cell)), 255, np.uint8)
    for k, (label, i, size) in enumerate(tags):
        side = int(round(_px(size, dpi)))
        img = cv2.aruco.generateImageMarker(d, i, side)
        r, c = divmod(k, cols)
        y0 = int(margin + r * (cell + text_h) + (cell - side) / 2)
        x0 = int(margin + c * cell + (cell - side) / 2)
        page[y0:y0 + side, x0:x0 + side] = img
        _write_lines(page, [f"{label}  id {i}  {1000 * size:g} mm"], x0=int(margin + c * cell + border),
                     y0=int(margin + r * (cell + text_h) + cell - border / 2), height=text_h,
                     width=int(cell - 2 * border))
    return page


def tag_pages(dictionary: str, tags, *, dpi: float = 300, page_mm=(210.0, 297.0), border_mm: float = 10.0,
              margin_mm: float = 10.0) -> list[np.ndarray]:
    """:func:`tag_sheet` split over pages of `page_mm` (width, height; A4 by default), as many
    tags per page as fit; every page has the full page size."""
    tags = list(tags)
    if not tags:
        raise MarkerlabError("Expected at least one tag to print, got none.")
    width, height = (_px(v / 1000, dpi) for v in page_mm)
    border, margin = _px(border_mm / 1000, dpi), _px(margin_mm / 1000, dpi)
    cell = max(_px(float(size), dpi) for _, _, size in tags) + 2 * border
    cols = int((width - 2 * margin) // cell)
    rows = int((height - 2 * margin) // (1.25 * cell))
    if cols < 1 or rows < 1:
        raise MarkerlabError(f"A tag of {max(float(t[2]) for t in tags) * 1000:g} mm with its quiet zone does not fit "
                             f"a page of {page_mm[0]:g} x {page_mm[1]:g} mm. Likely fix: a larger page or smaller tags.")
    pages = []
    for k in range(0, len(tags), cols * rows):
        sheet = tag_sheet(dictionary, tags[k:k + cols * rows], dpi=dpi, border_mm=border_mm,
                          margin_mm=margin_mm, columns=cols)
        page = np.full((int(round(height)), int(round(width))), 255, np.uint8)
        h, w = min(sheet.shape[0], page.shape[0]), min(sheet.shape[1], page.shape[1])
        page[:h, :w] = sheet[:h, :w]
        pages.append(page)
    return pages


def save_tag_sheet(dictionary: str, tags, path, *, dpi: float = 300, page_mm=(210.0, 297.0)) -> list[Path]:
    """Write :func:`tag_pages` (atomically): one PDF of several pages, or one PNG per page
    (``name.png``, or ``name-1.png``, ``name-2.png`` ... for several). Print at 100 % and
    measure a tag."""
    path = Path(path)
    pages = tag_pages(dictionary, tags, dpi=dpi, page_mm=page_mm)
    if path.suffix.lower() == ".pdf" and len(pages) > 1:
        from matplotlib.backends.backend_pdf import PdfPages
        from matplotlib.figure import Figure

        def write(tmp: Path) -> None:
            with PdfPages(tmp) as pdf:
                for page in pages:
                    h, w = page.shape
                    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
                    ax = fig.add_axes((0, 0, 1, 1))
                    ax.imshow(page, cmap="gray", vmin=0, vmax=255, interpolation="nearest", aspect="auto")
                    ax.set_axis_off()
                    pdf.savefig(fig, dpi=dpi)

        path.parent.mkdir(parents=True, exist_ok=True)
        return [atomic_write(path, write)]
    if len(pages) == 1:
        return [_save_page(pages[0], path, dpi)]
    return [_save_page(page, path.with_name(f"{path.stem}-{k + 1}{path.suffix}"), dpi)
            for k, page in enumerate(pages)]
