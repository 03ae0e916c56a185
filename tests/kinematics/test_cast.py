"""Tests for kinematics.cast: static offsets (rotation mean) and skeletal frames from clusters."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinematics import cast, frames, transforms
from kinematics.transforms import NotRigidError
from kinematics.validation import MarkerlabError

# A 4-marker plate in its segment frame, metres.
CLUSTER = np.array([[0.06, 0.00, 0.00],
                    [0.00, 0.05, 0.01],
                    [-0.05, -0.01, 0.00],
                    [0.01, -0.04, 0.03]])


def rigid(rng, n, scale=1.0):
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.random(n, rng=rng).as_matrix()
    T[:, :3, 3] = rng.uniform(-scale, scale, size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


def perturb(rng, T, deg, metres):
    """Right-multiply T by small random rigid motions (rotation sd `deg`, translation sd)."""
    n = T.shape[0]
    D = np.zeros((n, 4, 4))
    D[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=np.deg2rad(deg), size=(n, 3))).as_matrix()
    D[:, :3, 3] = rng.normal(scale=metres, size=(n, 3))
    D[:, 3, 3] = 1.0
    return T @ D


def test_static_offset_exact():
    rng = np.random.default_rng(0)
    T_seg_skel = rigid(rng, 1, 0.2)[0]
    T_lab_seg = rigid(rng, 50)
    T = cast.static_offset(T_lab_seg, T_lab_seg @ T_seg_skel)
    np.testing.assert_allclose(T, T_seg_skel, atol=1e-12)   # rounding only
    transforms.check_transform(T)


def test_static_offset_rotation_mean_matches_scipy_and_is_rigid():
    # scipy's Rotation.mean is the chordal L2 mean (quaternion eigen-mean): an independent
    # reference for the SVD projection used here.
    rng = np.random.default_rng(1)
    T_seg_skel = rigid(rng, 1, 0.2)[0]
    T_lab_seg = rigid(rng, 200)
    T_lab_skel = perturb(rng, T_lab_seg @ T_seg_skel, deg=0.3, metres=0.5e-3)
    T = cast.static_offset(T_lab_seg, T_lab_skel)
    rel = np.linalg.inv(T_lab_seg) @ T_lab_skel
    ref = Rotation.from_matrix(rel[:, :3, :3]).mean().as_matrix()
    np.testing.assert_allclose(T[:3, :3], ref, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], rel[:, :3, 3].mean(0), atol=1e-15)
    transforms.check_transform(T, atol=1e-12)
    # And close to the truth: 0.3 deg / sqrt(200) noise per axis.
    err = Rotation.from_matrix(T_seg_skel[:3, :3].T @ T[:3, :3]).magnitude()
    assert np.rad2deg(err) < 0.1


def test_static_offset_ignores_missing_frames():
    rng = np.random.default_rng(2)
    T_seg_skel = rigid(rng, 1, 0.2)[0]
    T_lab_seg = rigid(rng, 40)
    T_lab_skel = perturb(rng, T_lab_seg @ T_seg_skel, deg=0.2, metres=0.3e-3)
    expected = cast.static_offset(T_lab_seg[10:], T_lab_skel[10:])
    T_lab_seg[:5] = np.nan
    T_lab_skel[5:10, :3] = np.nan
    np.testing.assert_allclose(cast.static_offset(T_lab_seg, T_lab_skel), expected, atol=1e-14)


def test_static_offset_errors():
    rng = np.random.default_rng(3)
    T = rigid(rng, 5)
    missing = np.full((5, 4, 4), np.nan)
    with pytest.raises(MarkerlabError, match="None of the 5 static frames"):
        cast.static_offset(T, missing)
    with pytest.raises(MarkerlabError, match="5 frames and `T_lab_skel_static` 4"):
        cast.static_offset(T, T[:4])
    filtered = (T[:-1] + T[1:]) / 2
    with pytest.raises(NotRigidError, match="filter the marker positions"):
        cast.static_offset(filtered, T[:4])


def test_static_offset_warns_when_the_subject_moved():
    rng = np.random.default_rng(4)
    T_seg_skel = rigid(rng, 1, 0.2)[0]
    T_lab_seg = rigid(rng, 20)
    T_lab_skel = T_lab_seg @ T_seg_skel
    slid = T_seg_skel.copy()
    slid[:3, 3] += [0.0, 0.02, 0.0]                 # the cluster slid 2 cm half-way through
    moved = T_lab_skel.copy()
    moved[10:] = T_lab_seg[10:] @ slid
    # Half the frames 1 cm either side of the mean offset, no rotation.
    with pytest.warns(RuntimeWarning, match=r"by up to 0\.00 deg and 10\.0 mm") as rec:
        cast.static_offset(T_lab_seg, moved)
    assert len(rec) == 1
    with pytest.warns(RuntimeWarning, match="subject moved"):
        T_rot = T_lab_skel.copy()
        T_rot[:10, :3, :3] = T_rot[:10, :3, :3] @ Rotation.from_euler(
            "x", 5, degrees=True).as_matrix()
        cast.static_offset(T_lab_seg, T_rot)


def test_skeletal_from_segment_cast_pipeline():
    # Static trial: cluster and three landmarks seen; movement: only the cluster.
    # The skeletal frames rebuilt through the static offset equal those built directly.
    rng = np.random.default_rng(5)
    landmarks_seg = np.array([[0.03, 0.15, -0.05], [0.0, 0.2, 0.0], [0.01, -0.2, 0.02]])
    n_static, n_move = 30, 200
    T_static = rigid(rng, 1)[0] @ perturb(rng, np.broadcast_to(np.eye(4), (n_static, 4, 4)),
                                          0.1, 1e-4)
    noise = 0.2e-3
    obs_cluster = transforms.apply(T_static[:, None], CLUSTER) + rng.normal(
        scale=noise, size=(n_static, 4, 3))
    obs_land = transforms.apply(T_static[:, None], landmarks_seg)
    T_lab_seg = frames.fit_pose(CLUSTER, obs_cluster)
    T_lab_skel = frames.skeletal_frame(*np.moveaxis(obs_land, 1, 0))
    T_seg_skel = cast.static_offset(T_lab_seg, T_lab_skel)

    T_move = rigid(rng, n_move)
    T_move[7] = np.nan                                # cluster lost in one frame
    T_lab_seg_move = frames.fit_pose(CLUSTER, transforms.apply(T_move[:, None], CLUSTER))
    got = cast.skeletal_from_segment(T_lab_seg_move, T_seg_skel)
    truth = frames.skeletal_frame(*np.moveaxis(transforms.apply(T_move[:, None],
                                                                landmarks_seg), 1, 0))
    assert np.isnan(got[7, :3]).all()
    np.testing.assert_array_equal(got[7, 3], [0, 0, 0, 1])
    ok = np.arange(n_move) != 7
    # 0.2 mm marker noise over 30 static frames on a 6 cm cluster: < 0.05 deg, < 0.5 mm at 20 cm.
    ang = Rotation.from_matrix(np.swapaxes(got[ok, :3, :3], 1, 2) @ truth[ok, :3, :3]).magnitude()
    assert np.rad2deg(ang).max() < 0.05
    assert np.abs(got[ok, :3, 3] - truth[ok, :3, 3]).max() < 0.5e-3
    # Broadcasting one offset per frame gives the same.
    np.testing.assert_allclose(
        cast.skeletal_from_segment(T_lab_seg_move, np.broadcast_to(T_seg_skel, (n_move, 4, 4))),
        got, atol=0)
