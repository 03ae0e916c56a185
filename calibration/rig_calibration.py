"""Calibrate a camera rig from board footage, and set the lab frame from a floor board.

:func:`calibrate_rig` streams each camera's calibration frames, keeps only the board
detections, calibrates the intrinsics of cameras not given (``calibrate_detections``, Zhang
2000), then runs the pose graph and bundle adjustment of :mod:`calibration.bundle` (with
optional wand refinement), leaving out desynchronised views. The rig comes out in the first
camera's frame; :func:`set_lab_frame` re-expresses it in the lab frame of a board on the floor.

Unsynchronised cameras (``time_offsets``): after the detections and each camera's own
intrinsics, the cameras' time offsets are estimated from the board's motion
(:func:`calibration.synchronisation.estimate_time_offsets`) or taken as given, and every
camera's board tracks are resampled to the common instants
(:func:`calibration.interpolation.resample_observations`) before the adjustment. The floor
board's stills have no time axis: they are neither resampled nor judged by the
desynchronisation tests (``still_frames`` of :func:`calibration.bundle.bundle_adjust`).

Lab frame (docs/conventions.md): origin at the floor board's origin as OpenCV defines it (the
outer corner of its first square), X along the board's x, Z up out of the printed face,
Y = Z x X. OpenCV's board frame has its z axis *into* the printed face (x right, y down as
printed, z = x cross y points away from a viewer facing the print), so for a board lying face
up on the floor the lab frame is the board frame turned half a turn about x:
``T_board_lab = diag(1, -1, -1, 1)``. Cameras above the floor then have positive lab Z.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.bundle import (
    WandObservations,
    board_image_points,
    bundle_adjust,
    intrinsic_vector,
    single_view_poses,
    triangulate_linear,
)
from calibration.camera import Camera
from calibration.lab_frame import board_residuals, lab_frame_covariance, with_lab_frame_covariance
from calibration.report import CalibrationReport
from calibration.rig import CameraRig
from calibration.view_tests import view_offsets
from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "CameraWithoutBoardError",
    "RigCalibrationError",
    "RigCalibrationReport",
    "T_BOARD_LAB",
    "calibrate_rig",
    "detect_board_views",
    "lab_frame_from_detections",
    "set_lab_frame",
    "wand_lengths",
    "weakest_link",
]

#: A camera is warned about as desynchronised when at least this many of its views shared with
#: other cameras, and this share of them, were left out as desynchronised.
DESYNC_WARN_VIEWS = 5
DESYNC_WARN_SHARE = 1 / 3
#: The lab frame in the floor board's (OpenCV) frame: a half turn about x (z into the print
#: becomes Z up out of it, and Y = Z x X).
T_BOARD_LAB = np.diag([1.0, -1.0, -1.0, 1.0])
T_BOARD_LAB.setflags(write=False)
#: Fewest board views shared across a split of the rig before the report warns.
WEAK_LINK_VIEWS = 5
#: A camera whose board corners fit this many times worse (reprojection RMS) than the other
#: cameras' median is named as noisier than them (cameras alike fit within 2x of each other:
#: distance, slant and number of views differ; the images' own noise is compared before any
#: work, :mod:`capture.image_noise`).
NOISY_RATIO = 3.0


class RigCalibrationError(MarkerlabError):
    """The calibration footage or floor views cannot calibrate the rig."""


class CameraWithoutBoardError(RigCalibrationError):
    """One or more cameras never saw the board (while others did, or none did).

    Attributes
    ----------
    cameras : tuple of str
        The cameras that never detected the board.
    """

    def __init__(self, message: str, cameras):
        super().__init__(message)
        self.cameras = tuple(cameras)


# ---------------------------------------------------------------------------- report
@dataclass(frozen=True, eq=False)
class RigCalibrationReport(CalibrationReport):
    """What a rig calibration measured.

    Attributes
    ----------
    cameras : tuple of str
        Camera names, in rig order.
    n_frames : int
        Synchronised frames read per camera.
    per_camera_rms_px : dict of str to float
        Reprojection RMS (2-D error) of each camera over the calibration board's views used,
        pixels.
    floor_rms_px : dict of str to float
        Reprojection RMS of each camera's floor view when the floor board joined the
        adjustment (NaN for a camera whose floor view was not used; empty otherwise).
    views_per_camera : dict of str to int
        Board views of each camera in the final adjustment.
    rms_px : float
        Reprojection RMS over all views used, pixels.
    desynchronised : tuple of (str, int)
        Views (camera, frame index) left out as inconsistent across cameras (the board caught
        at another instant by an unsynchronised camera).
    centers : ndarray of shape (n_cams, 3)
        Camera centres (positions) in the frame named by `frame`, metres.
    rotations : ndarray of shape (n_cams, 3)
        Camera orientations: Rodrigues vectors of the frame-to-camera rotation (as
        ``Camera.rotation``), radians.
    frame : str
        "first camera" (the rig frame is camera 0's), or "lab" when floor views joined the
        adjustment.
    intrinsics : dict of str to CalibrationReport
        The intrinsic calibration of each camera calibrated here (empty when given).
    wand_length_mean_mm, wand_length_std_mm : float
        Mean and standard deviation of the wand length triangulated with the final cameras,
        millimetres (NaN without a wand).
    wand_frames : int
        Wand frames with both ends seen by two or more cameras.
    seconds : float
        Time of the bundle adjustment.
    warnings : tuple of str
    image_points : ndarray of shape (n_cams, n_frames, n_points, 2)
        The board detections used, pixels (NaN = not detected), for plots and checks.
    views_used : ndarray of shape (n_cams, n_frames), bool
        Views in the final adjustment (False for undetected, rejected and desynchronised).
    noise_px : float
        Per-coordinate standard deviation of the detection noise the intrinsics prior was
        weighed against, pixels (estimated by the adjustment unless given).
    initial_cameras : tuple of Camera
        The intrinsics the adjustment started from (given, or calibrated here), unposed.
    weakest_link : int
        Fewest calibration-board views shared across any split of the cameras into two groups
        (the weakest edge of the maximum spanning tree of shared views); the floor board,
        when it joins the adjustment, is not counted.
    degenerate_views : dict of str to dict of str to int
        Per camera, the views left out as degenerate, counted by reason
        (:func:`calibration.intrinsics.degenerate_view`): "corners on one line" and "no
        homography" are left out of the whole calibration; "too few corners" (4 or 5) of the
        intrinsic calibration only.
    pixel_noise_px : dict of str to float
        Each camera's measured image noise per pixel coordinate (its ``Camera.pixel_noise``),
        pixels: the calibration residuals', or for a camera found out of step with the others
        the spread of its views' offsets against the board pose the other cameras give.
    time_offsets : TimeOffsets or None
        The cameras' time offsets the board tracks were resampled with
        (:class:`calibration.synchronisation.TimeOffsets`); None when the footage was taken
        as synchronised.
    """

    cameras: tuple
    n_frames: int
    per_camera_rms_px: dict
    views_per_camera: dict
    rms_px: float
    desynchronised: tuple
    centers: np.ndarray
    rotations: np.ndarray
    frame: str = "first camera"
    intrinsics: dict = field(default_factory=dict)
    wand_length_mean_mm: float = float("nan")
    wand_length_std_mm: float = float("nan")
    wand_frames: int = 0
    seconds: float = 0.0
    warnings: tuple = ()
    image_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0, 2)))
    views_used: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    noise_px: float = float("nan")
    initial_cameras: tuple = ()
    floor_rms_px: dict = field(default_factory=dict)
    weakest_link: int = 0
    degenerate_views: dict = field(default_factory=dict)
    pixel_noise_px: dict = field(default_factory=dict)
    time_offsets: object = None

    def summary(self) -> str:
        """A few lines for users: per camera RMS, views, position; wand; left-out views."""
        lines = [f"rig calibration: {len(self.cameras)} cameras, {self.n_frames} frames, "
                 f"RMS {self.rms_px:.3f} px ({self.seconds:.1f} s adjustment)"]
        for k, name in enumerate(self.cameras):
            c = self.centers[k]
            lines.append(f"  {name}: RMS {self.per_camera_rms_px[name]:.3f} px over "
                         f"{self.views_per_camera[name]} views, centre ({c[0]:+.3f}, {c[1]:+.3f}, "
                         f"{c[2]:+.3f}) m"
                         + (f", noise {self.pixel_noise_px[name]:.3f} px"
                            if name in self.pixel_noise_px else "")
                         + (f", floor view RMS {self.floor_rms_px[name]:.3f} px"
                            if name in self.floor_rms_px else ""))
        if self.wand_frames:
            lines.append(f"  wand: {self.wand_length_mean_mm:.2f} +/- {self.wand_length_std_mm:.2f} mm "
                         f"over {self.wand_frames} frames")
        if self.time_offsets is not None:
            lines += ["  " + line for line in self.time_offsets.summary().splitlines()]
        if self.desynchronised:
            lines.append(f"  {len(self.desynchronised)} desynchronised view(s) left out: "
                         + ", ".join(f"{n}@{f}" for n, f in self.desynchronised))
        for name, reasons in self.degenerate_views.items():
            if reasons:
                lines.append(f"  {name}: degenerate view(s) left out: "
                             + ", ".join(f"{n} with {why}" for why, n in reasons.items()))
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


# ---------------------------------------------------------------------------- detection
def detect_board_views(name: str, source, board, *, progress: bool = False):
    """Detect the board in every frame of one camera, streaming, keeping detections only.

    Parameters
    ----------
    name : str
        Camera name (for messages).
    source : iterable of ndarray, or str / Path
        Frames (grey or BGR), a video file, image files or a folder of images.
    board : CharucoBoard or Chessboard
        The board (its ``detect(image)``).
    progress : bool
        Show a progress bar.

    Returns
    -------
    detections : list of BoardDetection or None
        One per frame (None where the board was not found).
    size : (int, int)
        Image (width, height), pixels.

    Raises
    ------
    RigCalibrationError
        The source cannot be read (naming the camera and file), holds no frames, or its
        frames change size.
    """
    from calibration.intrinsics import iter_frames

    where = f"camera {name!r}" + (f" ({source})" if isinstance(source, str | Path) else "")
    frames = iter_frames(source)
    if progress:
        from kinematics.progress import progress_bar
        frames = progress_bar(frames, desc=f"board {name}", unit="frame")
    detections, size = [], None
    try:
        for k, frame in enumerate(frames):
            frame = np.asarray(frame)
            this = (int(frame.shape[1]), int(frame.shape[0]))
            if size is None:
                size = this
            elif this != size:
                raise RigCalibrationError(f"Frame {k} of {where} is {this[0]} x {this[1]} px, the "
                                          f"first was {size[0]} x {size[1]}. Use one resolution per "
                                          "camera.")
            det = board.detect(frame)
            detections.append(det if len(det) else None)
    except (FileNotFoundError, MarkerlabError) as exc:
        if isinstance(exc, RigCalibrationError):
            raise
        raise RigCalibrationError(f"Cannot read the calibration frames of {where}: {exc}") from exc
    if not detections:
        raise RigCalibrationError(
            f"No frames in the calibration footage of {where}. The video may be corrupt or "
            "empty; check that it plays, or re-export it as MP4 (H.264).")
    return detections, size


# ---------------------------------------------------------------------------- calibrate
def _as_camera_list(cameras, names):
    if isinstance(cameras, CameraRig | Mapping):
        missing = [n for n in names if n not in cameras]
        if missing:
            have = list(cameras.names if isinstance(cameras, CameraRig) else cameras)
            raise RigCalibrationError(f"No initial camera for {missing}; the cameras given are "
                                      f"{have}. Name them as the keys of `views`.")
        return [cameras[n] for n in names]
    cams = list(cameras)
    if [c.name for c in cams] != list(names):
        raise RigCalibrationError(f"Expected initial cameras named {list(names)} in that order, "
                                  f"got {[c.name for c in cams]}.")
    return cams


def calibrate_rig(views, board, cameras=None, *, wand: WandObservations | None = None,
                  floor_views=None, floor_board=None, refine_intrinsics: bool = True,
                  progress: bool = False, time_offsets=None, rate: float | None = None, times=None,
                  **adjust_options) -> tuple[CameraRig, RigCalibrationReport]:
    """Calibrate the intrinsics and relative poses of synchronised cameras from board footage.

    Parameters
    ----------
    views : dict of str to (iterable of ndarray, or str / Path)
        Per camera, in rig order: its synchronised calibration frames, or a video file, image
        files or an image folder. Frames are streamed; only detections are kept. Frame k of
        every camera must be the same instant (up to the cameras' desynchronisation, which is
        detected and left out).
    board : CharucoBoard or Chessboard
        The board moved through the volume.
    cameras : CameraRig, dict of str to Camera or sequence of Camera, optional
        Initial intrinsics (their poses are ignored). Cameras not given are calibrated first
        from their own views (:func:`calibration.intrinsics.calibrate_detections`).
    wand : WandObservations, optional
        A wand of known length seen by the same cameras (rows in the order of `views`),
        added to the adjustment; its length statistics go in the report.
    floor_views : dict of str to ndarray, optional
        One still per camera of a board lying face up on the floor: the floor board then
        joins the adjustment as one more (static) frame, and the rig comes out in the lab
        frame it defines (see :func:`set_lab_frame`, which does the same afterwards with the
        cameras fixed).
    floor_board : CharucoBoard or Chessboard, optional
        The floor board (default: `board`).
    refine_intrinsics : bool
        Refine focal lengths, principal points and distortion in the bundle adjustment.
    progress : bool
        Progress bars while detecting.
    time_offsets : {None, "estimate"}, TimeOffsets or dict of str to float
        None: the cameras are taken as synchronised (frame k of every camera the same
        instant). "estimate": each camera's constant time offset is estimated from the
        board's motion (:func:`calibration.synchronisation.estimate_time_offsets`, with the
        initial intrinsics); or the offsets are given (seconds, per camera name; cameras not
        named at 0). Each camera's board tracks are then resampled to the common instants
        before the adjustment (module notes); the floor views never are.
    rate : float, optional
        Frames per second of the calibration footage (frame k at ``k / rate``), with
        `time_offsets`; or give `times`.
    times : array_like of shape (n_frames,), optional
        The nominal instant of each calibration frame, seconds (footage in bursts).
    **adjust_options
        Passed to :func:`calibration.bundle.bundle_adjust` (``loss``, ``loss_scale_px``,
        ``desync_min_px``, ``desync_ratio``, ``wand_weight``...).

    Returns
    -------
    rig : CameraRig
        The cameras in the frame of the first camera (metres; see :func:`set_lab_frame`), or
        in the lab frame with `floor_views`.
    report : RigCalibrationReport

    Raises
    ------
    RigCalibrationError
        Footage unreadable or empty, frame counts that differ between cameras, a camera that
        never sees the board (each naming the camera and, when given, the file).
    BundleError
        A camera shares no board view with the others.
    """
    names, detections, sizes = _detect_all(views, board, progress)
    detections, degenerate = _without_degenerate(detections)
    n_frames = len(detections[names[0]])
    image_points = np.stack([board_image_points(detections[n], len(board.object_points))
                             for n in names])
    cams, intrinsic_reports = _initial_cameras(cameras, names, detections, sizes, views, board)
    for name, rep in intrinsic_reports.items():
        for why, frames in rep.views_degenerate.items():
            degenerate[name][why] = degenerate[name].get(why, 0) + len(frames)
    image_points, offsets = _synchronised(image_points, cams, board, time_offsets, rate, times)
    adjusted_points, object_points = image_points, board.object_points
    floor_board = board if floor_board is None else floor_board
    if floor_views is not None:
        adjusted_points, object_points = _with_floor_frame(image_points, board, floor_views, floor_board,
                                                           names)
        # the floor board lies still: its views are never judged out of step (nor in time)
        still = tuple(adjust_options.pop("still_frames", ())) + (n_frames,)
        adjust_options["still_frames"] = still
    result = bundle_adjust(cams, adjusted_points, object_points,
                           refine_intrinsics=refine_intrinsics, wand=wand, **adjust_options)
    noise = _measured_noise(result, adjusted_points, object_points, n_frames,
                            _out_of_step(result.desynchronised, names, image_points))
    result = dataclasses.replace(result, cameras=tuple(
        c.replace(pixel_noise=float(s) if np.isfinite(s) else None)
        for c, s in zip(result.cameras, noise)))
    rig = CameraRig(result.cameras)
    frame, floor_rms, extra = "first camera", {}, []
    if floor_views is not None:
        rig, result, floor_rms, extra = _in_floor_lab(result, image_points, names, adjusted_points,
                                                      object_points)
        frame = "lab"
    report = _report(result, names, n_frames, intrinsic_reports, image_points,
                     floor_joined=floor_views is not None)
    if offsets is not None:
        report = dataclasses.replace(report, time_offsets=offsets,
                                     warnings=tuple(offsets.warnings()) + report.warnings)
    report = dataclasses.replace(report, warnings=report.warnings + tuple(_noisy(report)))
    return rig, dataclasses.replace(report, frame=frame, initial_cameras=tuple(cams),
                                    floor_rms_px=floor_rms, warnings=report.warnings + tuple(extra),
                                    degenerate_views={n: dict(d) for n, d in degenerate.items()},
                                    pixel_noise_px={c.name: c.pixel_noise for c in rig
                                                    if c.pixel_noise is not None})


def _without_degenerate(detections: dict) -> tuple[dict, dict]:
    """The detections without the views no calibration can use (corners on one line, no
    homography: :func:`calibration.intrinsics.degenerate_view` with 4 corners at least), and
    their counts by camera and reason."""
    from calibration.intrinsics import degenerate_view

    kept, counts = {}, {}
    for name, dets in detections.items():
        counts[name] = {}
        out = []
        for d in dets:
            why = None if d is None else degenerate_view(d, min_corners=4)
            if why is not None and why != "too few corners":
                counts[name][why] = counts[name].get(why, 0) + 1
                d = None
            out.append(d)
        kept[name] = out
    return kept, counts


def _noisy(report) -> list:
    """Warnings on the cameras whose corners fit :data:`NOISY_RATIO` times worse than the
    others' median (naming the camera and both RMS)."""
    rms = np.array([report.per_camera_rms_px[n] for n in report.cameras], float)
    out = []
    for k, name in enumerate(report.cameras):
        others = np.delete(rms, k)
        typical = float(np.nanmedian(others)) if np.isfinite(others).any() else np.nan
        if rms[k] > NOISY_RATIO * typical:
            out.append(f"camera {name!r}: its board corners are noisier than the other cameras' "
                       f"(reprojection RMS {rms[k]:.3f} px against {typical:.3f} px, "
                       f"{rms[k] / typical:.1f}x); it weighs less in the adjustment and in the "
                       "triangulation. Check its focus, exposure and compression")
    return out


