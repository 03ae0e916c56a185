"""Intrinsic calibration of one camera from views of a board (Zhang 2000).

``calibrate_camera`` streams frames (an iterable of images, a list of image files, an image
folder or a video file), keeps only the board detections, picks a well-spread subset of
views (positions over the image, distances, tilts) instead of thousands of near-duplicate
frames, calibrates with OpenCV (``cv2.calibrateCameraExtended``: 5 distortion coefficients
by default, 8 with the rational model; ``cv2.fisheye.calibrate`` for fisheye lenses),
rejects views whose reprojection error is an outlier (above median + k * 1.4826 * MAD),
recalibrates, and reports what it did (:class:`calibration.report.CameraCalibrationReport`).

Conventions (see docs/conventions.md): pixels ``(x, y)``, origin at the centre of the
top-left pixel; the returned :class:`calibration.camera.Camera` sits at the lab origin
(rotation and translation zero) until extrinsic calibration poses it.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.boards import BoardDetection, CharucoBoard, Chessboard
from calibration.camera import Camera
from calibration.report import CameraCalibrationReport, coverage_grid
from calibration.video_files import FFmpegOutput, video_problem
from kinematics.validation import MarkerlabError

__all__ = ["CalibrationError", "MIN_VIEW_CORNERS", "TooFewViewsError", "calibrate_camera", "calibrate_detections",
           "degenerate_view", "detect_views", "iter_frames", "select_views", "View"]

MODELS = ("pinhole", "rational", "fisheye")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: Warn when fewer views than this are used.
MIN_GOOD_VIEWS = 6
#: Fewest corners of a view for Zhang's method (a homography per view, then the intrinsics).
MIN_VIEW_CORNERS = 6
#: Warn when corners were seen in less than this fraction of the image cells.
MIN_COVERAGE = 0.5
#: Warn when no view tilts the board by more than this (degrees): the focal length is then
#: poorly separated from the distance (Zhang 2000, section 3.3).
MIN_MAX_TILT_DEG = 20.0


class CalibrationError(MarkerlabError):
    """A calibration could not be computed from the views given."""


class TooFewViewsError(CalibrationError):
    """Fewer than three usable views of the board."""


@dataclass(frozen=True, eq=False)
class View:
    """The board as seen in one frame: its detection and the frame's position in the stream."""

    frame: int
    detection: BoardDetection


# ---------------------------------------------------------------------------- frames
def iter_frames(source, *, every: int = 1) -> Iterator[np.ndarray]:
    """Yield frames one at a time from images, image files, a folder or a video.

    Parameters
    ----------
    source : iterable of ndarray or path, or str / Path
        Frames; or paths of image files; or a folder of images (sorted by name); or a
        video file (read with ``cv2.VideoCapture``).
    every : int
        Yield every `every`-th frame (the others are still counted by the caller through
        their index, see :func:`detect_views`).

    Yields
    ------
    ndarray of shape (H, W) or (H, W, 3)
    """
    if every < 1:
        raise MarkerlabError(f"Expected `every` >= 1, got {every}.")
    if isinstance(source, str | Path):
        path = Path(source)
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise MarkerlabError(f"No images ({', '.join(IMAGE_SUFFIXES)}) in folder {path}.")
            yield from iter_frames(files, every=every)
            return
        if not path.exists():
            raise FileNotFoundError(f"No such video or image: {path}")
        if path.suffix.lower() in IMAGE_SUFFIXES:
            yield _imread(path)
            return
        out = FFmpegOutput(str(path))  # FFmpeg's own lines go to the log, not the console
        with out:
            cap = cv2.VideoCapture(str(path))
            opened = cap.isOpened()
        if not opened:
            out.close()
            problem = video_problem(path)
            raise MarkerlabError(f"Could not open {path} as a video: "
                                 + (f"the file {problem}." if problem else "OpenCV cannot decode it. "
                                    "Convert it to MP4 (H.264) or pass a folder of images."))
        try:
            k = 0
            while True:
                with out:
                    if k % every == 0:
                        ok, frame = cap.read()
                    else:
                        ok = cap.grab()
                        frame = None
                if not ok:
                    break
                if frame is not None:
                    yield frame
                else:
                    yield None  # skipped frame: keeps the caller's frame count
                k += 1
        finally:
            cap.release()
            out.close()
        return
    for k, item in enumerate(source):
        if k % every:
            yield None
            continue
        yield _imread(Path(item)) if isinstance(item, str | Path) else item


