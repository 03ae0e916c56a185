"""One run per session at a time: a lock on the session's output folder.

``output/.markerlab.lock`` is held with an operating-system file lock (``fcntl.flock`` on POSIX,
``msvcrt.locking`` on Windows, through the filelock package) for the whole run, so a second
``markerlab run`` on the same session stops at once with the pid, host and start time of the run
that holds it. The lock is released by the operating system when the holding process ends in any
way (a crash or SIGKILL included), so a lock left by a killed run never blocks: the next run takes
it, says that it recovered it, and overwrites the holder record ``output/.markerlab.lock.json``.
Once the lock is held, the temporary files that a killed run's atomic writes left in the output
folder are removed (:func:`kinematics.files.remove_stale_temporaries`): nobody else writes there.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from pathlib import Path

from filelock import FileLock, Timeout

from kinematics.files import remove_stale_temporaries
from kinematics.validation import MarkerlabError

__all__ = ["SessionLock", "SessionLockedError"]

log = logging.getLogger("markerlab")

LOCK_FILE = ".markerlab.lock"
HOLDER_FILE = ".markerlab.lock.json"


class SessionLockedError(MarkerlabError):
    """Another markerlab run holds the session's lock."""


def _describe(holder: dict) -> str:
    started = holder.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if started else "an unknown time"
    return (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} "
            f"({holder.get('command', 'markerlab')}, started {when})")


class SessionLock:
    """Hold ``<out>/.markerlab.lock`` for the duration of a ``with`` block.

    Parameters
    ----------
    out : str or Path
        The session's output folder (created if missing).
    command : str
        What holds the lock, for the message another run prints (e.g. ``"markerlab run"``).

    Raises
    ------
    SessionLockedError
        On entry, when another process holds the lock.
    """

    def __init__(self, out, command: str = "markerlab"):
        self.out = Path(out)
        self.command = command
        self._lock: FileLock | None = None

    @property
    def holder_path(self) -> Path:
        return self.out / HOLDER_FILE

    def holder(self) -> dict:
        """The record of the last process that took the lock (empty if none or unreadable)."""
        try:
            return json.loads(self.holder_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}

    def __enter__(self) -> SessionLock:
        self.out.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(self.out / LOCK_FILE), timeout=0, thread_local=False)
        try:
            lock.acquire()
        except Timeout:
            raise SessionLockedError(
                f"Another markerlab run is processing this session: {_describe(self.holder())} holds "
                f"{self.out / LOCK_FILE}. Likely fix: wait for it to finish (or stop it); a run that "
                "was killed releases the lock by itself.") from None
        previous = self.holder()
        if previous and previous.get("running"):
            log.info("lock: recovered the lock of a run that did not finish: %s", _describe(previous))
        stale = remove_stale_temporaries(self.out)
        if stale:
            log.info("lock: removed %d unfinished temporary file(s) of an interrupted run", len(stale))
        self._lock = lock
        record = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                  "started": time.time(), "running": True}
        self.holder_path.write_text(json.dumps(record) + "\n", encoding="utf-8")
        return self

    def __exit__(self, *exc) -> None:
        if self._lock is None:
            return
        try:
            record = self.holder()
            record["running"] = False
            self.holder_path.write_text(json.dumps(record) + "\n", encoding="utf-8")
        except OSError:
            pass
        self._lock.release()
        self._lock = None
