"""``markerlab batch`` on a local Dask cluster of two worker processes.

Three small rendered sessions (the shared fixtures of tests/conftest.py, copied into a study
folder): the ArUco and the coloured-sphere sessions, and the ArUco session with one walking video
that will not open, plus a folder whose session.toml is malformed. The good sessions' files must
be byte-identical to those of ``markerlab run`` on the same sessions, the broken ones reported
with their reason; a worker killed in the middle of a detection chunk must change nothing.
"""

import csv
import json
import os
import shutil
import threading
import time

import pytest

from capture.app.batch import BatchError, find_sessions, run_batch
from capture.app.cli import main

distributed = pytest.importorskip("distributed")

#: The files that must be byte-identical to markerlab run's.
SESSION_FILES = ["calibration.toml"]
TRIAL_FILES = {"static": ["markers.c3d", "markers.trc", "markers.csv"],
               "walking": ["markers.c3d", "markers.trc", "markers.csv", "angles.mot", "angles.csv"]}


def outputs(folder):
    """{relative path: bytes} of the files that must match."""
    out = folder / "output"
    files = SESSION_FILES + [f"{t}/{f}" for t, names in TRIAL_FILES.items() for f in names]
    return {f: (out / f).read_bytes() for f in files}


# --------------------------------------------------------------------------- no cluster


def test_sessions_from_folders_and_lists(tmp_path):
    study = tmp_path / "study"
    for name in ("s10", "s2", "sub/s1"):
        (study / name).mkdir(parents=True)
        (study / name / "session.toml").write_text("", encoding="utf-8")
    (study / "s2" / "output" / "x").mkdir(parents=True)          # not searched below a session
    (study / "s2" / "output" / "x" / "session.toml").write_text("", encoding="utf-8")
    listing = tmp_path / "sessions.txt"
    listing.write_text("# the study\nstudy/s10\n\nstudy/sub/s1  # again\n", encoding="utf-8")
    found = find_sessions([study, listing])
    assert found == [(study / n).resolve() for n in ("s2", "s10", "sub/s1")]   # natural order, each once
    with pytest.raises(BatchError, match="No such session folder"):
        find_sessions([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match="No session in"):
        find_sessions([tmp_path / "empty"])


def test_batch_command_without_sessions(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "missing"), "-q"]) == 2
    assert "No such session folder" in capsys.readouterr().err


# --------------------------------------------------------------------------- on a cluster

@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None, silence_logs=50)
    with distributed.Client(cluster) as c:
        yield c
    cluster.close()


@pytest.fixture(scope="module")
def study(aruco_session, colour_session, processed_session, colour_run, tmp_path_factory):
    """The study folder: two good sessions, one with a broken video, one with a bad session.toml;
    and markerlab run's outputs of the two good ones (the suite's runs, tests/conftest.py)."""
    root = tmp_path_factory.mktemp("study")
    assert colour_run[1] == 0, colour_run[3]
    refs = {"aruco": processed_session, "colour": colour_run[0]}
    for name, src in (("aruco", aruco_session), ("colour", colour_session)):
        shutil.copytree(src, root / name)
    shutil.copytree(aruco_session, root / "broken_video")
    (root / "broken_video" / "trials" / "walking" / "cam_01.mp4").write_bytes(b"not a video" * 100)
    (root / "bad_toml").mkdir()
    (root / "bad_toml" / "session.toml").write_text("[session]\nformat = 1\nframerate = 50\n", encoding="utf-8")
    return root, refs


@pytest.fixture(scope="module")
def batch(study, client):
    root, _ = study
    t0 = time.perf_counter()
    result = run_batch([root], client=client, summary=root / "batch_summary.json", progress=False)
    return result, time.perf_counter() - t0


@pytest.mark.slow
def test_good_sessions_are_identical_to_markerlab_run(study, batch):
    root, refs = study
    result, _ = batch
    status = {s.path.name: s for s in result.sessions}
    for name in ("aruco", "colour"):
        assert status[name].ok, status[name].error
        got, want = outputs(root / name), outputs(refs[name])
        assert [f for f in want if got[f] != want[f]] == []
        last = json.loads((root / name / "output" / "last_run.json").read_text())
        assert last["status"] == "ok" and last["command"] == "markerlab batch"
    # 2 sessions x (check, calibrate, 4 cameras x 2 trials x 1 chunk, 2 tracks, model, kinematics, report)
    assert status["aruco"].tasks == status["colour"].tasks == 1 + 1 + 8 + 2 + 1 + 1 + 1