def _synchronised(image_points, cameras, board, time_offsets, rate, times):
    """The board's image points (C, F, P, 2) at the common instants and the cameras' offsets
    (:func:`calibrate_rig`'s `time_offsets`); as they are and None for None."""
    if time_offsets is None:
        return image_points, None
    from calibration.interpolation import frame_times, resample_observations
    from calibration.synchronisation import SynchronisationError, TimeOffsets, estimate_time_offsets

    names = tuple(c.name for c in cameras)
    n_frames = image_points.shape[1]
    try:
        t = frame_times(n_frames, rate, times)
    except MarkerlabError as exc:
        raise RigCalibrationError(f"Time offsets need the calibration frames' times: {exc}") from exc
    dt = float(np.median(np.diff(t))) if n_frames > 1 else 1.0 / (rate or 1.0)
    if isinstance(time_offsets, str):
        if time_offsets != "estimate":
            raise RigCalibrationError(f'Expected time_offsets None, "estimate", TimeOffsets or a dict of '
                                      f"seconds per camera, got {time_offsets!r}.")
        try:
            offsets = estimate_time_offsets(image_points, cameras, board, times=t)
        except SynchronisationError as exc:
            unknown = np.r_[0.0, np.full(len(names) - 1, np.nan)]
            offsets = TimeOffsets(names, unknown, unknown, np.eye(len(names), dtype=bool)[0], "board",
                                  1.0 / dt, notes=(f"the calibration footage cannot time the cameras: "
                                                   f"{exc}; it is taken as synchronised",))
    elif isinstance(time_offsets, TimeOffsets):
        if time_offsets.cameras != names:
            raise RigCalibrationError(f"Time offsets of cameras {list(time_offsets.cameras)}, the footage's "
                                      f"cameras are {list(names)}; give them in that order.")
        offsets = time_offsets
    else:
        try:
            offsets = TimeOffsets.given(names, dict(time_offsets), 1.0 / dt)
        except (SynchronisationError, TypeError, ValueError) as exc:
            raise RigCalibrationError(f"Bad time offsets {time_offsets!r}: {exc}") from exc
    if not np.any(offsets.correction_s):
        return image_points, offsets
    return resample_observations(image_points, None, offsets, times=t), offsets


