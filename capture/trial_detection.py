"""Detect the markers of a whole trial: every frame of every camera -> 2-D observations.

The result is ``observations (n_cams, n_frames, n_points, 2)`` in pixels (x =
column, y = row, origin at the centre of the top-left pixel), NaN where a
point is not seen, for a given list of point labels: tag labels ``L`` (tag
centre) and ``L_c0 .. L_c3`` (corners) from the marker set ``{L: tag_id}``,
and colour names for coloured markers.

Speed:

* Tracking. While every tag of the last full-frame detection keeps being
  found, each frame is searched only in boxes around the tags' positions
  predicted from the two previous frames (constant velocity), enlarged by a
  margin; the boxes are packed into one small mosaic image and detected in
  one call. When a tag is lost the whole frame is searched again; while a
  recently seen tag stays missing (occluded), the boxes also cover where it
  would be by now and the whole frame is searched every
  ``missing_retry_every`` frames; otherwise every ``full_frame_every`` frames
  (to pick up tags that came into view).
* Small tags. Boxes whose tags are expected smaller than ``upsample_below``
  pixels (shortest side) are decoded at twice their size, which finds tags of
  14-18 px that decoding at their own size misses; a full-frame search (at the
  image's resolution) is completed by the tags the upsampled box search finds.
* Parallelism. The trial is cut into chunks of frames per camera by its length
  only (:func:`detection_chunks`), and chunks are detected in parallel worker
  processes (one OpenCV thread each) or as tasks of a scheduler (:func:`detect_chunk`).
* Cache. Each camera's raw detections (every tag found, not just the marker
  set's) are stored in ``<out>/detections/<camera>.npz``, written atomically
  (temporary file + rename), with metadata (source file size / mtime / frame
  count, frame offset, dictionary, detector and refinement parameters,
  camera model, colour ranges, tracking settings). A rerun with the same
  metadata reads the cache instead of detecting; completed chunks of an
  interrupted run are kept as ``<camera>.part-<start>-<stop>.npz`` and reused.
  Changing the labels, the marker set or anything downstream (triangulation)
  does not detect again.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from capture.colour import DEFAULT_COLOURS, ColourRange, detect_colour_markers
from capture.detection import (
    UPSAMPLE_BELOW,
    DetectorSpec,
    TagDetector,
    points_from_detections,
    tag_point_labels,
    to_grey,
)
from capture.edges import DEFAULT_SETTINGS, EdgeRefineSettings
from capture.kernels import load_kernels
from capture.sources import FrameSource, MultiCameraSource, camera_model
from capture.workers import WorkersStopped, report_progress, run_pooled
from kinematics.files import atomic_write
from kinematics.validation import MarkerlabError

__all__ = [
    "TrackingSettings",
    "TrialDetectionSettings",
    "CameraDetections",
    "TrialDetections",
    "detect_camera",
    "detect_chunk",
    "detect_trial",
    "detection_chunks",
]

CACHE_VERSION = 1


class TrialDetectionError(MarkerlabError):
    """Bad input to trial detection."""


@dataclass(frozen=True)
class TrackingSettings:
    """Region-of-interest tracking between full-frame detections.

    Attributes
    ----------
    enabled : bool
        False searches every frame fully.
    full_frame_every : int
        Search the whole frame at least this often (frames), to find new tags.
    missing_retry_every : int
        While a tag seen in the last `forget_after` frames is missing (occluded,
        out of view), search the whole frame this often, to find it again soon.
    forget_after : int
        Frames after which a tag that is no longer seen stops being looked for.
    reacquire_frames : int
        For this many frames after a tag is lost, the tracked search also covers
        where it would be by now (constant velocity), to find it on its return.
    margin : float
        Search box margin around a predicted tag, in tag widths.
    min_margin_px : float
        Smallest margin, pixels.
    """

    enabled: bool = True
    full_frame_every: int = 30
    missing_retry_every: int = 4
    forget_after: int = 150
    reacquire_frames: int = 12
    margin: float = 0.3
    min_margin_px: float = 10.0


@dataclass(frozen=True)
class TrialDetectionSettings:
    """How :func:`detect_trial` detects the markers and runs; its defaults are these.

    Attributes
    ----------
    dictionary : str, int or cv2.aruco.Dictionary
        The tags' dictionary, e.g. ``"DICT_6X6_250"``.
    refine : {"edges", "subpix", "none"}
    inverted : bool
    parameters : cv2.aruco.DetectorParameters or None
    edge_settings : EdgeRefineSettings
        As :class:`capture.detection.TagDetector` (whose defaults these are).
    upsample_below : float
        Tracked regions whose smallest expected tag side is below this many pixels are
        decoded at twice their size (:class:`capture.detection.TagDetector`); 0 never
        upsamples.
    search_upsample : int
        Full-frame searches are completed by a search of the image resized by this factor
        (:meth:`capture.detection.TagDetector.detect_raw_full`); 1 never (the static trial
        of a session uses 3: capture.app.track).
    pattern_below : float
        Tags under this many pixels per module are fitted as their whole decoded pattern
        (:class:`capture.detection.TagDetector`); 0 never.
    tracking : TrackingSettings
    colour_options : mapping, optional
        Keyword arguments of :func:`capture.colour.detect_colour_markers`.
    n_workers : int, optional
        Worker processes (None: all cores); 1 detects in this process. It changes how fast,
        never what is detected.
    chunk_frames : int, optional
        Frames per task (None: the trial cut into equal chunks of at most
        :data:`CHUNK_FRAMES`, :func:`detection_chunks`). Each chunk starts with a full-frame
        search, so the chunks (not the workers) decide the detections.
    """

    dictionary: object = TagDetector.dictionary
    refine: str = TagDetector.refine
    inverted: bool = TagDetector.inverted
    parameters: cv2.aruco.DetectorParameters | None = None
    edge_settings: EdgeRefineSettings = DEFAULT_SETTINGS
    upsample_below: float = UPSAMPLE_BELOW
    search_upsample: int = 1
    pattern_below: float = TagDetector.pattern_below
    tracking: TrackingSettings = TrackingSettings()
    colour_options: Mapping | None = None
    n_workers: int | None = None
    chunk_frames: int | None = None


@dataclass(frozen=True)
class CameraDetections:
    """One camera's raw detections over frames ``start .. stop-1`` (ragged, one row per tag seen).

    Attributes
    ----------
    camera : str
    start, stop : int
        Synchronised frame range.
    frame : ndarray (M,), int
        Frame index of each tag detection.
    ids : ndarray (M,), int
    corners : ndarray (M, 4, 2)
        Pixels, OpenCV's corner order.
    colour_frame : ndarray (C,), int
    colour_index : ndarray (C,), int
        Index into `colour_names`.
    colour_centres : ndarray (C, 2)
    colour_names : list of str
    n_full : int
        Frames searched in full (the rest were searched in tracked regions).
    cpu_seconds : float
        CPU time the detection took (in whichever process ran it).
    """

    camera: str
    start: int
    stop: int
    frame: np.ndarray
    ids: np.ndarray
    corners: np.ndarray
    colour_frame: np.ndarray
    colour_index: np.ndarray
    colour_centres: np.ndarray
    colour_names: list[str] = field(default_factory=list)
    n_full: int = 0
    cpu_seconds: float = 0.0

    @property
    def n_frames(self) -> int:
        return self.stop - self.start

    @staticmethod
    def concatenate(parts: Sequence[CameraDetections]) -> CameraDetections:
        parts = sorted(parts, key=lambda p: p.start)
        for a, b in zip(parts[:-1], parts[1:]):
            if a.stop != b.start:
                raise TrialDetectionError(f"Chunks of camera {a.camera!r} do not join: {a.stop} vs {b.start}.")
        cat = np.concatenate
        return CameraDetections(
            parts[0].camera, parts[0].start, parts[-1].stop,
            cat([p.frame for p in parts]), cat([p.ids for p in parts]), cat([p.corners for p in parts]),
            cat([p.colour_frame for p in parts]), cat([p.colour_index for p in parts]),
            cat([p.colour_centres for p in parts]), parts[0].colour_names, sum(p.n_full for p in parts),
            sum(p.cpu_seconds for p in parts))

    def padded(self):
        """Per-frame tag arrays: ids (n_frames, K) padded with -1, corners (n_frames, K, 4, 2) NaN-padded."""
        n = self.n_frames
        rel = self.frame - self.start
        order = np.argsort(rel, kind="stable")
        rel, ids, corners = rel[order], self.ids[order], self.corners[order]
        counts = np.bincount(rel, minlength=n)
        k = max(int(counts.max()) if len(counts) else 0, 1)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(len(rel)) - first[rel]
        out_ids = np.full((n, k), -1, np.int64)
        out_c = np.full((n, k, 4, 2), np.nan)
        out_ids[rel, slot] = ids
        out_c[rel, slot] = corners
        return out_ids, out_c

    def observations(self, marker_set: Mapping[str, int], labels: Sequence[str]) -> np.ndarray:
        """Points (n_frames, len(labels), 2) in pixels, NaN = unseen (see module docstring)."""
        ids, corners = self.padded()
        out = points_from_detections(ids, corners, marker_set, labels)
        for j, label in enumerate(labels):
            if label in self.colour_names and label not in marker_set:
                ci = self.colour_names.index(label)
                sel = self.colour_index == ci
                out[self.colour_frame[sel] - self.start, j] = self.colour_centres[sel]
        return out

    # -- files
    def save(self, path: Path, meta: dict) -> None:
        """Write atomically (:func:`kinematics.files.atomic_write`), creating the folder."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        full_meta = dict(meta, camera=self.camera, start=self.start, stop=self.stop,
                         colour_names=self.colour_names, n_full=self.n_full,
                         cpu_seconds=self.cpu_seconds)

        def write(tmp: Path) -> None:     # tmp ends in .npz, so np.savez keeps its name
            np.savez(tmp, frame=self.frame, ids=self.ids, corners=self.corners,
                     colour_frame=self.colour_frame, colour_index=self.colour_index,
                     colour_centres=self.colour_centres,
                     meta=np.array(json.dumps(full_meta, sort_keys=True)))

        atomic_write(path, write)

    @classmethod
    def load(cls, path: Path, meta: dict | None = None) -> CameraDetections | None:
        """Read a cache file; None if it is missing, unreadable or its metadata differ from `meta`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                stored = json.loads(str(z["meta"]))
                if meta is not None and any(stored.get(k) != _jsonable(v) for k, v in meta.items()):
                    return None
                return cls(stored["camera"], int(stored["start"]), int(stored["stop"]), z["frame"], z["ids"],
                           z["corners"], z["colour_frame"], z["colour_index"], z["colour_centres"],
                           list(stored["colour_names"]), int(stored.get("n_full", 0)),
                           float(stored.get("cpu_seconds", 0.0)))
        except (OSError, KeyError, ValueError, json.JSONDecodeError):
            return None


def _jsonable(v):
    return json.loads(json.dumps(v, sort_keys=True))


@dataclass(frozen=True)
class TrialDetections:
    """Observations of one trial.

    Attributes
    ----------
    cameras : list of str
        Camera order of the first axis.
    labels : list of str
        Point labels of the third axis.
    observations : ndarray of shape (n_cams, n_frames, n_points, 2)
        Pixels (origin at the centre of the top-left pixel); NaN = unseen.
    per_camera : dict of str -> CameraDetections
        The raw detections (all tags found).
    """

    cameras: list[str]
    labels: list[str]
    observations: np.ndarray
    per_camera: dict[str, CameraDetections]


# ---------------------------------------------------------------------------
# one camera, one chunk
# ---------------------------------------------------------------------------

def _merge_boxes(boxes: list[list[float]]) -> list[list[float]]:
    """Union overlapping boxes (x0, y0, x1, y1[, size]) until none overlap; a fifth entry (the
    smallest tag side expected in the box) keeps the minimum of the merged boxes."""
    boxes = [list(b) for b in boxes]
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        out: list[list[float]] = []
        for b in boxes:
            for o in out:
                if b[0] < o[2] and o[0] < b[2] and b[1] < o[3] and o[1] < b[3]:
                    o[0], o[1] = min(o[0], b[0]), min(o[1], b[1])
                    o[2], o[3] = max(o[2], b[2]), max(o[3], b[3])
                    o[4:] = [min(x, y) for x, y in zip(o[4:], b[4:])]
                    merged = True
                    break
            else:
                out.append(b)
        boxes = out
    return boxes


def _tag_sides(corners) -> np.ndarray:
    """Shortest side (K,) of each quadrilateral (K, 4, 2), pixels."""
    return np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=-1).min(-1)


def _velocities(prev_ids, prev_c, prev2_ids, prev2_c) -> np.ndarray:
    """Per-frame image velocity (K, 2) of each tag of the previous frame (zero if not seen once
    in the frame before)."""
    vel = np.zeros((len(prev_ids), 2))
    if prev2_ids is not None and len(prev2_ids) and len(prev_ids):
        order = np.argsort(prev2_ids, kind="stable")
        ids2 = prev2_ids[order]
        lo_pos = np.searchsorted(ids2, prev_ids, "left")
        hi_pos = np.searchsorted(ids2, prev_ids, "right")
        once = hi_pos - lo_pos == 1                       # seen exactly once in the frame before
        j = order[np.minimum(lo_pos, len(ids2) - 1)]
        vel[once] = (prev_c[once] - prev2_c[j[once]]).mean(1)
    return vel


def _predict_boxes(corners, vel, steps, tracking: TrackingSettings):
    """Search boxes around tags predicted `steps` frames ahead at constant velocity, enlarged by
    the margin, the motion and one pixel per frame of prediction beyond the first: a list of
    boxes (x0, y0, x1, y1) and the smallest tag side (pixels) expected in each."""
    pred = corners + (vel * steps[:, None])[:, None, :]
    size = np.linalg.norm(corners[:, 0] - corners[:, 2], axis=-1)
    m = (np.maximum(tracking.min_margin_px, tracking.margin * size) + np.abs(vel).max(-1) * steps
         + (steps - 1))
    lo = pred.min(1) - m[:, None]
    hi = pred.max(1) + m[:, None] + 1
    merged = _merge_boxes(np.concatenate([lo, hi, _tag_sides(corners)[:, None]], axis=1).tolist())
    return [b[:4] for b in merged], [b[4] for b in merged]


def _search_candidates(t, prev_ids, prev_c, prev2_ids, prev2_c, last_seen, last_pose, tracking):
    """Tags to look for in frame `t`: those of the previous frame and those lost in the last
    `reacquire_frames` frames, as ids (K,), corners (K, 4, 2), velocities (K, 2) and frames
    since last seen (K,)."""
    vel = _velocities(prev_ids, prev_c, prev2_ids, prev2_c)
    lost = [tag for tag, f in last_seen.items() if 2 <= t - f <= tracking.reacquire_frames]
    ids = np.concatenate([prev_ids, np.array(lost, np.int64)])
    corners = np.concatenate([prev_c, np.array([last_pose[tag][0] for tag in lost]).reshape(-1, 4, 2)])
    vels = np.concatenate([vel, np.array([last_pose[tag][1] for tag in lost]).reshape(-1, 2)])
    steps = np.concatenate([np.ones(len(prev_ids)), np.array([t - last_seen[tag] for tag in lost], float)])
    return ids, corners, vels, steps


def _add_small_tags(t, grey, detector, ids, corners, region_ids, region_c, history, tracking):
    """A full-frame search decodes at the image's own resolution, so small tags that the
    tracked search (upsampled) found, or would find, can be missing from it: add the tags the
    region search of this frame found, or else search (upsampled) where the expected small
    tags that the full search missed would be."""
    if region_ids is None:
        cand = _search_candidates(t, *history, tracking)
        miss = ~np.isin(cand[0], ids) & (_tag_sides(cand[1]) < detector.upsample_below)
        if not miss.any():
            return ids, corners
        boxes, sizes = _predict_boxes(cand[1][miss], cand[2][miss], cand[3][miss], tracking)
        region_ids, region_c = detector.detect_raw_regions(grey, boxes, tag_sizes=sizes)
    new = ~np.isin(region_ids, ids)
    if not new.any():
        return ids, corners
    return np.concatenate([ids, region_ids[new]]), np.concatenate([corners, region_c[new]])


def _cat(rows, shape, dtype):
    return np.concatenate(rows).astype(dtype) if rows else np.zeros(shape, dtype)


def _colours_of_frame(frame, t, colours, colour_options, colour_names, cf, ci, cc) -> None:
    if colours:
        found = detect_colour_markers(frame, colours, **(colour_options or {}))
        for lab, centre in found.points.items():
            cf.append(t)
            ci.append(colour_names.index(lab))
            cc.append(centre)


def detect_camera(source: FrameSource | MultiCameraSource, detector: TagDetector | None, *,
                  camera: str | None = None,
                  start: int = 0, stop: int | None = None, tracking: TrackingSettings = TrackingSettings(),
                  colours: Mapping[str, ColourRange] | None = None, colour_options: Mapping | None = None,
                  progress=None) -> CameraDetections:
    """Detect tags (and colour markers) in frames ``start .. stop-1`` of one camera.

    Parameters
    ----------
    source : FrameSource, or MultiCameraSource with `camera` given
        Frames are streamed one at a time.
    detector : TagDetector or None
        None finds colour markers only.
    tracking : TrackingSettings
    colours : mapping name -> ColourRange, optional
        Also find one coloured marker per colour in every frame.
    progress : callable(int), optional
        Called with 1 after each frame.
    """
    if isinstance(source, MultiCameraSource):
        if camera is None:
            raise TrialDetectionError("Expected `camera` when detecting one camera of a MultiCameraSource.")
        n = len(source)
        stop = n if stop is None else stop
        frames = source.camera_frames(camera, start, stop)
    else:
        camera = camera or source.camera
        n = len(source)
        stop = n if stop is None else stop
        frames = source.frames(start, stop)
    colour_names = list(colours) if colours else []
    f_rows, id_rows, c_rows = [], [], []
    cf, ci, cc = [], [], []
    prev_ids = prev2_ids = None
    prev_c = prev2_c = None
    expected: np.ndarray | None = None
    last_full = -10 ** 9
    n_full = 0
    cpu0 = time.process_time()
    last_seen: dict[int, int] = {}                    # tag id -> last frame it was found in
    last_pose: dict[int, tuple] = {}                  # tag id -> (corners (4, 2), velocity (2,))
    for t, frame in enumerate(frames, start=start):
        if detector is None:                          # colour markers only
            _colours_of_frame(frame, t, colours, colour_options, colour_names, cf, ci, cc)
            if progress is not None:
                progress(1)
            continue
        grey = to_grey(frame)
        missing = prev_ids is not None and any(
            t - f <= tracking.forget_after for tag, f in last_seen.items() if f < t - 1)
        every = tracking.missing_retry_every if missing else tracking.full_frame_every
        full = (not tracking.enabled or prev_ids is None or len(prev_ids) == 0
                or t - last_full >= every)
        region_ids = region_c = None
        if not full:
            # the previous frame's tags, and where recently lost tags would be now
            cand = _search_candidates(t, prev_ids, prev_c, prev2_ids, prev2_c, last_seen, last_pose,
                                      tracking)
            boxes, sizes = _predict_boxes(*cand[1:], tracking)
            ids, corners = detector.detect_raw_regions(grey, boxes, tag_sizes=sizes)
            region_ids, region_c = ids, corners
            found = np.sort(ids)
            if len(found) < len(expected) or not np.isin(expected, found).all():
                full = True                                      # a tag was lost: search everything
        if full:
            ids, corners = detector.detect_raw_full(grey)
            if tracking.enabled and prev_ids is not None and detector.upsample_below > 0:
                ids, corners = _add_small_tags(t, grey, detector, ids, corners, region_ids, region_c,
                                               (prev_ids, prev_c, prev2_ids, prev2_c, last_seen, last_pose),
                                               tracking)
            expected = np.sort(ids)
            last_full = t
            n_full += 1
        corners = detector.refine_corners(grey, corners, ids)
        if tracking.enabled and len(ids):
            vel_now = _velocities(ids, corners, prev_ids, prev_c)
            for k, tag in enumerate(ids.tolist()):
                last_seen[tag] = t
                last_pose[tag] = (corners[k], vel_now[k])
        prev2_ids, prev2_c = prev_ids, prev_c
        prev_ids, prev_c = ids, corners
        if len(ids):
            f_rows.append(np.full(len(ids), t, np.int64))
            id_rows.append(ids)
            c_rows.append(corners)
        _colours_of_frame(frame, t, colours, colour_options, colour_names, cf, ci, cc)
        if progress is not None:
            progress(1)
    return CameraDetections(camera, start, stop, _cat(f_rows, (0,), np.int64), _cat(id_rows, (0,), np.int64),
                            _cat(c_rows, (0, 4, 2), np.float64), np.asarray(cf, np.int64),
                            np.asarray(ci, np.int64), np.asarray(cc, np.float64).reshape(-1, 2),
                            colour_names, n_full, time.process_time() - cpu0)


# ---------------------------------------------------------------------------
# workers
# ---------------------------------------------------------------------------

class _ChunkTask(NamedTuple):
    """One chunk for a worker process: what :func:`detect_camera` takes, the detector as a
    picklable spec (None: colour markers only)."""

    spec: DetectorSpec | None
    source: MultiCameraSource
    camera: str
    start: int
    stop: int
    tracking: TrackingSettings
    colours: Mapping[str, ColourRange] | None
    colour_options: Mapping | None


def _start_worker() -> None:
    """A detection worker's start: OpenCV on one thread and the compiled tag kernels (edge fit,
    pattern fit) loaded, rather than inside the first chunk."""
    cv2.setNumThreads(1)
    load_kernels(("edges", "patterns"))


def _run_chunk(task: _ChunkTask) -> CameraDetections:
    """One chunk in a worker process, each frame's progress reported to the main process."""
    spec, source, camera, start, stop, tracking, colours, colour_options = task
    det = spec.build() if spec is not None else None
    return detect_camera(source, det, camera=camera, start=start, stop=stop, tracking=tracking,
                         colours=colours, colour_options=colour_options, progress=report_progress)


