"""Tests for kinematics.angles: 12 sequences x 2 conventions against hand values and scipy."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kinematics import angles
from kinematics.validation import MarkerlabError

COMBOS = list(itertools.product(angles.SEQUENCES, angles.CONVENTIONS))


def scipy_seq(sequence, convention):
    # scipy: lower case = extrinsic = our "space", upper case = intrinsic = our "body".
    return sequence.lower() if convention == "space" else sequence


def is_euler(sequence):
    return sequence[0] == sequence[2]


def random_angles(rng, n, sequence, margin=0.05):
    """Angles away from gimbal lock (middle angle at least `margin` rad from it)."""
    a = rng.uniform(-np.pi, np.pi, size=(n, 3))
    if is_euler(sequence):
        a[:, 1] = rng.uniform(margin, np.pi - margin, n)
    else:
        a[:, 1] = rng.uniform(-np.pi / 2 + margin, np.pi / 2 - margin, n)
    return a


def craig_space_xyz(g, b, a):
    """The seed's Space X-Y-Z matrix written out (angles g about X, b about Y, a about Z)."""
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    return np.array([[ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg],
                     [sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg],
                     [-sb, cb * sg, cb * cg]])


# --- hand values -------------------------------------------------------------------------------

def test_elementary_rotations_hand_values():
    np.testing.assert_allclose(angles.simple_rotation("X", 90, degrees=True),
                               [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(angles.simple_rotation("Y", 90, degrees=True),
                               [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(angles.simple_rotation("Z", np.pi / 2),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_space_xyz_worked_case():
    g, b, a = np.deg2rad([30.0, -20.0, 50.0])
    R = angles.rotation_matrix([g, b, a], sequence="XYZ", convention="space")
    np.testing.assert_allclose(R, craig_space_xyz(g, b, a), atol=1e-15)
    # The seed's atan2 extraction, written out.
    cb = np.hypot(R[0, 0], R[1, 0])
    seed = [np.arctan2(R[2, 1] / cb, R[2, 2] / cb), np.arctan2(-R[2, 0], cb),
            np.arctan2(R[1, 0] / cb, R[0, 0] / cb)]
    got = angles.angles_from_matrix(R, sequence="XYZ", convention="space")
    np.testing.assert_allclose(got, seed, atol=1e-15)
    np.testing.assert_allclose(got, [g, b, a], atol=1e-15)


def test_space_xyz_gimbal_lock_hand_value():
    # Space XYZ (90, 90, 0) deg = R_Y(90) R_X(90), computed by hand:
    R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(
        angles.rotation_matrix([90, 90, 0], sequence="XYZ", convention="space", degrees=True),
        R, atol=1e-15)
    # Lock: third angle 0, first = atan2(r12, r22) = atan2(1, 0) = 90 deg.
    with pytest.warns(RuntimeWarning, match=r"Gimbal lock \(space XYZ.*in 1 of 1 frames"):
        got = angles.angles_from_matrix(R, sequence="XYZ", convention="space", degrees=True)
    np.testing.assert_allclose(got, [90.0, 90.0, 0.0], atol=1e-12)


def test_body_zxy_hand_value():
    # Body Z-X-Y (flexion 90 about Z, then 0, 0): the X axis goes to +Y.
    R = angles.rotation_matrix([np.pi / 2, 0, 0], sequence="ZXY", convention="body")
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-15)
    # Body X then Y: R_X(90) R_Y(90); the Y rotation is about the moved Y axis (= lab Z).
    R = angles.rotation_matrix([90, 90, 0], sequence="XYZ", convention="body", degrees=True)
    np.testing.assert_allclose(R, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)


# --- scipy as independent reference -------------------------------------------------------------

@pytest.mark.parametrize("sequence, convention", COMBOS)
def test_rotation_matrix_matches_scipy(sequence, convention):
    rng = np.random.default_rng(abs(hash((sequence, convention))) % 2**32)
    a = rng.uniform(-np.pi, np.pi, size=(200, 3))
    R = angles.rotation_matrix(a, sequence=sequence, convention=convention)
    ref = Rotation.from_euler(scipy_seq(sequence, convention), a).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-14)  # rounding only


@pytest.mark.parametrize("sequence, convention", COMBOS)
def test_angles_from_matrix_matches_scipy(sequence, convention):
    rng = np.random.default_rng(1)
    R = Rotation.random(500, rng=rng)
    got = angles.angles_from_matrix(R.as_matrix(), sequence=sequence, convention=convention)
    ref = R.as_euler(scipy_seq(sequence, convention))
    # Same ranges as scipy; scipy's own extraction carries about 1e-13 rad of round-off.
    np.testing.assert_allclose(got, ref, atol=1e-10)


@pytest.mark.parametrize("sequence", angles.SEQUENCES)
def test_space_equals_body_reversed(sequence):
    rng = np.random.default_rng(2)
    a = rng.uniform(-np.pi, np.pi, size=(50, 3))
    R_space = angles.rotation_matrix(a, sequence=sequence, convention="space")
    R_body = angles.rotation_matrix(a[:, ::-1], sequence=sequence[::-1], convention="body")
    np.testing.assert_allclose(R_space, R_body, atol=1e-15)


def test_degrees_flag():
    a = np.array([[10.0, -35.0, 120.0]])
    R = angles.rotation_matrix(a, sequence="YZX", convention="body", degrees=True)
    np.testing.assert_allclose(
        R, angles.rotation_matrix(np.deg2rad(a), sequence="YZX", convention="body"), atol=1e-15)
    np.testing.assert_allclose(
        angles.angles_from_matrix(R, sequence="YZX", convention="body", degrees=True), a,
        atol=1e-12)


# --- properties --------------------------------------------------------------------------------

angle_triples = st.tuples(st.floats(-np.pi, np.pi), st.floats(0.0, 1.0), st.floats(-np.pi, np.pi))


@pytest.mark.parametrize("sequence, convention", COMBOS)
@settings(max_examples=25, deadline=None)
@given(triple=angle_triples)
def test_round_trip_away_from_gimbal_lock(sequence, convention, triple):
    a, u, c = triple
    # Middle angle at least 1e-3 rad from gimbal lock, anywhere else in its range.
    lo, hi = (1e-3, np.pi - 1e-3) if is_euler(sequence) else (-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)
    b = lo + u * (hi - lo)
    x = np.array([a, b, c])
    R = angles.rotation_matrix(x, sequence=sequence, convention=convention)
    back = angles.angles_from_matrix(R, sequence=sequence, convention=convention)
    # Angles equal modulo 2 pi (pi and -pi are the same angle); the error grows as
    # eps / (distance to lock) for the outer angles: 1e-12 at 1e-3 rad.
    d = (back - x + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(d, 0.0, atol=1e-11)
    np.testing.assert_allclose(angles.rotation_matrix(back, sequence=sequence,
                                                      convention=convention), R, atol=1e-14)


@pytest.mark.parametrize("sequence, convention", COMBOS)
def test_gimbal_lock_rebuilds_matrix(sequence, convention):
    rng = np.random.default_rng(3)
    a = rng.uniform(-np.pi, np.pi, size=(7, 3))
    if is_euler(sequence):
        a[:, 1] = [0.0, np.pi, 0.0, np.pi, 0.0, 0.3, 2.0]
    else:
        a[:, 1] = [np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, 0.3, -1.0]
    R = angles.rotation_matrix(a, sequence=sequence, convention=convention)
    with pytest.warns(RuntimeWarning, match="in 5 of 7 frames") as rec:
        back = angles.angles_from_matrix(R, sequence=sequence, convention=convention)
    assert len(rec) == 1
    assert np.isfinite(back).all()
    np.testing.assert_array_equal(back[:5, 2], 0.0)          # third angle set to 0
    rebuilt = angles.rotation_matrix(back, sequence=sequence, convention=convention)
    np.testing.assert_allclose(rebuilt, R, atol=1e-12)
    np.testing.assert_allclose(back[5:], a[5:], atol=1e-12)  # the others untouched


# --- missing data, unwrap ------------------------------------------------------------------------

def test_nan_propagation():
    a = np.array([[0.1, 0.2, 0.3], [np.nan, 0.2, 0.3]])
    R = angles.rotation_matrix(a, sequence="ZXY", convention="body")
    assert np.isfinite(R[0]).all() and np.isnan(R[1]).all()
    R[0, 1, 1] = np.nan
    assert np.isnan(angles.angles_from_matrix(R, sequence="ZXY", convention="body")).all()


def test_unwrap_removes_jumps_and_skips_gaps():
    n = 300
    flex = np.linspace(0, 4 * np.pi, n)                     # two full turns
    truth = np.stack([flex, 0.2 * np.sin(flex), np.linspace(-3, 3, n)], axis=-1)
    R = angles.rotation_matrix(truth, sequence="ZXY", convention="body")
    R[100:110] = np.nan                                     # a gap
    R[0] = np.nan                                           # a leading gap
    wrapped = angles.angles_from_matrix(R, sequence="ZXY", convention="body")
    assert np.nanmax(np.abs(np.diff(wrapped[:, 0]))) > np.pi   # jumps without unwrap
    got = angles.angles_from_matrix(R, sequence="ZXY", convention="body", unwrap=True)
    valid = ~np.isnan(R[:, 0, 0])
    assert np.isnan(got[~valid]).all()
    # Unwrapped to the truth up to one constant multiple of 2 pi per angle.
    offset = got[valid] - truth[valid]
    np.testing.assert_allclose(offset - offset[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(offset[0] / (2 * np.pi), np.round(offset[0] / (2 * np.pi)),
                               atol=1e-12)
    deg = angles.angles_from_matrix(R, sequence="ZXY", convention="body", unwrap=True,
                                    degrees=True)
    np.testing.assert_allclose(deg, np.rad2deg(got), atol=1e-10)
    # Extra batch axes after time unwrap independently.
    both = angles.angles_from_matrix(np.stack([R, R], axis=1), sequence="ZXY",
                                     convention="body", unwrap=True)
    np.testing.assert_allclose(both[:, 1], got, atol=0)


# --- bad input --------------------------------------------------------------------------------

def test_bad_sequence_and_convention():
    with pytest.raises(MarkerlabError, match="XYZ, XZY, YXZ, YZX, ZXY, ZYX.*XYX"):
        angles.rotation_matrix([0, 0, 0], sequence="XYY", convention="body")
    with pytest.raises(MarkerlabError, match="upper case.*not by the letter case"):
        angles.angles_from_matrix(np.eye(3), sequence="xyz", convention="space")
    with pytest.raises(MarkerlabError, match="'space', 'body'"):
        angles.rotation_matrix([0, 0, 0], sequence="XYZ", convention="intrinsic")
    with pytest.raises(TypeError):
        angles.rotation_matrix([0, 0, 0], sequence="XYZ")       # convention is required
    with pytest.raises(MarkerlabError, match=r"`angles` to have shape \(\.\.\., 3\)"):
        angles.rotation_matrix([0, 0], sequence="XYZ", convention="body")


# --- simple_rotation, direction_cosines ---------------------------------------------------------

def test_simple_rotation_vector_axis_matches_scipy():
    rng = np.random.default_rng(4)
    axis = rng.normal(size=(20, 3))
    theta = rng.uniform(-np.pi, np.pi, 20)
    ref = Rotation.from_rotvec(axis / np.linalg.norm(axis, axis=1, keepdims=True)
                               * theta[:, None]).as_matrix()
    np.testing.assert_allclose(angles.simple_rotation(axis, theta), ref, atol=1e-14)
    np.testing.assert_allclose(angles.simple_rotation([0, 0, 2.0], 30, degrees=True),
                               angles.simple_rotation("Z", np.deg2rad(30)), atol=1e-15)
    with pytest.raises(MarkerlabError, match="'X', 'Y', 'Z'"):
        angles.simple_rotation("W", 1.0)
    with pytest.raises(MarkerlabError, match="zero length"):
        angles.simple_rotation([0, 0, 0], 1.0)


def test_direction_cosines():
    np.testing.assert_allclose(angles.direction_cosines([3.0, 4.0, 0.0]), [0.6, 0.8, 0.0])
    out = angles.direction_cosines([[0, 0, 0], [1, 1, 1], [np.nan, 0, 1]])
    assert np.isnan(out[0]).all() and np.isnan(out[2]).all()
    np.testing.assert_allclose(out[1], 1 / np.sqrt(3))