def _detect_all(views, board, progress: bool):
    """The board's detections in every camera's footage: (names, {name: detections},
    {name: image size}), checked for equal frame counts and a board seen by every camera."""
    if not isinstance(views, Mapping) or not views:
        raise RigCalibrationError("Expected `views` as a dict {camera name: frames or video path}, "
                                  f"got {type(views).__name__}.")
    names = list(views)
    detections, sizes = {}, {}
    for name in names:                                   # loop over cameras; frames streamed
        detections[name], sizes[name] = detect_board_views(name, views[name], board,
                                                           progress=progress)
    counts = {n: len(d) for n, d in detections.items()}
    if len(set(counts.values())) > 1:
        raise RigCalibrationError(
            "Expected the same number of synchronised frames from every camera, got "
            + ", ".join(f"{n}: {c}" for n, c in counts.items())
            + ". Trim the videos to the same start and length (frame k of every camera must be "
            "the same instant).")
    blind = [n for n in names if not any(d is not None for d in detections[n])]
    if blind:
        raise _never_detected(blind, names, views, detections, counts, board)
    return names, detections, sizes


def _never_detected(blind, names, views, detections, counts, board) -> CameraWithoutBoardError:
    """The error naming the cameras that never detected the board: against the cameras that
    did, or, when none did, with what :func:`calibration.boards.diagnose_board` finds in a
    few of the footage's frames."""
    def where(n):
        return f" ({views[n]})" if isinstance(views[n], str | Path) else ""

    seeing = [n for n in names if n not in blind]
    if seeing:
        saw = ", ".join(f"{n} in {sum(d is not None for d in detections[n])}" for n in seeing)
        who = ", ".join(f"{n!r}{where(n)}" for n in blind)
        many = len(blind) > 1
        return CameraWithoutBoardError(
            f"The board was never detected by camera{'s' if many else ''} {who} in its "
            f"{counts[blind[0]]} frames, while the other cameras detected it ({saw} frames): the "
            f"board definition is right, and {'these cameras do' if many else 'this camera does'} not "
            "show the board (blank or covered, out of focus, pointed elsewhere, or the footage of "
            f"another recording). Likely fix: check {'their' if many else 'its'} footage, record the "
            f"board in view of {'them' if many else 'it'}, or calibrate without "
            f"{'them' if many else 'it'}.", blind)
    diagnosis = _diagnose_footage(views, names, board)
    return CameraWithoutBoardError(
        f"The board was never detected by any camera ({', '.join(f'{n!r}{where(n)}' for n in names)}) in "
        f"{counts[names[0]]} frames. " + (diagnosis or "Likely fix: check that the board definition "
                                          "(squares, marker size, dictionary, inverted print) matches the "
                                          "printed board, and that the cameras see it."), blind)


