"""Session folders: ``session.toml`` read and validated, with the paths of everything in it.

A session folder (DESIGN.md) holds ``session.toml`` (schema in ``docs/session.md``), the
calibration footage, the floor-board stills, the trials, and after processing ``output/``.
This module is the one reader and writer of that file: :func:`load_session` reads it, checks
every key (unknown keys, missing keys, wrong types and values, and files that do not exist
are errors whose message names the key, the file and the fix) and returns a
:class:`Session`; :func:`session_document` builds its content and :func:`write_session`
writes it (as :func:`synthetic_images.session.make_session` does for rendered sessions).

Schema (format 1)::

    static_trial = "static"                   # a trial below with static = true
    exclude_cameras = ["cam_03"]              # optional: cameras left out of every step
    [session]     format = 1, frame_rate = 50.0 (frames per second), name, media, synthetic
    [cameras]     names = ["cam_00", ...]; [cameras.calibration] / [cameras.floor]:
                  <camera> = "relative/path" (video file or image folder / still image);
                  optional: calibration_times = "relative/path" (the nominal instant of each
                  calibration frame, seconds, one per line: footage in bursts), and
                  [cameras.time_offsets] <camera> = seconds (known exposure offsets against
                  the first camera; cameras not named are at 0)
    [calibration_board], [floor_board]
                  type = "charuco", squares = [nx, ny], square_length, marker_length
                  (metres), dictionary, inverted, legacy
    [markers]     kind = "aruco" | "colour" | "spheres", dictionary, tag_size (metres), tag_border,
                  [markers.ids] <label> = tag id; colour: sphere_diameter,
                  [markers.colours] <label> = [r, g, b] (0..255); spheres: sphere_diameter,
                  colours = "white" (one group for all) or [markers.colours] <label> = group
                  (a name of capture.blobs.SPHERE_COLOURS or [r, g, b]), hand_labels =
                  "relative/path" (one static frame labelled by hand), facing = [x, y];
                  tags (dictionary, ids, ...) optional
    [trials.<name>] static = bool, frames, landmarks = [...],
                  [trials.<name>.videos] <camera> = "relative/path"
    [model]       file = "default" | "plugingait" | "path/to/model.toml",
                  subject = "subject.toml" (Plug-in Gait's measurements; with "plugingait" only)
    [synthetic]   seed, noise, blur, motion_blur, supersample, height,
                  calibration_duration, truth = "truth", and when set: exposure,
                  time_offsets, calibration_burst, jpeg_quality   (rendered sessions only)

Paths are relative to the session folder. Lengths are metres, the frame rate is in frames
per second.
"""

from __future__ import annotations

import colorsys
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from kinematics.schema import Schema, read_toml
from kinematics.validation import MarkerlabError

__all__ = ["Processing", "Session", "SessionFileError", "SphereMarkers", "load_session", "read_frame_times",
           "session_document", "write_frame_times", "write_session"]

FORMAT_VERSION = 1
SESSION_FILE = "session.toml"

#: Hue half-width (OpenCV units, 0..180) of the range that detects a colour marker.
COLOUR_HUE_TOLERANCE = 3.0


class SessionFileError(MarkerlabError):
    """session.toml is missing, malformed, or names files that do not exist."""


@dataclass(frozen=True)
class Processing:
    """Processing parameters of the pipeline (the one place their defaults live).

    Attributes
    ----------
    min_cameras : int
        Fewest cameras that must see a marker for it to be triangulated.
    max_gap : int
        Longest gap filled, frames (spline and rigid-body fill): 3 frames (60 ms at 50 Hz),
        because the feet move too fast in swing for longer gaps to be filled to a few mm.
    cutoff : float or None
        Low-pass cut-off of the marker trajectories, Hz (4th-order zero-lag Butterworth,
        Winter 2009); None = no filtering. 12 Hz rather than Winter's 6 Hz, because the paths
        give positions and angles, not derivatives, and a lower cut-off moves the true paths
        of a walk by more than the triangulation noise it removes.
    workers : int or None
        Detection worker processes (None = all cores).
    common_frames : bool
        When a trial's cameras have different frame counts (or not its declared ``frames``),
        use the frames every camera has, with a warning, instead of stopping
        (:mod:`capture.app.preflight`; a hole inside an image folder's numbering stops the run
        whatever this says).
    axes : {"lab", "opensim"}
        The frame of the marker files for other tools (markers.c3d, markers.trc): the lab
        frame (Z up), or OpenSim's ground frame (Y up; ``capture.trajectories.AXES``).
        markers.csv and every other output stay in the lab frame.
    """

    min_cameras: int = 2
    max_gap: int = 3
    cutoff: float | None = 12.0
    workers: int | None = None
    common_frames: bool = False
    axes: str = "lab"


