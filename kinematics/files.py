"""Atomic file writes: a finished file appears under its name, or nothing does.

Every output of markerlab (marker and angle files, calibrations, plots, reports) is written to
a temporary file in the target's folder and renamed over the target, so an interrupted run
never leaves half a file.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_text", "remove_stale_temporaries"]

#: The temporary files of :func:`atomic_write`: ``.<stem>.<8 random characters>.tmp<suffix>``.
_TEMPORARY = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp(\.[^./]+)?$")


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` then rename the temporary file over `path`.

    The temporary file lives in the target's folder (so the rename is atomic
    on POSIX and Windows), is hidden, and keeps the target's suffix
    (``.<stem>.<random>.tmp<suffix>``); it is removed if `write` raises. A
    process killed while writing leaves it behind: :func:`remove_stale_temporaries`
    removes such files. The result gets the permissions of the file it replaces,
    or the usual ones for a new file (0666 less the umask), not the private
    0600 of a temporary file.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        try:
            mode = path.stat().st_mode & 0o7777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp_path, mode)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8, newlines as given) to `path` atomically, flushed to disk."""
    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, write)


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that :func:`atomic_write` left below `folder` in a process
    that was killed while writing; return them.

    Call it only while no other process writes there (e.g. holding the session's lock): a
    temporary file of a write in progress looks the same.
    """
    removed = []
    for root, _dirs, files in os.walk(folder):
        for name in files:
            if _TEMPORARY.match(name):
                p = Path(root) / name
                p.unlink(missing_ok=True)
                removed.append(p)
    return removed