def _diagnose_footage(views, names, board, n_frames: int = 5) -> str:
    """What :func:`calibration.boards.diagnose_board` says of up to `n_frames` frames spread
    over the first camera's footage given as a path ("" when there is none to read again)."""
    from calibration.boards import diagnose_board
    from calibration.intrinsics import iter_frames

    for name in names:
        source = views[name]
        if not isinstance(source, str | Path):
            continue
        try:
            total = sum(1 for _ in iter_frames(source, every=10 ** 9))
            if not total:
                continue
            wanted = set(np.linspace(0, total - 1, min(n_frames, total)).round().astype(int).tolist())
            found: dict = {}
            first = None
            for k, frame in enumerate(iter_frames(source)):
                if k in wanted and frame is not None:
                    d = diagnose_board(frame, board)
                    first = first or d
                    if d.best is not None:
                        found.setdefault(d.best, [0, d])[0] += 1
                if k >= max(wanted):
                    break
        except (MarkerlabError, FileNotFoundError, OSError):
            continue
        if found:
            best, (hits, d) = max(found.items(), key=lambda kv: kv[1][0])
            return (f"Checked against {len(wanted)} frames of camera {name!r}: {d.message} (the print "
                    f"matched {best.describe()} in {hits} of them)")
        if first is not None:
            return f"Checked against {len(wanted)} frames of camera {name!r}: {first.message}"
    return ""


