"""Processing options are checked when the command line is read, before any work starts."""

import time

import pytest

from capture.app.cli import main
from tests.capture.app.sessions import VALID, write_folder


@pytest.mark.parametrize("option, value, words", [
    ("--cutoff", "-5", "expected a frequency >= 0 Hz (0 = no filter), got -5"),
    ("--cutoff", "fast", "expected a frequency in Hz"),
    ("--cutoff", "inf", "expected a frequency >= 0 Hz"),
    ("--workers", "0", "expected a number of processes, a whole number >= 1, got 0"),
    ("--workers", "-3", "a whole number >= 1, got -3"),
    ("--min-cameras", "1", "expected a number of cameras, a whole number >= 2, got 1"),
    ("--max-gap", "-1", "expected a number of frames, a whole number >= 0, got -1"),
    ("--max-gap", "2.5", "a whole number >= 0, got '2.5'"),
])
def test_a_bad_option_stops_the_command_line(tmp_path, capsys, option, value, words):
    with pytest.raises(SystemExit) as exc:
        main(["run", str(tmp_path), option, value])
    assert exc.value.code == 2
    assert words in capsys.readouterr().err


def test_kinematics_options_too(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["kinematics", "m.c3d", "--static", "s.c3d", "--max-gap", "-2"])
    assert exc.value.code == 2 and "a whole number >= 0, got -2" in capsys.readouterr().err


def test_cutoff_above_nyquist_stops_before_any_work(tmp_path, capsys):
    folder = write_folder(tmp_path / "s", VALID)  # 100 frames per second
    t0 = time.perf_counter()
    assert main(["run", str(folder), "--cutoff", "50", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "cut-off 50 Hz is not below half the 100 Hz frame rate" in err and "--cutoff 0" in err
    assert time.perf_counter() - t0 < 10  # no calibration or detection was tried
    assert not (folder / "output" / "calibration.toml").exists()
    assert not (folder / "output" / "steps.json").exists()
