"""Tests for kinematics.transforms: rigid transform algebra, NaN handling, rigidity checks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kinematics import transforms
from kinematics.transforms import NotRigidError
from kinematics.validation import MarkerlabError, ShapeError

# 90 deg about lab Z, then translated by (1, 2, 3): hand-written.
RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
T_HAND = np.array([[0.0, -1.0, 0.0, 1.0],
                   [1.0, 0.0, 0.0, 2.0],
                   [0.0, 0.0, 1.0, 3.0],
                   [0.0, 0.0, 0.0, 1.0]])


def random_transforms(rng, n):
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.random(n, rng=rng).as_matrix()
    T[:, :3, 3] = rng.uniform(-2, 2, size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)
translations = st.lists(st.floats(-10, 10), min_size=3, max_size=3)


def transform_from(q, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return T


def test_from_rotation_translation_hand_value():
    np.testing.assert_array_equal(transforms.from_rotation_translation(RZ90, [1, 2, 3]), T_HAND)
    np.testing.assert_array_equal(transforms.from_rotation_translation(RZ90)[:3, 3], 0.0)


def test_invert_hand_value():
    # Inverse of "rotate 90 deg about Z, move by (1, 2, 3)": R^T and -R^T t = (-2, 1, -3).
    expected = np.array([[0.0, 1.0, 0.0, -2.0],
                         [-1.0, 0.0, 0.0, 1.0],
                         [0.0, 0.0, 1.0, -3.0],
                         [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(transforms.invert(T_HAND), expected)


def test_apply_hand_value():
    # p_B = (1, 0, 0) -> rotated to (0, 1, 0), then + (1, 2, 3).
    np.testing.assert_array_equal(transforms.apply(T_HAND, [1.0, 0.0, 0.0]), [1.0, 3.0, 3.0])


def test_apply_matches_scipy_and_broadcasts():
    rng = np.random.default_rng(0)
    T = random_transforms(rng, 5)
    p = rng.normal(size=(5, 7, 3))
    got = transforms.apply(T[:, None], p)
    assert got.shape == (5, 7, 3)
    for n in range(5):
        ref = Rotation.from_matrix(T[n, :3, :3]).apply(p[n]) + T[n, :3, 3]
        np.testing.assert_allclose(got[n], ref, atol=1e-14)  # rounding only
    # One transform, many points.
    assert transforms.apply(T[0], p).shape == (5, 7, 3)


def test_apply_bad_broadcast_explains_fix():
    rng = np.random.default_rng(1)
    with pytest.raises(MarkerlabError, match=r"T\[:, None\]"):
        transforms.apply(random_transforms(rng, 5), rng.normal(size=(5, 7, 3)))


@settings(max_examples=50, deadline=None)
@given(quaternions, translations)
def test_inverse_property(q, t):
    T = transform_from(q, t)
    np.testing.assert_allclose(T @ transforms.invert(T), np.eye(4), atol=1e-12)  # |t| <= 17 m
    np.testing.assert_allclose(transforms.invert(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(transforms.invert(transforms.invert(T)), T, atol=1e-12)
    np.testing.assert_allclose(transforms.invert(T), np.linalg.inv(T), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(quaternions, translations, quaternions, translations)
def test_relative_and_compose_property(qa, ta, qb, tb):
    T_lab_a, T_lab_b = transform_from(qa, ta), transform_from(qb, tb)
    T_a_b = transforms.relative(T_lab_a, T_lab_b)
    np.testing.assert_allclose(T_a_b, np.linalg.inv(T_lab_a) @ T_lab_b, atol=1e-12)
    # Inner letters cancel: T_lab_a @ T_a_b = T_lab_b.
    np.testing.assert_allclose(transforms.compose(T_lab_a, T_a_b), T_lab_b, atol=1e-12)


def test_compose_chains_left_to_right():
    rng = np.random.default_rng(2)
    A, B, C = random_transforms(rng, 3)
    np.testing.assert_allclose(transforms.compose(A, B, C), A @ B @ C, atol=1e-14)
    np.testing.assert_array_equal(transforms.compose(A), A)
    with pytest.raises(MarkerlabError, match="at least one"):
        transforms.compose()


def test_nan_frames_are_nan_in_all_upper_entries():
    rng = np.random.default_rng(3)
    T = random_transforms(rng, 4)
    T[1, 0, 3] = np.nan            # one missing entry
    T[2, :3, :] = np.nan           # a fully missing frame
    for out in (transforms.invert(T), transforms.relative(T, T[::-1]),
                transforms.compose(T, T), transforms.from_rotation_translation(
                    T[:, :3, :3], T[:, :3, 3])):
        for n in (1, 2):
            assert np.isnan(out[n, :3, :]).all()
            np.testing.assert_array_equal(out[n, 3], [0, 0, 0, 1])
        assert np.isfinite(out[0]).all()
    assert np.isnan(transforms.apply(T, np.zeros(3))[1]).all()
    assert np.isfinite(transforms.apply(T, np.zeros(3))[0]).all()


def test_shape_errors():
    with pytest.raises(ShapeError, match=r"Expected `T` to have shape \(\.\.\., 4, 4\), got \(3, 4\)"):
        transforms.invert(np.zeros((3, 4)))
    with pytest.raises(ShapeError, match="`p`"):
        transforms.apply(np.eye(4), np.zeros(2))


def test_check_transform_accepts_rigid_and_missing():
    rng = np.random.default_rng(4)
    T = random_transforms(rng, 10)
    T[3] = np.nan
    T[4, :3] = np.nan
    out = transforms.check_transform(T, "T_lab_thigh")
    np.testing.assert_array_equal(out, T)
    transforms.check_transform(np.full((2, 4, 4), np.nan))


def test_check_transform_averaged_transform_names_the_cause():
    rng = np.random.default_rng(5)
    T = random_transforms(rng, 10)
    averaged = (T[:-1] + T[1:]) / 2          # what a low-pass filter on T does
    with pytest.raises(NotRigidError, match="filter the marker positions instead") as info:
        transforms.check_transform(averaged, "T_lab_shank")
    assert "T_lab_shank" in str(info.value) and "9 of 9 frames" in str(info.value)


def test_check_transform_reflection():
    T = np.eye(4)
    T[0, 0] = -1.0
    with pytest.raises(NotRigidError, match="reflection.*left-handed"):
        transforms.check_transform(T)


def test_check_transform_bad_bottom_row_and_scale():
    T = T_HAND.copy()
    T[3, 0] = 0.5
    with pytest.raises(NotRigidError, match=r"bottom row is not \[0, 0, 0, 1\]"):
        transforms.check_transform(T)
    S = T_HAND.copy()
    S[:3, :3] *= 1000.0                       # mm vs m
    with pytest.raises(NotRigidError, match="scaled by about 1000"):
        transforms.check_transform(S)
    # Within the tolerance: float32 round-off passes.
    transforms.check_transform(T_HAND.astype(np.float32))
    with pytest.raises(NotRigidError, match=r"first at index \(2,\)"):
        transforms.check_transform(np.stack([T_HAND, T_HAND, S]))