def _initial_cameras(cameras, names, detections, sizes, views=None, board=None):
    """The cameras the adjustment starts from, and the reports of those calibrated here.

    Cameras given are checked against the footage's image size; without `cameras`, each is
    calibrated from its own detections (:func:`calibration.intrinsics.calibrate_detections`).
    A camera whose board views are too few is checked against the board definition
    (:func:`calibration.boards.diagnose_board` on its footage, when given as a path).
    """
    intrinsic_reports = {}
    if cameras is None:
        from calibration.intrinsics import TooFewViewsError, View, calibrate_detections

        cams = []
        for name in names:
            vs = [View(k, d) for k, d in enumerate(detections[name]) if d is not None]
            try:
                cam, rep = calibrate_detections(vs, sizes[name], name=name,
                                                n_frames=len(detections[name]))
            except MarkerlabError as exc:
                few = isinstance(exc, TooFewViewsError)
                diagnosis = _diagnose_footage({name: views[name]}, [name], board) if few and views else ""
                raise RigCalibrationError(f"Intrinsic calibration of camera {name!r} failed: {exc}"
                                          + (f" {diagnosis}" if diagnosis else "")) from exc
            cams.append(cam)
            intrinsic_reports[name] = rep
        return cams, intrinsic_reports
    cams = _as_camera_list(cameras, names)
    for cam in cams:
        if tuple(cam.size) != sizes[cam.name]:
            raise RigCalibrationError(
                f"Camera {cam.name!r} was calibrated at {cam.size[0]} x {cam.size[1]} px but its "
                f"calibration frames are {sizes[cam.name][0]} x {sizes[cam.name][1]} px.")
    return cams, intrinsic_reports


def _with_floor_frame(image_points, board, floor_views, floor_board, names):
    """Image points (C, F + 1, P + Q, 2) and object points (P + Q, 3) with the floor board as
    one more frame.

    Its Q points get their own columns, so that the frame's pose is the floor board's (both
    boards' points in their own board frame); the calibration board's frames have NaN there.
    """
    unknown = [n for n in floor_views if n not in names]
    if unknown:
        raise RigCalibrationError(f"Floor views of cameras {unknown} that are not in `views` "
                                  f"{names}.")
    n_points = image_points.shape[2]
    n_floor = len(floor_board.object_points)
    floor_px = np.full((len(names), 1, n_points + n_floor, 2), np.nan)
    for name, image in floor_views.items():
        det = floor_board.detect(np.asarray(image))
        floor_px[names.index(name), 0, n_points:] = board_image_points([det], n_floor)[0]
    if not np.isfinite(floor_px).any():
        raise RigCalibrationError(f"The floor board was not detected in the floor views of "
                                  f"{list(floor_views)}.")
    pad = np.full(image_points.shape[:2] + (n_floor, 2), np.nan)
    adjusted_points = np.concatenate(
        [np.concatenate([image_points, pad], axis=2), floor_px], axis=1)
    return adjusted_points, np.concatenate([board.object_points, floor_board.object_points])


