"""Real processes for the tests of worker processes and interrupts: start a command as the leader
of a new session (as a terminal starts a job: its own process group, so that a signal can go
to the whole group as Ctrl-C sends it), and list what is left of that session from /proc.

A background job of a non-interactive shell starts with SIGINT ignored, so these helpers never
go through a shell: the command is the leader of its own session (``start_new_session=True``)
and ``os.killpg`` reaches it and every process it started.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="lists processes from /proc (Linux)")


def markerlab(*args, timeout: float = 600):
    """Run the console script in a subprocess; (returncode, stdout, stderr)."""
    proc = subprocess.run([sys.executable, "-m", "capture.app.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)
    return proc.returncode, proc.stdout, proc.stderr


def session_processes(sid: int) -> dict[int, str]:
    """{pid: command line} of the live processes of session `sid` (zombies, which have ended
    and wait to be reaped, are not listed)."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[3]) != sid or fields[0] in "ZX":
                continue
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue
        found[int(entry)] = cmd.strip()
    return found


def alive(pid: int) -> bool:
    """Whether process `pid` exists and has not ended (a zombie has ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] not in "ZX"


def wait_until(condition, timeout: float, step: float = 0.05) -> float | None:
    """Seconds until `condition()` held, or None after `timeout` seconds."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if condition():
            return time.monotonic() - t0
        time.sleep(step)
    return None


def default_sigint(then=None) -> None:
    """In a child before exec: SIGINT at its default action, as a shell gives a command it runs
    in the foreground (a test runner may ignore SIGINT, e.g. pytest-xdist's workers, and an
    ignored signal stays ignored across exec); then `then`, if given."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if then is not None:
        then()


class Job:
    """A command running as the leader of a new session, its stderr in a file, with TMPDIR set
    to a folder of its own (to see what temporary files it leaves)."""

    def __init__(self, args, workdir: Path, env: dict | None = None, stdout=subprocess.DEVNULL,
                 stdin=subprocess.DEVNULL, preexec=None):
        self.tmp = workdir / "tmp"
        self.tmp.mkdir(parents=True, exist_ok=True)
        self._err_path = workdir / "stderr.txt"
        self._err = open(self._err_path, "w+b")
        environ = {**os.environ, **(env or {}), "TMPDIR": str(self.tmp)}
        self.proc = subprocess.Popen([str(a) for a in args], start_new_session=True, stdin=stdin,
                                     stdout=stdout, stderr=self._err, env=environ,
                                     preexec_fn=lambda: default_sigint(preexec))
        self.pid = self.proc.pid

    def processes(self) -> dict[int, str]:
        """The live processes of the job's session (the leader included while it runs)."""
        return session_processes(self.pid)

    def wait(self, timeout: float = 300) -> int:
        return self.proc.wait(timeout)

    @property
    def stderr(self) -> str:
        return self._err_path.read_text(errors="replace")

    def left_over(self, timeout: float) -> dict[int, str]:
        """The session's processes still alive `timeout` seconds after the leader ended (empty
        as soon as none is left)."""
        wait_until(lambda: not self.processes(), timeout)
        return self.processes()

    def close(self) -> None:
        """Kill whatever is left of the session (the test failed) and close the stderr file."""
        for pid in self.processes():
            try:
                os.kill(pid, 9)
            except OSError:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._err.close()
