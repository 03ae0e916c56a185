"""Progress reports: a bar on a terminal, plain lines (no carriage returns) in logs and pipes."""

import io
import re

import pytest

from kinematics import progress
from kinematics.progress import PlainProgress, progress_bar


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_plain_lines_when_not_a_terminal():
    stream = io.StringIO()
    items = list(progress_bar(range(7), desc="board cam_00", unit="frame", stream=stream))
    assert items == list(range(7))  # passed through unchanged
    text = stream.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 1 and lines[0].startswith("board cam_00: 7 frames in ") and lines[0].endswith(" s")


def test_update_and_close_once():
    stream = io.StringIO()
    with progress_bar(total=10, desc="detecting markers", unit="frame", stream=stream) as bar:
        assert isinstance(bar, PlainProgress)
        bar.update(4)
        bar.update(6)
        bar.close()
    assert stream.getvalue().count("\n") == 1  # the with block does not close it again
    assert stream.getvalue().startswith("detecting markers: 10 frames in ")


def test_interim_lines_of_a_long_step(monkeypatch):
    monkeypatch.setattr(progress, "INTERIM_SECONDS", 0.0)
    stream = io.StringIO()
    bar = progress_bar(total=3, desc="rendering", unit="frame", stream=stream)
    for _ in range(3):
        bar.update(1)
    bar.close()
    lines = stream.getvalue().splitlines()
    for k in (1, 2, 3):
        assert re.fullmatch(rf"rendering: {k} of 3 frames \(\d+ s\)", lines[k - 1]), lines[k - 1]
    assert lines[3].startswith("rendering: 3 frames in ")


def test_a_bar_on_a_terminal():
    tqdm = pytest.importorskip("tqdm")
    stream = _Terminal()
    bar = progress_bar(range(5), desc="rendering", unit="frame", stream=stream)
    assert isinstance(bar, tqdm.tqdm)
    assert list(bar) == list(range(5))
    assert "\r" in stream.getvalue() and "5/5" in stream.getvalue()


def test_a_growing_total_and_a_postfix_as_the_batch_uses_them():
    stream = io.StringIO()
    bar = progress_bar(total=0, desc="markerlab batch", unit="task", stream=stream)
    bar.total += 3
    bar.update(3)
    bar.set_postfix_str("sessions 1/1 done, 0 failed")
    bar.close()
    line = stream.getvalue().strip()
    assert "\r" not in line and line.startswith("markerlab batch: 3 tasks in ")
    assert line.endswith(", sessions 1/1 done, 0 failed")