def _in_floor_lab(result, image_points, names, adjusted_points, object_points):
    """The rig of an adjustment whose last frame is the floor board, in that board's lab
    frame; the result with the calibration board's views only; the floor views' RMS; and the
    warnings (a floor board the adjustment could not pose).

    The per-camera RMS is over the calibration board's views (as the view counts), the floor
    view's on its own: its corners, seen at a slant, are the less precise ones. When the
    adjustment could not pose the floor board (its views too few or rejected), the lab frame is
    set from its detections afterwards with the cameras fixed (:func:`lab_frame_from_detections`).
    """
    T_rig_floor = result.T_rig_board[-1]
    warnings_ = []
    n_points = image_points.shape[2]
    floor_px = adjusted_points[:, -1, n_points:]
    if np.all(np.isfinite(T_rig_floor)):
        rig = _express_in(CameraRig(result.cameras), T_rig_floor @ T_BOARD_LAB)
        rig = _with_floor_uncertainty(rig, floor_px, object_points[n_points:])
    else:
        seen = {n: int(np.isfinite(floor_px[k, :, 0]).sum()) for k, n in enumerate(names)}
        try:
            rig = lab_frame_from_detections(CameraRig(result.cameras), floor_px, object_points[n_points:])
        except RigCalibrationError:
            raise RigCalibrationError(
                "The floor board was seen with too few corners to set the lab frame ("
                + ", ".join(f"{n}: {c} of {floor_px.shape[1]}" for n, c in seen.items())
                + " corners). Likely fix: take the floor stills again with the whole floor board in "
                "view, lit and in focus, and check the floor board definition (squares, marker size, "
                "dictionary).") from None
        warnings_.append("the floor board could not join the adjustment (corners seen: "
                         + ", ".join(f"{n} {c}" for n, c in seen.items())
                         + "); the lab frame was set from it afterwards, with the cameras fixed")
    board_rms = result.view_rms_px[:, :-1]
    n_pts = np.where(np.isfinite(board_rms), np.isfinite(image_points[..., 0]).sum(axis=2), 0)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.nansum(board_rms ** 2 * n_pts, axis=1) / n_pts.sum(axis=1))
    floor_rms = {n: float(r) for n, r in zip(names, result.view_rms_px[:, -1])}
    result = dataclasses.replace(result, cameras=tuple(rig), view_rms_px=board_rms, rms_px=rms,
                                 views_used=np.isfinite(board_rms).sum(axis=1))
    return rig, result, floor_rms, warnings_


def _with_floor_uncertainty(rig: CameraRig, floor_px, floor_object_points) -> CameraRig:
    """The rig (in the floor board's lab frame) with that frame's covariance from the floor
    corners `floor_px` (C, Q, 2) (:func:`calibration.lab_frame.lab_frame_covariance`)."""
    T_lab_board = np.linalg.inv(T_BOARD_LAB)
    lab_points = floor_object_points @ T_lab_board[:3, :3].T + T_lab_board[:3, 3]
    return with_lab_frame_covariance(rig, lab_frame_covariance(rig, floor_px, lab_points))


def _express_in(rig: CameraRig, T_frame_new) -> CameraRig:
    """The rig's cameras re-expressed in a new frame given by its pose in the current one."""
    return CameraRig([Camera.from_T_cam_lab(c.name, c.size, c.matrix, c.distortion,
                                            np.asarray(c.T_cam_lab) @ T_frame_new, model=c.model,
                                            pixel_noise=c.pixel_noise)
                      for c in rig])


def weakest_link(views_used) -> tuple[int, list[int], list[int]]:
    """The weakest link of a rig: fewest shared views across a split of its cameras.

    Parameters
    ----------
    views_used : array_like of shape (n_cams, n_frames), bool
        Board views in the adjustment.

    Returns
    -------
    shared : int
        Views shared by the two groups joined by the weakest edge of the maximum spanning
        tree of shared views (the widest-path bottleneck); 0 for a split rig.
    group_a, group_b : list of int
        Camera indices on either side of that edge.

    Notes
    -----
    The relative pose of the two groups rests on those few views: a hand-held board shown to
    neighbouring cameras only can link the two sides of a ring by one grazing view, and the
    lab frame set afterwards from a floor board then splits their disagreement. A floor board
    in the adjustment (``calibrate_rig(floor_views=...)``) links them.
    """
    used = np.asarray(views_used, dtype=bool)
    n = used.shape[0]
    if n < 2:
        return 0, list(range(n)), []
    shared = used.astype(np.int64) @ used.T.astype(np.int64)
    np.fill_diagonal(shared, -1)
    tree, edges = {0}, []
    while len(tree) < n:                           # Prim's algorithm; loop over cameras only
        out = [c for c in range(n) if c not in tree]
        sub = shared[np.ix_(sorted(tree), out)]
        i, j = np.unravel_index(np.argmax(sub), sub.shape)
        edges.append((int(sub[i, j]), sorted(tree)[i], out[j]))
        tree.add(out[j])
    w, a, b = min(edges)
    # the two groups: the tree without its weakest edge
    adj = {c: set() for c in range(n)}
    for _, p, q in edges:
        if (p, q) != (a, b):
            adj[p].add(q)
            adj[q].add(p)
    group, stack = {a}, [a]
    while stack:
        for q in adj[stack.pop()] - group:
            group.add(q)
            stack.append(q)
    return max(w, 0), sorted(group), sorted(set(range(n)) - group)


