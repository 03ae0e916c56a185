"""Printable boards: exact physical size, detectable, labelled; the board commands."""

import argparse
import re

import cv2
import numpy as np
import pytest
from PIL import Image

from calibration.boards import CharucoBoard, Chessboard
from calibration.printing import board_image, save_board
from capture.app.cli_board import add_board_commands
from kinematics.validation import MarkerlabError
from synthetic_images.exact import board_view as view
from synthetic_images.exact import render_board as render

BOARD = CharucoBoard((5, 7), 0.04, 0.03, "DICT_4X4_50")


def _board_px(board, dpi):
    nx, ny = board.squares
    return round(nx * board.square_length / 0.0254 * dpi), round(ny * board.square_length / 0.0254 * dpi)


@pytest.mark.parametrize("board", [BOARD, Chessboard((9, 6), 0.025), BOARD.replace(inverted=True)])
def test_board_image_size_and_detectable(board):
    dpi, margin = 150, 10.0
    page = board_image(board, dpi=dpi, margin_mm=margin)
    w, h = _board_px(board, dpi)
    m = round(margin / 25.4 * dpi)
    bottom = max(m, round(12 / 25.4 * dpi))
    assert page.shape == (h + m + bottom, w + 2 * m) and page.dtype == np.uint8
    det = board.detect(page)
    assert len(det) == len(board.object_points)
    # corner spacing in the print = square length at the printer's resolution
    nx = board.squares[0] - 1
    spacing = np.linalg.norm(det.image_points[nx - 1] - det.image_points[0]) / (nx - 1)
    # each printed edge sits on the nearest printer pixel: at most 0.5 px off at either end
    assert spacing == pytest.approx(board.square_length / 0.0254 * dpi, abs=1.0 / (nx - 1))


def test_margin_carries_the_definition():
    page = board_image(BOARD, dpi=200)
    w, h = _board_px(BOARD, 200)
    m = round(15 / 25.4 * 200)
    band = page[m + h + 2:, :]
    assert (band < 128).mean() > 0.005  # text is drawn there
    assert page[:m - 2, :].min() == 255  # top margin stays blank
    assert "DICT_4X4_50" in BOARD.describe() and "40 mm" in BOARD.describe()
    inv = board_image(BOARD.replace(inverted=True), dpi=200)
    assert inv[:m - 2, :].max() == 0  # inverted prints have a dark quiet zone


def test_save_png_records_resolution(tmp_path):
    path = save_board(BOARD, tmp_path / "board.png", dpi=150)
    with Image.open(path) as im:
        # PNG stores whole pixels per metre: 5906 px/m = 150.012 dpi
        assert im.info["dpi"] == pytest.approx((150, 150), abs=0.02)
        assert im.size[::-1] == board_image(BOARD, dpi=150).shape


def test_save_pdf_exact_page_size(tmp_path):
    path = save_board(BOARD, tmp_path / "board.pdf", margin_mm=15.0)  # vector, one page: the sheet
    data = path.read_bytes()
    box = re.search(rb"/MediaBox\s*\[\s*([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s*\]", data)
    assert box is not None
    nx, ny = BOARD.squares
    # points (1/72 inch): the board and its 15 mm margins, 22 mm below for the text and ruler
    width_mm = nx * BOARD.square_length * 1000 + 30.0
    height_mm = ny * BOARD.square_length * 1000 + 15.0 + 22.0
    assert float(box.group(3)) == pytest.approx(width_mm / 25.4 * 72, abs=1e-3)
    assert float(box.group(4)) == pytest.approx(height_mm / 25.4 * 72, abs=1e-3)


def test_bad_arguments(tmp_path):
    with pytest.raises(MarkerlabError, match=r"\.png or \.pdf"):
        save_board(BOARD, tmp_path / "board.svg")
    with pytest.raises(MarkerlabError, match="dpi"):
        board_image(BOARD, dpi=5)
    with pytest.raises(MarkerlabError, match="margin"):
        board_image(BOARD, margin_mm=1)


def _parser():
    parser = argparse.ArgumentParser(prog="markerlab")
    add_board_commands(parser.add_subparsers(dest="command"))
    return parser


def _run(argv):
    args = _parser().parse_args(argv)
    return args.func(args)


def test_board_make_command(tmp_path, capsys):
    out = tmp_path / "b.png"
    code = _run(["board", "make", str(out), "--squares", "5", "4", "--square-mm", "30",
                 "--dictionary", "DICT_5X5_100", "--dpi", "100"])
    assert code == 0 and out.exists()
    assert "DICT_5X5_100" in capsys.readouterr().out
    page = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    board = CharucoBoard((5, 4), 0.03, 0.0225, "DICT_5X5_100")
    assert len(board.detect(page)) == 12


