"""One run per session at a time: the session lock, in real processes."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from capture.app.lock import SessionLock, SessionLockedError

HOLD = textwrap.dedent("""
    import sys, time
    from capture.app.lock import SessionLock
    with SessionLock(sys.argv[1], command="markerlab run"):
        print("held", flush=True)
        time.sleep(60)
""")


def _holder(out):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_is_refused_naming_the_first(tmp_path):
    proc = _holder(tmp_path)
    try:
        with pytest.raises(SessionLockedError, match=rf"pid {proc.pid} on .*markerlab run.*wait for it"):
            with SessionLock(tmp_path):
                pass
    finally:
        proc.terminate()
        proc.wait(10)
    with SessionLock(tmp_path):  # released by the holder's end
        assert json.loads((tmp_path / ".markerlab.lock.json").read_text())["pid"] == os.getpid()


def test_a_killed_run_leaves_no_stale_lock(tmp_path, caplog):
    proc = _holder(tmp_path)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    assert json.loads((tmp_path / ".markerlab.lock.json").read_text())["running"] is True
    with caplog.at_level("INFO", logger="markerlab"), SessionLock(tmp_path):
        pass
    assert f"recovered the lock of a run that did not finish: pid {proc.pid}" in caplog.text
    record = json.loads((tmp_path / ".markerlab.lock.json").read_text())
    assert record["pid"] == os.getpid() and record["running"] is False


def test_the_lock_is_released_after_an_error(tmp_path):
    with pytest.raises(ValueError), SessionLock(tmp_path):
        raise ValueError("boom")
    t0 = time.perf_counter()
    with SessionLock(tmp_path):
        pass
    assert time.perf_counter() - t0 < 1.0  # taken at once


def test_a_killed_writer_leaves_nothing_once_the_lock_is_taken(tmp_path, caplog):
    script = textwrap.dedent("""
        import os, signal, sys
        from pathlib import Path
        from kinematics.files import atomic_write
        def write(tmp):
            tmp.write_bytes(b"half")
            os.kill(os.getpid(), signal.SIGKILL)   # killed in the middle of the write
        atomic_write(Path(sys.argv[1]) / "trial" / "markers.c3d", write)
    """)
    (tmp_path / "trial").mkdir()
    (tmp_path / "trial" / ".keep.json").write_text("{}")  # a hidden file that is not a temporary
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path)])
    assert proc.returncode == -signal.SIGKILL
    left = [p.name for p in (tmp_path / "trial").iterdir()]
    assert len(left) == 2 and any(n.startswith(".markers.") and n.endswith(".tmp.c3d") for n in left)
    with caplog.at_level("INFO", logger="markerlab"), SessionLock(tmp_path):
        pass
    assert [p.name for p in (tmp_path / "trial").iterdir()] == [".keep.json"]
    assert "removed 1 unfinished temporary file(s)" in caplog.text