@dataclass(frozen=True)
class SphereMarkers:
    """The identical spheres of a session (``markers.kind = "spheres"``, docs/session.md).

    Attributes
    ----------
    diameter : float
        Sphere diameter, metres.
    colour : str or None
        The colour group of every sphere (``colours = "white"``); None when ``[markers.colours]``
        gives each sphere its own.
    colours : dict label -> str
        Each sphere's colour group (empty with one colour for all).
    ranges : dict str -> ColourRange
        The HSV range that detects each colour group (:data:`capture.blobs.SPHERE_COLOURS`, or
        the hue band of a paint given as ``[r, g, b]``).
    hand_labels : Path or None
        A static frame labelled by hand (C3D, TRC or markerlab CSV): the static trial is
        labelled from it instead of the model's labelling template.
    facing : (float, float) or None
        The horizontal lab direction (x, y) the subject faces in the static trial; None: the
        direction the subject walks in the dynamic trials.
    """

    diameter: float
    colour: str | None
    colours: dict
    ranges: dict
    hand_labels: Path | None = None
    facing: tuple[float, float] | None = None

    @property
    def groups(self) -> tuple[str, ...]:
        """The colour groups, in order (of :attr:`ranges`)."""
        return tuple(self.ranges)

    def groups_of(self, labels) -> dict[str, str]:
        """The colour group of each of `labels` (sphere labels not in ``[markers.colours]`` have
        none and are left out)."""
        if self.colour is not None:
            return {lab: self.colour for lab in labels}
        return {lab: self.colours[lab] for lab in labels if lab in self.colours}


@dataclass(frozen=True)
class Session:
    """A validated session folder.

    Attributes
    ----------
    root : Path
        The session folder.
    path : Path
        Its session.toml.
    name : str
    rate : float
        Frame rate, frames per second.
    cameras : tuple of str
        Camera names, in order (the order of every camera axis).
    calibration : dict camera -> Path
        Calibration footage (video file or image folder).
    floor : dict camera -> Path
        Floor-board still image.
    calibration_board, floor_board : CharucoBoard
    marker_kind : {"aruco", "colour", "spheres"}
    dictionary : str or None
        ArUco dictionary of the marker tags (None: a sphere session without tags).
    marker_set : dict label -> tag id
        The tags (may be empty in a sphere session).
    colours : dict label -> ColourRange
        Coloured markers, one colour each (empty for ArUco-only and sphere sessions).
    trials : dict name -> dict camera -> Path
        Trial videos (or image folders), in file order.
    static_trial : str
    landmarks : dict trial -> tuple of str
        Landmark markers worn in each trial (as declared; may be empty).
    model_file : str
        ``[model] file``: ``"default"`` (the lower-limb model), ``"plugingait"``, or the resolved
        path of a model TOML file (:func:`kinematics.registry.choose_model`).
    subject_path : Path or None
        ``[model] subject``: Plug-in Gait's subject measurements file (TOML, millimetres).
    truth : Path or None
        Ground-truth folder of a synthetic session.
    time_offsets : dict camera -> float
        Known time offsets (``[cameras] time_offsets``), seconds: each camera's exposure
        instants minus the first camera's; empty when not given (they are then estimated).
    calibration_times : Path or None
        File of the calibration frames' nominal instants (``[cameras] calibration_times``);
        None: frame k at ``k / rate``.
    processing : Processing
    spheres : SphereMarkers or None
        The identical spheres of a ``kind = "spheres"`` session.
    frames : dict trial -> int
        The frame count each trial declares (``frames``; trials that declare none are absent).
    excluded : tuple of str
        Cameras of ``cameras.names`` left out of every step (``exclude_cameras``, or
        :meth:`exclude`); they are in none of `cameras`, `calibration`, `floor`, `trials`.
    document : dict
        The parsed TOML.
    """

    root: Path
    path: Path
    name: str
    rate: float
    cameras: tuple[str, ...]
    calibration: dict
    floor: dict
    calibration_board: object
    floor_board: object
    marker_kind: str
    dictionary: str | None
    marker_set: dict
    colours: dict
    trials: dict
    static_trial: str
    landmarks: dict = field(default_factory=dict)
    model_file: str = "default"
    subject_path: Path | None = None
    truth: Path | None = None
    time_offsets: dict = field(default_factory=dict)
    calibration_times: Path | None = None
    processing: Processing = field(default_factory=Processing)
    spheres: SphereMarkers | None = None
    frames: dict = field(default_factory=dict)
    excluded: tuple = ()
    document: dict = field(default_factory=dict, repr=False, compare=False)

    # ------------------------------------------------------------------ paths
    @property
    def output(self) -> Path:
        """The output folder, ``<root>/output``."""
        return self.root / "output"

    @property
    def calibration_dir(self) -> Path:
        """Common folder of the calibration footage (for fingerprints)."""
        return _common_parent(self.calibration.values(), self.root)

    @property
    def floor_dir(self) -> Path:
        """Common folder of the floor stills."""
        return _common_parent(self.floor.values(), self.root)

    def trial_dir(self, trial: str) -> Path:
        """Common folder of a trial's videos."""
        return _common_parent(self.check_trial(trial).values(), self.root)

    def check_trial(self, trial: str) -> dict:
        """The videos of `trial`; raises SessionFileError naming the trials there are."""
        if trial not in self.trials:
            raise SessionFileError(f"No trial {trial!r} in {self.path}; its trials are "
                                   f"{', '.join(self.trials)}. Likely fix: check --trial.")
        return self.trials[trial]

    def trial_sources(self, trial: str) -> dict:
        """``{camera: video or image folder}`` of a trial, in camera order; each must exist."""
        videos = self.check_trial(trial)
        for cam, p in videos.items():
            _need(p, f"trials.{trial}.videos.{cam}", self.path, "video of trial " + repr(trial))
        return dict(videos)

    def worn(self, labels, trial: str) -> dict:
        """The entries of `labels` (``marker_set`` or ``colours``) worn in `trial`: a landmark
        that another trial declares but this one does not (the medial markers of a walking
        trial) is left out; everything else is kept, and all of it when the trial declares no
        landmarks."""
        declared = set(self.landmarks.get(trial, ()))
        if not declared:
            return dict(labels)
        removed = {lab for marks in self.landmarks.values() for lab in marks} - declared
        return {k: v for k, v in labels.items() if k not in removed}

    def calibration_sources(self) -> dict:
        """``{camera: calibration video or image folder}``; each must exist."""
        for cam, p in self.calibration.items():
            _need(p, f"cameras.calibration.{cam}", self.path, "calibration footage")
        return dict(self.calibration)

    def calibration_frame_times(self, n_frames: int):
        """Nominal instants (n_frames,) of the calibration frames, seconds: the
        ``calibration_times`` file, or ``k / rate``.

        Raises
        ------
        SessionFileError
            The file does not hold `n_frames` increasing times.
        """
        import numpy as np

        if self.calibration_times is None:
            return np.arange(n_frames) / self.rate
        times = read_frame_times(self.calibration_times)
        if times.size != n_frames:
            raise SessionFileError(
                f"{self.path}: cameras.calibration_times: {self.calibration_times} holds {times.size} "
                f"times, the calibration footage has {n_frames} frames. Likely fix: one line per "
                "frame, in order.")
        return times

    def floor_images(self) -> dict:
        """``{camera: floor still}``; each must exist."""
        for cam, p in self.floor.items():
            _need(p, f"cameras.floor.{cam}", self.path, "floor-board image")
        return dict(self.floor)

    def truth_angles(self, trial: str) -> Path | None:
        """``truth/<trial>/angles.csv`` of a synthetic session (layout:
        :class:`synthetic_images.truth.TruthFolder`); None for a recorded session."""
        if self.truth is None:
            return None
        from synthetic_images.truth import TruthFolder

        return TruthFolder(self.truth).angles(trial)

    # ------------------------------------------------------------------ model
    @property
    def model(self):
        """The session's model (:class:`kinematics.registry.ModelChoice`) to calibrate."""
        from kinematics.registry import choose_model

        return choose_model(self.model_file)

    @property
    def model_path(self) -> Path | None:
        """The model TOML file named by ``[model] file``; None for a shipped model (``"default"``,
        ``"plugingait"``)."""
        from kinematics.registry import SHIPPED_MODELS

        return None if self.model_file in SHIPPED_MODELS else Path(self.model_file)

    # ------------------------------------------------------------------ fingerprints
    @property
    def clusters(self) -> list[tuple[str, ...]]:
        """Technical cluster labels per segment of the session's model (for rigid-body fill; none
        for Plug-in Gait, whose segments are posed from their landmarks)."""
        try:
            choice = self.model
            if choice.is_plugingait:
                return []
            model = choice.model()
        except MarkerlabError:
            return []
        return [seg.cluster for seg in model.segments.values() if seg.cluster]

    @property
    def calibration_board_spec(self) -> dict:
        return dict(self.document.get("calibration_board", {}))

    @property
    def floor_board_spec(self) -> dict:
        return dict(self.document.get("floor_board", {}))

    @property
    def marker_spec(self) -> dict:
        return dict(self.document.get("markers", {}))

    @property
    def processing_spec(self) -> dict:
        """The processing parameters that change results (not the number of workers; nor
        common_frames, whose frames follow from the recordings, which are fingerprinted)."""
        spec = asdict(self.processing)
        spec.pop("workers")
        spec.pop("common_frames")
        if spec["axes"] == "lab":  # the default: fingerprints as before the option existed
            spec.pop("axes")
        return spec

    def with_processing(self, **changes) -> Session:
        """A copy with processing parameters changed (unknown names are errors)."""
        return replace(self, processing=replace(self.processing, **changes))

    def exclude(self, cameras: Sequence[str], *, source: str = "--exclude-camera") -> Session:
        """A copy without `cameras`: they take part in no step (calibration, tracking).

        Parameters
        ----------
        cameras : sequence of str
            Names of ``cameras.names`` (excluding one twice, or one already excluded, is
            harmless).
        source : str
            Where the names came from, for messages.

        Raises
        ------
        SessionFileError
            A name that is not a camera of the session, or fewer than two cameras left.
        """
        return _excluding(self, cameras, source)


