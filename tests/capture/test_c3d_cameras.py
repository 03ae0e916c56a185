"""The C3D fourth word as another reader decodes it: the camera byte holds the cameras that saw
each sample (bit k = rig camera k, C3D user guide "3D point data"), the residual byte is the
residual; and the axes a C3D file is written in (lab or OpenSim's), with the POINT:X_SCREEN /
Y_SCREEN parameters that say so.

The independent reader is the pure-python ``c3d`` package (test extra), which decodes the fourth
word as the C3D guide does; ezc3d 1.7 swaps the two bytes of float files (pyomeca/ezc3d#386).
"""

import warnings
from dataclasses import replace

import ezc3d
import numpy as np
import pytest

from capture.trajectories import AXES, MarkerTrajectories
from kinematics.validation import MarkerlabError

c3d = pytest.importorskip("c3d", reason="the c3d package (test extra) is not installed")


def _decoded(path):
    """The c3d package's reading of `path`: (n_frames, n_points, 5) x, y, z (mm), residual (mm,
    -1 = invalid), camera mask; and the POINT group's X_SCREEN / Y_SCREEN strings."""
    with open(path, "rb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        reader = c3d.Reader(handle)
        frames = np.stack([p.copy() for _, p, _ in reader.read_frames()]).astype(np.float64)
        point = reader.get("POINT")
        screen = tuple(point.get(k).string_value.strip() for k in ("X_SCREEN", "Y_SCREEN"))
    return frames, screen


def _trajectories(seed=0, n_frames=40, n_markers=6):
    """Trajectories seen by a known subset of a 5-camera rig per sample: masks (bit k = camera
    k), counts from the masks, residuals 0.05-2 mm, 10 % missing, a few filled samples."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-2.0, 2.0, (n_frames, n_markers, 3))
    missing = rng.random((n_frames, n_markers)) < 0.1
    positions[missing] = np.nan
    masks = rng.integers(0, 32, (n_frames, n_markers))  # any subset of 5 cameras
    masks[(masks & (masks - 1)) == 0] |= 0b10001  # at least two cameras (cam 0 and cam 4 added)
    masks[missing] = 0
    counts = sum((masks >> k) & 1 for k in range(5))
    filled = ~missing & (rng.random((n_frames, n_markers)) < 0.05)
    masks[filled], counts[filled] = 0, 0  # a filled sample is seen by no camera
    residuals = np.where(filled, 0.0, rng.uniform(5e-5, 2e-3, (n_frames, n_markers)))
    return MarkerTrajectories([f"M{i}" for i in range(n_markers)], 100.0, positions,
                              residuals=residuals, n_cameras=counts, camera_masks=masks, filled=filled)


def test_camera_byte_holds_the_cameras_that_saw_each_sample(tmp_path):
    traj = _trajectories()
    frames, _ = _decoded(traj.to_c3d(tmp_path / "m.c3d"))
    valid = ~traj.missing
    np.testing.assert_array_equal(frames[..., 3][~valid], -1.0)  # C3D's invalid flag
    np.testing.assert_array_equal(frames[..., 4][valid].astype(int), traj.camera_masks[valid])
    # and not the lowest n_cameras bits: camera 4 (bit 4) is in many masks
    assert np.any(frames[..., 4][valid].astype(int) & 0b10000)
    # every bit decodes to a rig camera that saw the sample, as many as n_cameras
    bits = frames[..., 4].astype(int)
    counted = sum((bits >> k) & 1 for k in range(7))
    np.testing.assert_array_equal(counted[valid], traj.n_cameras[valid])


def test_residual_byte_unchanged_by_the_camera_byte(tmp_path):
    traj = _trajectories(seed=1)
    with_cameras, _ = _decoded(traj.to_c3d(tmp_path / "with.c3d"))
    without, _ = _decoded(replace(traj, camera_masks=None).to_c3d(tmp_path / "without.c3d"))
    np.testing.assert_array_equal(with_cameras[..., 3], without[..., 3])
    measured = ~traj.missing & ~traj.filled
    # 0.01 mm steps (POINT:SCALE -0.01): half a step of rounding
    np.testing.assert_allclose(with_cameras[..., 3][measured], traj.residuals[measured] * 1e3,
                               atol=0.005 + 1e-6)
    np.testing.assert_array_equal(with_cameras[..., 3][traj.filled], 0.0)  # C3D: computed


def test_count_without_cameras_leaves_the_byte_empty(tmp_path):
    traj = replace(_trajectories(seed=2), camera_masks=None)  # how many, not which
    frames, _ = _decoded(traj.to_c3d(tmp_path / "counts.c3d"))
    np.testing.assert_array_equal(frames[..., 4][~traj.missing], 0)
    back = MarkerTrajectories.from_c3d(tmp_path / "counts.c3d")
    assert back.camera_masks is None and back.n_cameras is None


def test_markerlab_reads_back_the_cameras(tmp_path):
    traj = _trajectories(seed=3)
    back = MarkerTrajectories.from_c3d(traj.to_c3d(tmp_path / "m.c3d"))
    np.testing.assert_array_equal(back.camera_masks, traj.camera_masks)
    np.testing.assert_array_equal(back.n_cameras, traj.n_cameras)


def test_opensim_axes_in_c3d(tmp_path):
    traj = _trajectories(seed=4)
    lab, lab_screen = _decoded(traj.to_c3d(tmp_path / "lab.c3d"))
    osim, osim_screen = _decoded(traj.to_c3d(tmp_path / "osim.c3d", axes="opensim"))
    assert lab_screen == ("+X", "+Z") and osim_screen == ("+X", "+Y")
    valid = ~traj.missing
    # y_osim = z_lab (up), z_osim = -y_lab, x unchanged; float32 storage: 1e-4 mm at 2 m
    p = traj.positions[valid] * 1e3
    np.testing.assert_allclose(osim[..., :3][valid], np.column_stack([p[:, 0], p[:, 2], -p[:, 1]]),
                               atol=1e-3)
    np.testing.assert_array_equal(osim[..., 3:], lab[..., 3:])  # residuals and cameras kept
    back = MarkerTrajectories.from_c3d(tmp_path / "osim.c3d")
    np.testing.assert_allclose(back.positions, traj.transformed(AXES["opensim"]).positions, atol=1e-6)
    assert ezc3d.c3d(str(tmp_path / "osim.c3d"))["parameters"]["POINT"]["Y_SCREEN"]["value"] == ["+Y"]


def test_opensim_axes_refused_for_another_systems_file(tmp_path):
    traj = _trajectories(seed=5, n_frames=5)
    traj.to_c3d(tmp_path / "a.c3d")
    read = MarkerTrajectories.from_c3d(tmp_path / "a.c3d")  # carries its parameter groups
    with pytest.raises(MarkerlabError, match="c3d_extras=None"):
        read.to_c3d(tmp_path / "b.c3d", axes="opensim")
    replace(read, c3d_extras=None).to_c3d(tmp_path / "b.c3d", axes="opensim")
    with pytest.raises(MarkerlabError, match="Unknown axes 'yup'"):
        traj.to_c3d(tmp_path / "c.c3d", axes="yup")