def _out_of_step(desynchronised, names, image_points) -> list[int]:
    """Cameras (indices) out of step with the others: at least ``DESYNC_WARN_VIEWS`` of their
    views shared with other cameras, and ``DESYNC_WARN_SHARE`` of them, were left out as
    desynchronised. `image_points` (C, F, P, 2) are the calibration board's detections."""
    detected = np.isfinite(np.asarray(image_points)[..., 0]).any(axis=-1)
    shared = (detected & (detected.sum(axis=0) >= 2)[None]).sum(axis=1)
    off = np.zeros(len(names), int)
    for n, _ in desynchronised:
        off[names.index(n)] += 1
    return [k for k in range(len(names))
            if off[k] >= DESYNC_WARN_VIEWS and off[k] >= DESYNC_WARN_SHARE * shared[k]]


def _measured_noise(result, image_points, object_points, n_frames: int, out_of_step) -> np.ndarray:
    """Each camera's image noise per pixel coordinate (C,), pixels; NaN without views.

    The RMS of the camera's calibration residuals over the calibration board's views used
    (the first `n_frames` frames of `image_points` (C, F, P, 2); a floor view is left out: its
    corners, seen at a slant, are the less precise ones), per coordinate. For a camera `out_of_step`
    (desynchronised) the residuals of the views kept understate what its views of a moving
    target are off by: it gets the RMS per coordinate of all its views' offsets against the
    board pose the other cameras' views give (:func:`calibration.view_tests.view_offsets`),
    when that is larger.
    """
    img = np.asarray(image_points)
    rms = result.view_rms_px[:, :n_frames]
    n_pts = np.where(np.isfinite(rms), np.isfinite(img[:, :n_frames, :, 0]).sum(axis=2), 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        noise = np.sqrt(np.nansum(rms ** 2 * n_pts, axis=1) / (2.0 * n_pts.sum(axis=1)))
    if not out_of_step:
        return noise
    cams = result.cameras
    ext = np.stack([np.r_[c.rotation, c.translation] for c in cams])
    intr = np.stack([intrinsic_vector(c) for c in cams])
    obj = np.asarray(object_points)
    centroid = obj.mean(axis=0)
    T = result.T_rig_board
    posed = np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    boards = np.zeros((len(T), 6))
    boards[posed, :3] = Rotation.from_matrix(T[posed, :3, :3]).as_rotvec()
    boards[posed, 3:] = T[posed, :3, 3] + T[posed, :3, :3] @ centroid
    use = np.isfinite(result.view_rms_px) & posed[None]
    for k in out_of_step:
        d = view_offsets(ext, intr, obj - centroid, img, use, boards, k)
        if np.isfinite(d[..., 0]).any(axis=-1).sum() < DESYNC_WARN_VIEWS:
            d = view_offsets(ext, intr, obj - centroid, img, use, boards, k, min_others=1)
        if np.isfinite(d).any():
            noise[k] = max(noise[k], float(np.sqrt(np.nanmean(d ** 2))))
    return noise


def _report(result, names, n_frames, intrinsic_reports, image_points, *,
            floor_joined: bool = False) -> RigCalibrationReport:
    cams = result.cameras
    warnings_ = []
    views = {n: int(v) for n, v in zip(names, result.views_used)}
    for n, v in views.items():
        if v < 10:
            warnings_.append(f"camera {n!r} has only {v} board views in the adjustment; record "
                             "more (20 or more, over the whole image)")
    # a camera most of whose shared views disagree with the others is out of step with them
    detected = np.isfinite(np.asarray(image_points)[..., 0]).any(axis=-1)
    shared = detected & (detected.sum(axis=0) >= 2)[None]
    off = {n: 0 for n in names}
    for n, _ in result.desynchronised:
        off[n] += 1
    for k in _out_of_step(result.desynchronised, names, image_points):
        n = names[k]
        warnings_.append(
            f"camera {n!r}: {off[n]} of its {int(shared[k].sum())} views shared with other "
            "cameras caught the board at another instant (desynchronised) and were left out; "
            "its frames are not in step with the others'. Synchronise the cameras (a common "
            "trigger, or one capture clock), or move the board slowly")
    used = np.isfinite(result.view_rms_px)
    link, group_a, group_b = weakest_link(used)
    if link < WEAK_LINK_VIEWS and len(names) > 1 and not floor_joined:
        warnings_.append(
            f"cameras {[names[k] for k in group_a]} and {[names[k] for k in group_b]} share only "
            f"{link} board view(s): their relative pose rests on them. Show the board to both "
            "groups at once (held flat, face up, for cameras facing each other), or let a floor "
            "board join the adjustment (floor_views)")
    with np.errstate(invalid="ignore"):
        # overall RMS from the per-view RMS weighted by their number of points is not kept;
        # the per-camera RMS weighted by views is close and simple
        total = np.nansum(result.rms_px ** 2 * used.sum(axis=1)) / max(used.sum(), 1)
    wand_mean = wand_std = float("nan")
    wand_frames = 0
    if result.wand_lengths is not None:
        lengths = result.wand_lengths[np.isfinite(result.wand_lengths)]
        wand_frames = int(lengths.size)
        if lengths.size:
            wand_mean, wand_std = float(lengths.mean() * 1e3), float(lengths.std(ddof=1) * 1e3
                                                                     if lengths.size > 1 else 0.0)
    return RigCalibrationReport(
        cameras=tuple(names), n_frames=int(n_frames),
        per_camera_rms_px={n: float(r) for n, r in zip(names, result.rms_px)},
        views_per_camera=views, rms_px=float(np.sqrt(total)),
        desynchronised=result.desynchronised,
        centers=np.stack([c.center for c in cams]), rotations=np.stack([c.rotation for c in cams]),
        intrinsics=intrinsic_reports, wand_length_mean_mm=wand_mean, wand_length_std_mm=wand_std,
        wand_frames=wand_frames, seconds=result.seconds, warnings=tuple(warnings_),
        image_points=image_points, views_used=used, noise_px=float(result.noise_px),
        weakest_link=int(link))


# ---------------------------------------------------------------------------- lab frame
def lab_frame_from_detections(rig: CameraRig, image_points, object_points) -> CameraRig:
    """Re-express a rig in the lab frame of a floor board seen by some of its cameras.

    Parameters
    ----------
    rig : CameraRig
        Calibrated cameras in any common frame (e.g. the first camera's).
    image_points : array_like of shape (n_cams, n_points, 2)
        The floor board's points in each camera of the rig (rig order), pixels; NaN = unseen
        (a camera that does not see the board has an all-NaN row).
    object_points : array_like of shape (n_points, 3)
        The board's points in its own (OpenCV) frame, metres.

    Returns
    -------
    CameraRig
        The same cameras posed in the lab frame (module notes): origin at the board origin,
        X along the board's x, Z up out of its printed face, each carrying the frame's
        covariance from these views (:attr:`Camera.lab_frame_covariance`).

    Notes
    -----
    The board pose is estimated jointly from every camera that sees it: started from the
    single-view PnP of the camera seeing the most points, then a least-squares fit of the six
    pose parameters to all views with the cameras fixed (``scipy.optimize.least_squares``,
    soft-L1 loss with a 1 px scale).
    """
    img = check_shape(image_points, "(C, P, 2)", "image_points")
    obj = check_shape(object_points, "(P, 3)", "object_points")
    if img.shape[0] != len(rig) or img.shape[1] != obj.shape[0]:
        raise RigCalibrationError(f"Expected floor image points of shape ({len(rig)}, {obj.shape[0]}, 2) "
                                  f"(cameras x board points), got {img.shape}.")
    seen = np.all(np.isfinite(img), axis=-1)
    counts = seen.sum(axis=1)
    T_init = None
    for c in np.argsort(-counts):
        if counts[c] < 4:
            break
        T_cb, rms = single_view_poses(rig[int(c)], img[c][None], obj)
        if np.isfinite(rms[0]):
            T_init = np.linalg.inv(rig[int(c)].T_cam_lab) @ T_cb[0]
            break
    if T_init is None:
        raise RigCalibrationError(
            f"No camera of {list(rig.names)} sees the floor board well enough to pose it (4 or more "
            "corners). Check the floor images and the floor board definition.")
    from scipy.spatial.transform import Rotation

    x0 = np.r_[Rotation.from_matrix(T_init[:3, :3]).as_rotvec(), T_init[:3, 3]]
    users = [int(c) for c in np.flatnonzero(counts >= 1)]

    def residual(x):
        return board_residuals(rig, img, obj, x, seen, users)

    sol = least_squares(residual, x0, loss="soft_l1", f_scale=1.0, x_scale="jac")
    T_frame_board = np.eye(4)
    T_frame_board[:3, :3] = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    T_frame_board[:3, 3] = sol.x[3:]
    lab = _with_floor_uncertainty(_express_in(rig, T_frame_board @ T_BOARD_LAB), img, obj)
    below = [cam.name for k, cam in enumerate(lab) if counts[k] >= 4 and cam.center[2] <= 0]
    if below:
        raise RigCalibrationError(
            f"Cameras {below} see the floor board from below its printed face (negative lab Z). "
            "The floor board must lie face up; if it is mounted on a wall or upside down, the "
            "lab frame is not the floor's.")
    return lab


def set_lab_frame(rig: CameraRig, floor_views, board) -> CameraRig:
    """Re-express a calibrated rig in the lab frame of a board lying face up on the floor.

    Parameters
    ----------
    rig : CameraRig
        Calibrated cameras in a common frame (as :func:`calibrate_rig` returns them).
    floor_views : dict of str to ndarray
        One image (grey or BGR) per camera name of the board on the floor; cameras missing
        from the dict, or not seeing the board, are still re-expressed.
    board : CharucoBoard or Chessboard
        The floor board.

    Returns
    -------
    CameraRig
        Lab frame: origin at the board's origin (OpenCV: outer corner of its first square),
        X along the board's x, Z up out of the printed face, Y = Z x X. Cameras above the floor
        have positive Z.
    """
    if not isinstance(floor_views, Mapping):
        raise RigCalibrationError("Expected `floor_views` as a dict {camera name: image}, got "
                                  f"{type(floor_views).__name__}.")
    unknown = [n for n in floor_views if n not in rig]
    if unknown:
        raise RigCalibrationError(f"Floor views of cameras {unknown} that are not in the rig "
                                  f"{list(rig.names)}.")
    n_points = len(board.object_points)
    img = np.full((len(rig), n_points, 2), np.nan)
    for name, image in floor_views.items():
        det = board.detect(np.asarray(image))
        img[rig.index(name)] = board_image_points([det], n_points)[0]
    if not np.isfinite(img).any():
        raise RigCalibrationError(
            f"The floor board was not detected in the floor views of {list(floor_views)}. Check "
            "the floor board definition and that it is in view.")
    return lab_frame_from_detections(rig, img, board.object_points)


def wand_lengths(rig: CameraRig, image_points) -> np.ndarray:
    """Triangulated wand length per frame: the acceptance check of a calibrated rig.

    Parameters
    ----------
    rig : CameraRig
        Calibrated cameras, in the order of `image_points`.
    image_points : array_like of shape (n_cams, n_frames, 2, 2)
        Pixels of the wand's two ends per camera and frame; NaN = unseen.

    Returns
    -------
    ndarray of shape (n_frames,)
        Distance between the linearly triangulated ends, metres; NaN where an end is seen by
        fewer than two cameras. Its mean and standard deviation (in mm) are the figures
        Qualisys and Vicon report after a wand calibration.
    """
    pts = check_shape(image_points, "(C, F, 2, 2)", "image_points")
    ends = triangulate_linear(list(rig), pts)
    return np.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1)