def _common_parent(paths, root: Path) -> Path:
    paths = [str(Path(p).parent) for p in paths]
    return Path(os.path.commonpath(paths)) if paths else root


def _need(path: Path, key: str, source: Path, what: str) -> None:
    if not Path(path).exists():
        raise SessionFileError(f"{source}: {key} = {str(Path(path).name)!r}: the {what} {path} does not "
                               f"exist. Likely fix: copy the file there, or correct {key} in session.toml.")


# =========================================================================== parsing


def _checker(toml: Path) -> Schema:
    """The checker of session.toml's keys (messages name each key by its dotted path)."""
    return Schema(toml, SessionFileError, key_paths=True, docs="docs/session.md")


def _per_camera(c: Schema, value, key: str, cameras: Sequence[str], root: Path) -> dict:
    """``<camera> = "relative/path"`` for every camera, resolved against the session folder."""
    table = c.table(value, key, list(cameras))
    out = {}
    for cam in cameras:
        rel = c.string(table[cam], f"{key}.{cam}")
        out[cam] = (root / rel).resolve() if not Path(rel).is_absolute() else Path(rel)
    return out


def _board(c: Schema, value, key: str):
    from calibration.boards import CharucoBoard

    b = c.table(value, key, ["type", "squares", "square_length", "marker_length", "dictionary"],
                ["inverted", "legacy"])
    c.string(b["type"], f"{key}.type", ["charuco"])
    try:
        return CharucoBoard(c.pair(b["squares"], f"{key}.squares"),
                            c.number(b["square_length"], f"{key}.square_length", positive=True),
                            c.number(b["marker_length"], f"{key}.marker_length", positive=True),
                            c.string(b["dictionary"], f"{key}.dictionary"),
                            inverted=c.boolean(b.get("inverted", False), f"{key}.inverted"),
                            legacy=c.boolean(b.get("legacy", False), f"{key}.legacy"))
    except SessionFileError:
        raise
    except MarkerlabError as exc:
        raise c.fail(key, str(exc), "correct the board definition to match the printed board.") from None


