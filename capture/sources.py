"""Frame sources: one camera's video file or image folder, and synchronised multi-camera sets.

Frames are streamed one at a time (iterators), so memory stays bounded by a
few frames whatever the recording's length: a 10-minute 4-camera 1080p trial
is never held in memory. Frame ``i`` of a :class:`MultiCameraSource` is frame
``i + offset[c]`` of each camera ``c`` (offsets >= 0 skip a camera's leading
frames, e.g. after a late start). Image folders are sorted naturally
(``frame_2`` before ``frame_10``), so camera order and frame order never
depend on zero padding.

Images are returned as OpenCV reads them: uint8 BGR ``(H, W, 3)`` (grey files
are converted to BGR) with pixel ``(row, col)``; coordinates elsewhere in
markerlab use x = column, y = row, origin at the centre of the top-left pixel.
"""

from __future__ import annotations

import hashlib
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kinematics.validation import MarkerlabError

__all__ = [
    "FrameSourceError",
    "FrameSource",
    "VideoSource",
    "ImageFolderSource",
    "MultiCameraSource",
    "open_source",
    "natural_sort_key",
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv", ".webm")


class FrameSourceError(MarkerlabError):
    """A frame source cannot be opened or read (missing file, bad frame, length mismatch)."""


def natural_sort_key(name: str):
    """Sort key treating digit runs as numbers: ``frame_2`` < ``frame_10``, ``cam_2`` < ``cam_10``."""
    return [(0, int(tok), "") if tok.isdigit() else (1, 0, tok.lower())
            for tok in re.split(r"(\d+)", str(name)) if tok]


class FrameSource:
    """One camera's frames. Subclasses: :class:`VideoSource`, :class:`ImageFolderSource`.

    Attributes
    ----------
    path : Path
    camera : str
        Camera name used in messages.
    """

    path: Path
    camera: str

    def __len__(self) -> int:                          # pragma: no cover - abstract
        raise NotImplementedError

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Frames ``start .. stop-1`` (uint8 BGR), one at a time."""
        raise NotImplementedError                      # pragma: no cover - abstract

    def __iter__(self) -> Iterator[np.ndarray]:
        return self.frames()

    def read(self, index: int) -> np.ndarray:
        """One frame (uint8 BGR)."""
        return next(iter(self.frames(index, index + 1)))

    def _range(self, start, stop):
        n = len(self)
        stop = n if stop is None else stop
        if not (0 <= start <= stop <= n):
            raise FrameSourceError(
                f"Camera {self.camera!r}: frames {start}..{stop} requested from {self.path}, "
                f"which has {n} frames (valid 0..{n}).")
        return start, stop

    def fingerprint(self) -> dict:
        """What identifies the recording on disk: path, size and modification time of its files."""
        raise NotImplementedError                      # pragma: no cover - abstract


def _camera_name(path: Path, camera: str | None) -> str:
    return camera if camera else path.stem


class VideoSource(FrameSource):
    """A video file read with OpenCV (``cv2.VideoCapture``).

    Parameters
    ----------
    path : str or Path
    camera : str, optional
        Name for messages (default: the file stem).
    n_frames : int, optional
        Frame count if known; default: the container's frame count. Videos whose
        container count is wrong are found out when a frame cannot be read.
    count_frames : bool
        Count the frames by reading through the file (slow, exact) instead of
        trusting the container (some variable-frame-rate files report a wrong count).
    """

    def __init__(self, path, camera: str | None = None, n_frames: int | None = None,
                 count_frames: bool = False):
        self.path = Path(path)
        self.camera = _camera_name(self.path, camera)
        if not self.path.is_file():
            raise FrameSourceError(f"Camera {self.camera!r}: video file {self.path} does not exist. "
                                   "Check the session's trial folder and camera names.")
        cap = self._open()
        try:
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.fps = float(cap.get(cv2.CAP_PROP_FPS)) or float("nan")
            self.size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        finally:
            cap.release()
        if n_frames is None and count_frames:
            cap = self._open()
            try:
                count = 0
                while cap.grab():
                    count += 1
            finally:
                cap.release()
        self._n = int(n_frames) if n_frames is not None else count
        if self._n <= 0:
            raise FrameSourceError(f"Camera {self.camera!r}: video file {self.path} reports no frames; "
                                   "it may be empty or in a format OpenCV cannot read.")

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise FrameSourceError(f"Camera {self.camera!r}: cannot open video file {self.path} "
                                   "(unsupported codec or not a video). Convert it to H.264 MP4, or "
                                   "export an image folder.")
        return cap

    def __len__(self) -> int:
        return self._n

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        start, stop = self._range(start, stop)
        cap = self._open()
        try:
            if start > 0:
                cap.set(cv2.CAP_PROP_POS_FRAMES, start)
                if int(cap.get(cv2.CAP_PROP_POS_FRAMES)) != start:   # no exact seek: decode forward
                    cap.release()
                    cap = self._open()
                    for i in range(start):
                        if not cap.grab():
                            raise self._bad_frame(i)
            for i in range(start, stop):
                ok, frame = cap.read()
                if not ok or frame is None:
                    raise self._bad_frame(i)
                yield frame
        finally:
            cap.release()

    def _bad_frame(self, i: int) -> FrameSourceError:
        return FrameSourceError(f"Camera {self.camera!r}: could not read frame {i} of {self._n} from video "
                                f"file {self.path}; the file may be truncated or its frame count wrong. "
                                "Re-export the video, or pass n_frames to use only the readable part.")

    def fingerprint(self) -> dict:
        st = self.path.stat()
        return {"kind": "video", "path": str(self.path.resolve()), "size": st.st_size,
                "mtime_ns": st.st_mtime_ns, "n_frames": self._n}


class ImageFolderSource(FrameSource):
    """A folder of image files, one frame each, in natural order (``frame_2`` before ``frame_10``).

    Parameters
    ----------
    path : str or Path
        Folder holding the images (files with :data:`IMAGE_SUFFIXES`).
    camera : str, optional
        Name for messages (default: the folder name).
    """

    def __init__(self, path, camera: str | None = None):
        self.path = Path(path)
        self.camera = camera if camera else self.path.name
        if not self.path.is_dir():
            raise FrameSourceError(f"Camera {self.camera!r}: image folder {self.path} does not exist.")
        files = [p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
        if not files:
            raise FrameSourceError(f"Camera {self.camera!r}: image folder {self.path} holds no images "
                                   f"(looked for {', '.join(IMAGE_SUFFIXES)}).")
        self.files = sorted(files, key=lambda p: natural_sort_key(p.name))
        first = self._load(0)
        self.size = (first.shape[1], first.shape[0])
        self.fps = float("nan")

    def __len__(self) -> int:
        return len(self.files)

    def _load(self, i: int) -> np.ndarray:
        f = self.files[i]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise FrameSourceError(f"Camera {self.camera!r}: could not read frame {i} ({f.name}) in image "
                                   f"folder {self.path}; the file is missing, empty or not an image.")
        return img

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        start, stop = self._range(start, stop)
        for i in range(start, stop):
            img = self._load(i)
            if (img.shape[1], img.shape[0]) != self.size:
                raise FrameSourceError(
                    f"Camera {self.camera!r}: frame {i} ({self.files[i].name}) in {self.path} is "
                    f"{img.shape[1]}x{img.shape[0]}, the first frame is {self.size[0]}x{self.size[1]}; "
                    "all frames of a camera must have one size.")
            yield img

    def fingerprint(self) -> dict:
        stats = [f.stat() for f in self.files]
        return {"kind": "images", "path": str(self.path.resolve()), "n_frames": len(self.files),
                "size": int(sum(s.st_size for s in stats)),
                "mtime_ns": int(max(s.st_mtime_ns for s in stats)),
                "names_hash": _hash_names([f.name for f in self.files])}


def _hash_names(names: Sequence[str]) -> str:
    return hashlib.sha1("\n".join(names).encode()).hexdigest()[:16]


def open_source(path, camera: str | None = None) -> FrameSource:
    """A :class:`VideoSource` for a file, an :class:`ImageFolderSource` for a folder."""
    p = Path(path)
    if p.is_dir():
        return ImageFolderSource(p, camera)
    if p.is_file():
        return VideoSource(p, camera)
    name = camera or p.stem
    raise FrameSourceError(f"Camera {name!r}: {p} does not exist (expected a video file or an image folder).")


@dataclass(frozen=True)
class _Spec:
    name: str
    source: FrameSource
    offset: int


class MultiCameraSource:
    """Several cameras' frames, synchronised by frame index.

    Parameters
    ----------
    sources : mapping name -> FrameSource or path, or sequence of FrameSource
        Cameras in order (the order of the observations' camera axis).
    offsets : mapping name -> int, optional
        Leading frames to skip per camera, >= 0: synchronised frame ``i`` is
        camera ``c``'s frame ``i + offsets[c]``.
    on_mismatch : {"error", "truncate"}
        Cameras of different lengths (after offsets): raise (default), or use
        the common part and warn.
    """

    def __init__(self, sources, offsets: Mapping[str, int] | None = None, *, on_mismatch: str = "error"):
        if isinstance(sources, Mapping):
            items = [(str(k), v if isinstance(v, FrameSource) else open_source(v, str(k)))
                     for k, v in sources.items()]
        else:
            items = []
            for s in sources:
                if not isinstance(s, FrameSource):
                    raise FrameSourceError(f"Expected FrameSource objects or a mapping name -> path, "
                                           f"got {type(s).__name__}.")
                items.append((s.camera, s))
        if not items:
            raise FrameSourceError("Expected at least one camera, got none.")
        names = [n for n, _ in items]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise FrameSourceError(f"Camera names must be unique, got {dup} more than once.")
        offsets = dict(offsets or {})
        unknown = sorted(set(offsets) - set(names))
        if unknown:
            raise FrameSourceError(f"Frame offsets given for unknown cameras {unknown}; cameras are {names}.")
        specs = []
        for n, s in items:
            off = offsets.get(n, 0)
            if int(off) != off or off < 0:
                raise FrameSourceError(
                    f"Camera {n!r}: frame offset must be a whole number >= 0 (frames to skip), got {off}. "
                    "To delay a camera, give the other cameras positive offsets instead.")
            if off >= len(s):
                raise FrameSourceError(f"Camera {n!r}: offset {off} skips all {len(s)} frames of {s.path}.")
            specs.append(_Spec(n, s, int(off)))
        self._specs = specs
        lengths = {sp.name: len(sp.source) - sp.offset for sp in specs}
        if len(set(lengths.values())) > 1:
            desc = ", ".join(f"{n!r}: {lengths[n]} ({sp.source.path})" for n, sp in zip(lengths, specs))
            if on_mismatch == "error":
                raise FrameSourceError(
                    f"Cameras have different numbers of frames after offsets: {desc}. Trim the recordings, "
                    "set frame offsets, or pass on_mismatch='truncate' to use the common part.")
            if on_mismatch != "truncate":
                raise FrameSourceError(f"Expected on_mismatch 'error' or 'truncate', got {on_mismatch!r}.")
            warnings.warn(f"Cameras have different numbers of frames ({desc}); using the first "
                          f"{min(lengths.values())}.", stacklevel=2)
        self._n = min(lengths.values())

    @property
    def names(self) -> list[str]:
        return [sp.name for sp in self._specs]

    @property
    def offsets(self) -> dict[str, int]:
        return {sp.name: sp.offset for sp in self._specs}

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, name: str) -> FrameSource:
        for sp in self._specs:
            if sp.name == name:
                return sp.source
        raise KeyError(name)

    def camera_frames(self, name: str, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Synchronised frames ``start .. stop-1`` of one camera."""
        sp = next((s for s in self._specs if s.name == name), None)
        if sp is None:
            raise FrameSourceError(f"Unknown camera {name!r}; cameras are {self.names}.")
        stop = self._n if stop is None else stop
        if not (0 <= start <= stop <= self._n):
            raise FrameSourceError(f"Frames {start}..{stop} requested; the synchronised trial has {self._n}.")
        return sp.source.frames(start + sp.offset, stop + sp.offset)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[np.ndarray, ...]]:
        """Synchronised frame tuples (one image per camera, in camera order), one index at a time."""
        its = [self.camera_frames(n, start, stop) for n in self.names]
        try:
            yield from zip(*its, strict=True)
        finally:
            for it in its:
                it.close()

    def __iter__(self):
        return self.frames()
