"""Vector board PDFs and their tiles, rendered by a real PDF renderer (PDFium, the ``pypdfium2``
package of the test extra): the board drawn as paths matches OpenCV's own drawing of it; a
floor board cut into A4 tiles, each tile rendered, the tiles put back together by their
registration marks alone, is detected as one board with every corner where the board puts it.
"""

import tracemalloc

import numpy as np
import pytest

from calibration.boards import CharucoBoard, Chessboard
from calibration.printing import PAGE, PAPERS, board_print, save_board
from kinematics.validation import MarkerlabError

pdfium = pytest.importorskip("pypdfium2", reason="pypdfium2 (test extra) renders the PDFs")

FLOOR = CharucoBoard((10, 7), 0.12, 0.09, "DICT_5X5_100")  # the README's floor board: 1200 x 840 mm


def _render(path, px_per_mm):
    """Every page of the PDF as a grey image at `px_per_mm` (uint8, 0 black).

    PDFium fits the page to a bitmap of ceil(size x scale) pixels: a page of 297 mm is 841.8898 pt
    in the file, 594.00003 px at 2 px/mm, and would be stretched onto 595 px. A scale smaller by
    one part in a million gives the exact 594."""
    doc = pdfium.PdfDocument(str(path))
    try:
        scale = px_per_mm * 25.4 / 72.0 * (1.0 - 1e-6)
        images = [page.render(scale=scale, grayscale=True).to_numpy() for page in doc]
        return [(a if a.ndim == 2 else a[..., 0]).copy() for a in images]
    finally:
        doc.close()


def _page_size_mm(path):
    doc = pdfium.PdfDocument(str(path))
    try:
        return [tuple(v * 25.4 / 72.0 for v in page.get_size()) for page in doc]
    finally:
        doc.close()


@pytest.mark.parametrize("board", [
    CharucoBoard((5, 7), 0.03, 0.022, "DICT_4X4_50"),
    CharucoBoard((6, 5), 0.03, 0.02, "DICT_5X5_100", legacy=True),
])
def test_vector_board_matches_opencvs_drawing(tmp_path, board):
    px_per_mm, margin = 8.0, 15.0
    result = board_print(board, tmp_path / "b.pdf", margin_mm=margin)  # one page, the sheet's size
    assert result.pages == 1
    (page,) = _render(result.path, px_per_mm)
    nx, ny = board.squares
    w, h = (round(n * board.square_length * 1000 * px_per_mm) for n in (nx, ny))
    x0 = y0 = round(margin * px_per_mm)
    ours = page[y0:y0 + h, x0:x0 + w] < 128
    theirs = np.asarray(board.cv_board.generateImage((w, h), marginSize=0, borderBits=1)) < 128
    # the same squares and marker cells; pixels on an edge may round either way
    assert np.mean(ours != theirs) < 0.01


