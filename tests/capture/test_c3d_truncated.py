"""A C3D file cut short (an interrupted copy) is an error naming what its header declares and
what the file holds, never a shorter trial read in silence."""

import struct

import numpy as np
import pytest

from capture.trajectories import MarkerTrajectories, TrajectoryFileError
from tests.data import shared_data


def _traj(n_frames=20, n_markers=6, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(0.0, 0.3, (n_frames, n_markers, 3))
    return MarkerTrajectories([f"M{k}" for k in range(n_markers)], 50.0, p)


def _data_end(data: bytes, n_frames=20, n_markers=6) -> int:
    """Byte after the last frame: data from header word 9's block, 4 float words per point."""
    start = (struct.unpack_from("<H", data, 16)[0] - 1) * 512
    return start + n_frames * n_markers * 4 * 4


@pytest.mark.parametrize("keep", ["half", "one byte short"])
def test_own_file_cut_short(tmp_path, keep):
    path = _traj().to_c3d(tmp_path / "walk.c3d")
    data = path.read_bytes()
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(data[: len(data) // 2 if keep == "half" else _data_end(data) - 1])
    with pytest.raises(TrajectoryFileError, match=r"cut.c3d: the header declares 20 frames \(1..20\) but "
                                                   r"the file holds \d+: .*truncated copy"):
        MarkerTrajectories.from_c3d(cut)


def test_whole_file_and_extra_bytes_read(tmp_path):
    traj = _traj()
    path = traj.to_c3d(tmp_path / "walk.c3d")
    np.testing.assert_allclose(MarkerTrajectories.from_c3d(path).positions, traj.positions, atol=1e-6)
    data = path.read_bytes()
    path.write_bytes(data[: _data_end(data)])  # the block padding after the last frame is not needed
    assert MarkerTrajectories.from_c3d(path).n_frames == 20
    path.write_bytes(data + b"\0" * 700)  # nor is anything after it harmful
    assert MarkerTrajectories.from_c3d(path).n_frames == 20


def test_real_plugingait_static_cut_in_half(tmp_path):
    src = shared_data("plugingait_cadop") / "Static_trial.c3d"
    data = src.read_bytes()
    cut = tmp_path / "Static_half.c3d"
    cut.write_bytes(data[: len(data) // 2])
    # 498 frames of 179 points and 621 analog samples per frame (Vicon, 120 Hz): ezc3d alone
    # reads 245 of them and rewrites its frame counts to match
    with pytest.raises(TrajectoryFileError, match=r"declares 498 frames \(1..498\) but the file holds 245"):
        MarkerTrajectories.from_c3d(cut)
    assert MarkerTrajectories.from_c3d(src).n_frames == 498
