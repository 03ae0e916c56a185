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

What can go wrong is said, never passed over: a video that cannot be opened is examined
(:func:`calibration.video_files.video_problem`: an empty file, an MP4 that ends inside a box
or has no 'moov' index, as an unfinished recording or an incomplete copy leaves it, a file
that is not a video); an image folder whose numbering has holes names the missing files
(:attr:`ImageFolderSource.missing`); cameras of different lengths name the counts and where
the frames are missing. What FFmpeg writes while a video is opened or read goes to the
``markerlab.ffmpeg`` logger, not to the console (:class:`calibration.video_files.FFmpegOutput`).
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

from calibration.video_files import FFmpegOutput, video_problem
from kinematics.validation import MarkerlabError

__all__ = [
    "FrameSourceError",
    "FrameSource",
    "VideoSource",
    "ImageFolderSource",
    "MultiCameraSource",
    "camera_model",
    "open_source",
    "natural_sort_key",
    "video_problem",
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
            out = FFmpegOutput(str(self.path))
            cap = self._open()
            try:
                count = 0
                while True:
                    with out:
                        if not cap.grab():
                            break
                    count += 1
            finally:
                cap.release()
                out.close()
        self._n = int(n_frames) if n_frames is not None else count
        if self._n <= 0:
            problem = video_problem(self.path)
            raise FrameSourceError(
                f"Camera {self.camera!r}: video file {self.path} "
                + (f"{problem}." if problem else "reports no frames; it may be empty or in a format "
                   "OpenCV cannot read.")
                + " Likely fix: copy or export the recording again (H.264 MP4), or export an image "
                  "folder.")

    def _open(self) -> cv2.VideoCapture:
        out = FFmpegOutput(str(self.path))
        try:
            with out:
                cap = cv2.VideoCapture(str(self.path))
                opened = cap.isOpened()
        finally:
            said = out.close()
        if not opened:
            cap.release()
            problem = video_problem(self.path)
            if problem is not None:
                raise FrameSourceError(f"Camera {self.camera!r}: cannot open video file {self.path}: the "
                                       f"file {problem}. Likely fix: copy the recording again from the "
                                       "camera, or re-export it (H.264 MP4) or as an image folder.")
            said = "; ".join(ln.split("] ", 1)[-1].strip() for ln in said.splitlines() if ln.strip())
            raise FrameSourceError(f"Camera {self.camera!r}: cannot open video file {self.path} "
                                   "(unsupported codec or not a video"
                                   + (f"; FFmpeg: {said}" if said else "") + "). Convert it to H.264 "
                                   "MP4, or export an image folder.")
        return cap

    def __len__(self) -> int:
        return self._n

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        start, stop = self._range(start, stop)
        cap = self._open()
        out = FFmpegOutput(str(self.path))
        try:
            if start > 0:
                with out:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, start)
                    exact = int(cap.get(cv2.CAP_PROP_POS_FRAMES)) == start
                if not exact:   # no exact seek: decode forward
                    cap.release()
                    cap = self._open()
                    for i in range(start):
                        with out:
                            ok = cap.grab()
                        if not ok:
                            raise self._bad_frame(i)
            for i in range(start, stop):
                with out:
                    ok, frame = cap.read()
                if not ok or frame is None:
                    raise self._bad_frame(i)
                yield frame
        finally:
            cap.release()
            out.close()

    def _bad_frame(self, i: int) -> FrameSourceError:
        problem = video_problem(self.path)
        if problem is not None:
            return FrameSourceError(f"Camera {self.camera!r}: could not read frame {i} of {self._n} from "
                                    f"video file {self.path}: the file {problem}. Likely fix: copy the "
                                    "recording again, or re-export it.")
        return FrameSourceError(f"Camera {self.camera!r}: could not read frame {i} of {self._n} from video "
                                f"file {self.path}: the file is damaged, or its container's frame count is "
                                "wrong. Likely fix: re-export the video (H.264 MP4), or export an image "
                                "folder.")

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

    @property
    def missing(self) -> list[str]:
        """Names of the files missing from the folder's numbering (``000010.png`` when the
        folder holds ``000009.png`` and ``000011.png``); empty when the files are not all
        numbered alike (one prefix, one suffix) or the numbers run without a hole."""
        return _numbering_holes([f.name for f in self.files])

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
        """Path, frame count, total size and latest modification time, and a hash of every
        file's name, size and modification time: a frame replaced by one of another size or
        time (an older copy kept with ``cp -p``, a re-export) changes it, as do two frames
        swapped."""
        stats = [f.stat() for f in self.files]
        return {"kind": "images", "path": str(self.path.resolve()), "n_frames": len(self.files),
                "size": int(sum(s.st_size for s in stats)),
                "mtime_ns": int(max(s.st_mtime_ns for s in stats)),
                "files_hash": _hash_names([f"{f.name}\t{s.st_size}\t{s.st_mtime_ns}"
                                           for f, s in zip(self.files, stats)])}


_NUMBERED = re.compile(r"^(.*?)(\d+)(\D*)$")