def colour_range(rgb, tolerance: float = COLOUR_HUE_TOLERANCE):
    """The HSV range (OpenCV units) that detects a marker printed or painted in `rgb` (0..255)."""
    from capture.colour import ColourRange

    r, g, b = (float(v) / 255.0 for v in rgb)
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    hue = 180.0 * h
    lo, hi = (hue - tolerance) % 180.0, (hue + tolerance) % 180.0
    return ColourRange((lo, hi), saturation=(max(0.0, 255 * s * 0.45), 255.0),
                       value=(max(0.0, 255 * v * 0.2), 255.0))


def _markers(c: Schema, value, root: Path) -> tuple[str, str | None, dict, dict, SphereMarkers | None]:
    kind = value.get("kind") if isinstance(value, dict) else None
    spheres = kind == "spheres"
    tag_keys = ["dictionary", "ids"]
    m = c.table(value, "markers", ["kind"] + ([] if spheres else tag_keys),
                ["tag_size", "tag_border", "tag_sizes", "sphere_diameter", "colours"]
                + (tag_keys + ["hand_labels", "facing"] if spheres else []))
    kind = c.string(m["kind"], "markers.kind", ["aruco", "colour", "spheres"])
    if spheres and "ids" not in m:                  # spheres only, no tag
        for k in ("dictionary", "tag_size", "tag_border", "tag_sizes"):
            if k in m:
                raise c.fail(f"markers.{k}", "given, but the session has no tags ([markers.ids]).",
                             f"remove markers.{k}, or add [markers.ids] for the tags worn with the spheres.")
        return kind, None, {}, {}, _spheres(c, m, {}, root)
    if "dictionary" not in m:
        raise c.fail("markers.dictionary", "missing: the tags of [markers.ids] need their dictionary.",
                     'add dictionary = "DICT_4X4_50" (the one they were printed from).')
    dictionary = c.string(m["dictionary"], "markers.dictionary")
    from capture.detection import get_dictionary

    try:
        get_dictionary(dictionary)
    except (MarkerlabError, AttributeError, KeyError, TypeError):
        raise c.fail("markers.dictionary", f"{dictionary!r} is not an OpenCV ArUco dictionary.",
                     'use a name such as "DICT_4X4_50".') from None
    for k in ("tag_size", "tag_border", "sphere_diameter"):
        if k in m:
            c.number(m[k], f"markers.{k}", positive=k != "tag_border", minimum=0.0)
    ids_raw = m["ids"]
    if not isinstance(ids_raw, dict) or not ids_raw:
        raise c.fail("markers.ids", f"expected a table of label = tag id, got {ids_raw!r}.",
                     "add [markers.ids] with lines such as RASI = 0.")
    ids = {lab: c.integer(v, f"markers.ids.{lab}", minimum=0) for lab, v in ids_raw.items()}
    capacity = len(get_dictionary(dictionary).bytesList)
    outside = {lab: i for lab, i in ids.items() if i >= capacity}
    if outside:
        lab, i = next(iter(outside.items()))
        more = f" (and {', '.join(f'{k} = {v}' for k, v in list(outside.items())[1:])})" if len(outside) > 1 else ""
        raise c.fail(f"markers.ids.{lab}", f"tag id {i}{more} is not in {dictionary}, whose ids are "
                     f"0..{capacity - 1}.", "give the id printed on the tag, or the dictionary the tags were "
                     "printed from (markers.dictionary).")
    dup = sorted({i for i in ids.values() if list(ids.values()).count(i) > 1})
    if dup:
        raise c.fail("markers.ids", f"tag id(s) {dup} given to more than one label.",
                     "give every tag its own id, as printed.")
    sizes = m.get("tag_sizes", {})
    if not isinstance(sizes, dict):
        raise c.fail("markers.tag_sizes", f"expected a table of label = size in metres, got {sizes!r}.",
                     "write lines such as RLFE = 0.06.")
    for lab, size in sizes.items():
        if lab not in ids:
            raise c.fail(f"markers.tag_sizes.{lab}", f"{lab!r} is not a tag of [markers.ids].",
                         "give sizes only to labels of [markers.ids], or add the label there.")
        c.number(size, f"markers.tag_sizes.{lab}", positive=True)
    colours = {}
    if spheres:
        return kind, dictionary, ids, colours, _spheres(c, m, ids, root)
    if kind == "colour":
        if "colours" not in m:
            raise c.fail("markers.colours", "missing (markers.kind is 'colour').",
                         "add [markers.colours] with lines such as RASI = [255, 0, 0].")
        table = m["colours"]
        if not isinstance(table, dict) or not table:
            raise c.fail("markers.colours", f"expected a table of label = [r, g, b], got {table!r}.",
                         "add lines such as RASI = [255, 0, 0].")
        for lab, rgb in table.items():
            key = f"markers.colours.{lab}"
            if (not isinstance(rgb, list) or len(rgb) != 3
                    or not all(isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v <= 255
                               for v in rgb)):
                raise c.fail(key, f"expected [r, g, b] with values 0..255, got {rgb!r}.",
                             f"write {lab} = [255, 0, 0].")
            if lab in ids:
                raise c.fail(key, f"{lab!r} is both a tag (markers.ids) and a colour marker.",
                             "keep it in one of the two tables.")
            colours[lab] = colour_range(rgb)
    elif "colours" in m:
        raise c.fail("markers.colours", "given, but markers.kind is 'aruco'.",
                     'set kind = "colour", or remove [markers.colours].')
    return kind, dictionary, ids, colours, None