def _imread(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MarkerlabError(f"Could not read image {path}.")
    return img


def detect_views(source, board, *, refine: str = "saddle", every: int = 1,
                 min_corners: int | None = None, progress: bool = False,
                 drop_degenerate: bool = True) -> tuple[list[View], tuple[int, int] | None, int]:
    """Detect the board in every frame of `source`, keeping only the detections.

    Returns
    -------
    views : list of View
        Frames with at least `min_corners` corners (default: 90 % of a chessboard's corners,
        6 of a ChArUco board, which ``calibrateCamera`` needs as non-collinear points), and,
        with `drop_degenerate`, not degenerate (:func:`degenerate_view`).
    size : (int, int) or None
        Image (width, height); None if there were no frames.
    n_frames : int
        Frames read (including skipped ones).
    """
    if not isinstance(board, CharucoBoard | Chessboard):
        raise MarkerlabError(f"Expected a CharucoBoard or Chessboard, got {type(board).__name__}.")
    if min_corners is None:
        # a chessboard is found whole; the saddle fit may drop a corner or two of it
        min_corners = int(0.9 * len(board.object_points)) if isinstance(board, Chessboard) else 6
    frames = iter_frames(source, every=every)
    if progress:
        from kinematics.progress import progress_bar
        frames = progress_bar(frames, desc="detecting board", unit="frame")
    views, size, n = [], None, 0
    for k, frame in enumerate(frames):
        n = k + 1
        if frame is None:
            continue
        frame = np.asarray(frame)
        this = (int(frame.shape[1]), int(frame.shape[0]))
        if size is None:
            size = this
        elif this != size:
            raise MarkerlabError(f"Expected every frame to be {size[0]} x {size[1]} px, frame {k} is "
                                 f"{this[0]} x {this[1]}. Calibrate each camera resolution separately.")
        det = board.detect(frame, refine=refine)
        if len(det) >= min_corners and (not drop_degenerate or degenerate_view(det, min_corners=0) is None):
            views.append(View(k, det))
    return views, size, n


def degenerate_view(det: BoardDetection, *, min_corners: int = MIN_VIEW_CORNERS) -> str | None:
    """Why one view cannot take part in a calibration, or None when it can.

    Zhang's method (Zhang 2000) starts from the homography between the board and each view,
    and OpenCV stops the whole calibration (``matH0.size() == Size(3, 3)``) when one view's
    homography cannot be computed. A view is degenerate when it has fewer than `min_corners`
    corners; when its corners lie on one line, on the board or in the image (a board seen
    edge-on, or a single row of corners at the image's edge); or when the homography from its
    board points to its image points cannot be computed or is singular.

    Parameters
    ----------
    det : BoardDetection
        The view's corners.
    min_corners : int
        Fewest corners.

    Returns
    -------
    str or None
        ``"too few corners"``, ``"corners on one line"`` or ``"no homography"``; None for a
        usable view.
    """
    if len(det) < max(min_corners, 4):
        return "too few corners" if len(det) < min_corners or len(det) < 4 else None
    for xy in (det.object_points[:, :2], det.image_points):
        c = xy - xy.mean(axis=0)
        sv = np.linalg.svd(c, compute_uv=False)
        if len(sv) < 2 or not sv[1] > 1e-3 * max(sv[0], 1e-12):
            return "corners on one line"
    H, _ = cv2.findHomography(det.object_points[:, :2].astype(np.float64),
                              det.image_points.astype(np.float64), 0)
    if H is None or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12 * np.abs(H).max() ** 3:
        return "no homography"
    return None


def _drop_degenerate(views: list[View], min_corners: int = MIN_VIEW_CORNERS):
    """(usable views, {reason: frames}) of `views`."""
    kept, dropped = [], {}
    for v in views:
        why = degenerate_view(v.detection, min_corners=min_corners)
        if why is None:
            kept.append(v)
        else:
            dropped.setdefault(why, []).append(v.frame)
    return kept, dropped


# ---------------------------------------------------------------------------- view choice
def _view_features(views: list[View], size: tuple[int, int]) -> np.ndarray:
    """Per-view features for spreading: board centre (x, y), log scale, and the board
    normal's x, y (tilt) from a pose with a guessed camera; each scaled to about [0, 1]."""
    w, h = size
    f = 0.9 * max(w, h)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    feats = np.empty((len(views), 5))
    for i, v in enumerate(views):  # one small solvePnP per view (not per frame of the video)
        d = v.detection
        c = d.image_points.mean(axis=0)
        spread = np.sqrt(np.prod(np.std(d.image_points, axis=0)) + 1e-9)
        ok, rvec, _t = cv2.solvePnP(d.object_points, d.image_points, K, None,
                                    flags=cv2.SOLVEPNP_IPPE if len(d) >= 4 else cv2.SOLVEPNP_ITERATIVE)
        n = cv2.Rodrigues(rvec)[0][:, 2] if ok else np.array([0.0, 0.0, 1.0])
        feats[i] = [c[0] / w, c[1] / h, 0.5 * math.log(spread / max(w, h) + 1e-9),
                    0.7 * n[0], 0.7 * n[1]]
    return feats


def select_views(views: list[View], size: tuple[int, int], max_views: int | None) -> list[int]:
    """Indices of a well-spread subset of `views` (greedy farthest-point sampling).

    Each view is described by where the board is in the image, how large it is and how it
    is tilted; the view with the most corners starts the set, then each step adds the
    view farthest (in that feature space, weighted by its share of the board's corners)
    from every view chosen so far. All views are kept when there are at most `max_views`.
    """
    n = len(views)
    if max_views is None or n <= max_views:
        return list(range(n))
    if max_views < 1:
        raise MarkerlabError(f"Expected `max_views` >= 1, got {max_views}.")
    feats = _view_features(views, size)
    n_corners = np.array([len(v.detection) for v in views], dtype=float)
    weight = n_corners / n_corners.max()
    chosen = [int(np.argmax(n_corners))]
    dist = np.linalg.norm(feats - feats[chosen[0]], axis=1)
    for _ in range(max_views - 1):
        score = dist * weight
        score[chosen] = -1.0
        k = int(np.argmax(score))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(feats - feats[k], axis=1))
    return sorted(chosen)