@pytest.mark.slow
def test_broken_sessions_are_reported_and_do_not_stop_the_others(study, batch):
    root, _ = study
    result, _ = batch
    assert not result.ok
    status = {s.path.name: s for s in result.sessions}
    assert [s.path.name for s in result.sessions] == ["aruco", "bad_toml", "broken_video", "colour"]
    video = status["broken_video"]
    assert video.status == "failed" and video.step == "check"
    assert "cannot open video file" in video.error and "cam_01.mp4" in video.error
    last = json.loads((root / "broken_video" / "output" / "last_run.json").read_text())
    assert last["status"] == "failed" and "cam_01.mp4" in last["error"]
    bad = status["bad_toml"]
    assert bad.status == "failed" and bad.step == "load"
    assert "bad_toml/session.toml" in bad.error and "cameras: missing" in bad.error
    # the summary lists every session, with the headline figures of the good ones
    summary = json.loads((root / "batch_summary.json").read_text())
    assert (summary["ok"], summary["failed"]) == (2, 2)
    rows = {os.path.basename(r["session"]): r for r in csv.DictReader((root / "batch_summary.csv").open())}
    assert {k: r["status"] for k, r in rows.items()} == {"aruco": "ok", "colour": "ok", "broken_video": "failed",
                                                         "bad_toml": "failed"}
    assert rows["broken_video"]["failed_step"] == "check" and "cam_01.mp4" in rows["broken_video"]["error"]
    for name in ("aruco", "colour"):
        row = next(r for r in summary["sessions"] if r["session"].endswith(name))
        cal = json.loads((root / name / "output" / "calibration.json").read_text())
        walk = json.loads((root / name / "output" / "walking" / "summary.json").read_text())["markers"]
        assert row["status"] == "ok" and row["calibration_rms_px"] == cal["rms_px"]
        assert row["figures"]["trials"]["walking"]["coverage_percent"] == pytest.approx(
            100 * walk["measured_fraction"], abs=1e-9)
        assert row["calibration_rms_px"] < 0.2      # px: exact renders calibrate to a few hundredths
        assert row["residual_mm_median"] < 2.0      # mm: tags triangulate to a fraction of a mm


@pytest.mark.slow
def test_a_rerun_skips_what_is_up_to_date(study, batch, client):
    root, _ = study
    before = {p: p.stat().st_mtime_ns for p in (root / "aruco" / "output").rglob("markers.*")}
    again = run_batch([root / "aruco", root / "colour"], client=client, progress=False)
    assert again.ok
    for s in again.sessions:
        detect = [r for r in s.records.values() if r.step == "detect"]
        assert detect and all(r.info["up_to_date"] for r in detect)
    assert {p: p.stat().st_mtime_ns for p in before} == before
    # markerlab run finds the batch's steps up to date too
    assert main(["run", str(root / "aruco"), "-q"]) == 0
    assert {p: p.stat().st_mtime_ns for p in before} == before


def _executing(dask_worker):
    return [str(ts.key) for ts in dask_worker.state.executing]


@pytest.mark.slow
def test_a_worker_killed_during_detection_changes_nothing(study, client, batch, tmp_path):
    """Kill (SIGKILL) the worker running a detection chunk: the chunk runs again, same files."""
    _, refs = study
    folder = tmp_path / "session"
    shutil.copytree(refs["aruco"], folder)
    for trial in TRIAL_FILES:                 # tracked again from the videos; the calibration is kept
        shutil.rmtree(folder / "output" / trial)
    killed = {}

    def kill_one_chunk():
        deadline = time.time() + 300
        while time.time() < deadline and not killed:
            for addr, keys in client.run(_executing).items():
                chunk = [k for k in keys if k.startswith("detect-")]
                if chunk:
                    time.sleep(0.3)                   # well inside the chunk (seconds long)
                    pid = client.run(os.getpid, workers=[addr])[addr]
                    os.kill(pid, 9)
                    killed.update(key=chunk[0], worker=addr, pid=pid)
                    return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_chunk, daemon=True)
    killer.start()
    result = run_batch([folder], client=client, progress=False)
    killer.join(timeout=5)
    assert killed, "no detection chunk was seen running"
    assert result.ok, result.sessions[0].error
    assert outputs(folder) == outputs(refs["aruco"])
    # the killed chunk was run again on another (or the restarted) worker
    chunk = [r for r in result.sessions[0].records.values() if r.task == killed["key"]]
    assert len(chunk) == 1 and not chunk[0].worker.startswith(killed["worker"] + " ")
    client.wait_for_workers(2, timeout=60)
