"""Ending ``markerlab track`` mid-detection, as a terminal or a process manager does: Ctrl-C to the
whole process group (once, or three times), SIGTERM or SIGKILL to the main process. Each must
end with one line and its exit code, leave no process of its session and no temporary folder,
and the next run must resume (the finished chunks reused) and write what an uninterrupted run
writes. A run started with SIGHUP ignored (``nohup``) is not interrupted by SIGHUP.

A small rendered session: 3 cameras at 640 x 480 (two of them see each side's tags), 40 walking
PNG frames, tracked with the true calibration and 2 detection workers.
"""

import json
import os
import re
import shutil
import signal
import sys
import time

import numpy as np
import pytest

from tests.capture.processes import Job, linux_only, wait_until

pytestmark = [linux_only, pytest.mark.slow]

SESSION = {"cameras": 3, "size": (640, 480), "frames": 40, "static_frames": 1, "calibration_frames": 2,
           "images": True, "seed": 0}
N_CAMERA_FRAMES = 3 * 40

#: Seconds within which the workers must be gone once the main process has ended.
GONE_WITHIN = 5.0


def _track(folder, *options):
    return [sys.executable, "-m", "capture.app.cli", "track", folder, "--trial", "walking",
            "--calibration", folder / "truth" / "calibration.toml", "--workers", "2", *options]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """The rendered session (never modified: tests copy it)."""
    from synthetic_images.session import make_session

    return make_session(tmp_path_factory.mktemp("interrupts") / "session", processes=2, **SESSION)


def _copy(session, tmp_path):
    folder = tmp_path / "session"
    shutil.copytree(session, folder)
    return folder


def _parts(folder):
    """The chunks cached (not the temporary files of those being written, named ``.cam_*``)."""
    return sorted(p for p in (folder / "output" / "walking" / "detections").glob("cam_*.part-*.npz"))


def _detected(folder):
    """Every camera's detections cached whole: detection is over, the workers idle."""
    return len(list((folder / "output" / "walking" / "detections").glob("cam_??.npz"))) == SESSION["cameras"]


def _start_and_wait(folder, tmp_path, until=_parts) -> Job:
    """`markerlab track` as a job, once `until(folder)` holds (default: its first chunk of frames
    is cached, mid-detection)."""
    job = Job(_track(folder, "--quiet"), tmp_path / "job")
    waited = wait_until(lambda: until(folder) or job.proc.poll() is not None, 300, step=0.02)
    assert waited is not None and job.proc.poll() is None, f"the run ended first: {job.stderr}"
    assert len(job.processes()) >= 3, job.processes()        # the main process and its 2 workers
    return job


@pytest.fixture(scope="module")
def uninterrupted(session, tmp_path_factory):
    """The session tracked to the end, started with SIGHUP ignored (as ``nohup`` starts it) and
    sent SIGHUP mid-detection, which must not interrupt it: (folder, job)."""
    folder = _copy(session, tmp_path_factory.mktemp("uninterrupted"))
    job = Job(_track(folder, "--quiet"), folder.parent / "job",
              preexec=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        assert wait_until(lambda: _parts(folder) or job.proc.poll() is not None, 300, step=0.02)
        os.kill(job.pid, signal.SIGHUP)
        job.wait(600)
    finally:
        job.close()
    return folder, job


def test_sighup_ignored_at_start_stays_ignored(uninterrupted):
    _, job = uninterrupted
    assert job.proc.returncode == 0, job.stderr
    assert job.stderr == ""


def _ctrl_c(pid):
    os.killpg(pid, signal.SIGINT)


def _ctrl_c_three_times(pid):
    for _ in range(3):
        os.killpg(pid, signal.SIGINT)
        time.sleep(0.02)


@pytest.mark.parametrize(("until", "send"), [(_parts, _ctrl_c), (_detected, _ctrl_c), (_parts, _ctrl_c_three_times)],
                         ids=["mid-detection", "workers-idle", "pressed-three-times"])
def test_ctrl_c_prints_one_line_and_exits_130(session, tmp_path, until, send):
    folder = _copy(session, tmp_path)
    job = _start_and_wait(folder, tmp_path, until)
    try:
        send(job.pid)                                       # to the group, as a terminal sends Ctrl-C
        assert job.wait(60) == 130
        assert job.stderr.splitlines() == ["markerlab track: interrupted"]
        assert job.left_over(GONE_WITHIN) == {}
        assert list(job.tmp.iterdir()) == []
    finally:
        job.close()


def test_sigterm_prints_one_line_and_exits_143(session, tmp_path):
    folder = _copy(session, tmp_path)
    job = _start_and_wait(folder, tmp_path)
    try:
        os.kill(job.pid, signal.SIGTERM)                    # to the main process only
        assert job.wait(60) == 143
        assert job.stderr.splitlines() == ["markerlab track: terminated (signal 15)"]
        assert job.left_over(GONE_WITHIN) == {}
        assert list(job.tmp.iterdir()) == []
    finally:
        job.close()


def test_sigkill_leaves_nothing_and_the_next_run_resumes(session, uninterrupted, tmp_path):
    reference = uninterrupted[0]
    folder = _copy(session, tmp_path)
    job = _start_and_wait(folder, tmp_path)
    try:
        os.kill(job.pid, signal.SIGKILL)                    # to the main process only
        assert job.wait(60) == -signal.SIGKILL
        assert job.left_over(GONE_WITHIN) == {}             # the workers ended with it
        assert list(job.tmp.iterdir()) == []
    finally:
        job.close()
    kept = _parts(folder)
    done = sum(int(m[1]) - int(m[0]) for m in (re.search(r"part-(\d+)-(\d+)", p.name).groups() for p in kept))
    assert done > 0

    rerun = Job(_track(folder), tmp_path / "rerun")         # with its progress line
    try:
        assert rerun.wait(600) == 0, rerun.stderr
    finally:
        rerun.close()
    # stderr is a pipe: the progress report is one line, "detecting markers: N frames in T s"
    totals = {int(t) for t in re.findall(r"detecting markers: (\d+) frames in", rerun.stderr)}
    assert totals == {N_CAMERA_FRAMES - done}               # only the frames not kept were detected
    assert _parts(folder) == []

    out, ref = folder / "output" / "walking", reference / "output" / "walking"
    for name in ("markers.csv", "markers.trc"):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name
    for cached in sorted((ref / "detections").glob("*.npz")):
        with np.load(cached) as a, np.load(out / "detections" / cached.name) as b:
            for key in a.files:
                if key != "meta":
                    np.testing.assert_array_equal(a[key], b[key], err_msg=f"{cached.name}: {key}")
            meta_a, meta_b = json.loads(str(a["meta"])), json.loads(str(b["meta"]))
            for key in ("cpu_seconds", "source"):       # this run's CPU time; this copy's files
                meta_a.pop(key), meta_b.pop(key)
            assert meta_a == meta_b
