"""Write a complete synthetic session folder with its ground truth.

Layout (DESIGN.md)::

    out/
      session.toml                                             capture.app.session writes it
      calibration/<camera>.mp4   (or <camera>/000000.png ...)  the board moved by hand
      floor/<camera>.png                                       the floor board, one still
      trials/static/<camera>.mp4, trials/walking/<camera>.mp4  frame-synchronised
      truth/calibration.toml                                   the true rig (CameraRig format)
      truth/calibration/board.npz                              board poses, corners, projections
      truth/floor.npz                                          floor board corners, projections
      truth/<trial>/markers.csv  poses.npz  angles.csv  projections.npz

Unsynchronised cameras (``time_offsets``): camera c exposes its frame k at ``times[k] +
offset_c`` (the calibration footage and every trial; the floor board is still). Every truth
file is at the common instants ``times[k]``: what a synchronised rig would have filmed. The
calibration footage is a time-lapse by default (``calibration_frames`` spread over
``calibration_duration``); with ``calibration_burst`` it is filmed in bursts of that many
consecutive frames at the frame rate, and the nominal instant of each frame is written to
``calibration/times.csv`` (named by session.toml's ``[cameras] calibration_times``), so
that each camera's board tracks can be interpolated in time within a burst.

The keys of session.toml are in docs/session.md; its content is built and written by
:func:`capture.app.session.session_document` and :func:`~capture.app.session.write_session`,
and the truth files by :mod:`synthetic_images.truth`, which also reads them.

Truth: ``markers.csv`` lists every marker point worn in the trial (tag centres ``L`` and
corners ``L_c0``..``L_c3``, sphere centres). With ``model="plugingait"`` (the subject in
Plug-in Gait's marker set, :mod:`synthetic_images.plugingait`) the session also holds
``subject.toml``, and the poses and angles are Plug-in Gait's, calibrated on the true static
trial's marker paths with those measurements. Otherwise the segment poses and joint angles are the
model's (:func:`kinematics.model.load_model`) skeletal frames and angles computed from the
true positions of *all* markers, the medial ones included — what a perfect measurement
would give under the model's definitions. ``projections.npz`` holds, per camera, frame and
point, the exact image position (``Camera.project``) and whether the point is visible: in
the image, on a print facing the camera, and not hidden by the body or another plate.

Rendering runs one process per camera (``processes``); frames are written as they are
made, so memory does not grow with the number of frames. The same arguments give the same
bytes for PNG output; the noise of each frame comes from its own seeded generator
(``[seed, video, camera, frame]``), independent of scheduling.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import cv2
import numpy as np

from calibration.camera import Camera
from capture.app.session import session_document, write_frame_times, write_session
from kinematics.validation import MarkerlabError
from synthetic_images.plugingait import PlugInGaitSubject, subject_toml
from synthetic_images.render import CameraRenderer, finish, point_visibility
from synthetic_images.rig import default_rig
from synthetic_images.scene import (
    CALIBRATION_BOARD,
    FLOOR_BOARD,
    BoardSpec,
    MarkerSet,
    board_motion,
    board_plane,
    floor_board_pose,
    marker_geometry,
    room,
    volume_centre,
)
from synthetic_images.subject import MEDIAL, SPHERE_SITES, Subject
from synthetic_images.textures import tag_texture
from synthetic_images.truth import (
    TruthFolder,
    write_angles,
    write_board,
    write_floor,
    write_markers,
    write_poses,
    write_projections,
    write_rig,
)

__all__ = ["SessionError", "SessionSpec", "make_session"]

#: Sensor noise (grey levels) of the cameras a per-camera `noise` mapping does not name: the
#: default of SessionSpec.noise.
_DEFAULT_NOISE = 2.0

#: The nominal frame instants of calibration footage filmed in bursts (session.toml's
#: ``[cameras] calibration_times``).
CALIBRATION_TIMES = "calibration/times.csv"

#: The marker sets (and models) a session's subject can wear: SessionSpec.model.
MODELS = ("default", "plugingait")
#: Plug-in Gait's subject measurements in a Plug-in Gait session (session.toml's [model] subject).
SUBJECT_FILE = "subject.toml"

#: Distance (m) the pelvis travels in the walking trial, centred on the volume (for short trials
#: the walk is slower, at least 0.8 m/s, and shorter).
WALK_LENGTH = 2.0
#: Sessions with identical spheres are filmed in a motion-capture lab: reflectance of its dark
#: matte walls and floor relative to the light room of the other sessions.
LAB_TONE = 0.35
#: Retro-reflective spheres: the exposure of the trials, relative to the calibration footage
#: (the cameras' ring lights on and a short exposure: only the spheres stay bright).
REFLECTIVE_EXPOSURE = 0.3


class SessionError(MarkerlabError):
    """A session request is invalid (bad option, existing output)."""


@dataclass(frozen=True)
class SessionSpec:
    """Everything that determines a synthetic session (defaults: the demo session).

    Attributes
    ----------
    cameras : int
        Number of cameras, 2..12, on a ring around the volume (:func:`rig.default_rig`).
    size : (int, int)
        Image (width, height), pixels.
    frames, static_frames : int
        Frames of the walking trial and of the static (standing) trial.
    calibration_frames : int
        Frames of the hand-held board. The calibration footage is a time-lapse: its frames
        are spread over `calibration_duration` seconds of board motion.
    calibration_duration : float
        Seconds.
    rate : float
        Frame rate, frames per second.
    seed : int
        Seeds the rig's variations, the board motion and the sensor noise.
    noise : float or mapping of str to float
        Gaussian sensor noise, grey levels (0 = none); a mapping gives it per camera name
        (``{"cam_02": 8.0}``), the cameras it does not name keeping the default 2.0.
    blur : float or mapping of str to float
        Defocus, Gaussian sigma in pixels (0 = none); a mapping gives it per camera name
        (``{"cam_02": 1.2}``), the cameras it does not name keeping the default (0.6 px).
    motion_blur : int
        Sub-frames averaged over the exposure (0 or 1 = none).
    exposure : float
        Exposure time of motion blur, seconds.
    time_offsets : mapping of str to float, optional
        Per camera name, its exposure instants minus the common instants, seconds (positive:
        later); cameras not named are at 0. The truth stays at the common instants.
    calibration_burst : int
        0: the calibration footage is a time-lapse. Otherwise it comes in bursts of this many
        consecutive frames (at `rate`), the bursts spread evenly over `calibration_duration`
        (`calibration_frames` in all).
    jpeg_quality : int, optional
        Every image (floor stills, calibration footage, trials) JPEG-compressed at this quality
        (1..100) and decoded again before it is written, as a camera streaming MJPEG does.
    markers : {"aruco", "colour", "spheres"}
        Landmark markers as ArUco tags or coloured spheres (clusters are tags for both); or
        ``"spheres"``: identical spheres on every landmark and on the cluster plates, as
        commercial systems use (:class:`scene.MarkerSet`), in a dark lab, the subject in a
        black suit.
    colours : int
        ``"spheres"``: colour groups, 1 (white spheres) to 4.
    reflective : bool
        ``"spheres"``: retro-reflective spheres; the trials are filmed with ring lights and a
        short exposure (:data:`REFLECTIVE_EXPOSURE`): bright discs on a dark image. The
        calibration footage and the floor still are filmed in the lab's light.
    cluster_tags : bool
        ``"spheres"``: ArUco tag plates as clusters, spheres on the landmarks only.
    sphere_diameter : float
        ``"spheres"``: metres (25 mm; coloured landmark spheres are 30 mm).
    images : bool
        PNG folders (byte-identical for the same arguments) instead of mp4 videos.
    supersample : int
        Samples per pixel along each axis (1..4).
    tag_size : float
        Black-square side of every tag, metres.
    dictionary : str
        OpenCV ArUco dictionary of the tags.
    height : float
        Subject height, metres.
    model : {"default", "plugingait"}
        The marker set the subject wears and the model session.toml names: markerlab's
        landmark tags and cluster plates for its lower-limb model (medial markers off in the
        walking trial), or Plug-in Gait's lower-body markers as tags
        (:mod:`synthetic_images.plugingait`; with ``markers="aruco"`` only), with the subject
        file ``subject.toml`` of its measurements and the truth from Plug-in Gait.
    calibration_board, floor_board : BoardSpec or dict
        The ChArUco boards (a dict has the keys of session.toml: squares, square_length,
        marker_length, dictionary, inverted, legacy; None = the default); defaults 8 x 6
        squares of 75 mm and 10 x 7 squares of 120 mm, DICT_5X5_100.
    """

    cameras: int = 4
    size: tuple = (1280, 720)
    frames: int = 100
    static_frames: int = 5
    calibration_frames: int = 60
    calibration_duration: float = 30.0
    rate: float = 50.0
    seed: int = 0
    noise: float = _DEFAULT_NOISE          # or a dict {camera name: grey levels}
    blur: float = 0.6
    motion_blur: int = 0
    exposure: float = 0.008
    markers: str = "aruco"
    colours: int = 1
    reflective: bool = False
    cluster_tags: bool = False
    sphere_diameter: float = 0.025
    images: bool = False
    supersample: int = 1
    tag_size: float = 0.07
    dictionary: str = "DICT_4X4_50"
    height: float = 1.75
    calibration_board: BoardSpec = field(default_factory=lambda: CALIBRATION_BOARD)
    floor_board: BoardSpec = field(default_factory=lambda: FLOOR_BOARD)
    time_offsets: Mapping | None = None
    calibration_burst: int = 0
    jpeg_quality: int | None = None
    model: str = "default"

    def __post_init__(self):
        for name, default in (("calibration_board", CALIBRATION_BOARD), ("floor_board", FLOOR_BOARD)):
            value = getattr(self, name)
            object.__setattr__(self, name, default if value is None else _board(value))
        names = [f"cam_{k:02d}" for k in range(int(self.cameras))]
        object.__setattr__(self, "time_offsets", _per_camera(self.time_offsets, "time_offsets", names,
                                                             "seconds", signed=True) or None)
        if isinstance(self.blur, Mapping):
            object.__setattr__(self, "blur", _per_camera(self.blur, "blur", names, "px"))
        checks = [
            (2 <= int(self.cameras) <= 12, "cameras", "2..12"),
            (int(self.frames) >= 1, "frames", ">= 1"),
            (int(self.static_frames) >= 1, "static_frames", ">= 1"),
            (int(self.calibration_frames) >= 1, "calibration_frames", ">= 1"),
            (float(self.rate) > 0, "rate", "> 0 frames per second"),
            (all(float(v) >= 0 for v in (self.noise.values() if isinstance(self.noise, dict)
                                         else [self.noise])), "noise", ">= 0 grey levels"),
            (isinstance(self.blur, dict) or float(self.blur) >= 0, "blur", ">= 0 px"),
            (int(self.motion_blur) >= 0, "motion_blur", ">= 0 sub-frames"),
            (self.markers in ("aruco", "colour", "spheres"), "markers", "'aruco', 'colour' or 'spheres'"),
            (int(self.colours) in (1, 2, 3, 4), "colours", "1..4 sphere colour groups"),
            (int(self.colours) == 1 or self.markers == "spheres", "colours",
             "1 unless markers='spheres' (colour groups are for identical spheres)"),
            (not (self.reflective or self.cluster_tags) or self.markers == "spheres",
             "reflective" if self.reflective else "cluster_tags", "False unless markers='spheres'"),
            (not self.reflective or int(self.colours) == 1, "colours",
             "1 with reflective spheres (they are all alike)"),
            (0.005 <= float(self.sphere_diameter) <= 0.1, "sphere_diameter", "0.005..0.1 metres"),
            (self.model in MODELS, "model", " or ".join(map(repr, MODELS))),
            (self.model == "default" or self.markers == "aruco", "markers",
             "'aruco' with model 'plugingait' (its markers are tags)"),
            (int(self.calibration_burst) >= 0, "calibration_burst", ">= 0 frames"),
            (self.jpeg_quality is None or 1 <= int(self.jpeg_quality) <= 100, "jpeg_quality",
             "1..100 (or None: no compression)"),
        ]
        for ok, name, want in checks:
            if not ok:
                raise SessionError(f"Expected `{name}` {want}, got {getattr(self, name)!r}.")
        size = tuple(int(v) for v in self.size)
        if len(size) != 2 or size[0] < 64 or size[1] < 48:
            raise SessionError(f"Expected `size` (width, height) of at least (64, 48), got {self.size!r}.")
        object.__setattr__(self, "size", size)
        times = self.calibration_times()
        if times.size > 1 and np.any(np.diff(times) <= 0):
            raise SessionError(
                f"Calibration bursts of {self.calibration_burst} frames at {self.rate:g} frames/s "
                f"overlap: {self.calibration_frames} frames in {self.calibration_duration:g} s. "
                "Likely fix: fewer calibration frames, shorter bursts or a longer duration.")

    def camera_offset(self, k: int) -> float:
        """Time offset of camera `k` (seconds): its exposure instants minus the common ones."""
        return float((self.time_offsets or {}).get(f"cam_{k:02d}", 0.0))

    def camera_blur(self, k: int) -> float:
        """Defocus sigma of camera `k`, pixels."""
        if isinstance(self.blur, dict):
            return float(self.blur.get(f"cam_{k:02d}", _default("blur")))
        return float(self.blur)

    def calibration_times(self) -> np.ndarray:
        """Nominal instants (calibration_frames,) of the calibration frames, seconds: a
        time-lapse over `calibration_duration`, or bursts of `calibration_burst` consecutive
        frames centred on evenly spread instants."""
        n, burst = int(self.calibration_frames), int(self.calibration_burst)
        duration = float(self.calibration_duration)
        if burst <= 0:
            return np.linspace(0.0, duration, n, endpoint=False) + 0.5 * duration / n
        n_bursts = -(-n // burst)
        centres = (np.arange(n_bursts) + 0.5) * duration / n_bursts
        within = (np.arange(burst) - 0.5 * (burst - 1)) / float(self.rate)
        return (centres[:, None] + within[None, :]).ravel()[:n]

    @classmethod
    def from_options(cls, spec: SessionSpec | None = None, **options) -> SessionSpec:
        """`spec` (default: the defaults) with the fields named in `options` replaced.

        Raises
        ------
        SessionError
            An option that is not a field (the message lists the fields).
        """
        names = [f.name for f in fields(cls)]
        unknown = [k for k in options if k not in names]
        if unknown:
            raise SessionError(f"Unknown session option(s) {', '.join(map(repr, unknown))}. Likely fix: "
                               f"use the fields of SessionSpec: {', '.join(names)}.")
        return cls(**options) if spec is None else replace(spec, **options)

    @property
    def marker_set(self) -> MarkerSet:
        if self.markers != "spheres":
            return MarkerSet(kind=self.markers, dictionary=self.dictionary, tag_size=self.tag_size)
        return MarkerSet(kind="spheres", dictionary=self.dictionary, tag_size=self.tag_size,
                         sphere_diameter=float(self.sphere_diameter), colour_groups=int(self.colours),
                         reflective=bool(self.reflective), cluster_tags=bool(self.cluster_tags))

    def subject(self) -> Subject:
        """The walking subject: crosses the volume along +X, centred on it."""
        duration = self.frames / self.rate
        speed = float(np.clip(WALK_LENGTH / duration, 0.8, 1.4))
        distance = speed * duration
        c = volume_centre(self.floor_board)
        stride = 1.05 + 0.5 * (1.4 - speed)
        kind = PlugInGaitSubject if self.model == "plugingait" else Subject
        return kind(height=self.height, speed=speed, start=(c[0] - distance / 2, c[1]),
                    stride_time=stride, phase=0.05,
                    site_geometry=SPHERE_SITES if self.markers == "spheres" else None)

    def room(self) -> list:
        """The static background (:func:`scene.room`): a light room, or for sphere sessions a
        motion-capture lab's dark one (:data:`LAB_TONE`)."""
        if self.markers == "spheres":
            return room(seed=self.seed, floor_board=self.floor_board, tone=LAB_TONE)
        return room(seed=self.seed, floor_board=self.floor_board)

    def camera_noise(self, name: str) -> float:
        """The sensor noise of the camera called `name`, grey levels."""
        if isinstance(self.noise, dict):
            return float(self.noise.get(name, _DEFAULT_NOISE))
        return self.noise

    def rig(self) -> list[Camera]:
        return default_rig(self.cameras, self.size, seed=self.seed, floor_board=self.floor_board)

    def trials(self) -> list[Trial]:
        """The trials, in session order: standing still near the volume's centre, then walking
        across it without the medial markers (Plug-in Gait's marker set has none)."""
        c = volume_centre(self.floor_board)
        return [Trial("static", static=True, frames=int(self.static_frames), position=(c[0] - 0.1, c[1])),
                Trial("walking", static=False, frames=int(self.frames),
                      remove=MEDIAL if self.model == "default" else ())]

    def geometry(self, trial: Trial, times: np.ndarray, *, worn: bool = True):
        """The subject, its state and its markers (:class:`scene.MarkerGeometry`, landmark tags
        at their own sizes) in `trial` at `times` (s); ``worn=False`` keeps every marker,
        the ones the trial removes included."""
        subject = self.subject()
        state = subject.state(times, static=trial.static, position=trial.position or (0.0, 0.0))
        geo = marker_geometry(subject, state, self.marker_set, remove=trial.remove if worn else ())
        return subject, state, sized_landmark_tags(geo, subject, self.marker_set)


