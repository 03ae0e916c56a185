"""Truth files: what the writers write the readers give back, exactly; the layout of truth/."""

import numpy as np
import pytest

from calibration.camera import Camera
from synthetic_images.truth import (
    VISIBILITY,
    TruthFolder,
    read_angles,
    read_board,
    read_floor,
    read_markers,
    read_poses,
    read_projections,
    read_rig,
    write_angles,
    write_board,
    write_floor,
    write_markers,
    write_poses,
    write_projections,
    write_rig,
)


def test_layout(tmp_path):
    t = TruthFolder(str(tmp_path / "truth"))
    assert t.root == tmp_path / "truth"
    assert t.rig == t.root / "calibration.toml" and t.board == t.root / "calibration" / "board.npz"
    assert t.floor == t.root / "floor.npz"
    assert [t.markers("walk"), t.poses("walk"), t.angles("walk"), t.projections("walk")] == [
        t.root / "walk" / name for name in ("markers.csv", "poses.npz", "angles.csv", "projections.npz")]


def test_markers_round_trip_exactly(tmp_path):
    rng = np.random.default_rng(4)
    labels = ["RASI", "RASI_c0", "LTH1"]
    pos = rng.normal(scale=0.7, size=(5, 3, 3))
    pos[2, 1] = np.nan                                  # a point absent in one frame
    path = TruthFolder(tmp_path).markers("walk")
    write_markers(path, labels, pos)
    x, y, z = pos[0, 0].tolist()
    assert path.read_text().splitlines()[:2] == ["frame,label,x,y,z", f"0,RASI,{x!r},{y!r},{z!r}"]
    got_labels, got = read_markers(path)
    assert got_labels == labels
    np.testing.assert_array_equal(got, pos)            # repr of a float64 reads back to the same bits
    one = tmp_path / "one.csv"
    write_markers(one, ["A"], pos[:1, :1])               # a single row
    assert read_markers(one)[0] == ["A"] and np.array_equal(read_markers(one)[1], pos[:1, :1])


def test_npz_and_csv_files_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    t = TruthFolder(tmp_path / "truth")
    poses = {"pelvis": rng.normal(size=(4, 4, 4)), "thigh_r": np.full((4, 4, 4), np.nan)}
    write_poses(t.poses("static"), poses)
    got = read_poses(t.poses("static"))
    assert list(got) == list(poses)
    for k in poses:
        np.testing.assert_array_equal(got[k], poses[k])
    times = np.arange(4) / 50.0
    table = {"hip_r_flexion": rng.normal(size=4), "hip_r_adduction": rng.normal(size=4)}
    write_angles(t.angles("static"), times, table)
    t_got, cols = read_angles(t.angles("static"))
    np.testing.assert_allclose(t_got, times, atol=1e-9)  # the angles CSV's own precision
    for k in table:
        np.testing.assert_allclose(cols[k], table[k], atol=1e-9)
    vis = {"uv": rng.normal(size=(2, 4, 3, 2)), **{k: rng.random((2, 4, 3)) > 0.5 for k in VISIBILITY[1:]}}
    write_projections(t.projections("static"), labels=["a", "b", "c"], cameras=["cam_0", "cam_1"],
                      time=times, visibility=vis)
    proj = read_projections(t.projections("static"))
    assert list(proj) == ["labels", "cameras", "time", *VISIBILITY]
    assert proj["labels"].tolist() == ["a", "b", "c"] and proj["cameras"].tolist() == ["cam_0", "cam_1"]
    for k in VISIBILITY:
        np.testing.assert_array_equal(proj[k], vis[k])
    T = rng.normal(size=(3, 4, 4))
    write_board(t.board, T_lab_board=T, corners=rng.normal(size=(3, 5, 3)), time=times[:3],
                uv=rng.normal(size=(2, 3, 5, 2)), visible=np.ones((2, 3, 5), bool), cameras=["x", "y"])
    board = read_board(t.board)
    np.testing.assert_array_equal(board["T_lab_board"], T)
    assert board["cameras"].tolist() == ["x", "y"] and board["visible"].dtype == bool
    write_floor(t.floor, T_lab_board=T[0], corners=T[:, 0, :3], uv=np.zeros((2, 3, 2)),
                visible=np.zeros((2, 3), bool), cameras=["x", "y"])
    np.testing.assert_array_equal(read_floor(t.floor)["corners"], T[:, 0, :3])


def test_rig_round_trip(tmp_path):
    cams = [Camera(f"cam_{k}", (640, 480), [[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]],
                   [0.01 * k, 0, 0, 0, 0], [0.1, 0.2 * k, 0.3], [0.5, -0.2, 3.0 + k]) for k in range(2)]
    path = TruthFolder(tmp_path).rig
    write_rig(path, cams)
    rig = read_rig(path)
    assert rig.names == ("cam_0", "cam_1")
    for a, b in zip(rig, cams):
        np.testing.assert_allclose(a.matrix, b.matrix, rtol=0, atol=0)
        np.testing.assert_allclose(a.translation, b.translation, rtol=0, atol=0)


class _Unwritable:
    def __array__(self, *args, **kwargs):
        raise OSError("No space left on device")


def test_a_failed_write_leaves_no_file(tmp_path):
    write_poses(tmp_path / "poses.npz", {"a": np.eye(4)[None]})
    vis = dict.fromkeys(VISIBILITY, np.zeros((1, 1, 1), bool)) | {"visible": _Unwritable()}
    with pytest.raises(OSError, match="No space left"):
        write_projections(tmp_path / "projections.npz", labels=["a"], cameras=["c"], time=[0.0],
                          visibility=vis)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.npz"]