def test_board_check_command(tmp_path, capsys):
    printed = CharucoBoard((5, 4), 0.04, 0.03, "DICT_4X4_50", legacy=True)
    H, *_ = view(printed, px_per_square=45, tilt_deg=25, roll_deg=5, size=(480, 360))
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), render(printed, H, (480, 360), blur_sigma=0.5))
    common = ["--squares", "5", "4", "--square-mm", "40", "--marker-mm", "30"]
    assert _run(["board", "check", str(path), *common, "--legacy"]) == 0
    assert "fits the definition" in capsys.readouterr().out
    assert _run(["board", "check", str(path), *common]) == 1
    out = capsys.readouterr().out
    assert "legacy" in out and "does not fit" in out
    with pytest.raises(FileNotFoundError):
        _run(["board", "check", str(tmp_path / "missing.png"), *common])


def test_board_check_video(tmp_path, capsys):
    H, *_ = view(BOARD, px_per_square=40, tilt_deg=20, size=(480, 360))
    frame = cv2.cvtColor(render(BOARD, H, (480, 360), blur_sigma=0.5), cv2.COLOR_GRAY2BGR)
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (480, 360))
    for _ in range(6):
        writer.write(frame)
    writer.release()
    code = _run(["board", "check", str(path), "--squares", "5", "7", "--square-mm", "40",
                 "--marker-mm", "30", "--frames", "3"])
    assert code == 0
    assert capsys.readouterr().out.count("frame") >= 3


def test_invalid_board_options_raise_user_error():
    with pytest.raises(MarkerlabError, match="less than"):
        _run(["board", "make", "x.png", "--square-mm", "20", "--marker-mm", "30"])


def test_board_check_real_inverted_video(capsys):
    from tests.data import shared_data

    video = (shared_data("caliscope_multicam") / "post_optimization" / "calibration" / "extrinsic"
             / "cam_0.mp4")
    common = ["--squares", "4", "5", "--square-mm", "54", "--marker-mm", "40.5",
              "--dictionary", "DICT_4X4_1000", "--frames", "1"]
    assert _run(["board", "check", str(video), *common, "--inverted"]) == 0
    capsys.readouterr()
    assert _run(["board", "check", str(video), *common]) == 1  # the print is white-on-black
    out = capsys.readouterr().out
    assert "inverted (white-on-black) print" in out and "does not fit" in out


def test_tag_sheet_prints_each_tag_at_its_size_and_id(tmp_path):
    from calibration.printing import save_tag_sheet, tag_sheet
    from capture.detection import detect_aruco

    tags = [("RASI", 0, 0.07), ("RLFE", 7, 0.06), ("SAC1", 21, 0.07), ("RTOE", 30, 0.05), ("X", 3, 0.04)]
    page = tag_sheet("DICT_4X4_50", tags, dpi=200)
    det = detect_aruco(page, "DICT_4X4_50")
    assert sorted(det.ids.tolist()) == sorted(i for _, i, _ in tags)
    for tag_id, quad in zip(det.ids, det.corners):
        size = next(s for _, i, s in tags if i == tag_id)
        side = np.linalg.norm(np.roll(quad, -1, axis=0) - quad, axis=1)
        # black square side = size * dpi / 25.4 mm, to the pixel grid's rounding
        np.testing.assert_allclose(side, size * 1000 / 25.4 * 200, atol=1.0)
    paths = save_tag_sheet("DICT_4X4_50", tags, tmp_path / "tags.png", dpi=200)
    assert len(paths) == 2 and all(p.is_file() for p in paths)     # 4 tags of 70 mm to an A4 page
    with pytest.raises(MarkerlabError, match="id 60 is not in DICT_4X4_50"):
        tag_sheet("DICT_4X4_50", [("Y", 60, 0.05)])


def test_board_tags_command(tmp_path):
    from capture.app.cli import main

    out = tmp_path / "tags.pdf"
    assert main(["board", "tags", str(out), "--ids", "0", "1", "2", "--size-mm", "50"]) == 0
    assert out.is_file() and out.read_bytes()[:4] == b"%PDF"
    assert main(["board", "tags", str(tmp_path / "t.png")]) == 2


def test_tag_pages_fit_the_page_and_hold_every_tag(tmp_path):
    from calibration.printing import save_tag_sheet, tag_pages
    from capture.detection import detect_aruco

    tags = [(f"T{i}", i, 0.07 if i % 2 else 0.06) for i in range(11)]
    pages = tag_pages("DICT_4X4_50", tags, dpi=100)
    a4 = (round(210 / 25.4 * 100), round(297 / 25.4 * 100))
    assert len(pages) == 3 and all(p.shape == (a4[1], a4[0]) for p in pages)   # 2 x 2 tags per page
    found = sorted(i for p in pages for i in detect_aruco(p, "DICT_4X4_50").ids.tolist())
    assert found == list(range(11))
    paths = save_tag_sheet("DICT_4X4_50", tags, tmp_path / "t.png", dpi=100)
    assert [p.name for p in paths] == ["t-1.png", "t-2.png", "t-3.png"]
    (pdf,) = save_tag_sheet("DICT_4X4_50", tags, tmp_path / "t.pdf", dpi=100)
    assert pdf.read_bytes().count(b"/Type /Page\n") + pdf.read_bytes().count(b"/Type /Page ") >= 3
    with pytest.raises(MarkerlabError, match="does not fit a page"):
        tag_pages("DICT_4X4_50", [("big", 0, 0.3)], page_mm=(210, 297))