def _sphere_group(c: Schema, value, key: str) -> tuple[str, object]:
    """A colour group of spheres: a name of SPHERE_COLOURS, or [r, g, b] of a paint."""
    from capture.blobs import SPHERE_COLOURS

    if isinstance(value, str):
        if value not in SPHERE_COLOURS:
            raise c.fail(key, f"{value!r} is not a colour group of spheres.",
                         f"use one of {', '.join(SPHERE_COLOURS)}, or [r, g, b] (0..255) of the paint.")
        return value, SPHERE_COLOURS[value]
    if (isinstance(value, list) and len(value) == 3
            and all(isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v <= 255 for v in value)):
        r, g, b = (float(v) / 255.0 for v in value)
        if colorsys.rgb_to_hsv(r, g, b)[1] < 0.3:
            raise c.fail(key, f"{value!r} is too grey to be told from the background by its hue.",
                         'write "white" for white spheres, "bright" for retro-reflective ones.')
        return "rgb({}, {}, {})".format(*(round(float(v)) for v in value)), colour_range(value)
    raise c.fail(key, f"expected a colour group name or [r, g, b] (0..255), got {value!r}.",
                 'write e.g. "white", "red" or [255, 0, 0].')


def _spheres(c: Schema, m: dict, ids: dict, root: Path) -> SphereMarkers:
    """The ``kind = "spheres"`` keys of ``[markers]`` (the tags' keys checked already)."""
    if "sphere_diameter" not in m:
        raise c.fail("markers.sphere_diameter", "missing (markers.kind is 'spheres').",
                     "add sphere_diameter = 0.014 (the spheres' diameter in metres).")
    diameter = c.number(m["sphere_diameter"], "markers.sphere_diameter", positive=True)
    if diameter > 0.1:
        raise c.fail("markers.sphere_diameter", f"{diameter:g} m is larger than any marker sphere.",
                     "give metres, not millimetres (e.g. 0.014).")
    if "colours" not in m:
        raise c.fail("markers.colours", "missing (markers.kind is 'spheres').",
                     'add colours = "white" (one colour for every sphere), or [markers.colours] with '
                     'lines such as RASI = "red".')
    raw = m["colours"]
    colour, colours, ranges = None, {}, {}
    if isinstance(raw, dict):
        if not raw:
            raise c.fail("markers.colours", "empty.", 'give every sphere its colour group, e.g. RASI = "red".')
        for lab, v in raw.items():
            key = f"markers.colours.{lab}"
            if lab in ids:
                raise c.fail(key, f"{lab!r} is both a tag (markers.ids) and a sphere.",
                             "keep it in one of the two tables.")
            colours[lab], rng = _sphere_group(c, v, key)
            ranges.setdefault(colours[lab], rng)
    else:
        colour, rng = _sphere_group(c, raw, "markers.colours")
        ranges[colour] = rng
    hand = None
    if "hand_labels" in m:
        hand = (root / c.string(m["hand_labels"], "markers.hand_labels")).resolve()
        if not hand.is_file():
            raise c.fail("markers.hand_labels", f"the labelled static frame {hand} does not exist.",
                         "correct the path (relative to the session folder), or remove hand_labels to "
                         "label the static trial from the model's template.")
        if hand.suffix.lower() not in (".c3d", ".trc", ".csv"):
            raise c.fail("markers.hand_labels", f"{hand.name} is not a C3D, TRC or markerlab CSV file.",
                         "save the labelled frame as C3D (e.g. from Mokka or Vicon Nexus).")
    facing = None
    if "facing" in m:
        facing = c.numbers(m["facing"], "markers.facing", 2)
        if not (facing[0] ** 2 + facing[1] ** 2) > 1e-12:
            raise c.fail("markers.facing", "is [0, 0], which is no direction.",
                         "give the lab direction the subject faces in the static trial, e.g. [1, 0].")
    return SphereMarkers(diameter, colour, colours, ranges, hand, facing)


