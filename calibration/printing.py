"""Printable calibration boards and tag sheets.

``board_image`` draws a board at an exact physical size for a given printer resolution
(pixels per inch), with every parameter of its definition written in the margin, so a
print can always be matched to its definition later. ``save_board`` writes it as PNG (with
the resolution recorded) or PDF (exact page size); print at 100 % ("actual size") and
measure one square to check. Inverted (white-on-black) boards are drawn inverted, margin
included, so the board is surrounded by the dark quiet zone that inverted detection needs.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calibration.boards import CharucoBoard, Chessboard, get_dictionary
from kinematics.files import atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["board_image", "save_board", "tag_sheet", "tag_pages", "save_tag_sheet"]

MM_PER_INCH = 25.4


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


def save_board(board, path, dpi: float = 300, margin_mm: float = 15.0) -> Path:
    """Write :func:`board_image` as PNG (resolution recorded) or PDF (exact page size).

    Parameters
    ----------
    board : CharucoBoard or Chessboard
    path : str or Path
        ``.png`` or ``.pdf``. Written atomically.
    dpi, margin_mm
        As for :func:`board_image`.

    Returns
    -------
    Path
    """
    return _save_page(board_image(board, dpi=dpi, margin_mm=margin_mm), path, dpi)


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