@dataclass(frozen=True)
class Trial:
    """A trial of a synthetic session.

    Attributes
    ----------
    name : str
    static : bool
        The subject stands still (the static calibration trial).
    frames : int
    remove : tuple of str
        Landmark markers not worn in this trial.
    position : (float, float) or None
        Where a standing subject stands, lab metres (None: the walk's own path).
    """

    name: str
    static: bool
    frames: int
    remove: tuple = ()
    position: tuple | None = None


# the names benchmarks/render.py imports
_trials = SessionSpec.trials
_geometry = SessionSpec.geometry


# ----------------------------------------------------------------------------- scene timing
def _sub_offsets(spec: SessionSpec) -> np.ndarray:
    n = int(spec.motion_blur)
    if n <= 1:
        return np.zeros(1)
    return (np.arange(n) / (n - 1) - 0.5) * spec.exposure


def sized_landmark_tags(geo, subject: Subject, markers) -> object:
    """Print each landmark tag at its site's own size (``Site.size``, e.g. smaller tags on the
    knees, ankles and feet than on the clusters; None keeps the marker set's size). The tag
    keeps its centre, orientation and id; its quiet zone scales with it; its corners move.
    Modifies and returns `geo` (a :class:`scene.MarkerGeometry`)."""
    if markers.kind != "aruco":
        return geo
    ids = markers.ids(subject.landmarks, subject.clusters)
    for label, site in subject.sites.items():
        if site.size is None or label not in geo.points:
            continue
        k = geo.owners[label][1]
        name, T, _ = geo.plates[k]
        ts = float(site.size)
        border = markers.border_width * ts / markers.tag_size
        geo.plates[k] = (name, T, tag_texture(markers.dictionary, ids[label], ts, border=border))
        h = ts / 2
        for q, (u, v) in enumerate(((-h, -h), (h, -h), (h, h), (-h, h))):
            geo.points[f"{label}_c{q}"] = T[:, :3, 0] * u + T[:, :3, 1] * v + T[:, :3, 3]
    return geo


