"""Checks of a session's media before any work: what can be known before a frame is processed.

A mistake in the recordings must stop a run before minutes of detection are spent on it, and
never give a silently wrong number. :func:`preflight` opens every source a run will read (the
calibration footage and floor stills when the cameras are to be calibrated, each chosen trial's
videos or image folders), and checks:

- every source opens (an incomplete MP4 is named as incomplete: :func:`capture.sources.video_problem`);
- every camera's images have one size: a trial's images against the camera's calibration
  (the footage it is calibrated from, or the calibration file used), the floor still against
  the calibration footage. A trial recorded at 960 x 540 px against a 1280 x 720 px
  calibration is processed to a 22 px reprojection RMS and 78 mm residuals otherwise;
- every camera of a trial has the trial's declared ``frames`` and the same count as the
  others; an image folder's hole in its numbering is named (file and index), as is the
  frame count missing at the end of a video. With ``common_frames`` the frames every camera
  has are used instead (with a warning naming the cameras), unless a camera has a hole in
  its numbering: every frame after a hole would be out of step with the other cameras.

It also reads the first :data:`NOISE_FRAMES` frames of each camera's footage (calibration and
trials) and names a camera whose images are much noisier than the others'
(:func:`capture.image_noise.noisier_cameras`): a warning, since the camera still measures,
less precisely (it weighs less in the triangulation by its measured noise).

Session keys (tag ids against their dictionary, excluded cameras) are checked when
session.toml is read (:func:`capture.app.session.load_session`), and processing options when
the command line is parsed.

Both ``markerlab run`` (:func:`capture.app.pipeline.run_session`) and ``markerlab batch``
call :func:`preflight` before their first step.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from capture.sources import (
    FrameSource,
    FrameSourceError,
    ImageFolderSource,
    MultiCameraSource,
    describe_shortfall,
    open_source,
)
from kinematics.validation import MarkerlabError

__all__ = ["NOISE_FRAMES", "Preflight", "PreflightError", "TrialMedia", "calibration_source", "preflight",
           "trial_source"]

#: Frames read from the start of each camera's footage to measure its image noise.
NOISE_FRAMES = 2


class PreflightError(MarkerlabError):
    """The session's media cannot give a correct result: found before any work."""


@dataclass(frozen=True)
class TrialMedia:
    """What the sources of one trial (or of the calibration footage) hold.

    Attributes
    ----------
    name : str
        The trial, or ``"calibration"``.
    frames : int
        Synchronised frames to process.
    counts : dict camera -> int
        Frames of each camera's source.
    sizes : dict camera -> (int, int)
        Image (width, height) of each camera, pixels.
    paths : dict camera -> Path
    """

    name: str
    frames: int
    counts: dict
    sizes: dict
    paths: dict


@dataclass(frozen=True)
class Preflight:
    """What :func:`preflight` found.

    Attributes
    ----------
    trials : dict trial -> TrialMedia
    calibration : TrialMedia or None
        The calibration footage (None when the cameras are not to be calibrated).
    floor_sizes : dict camera -> (int, int)
        Image size of each floor still (empty when not calibrating).
    warnings : tuple of str
        What was accepted with a warning (``common_frames``, a noisy camera), also issued
        with ``warnings.warn``.
    image_noise : dict footage -> dict camera -> float
        Each camera's image noise in each footage read (``"calibration"`` or the trial's
        name), grey levels (:func:`capture.image_noise.image_noise`, the median over its
        first frames).
    """

    trials: dict
    calibration: TrialMedia | None = None
    floor_sizes: dict = field(default_factory=dict)
    warnings: tuple = ()
    image_noise: dict = field(default_factory=dict)


def _size(s: Sequence[int]) -> str:
    return f"{int(s[0])} x {int(s[1])} px"


def _open(path: Path, camera: str, what: str) -> FrameSource:
    """One camera's source, its errors said with `what` (e.g. "trial 'walking'")."""
    try:
        return open_source(path, camera)
    except FrameSourceError as exc:
        raise PreflightError(f"{what}: {exc}") from None


def _sources(paths: Mapping[str, Path], what: str) -> dict[str, FrameSource]:
    return {cam: _open(Path(p), cam, what) for cam, p in paths.items()}


