"""The ``markerlab board make / check / tags`` commands: printable boards and tag sheets, and
a check that a photo of a printed board fits its definition.

Thin argparse handlers over :mod:`calibration.printing` (drawing) and
:func:`calibration.boards.diagnose_board` (the check).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from calibration.boards import DICTIONARY_NAMES, CharucoBoard, Chessboard, diagnose_board
from calibration.printing import PAPERS, board_print, save_board, save_tag_sheet
from kinematics.validation import MarkerlabError

__all__ = ["add_board_commands", "board_from_args"]


def _add_board_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--type", choices=("charuco", "chessboard"), default="charuco",
                   help="board type (default charuco)")
    p.add_argument("--squares", type=int, nargs=2, metavar=("NX", "NY"), default=(5, 7),
                   help="ChArUco: squares along x and y (default 5 7)")
    p.add_argument("--inner-corners", type=int, nargs=2, metavar=("NX", "NY"), default=(9, 6),
                   help="chessboard: inner corners along x and y (default 9 6)")
    p.add_argument("--square-mm", type=float, default=40.0, help="square side, mm (default 40)")
    p.add_argument("--marker-mm", type=float, default=None,
                   help="ChArUco marker side, mm (default 0.75 x square)")
    p.add_argument("--dictionary", default="DICT_4X4_50",
                   help=f"ArUco dictionary (default DICT_4X4_50; one of {', '.join(DICTIONARY_NAMES)})")
    p.add_argument("--inverted", action="store_true", help="white-on-black print")
    p.add_argument("--legacy", action="store_true", help="pattern of boards made before OpenCV 4.6")


def board_from_args(args: argparse.Namespace):
    """The board described by the options of :func:`add_board_commands` (lengths in mm)."""
    if args.type == "chessboard":
        return Chessboard(tuple(args.inner_corners), args.square_mm / 1000.0)
    marker_mm = 0.75 * args.square_mm if args.marker_mm is None else args.marker_mm
    return CharucoBoard(tuple(args.squares), args.square_mm / 1000.0, marker_mm / 1000.0,
                        args.dictionary, inverted=args.inverted, legacy=args.legacy)


def _cmd_make(args: argparse.Namespace) -> int:
    board = board_from_args(args)
    square = f"one square = {board.square_length * 1000:g} mm"
    if Path(args.output).suffix.lower() != ".pdf":
        path = save_board(board, args.output, dpi=args.dpi, margin_mm=args.margin_mm)
        print(f"wrote {path}: {board.describe()}, one image at {args.dpi:g} dpi. Print at 100% and measure "
              f"a square ({square}); for pages of a paper size, write a .pdf.")
        return 0
    paper = None if args.paper == "exact" else args.paper
    result = board_print(board, args.output, paper=paper, margin_mm=args.margin_mm, overlap_mm=args.overlap_mm)
    how = "" if result.pages == 1 else " Cut and tape the tiles as the first page shows."
    print(f"wrote {result.path}: {board.describe()}, vector, {result.describe()}.{how} Print at 100% (actual "
          f"size, no fit-to-page) and measure the 100 mm ruler bar; {square}.")
    return 0


def _cmd_tags(args: argparse.Namespace) -> int:
    if args.session is not None:
        from capture.app.session import load_session

        session = load_session(args.session)
        sizes = session.document.get("markers", {}).get("tag_sizes", {})
        default = session.document.get("markers", {}).get("tag_size")
        if default is None and args.size_mm is None:
            raise MarkerlabError(f"{session.path}: [markers] gives no tag_size. Likely fix: give --size-mm.")
        size = args.size_mm / 1000 if args.size_mm is not None else default
        tags = [(lab, i, sizes.get(lab, size)) for lab, i in session.marker_set.items()]
        dictionary = session.dictionary
    else:
        if not args.ids:
            raise MarkerlabError("Expected --session SESSION or --ids ID [ID ...] (with --dictionary and --size-mm).")
        size = (args.size_mm or 60.0) / 1000
        tags = [(f"tag {i}", i, size) for i in args.ids]
        dictionary = args.dictionary
    paths = save_tag_sheet(dictionary, tags, args.output, dpi=args.dpi, page_mm=tuple(args.page_mm))
    print(f"wrote {', '.join(map(str, paths))}: {len(tags)} tags of {dictionary} at {args.dpi:g} dpi on "
          f"{args.page_mm[0]:g} x {args.page_mm[1]:g} mm pages. Print at 100% and measure a tag.")
    return 0


def _check_frames(path: Path, n: int):
    """(label, frame) pairs: the image itself, or up to `n` frames spread over a video.

    The suffix says which: an image (:data:`capture.sources.IMAGE_SUFFIXES`) or a video
    (:data:`capture.sources.VIDEO_SUFFIXES`), read through :mod:`capture.sources` (FFmpeg's
    own lines kept off the console, an incomplete file named); anything else is an error.
    """
    from capture.sources import IMAGE_SUFFIXES, VIDEO_SUFFIXES, FrameSourceError, VideoSource

    if path.is_dir():
        raise MarkerlabError(f"{path} is a folder. Likely fix: give one of its images.")
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise MarkerlabError(f"Could not read {path} as an image: it is empty, damaged, or not an "
                                 "image. Likely fix: export the photo again (PNG or JPEG).")
        return [(path.name, img)]
    if suffix not in VIDEO_SUFFIXES:
        raise MarkerlabError(f"Expected a photo ({', '.join(IMAGE_SUFFIXES)}) or a video "
                             f"({', '.join(VIDEO_SUFFIXES)}) of the board, got {path.name}. Likely fix: "
                             "give the photo or video file.")
    try:
        video = VideoSource(path)
        total = len(video)
        wanted = sorted(set(np.linspace(0, total - 1, min(n, total)).round().astype(int).tolist()))
        out = []
        frames = video.frames(0, wanted[-1] + 1)
        for k, frame in enumerate(frames):
            if k in wanted:
                out.append((f"{path.name} frame {k}", frame))
        return out
    except FrameSourceError as exc:
        raise MarkerlabError(str(exc)) from None


def _cmd_check(args: argparse.Namespace) -> int:
    board = board_from_args(args)
    path = Path(args.image)
    if not path.exists():
        raise FileNotFoundError(f"No such image or video: {path}")
    frames = _check_frames(path, args.frames)
    fits, suggestions = 0, {}
    for label, frame in frames:
        d = diagnose_board(frame, board)
        print(f"{label}: {d.message}")
        fits += d.fits
        if d.best is not None:
            suggestions[d.best] = suggestions.get(d.best, 0) + 1
    if fits:
        print(f"The board definition fits {fits} of {len(frames)} image(s).")
        return 0
    if suggestions:
        best = max(suggestions, key=suggestions.get)
        print(f"The board definition does not fit; the print matches: {best.describe()}.")
    else:
        print("The board was not found.")
    return 1


def add_board_commands(subparsers) -> argparse.ArgumentParser:
    """Register ``board make`` and ``board check`` on an argparse subparsers object.

    Each command's ``func(args)`` returns the exit code (0 fits / written, 1 the board does
    not fit the image); user errors raise :class:`MarkerlabError`.
    """
    board = subparsers.add_parser("board", help="make a printable calibration board or tag sheet, or check a "
                                  "photo of a board")
    sub = board.add_subparsers(dest="board_command", metavar="ACTION")
    make = sub.add_parser("make", help="write a printable board (vector PDF, on pages of a paper size; or a PNG) "
                                       "with its definition and a ruler bar")
    _add_board_options(make)
    make.add_argument("output", help="output file, .pdf (vector) or .png (raster)")
    make.add_argument("--paper", choices=[*PAPERS, "exact"], default="A4",
                      help="PDF: paper size; the board on one page if it fits, else cut into tiles with "
                           "overlap, crop and registration marks and a page map first (default A4); exact: "
                           "one page the board's size, for a plotter or print shop")
    make.add_argument("--overlap-mm", type=float, default=10.0, help="PDF tiles: overlap, mm (default 10)")
    make.add_argument("--dpi", type=float, default=300.0, help="PNG: printer resolution (default 300)")
    make.add_argument("--margin-mm", type=float, default=15.0, help="margin round the board, mm (default 15)")
    make.set_defaults(func=_cmd_make)
    check = sub.add_parser("check", help="check that a photo or video of a printed board fits its definition")
    check.add_argument("image", metavar="IMAGE_OR_VIDEO")
    _add_board_options(check)
    check.add_argument("--frames", type=int, default=5, help="video: frames to check (default 5)")
    check.set_defaults(func=_cmd_check)
    tags = sub.add_parser("tags", help="write a printable sheet of marker tags (a session's, or given ids)")
    tags.add_argument("output", help="output file, .png or .pdf")
    tags.add_argument("--session", default=None, help="print every tag of this session's marker set")
    tags.add_argument("--ids", type=int, nargs="+", default=None, help="tag ids to print (without --session)")
    tags.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    tags.add_argument("--size-mm", type=float, default=None,
                      help="black-square side, mm (default: the session's tag sizes, else 60)")
    tags.add_argument("--dpi", type=float, default=300.0, help="printer resolution (default 300)")
    tags.add_argument("--page-mm", type=float, nargs=2, metavar=("W", "H"), default=(210.0, 297.0),
                      help="page size, mm (default A4: 210 297)")
    tags.set_defaults(func=_cmd_tags)

    def _help(_args):
        board.print_help()
        return 2

    board.set_defaults(func=_help)
    return board