# ---------------------------------------------------------------------------- calibration
def _solve(views: list[View], size, model: str, flags: int):
    """One OpenCV calibration: (rms, K, dist, rvecs (V,3), tvecs (V,3), per-view rms,
    std of intrinsics (18,) or None)."""
    obj = [v.detection.object_points.astype(np.float32) for v in views]
    img = [v.detection.image_points.astype(np.float32) for v in views]
    try:
        if model == "fisheye":
            fflags = flags | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                [o.reshape(-1, 1, 3).astype(np.float64) for o in obj],
                [i.reshape(-1, 1, 2).astype(np.float64) for i in img], size, None, None,
                flags=fflags, criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10))
            rvecs = np.array(rvecs, float).reshape(-1, 3)
            tvecs = np.array(tvecs, float).reshape(-1, 3)
            per_view = np.empty(len(views))
            for i, (o, p) in enumerate(zip(obj, img)):
                proj, _ = cv2.fisheye.projectPoints(o.reshape(-1, 1, 3).astype(np.float64),
                                                    rvecs[i], tvecs[i], K, D)
                per_view[i] = np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=1)))
            return rms, K, np.asarray(D, float).ravel(), rvecs, tvecs, per_view, None
        cflags = flags | (cv2.CALIB_RATIONAL_MODEL if model == "rational" else 0)
        rms, K, dist, rvecs, tvecs, std_i, _std_e, per_view = cv2.calibrateCameraExtended(
            obj, img, size, None, None, flags=cflags)
    except cv2.error as exc:
        raise CalibrationError(
            f"OpenCV could not calibrate from {len(views)} views ({exc.err.strip()}). The likely "
            "cause is too few views or views that are all nearly parallel to the image; move "
            "and tilt the board more.") from None
    dist = np.asarray(dist, float).ravel()
    n_coef = 8 if model == "rational" else 5
    return (rms, K, dist[:n_coef], np.array(rvecs, float).reshape(-1, 3),
            np.array(tvecs, float).reshape(-1, 3), np.asarray(per_view, float).ravel(),
            np.asarray(std_i, float).ravel())