def _calibration_times(spec: SessionSpec) -> np.ndarray:
    return spec.calibration_times()


def _default(name: str):
    """The default of a :class:`SessionSpec` field."""
    return next(f.default for f in fields(SessionSpec) if f.name == name)


def _per_camera(value, name: str, cameras, unit: str, *, signed: bool = False) -> dict:
    """A mapping camera name -> number, checked against the rig's `cameras` ({} for None)."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise SessionError(f"Expected `{name}` as a mapping of camera name to {unit}, got {value!r}.")
    unknown = [k for k in value if k not in cameras]
    if unknown:
        raise SessionError(f"`{name}` names camera(s) {unknown} that the rig does not have; its "
                           f"cameras are {list(cameras)}.")
    out = {}
    for k in cameras:
        if k not in value:
            continue
        try:
            v = float(value[k])
        except (TypeError, ValueError):
            v = float("nan")
        if not np.isfinite(v) or (not signed and v < 0):
            raise SessionError(f"Expected `{name}` of camera {k!r} as a {'finite' if signed else '>= 0'} "
                               f"number of {unit}, got {value[k]!r}.")
        out[k] = v
    return out



# ----------------------------------------------------------------------------- writers
class _FrameWriter:
    """One camera's frames: an mp4 (cv2.VideoWriter, mp4v) or a PNG folder."""

    def __init__(self, path: Path, size, rate: float, images: bool):
        self.images = images
        self.path = path
        self.k = 0
        if images:
            path.mkdir(parents=True, exist_ok=True)
            self.writer = None
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(rate),
                                          tuple(size))
            if not self.writer.isOpened():
                raise SessionError(f"OpenCV cannot write the video {path} (mp4v); use images=True "
                                   "for PNG folders.")

    def write(self, frame: np.ndarray) -> None:
        if self.images:
            cv2.imwrite(str(self.path / f"{self.k:06d}.png"), frame)
        else:
            self.writer.write(frame)
        self.k += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def _media(spec: SessionSpec, folder: str, name: str) -> str:
    return f"{folder}/{name}" if spec.images else f"{folder}/{name}.mp4"