def load_session(path) -> Session:
    """Read and validate a session folder's session.toml.

    Parameters
    ----------
    path : str or Path
        The session folder, or its session.toml.

    Returns
    -------
    Session

    Raises
    ------
    SessionFileError
        No session.toml; a file that is not UTF-8 text; invalid TOML; unknown, missing or
        mistyped keys; files that do not exist. The message names the file, the key and the
        fix. A UTF-8 byte-order mark (as Windows Notepad writes) is accepted.
    """
    toml = _session_file(path)
    root = toml.parent.resolve()
    doc = read_toml(toml, what="session file", error=SessionFileError)
    c = _checker(toml)
    c.table(doc, "top level", ["session", "cameras", "calibration_board", "floor_board", "markers", "trials",
                               "static_trial"], ["model", "synthetic", "exclude_cameras"])
    name, rate = _session_table(c, doc["session"], root)
    cameras, calibration, floor, offsets, calibration_times = _cameras(c, doc["cameras"], root)
    calibration_board = _board(c, doc["calibration_board"], "calibration_board")
    floor_board = _board(c, doc["floor_board"], "floor_board")
    kind, dictionary, ids, colours, spheres = _markers(c, doc["markers"], root)
    trials, landmarks, static = _trials(c, doc["trials"], doc["static_trial"], cameras, root)
    model_doc = doc.get("model")
    if spheres is not None and isinstance(model_doc, dict) and model_doc.get("file") == "plugingait":
        raise c.fail("model.file", "identical spheres are labelled from a model's segments and labelling "
                     "template (kinematics/models/lower_limb_template.toml); Plug-in Gait has none here.",
                     'use file = "default" (or a model file with a <name>_template.toml beside it), or '
                     "label the trials in Vicon Nexus and run `markerlab kinematics --model plugingait` on "
                     "its C3D files.")
    session = Session(root=root, path=toml, name=name, rate=rate, cameras=cameras, calibration=calibration,
                      floor=floor, calibration_board=calibration_board, floor_board=floor_board,
                      marker_kind=kind, dictionary=dictionary, marker_set=ids, colours=colours,
                      trials=trials, static_trial=static, landmarks=landmarks,
                      **_model(c, model_doc, root),
                      truth=_truth(c, doc.get("synthetic"), root), time_offsets=offsets,
                      calibration_times=calibration_times, frames=_trial_frames(doc["trials"]),
                      spheres=spheres, document=doc)
    if "exclude_cameras" in doc:
        session = _excluding(session, c.names(doc["exclude_cameras"], "exclude_cameras"),
                             "exclude_cameras", checker=c)
    return session


def _trial_frames(trials_raw: dict) -> dict:
    """``{trial: frames}`` of the trials that declare ``frames`` (checked by :func:`_trials`)."""
    return {t: int(spec["frames"]) for t, spec in trials_raw.items() if "frames" in spec}


def _excluding(session: Session, names: Sequence[str], source: str, checker: Schema | None = None) -> Session:
    """`session` without the cameras `names` (see :meth:`Session.exclude`)."""
    every = session.cameras + tuple(session.excluded)
    listed = list(session.document.get("cameras", {}).get("names", ()))
    every = tuple(sorted(every, key=lambda n: listed.index(n) if n in listed else len(listed)))
    unknown = [n for n in names if n not in every]

    def fail(message: str, fix: str) -> SessionFileError:
        if checker is not None:
            return checker.fail(source, message, fix)
        return SessionFileError(f"{source}: {message} Likely fix: {fix}")

    if unknown:
        raise fail(f"{', '.join(map(repr, unknown))} {'is' if len(unknown) == 1 else 'are'} not "
                   f"a camera of {session.path} (cameras: {', '.join(every)}).",
                   "name cameras of cameras.names.")
    excluded = tuple(n for n in every if n in set(names) | set(session.excluded))
    kept = tuple(n for n in session.cameras if n not in excluded)
    if len(kept) < 2:
        raise fail(f"leaving out {', '.join(excluded)} leaves {len(kept)} camera(s); triangulation "
                   "needs 2 or more.", "exclude fewer cameras.")

    def only(table: dict) -> dict:
        return {k: v for k, v in table.items() if k in kept}

    return replace(session, cameras=kept, calibration=only(session.calibration), floor=only(session.floor),
                   trials={t: only(v) for t, v in session.trials.items()}, excluded=excluded)


def _session_file(path) -> Path:
    """The session.toml of a session folder (or the file itself); it must exist."""
    p = Path(path)
    toml = p / SESSION_FILE if p.is_dir() or p.suffix != ".toml" else p
    if not toml.is_file():
        if not toml.parent.exists():
            raise SessionFileError(f"Session folder {toml.parent} does not exist. Likely fix: check the "
                                   "path, or make a session with `markerlab synth FOLDER`.")
        raise SessionFileError(f"No {SESSION_FILE} in {toml.parent}. Likely fix: give the session folder "
                               f"(the one holding {SESSION_FILE}; see docs/session.md), or write one.")
    return toml


def _session_table(c: Schema, value, root: Path) -> tuple[str, float]:
    """``[session]``: the name (default: the folder's) and the frame rate."""
    s = c.table(value, "session", ["format", "frame_rate"], ["name", "media", "synthetic"])
    fmt = c.integer(s["format"], "session.format")
    if fmt != FORMAT_VERSION:
        raise c.fail("session.format", f"this markerlab reads format {FORMAT_VERSION}, the file says {fmt}.",
                     f"set format = {FORMAT_VERSION} and check the keys against docs/session.md.")
    rate = c.number(s["frame_rate"], "session.frame_rate", positive=True)
    name = c.string(s["name"], "session.name") if "name" in s else root.name
    if "media" in s:
        c.string(s["media"], "session.media", ["video", "images"])
    if "synthetic" in s:
        c.boolean(s["synthetic"], "session.synthetic")
    return name, rate