def _numbering_holes(names: Sequence[str], limit: int = 1000) -> list[str]:
    """The names missing from a run of numbered names (one prefix and suffix; the padding of
    the first name), counting in the run's own step (the commonest difference between
    consecutive numbers: 1, or 2 for every other frame exported); at most `limit` of them."""
    parts = [_NUMBERED.match(n) for n in names]
    if not parts or any(m is None for m in parts):
        return []
    stems = {(m.group(1), m.group(3).lower()) for m in parts}
    if len(stems) != 1:
        return []
    numbers = sorted(int(m.group(2)) for m in parts)
    if len(numbers) < 2:
        return []
    steps, counts = np.unique(np.diff(numbers), return_counts=True)
    step = int(steps[np.argmax(counts)])
    if step < 1:
        return []
    have = set(numbers)
    width = len(parts[0].group(2)) if len({len(m.group(2)) for m in parts}) == 1 else 0
    prefix, suffix = parts[0].group(1), parts[0].group(3)
    holes = []
    for k in range(numbers[0], numbers[-1] + 1, step):
        if k not in have:
            holes.append(f"{prefix}{k:0{width}d}{suffix}")
            if len(holes) >= limit:
                break
    return holes


def describe_shortfall(source: FrameSource, n_wanted: int) -> str:
    """Where `source` lacks frames to reach `n_wanted`: its missing numbered files, or (a video,
    or a folder without holes) the frame indices missing at the end."""
    n = len(source)
    holes = source.missing if isinstance(source, ImageFolderSource) else []
    if holes:
        shown = ", ".join(holes[:5]) + (f" and {len(holes) - 5} more" if len(holes) > 5 else "")
        return f"missing file{'s' if len(holes) > 1 else ''} {shown} (file index{'es' if len(holes) > 1 else ''} " \
               + ", ".join(str(_index_of(source, h)) for h in holes[:5]) + ")"
    if n < n_wanted:
        return (f"frame index {n} is missing" if n_wanted - n == 1
                else f"frame indices {n}..{n_wanted - 1} are missing") + " at the end"
    return f"{n - n_wanted} frame(s) more than {n_wanted}"


def _index_of(source: ImageFolderSource, name: str) -> int:
    """The position a missing file would have in the folder's sorted list of frames."""
    key = natural_sort_key(name)
    return sum(natural_sort_key(f.name) < key for f in source.files)


def _hash_names(names: Sequence[str]) -> str:
    return hashlib.sha1("\n".join(names).encode()).hexdigest()[:16]


def camera_model(cameras, name: str, error: type[Exception] = FrameSourceError):
    """The model of camera `name` in `cameras` (a CameraRig or a mapping name -> Camera); None
    without `cameras`; `error` naming the camera when `cameras` has no model of it."""
    if cameras is None:
        return None
    try:
        return cameras[name]
    except (KeyError, IndexError, TypeError):
        raise error(f"No camera model for camera {name!r} in `cameras`.") from None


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
        Cameras of different lengths (after offsets), or not of `n_frames`: raise (default),
        naming each camera's count and where its frames are missing (the numbered files
        missing from an image folder, the indices missing at the end); or use the frames
        every camera has and warn.
    n_frames : int, optional
        The number of synchronised frames expected (the session's ``frames``); None takes
        the cameras' common length.
    """

    def __init__(self, sources, offsets: Mapping[str, int] | None = None, *, on_mismatch: str = "error",
                 n_frames: int | None = None):
        if on_mismatch not in ("error", "truncate"):
            raise FrameSourceError(f"Expected on_mismatch 'error' or 'truncate', got {on_mismatch!r}.")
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
        common = min(lengths.values())
        wanted = max(lengths.values()) if n_frames is None else int(n_frames)
        if n_frames is not None and (int(n_frames) != n_frames or n_frames < 1):
            raise FrameSourceError(f"Expected n_frames, a whole number >= 1, got {n_frames}.")
        short = {n: v for n, v in lengths.items() if v != wanted}
        if short:
            desc = self._mismatch(lengths, wanted, n_frames)
            if on_mismatch == "error":
                raise FrameSourceError(f"{desc} Restore the missing frames, trim the recordings, set frame "
                                       "offsets, or pass on_mismatch='truncate' to use the frames every "
                                       "camera has.")
            warnings.warn(f"{desc} Using the first {min(common, wanted)} frames, which every camera has.",
                          stacklevel=2)
        self._n = min(common, wanted)

    def _mismatch(self, lengths: dict, wanted: int, n_frames: int | None) -> str:
        """The sentence saying which cameras lack (or have extra) frames, and where."""
        parts = []
        for sp in self._specs:
            n = lengths[sp.name]
            text = f"{sp.name!r}: {n} ({sp.source.path}"
            if n != wanted:
                text += "; " + describe_shortfall(sp.source, wanted + sp.offset)
            parts.append(text + ")")
        head = (f"Expected {n_frames} frames from every camera" if n_frames is not None
                else "Cameras have different numbers of frames after offsets")
        return f"{head}: {', '.join(parts)}."

    @property
    def sizes(self) -> dict[str, tuple[int, int]]:
        """Image (width, height) of each camera, pixels."""
        return {sp.name: tuple(sp.source.size) for sp in self._specs}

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
