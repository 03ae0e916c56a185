"""The table of faults of docs/reliability.md, one test per row.

Every row starts from a copy of one processed session (the ``processed_session`` fixture of
tests/conftest.py: the command-line tests' rendered session after a finished ``markerlab
run``), applies its fault to the copy, runs the command line in this process, and checks
the exit code, a fragment of the message, that no traceback and no line of FFmpeg's reached
the console, and that the outputs of the earlier good run are byte-identical, apart from the
run's own records (report, log, step and run records) and the files the row says are
redone. ``test_the_table_lists_every_row`` keeps docs/reliability.md and these rows the same.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.app.cli import main
from tests.capture.processes import default_sigint

ROOT = Path(__file__).resolve().parents[3]
DOC = ROOT / "docs" / "reliability.md"
#: Files every run rewrites: the report, the log and the records of the steps and of the run.
RECORDS = ("report.html", "markerlab.log", "steps.json", "last_run.json")
FFMPEG = re.compile(r"\[(mov|mjpeg|h264|mpeg4)[^\]]*@ 0x")
RUN = ("--quiet", "--workers", "1")
LOUD = ("--workers", "1")  # the warnings on the console (with progress bars)


# --------------------------------------------------------------------------- faults


def _toml(old: str, new: str) -> Callable[[Path], None]:
    def apply(s: Path) -> None:
        text = (s / "session.toml").read_text()
        assert old in text, old
        (s / "session.toml").write_text(text.replace(old, new, 1))
    return apply


def _write(rel: str, data: bytes) -> Callable[[Path], None]:
    def apply(s: Path) -> None:
        (s / rel).parent.mkdir(parents=True, exist_ok=True)
        (s / rel).write_bytes(data)
    return apply


def _cut(rel: str, fraction: float) -> Callable[[Path], None]:
    def apply(s: Path) -> None:
        data = (s / rel).read_bytes()
        (s / rel).write_bytes(data[: int(len(data) * fraction)])
    return apply


def _frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        out.append(frame)
    cap.release()
    return out


def _reencode(rel: str, change: Callable[[list[np.ndarray], Path], list[np.ndarray]]):
    """The video `rel` decoded, its frames changed, and written again (mp4v, 50 fps)."""
    def apply(s: Path) -> None:
        frames = change(_frames(s / rel), s)
        h, w = frames[0].shape[:2]
        out = cv2.VideoWriter(str(s / rel), cv2.VideoWriter_fourcc(*"mp4v"), 50.0, (w, h))
        for f in frames:
            out.write(f)
        out.release()
    return apply


def _resized(frames, _s):
    return [cv2.resize(f, (960, 540), interpolation=cv2.INTER_AREA) for f in frames]


def _blank(frames, _s):
    return [np.full_like(f, 128) for f in frames]


def _moved(frames, _s):
    """The camera knocked after its calibration: the image 4 px lower."""
    M = np.float32([[1, 0, 0], [0, 1, 4]])
    return [cv2.warpAffine(f, M, (f.shape[1], f.shape[0]), borderMode=cv2.BORDER_REPLICATE) for f in frames]


def _noisy(frames, _s):
    """A noisy sensor (high gain): 10 grey levels of Gaussian noise on every frame."""
    rng = np.random.default_rng(5)
    return [np.clip(f + rng.normal(scale=10.0, size=f.shape), 0, 255).astype(np.uint8) for f in frames]


def _short(frames, _s):
    return frames[:-5]


def _one_row_of_corners(frames, s):
    """In one frame where cam_01 sees the whole board, everything but two rows of squares
    painted white: only the line of corners between them can be found (a degenerate view)."""
    truth = np.load(s / "truth" / "calibration" / "board.npz")
    cams = [str(c) for c in truth["cameras"]]
    k = cams.index("cam_01")
    full = np.flatnonzero(truth["visible"][k].all(axis=1))
    f = int(full[np.argmax([np.ptp(truth["uv"][k, i, :, 0]) for i in full])])
    nx = 7                                                   # inner corners along x (8 x 6 squares)
    grid = np.stack([np.arange(35) % nx, np.arange(35) // nx], axis=1).astype(np.float64)
    H, _ = cv2.findHomography(grid, truth["uv"][k, f])
    band = np.array([[-1, 1], [nx, 1], [nx, 3], [-1, 3]], np.float64)   # squares between corner rows 1 and 3
    poly = cv2.perspectiveTransform(band[None], H)[0]
    mask = np.zeros(frames[f].shape[:2], np.uint8)
    cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 255)
    frames[f] = np.where(mask[..., None] > 0, frames[f], 255).astype(np.uint8)
    return frames


def _to_images(trial: str, cam: str, missing: int | None = None):
    """One camera's trial video as a folder of numbered PNGs (session.toml changed to it),
    without the file numbered `missing`."""
    def apply(s: Path) -> None:
        video = s / "trials" / trial / f"{cam}.mp4"
        folder = s / "trials" / trial / cam
        folder.mkdir()
        for i, frame in enumerate(_frames(video)):
            if i != missing:
                cv2.imwrite(str(folder / f"{i:06d}.png"), frame)
        video.unlink()
        _toml(f'{cam} = "trials/{trial}/{cam}.mp4"', f'{cam} = "trials/{trial}/{cam}"')(s)
    return apply


def _both(*steps):
    def apply(s: Path) -> None:
        for step in steps:
            step(s)
    return apply


def _touch(rel: str):
    def apply(s: Path) -> None:
        st = (s / rel).stat()
        import os

        os.utime(s / rel, ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    return apply


def _flagged(trial: str, **flags: str):
    """The trial's summary and the report flag exactly these cameras, each with its flag."""
    def check(s: Path) -> None:
        summary = json.loads((s / "output" / trial / "summary.json").read_text())["markers"]
        assert summary["flagged_cameras"] == sorted(flags), summary["flagged_cameras"]
        page = (s / "output" / "report.html").read_text()
        assert f"(flagged: {', '.join(sorted(flags))})" in page
        for camera, flag in flags.items():
            assert flag in summary["cameras"][camera]["flags"], summary["cameras"][camera]
            assert flag in page
    return check


