"""Video files as OpenCV reads them: FFmpeg's own output kept off the console, and why a file
cannot be read.

FFmpeg, behind ``cv2.VideoCapture``, writes its own lines (``[mov,mp4,m4a,3gp,3g2,mj2 @ 0x...]
moov atom not found``) straight to the process's standard error, above whatever markerlab then
says. :class:`FFmpegOutput` sends file descriptor 2 to a temporary file while a video is opened
or read, and what FFmpeg wrote to the ``markerlab.ffmpeg`` logger (level INFO; the command line
keeps it out of the console and in ``markerlab.log``). :func:`video_problem` reads a file's
bytes to say why it cannot be opened.

The ISO base media file format (MP4, MOV) is a sequence of boxes, each a 32-bit big-endian size
and a four-letter type (ISO/IEC 14496-12, section 4.2); the 'moov' box holds the index of the
frames in 'mdat', and recorders write it when the recording ends.
"""

from __future__ import annotations

import logging
import os
import struct
import sys
import tempfile
import threading
from pathlib import Path

__all__ = ["FFmpegOutput", "video_problem"]

_ffmpeg_log = logging.getLogger("markerlab.ffmpeg")
_fd2_lock = threading.RLock()


class FFmpegOutput:
    """File descriptor 2 redirected to a temporary file while OpenCV's FFmpeg backend runs.

    ``with out:`` redirects (re-entrant, one thread at a time); :meth:`close` logs what was
    written, one record per line, to the ``markerlab.ffmpeg`` logger and keeps it in
    :attr:`text`. Where fd 2 cannot be duplicated (closed), nothing is redirected.
    """

    def __init__(self, where: str):
        self.where = where
        self.text = ""
        self._tmp = None
        self._saved: list[int] = []

    def __enter__(self):
        _fd2_lock.acquire()
        try:
            if self._tmp is None:
                self._tmp = tempfile.TemporaryFile()
            try:
                sys.stderr.flush()
            except (AttributeError, OSError, ValueError):
                pass
            self._saved.append(os.dup(2))
            os.dup2(self._tmp.fileno(), 2)
        except OSError:
            self._saved.append(-1)
        return self

    def __exit__(self, *exc):
        saved = self._saved.pop()
        try:
            if saved >= 0:
                os.dup2(saved, 2)
                os.close(saved)
        finally:
            _fd2_lock.release()
        return False

    def read(self) -> str:
        """What FFmpeg wrote so far (all of it since this object was made)."""
        if self._tmp is None:
            return self.text
        self._tmp.seek(0)
        self.text = self._tmp.read().decode("utf-8", errors="replace")
        self._tmp.seek(0, os.SEEK_END)
        return self.text

    def close(self) -> str:
        """Log what FFmpeg wrote, release the temporary file, and return the text."""
        text = self.read()
        if self._tmp is not None:
            self._tmp.close()
            self._tmp = None
        for line in text.splitlines():
            if line.strip():
                _ffmpeg_log.info("FFmpeg (%s): %s", self.where, line.strip())
        return text


# ISO base media (MP4 / MOV) files: the suffixes whose boxes video_problem reads
_ISO_SUFFIXES = (".mp4", ".mov", ".m4v", ".3gp")
_ISO_TOP_BOXES = {b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"uuid", b"meta",
                  b"moof", b"mfra", b"pdin", b"styp", b"sidx", b"udta", b"pnot", b"prfl"}


def _iso_boxes(path: Path) -> tuple[list[tuple[str, int, int]], int, str | None]:
    """The top-level boxes of an ISO base media file: ([(type, offset, size)], file size,
    problem), where problem names a box that runs past the end of the file or a size that
    cannot be a box (None when the boxes tile the file)."""
    total = path.stat().st_size
    boxes, offset = [], 0
    with open(path, "rb") as f:
        while offset < total:
            f.seek(offset)
            head = f.read(16)
            if len(head) < 8:
                return boxes, total, f"it ends {len(head)} byte(s) into a box header at byte {offset}"
            size, kind = struct.unpack(">I4s", head[:8])
            name = kind.decode("latin-1")
            if size == 1:
                if len(head) < 16:
                    return boxes, total, f"it ends inside the header of its {name!r} box"
                size = struct.unpack(">Q", head[8:16])[0]
            elif size == 0:  # the box runs to the end of the file (a recording's last mdat)
                size = total - offset
            if size < 8:
                return boxes, total, f"its {name!r} box at byte {offset} has an impossible size ({size})"
            boxes.append((name, offset, size))
            if offset + size > total:
                return boxes, total, (f"it ends {total - offset:,} bytes into its {name!r} box, which "
                                      f"declares {size:,} bytes")
            offset += size
    return boxes, total, None


def video_problem(path) -> str | None:
    """Why a video file cannot be read, if its bytes show it; None when they do not.

    Parameters
    ----------
    path : str or Path
        A video file.

    Returns
    -------
    str or None
        A phrase completing "the file ..." -- empty; an MP4 (or MOV) that ends inside a box
        or has no 'moov' box (the frame index that recorders write when the recording ends):
        an unfinished recording or an incomplete copy; a file whose first bytes are not an
        MP4 box although its suffix says MP4 -- or None (the bytes look whole: the cause is
        elsewhere, e.g. a codec OpenCV lacks).
    """
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError:
        return None
    if size == 0:
        return "is empty (0 bytes): a recording that never started or a copy that failed"
    if p.suffix.lower() not in _ISO_SUFFIXES:
        return None
    try:
        boxes, total, broken = _iso_boxes(p)
    except OSError:
        return None
    if not boxes or boxes[0][0].encode("latin-1") not in _ISO_TOP_BOXES:
        return (f"is not an MP4 file: its first bytes are not an MP4 box (found "
                f"{boxes[0][0]!r} where 'ftyp' belongs)" if boxes else "is not an MP4 file")
    kinds = [b[0] for b in boxes]
    incomplete = ("an unfinished recording (the camera stopped, or its card or disk filled) or an "
                  "incomplete copy")
    if broken is not None:
        return (f"is incomplete: {broken} ({total:,} bytes in all)"
                + ("" if "moov" in kinds else ", and it has no 'moov' box (the index of its frames)")
                + f". Likely cause: {incomplete}")
    if "moov" not in kinds and "moof" not in kinds:
        return (f"is incomplete: it has no 'moov' box (the index of its frames; boxes found: "
                f"{', '.join(kinds)}). Likely cause: {incomplete}")
    return None