def _cameras(c: Schema, value, root: Path):
    """``[cameras]``: the names, in order, each camera's calibration footage and floor still, the
    known time offsets (seconds) and the file of the calibration frames' times (or None)."""
    cams = c.table(value, "cameras", ["names", "calibration", "floor"], ["time_offsets", "calibration_times"])
    cameras = c.names(cams["names"], "cameras.names")
    if not cameras:
        raise c.fail("cameras.names", "no cameras listed.", 'list them: names = ["cam_00", "cam_01"].')
    calibration = _per_camera(c, cams["calibration"], "cameras.calibration", cameras, root)
    floor = _per_camera(c, cams["floor"], "cameras.floor", cameras, root)
    offsets = {}
    if "time_offsets" in cams:
        table = c.table(cams["time_offsets"], "cameras.time_offsets", [], list(cameras))
        offsets = {cam: c.number(table[cam], f"cameras.time_offsets.{cam}") for cam in cameras if cam in table}
    times = None
    if "calibration_times" in cams:
        rel = c.string(cams["calibration_times"], "cameras.calibration_times")
        times = (root / rel).resolve() if not Path(rel).is_absolute() else Path(rel)
        if not times.is_file():
            raise c.fail("cameras.calibration_times", f"the file {times} does not exist.",
                         "write the nominal time of each calibration frame there (seconds, one per line), "
                         "or remove the key (frame k is then at k / frame_rate).")
    return cameras, calibration, floor, offsets, times


def _trials(c: Schema, trials_raw, static_trial, cameras: Sequence[str], root: Path
            ) -> tuple[dict, dict, str]:
    """``[trials.<name>]`` and ``static_trial``: each trial's videos and landmarks, and the
    static trial (which must not say ``static = false``)."""
    if not isinstance(trials_raw, dict) or not trials_raw:
        raise c.fail("trials", "no trials.", "add a [trials.<name>] table per trial (see docs/session.md).")
    trials, landmarks, static_flags = {}, {}, {}
    for tname, spec in trials_raw.items():
        key = f"trials.{tname}"
        t = c.table(spec, key, ["videos"], ["static", "frames", "landmarks"])
        static_flags[tname] = c.boolean(t.get("static", False), f"{key}.static")
        if "frames" in t:
            c.integer(t["frames"], f"{key}.frames", minimum=1)
        landmarks[tname] = c.names(t.get("landmarks", []), f"{key}.landmarks")
        trials[tname] = _per_camera(c, t["videos"], f"{key}.videos", cameras, root)
    static = c.string(static_trial, "static_trial")
    if static not in trials:
        raise c.fail("static_trial", f"{static!r} is not one of the trials ({', '.join(trials)}).",
                     "name the static (standing) trial's [trials.<name>] table.")
    if "static" in trials_raw[static] and not static_flags[static]:
        raise c.fail(f"trials.{static}.static", "is false, but static_trial names this trial.",
                     f"set static = true in [trials.{static}], or name another static trial.")
    return trials, landmarks, static


def _model(c: Schema, value, root: Path) -> dict:
    """``[model]``: ``model_file`` ("default", "plugingait" or an existing model file's path) and,
    for Plug-in Gait, ``subject_path`` (an existing, valid subject file)."""
    from kinematics.registry import SHIPPED_MODELS

    if value is None:
        return {}
    mt = c.table(value, "model", ["file"], ["subject"])
    f = c.string(mt["file"], "model.file")
    shipped = " or ".join(f'file = "{name}"' for name in SHIPPED_MODELS)
    if f in SHIPPED_MODELS:
        model_file = f
    else:
        model_path = (root / f).resolve()
        if not model_path.is_file():
            raise c.fail("model.file", f"the model file {model_path} does not exist.",
                         f"correct the path (relative to the session folder) or write {shipped}.")
        model_file = str(model_path)
    if model_file != "plugingait":
        if "subject" in mt:
            raise c.fail("model.subject", f"subject measurements are used by the Plug-in Gait model only, "
                         f"and [model] file = {f!r}.",
                         'remove model.subject, or write file = "plugingait".')
        return {"model_file": model_file}
    from kinematics.plugingait import EXAMPLE_SUBJECT, load_subject

    if "subject" not in mt:
        raise c.fail("model.subject", "missing: the Plug-in Gait model needs the subject's measurements "
                     "(leg lengths, knee and ankle widths, marker diameter).",
                     f'add subject = "subject.toml" to [model], a file like {EXAMPLE_SUBJECT}.')
    subject_path = (root / c.string(mt["subject"], "model.subject")).resolve()
    if not subject_path.is_file():
        raise c.fail("model.subject", f"the subject file {subject_path} does not exist.",
                     f"correct the path (relative to the session folder); {EXAMPLE_SUBJECT} is an example "
                     "to copy.")
    try:
        load_subject(subject_path)
    except MarkerlabError as exc:
        raise c.fail("model.subject", str(exc)) from None
    return {"model_file": model_file, "subject_path": subject_path}


def _truth(c: Schema, value, root: Path) -> Path | None:
    """``[synthetic]`` (rendered sessions): its values checked, and the truth folder."""
    if value is None:
        return None
    syn = c.table(value, "synthetic", [],
                  ["seed", "noise", "blur", "motion_blur", "supersample", "height", "calibration_duration",
                   "truth", "exposure", "time_offsets", "calibration_burst", "jpeg_quality"])
    for k in ("noise", "height", "calibration_duration", "exposure"):
        if k in syn:
            c.number(syn[k], f"synthetic.{k}", minimum=0.0)
    for k in ("seed", "motion_blur", "supersample", "calibration_burst", "jpeg_quality"):
        if k in syn:
            c.integer(syn[k], f"synthetic.{k}", minimum=0)
    if isinstance(syn.get("blur"), dict):                     # per camera
        for cam, v in syn["blur"].items():
            c.number(v, f"synthetic.blur.{cam}", minimum=0.0)
    elif "blur" in syn:
        c.number(syn["blur"], "synthetic.blur", minimum=0.0)
    if "time_offsets" in syn:
        for cam, v in c.table(syn["time_offsets"], "synthetic.time_offsets", [], list(syn["time_offsets"])).items():
            c.number(v, f"synthetic.time_offsets.{cam}")
    return root / c.string(syn["truth"], "synthetic.truth") if "truth" in syn else None