_PROGRESS = None


def _tick(n: int = 1) -> None:
    if _PROGRESS is not None:
        _PROGRESS.put(n)


def _render_camera(args) -> str:
    """Render every video of one camera (run in a worker process)."""
    spec, k, out = args
    out = Path(out)
    cam = spec.rig()[k]
    renderer = CameraRenderer(cam, supersample=spec.supersample, static=spec.room())
    # the trials of retro-reflective spheres: ring lights on, a short exposure
    trial_renderer = (CameraRenderer(cam, supersample=spec.supersample, static=spec.room(),
                                     exposure=REFLECTIVE_EXPOSURE) if spec.reflective else renderer)

    blur, offset = spec.camera_blur(k), spec.camera_offset(k)

    def finished(img, video, frame):
        rng = np.random.default_rng([spec.seed, video, k, frame])
        out = finish(img, rng=rng, noise=spec.camera_noise(cam.name), blur=blur)
        if spec.jpeg_quality is not None:
            ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(spec.jpeg_quality)])
            out = cv2.imdecode(data, cv2.IMREAD_COLOR)
        return out

    # floor board still
    img = renderer.render([board_plane(spec.floor_board, floor_board_pose())])
    (out / "floor").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "floor" / f"{cam.name}.png"), finished(img, 0, 0))
    _tick()
    # calibration footage
    offsets = _sub_offsets(spec)
    cameras = spec.rig()
    times = _calibration_times(spec)
    sub_times = (times[:, None] + offset + offsets[None, :]).reshape(-1)
    poses = board_motion(sub_times, cameras, spec.calibration_board, seed=spec.seed,
                         duration=spec.calibration_duration, floor_board=spec.floor_board)
    texture = spec.calibration_board.texture()
    writer = _FrameWriter(out / _media(spec, "calibration", cam.name), spec.size, spec.rate, spec.images)
    for i in range(times.size):
        acc = None
        for j in range(offsets.size):
            img = renderer.render([board_plane(spec.calibration_board, poses[i * offsets.size + j], texture)])
            acc = img if acc is None else acc + img
        writer.write(finished(acc / offsets.size, 1, i))
        _tick()
    writer.close()
    # trials
    for v, trial in enumerate(spec.trials(), start=2):
        times = np.arange(trial.frames) / spec.rate
        sub_times = (times[:, None] + offset + offsets[None, :]).reshape(-1)
        _, _, geo = spec.geometry(trial, sub_times)
        writer = _FrameWriter(out / _media(spec, f"trials/{trial.name}", cam.name), spec.size,
                              spec.rate, spec.images)
        for i in range(times.size):
            acc = None
            for j in range(offsets.size):
                img = trial_renderer.render(geo.objects(i * offsets.size + j))
                acc = img if acc is None else acc + img
            writer.write(finished(acc / offsets.size, v, i))
            _tick()
        writer.close()
    return cam.name


