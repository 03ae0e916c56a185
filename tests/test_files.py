"""Every writer of the package goes through kinematics.files.atomic_write: ordinary permissions, no
temporary file left behind, the old file intact when writing fails."""

import os
import stat

import numpy as np
import pytest

from calibration.boards import CharucoBoard
from calibration.camera import Camera
from calibration.printing import save_board, save_tag_sheet
from calibration.rig import CameraRig
from kinematics.files import atomic_write, atomic_write_text
from kinematics.io import write_angles_csv


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_writers_give_ordinary_permissions(tmp_path, umask_022):
    cam = Camera("c0", (640, 480), np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5),
                 np.zeros(3), np.array([0.0, 0.0, 3.0]))
    written = [
        atomic_write_text(tmp_path / "a.txt", "x\n"),
        CameraRig([cam]).save(tmp_path / "rig.toml"),
        save_board(CharucoBoard((5, 7), 0.04, 0.03, "DICT_4X4_50"), tmp_path / "board.png", dpi=50),
        *save_tag_sheet("DICT_4X4_50", [("A", 0, 0.05)], tmp_path / "tags.pdf", dpi=50),
    ]
    write_angles_csv(tmp_path / "angles.csv", np.arange(3) / 50, {"knee_r_flexion": np.zeros(3)})
    written.append(tmp_path / "angles.csv")
    for path in written:
        assert stat.S_IMODE(path.stat().st_mode) == 0o644, path
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written)  # no temporaries


def test_failed_write_keeps_the_old_file(tmp_path):
    target = atomic_write_text(tmp_path / "keep.txt", "old")

    def fail(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, fail)
    assert target.read_text() == "old" and list(tmp_path.iterdir()) == [target]
