"""Reproduce Vicon Plug-in Gait's stored hip, knee and ankle angles from its stored segment frames.

Every trial of ../shared/data/plugingait_cadop and plugingait_btk stores, besides markers, each
Plug-in Gait segment frame as four virtual points <SEG>O/A/L/P (origin and points on +X, +Y, +Z)
and Vicon's joint angles (POINT:ANGLES, degrees, float32). We build ``T_lab_seg`` from the points,
compute ``joints.joint_angles`` and map our sequence/convention/signs onto Plug-in Gait's as
docs/conventions.md ("Mapping to Vicon Plug-in Gait") states:

==========  ========  ==========  ===================================  =========================
joint       side      sequence    Vicon angle (X, Y, Z output)         from our raw (a1, a2, a3)
==========  ========  ==========  ===================================  =========================
hip, knee   both      body Y-X-Z  flexion, adduction, rotation         (s1 a1, s2 a2, s3 a3)
ankle       both      body Y-X-Z  dorsiflexion, inversion, rotation    (-a1 - 90, s3 a3, s2 a2)
==========  ========  ==========  ===================================  =========================

signs (s1, s2, s3): hip L (-,-,-), hip R (-,+,+), knee L (+,-,-), knee R (+,+,+),
ankle L (-,-,-), ankle R (-,+,+).

The same mapping written as a markerlab model file (segments from the O/A/L points, joints with
signs and offsets) goes through kinematics.model and must agree as well.
"""

import numpy as np
import pytest

from capture.trajectories import MarkerTrajectories
from kinematics import joints
from kinematics.model import load_model
from tests.data import SHARED_DATA, shared_data

# Vicon stores angles and points as float32: the angles carry ~1e-5 deg of rounding and the
# frame points ~1e-5 mm on ~100 mm axes (~1e-5 deg); 1e-3 deg is the requested bound.
ATOL_DEG = 1e-3

# (sequence, convention, signs, order of our raw angles in Vicon's X/Y/Z output, offsets deg)
PIG_MAPPING = {
    ("L", "Hip"): ("YXZ", "body", (-1, -1, -1), (0, 1, 2), (0, 0, 0)),
    ("R", "Hip"): ("YXZ", "body", (-1, 1, 1), (0, 1, 2), (0, 0, 0)),
    ("L", "Knee"): ("YXZ", "body", (1, -1, -1), (0, 1, 2), (0, 0, 0)),
    ("R", "Knee"): ("YXZ", "body", (1, 1, 1), (0, 1, 2), (0, 0, 0)),
    ("L", "Ankle"): ("YXZ", "body", (-1, -1, -1), (0, 2, 1), (-90, 0, 0)),
    ("R", "Ankle"): ("YXZ", "body", (-1, 1, 1), (0, 2, 1), (-90, 0, 0)),
}
SEGMENTS = {"Hip": ("PEL", "{s}FE"), "Knee": ("{s}FE", "{s}TI"), "Ankle": ("{s}TI", "{s}FO")}


def _trials():
    out = []
    for folder in ("plugingait_cadop", "plugingait_btk"):
        root = SHARED_DATA / folder
        names = sorted(p.name for p in root.glob("*.c3d")) if root.is_dir() else ["(missing)"]
        out += [pytest.param(folder, n, id=f"{folder}/{n}") for n in names]
    return out