# ----------------------------------------------------------------------------- truth
def _truth_trial(spec: SessionSpec, trial: Trial, cameras, model, truth: TruthFolder) -> None:
    times = np.arange(trial.frames) / spec.rate
    _, _, geo = spec.geometry(trial, times)
    _, _, full = spec.geometry(trial, times, worn=False)
    name = trial.name
    labels = list(geo.points)
    pos = np.stack([geo.points[lab] for lab in labels], axis=1)
    write_markers(truth.markers(name), labels, pos)
    # model truth from the true positions of every marker (medial ones included)
    markers_all = {lab: full.points[lab] for lab in full.points}
    with warnings.catch_warnings():
        # Plug-in Gait on a trial under 10 frames: progression along +X, the walking direction
        warnings.filterwarnings("ignore", "the trial: the pelvis is not seen", RuntimeWarning)
        poses = model.skeletal_poses(markers_all)
    write_poses(truth.poses(name), poses)
    write_angles(truth.angles(name), times, model.angle_table(poses, degrees=True))
    # projections and visibility
    normals = np.stack([geo.normals[lab] for lab in labels], axis=1)
    owners = [geo.owners[lab] for lab in labels]
    caps = (np.stack([c[1] for c in geo.capsules], axis=1), np.stack([c[2] for c in geo.capsules], axis=1),
            np.array([c[3] for c in geo.capsules]))
    plates = (np.stack([p[1] for p in geo.plates], axis=1),
              np.array([p[2].extent for p in geo.plates])) if geo.plates else None
    spheres = ((np.stack([s[1] for s in geo.spheres], axis=1), np.array([s[2] for s in geo.spheres]))
               if geo.spheres else None)
    res = {key: [] for key in ("uv", "in_image", "facing", "unoccluded", "visible")}
    chunk = 64                  # frames at a time: memory stays bounded for long trials
    for cam in cameras:
        parts = {key: [] for key in res}
        for a in range(0, pos.shape[0], chunk):
            sl = slice(a, a + chunk)
            vis = point_visibility(
                cam, pos[sl], normals=normals[sl], owners=owners,
                capsules=(caps[0][sl], caps[1][sl], caps[2]),
                plates=None if plates is None else (plates[0][sl], plates[1]),
                spheres=None if spheres is None else (spheres[0][sl], spheres[1]))
            for key in res:
                parts[key].append(vis[key])
        for key in res:
            res[key].append(np.concatenate(parts[key]))
    write_projections(truth.projections(name), labels=labels, cameras=[c.name for c in cameras], time=times,
                      visibility={k: np.stack(v) for k, v in res.items()})