def calibrate_detections(views: list[View], size: tuple[int, int], *, model: str = "pinhole",
                         name: str = "camera", flags: int = 0, reject_outliers: bool = True,
                         outlier_k: float = 3.0, n_frames: int | None = None,
                         refine: str = "saddle") -> tuple[Camera, CameraCalibrationReport]:
    """Calibrate from detections already made (see :func:`calibrate_camera`).

    Degenerate views (:func:`degenerate_view`: too few corners, corners on one line, no
    homography) are dropped first, never fatal while three views remain; the report lists
    them (``views_degenerate``) and counts them in its warnings.
    """
    if model not in MODELS:
        raise MarkerlabError(f"Expected `model` to be one of {MODELS}, got {model!r}.")
    views, degenerate = _drop_degenerate(list(views))
    n_degenerate = sum(len(f) for f in degenerate.values())
    if len(views) < 3:
        said = (f" ({n_degenerate} more view(s) were degenerate: {_said(degenerate)})"
                if n_degenerate else "")
        raise TooFewViewsError(
            f"Expected the board in at least 3 frames (better 10 or more, tilted and spread "
            f"over the image), found it in {len(views)}{said}. Check the board definition with "
            "`markerlab board check`.")
    rms, K, dist, rvecs, tvecs, per_view, std = _solve(views, size, model, flags)
    rejected, rejected_err, threshold = [], np.zeros(0), float("nan")
    if reject_outliers and len(views) >= 6:
        med = float(np.median(per_view))
        mad = float(np.median(np.abs(per_view - med))) * 1.4826
        threshold = max(med + outlier_k * mad, 1.5 * med)
        bad = per_view > threshold
        if bad.any() and (~bad).sum() >= 3:
            rejected = [views[i].frame for i in np.flatnonzero(bad)]
            rejected_err = per_view[bad]
            views = [v for v, b in zip(views, bad) if not b]
            rms, K, dist, rvecs, tvecs, per_view, std = _solve(views, size, model, flags)
    model_cam = "fisheye" if model == "fisheye" else "pinhole"
    K = np.array(K, float)
    K[0, 1] = 0.0
    camera = Camera(name, size, K, dist, np.zeros(3), np.zeros(3), model=model_cam)

    R = np.stack([cv2.Rodrigues(r)[0] for r in rvecs])
    T = np.zeros((len(views), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = tvecs
    T[:, 3, 3] = 1.0
    tilt = np.degrees(np.arccos(np.clip(np.abs(R[:, 2, 2]), 0.0, 1.0)))
    corners = np.concatenate([v.detection.image_points for v in views])
    cover = coverage_grid(corners, size)
    if std is not None:
        matrix_std = std[:4]
        distortion_std = std[4:4 + len(dist)] if model != "rational" else std[[4, 5, 6, 7, 8, 9, 10, 11]]
    else:
        matrix_std, distortion_std = np.full(4, np.nan), np.full(len(dist), np.nan)

    notes = []
    if len(views) < MIN_GOOD_VIEWS:
        notes.append(f"only {len(views)} views: use at least {MIN_GOOD_VIEWS} (10 to 40 is typical)")
    frac = float(np.mean(cover > 0))
    if frac < MIN_COVERAGE:
        notes.append(f"corners cover only {100 * frac:.0f}% of the image; show the board near the "
                     "edges and corners of the image too, where lens distortion is largest")
    if tilt.max() < MIN_MAX_TILT_DEG:
        notes.append(f"the board is never tilted more than {tilt.max():.0f} deg; tilt it by "
                     "30-60 deg in some views, or the focal length is poorly determined")
    if rejected:
        notes.append(f"{len(rejected)} view(s) rejected as outliers: frames "
                     + ", ".join(map(str, rejected)))
    if n_degenerate:
        notes.append(f"{n_degenerate} degenerate view(s) left out: {_said(degenerate)}")
    report = CameraCalibrationReport(
        camera=name, model=model, image_size=size, rms_px=float(rms),
        views_used=tuple(v.frame for v in views), per_view_rms_px=per_view,
        views_rejected=tuple(rejected), rejected_rms_px=rejected_err,
        rejection_threshold_px=threshold,
        n_frames=int(n_frames if n_frames is not None else len(views) + len(rejected)),
        n_detected=len(views) + len(rejected), matrix_std=matrix_std,
        distortion_std=distortion_std, T_cam_board=T, tilt_deg=tilt, corners_px=corners,
        coverage=cover, warnings=tuple(notes), refine=refine,
        views_degenerate={why: tuple(f) for why, f in degenerate.items()})
    return camera, report


def _said(degenerate: dict) -> str:
    """``"2 with corners on one line (frames 4, 9), 1 with no homography (frame 12)"``."""
    return ", ".join(f"{len(f)} with {why} (frame{'s' if len(f) > 1 else ''} {', '.join(map(str, f))})"
                     for why, f in degenerate.items())


def calibrate_camera(images: Iterable | str | Path, board, *, model: str = "pinhole",
                     max_views: int | None = 40, name: str = "camera", refine: str = "saddle",
                     flags: int = 0, reject_outliers: bool = True, outlier_k: float = 3.0,
                     every: int = 1, min_corners: int | None = None, coverage_png=None,
                     progress: bool = False, warn: bool = True) -> tuple[Camera, CameraCalibrationReport]:
    """Calibrate one camera's intrinsics from frames showing a board.

    Parameters
    ----------
    images : iterable of ndarray or of paths, or str / Path
        Frames (grey or BGR), streamed: only detections are kept, never the frames. A path
        may name a video file or a folder of images.
    board : CharucoBoard or Chessboard
        The board shown.
    model : {"pinhole", "rational", "fisheye"}
        5 distortion coefficients (k1, k2, p1, p2, k3), 8 with the rational model
        (CALIB_RATIONAL_MODEL), or OpenCV's 4-coefficient fisheye model.
    max_views : int or None
        Use at most this many views, chosen to spread over image position, distance and
        tilt (:func:`select_views`); None uses every view.
    name : str
        Name of the returned camera.
    refine : {"saddle", "opencv", "none"}
        Corner refinement (see ``board.detect``); ``"opencv"`` with ``flags=0``,
        ``reject_outliers=False`` and ``max_views=None`` reproduces OpenCV's calibration test.
    flags : int
        Extra ``cv2.calibrateCamera`` (or ``cv2.fisheye``) flags.
    reject_outliers : bool
        Drop views whose RMS error exceeds median + `outlier_k` * 1.4826 * MAD (and 1.5 x
        the median), then recalibrate once.
    every : int
        Use every `every`-th frame only (for long videos).
    min_corners : int, optional
        Fewest corners for a view to count (default: 90 % of a chessboard's, 6 of ChArUco).
    coverage_png : str or Path, optional
        Also write the coverage map there.
    progress : bool
        Show a progress bar while detecting.
    warn : bool
        Issue the report's warnings with ``warnings.warn``.

    Returns
    -------
    camera : Camera
        Intrinsics and distortion; pose at the lab origin (rotation = translation = 0).
    report : CameraCalibrationReport

    Raises
    ------
    CalibrationError
        Fewer than 3 usable views, or OpenCV failed.
    """
    if model not in MODELS:
        raise MarkerlabError(f"Expected `model` to be one of {MODELS}, got {model!r}.")
    views, size, n = detect_views(images, board, refine=refine, every=every,
                                  min_corners=min_corners, progress=progress, drop_degenerate=False)
    if size is None:
        raise CalibrationError("No frames were given to calibrate from.")
    views, degenerate = _drop_degenerate(views, min_corners=0)
    keep = select_views(views, size, max_views)
    camera, report = calibrate_detections([views[i] for i in keep], size, model=model, name=name,
                                          flags=flags, reject_outliers=reject_outliers,
                                          outlier_k=outlier_k, n_frames=n, refine=refine)
    if degenerate:
        n_degenerate = sum(len(f) for f in degenerate.values())
        report = dataclasses.replace(report, views_degenerate={w: tuple(f) for w, f in degenerate.items()},
                                     warnings=report.warnings + (
                                         f"{n_degenerate} degenerate view(s) left out: {_said(degenerate)}",))
    report = dataclasses.replace(report, n_detected=len(views))
    if coverage_png is not None:
        report.save_coverage_map(coverage_png)
    if warn:
        for note in report.warnings:
            warnings.warn(f"camera {name!r}: {note}", stacklevel=2)
    return camera, report