def pig_frame(points, seg: str) -> np.ndarray:
    """``T_lab_seg`` (n, 4, 4) from Plug-in Gait's O/A/L/P points, NaN where any is missing.

    Axes are the normalised A-O, L-O, P-O, re-orthonormalised by the polar decomposition
    (nearest rotation, SVD) because float32 storage leaves them orthogonal to ~1e-7 only.
    """
    O, A, L, P = (np.asarray(points[seg + k]) for k in "OALP")
    M = np.stack([A - O, L - O, P - O], axis=-1)
    M = M / np.linalg.norm(M, axis=-2, keepdims=True)
    ok = np.isfinite(M).all(axis=(-2, -1))
    R = np.full_like(M, np.nan)
    U, _, Vt = np.linalg.svd(M[ok])
    R[ok] = U @ Vt
    T = np.zeros(O.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = O
    T[~ok, :3, :] = np.nan
    T[..., 3, 3] = 1.0
    return T


def to_vicon(raw_deg: np.ndarray, side: str, joint: str) -> np.ndarray:
    _, _, signs, order, offsets = PIG_MAPPING[(side, joint)]
    signed = raw_deg * np.asarray(signs)
    return signed[:, list(order)] + np.asarray(offsets)


def _wrapped(d):
    return (d + 180.0) % 360.0 - 180.0   # a 360 deg difference is the same angle


def _stored(traj, name):
    for label in (name, name + "V"):     # Nexus 1.x files may label them LKneeAnglesV
        if label in traj.quantities:
            q = traj.quantities[label]
            assert q.kind == "ANGLES" and q.unit == "deg"
            return np.asarray(q.values)
    raise AssertionError(f"{name} not stored")


@pytest.fixture(scope="module")
def pig_model(tmp_path_factory):
    """The Plug-in Gait angle conventions written as a markerlab model file."""
    lines = ['[model]', 'name = "plugingait_frames"']
    segs = ["PEL"] + [f"{s}{k}" for s in "LR" for k in ("FE", "TI", "FO")]
    for seg in segs:
        lines += [f"[segments.{seg}]", 'method = "isb"', f'origin = "{seg}O"',
                  f'axis = {{ x = ["{seg}O", "{seg}A"] }}', f'plane = {{ y = ["{seg}O", "{seg}L"] }}']
    for (side, joint), (seq, conv, signs, order, offsets) in PIG_MAPPING.items():
        names = ["dorsiflexion", "inversion", "internal_rotation"] if joint == "Ankle" else \
            ["flexion", "adduction", "internal_rotation"]
        names_seq = [names[order.index(k)] for k in range(3)]     # our raw order
        offs_seq = [offsets[order.index(k)] for k in range(3)]
        prox, dist = (s.format(s=side) for s in SEGMENTS[joint])
        lines += [f"[joints.{side}{joint}]", f'proximal = "{prox}"', f'distal = "{dist}"',
                  f'sequence = "{seq}"', f'convention = "{conv}"',
                  "angles = [" + ", ".join(f'"{n}"' for n in names_seq) + "]",
                  f"signs = {list(signs)}", f"offsets = {offs_seq}"]
    path = tmp_path_factory.mktemp("pig") / "plugingait_frames.toml"
    path.write_text("\n".join(lines) + "\n")
    return load_model(path)


@pytest.mark.parametrize("folder, name", _trials())
def test_plugingait_angles_reproduced(folder, name, pig_model):
    path = shared_data(folder) / name
    traj = MarkerTrajectories.from_c3d(path)
    points = traj.as_dict()
    poses_model = pig_model.skeletal_poses(points)
    angles_model = pig_model.joint_angles(poses_model, degrees=True)
    report = []
    for (side, joint), (seq, conv, _, order, _) in PIG_MAPPING.items():
        prox, dist = (s.format(s=side) for s in SEGMENTS[joint])
        raw = joints.joint_angles(pig_frame(points, prox), pig_frame(points, dist),
                                  sequence=seq, convention=conv, degrees=True)
        ours = to_vicon(raw, side, joint)
        ref = _stored(traj, f"{side}{joint}Angles")
        missing = ~np.isfinite(ours).all(axis=1)
        np.testing.assert_array_equal(missing, ~np.isfinite(ref).all(axis=1))  # NaN in both
        assert (~missing).sum() > 0
        err = np.abs(_wrapped(ours[~missing] - ref[~missing]))
        assert err.max() < ATOL_DEG, f"{side}{joint}: max error {err.max():.2e} deg"
        # The model-file route: the same angles to rounding (Gram-Schmidt vs polar axes).
        via_model = angles_model[f"{side}{joint}"][:, list(order)]
        np.testing.assert_allclose(_wrapped(via_model[~missing] - ours[~missing]), 0, atol=1e-4)
        report.append(f"{side}{joint} max {err.max():.1e} deg, {missing.sum()} missing frames")
    print(f"{folder}/{name}: " + "; ".join(report))


def test_hole_trial_has_missing_frames_in_both():
    """PiG_Calibration-FlatFoot-Hole lacks RASI for 9 frames: frames and angles are NaN there."""
    traj = MarkerTrajectories.from_c3d(shared_data("plugingait_btk") / "PiG_Calibration-FlatFoot-Hole.c3d")
    T = pig_frame(traj.as_dict(), "PEL")
    missing = np.isnan(T[:, 0, 0])
    assert missing.sum() == 9
    assert np.isnan(_stored(traj, "RHipAngles")[missing]).all()
    assert np.isfinite(_stored(traj, "RHipAngles")[~missing]).all()
