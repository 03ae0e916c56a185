"""Progress reports: a tqdm bar on a terminal, plain lines anywhere else.

A bar redraws itself with carriage returns, which a log file, a pipe or a CI job records as
hundreds of partial lines. :func:`progress_bar` therefore gives a tqdm bar only when its stream
is a terminal (or a notebook); otherwise it writes one line when the step ends, naming the
step, how much it did and how long it took (``rendering: 664 frames in 48.5 s``), and one line a
minute while a long step runs (``rendering: 310 of 664 frames (60 s)``). Both objects take the
same calls: iteration over a wrapped iterable, ``update(n)``, ``set_postfix_str(text)``,
``close()`` and ``with``; ``total`` may be changed as the work grows.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable

__all__ = ["progress_bar"]

#: Seconds between the interim lines of a plain report.
INTERIM_SECONDS = 60.0


def _interactive(stream) -> bool:
    if "ipykernel" in sys.modules:  # a notebook: tqdm.auto draws a widget
        return True
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:  # a closed stream
        return False


def progress_bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
                 unit: str = "it", leave: bool = True, stream=None):
    """A progress report for one step: a tqdm bar on a terminal, plain lines otherwise.

    Parameters
    ----------
    iterable : iterable, optional
        Items to pass through, counting each; or None and call ``update(n)``.
    total : int, optional
        How many items the step has (``len(iterable)`` when it has one).
    desc : str
        The step's name, e.g. ``"rendering"``.
    unit : str
        What is counted, singular (``"frame"``); plain lines add an "s".
    leave : bool
        Whether a terminal bar stays on screen when done (plain lines always stay).
    stream : file-like, optional
        Where to write; ``sys.stderr`` by default (read when called).

    Returns
    -------
    tqdm.tqdm or PlainProgress
        Iterate over it (with `iterable`), or call ``update(n)``; ``close()`` ends it (also
        at the end of the iteration and of a ``with`` block).
    """
    stream = sys.stderr if stream is None else stream
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if _interactive(stream):
        from tqdm.auto import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave, file=stream)
    return PlainProgress(iterable, total=total, desc=desc, unit=unit, stream=stream)


class PlainProgress:
    """The report :func:`progress_bar` gives when its stream is not a terminal."""

    def __init__(self, iterable=None, *, total=None, desc="", unit="it", stream=None):
        self.iterable = iterable
        self.total = total
        self.desc = desc
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.n = 0
        self._start = self._last = time.monotonic()
        self._closed = False
        self.postfix = ""

    def _units(self) -> str:
        return self.unit if self.unit.endswith("s") else self.unit + "s"

    def _write(self, text: str) -> None:
        prefix = f"{self.desc}: " if self.desc else ""
        suffix = f", {self.postfix}" if self.postfix else ""
        print(prefix + text + suffix, file=self.stream, flush=True)

    def set_postfix_str(self, text: str) -> None:
        """What the next line adds after the count (tqdm's call of the same name)."""
        self.postfix = str(text)

    def update(self, n: int = 1) -> None:
        """Count `n` more items; every :data:`INTERIM_SECONDS` a line says how far it got."""
        self.n += n
        now = time.monotonic()
        if now - self._last >= INTERIM_SECONDS and not self._closed:
            self._last = now
            of = f" of {self.total}" if self.total else ""
            self._write(f"{self.n}{of} {self._units()} ({now - self._start:.0f} s)")

    def close(self) -> None:
        """End the step: one line with the count and the time taken (once)."""
        if self._closed:
            return
        self._closed = True
        self._write(f"{self.n} {self._units()} in {time.monotonic() - self._start:.1f} s")

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