def _plugingait_truth_model(spec: SessionSpec, subject_file: Path):
    """Plug-in Gait calibrated on the true static trial (every tag centre where it is, in
    every frame) with the measurements of `subject_file`: the model of the session's truth."""
    from kinematics.plugingait import calibrate, load_subject

    static = next(t for t in spec.trials() if t.static)
    _, _, full = spec.geometry(static, np.arange(static.frames) / spec.rate, worn=False)
    return calibrate(full.points, load_subject(subject_file), where="the true static trial")


def _truth_boards(spec: SessionSpec, cameras, truth: TruthFolder) -> None:
    board = spec.calibration_board
    times = _calibration_times(spec)
    T = board_motion(times, cameras, board, seed=spec.seed, duration=spec.calibration_duration,
                     floor_board=spec.floor_board)
    local = board.corners_local()
    corners = np.einsum("nij,kj->nki", T[:, :3, :3], local) + T[:, None, :3, 3]
    normals = np.broadcast_to(-T[:, None, :3, 2], corners.shape)
    uv, visible = [], []
    for cam in cameras:
        vis = point_visibility(cam, corners, normals=normals)
        uv.append(vis["uv"])
        visible.append(vis["visible"])
    write_board(truth.board, T_lab_board=T, corners=corners, time=times, uv=np.stack(uv),
                visible=np.stack(visible), cameras=[c.name for c in cameras])
    Tf = floor_board_pose()
    fl = spec.floor_board.corners_local() @ Tf[:3, :3].T + Tf[:3, 3]
    uv, visible = [], []
    for cam in cameras:
        vis = point_visibility(cam, fl[None], normals=np.broadcast_to([0.0, 0.0, 1.0], fl[None].shape))
        uv.append(vis["uv"][0])
        visible.append(vis["visible"][0])
    write_floor(truth.floor, T_lab_board=Tf, corners=fl, uv=np.stack(uv), visible=np.stack(visible),
                cameras=[c.name for c in cameras])