# =========================================================================== writing


def session_document(*, cameras: Sequence[str], calibration: Mapping[str, str], floor: Mapping[str, str],
                     calibration_board: Mapping, floor_board: Mapping, markers: Mapping,
                     trials: Mapping[str, Mapping], static_trial: str, frame_rate: float,
                     name: str | None = None, media: str | None = None, model: str = "default",
                     subject: str | None = None, synthetic: Mapping | None = None,
                     time_offsets: Mapping[str, float] | None = None,
                     calibration_times: str | None = None) -> dict:
    """The content of a session.toml (schema in the module docstring and ``docs/session.md``).

    Parameters
    ----------
    cameras : sequence of str
        Camera names, in order.
    calibration, floor : mapping camera -> str
        Calibration footage (video file or image folder) and floor-board still of each
        camera, relative to the session folder.
    calibration_board, floor_board : mapping
        ChArUco boards: squares, square_length, marker_length (metres), dictionary, and
        optionally inverted, legacy (``type = "charuco"`` is added).
    markers : mapping
        The ``[markers]`` table: kind, dictionary, ids, and the optional keys of its kind.
    trials : mapping trial -> mapping
        Per trial ``videos`` (camera -> relative path) and optionally ``static``, ``frames``
        and ``landmarks``, in file order.
    static_trial : str
        The static (standing) trial.
    frame_rate : float
        Frames per second.
    name, media : str, optional
        Session name; ``"video"`` or ``"images"``.
    model : str
        The model file, relative to the session folder, ``"default"`` or ``"plugingait"``.
    subject : str, optional
        Plug-in Gait's subject file, relative to the session folder (``[model] subject``).
    synthetic : mapping, optional
        The ``[synthetic]`` table of a rendered session (it also sets ``session.synthetic``).
    time_offsets : mapping camera -> float, optional
        Known time offsets, seconds (``[cameras] time_offsets``).
    calibration_times : str, optional
        The file of the calibration frames' nominal instants, relative to the session folder
        (:func:`write_frame_times`).

    Returns
    -------
    dict
        Tables in schema order, ready for :func:`write_session`.
    """
    session = {"format": FORMAT_VERSION}
    if name is not None:
        session["name"] = name
    session["frame_rate"] = float(frame_rate)
    if media is not None:
        session["media"] = media
    if synthetic is not None:
        session["synthetic"] = True
    cams = {"names": list(cameras), "calibration": dict(calibration), "floor": dict(floor)}
    if calibration_times is not None:
        cams["calibration_times"] = str(calibration_times)
    if time_offsets:
        cams["time_offsets"] = {k: float(v) for k, v in time_offsets.items()}
    doc = {
        "session": session,
        "cameras": cams,
        "calibration_board": {"type": "charuco", **calibration_board},
        "floor_board": {"type": "charuco", **floor_board},
        "markers": dict(markers),
        "trials": {t: {k: spec[k] for k in ("static", "frames", "videos", "landmarks") if k in spec}
                   for t, spec in trials.items()},
        "static_trial": static_trial,
        "model": {"file": str(model), **({} if subject is None else {"subject": str(subject)})},
    }
    if synthetic is not None:
        doc["synthetic"] = dict(synthetic)
    return doc


def write_session(path, document: Mapping) -> Path:
    """Write a session.toml (atomic: a finished file appears, or none).

    Parameters
    ----------
    path : str or Path
        The session folder (the file is ``<path>/session.toml``), or the .toml file itself.
    document : mapping
        The content, as :func:`session_document` builds it.

    Returns
    -------
    Path
        The file written.
    """
    import tomli_w

    from kinematics.files import atomic_write_text

    p = Path(path)
    toml = p if p.suffix == ".toml" else p / SESSION_FILE
    return atomic_write_text(toml, tomli_w.dumps(document))


def write_frame_times(path, times) -> Path:
    """Write the nominal instants of a recording's frames (seconds), one per line (atomic).

    Parameters
    ----------
    path : str or Path
    times : array_like of shape (n_frames,)
        Seconds, increasing.
    """
    import numpy as np

    from kinematics.files import atomic_write_text

    t = np.asarray(times, dtype=float).ravel()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(p, "time_s\n" + "".join(f"{v!r}\n" for v in t.tolist()))


def read_frame_times(path):
    """The frame instants (n_frames,) of a file :func:`write_frame_times` wrote (a first line
    that is not a number is a header; ``#`` starts a comment).

    Raises
    ------
    SessionFileError
        The file cannot be read, holds something other than numbers, or times that do not
        increase.
    """
    import numpy as np

    p = Path(path)
    try:
        lines = [ln.split("#")[0].strip() for ln in p.read_text(encoding="utf-8").splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionFileError(f"Cannot read the frame times {p}: {exc}.") from None
    lines = [ln for ln in lines if ln]
    if lines:
        try:
            float(lines[0])
        except ValueError:
            lines = lines[1:]                       # a header
    try:
        t = np.array([float(ln) for ln in lines])
    except ValueError as exc:
        raise SessionFileError(f"{p}: expected one time in seconds per line, got {exc}.") from None
    if t.size == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise SessionFileError(f"{p}: expected increasing, finite frame times (seconds), one per line; "
                               f"got {t.size} values. Likely fix: write each frame's nominal instant in order.")
    return t