def _count_problem(sources: Mapping[str, FrameSource], declared: int | None, what: str,
                   key: str | None, common_frames: bool) -> tuple[int, str | None]:
    """(frames to use, warning or None); raises PreflightError when the counts cannot be
    used: cameras that differ, or differ from `declared`, without `common_frames`; a hole in
    an image folder's numbering in any case."""
    counts = {cam: len(src) for cam, src in sources.items()}
    common = min(counts.values())
    wanted = declared if declared is not None else max(counts.values())
    holes = {cam for cam, src in sources.items() if isinstance(src, ImageFolderSource) and src.missing}
    off = {cam for cam, n in counts.items() if n != wanted}
    if not off and not holes:
        return common, None
    same = len(set(counts.values())) == 1
    if declared is not None and same and not holes:   # every camera alike: said once
        src = next(iter(sources.values()))
        text = (f"{what}: {key} = {declared}, but every camera has {common} frames "
                f"({describe_shortfall(src, wanted)}; {', '.join(str(s.path) for s in sources.values())})")
    else:
        head = (f"{key} = {declared}, but the cameras have these frame counts" if declared is not None and off
                else "the cameras have different numbers of frames")
        listing = ", ".join(f"{cam!r}: {counts[cam]}"
                            + (f" ({src.path}; {describe_shortfall(src, wanted)})" if cam in off | holes else "")
                            for cam, src in sources.items())
        text = f"{what}: {head}: {listing}"
    if holes:
        raise PreflightError(
            f"{text}. A file missing inside the numbering puts every later frame of that camera out of "
            "step with the others (frame k of every camera must be the same instant). Likely fix: "
            "restore the missing file(s) from the recording.")
    n = min(common, wanted)
    if not common_frames:
        fix = (f"correct {key} in session.toml (or remove it)" if declared is not None and same
               else "trim the recordings to the same frames")
        raise PreflightError(f"{text}. Likely fix: {fix}, or give --common-frames to use the {n} frames "
                             "every camera has.")
    return n, f"{text}; using the {n} frames every camera has (--common-frames)."


def trial_source(session, trial: str, *, common_frames: bool = False) -> MultiCameraSource:
    """The synchronised sources of one trial, checked as :func:`preflight` checks them.

    Parameters
    ----------
    session : capture.app.session.Session
    trial : str
    common_frames : bool
        Use the frames every camera has when the counts differ (warning) instead of an error.

    Returns
    -------
    MultiCameraSource
        In session camera order, of the frames to process.

    Raises
    ------
    PreflightError
        A source that cannot be opened, frame counts that differ (see :func:`preflight`).
    """
    return _trial_checked(session, trial, common_frames, [])


def preflight(session, trials: Sequence[str], *, calibrate: bool, rig=None, rig_file=None,
              common_frames: bool = False) -> Preflight:
    """Check every source a run will read, before any work (see the module notes).

    Parameters
    ----------
    session : capture.app.session.Session
    trials : sequence of str
        The trials the run will track.
    calibrate : bool
        The run may calibrate the cameras: the calibration footage and floor stills are
        opened and checked, and the trials' images are compared with the footage.
    rig : CameraRig, optional
        The calibration the trials will be tracked with (a calibration file given, or the
        one in output/); the trials' images are compared with each camera's ``size``.
    rig_file : str or Path, optional
        Where `rig` was read from, for messages.
    common_frames : bool
        Use the frames every camera has when the frame counts differ (a warning) instead of
        stopping (see :func:`trial_source`).

    Returns
    -------
    Preflight

    Raises
    ------
    PreflightError
        A source that cannot be opened; a camera whose images differ in size from its
        calibration; frame counts that differ between cameras or from ``frames``; each
        message names the camera, the file, both values and the fix.
    """
    import cv2

    said: list[str] = []
    multi_of: dict[str, MultiCameraSource] = {}
    calibration = None
    floor_sizes: dict = {}
    reference: dict = {}   # camera -> (size, where it comes from)
    if calibrate:
        multi = multi_of["calibration"] = _calibration_checked(session, common_frames, said)
        calibration = TrialMedia("calibration", len(multi), {c: len(multi[c]) for c in multi.names},
                                 multi.sizes, {c: multi[c].path for c in multi.names})
        for cam, size in calibration.sizes.items():
            reference[cam] = (size, f"its calibration footage {calibration.paths[cam]}")
        for cam, path in session.floor_images().items():
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise PreflightError(f"Camera {cam!r}: cannot read the floor image {path} (not an image, or "
                                     "damaged). Likely fix: export the floor still again as PNG.")
            floor_sizes[cam] = (int(img.shape[1]), int(img.shape[0]))
            size, where = reference[cam]
            if floor_sizes[cam] != size:
                raise PreflightError(
                    f"Camera {cam!r}: the floor image {path} is {_size(floor_sizes[cam])}, but {where} is "
                    f"{_size(size)}; one camera has one image size. Likely fix: take the floor still "
                    "with the camera's recording settings.")
    if rig is not None:
        where = f"its calibration ({rig_file})" if rig_file is not None else "its calibration"
        for cam in session.cameras:
            if cam in rig:
                reference[cam] = (tuple(int(v) for v in rig[cam].size), where)
    media = {}
    for trial in dict.fromkeys(trials):
        multi = multi_of[trial] = _trial_checked(session, trial, common_frames, said)
        sizes = multi.sizes
        for cam, size in sizes.items():
            if cam not in reference:
                continue
            ref, where = reference[cam]
            if tuple(size) != tuple(ref):
                raise PreflightError(
                    f"Camera {cam!r}: the images of trial {trial!r} ({multi[cam].path}) are {_size(size)}, "
                    f"but {where} is {_size(ref)}: its calibration would place every marker it sees "
                    f"wrongly. Likely fix: record the trial at {_size(ref)}, or calibrate the camera "
                    f"from footage at {_size(size)}.")
        media[trial] = TrialMedia(trial, len(multi), {c: len(multi[c]) for c in multi.names}, sizes,
                                  {c: multi[c].path for c in multi.names})
    noise = _image_noise(multi_of, said)
    for text in said:
        warnings.warn(text, stacklevel=2)
    return Preflight(media, calibration, floor_sizes, tuple(said), noise)