def test_chessboard_top_left_square_is_black(tmp_path):
    board = Chessboard((6, 4), 0.03)
    (page,) = _render(board_print(board, tmp_path / "c.pdf").path, 4.0)
    s, m = 30 * 4, 15 * 4  # square and margin, px
    assert page[m + s // 2, m + s // 2] < 50 and page[m + s // 2, m + s + s // 2] > 200


def test_vector_pdf_is_small_and_has_no_image(tmp_path):
    tracemalloc.start()
    try:
        result = board_print(FLOOR, tmp_path / "floor.pdf", paper="A4")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    data = result.path.read_bytes()
    assert b"/Image" not in data and b"/Form" in data  # paths, drawn once, used by every tile
    assert len(data) < 500_000 and peak < 20e6  # bytes (the 300-dpi raster needed 4.9 GB)


def test_single_page_only_when_the_sheet_fits(tmp_path):
    small = CharucoBoard((5, 7), 0.025, 0.018, "DICT_4X4_50")  # 125 x 175 mm: fits A4
    result = board_print(small, tmp_path / "small.pdf", paper="A4")
    assert result.pages == 1 and result.grid == (1, 1)
    np.testing.assert_allclose(_page_size_mm(result.path)[0], PAPERS["A4"], atol=0.01)  # mm
    tiled = board_print(FLOOR, tmp_path / "floor.pdf", paper="A4")
    rows, cols = tiled.grid
    assert rows * cols > 1 and tiled.pages == rows * cols + 1  # the tiles and the map
    assert all(np.allclose(size, (297.0, 210.0), atol=0.01) for size in _page_size_mm(tiled.path))
    exact = board_print(FLOOR, tmp_path / "exact.pdf")  # no paper: one page, the sheet's size
    np.testing.assert_allclose(_page_size_mm(exact.path)[0], exact.sheet, atol=0.01)
    assert exact.sheet[0] == pytest.approx(1230.0)


def test_bad_paper_and_png_tiles(tmp_path):
    with pytest.raises(MarkerlabError, match="Unknown paper 'A7'"):
        board_print(FLOOR, tmp_path / "f.pdf", paper="A7")
    with pytest.raises(MarkerlabError, match="PDF only"):
        save_board(FLOOR, tmp_path / "f.png", paper="A4")


def _marks(page, px_per_mm):
    """Registration marks (discs of 5 mm) on a rendered page: their centres (K, 2), px."""
    import cv2

    ink = (page < 128).astype(np.uint8)
    ink = cv2.morphologyEx(ink, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # the disc's white cross
    n, _, stats, _ = cv2.connectedComponentsWithStats(ink)
    d = 5.0 * px_per_mm
    keep = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if abs(w - d) <= 2 and abs(h - d) <= 2 and 0.55 <= area / (w * h) <= 0.9:
            # centre: the ink-weighted mean (anti-aliased edges weigh by their coverage)
            ys, xs = np.mgrid[y - 2:y + h + 2, x - 2:x + w + 2]
            ink_weight = 255.0 - page[y - 2:y + h + 2, x - 2:x + w + 2]
            keep.append([np.sum(xs * ink_weight) / ink_weight.sum(), np.sum(ys * ink_weight) / ink_weight.sum()])
    return np.array(keep).reshape(-1, 2)


def _seam(a_marks, b_marks, page_shape, vertical, px_per_mm):
    """Offset of page b from page a (b's origin in a's pixels) from the marks of their shared
    cut: right (vertical cut) or bottom edge of a, left or top edge of b. The marks lie outside
    the tile: above or below it (vertical cuts), left or right of it (horizontal cuts)."""
    h, w = page_shape
    inset = (PAGE["edge"] + PAGE["marks"]) * px_per_mm
    bottom = h - inset - PAGE["label"] * px_per_mm

    def above_below(m):
        return m[1] < inset or m[1] > bottom

    def beside(m):
        return (m[0] < inset or m[0] > w - inset) and inset < m[1] < bottom

    if vertical:  # on a's right half and b's left half
        on_a = [m for m in a_marks if m[0] > w / 2 and above_below(m)]
        on_b = [m for m in b_marks if m[0] < w / 2 and above_below(m)]
        key = 1
    else:  # on a's lower half and b's upper half
        on_a = [m for m in a_marks if m[1] > h / 2 and beside(m)]
        on_b = [m for m in b_marks if m[1] < h / 2 and beside(m)]
        key = 0
    assert len(on_a) == len(on_b) == 2, (len(on_a), len(on_b))
    on_a, on_b = (sorted(m, key=lambda p: p[key]) for m in (on_a, on_b))
    offsets = np.array(on_a) - np.array(on_b)
    assert np.ptp(offsets, axis=0).max() < 0.5  # both marks of the cut agree (px)
    return offsets.mean(axis=0), np.array(on_b).mean(axis=0)


@pytest.mark.slow
def test_a4_tiles_reassembled_from_their_marks_detect_as_one_board(tmp_path):
    px_per_mm = 2.0
    result = board_print(FLOOR, tmp_path / "floor.pdf", paper="A4")
    rows, cols = result.grid
    pages = _render(result.path, px_per_mm)[1:]  # the map first
    tiles = {(r, c): pages[r * cols + c] for r in range(rows) for c in range(cols)}
    marks = {key: _marks(page, px_per_mm) for key, page in tiles.items()}
    shape = pages[0].shape
    origin = {(0, 0): np.zeros(2)}
    cut = {}  # each tile's left (x) and top (y) cut on its own page, px
    for r in range(rows):
        for c in range(cols):
            if c > 0:
                offset, at = _seam(marks[r, c - 1], marks[r, c], shape, True, px_per_mm)
                placed = origin[r, c - 1] + offset
                cut.setdefault((r, c), [0.0, 0.0])[0] = at[0]
                if (r, c) in origin:  # reached from above too: the two paths agree
                    np.testing.assert_allclose(placed, origin[r, c], atol=0.75)
                origin.setdefault((r, c), placed)
            if r + 1 < rows:
                offset, at = _seam(marks[r, c], marks[r + 1, c], shape, False, px_per_mm)
                origin[r + 1, c] = origin[r, c] + offset
                cut.setdefault((r + 1, c), [0.0, 0.0])[1] = at[1]
    corners = np.array([origin[k] for k in origin])
    top_left = corners.min(axis=0)
    size = (corners.max(axis=0) - top_left + [shape[1], shape[0]]).astype(int) + 2
    canvas = np.full((size[1], size[0]), 255, np.uint8)
    for (r, c), page in tiles.items():  # row by row, each tile cut at its left and top marks
        cx, cy = (int(round(v)) for v in cut.get((r, c), [0.0, 0.0]))
        x, y = (int(round(v)) for v in origin[r, c] - top_left)
        part = page[cy:, cx:]
        canvas[y + cy:y + cy + part.shape[0], x + cx:x + cx + part.shape[1]] = part

    found = FLOOR.detect(canvas)
    n_corners = len(FLOOR.object_points)
    assert len(found) == n_corners  # all 54 inner corners: one board
    np.testing.assert_array_equal(found.ids, np.arange(n_corners))
    # the corners where one flat board puts them: a similarity (scale, turn, shift) fits all
    import cv2

    obj = found.object_points[:, :2] * 1000.0  # mm
    M, _ = cv2.estimateAffinePartial2D(obj, found.image_points)
    fitted = obj @ M[:, :2].T + M[:, 2]
    rms = np.sqrt(np.mean(np.sum((fitted - found.image_points) ** 2, axis=1)))
    assert rms < 0.5, rms  # px (0.25 mm)
    scale = np.hypot(*M[:, 0])
    assert scale == pytest.approx(px_per_mm, rel=2e-3)  # the printed size: 120 mm squares


def test_each_page_has_a_100_mm_ruler(tmp_path):
    px_per_mm = 10.0
    result = board_print(FLOOR, tmp_path / "floor.pdf", paper="A4")
    page = _render(result.path, px_per_mm)[3]
    h = page.shape[0]
    band = page[int(h - 12 * px_per_mm):]  # the label band at the foot of the page
    # the ruler's black 10 mm blocks: 0-10, 20-30, ... 80-90 mm
    rows = np.flatnonzero((band < 128).sum(axis=1) > 40 * px_per_mm)
    assert rows.size
    line = band[rows[rows.size // 2]] < 128
    edges = np.flatnonzero(np.diff(line.astype(int)))
    starts, stops = edges[0::2] + 1, edges[1::2] + 1
    blocks = [(a, b) for a, b in zip(starts, stops) if b - a > 5 * px_per_mm]
    assert len(blocks) == 5
    np.testing.assert_allclose([b - a for a, b in blocks], 10 * px_per_mm, atol=1.5)  # 10 mm each
    assert blocks[-1][1] - blocks[0][0] == pytest.approx(90 * px_per_mm, abs=1.5)


def test_board_make_tiles_on_a4_by_default(tmp_path, capsys):
    from capture.app.cli import main

    out = tmp_path / "floor.pdf"
    assert main(["board", "make", str(out), "--squares", "10", "7", "--square-mm", "120", "--marker-mm", "90",
                 "--dictionary", "DICT_5X5_100"]) == 0
    said = capsys.readouterr().out
    assert "31 pages of 297 x 210 mm: a map, then 6 rows x 5 columns of tiles" in said
    assert "100 mm ruler" in said
    assert len(_page_size_mm(out)) == 31