def _failed_banner(s: Path) -> None:
    run = json.loads((s / "output" / "last_run.json").read_text())
    assert run["status"] == "failed", run
    assert "The last run (markerlab" in (s / "output" / "report.html").read_text()


@dataclass(frozen=True)
class Fault:
    """One row of docs/reliability.md.

    `args` are the command line, with ``{s}`` for the session copy; `rewrites` are prefixes
    (relative to output/) of the files the command may redo; `check` tests what it left.
    """

    id: str
    apply: Callable[[Path], None]
    args: tuple
    code: int
    fragments: tuple = ()
    rewrites: tuple = ()
    check: Callable[[Path], None] | None = None
    marks: tuple = field(default=())


KIN = ("kinematics", "{s}/output/walking/markers.c3d", "--static", "{s}/output/static/markers.c3d",
       "--out", "{s}/kin", "--quiet")

FAULTS = [
    # ------------------------------------------------------------------ session file
    Fault("session-misspelt-key", _toml("frame_rate = 50.0", "framerate = 50.0"), ("run", "{s}", *RUN), 2,
          ("session.framerate: unknown key", "allowed keys are")),
    Fault("session-wrong-type", _toml("frame_rate = 50.0", 'frame_rate = "50 fps"'), ("run", "{s}", *RUN), 2,
          ("session.frame_rate: expected a number",)),
    Fault("session-negative-rate", _toml("frame_rate = 50.0", "frame_rate = -50.0"), ("run", "{s}", *RUN), 2,
          ("session.frame_rate: expected a positive number",)),
    Fault("session-invalid-toml", _toml("frame_rate = 50.0", "frame_rate = 50.0.0"), ("run", "{s}", *RUN), 2,
          ("is not valid TOML", "line")),
    Fault("session-empty", _write("session.toml", b""), ("run", "{s}", *RUN), 2, ("session: missing",)),
    Fault("session-binary", _write("session.toml", b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR" * 20), ("run", "{s}", *RUN), 2,
          ("expected the session file as UTF-8 text (TOML), got binary data",)),
    Fault("session-bom", lambda s: (s / "session.toml").write_bytes(b"\xef\xbb\xbf" + (s / "session.toml")
                                                                    .read_bytes()),
          ("run", "{s}", *RUN), 0),
    Fault("session-missing", lambda s: (s / "session.toml").unlink(), ("run", "{s}", *RUN), 2,
          ("No session.toml in",)),
    Fault("session-unknown-camera", _toml('cam_01 = "trials/walking/cam_01.mp4"',
                                          'cam_07 = "trials/walking/cam_01.mp4"'),
          ("run", "{s}", *RUN), 2, ("trials.walking.videos",)),
    Fault("session-duplicate-tag", _toml("RPSI = 1", "RPSI = 0"), ("run", "{s}", *RUN), 2,
          ("given to more than one label",)),
    Fault("session-tag-outside-dictionary", _toml("RPSI = 1", "RPSI = 77"), ("run", "{s}", *RUN), 2,
          ("markers.ids.RPSI", "tag id 77 is not in DICT_4X4_50, whose ids are 0..49")),
    Fault("session-unknown-dictionary", _toml('dictionary = "DICT_4X4_50"', 'dictionary = "DICT_4X4_55"'),
          ("run", "{s}", *RUN), 2, ("markers.dictionary", "not an OpenCV ArUco dictionary")),
    Fault("session-static-trial-unknown", _toml('static_trial = "static"', 'static_trial = "standing"'),
          ("run", "{s}", *RUN), 2, ("static_trial", "is not one of the trials")),
    Fault("session-model-missing", _toml('file = "default"', 'file = "models/mine.toml"'),
          ("run", "{s}", *RUN), 2, ("model.file",)),
    Fault("session-exclude-unknown-camera", _toml('static_trial = "static"',
                                                  'static_trial = "static"\nexclude_cameras = ["cam_9"]'),
          ("run", "{s}", *RUN), 2, ("exclude_cameras: 'cam_9' is not a camera",)),
    Fault("session-frames-wrong", _toml("frames = 30", "frames = 40"), ("run", "{s}", *RUN), 2,
          ("trials.walking.frames = 40, but every camera has 30 frames", "frame indices 30..39 are missing",
           "--common-frames"), check=_failed_banner),
    # ------------------------------------------------------------------ options
    Fault("option-cutoff-nyquist", None, ("run", "{s}", *RUN, "--cutoff", "30"), 2,
          ("cut-off 30 Hz is not below half the 50 Hz frame rate",)),
    Fault("option-workers-zero", None, ("run", "{s}", "--quiet", "--workers", "0"), 2,
          ("expected a number of processes, a whole number >= 1, got 0",)),
    Fault("option-unknown-trial", None, ("run", "{s}", *RUN, "--trial", "walkin"), 2,
          ("No trial 'walkin'", "static, walking")),
    Fault("option-exclude-unknown-camera", None, ("run", "{s}", *RUN, "--exclude-camera", "cam_9"), 2,
          ("--exclude-camera: 'cam_9' is not a camera",)),
    Fault("option-calibration-binary", _write("bad.toml", bytes(range(256)) * 12),
          ("run", "{s}", *RUN, "--calibration", "{s}/bad.toml"), 2, ("bad.toml",)),
    # ------------------------------------------------------------------ media
    Fault("media-missing-video", lambda s: (s / "trials/walking/cam_01.mp4").unlink(), ("run", "{s}", *RUN), 2,
          ("trials.walking.videos.cam_01", "does not exist")),
    Fault("media-truncated-trial-mp4", _cut("trials/walking/cam_01.mp4", 0.5), ("run", "{s}", *RUN), 2,
          ("Camera 'cam_01': cannot open video file", "the file is incomplete", "no 'moov' box",
           "unfinished recording"), check=_failed_banner),
    Fault("media-truncated-calibration-mp4", _cut("calibration/cam_02.mp4", 0.5), ("run", "{s}", *RUN), 2,
          ("Calibration footage", "Camera 'cam_02'", "the file is incomplete")),
    Fault("media-empty-mp4", _write("trials/walking/cam_03.mp4", b""), ("run", "{s}", *RUN), 2,
          ("Camera 'cam_03'", "is empty (0 bytes)")),
    Fault("media-random-bytes-mp4", _write("trials/static/cam_00.mp4", bytes(range(7, 256)) * 40),
          ("run", "{s}", *RUN), 2, ("Camera 'cam_00'", "is not an MP4 file")),
    Fault("media-other-resolution", _reencode("trials/walking/cam_02.mp4", _resized), ("run", "{s}", *RUN), 2,
          ("Camera 'cam_02': the images of trial 'walking'", "are 960 x 540 px, but its calibration footage",
           "is 1280 x 720 px")),
    Fault("media-hole-in-numbering", _to_images("walking", "cam_01", missing=10), ("run", "{s}", *RUN), 2,
          ("'cam_01': 29", "missing file 000010.png (file index 10)", "out of step")),
    Fault("media-short-camera", _reencode("trials/walking/cam_03.mp4", _short), ("run", "{s}", *RUN), 2,
          ("'cam_03': 25", "frame indices 25..29 are missing at the end", "--common-frames to use the 25 frames")),
    Fault("media-short-camera-common-frames", _reencode("trials/walking/cam_03.mp4", _short),
          ("track", "{s}", *RUN, "--common-frames", "--trial", "walking"), 0, (), rewrites=("walking/", "camera_layout.png"),
          check=lambda s: _frames_tracked(s, "walking", 25)),
    Fault("media-floor-missing", lambda s: (s / "floor/cam_01.png").unlink(), ("run", "{s}", *RUN), 2,
          ("cameras.floor.cam_01", "does not exist")),
    Fault("media-floor-not-an-image", _write("floor/cam_01.png", b"not a png" * 30), ("run", "{s}", *RUN), 2,
          ("Camera 'cam_01': cannot read the floor image",)),
    Fault("media-floor-other-size", lambda s: cv2.imwrite(str(s / "floor/cam_02.png"), cv2.resize(
        cv2.imread(str(s / "floor/cam_02.png")), (640, 360))), ("run", "{s}", *RUN), 2,
          ("Camera 'cam_02': the floor image", "is 640 x 360 px, but its calibration footage")),
    # ------------------------------------------------------------------ calibration
    Fault("calibration-camera-never-sees-board", _reencode("calibration/cam_03.mp4", _blank),
          ("calibrate", "{s}", "--quiet"), 2,
          ("never detected by camera 'cam_03'", "while the other cameras detected it", "--exclude-camera cam_03"),
          check=_failed_banner),
    Fault("calibration-exclude-camera", _reencode("calibration/cam_03.mp4", _blank),
          ("calibrate", "{s}", "--quiet", "--exclude-camera", "cam_03"), 0, (),
          rewrites=("calibration.toml", "calibration.json", "calibration_errors.png", "camera_layout.png"),
          check=lambda s: _excluded(s, "cam_03")),
    Fault("calibration-wrong-square-count", _toml("squares = [\n    8,\n    6,\n]", "squares = [\n    7,\n    5,\n]"),
          ("calibrate", "{s}", "--quiet"), 2,
          ("never detected by any camera", "The print looks like 8 x 6 squares, not 7 x 5")),
    Fault("calibration-degenerate-view", _reencode("calibration/cam_01.mp4", _one_row_of_corners),
          ("calibrate", "{s}", "--quiet"), 0, (),
          rewrites=("calibration.toml", "calibration.json", "calibration_errors.png", "camera_layout.png"),
          check=lambda s: _degenerate(s, "cam_01")),
    # ------------------------------------------------------------------ trials
    Fault("trial-camera-blank", _reencode("trials/walking/cam_02.mp4", _blank), ("run", "{s}", *LOUD), 0,
          ("camera 'cam_02': detected no marker in 30 frames",
           "camera 'cam_00': 0 of its", "the camera(s) sharing its view of them saw little (cam_02)"),
          rewrites=("walking/", "camera_layout.png"),
          check=_flagged("walking", cam_02="no detections", cam_00="few observations")),
    Fault("trial-camera-moved", _reencode("trials/walking/cam_02.mp4", _moved), ("run", "{s}", *LOUD), 0,
          ("camera 'cam_02': its views disagree with the other cameras'", "x its calibration"),
          rewrites=("walking/", "camera_layout.png"), check=_flagged("walking", cam_02="high reprojection RMS")),
    Fault("trial-camera-noisy", _reencode("trials/walking/cam_02.mp4", _noisy), ("run", "{s}", *LOUD), 0,
          ("camera 'cam_02': its images are noisier than the other cameras'", "trial 'walking': ",
           "Check its gain and exposure"),
          rewrites=("walking/", "camera_layout.png")),
    Fault("trial-static-camera-blank", _reencode("trials/static/cam_00.mp4", _blank), ("run", "{s}", *RUN), 2,
          ("static trial 'static'", "lacks", "detected by cam_02 only",
           "the likely cause: camera 'cam_00' (no detections in this trial)"),
          rewrites=("static/", "camera_layout.png"), check=_failed_banner),
    Fault("trial-all-cameras-blank", _both(*(_reencode(f"trials/walking/cam_0{k}.mp4", _blank) for k in range(4))),
          ("run", "{s}", *RUN), 2, ("Trial 'walking'", "no marker was seen by 2 or more cameras"),
          rewrites=("walking/detections",)),
    # ------------------------------------------------------------------ marker files
    Fault("files-truncated-c3d", _cut("output/walking/markers.c3d", 0.5), KIN, 2,
          ("markers.c3d: the header declares 30 frames (1..30) but the file holds",), rewrites=("walking/markers.c3d",)),
    Fault("files-garbage-c3d", _write("output/walking/markers.c3d", bytes(range(256)) * 30), KIN, 2,
          ("not a readable C3D file",), rewrites=("walking/markers.c3d",)),
    Fault("files-missing-marker-file", lambda s: (s / "output/walking/markers.c3d").unlink(), KIN, 2,
          ("No such marker file",), rewrites=("walking/markers.c3d",)),
    Fault("files-empty-trc", _write("output/walking/markers.trc", b"PathFileType\t4\n"),
          ("kinematics", "{s}/output/walking/markers.trc", "--static", "{s}/output/static/markers.trc",
           "--out", "{s}/kin", "--quiet"), 2, ("at least 5 header lines",), rewrites=("walking/markers.trc",)),
    Fault("files-static-and-dynamic-swapped", None,
          ("kinematics", "{s}/output/static/markers.c3d", "--static", "{s}/output/walking/markers.c3d",
           "--out", "{s}/kin", "--quiet"), 2, ("lacks", "LMFE")),
    # ------------------------------------------------------------------ processes
    Fault("process-second-run", None, ("run", "{s}", *RUN), 2, ("wait for it",)),
    Fault("process-sigterm", _touch("trials/walking/cam_00.mp4"), ("run", "{s}", *RUN), 143,
          ("terminated (signal 15)",), rewrites=("walking/detections",)),
    Fault("process-sigint", _touch("trials/walking/cam_00.mp4"), ("run", "{s}", *RUN), 130,
          ("interrupted",), rewrites=("walking/detections",)),
]


def _frames_tracked(s: Path, trial: str, n: int) -> None:
    from capture.trajectories import MarkerTrajectories

    assert MarkerTrajectories.from_c3d(s / "output" / trial / "markers.c3d").n_frames == n


def _excluded(s: Path, camera: str) -> None:
    cal = json.loads((s / "output" / "calibration.json").read_text())
    assert cal["excluded_cameras"] == [camera] and camera not in cal["cameras"]
    assert f"Left out of the calibration and of every trial: {camera}" in (s / "output" / "report.html").read_text()


def _degenerate(s: Path, camera: str) -> None:
    cal = json.loads((s / "output" / "calibration.json").read_text())
    assert cal["cameras"][camera]["degenerate_views"].get("corners on one line") == 1, cal["cameras"][camera]
    assert "1 corners on one line" in (s / "output" / "report.html").read_text()


# --------------------------------------------------------------------------- running a row


def _digests(out: Path) -> dict:
    return {str(p.relative_to(out)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file() and not p.name.startswith(".")}


def _kept(before: dict, after: dict, rewrites: tuple) -> list[str]:
    """The earlier outputs that changed although the row does not redo them."""
    return [k for k, v in before.items() if Path(k).name not in RECORDS
            and not k.startswith(rewrites) and after.get(k) != v]


HOLD = textwrap.dedent("""
    import sys, time
    from capture.app.lock import SessionLock
    with SessionLock(sys.argv[1], command="markerlab run"):
        print("held", flush=True)
        time.sleep(120)
""")


def _main(args: list[str]) -> int:
    """The command line's exit code (argparse's errors exit through SystemExit)."""
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code)


def _signalled(args: list[str], s: Path, signum: int) -> tuple[int, str]:
    """The command in a process of its own, sent `signum` once it is tracking the walking trial."""
    proc = subprocess.Popen([sys.executable, "-m", "capture.app.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    log = s / "output" / "markerlab.log"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:  # the first run's log says "detected"
        if log.is_file() and "track static: up to date" in log.read_text(errors="replace"):
            break
        time.sleep(0.05)
    time.sleep(0.5)  # inside the detection of the walking trial
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


@pytest.mark.slow
@pytest.mark.parametrize("fault", [pytest.param(f, id=f.id, marks=f.marks) for f in FAULTS])
def test_fault(fault: Fault, processed_session, tmp_path, capfd):
    s = tmp_path / "session"
    shutil.copytree(processed_session, s)
    if fault.apply is not None:
        fault.apply(s)
    out = s / "output"
    before = _digests(out)
    args = [a.replace("{s}", str(s)) for a in fault.args]
    capfd.readouterr()
    if fault.id == "process-second-run":
        holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True)
        try:
            assert holder.stdout.readline().strip() == "held"
            code, err = _main(args), capfd.readouterr().err
        finally:
            holder.terminate()
            holder.wait(10)
    elif fault.id.startswith("process-sig"):
        code, err = _signalled(args, s, signal.SIGTERM if fault.id == "process-sigterm" else signal.SIGINT)
    else:
        code = _main(args)
        err = capfd.readouterr().err
    assert code == fault.code, err
    for fragment in fault.fragments:
        assert fragment in err, (fragment, err)
    assert "Traceback" not in err and not FFMPEG.search(err), err
    changed = _kept(before, _digests(out), fault.rewrites)
    assert changed == [], changed
    if fault.check is not None:
        fault.check(s)


def test_the_table_lists_every_row():
    """docs/reliability.md has one row per fault here, by id, and no other."""
    ids = re.findall(r"^\|\s*`([a-z0-9-]+)`\s*\|", DOC.read_text(encoding="utf-8"), flags=re.M)
    assert sorted(ids) == sorted(f.id for f in FAULTS)
    assert len(set(ids)) == len(ids)