def _image_noise(footage: Mapping[str, MultiCameraSource], said: list[str]) -> dict:
    """Each camera's image noise over the first frames of each footage (``{footage: {camera:
    grey levels}}``); one warning (in `said`) per camera that stands out in any of them."""
    import numpy as np

    from capture.image_noise import image_noise, noisier_cameras

    noise: dict = {}
    found: dict = {}            # camera -> [(footage, its noise, the others' median)]
    for what, multi in footage.items():
        noise[what] = {}
        for cam in multi.names:
            src = multi[cam]
            n = min(NOISE_FRAMES, len(src))
            try:
                noise[what][cam] = float(np.median([image_noise(img) for img in src.frames(0, n)])) if n \
                    else float("nan")
            except FrameSourceError:
                noise[what][cam] = float("nan")     # the detection step names the frame it cannot read
        for cam, typical in noisier_cameras(noise[what]).items():
            found.setdefault(cam, []).append((what, noise[what][cam], typical))
    for cam, where in found.items():
        parts = [f"{'its calibration footage' if what == 'calibration' else f'trial {what!r}'}: "
                 f"{value:.2f} grey levels against {typical:.2f}, {value / typical:.1f}x"
                 for what, value, typical in where]
        said.append(f"camera {cam!r}: its images are noisier than the other cameras' (image noise in the "
                    f"first frames of {'; '.join(parts)}): it detects less precisely and weighs less in the "
                    "triangulation. Check its gain and exposure (light), focus and compression")
    return noise


def calibration_source(session, *, common_frames: bool = False) -> MultiCameraSource:
    """The calibration footage of every camera, checked as :func:`preflight` checks it.

    Parameters
    ----------
    session : capture.app.session.Session
    common_frames : bool
        Use the frames every camera has when the counts differ, instead of an error.

    Returns
    -------
    MultiCameraSource
        In session camera order, of the frames to calibrate from.
    """
    return _calibration_checked(session, common_frames, [])


def _calibration_checked(session, common_frames: bool, said: list[str]) -> MultiCameraSource:
    what = f"Calibration footage ({session.calibration_dir})"
    return _checked(_sources(session.calibration_sources(), what), None, what, None, common_frames, said)


def _trial_checked(session, trial: str, common_frames: bool, said: list[str]) -> MultiCameraSource:
    """:func:`trial_source`, with its warning (if any) added to `said`."""
    what = f"Trial {trial!r} ({session.trial_dir(trial)})"
    return _checked(_sources(session.trial_sources(trial), what), session.frames.get(trial), what,
                    f"trials.{trial}.frames", common_frames, said)


def _checked(sources: Mapping[str, FrameSource], declared: int | None, what: str, key: str | None,
             common_frames: bool, said: list[str]) -> MultiCameraSource:
    """The synchronised sources after :func:`_count_problem` (its warning added to `said`)."""
    n, warning = _count_problem(sources, declared, what, key, common_frames)
    if warning:
        said.append(warning)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MultiCameraSource's warning: `said` holds this one
        return MultiCameraSource(sources, n_frames=n, on_mismatch="truncate" if warning else "error")