# ---------------------------------------------------------------------------
# the trial
# ---------------------------------------------------------------------------

def _camera_model_meta(camera) -> object:
    if camera is None:
        return None
    out = {"name": getattr(camera, "name", None)}
    for k in ("matrix", "distortion", "model"):
        v = getattr(camera, k, None)
        if v is not None:
            out[k] = np.asarray(v).tolist() if not isinstance(v, str) else v
    return out


#: Most frames of a detection chunk (one task, one cache part) when the settings give no
#: ``chunk_frames``: 5 s at 100 fps. Trials of up to this many frames are one chunk per camera.
CHUNK_FRAMES = 500


def detection_chunks(n_frames: int, chunk_frames: int | None = None) -> list[tuple[int, int]]:
    """The frame ranges ``(start, stop)`` a trial of `n_frames` frames is detected in.

    Every camera has the same ranges. The plan depends on the trial only, never on the number
    of workers: each chunk starts with a full-frame search (:func:`detect_camera`), so a plan
    that followed the worker count would make the detections follow it too.

    Parameters
    ----------
    n_frames : int
        Synchronised frames of the trial.
    chunk_frames : int, optional
        Frames per chunk, the last taking what is left; None: the fewest equal chunks (sizes
        differing by one frame at most) of at most :data:`CHUNK_FRAMES` frames.

    Returns
    -------
    list of (int, int)
        Consecutive ranges covering ``0 .. n_frames``.
    """
    n = int(n_frames)
    if chunk_frames is not None:
        size = max(1, int(chunk_frames))
        return [(s, min(s + size, n)) for s in range(0, n, size)]
    k = -(-n // CHUNK_FRAMES)
    bounds = [n * i // k for i in range(k + 1)] if k else []
    return list(zip(bounds[:-1], bounds[1:]))


def detect_trial(sources, marker_set: Mapping[str, int], dictionary=None, *,
                 labels: Sequence[str] | None = None, out=None, colours=None, cameras=None,
                 settings: TrialDetectionSettings | None = None, progress: bool = True,
                 force: bool = False, **options) -> TrialDetections:
    """Detect the markers of every frame of every camera of a trial.

    Parameters
    ----------
    sources : MultiCameraSource, or mapping camera name -> video file / image folder
    marker_set : mapping label -> tag id
        Tags of the session (e.g. ``{"RTH1": 10, ...}``).
    dictionary : str, int or cv2.aruco.Dictionary, optional
        The tags' dictionary (default: the settings', ``"DICT_6X6_250"``).
    labels : sequence of str, optional
        Point labels of the output (default: every tag's ``L, L_c0..L_c3``,
        then the colours).
    out : path, optional
        Session output folder; detections are cached in ``out/detections``.
    colours : sequence of names or mapping name -> ColourRange, optional
        Coloured markers, labelled by colour name.
    cameras : CameraRig or mapping name -> Camera, optional
        Cameras for distortion-aware edge fitting.
    settings : TrialDetectionSettings, optional
        How to detect and how to run (default: ``TrialDetectionSettings()``).
    progress : bool
        Show progress (a bar on a terminal: kinematics.progress).
    force : bool
        Ignore the cache and detect again.
    **options
        Fields of :class:`TrialDetectionSettings` (``refine``, ``inverted``, ``parameters``,
        ``edge_settings``, ``upsample_below``, ``search_upsample``, ``pattern_below``, ``tracking``, ``colour_options``,
        ``n_workers``, ``chunk_frames``) that replace those of `settings`. The worker
        processes (:mod:`capture.workers`) are fresh interpreters that do not re-import the
        main script, and end with this process however it ends.

    Returns
    -------
    TrialDetections
        ``observations (n_cams, n_frames, n_points, 2)``, pixels, NaN = unseen.
    """
    settings = _with_options(settings, dictionary, options)
    # sources, labels, detectors, cache metadata and chunks
    plan = _plan(sources, marker_set, labels, out, colours, cameras, settings)
    # whole cameras and finished chunks from out/detections, and the chunks left
    cached = _load_cached(plan, force)
    # those chunks, in worker processes or in this one
    _run_chunks(plan, cached.todo, cached.parts, progress)
    # each camera's chunks joined, checked and cached
    results = _assemble(plan, cached)
    obs = np.stack([results[name].observations(marker_set, plan.labels) for name in plan.names])
    _warn_unseen(obs, plan.labels)
    return TrialDetections(plan.names, plan.labels, obs, results)


def detect_chunk(sources, marker_set: Mapping[str, int], dictionary=None, *, camera: str,
                 chunk: tuple[int, int], out, labels: Sequence[str] | None = None, colours=None,
                 cameras=None, settings: TrialDetectionSettings | None = None, force: bool = False,
                 **options) -> CameraDetections | None:
    """Detect one chunk of frames of one camera into the trial's detection cache.

    The unit of work of a scheduler running a trial's chunks as separate tasks
    (``markerlab batch``): once every chunk is cached, :func:`detect_trial` with the same
    arguments reads them, detects nothing and returns what it would have detected itself. The
    chunk is detected in this process (OpenCV on one thread): a task starts no processes.

    Parameters
    ----------
    sources, marker_set, dictionary, labels, colours, cameras, settings, **options
        As :func:`detect_trial`, with the same values (other values give other cache
        metadata, and :func:`detect_trial` would detect again).
    camera : str
        One camera of `sources`.
    chunk : (int, int)
        Frames ``start .. stop-1``: one of ``detection_chunks(n_frames, chunk_frames)`` of the
        trial (:func:`detection_chunks`, the plan :func:`detect_trial` follows).
    out : path
        Output folder; the chunk goes to ``out/detections/<camera>.part-<start>-<stop>.npz``,
        written atomically, so a chunk cut short leaves nothing and one run again writes the
        same detections.
    force : bool
        Detect again even if cached (the camera's whole-trial cache file is removed).

    Returns
    -------
    CameraDetections or None
        The chunk's raw detections (from its cache part, or detected and cached); None when
        the camera's detections of the whole trial are cached already.
    """
    if out is None:
        raise TrialDetectionError("detect_chunk needs `out`, the folder its chunk is cached in; got None.")
    settings = _with_options(settings, dictionary, options)
    plan = _plan(sources, marker_set, labels, out, colours, cameras, settings)
    if camera not in plan.names:
        raise TrialDetectionError(f"No camera {camera!r} in the sources; they are {', '.join(plan.names)}.")
    chunk = (int(chunk[0]), int(chunk[1]))
    if chunk not in plan.chunks:
        raise TrialDetectionError(f"Frames {chunk[0]}..{chunk[1]} are not a chunk of this {plan.n_frames}-frame "
                                  f"trial; its chunks are {plan.chunks}. Likely fix: take the chunks from "
                                  "detection_chunks(n_frames, chunk_frames).")
    if not force:
        whole = CameraDetections.load(plan.cache_file(camera), plan.metas[camera])
        if whole is not None and whole.start == 0 and whole.stop == plan.n_frames:
            return None
        part = CameraDetections.load(plan.cache_file(camera, chunk), plan.metas[camera])
        if part is not None and (part.start, part.stop) == chunk:
            return part
    else:
        plan.cache_file(camera).unlink(missing_ok=True)
    parts: dict[str, list[CameraDetections]] = {camera: []}
    _run_in_process(plan, [_Chunk(camera, *chunk)], parts, None)
    return parts[camera][0]


def _with_options(settings: TrialDetectionSettings | None, dictionary,
                  options: Mapping) -> TrialDetectionSettings:
    """`settings` (default: the defaults) with `dictionary` (if given) and `options` put in."""
    known = {f.name for f in fields(TrialDetectionSettings)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(f"detect_trial() got an unexpected keyword argument {unknown[0]!r} "
                        f"(settings: {', '.join(sorted(known))})")
    if dictionary is not None:
        options = dict(options, dictionary=dictionary)
    settings = TrialDetectionSettings() if settings is None else settings
    return replace(settings, **options) if options else settings


class _Chunk(NamedTuple):
    """Frames ``start .. stop-1`` of one camera: one task."""

    camera: str
    start: int
    stop: int


@dataclass(frozen=True)
class _TrialPlan:
    """What :func:`detect_trial` works on, from :func:`_plan`.

    Attributes
    ----------
    source : MultiCameraSource
    names : list of str
        Camera order.
    n_frames : int
    labels : list of str
        Point labels of the output.
    colours : dict of str -> ColourRange, or None
    settings : TrialDetectionSettings
    n_workers : int
    detectors : dict of str -> TagDetector
        One per camera (its camera model for the edge fit).
    detect_tags : bool
        False for a colour-only marker set: no tag is searched.
    metas : dict of str -> dict
        Each camera's cache metadata.
    cache_dir : Path or None
        ``out/detections``; None without `out`.
    chunks : list of (start, stop)
        Frame ranges of the tasks, the same for every camera (:func:`detection_chunks`).
    """

    source: MultiCameraSource
    names: list[str]
    n_frames: int
    labels: list[str]
    colours: dict[str, ColourRange] | None
    settings: TrialDetectionSettings
    n_workers: int
    detectors: dict[str, TagDetector]
    detect_tags: bool
    metas: dict[str, dict]
    cache_dir: Path | None
    chunks: list[tuple[int, int]]

    def detector(self, name: str) -> TagDetector | None:
        """The tag detector of camera `name`, None if no tag is searched."""
        return self.detectors[name] if self.detect_tags else None

    def cache_file(self, name: str, chunk: tuple[int, int] | None = None) -> Path:
        """Cache file of camera `name`: all its frames, or one chunk (start, stop)."""
        if chunk is None:
            return self.cache_dir / f"{name}.npz"
        return self.cache_dir / f"{name}.part-{chunk[0]}-{chunk[1]}.npz"


@dataclass(frozen=True)
class _Cached:
    """What the cache holds for a plan (:func:`_load_cached`): cameras read whole (`done`), the
    finished chunks of the others (`parts`, completed by :func:`_run_chunks`) and the chunks
    still to detect (`todo`)."""

    done: dict[str, CameraDetections]
    parts: dict[str, list[CameraDetections]]
    todo: list[_Chunk]


def _plan(sources, marker_set, labels, out, colours, cameras,
          settings: TrialDetectionSettings) -> _TrialPlan:
    """The sources, labels, worker count, per-camera detectors and cache metadata, and the
    chunks (detect_trial's arguments, checked in this order)."""
    multi = sources if isinstance(sources, MultiCameraSource) else MultiCameraSource(sources)
    names = multi.names
    n = len(multi)
    colours = _colour_ranges(colours)
    colour_names = list(colours) if colours else []
    if labels is None:
        labels = tag_point_labels(marker_set) + [c for c in colour_names if c not in marker_set]
    n_workers = settings.n_workers
    n_workers = (os.cpu_count() or 1) if n_workers is None else max(1, int(n_workers))
    detect_tags = len(marker_set) > 0          # a colour-only marker set skips tag detection
    detectors = {name: _detector(settings, camera_model(cameras, name, TrialDetectionError)) for name in names}
    metas = {name: _cache_meta(multi, name, detectors[name] if detect_tags else None, colours,
                               settings) for name in names}
    return _TrialPlan(multi, names, n, list(labels), colours, settings, n_workers, detectors,
                      detect_tags, metas, Path(out) / "detections" if out is not None else None,
                      detection_chunks(n, settings.chunk_frames))


def _colour_ranges(colours) -> dict[str, ColourRange] | None:
    """Colour names (one, or a sequence) -> their DEFAULT_COLOURS ranges; a mapping as given."""
    if colours is not None and not isinstance(colours, Mapping):
        colours = {c: DEFAULT_COLOURS[c] if c in DEFAULT_COLOURS else _unknown_colour(c) for c in
                   ([colours] if isinstance(colours, str) else colours)}
    return colours


def _detector(settings: TrialDetectionSettings, camera) -> TagDetector:
    """The tag detector of the settings, with `camera`'s model for the edge fit."""
    s = settings
    return TagDetector(s.dictionary, inverted=s.inverted, refine=s.refine, parameters=s.parameters,
                       camera=camera, edge_settings=s.edge_settings, upsample_below=s.upsample_below,
                       search_upsample=s.search_upsample, pattern_below=s.pattern_below)


def _cache_meta(multi: MultiCameraSource, name: str, detector: TagDetector | None, colours,
                settings: TrialDetectionSettings) -> dict:
    """What camera `name`'s detections depend on (None `detector`: no tag is searched)."""
    return _jsonable({
        "version": CACHE_VERSION, "source": multi[name].fingerprint(), "offset": multi.offsets[name],
        "n_frames": len(multi), "detector": detector.settings() if detector is not None else None,
        "camera_model": _camera_model_meta(detector.camera) if detector is not None else None,
        "colours": {k: asdict(v) for k, v in (colours or {}).items()},
        "colour_options": dict(settings.colour_options or {}), "tracking": asdict(settings.tracking),
    })


def _load_cached(plan: _TrialPlan, force: bool) -> _Cached:
    """The cameras whose whole detections are cached, the cached chunks of the others, and the
    chunks left to detect (all of them with `force` or without a cache folder)."""
    done: dict[str, CameraDetections] = {}
    parts: dict[str, list[CameraDetections]] = {name: [] for name in plan.names}
    todo: list[_Chunk] = []
    use_cache = plan.cache_dir is not None and not force
    for name in plan.names:
        if use_cache:
            whole = CameraDetections.load(plan.cache_file(name), plan.metas[name])
            if whole is not None and whole.start == 0 and whole.stop == plan.n_frames:
                done[name] = whole
                continue
        for s, e in plan.chunks:
            part = CameraDetections.load(plan.cache_file(name, (s, e)), plan.metas[name]) if use_cache else None
            if part is not None and part.start == s and part.stop == e:
                parts[name].append(part)
            else:
                todo.append(_Chunk(name, s, e))
    return _Cached(done, parts, todo)


def _run_chunks(plan: _TrialPlan, todo: list[_Chunk], parts: dict[str, list[CameraDetections]],
                progress: bool) -> None:
    """Detect the chunks `todo`, each added to `parts` (and cached) as it finishes: in worker
    processes, or in this one with one worker or one chunk."""
    bar = _progress_bar(sum(c.stop - c.start for c in todo), progress)
    try:
        if not todo:
            return
        if plan.n_workers == 1 or len(todo) == 1:
            _run_in_process(plan, todo, parts, bar)
        else:
            _run_in_workers(plan, todo, parts, bar)
    finally:
        if bar is not None:
            bar.close()


def _run_in_process(plan: _TrialPlan, todo: list[_Chunk], parts, bar) -> None:
    """The chunks one after the other in this process, OpenCV on one thread."""
    s = plan.settings
    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        for chunk in todo:
            part = detect_camera(plan.source, plan.detector(chunk.camera), camera=chunk.camera,
                                 start=chunk.start, stop=chunk.stop, tracking=s.tracking,
                                 colours=plan.colours, colour_options=s.colour_options,
                                 progress=bar.update if bar is not None else None)
            _keep_part(plan, part, parts)
    finally:
        cv2.setNumThreads(old)


def _run_in_workers(plan: _TrialPlan, todo: list[_Chunk], parts, bar) -> None:
    """The chunks in the worker processes (capture.workers), each kept as it finishes (an
    interrupted run leaves the finished ones cached)."""
    specs = {name: DetectorSpec.of(plan.detectors[name]) if plan.detect_tags else None
             for name in plan.names}
    s = plan.settings
    tasks = [_ChunkTask(specs[c.camera], plan.source, c.camera, c.start, c.stop, s.tracking,
                        plan.colours, s.colour_options) for c in todo]

    try:
        run_pooled(plan.n_workers, _run_chunk, tasks, lambda part: _keep_part(plan, part, parts),
                   bar.update if bar is not None else None, initializer=_start_worker)
    except WorkersStopped as exc:
        kept = (f"the chunks finished so far are kept in {plan.cache_dir} and reused by the next "
                "run" if plan.cache_dir is not None else "nothing was kept (no output folder)")
        raise TrialDetectionError(f"Detection stopped: a {exc}; {kept}. Likely fix: run again; if "
                                  "workers keep being killed (out of memory), use fewer workers "
                                  "(--workers, n_workers).") from None


def _keep_part(plan: _TrialPlan, part: CameraDetections, parts) -> None:
    """Add a finished chunk to `parts` and cache it."""
    parts[part.camera].append(part)
    if plan.cache_dir is not None:
        part.save(plan.cache_file(part.camera, (part.start, part.stop)), plan.metas[part.camera])


def _assemble(plan: _TrialPlan, cached: _Cached) -> dict[str, CameraDetections]:
    """Each camera's detections: read whole from the cache, or its chunks joined, checked to
    cover the trial and cached in place of the chunks."""
    results = dict(cached.done)
    for name in plan.names:
        if name in results:
            continue
        whole = CameraDetections.concatenate(cached.parts[name])
        if whole.start != 0 or whole.stop != plan.n_frames:
            raise TrialDetectionError(f"Camera {name!r}: detections cover frames {whole.start}..{whole.stop}, "
                                      f"expected 0..{plan.n_frames}.")
        results[name] = whole
        if plan.cache_dir is not None:
            whole.save(plan.cache_file(name), plan.metas[name])
            for p in cached.parts[name]:
                plan.cache_file(name, (p.start, p.stop)).unlink(missing_ok=True)
    return results


def _unknown_colour(name):
    raise TrialDetectionError(f"Unknown colour {name!r}; known: {', '.join(DEFAULT_COLOURS)}.")


def _progress_bar(total: int, enabled: bool):
    if not enabled or total == 0:
        return None
    from kinematics.progress import progress_bar

    return progress_bar(total=total, desc="detecting markers", unit="frame")


def _warn_unseen(obs: np.ndarray, labels: Sequence[str]) -> None:
    if obs.size == 0:
        return
    seen = np.isfinite(obs[..., 0]).any(axis=(0, 1))
    never = [lab for lab, s in zip(labels, seen) if not s]
    if never:
        warnings.warn(f"Points never seen by any camera in any frame: {never[:10]}"
                      f"{' ...' if len(never) > 10 else ''}. Check the marker set's tag ids and the dictionary.",
                      stacklevel=3)
