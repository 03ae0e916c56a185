"""Tests for kinematics.joints: joint angles and translations, the JCS equivalence, real data."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinematics import angles, joints, transforms
from kinematics.validation import MarkerlabError
from tests.data import shared_data


def rigid(rng, n):
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.random(n, rng=rng).as_matrix()
    T[:, :3, 3] = rng.uniform(-1, 1, size=(n, 3))
    T[:, 3, 3] = 1.0
    return T


def joint_poses(rng, n):
    """Proximal frames anywhere; distal frames at physiological-size angles from them."""
    T_lab_prox = rigid(rng, n)
    a = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 0.5, n),
                         rng.uniform(-0.8, 0.8, n)])
    T_prox_dist = transforms.from_rotation_translation(
        angles.rotation_matrix(a, sequence="ZXY", convention="body"),
        rng.normal(scale=0.02, size=(n, 3)) + [0, -0.4, 0])
    return T_lab_prox, T_lab_prox @ T_prox_dist, a


def test_hand_values():
    # Proximal = lab; distal flexed 30 deg about Z and 0.4 m below.
    T_dist = transforms.from_rotation_translation(angles.simple_rotation("Z", 30, degrees=True),
                                                  [0.0, -0.4, 0.0])
    got = joints.joint_angles(np.eye(4), T_dist, sequence="ZXY", convention="body", degrees=True)
    np.testing.assert_allclose(got, [30.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(joints.joint_translations(np.eye(4), T_dist), [0, -0.4, 0],
                               atol=1e-15)
    # Proximal turned 90 deg about Z at (1, 0, 0): its x axis is lab Y, so a distal origin
    # at lab (1, 2, 0) is 2 m along the proximal x axis.
    T_prox = transforms.from_rotation_translation(angles.simple_rotation("Z", np.pi / 2),
                                                  [1.0, 0.0, 0.0])
    T_dist = transforms.from_rotation_translation(np.eye(3), [1.0, 2.0, 0.0])
    np.testing.assert_allclose(joints.joint_translations(T_prox, T_dist), [2.0, 0.0, 0.0],
                               atol=1e-15)
    np.testing.assert_allclose(
        joints.joint_angles(T_prox, T_dist, sequence="ZXY", convention="body", degrees=True),
        [-90.0, 0.0, 0.0], atol=1e-12)


def test_recovers_the_relative_rotation_and_matches_scipy():
    rng = np.random.default_rng(0)
    T_lab_prox, T_lab_dist, a = joint_poses(rng, 300)
    got = joints.joint_angles(T_lab_prox, T_lab_dist, sequence="ZXY", convention="body")
    np.testing.assert_allclose(got, a, atol=1e-12)
    rel = Rotation.from_matrix(T_lab_prox[:, :3, :3]).inv() * Rotation.from_matrix(
        T_lab_dist[:, :3, :3])
    for seq, conv, sp in (("XYZ", "space", "xyz"), ("YXZ", "body", "YXZ"),
                          ("ZYZ", "body", "ZYZ")):
        np.testing.assert_allclose(
            joints.joint_angles(T_lab_prox, T_lab_dist, sequence=seq, convention=conv),
            rel.as_euler(sp), atol=1e-10)   # scipy's extraction round-off


def test_independent_of_the_lab_frame():
    rng = np.random.default_rng(1)
    T_lab_prox, T_lab_dist, _ = joint_poses(rng, 50)
    G = rigid(rng, 1)[0]                   # re-express everything in another lab frame
    for f in (lambda P, D: joints.joint_angles(P, D, sequence="ZXY", convention="body"),
              joints.joint_translations):
        np.testing.assert_allclose(f(G @ T_lab_prox, G @ T_lab_dist), f(T_lab_prox, T_lab_dist),
                                   atol=1e-12)


def test_body_zxy_equals_grood_suntay_jcs():
    # Grood & Suntay's JCS from vectors alone: e1 = proximal Z (flexion axis), e3 = distal Y
    # (long axis), e2 = e3 x e1 normalised (floating axis). Flexion: e2 from proximal X about
    # e1; adduction: asin(e3 . e1); rotation: distal X to e2 about e3.
    rng = np.random.default_rng(2)
    P, D, _ = joint_poses(rng, 200)
    xp, yp, e1 = P[:, :3, 0], P[:, :3, 1], P[:, :3, 2]
    xd, e3, zd = D[:, :3, 0], D[:, :3, 1], D[:, :3, 2]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True)

    def dot(u, v):
        return np.sum(u * v, axis=1)

    jcs = np.column_stack([np.arctan2(dot(e2, yp), dot(e2, xp)), np.arcsin(dot(e3, e1)),
                           np.arctan2(dot(e2, zd), dot(e2, xd))])
    got = joints.joint_angles(P, D, sequence="ZXY", convention="body")
    np.testing.assert_allclose(got, jcs, atol=1e-10)  # arcsin round-off near +-0.5 rad


def test_missing_frames():
    rng = np.random.default_rng(3)
    P, D, _ = joint_poses(rng, 5)
    P[1] = np.nan
    D[3, :3] = np.nan
    ang = joints.joint_angles(P, D, sequence="ZXY", convention="body")
    tr = joints.joint_translations(P, D)
    for out in (ang, tr):
        assert np.isnan(out[[1, 3]]).all() and np.isfinite(out[[0, 2, 4]]).all()


def test_unwrap_and_gimbal_warning_pass_through():
    n = 100
    flex = np.linspace(0, 3 * np.pi, n)
    R = angles.rotation_matrix(np.column_stack([flex, np.zeros(n), np.zeros(n)]),
                               sequence="ZXY", convention="body")
    D = transforms.from_rotation_translation(R)
    got = joints.joint_angles(np.eye(4), D, sequence="ZXY", convention="body", unwrap=True)
    np.testing.assert_allclose(got[:, 0], flex, atol=1e-12)
    locked = transforms.from_rotation_translation(angles.simple_rotation("X", np.pi / 2))
    with pytest.warns(RuntimeWarning, match="Gimbal lock") as rec:
        joints.joint_angles(np.eye(4), locked, sequence="ZXY", convention="body")
    assert rec[0].filename == __file__          # points at the caller


def test_bad_sequence():
    with pytest.raises(MarkerlabError, match="sequence must be one of"):
        joints.joint_angles(np.eye(4), np.eye(4), sequence="ZZY", convention="body")


def test_elbow_angles_match_kineticstoolkit_on_real_data():
    # Real wheelchair-racing capture; kineticstoolkit 0.17.0's right elbow angles (ISB
    # frames, body Z-X-Y of the forearm in the arm) are the independent reference.
    ezc3d = pytest.importorskip("ezc3d")
    folder = shared_data("kineticstoolkit_racing")
    c3d = ezc3d.c3d(str(folder / "kinematics_racing_full.c3d"))
    labels = c3d["parameters"]["POINT"]["LABELS"]["value"]
    pts = np.transpose(c3d["data"]["points"][:3], (2, 1, 0))   # (n_frames, n_markers, 3), m

    def m(name):
        return pts[:, labels.index(name)]

    def isb_frame(origin, y, yz):
        """ISB-style frame: y along `y`, x = y x yz, z = x x y (as kineticstoolkit)."""
        y = y / np.linalg.norm(y, axis=1, keepdims=True)
        x = np.cross(y, yz)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        return transforms.from_rotation_translation(
            np.stack([x, y, np.cross(x, y)], axis=-1), origin)

    mid_epi = (m("LateralEpicondyleR") + m("MedialEpicondyleR")) / 2
    T_lab_arm = isb_frame(m("AcromionR"), m("AcromionR") - mid_epi,
                          m("LateralEpicondyleR") - m("MedialEpicondyleR"))
    T_lab_forearm = isb_frame(m("UlnarStyloidR"), mid_epi - m("UlnarStyloidR"),
                              m("RadialStyloidR") - m("UlnarStyloidR"))
    got = joints.joint_angles(T_lab_arm, T_lab_forearm, sequence="ZXY", convention="body",
                              degrees=True)
    ref = np.loadtxt(folder / "ktk_racing_full_elbowR_ZXY_deg.csv", delimiter=",",
                     skiprows=1)[:, 1:]
    assert got.shape == ref.shape
    d = (got - ref + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(d, 0.0, atol=1e-9)   # same maths in float64: round-off only


def test_filtered_transforms_are_rejected():
    rng = np.random.default_rng(4)
    P, D, _ = joint_poses(rng, 20)
    smoothed = (D[:-1] + D[1:]) / 2                 # a moving average of transforms
    with pytest.raises(transforms.NotRigidError, match="`T_lab_dist`.*filter the marker"):
        joints.joint_angles(P[:-1], smoothed, sequence="ZXY", convention="body")
    with pytest.raises(transforms.NotRigidError, match="`T_lab_prox`"):
        joints.joint_translations(smoothed, P[:-1])
