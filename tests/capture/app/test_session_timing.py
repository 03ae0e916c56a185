"""session.toml's timing keys: known time offsets and the calibration frames' times."""

import numpy as np
import pytest

from capture.app.session import SessionFileError, load_session, read_frame_times, write_frame_times
from tests.capture.app.sessions import VALID
from tests.capture.app.sessions import write_folder as _write

TIMED = VALID.replace('[cameras.calibration]', 'calibration_times = "calibration/times.csv"\n\n'
                      '[cameras.time_offsets]\ncam_1 = 0.008\ncam_2 = -0.012\n\n[cameras.calibration]')


def test_time_offsets_and_calibration_times_are_read(tmp_path):
    folder = _write(tmp_path / "s", TIMED)
    times = np.r_[0.0, 0.01, 0.02, 1.0, 1.01]
    write_frame_times(folder / "calibration" / "times.csv", times)
    s = load_session(folder)
    assert s.time_offsets == {"cam_1": 0.008, "cam_2": -0.012}
    np.testing.assert_array_equal(s.calibration_frame_times(5), times)     # repr: exact
    with pytest.raises(SessionFileError, match="holds 5 times.*6 frames"):
        s.calibration_frame_times(6)
    plain = load_session(_write(tmp_path / "plain"))
    assert plain.time_offsets == {} and plain.calibration_times is None
    np.testing.assert_array_equal(plain.calibration_frame_times(3), np.arange(3) / 100.0)


@pytest.mark.parametrize("old, new, words", [
    ("cam_2 = -0.012", "cam_9 = -0.012", r"cameras\.time_offsets.*cam_9"),
    ("cam_1 = 0.008", 'cam_1 = "8 ms"', r"cameras\.time_offsets\.cam_1.*number"),
])
def test_bad_time_offsets_are_named(tmp_path, old, new, words):
    folder = _write(tmp_path / "s", TIMED.replace(old, new))
    write_frame_times(folder / "calibration" / "times.csv", [0.0, 0.1])
    with pytest.raises(SessionFileError, match=words):
        load_session(folder)


def test_missing_or_bad_times_file_is_named(tmp_path):
    folder = _write(tmp_path / "s", TIMED)
    with pytest.raises(SessionFileError, match=r"cameras\.calibration_times.*does not exist"):
        load_session(folder)
    bad = folder / "calibration" / "times.csv"
    bad.write_text("time_s\n0.0\n0.5\n0.2\n")
    with pytest.raises(SessionFileError, match="increasing"):
        read_frame_times(bad)
    bad.write_text("0.0\nsoon\n")
    with pytest.raises(SessionFileError, match="one time in seconds per line"):
        read_frame_times(bad)