# ----------------------------------------------------------------------------- session.toml
def _document(spec: SessionSpec, cameras, model=None) -> dict:
    """The session.toml content of the rendered session (:func:`capture.app.session.session_document`)."""
    names = [c.name for c in cameras]
    ms = spec.marker_set
    subject = spec.subject()
    markers = {"kind": spec.markers, "dictionary": ms.dictionary, "tag_size": ms.tag_size,
               "tag_border": ms.border_width, "ids": ms.ids(subject.landmarks, subject.clusters)}
    sizes = {lab: float(site.size) for lab, site in subject.sites.items()
             if spec.markers == "aruco" and site.size is not None and site.size != ms.tag_size}
    if sizes:
        markers["tag_sizes"] = sizes
    if spec.markers == "colour":
        markers["sphere_diameter"] = ms.sphere_diameter
        markers["colours"] = {lab: list(rgb) for lab, rgb in ms.colours(subject.landmarks).items()}
    if spec.markers == "spheres":
        markers = {"kind": "spheres", "sphere_diameter": ms.sphere_diameter}
        if ms.cluster_tags:
            markers.update({"dictionary": ms.dictionary, "tag_size": ms.tag_size,
                            "tag_border": ms.border_width, "ids": ms.ids(subject.landmarks)})
        groups = ms.sphere_colours(subject.landmarks)
        paints = sorted(set(groups.values()))
        markers["colours"] = paints[0] if len(paints) == 1 else groups
    trials = {}
    for t in spec.trials():
        worn = [lab for lab in subject.landmarks if lab not in t.remove]
        trials[t.name] = {"static": t.static, "frames": t.frames,
                          "videos": {n: _media(spec, f"trials/{t.name}", n) for n in names},
                          "landmarks": worn}
    # session.toml's noise is one number (a per-camera noise is not recorded)
    synthetic = {"seed": spec.seed, **({} if isinstance(spec.noise, dict) else {"noise": spec.noise}),
                 "blur": spec.blur, "motion_blur": spec.motion_blur, "supersample": spec.supersample,
                 "height": spec.height, "calibration_duration": spec.calibration_duration,
                 "truth": "truth"}
    # what only the newer options set, so that sessions without them keep their bytes
    extra = {"exposure": spec.exposure if spec.exposure != _default("exposure") else None,
             "time_offsets": spec.time_offsets, "calibration_burst": spec.calibration_burst or None,
             "jpeg_quality": spec.jpeg_quality}
    synthetic.update({k: v for k, v in extra.items() if v is not None})
    return session_document(
        name="synthetic", frame_rate=spec.rate, media="images" if spec.images else "video",
        calibration_times=CALIBRATION_TIMES if spec.calibration_burst else None,
        cameras=names, calibration={n: _media(spec, "calibration", n) for n in names},
        floor={n: f"floor/{n}.png" for n in names},
        calibration_board=spec.calibration_board.as_dict(), floor_board=spec.floor_board.as_dict(),
        markers=markers, trials=trials, static_trial="static",
        model=spec.model if model is None else str(model),
        subject=SUBJECT_FILE if spec.model == "plugingait" else None, synthetic=synthetic)


# ----------------------------------------------------------------------------- API
def make_session(out_dir, spec: SessionSpec | None = None, *, processes: int | None = None,
                 overwrite: bool = False, progress: bool | Callable[[int, int], None] = False,
                 model=None, **options) -> Path:
    """Render a synthetic session folder with complete ground truth.

    Parameters
    ----------
    out_dir : str or Path
        The session folder to create (must be empty or absent unless `overwrite`).
    spec : SessionSpec, optional
        What to render (default: :class:`SessionSpec`'s defaults, the demo session).
    processes : int, optional
        Worker processes (default: up to 2, one camera each at a time).
    overwrite : bool
        Replace an existing non-empty folder.
    progress : bool or callable
        True shows progress (a bar on a terminal: kinematics.progress); a callable gets ``(done, total)`` camera-frames.
    model : str or Path, optional
        Model file for the truth (default: the package's lower-limb model); ``"plugingait"``
        is ``model="plugingait"`` of :class:`SessionSpec`: Plug-in Gait's marker set, calibrated
        on the true static trial for the truth.
    **options
        Fields of :class:`SessionSpec` (``cameras=4, size=(1280, 720), frames=100, seed=0,
        noise=2.0, markers="aruco", images=False, ...``), replacing those of `spec`.

    Returns
    -------
    Path
        The session folder.

    Raises
    ------
    SessionError
        An invalid or unknown option, or a non-empty `out_dir` without `overwrite`.
    """
    if model is not None and str(model) == "plugingait":
        options["model"], model = "plugingait", None
    spec = SessionSpec.from_options(spec, **options)
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise SessionError(f"Output folder {out} exists and is not empty; choose another folder or "
                               "pass overwrite=True (--overwrite).")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    from kinematics.model import load_model

    rig = spec.rig()
    truth = TruthFolder(out / "truth")
    write_rig(truth.rig, rig)
    if spec.model == "plugingait":
        model_obj = _plugingait_truth_model(spec, subject_toml(out / SUBJECT_FILE, spec.subject()))
    else:
        model_obj = load_model(model)
    for trial in spec.trials():
        _truth_trial(spec, trial, rig, model_obj, truth)
    _truth_boards(spec, rig, truth)
    if spec.calibration_burst:
        write_frame_times(out / CALIBRATION_TIMES, spec.calibration_times())
    write_session(out, _document(spec, rig, model))

    per_camera = 1 + spec.calibration_frames + sum(t.frames for t in spec.trials())
    total = per_camera * spec.cameras
    bar = None
    if progress is True:
        from kinematics.progress import progress_bar

        bar = progress_bar(total=total, unit="frame", desc="rendering", leave=False)
    report = (bar.update if bar is not None else None)
    done = 0

    def advance(n):
        nonlocal done
        done += n
        if report is not None:
            report(n)
        elif callable(progress):
            progress(done, total)

    jobs = [(spec, k, str(out)) for k in range(spec.cameras)]
    n_proc = min(spec.cameras, processes if processes is not None else min(2, os.cpu_count() or 1))
    try:
        if n_proc <= 1:
            global _PROGRESS
            _PROGRESS = _ListQueue(advance)
            try:
                for job in jobs:
                    _render_camera(job)
            finally:
                _PROGRESS = None
        else:
            _run_workers(jobs, n_proc, advance)
    finally:
        if bar is not None:
            bar.close()
    return out


def _run_workers(jobs, n_proc: int, advance) -> None:
    """Render each job in a fresh interpreter (``python -m synthetic_images.session --worker``).

    Fresh processes rather than ``multiprocessing``: forking a parent whose OpenCV or BLAS
    threads hold a lock deadlocks, and "spawn" re-imports the caller's main script (which
    would have to be guarded by ``if __name__ == "__main__"``). Each worker reads its job
    (pickled) on stdin and reports one line per rendered frame on stdout.
    """
    import pickle
    import selectors
    import subprocess
    import sys
    import tempfile

    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    pending = list(jobs)
    running = {}
    sel = selectors.DefaultSelector()
    try:
        while pending or running:
            while pending and len(running) < n_proc:
                job = pending.pop(0)
                err = tempfile.TemporaryFile()
                proc = subprocess.Popen([sys.executable, "-m", "synthetic_images.session", "--worker"],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err,
                                        env=env)
                proc.stdin.write(pickle.dumps(job))
                proc.stdin.close()
                running[proc.stdout] = (proc, err, job)
                sel.register(proc.stdout, selectors.EVENT_READ)
            for key, _ in sel.select(timeout=1.0):
                line = key.fileobj.readline()
                if line:
                    advance(int(line))
                    continue
                sel.unregister(key.fileobj)
                proc, err, job = running.pop(key.fileobj)
                if proc.wait() != 0:
                    err.seek(0)
                    tail = err.read().decode(errors="replace")[-2000:]
                    raise SessionError(f"Rendering camera {job[1]} failed (exit {proc.returncode}):\n{tail}")
                err.close()
    finally:
        for proc, err, _ in running.values():
            proc.kill()
            proc.wait()
            err.close()
        sel.close()


def _board(value) -> BoardSpec:
    if isinstance(value, BoardSpec):
        return value
    try:
        d = dict(value)
        d.pop("type", None)
        d["squares"] = tuple(d.get("squares", BoardSpec.squares))
        return BoardSpec(**d)
    except TypeError as exc:
        raise SessionError(f"Expected a board as BoardSpec or a table with squares, square_length, "
                           f"marker_length, dictionary, inverted, legacy; got {value!r} ({exc}).") from None


class _ListQueue:
    """In-process stand-in for the progress queue."""

    def __init__(self, callback):
        self.callback = callback

    def put(self, n):
        self.callback(n)


class _StdoutTicks:
    """Progress of a worker process: one line per rendered frame on stdout."""

    def __init__(self, stream):
        self.stream = stream

    def put(self, n):
        self.stream.write(f"{int(n)}\n".encode())
        self.stream.flush()


def _worker_main() -> int:
    import pickle
    import sys

    global _PROGRESS
    cv2.setNumThreads(1)
    job = pickle.loads(sys.stdin.buffer.read())
    _PROGRESS = _StdoutTicks(sys.stdout.buffer)
    _render_camera(job)
    return 0


if __name__ == "__main__":
    import sys

    if sys.argv[1:] == ["--worker"]:
        sys.exit(_worker_main())
