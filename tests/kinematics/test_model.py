"""Model files: parsing and validation, the default lower-limb model, skeletal poses, CAST, angles."""

import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from kinematics import frames
from kinematics.model import (
    DEFAULT_MODEL,
    CalibratedModel,
    MissingMarkersError,
    ModelError,
    hip_joint_centre,
    isb_frame,
    load_model,
)
from tests.kinematics._lower_limb_subject import PD, PW, harrington_local, subject

# Exact synthetic data: poses agree to rounding error, angles to ~1e-12 deg.
POSE_ATOL = 1e-12
ANGLE_ATOL_DEG = 1e-9


@pytest.fixture(scope="module")
def model():
    return load_model()


def _write(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_default_model_names_follow_shared_labels(model):
    assert load_model(DEFAULT_MODEL) == model
    assert list(model.segments) == ["pelvis", "thigh_r", "thigh_l", "shank_r", "shank_l",
                                    "foot_r", "foot_l"]
    assert list(model.joints) == ["hip_r", "hip_l", "knee_r", "knee_l", "ankle_r", "ankle_l"]
    assert model.angle_columns[:3] == ["hip_r_flexion", "hip_r_adduction", "hip_r_internal_rotation"]
    assert model.angle_columns[12:15] == ["ankle_r_dorsiflexion", "ankle_r_inversion",
                                          "ankle_r_internal_rotation"]
    assert len(model.angle_columns) == 18
    assert set(model.landmarks) == {f"{s}{m}" for s in "LR" for m in
                                    ("ASI", "PSI", "LFE", "MFE", "LMA", "MMA", "HEE", "TOE", "MT1", "MT5")}
    assert model.cluster_markers == ("SAC1", "SAC2", "SAC3", "RTH1", "RTH2", "RTH3", "LTH1", "LTH2",
                                     "LTH3", "RSH1", "RSH2", "RSH3", "LSH1", "LSH2", "LSH3",
                                     "RHEE", "RTOE", "RMT5", "LHEE", "LTOE", "LMT5")
    assert model.joints["knee_l"].proximal == "thigh_l" and model.joints["knee_l"].distal == "shank_l"


def test_skeletal_poses_and_angles_recover_truth(model):
    rng = np.random.default_rng(0)
    markers, poses, angles = subject(40, rng)
    est = model.skeletal_poses(markers)
    assert list(est) == list(model.segments)
    for seg in poses:
        np.testing.assert_allclose(est[seg], poses[seg], atol=POSE_ATOL)
    got = model.joint_angles(est, degrees=True)
    for j in angles:
        np.testing.assert_allclose(got[j], angles[j], atol=ANGLE_ATOL_DEG)
    rad = model.joint_angles(est)
    np.testing.assert_allclose(rad["knee_l"], np.deg2rad(angles["knee_l"]), atol=1e-11)
    table = model.angle_table(est)
    assert list(table) == model.angle_columns
    np.testing.assert_allclose(table["ankle_l_inversion"], angles["ankle_l"][:, 1], atol=ANGLE_ATOL_DEG)


def test_joint_translations_are_distal_origins_in_proximal_frames(model):
    rng = np.random.default_rng(8)
    markers, poses, _ = subject(6, rng)
    tr = model.joint_translations(model.skeletal_poses(markers))
    assert list(tr) == list(model.joints)
    # Thigh origin = hip centre, fixed in the pelvis frame by the regression (mid-ASIS origin).
    np.testing.assert_allclose(tr["hip_r"], np.tile(harrington_local("r"), (6, 1)), atol=1e-12)
    np.testing.assert_allclose(tr["hip_l"], np.tile(harrington_local("l"), (6, 1)), atol=1e-12)
    # Shank origin (ankle centre) seen from the thigh: |.| is thigh + shank length at most.
    d = np.linalg.norm(tr["knee_r"], axis=1)
    assert np.all(d <= 0.42 + 0.40 + 1e-12) and np.all(d > 0.40)


def _rotate_limb_about(markers, labels, pivot, axis, angle):
    """Rotate the given markers rigidly about `pivot` (lab) around lab `axis`."""
    R = Rotation.from_rotvec(np.asarray(axis, float) * angle).as_matrix()
    out = dict(markers)
    for lb in labels:
        out[lb] = (markers[lb] - pivot) @ R.T + pivot
    return out


@pytest.mark.parametrize("side", ["r", "l"])
def test_clinical_signs_mean_the_same_on_both_sides(model, side):
    """Independent check of the sign table: move a limb in the lab and read the sign.

    Neutral standing subject (lab = ISB axes: x anterior, y up, z right). The limb below the
    hip is rotated about lab axes through the hip centre: the knee moving medially must be
    positive adduction, the toes turning medially positive internal rotation, the knee moving
    forward positive hip flexion, on both sides.
    """
    rng = np.random.default_rng(1)
    markers, poses, _ = subject(1, rng, angle_scale=0.0)
    # Put the pelvis at the lab origin, axes aligned: undo its random pose.
    T_inv = np.linalg.inv(poses["pelvis"][0])
    markers = {k: v @ T_inv[:3, :3].T + T_inv[:3, 3] for k, v in markers.items()}
    S = "R" if side == "r" else "L"
    limb = [k for k in markers if k.startswith(S) and k[1:4] not in ("ASI", "PSI")]
    hjc = harrington_local(side)
    medial = -1.0 if side == "r" else 1.0      # lab z of the medial direction
    theta = np.deg2rad(10.0)
    j = f"hip_{side}"

    # Knee medially: rotate about the anterior (x) axis; medial displacement of the knee.
    for sign in (1, -1):
        m = _rotate_limb_about(markers, limb, hjc, [1, 0, 0], sign * theta)
        knee = 0.5 * (m[f"{S}LFE"] + m[f"{S}MFE"])
        moved_medially = (knee[0, 2] - hjc[2]) * medial > 0
        a = model.joint_angles(model.skeletal_poses(m), degrees=True)[j][0]
        assert np.sign(a[1]) == (1 if moved_medially else -1)
        assert abs(abs(a[1]) - 10.0) < 1e-9
    # Knee forward: rotate about z so that the knee goes anteriorly = hip flexion.
    m = _rotate_limb_about(markers, limb, hjc, [0, 0, 1], theta)   # +z turns -y towards +x
    assert (0.5 * (m[f"{S}LFE"] + m[f"{S}MFE"]))[0, 0] > hjc[0]
    a = model.joint_angles(model.skeletal_poses(m), degrees=True)
    np.testing.assert_allclose(a[j][0], [10.0, 0, 0], atol=1e-9)
    # Toes medially: rotate about the vertical axis so that the toe moves towards the midline.
    for sign in (1, -1):
        m = _rotate_limb_about(markers, limb, hjc, [0, 1, 0], sign * theta)
        toe_medial = (m[f"{S}TOE"][0, 2] - markers[f"{S}TOE"][0, 2]) * medial > 0
        a = model.joint_angles(model.skeletal_poses(m), degrees=True)[j][0]
        assert np.sign(a[2]) == (1 if toe_medial else -1)
    # Knee flexion positive when the shank rotates backwards (foot goes posterior).
    shank = [k for k in limb if k[1:4] in ("LMA", "MMA", "HEE", "TOE", "MT1", "MT5") or "SH" in k]
    knee_c = 0.5 * (markers[f"{S}LFE"] + markers[f"{S}MFE"])[0]
    m = _rotate_limb_about(markers, shank, knee_c, [0, 0, 1], -theta)  # ankle moves posterior
    assert m[f"{S}HEE"][0, 0] < markers[f"{S}HEE"][0, 0]
    a = model.joint_angles(model.skeletal_poses(m), degrees=True)
    np.testing.assert_allclose(a[f"knee_{side}"][0], [10.0, 0, 0], atol=1e-9)
    # Dorsiflexion: toes up about the ankle.
    foot = [k for k in limb if k[1:4] in ("HEE", "TOE", "MT1", "MT5")]
    ajc = 0.5 * (markers[f"{S}LMA"] + markers[f"{S}MMA"])[0]
    m = _rotate_limb_about(markers, foot, ajc, [0, 0, 1], theta)
    assert m[f"{S}TOE"][0, 1] > markers[f"{S}TOE"][0, 1]
    a = model.joint_angles(model.skeletal_poses(m), degrees=True)
    np.testing.assert_allclose(a[f"ankle_{side}"][0], [10.0, 0, 0], atol=1e-9)


def test_harrington_regression_matches_published_equation():
    rng = np.random.default_rng(2)
    R = Rotation.random(random_state=3).as_matrix()
    t = rng.normal(size=3)
    local = {"RASI": [0, 0, PW / 2], "LASI": [0, 0, -PW / 2], "RPSI": [-PD, 0, 0.04], "LPSI": [-PD, 0, -0.04]}
    lab = {k: R @ np.asarray(v) + t for k, v in local.items()}
    for side in ("r", "l"):
        got = hip_joint_centre(lab["LASI"], lab["RASI"], lab["LPSI"], lab["RPSI"],
                               side="right" if side == "r" else "left")
        np.testing.assert_allclose(got, R @ harrington_local(side) + t, atol=1e-12)
    bell = hip_joint_centre(lab["LASI"], lab["RASI"], lab["LPSI"], lab["RPSI"], side="left", method="bell")
    np.testing.assert_allclose(bell, R @ (PW * np.array([-0.19, -0.30, -0.36])) + t, atol=1e-12)
    with pytest.raises(ValueError, match="Unknown hip-centre regression"):
        hip_joint_centre(lab["LASI"], lab["RASI"], lab["LPSI"], lab["RPSI"], side="left", method="davis")


def test_isb_frame_axes_and_nan():
    o = np.zeros(3)
    T = isb_frame(o, [0, 0, -1], [0, 0, 1], [-1, 0, 0.3], [0, 0, 0], axis="z", plane="x")
    np.testing.assert_allclose(T, np.eye(4), atol=1e-15)     # plane vector's z part removed
    T = isb_frame(o, [0, -1, 0], [0, 0, 0], [0, 0, -1], [0.2, 0, 1], axis="y", plane="z")
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(T[:3, 1], [0, 1, 0])
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    T = isb_frame(np.full((2, 3), np.nan), o, [1, 0, 0], o, [0, 1, 0], axis="x", plane="y")
    assert np.isnan(T[:, :3]).all() and (T[:, 3] == [0, 0, 0, 1]).all()
    with pytest.warns(RuntimeWarning, match="parallel"):
        T = isb_frame(o, o, [1, 0, 0], o, [2, 0, 0], axis="x", plane="y")
    assert np.isnan(T[:3]).all()


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (5, 3), elements=st.floats(-1, 1)),
       st.sampled_from([(a, b) for a in "xyz" for b in "xyz" if a != b]))
def test_isb_frame_is_a_proper_frame_with_the_primary_axis_exact(pts, axes):
    axis, plane = axes
    a = pts[2] - pts[1]
    v = pts[4] - pts[3]
    cross = np.linalg.norm(np.cross(a, v))
    if min(np.linalg.norm(a), np.linalg.norm(v)) < 1e-3 or cross < 1e-3 * np.linalg.norm(a) * np.linalg.norm(v):
        return                                  # (near-)parallel input: covered by the NaN test
    T = isb_frame(*pts, axis=axis, plane=plane)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    ia, ib = "xyz".index(axis), "xyz".index(plane)
    np.testing.assert_allclose(R[:, ia], a / np.linalg.norm(a), atol=1e-12)   # primary exact
    assert R[:, ib] @ v > 0                     # plane axis on the side of the plane vector
    assert abs(np.cross(R[:, ia], R[:, ib]) @ np.cross(a, v)) == pytest.approx(cross, rel=1e-9)
    np.testing.assert_array_equal(T[:3, 3], pts[0])


def test_calibrated_model_save_load_errors(model, tmp_path):
    p = tmp_path / "cal.toml"
    p.write_text('[calibration]\nformat = 7\n[model_definition]\n')
    with pytest.raises(ModelError, match="unsupported format 7"):
        CalibratedModel.load(p)
    p.write_text('[calibration]\nformat = 1\nextra = 2\n[model_definition]\n')
    with pytest.raises(ModelError, match="unknown key 'extra'"):
        CalibratedModel.load(p)


def test_cast_calibration_tracks_segments_without_medial_markers(model, tmp_path):
    rng = np.random.default_rng(4)
    static, _, _ = subject(8, rng, angle_scale=2.0)
    cal = model.calibrate(static)
    assert set(cal.clusters) == {"pelvis", "thigh_r", "thigh_l", "shank_r", "shank_l", "foot_r", "foot_l"}
    assert len(cal.clusters["thigh_r"][0]) == 15     # 3 tag centres + 12 corners: fit_pose
    walk, poses, angles = subject(30, rng)
    walk = {k: v for k, v in walk.items() if k[1:] not in ("MFE", "MMA")}
    with pytest.raises(MissingMarkersError, match="RMFE"):
        model.skeletal_poses(walk)
    est = cal.skeletal_poses(walk)
    for seg in poses:
        np.testing.assert_allclose(est[seg], poses[seg], atol=1e-10)   # rigid data: exact CAST
    got = cal.joint_angles(est, degrees=True)
    for j in angles:
        np.testing.assert_allclose(got[j], angles[j], atol=1e-8)
    # Round trip through the calibration file.
    path = cal.save(tmp_path / "cal.toml")
    cal2 = CalibratedModel.load(path)
    assert cal2.name == "lower_limb" and cal2.angle_columns == model.angle_columns
    assert cal2.model.segments == model.segments and cal2.model.joints == model.joints
    est2 = cal2.skeletal_poses(walk)
    for seg in est:
        np.testing.assert_allclose(est2[seg], est[seg], atol=1e-15)


def test_cast_with_three_marker_clusters_and_per_frame_fallback(model):
    rng = np.random.default_rng(5)
    static, _, _ = subject(3, rng, angle_scale=1.0)
    static = {k: v for k, v in static.items() if "_c" not in k}    # tag centres only
    cal = model.calibrate(static)
    assert cal.clusters["shank_l"][0] == ("LSH1", "LSH2", "LSH3")   # segment_frame path
    walk, poses, _ = subject(20, rng)
    walk = {k: v.copy() for k, v in walk.items() if "_c" not in k}
    walk["RMFE"][5:9] = np.nan                     # medial epicondyle lost for 4 frames
    walk["RTH2"][12] = np.nan                      # and a cluster marker in another frame
    est = cal.skeletal_poses(walk)
    np.testing.assert_allclose(est["thigh_r"], poses["thigh_r"], atol=1e-10)  # fallback frames exact
    only_landmarks = cal.skeletal_poses(walk, source="landmarks")["thigh_r"]
    assert np.isnan(only_landmarks[5:9, :3]).all() and np.isfinite(only_landmarks[12]).all()
    only_clusters = cal.skeletal_poses(walk, source="clusters")["thigh_r"]
    assert np.isnan(only_clusters[12, :3]).all() and np.isfinite(only_clusters[5:9]).all()
    with pytest.raises(ValueError, match="source must be"):
        cal.skeletal_poses(walk, source="both")


def test_calibrate_names_every_missing_marker(model):
    rng = np.random.default_rng(6)
    static, _, _ = subject(4, rng)
    del static["LMFE"]
    static["RTOE"] = np.full_like(static["RTOE"], np.nan)
    del static["SAC2"]
    with pytest.raises(MissingMarkersError, match=r"landmarks LMFE, RTOE and cluster markers SAC2"):
        model.calibrate(static)


def test_landmarks_method_uses_seed_skeletal_frame(tmp_path):
    p = _write(tmp_path, """
        [model]
        name = "two"
        [points.mid]
        midpoint = ["A", "B"]
        [segments.one]
        method = "landmarks"
        landmarks = ["A", "B", "C"]
        [segments.two]
        method = "landmarks"
        landmarks = ["B", "C", "D"]
        origin = "mid"
        [joints.j]
        proximal = "one"
        distal = "two"
        sequence = "XYZ"
        convention = "space"
        angles = ["a", "b", "c"]
        offsets = [90, 0, 0]
        """)
    m = load_model(p)
    rng = np.random.default_rng(7)
    mk = {k: rng.normal(size=(5, 3)) for k in "ABCD"}
    poses = m.skeletal_poses(mk)
    np.testing.assert_array_equal(poses["one"], frames.skeletal_frame(mk["A"], mk["B"], mk["C"]))
    np.testing.assert_array_equal(poses["two"], frames.skeletal_frame(mk["B"], mk["C"], mk["D"],
                                                                      origin=0.5 * (mk["A"] + mk["B"])))
    R = np.swapaxes(poses["one"][:, :3, :3], 1, 2) @ poses["two"][:, :3, :3]
    ref = Rotation.from_matrix(R).as_euler("xyz", degrees=True)   # scipy lower case = extrinsic
    ref[:, 0] += 90.0
    np.testing.assert_allclose(m.joint_angles(poses, degrees=True)["j"], ref, atol=1e-9)
    assert m.landmarks == ("A", "B", "C", "D")


_GOOD = """
[model]
name = "x"
[segments.a]
method = "landmarks"
landmarks = ["P", "Q", "R"]
[segments.b]
method = "isb"
origin = "Q"
axis = { y = ["P", "Q"] }
plane = { z = ["R", "S"] }
[joints.j]
proximal = "a"
distal = "b"
sequence = "ZXY"
convention = "body"
angles = ["f", "a", "r"]
"""


@pytest.mark.parametrize("old, new, match", [
    ('name = "x"', 'name = "x"\nauthor = "me"', r"model: unknown key 'author'.*allowed keys are name"),
    ('sequence = "ZXY"', 'sequence = "ZXZX"', r"joints\.j\.sequence: 'ZXZX' is not a rotation sequence"),
    ('sequence = "ZXY"', 'sequence = "ZZY"', "not a rotation sequence"),
    ('convention = "body"', 'convention = "intrinsic"', r"'intrinsic' is not one of 'body', 'space'"),
    ('convention = "body"\n', '', r"joints\.j: missing key 'convention'"),
    ('distal = "b"', 'distal = "c"', r"joints\.j\.distal: 'c' is not one of 'a', 'b'"),
    ('angles = ["f", "a", "r"]', 'angles = ["f", "a"]', r"expected exactly 3 names"),
    ('angles = ["f", "a", "r"]', 'angles = ["f", "a b", "r"]', r"'a b' cannot be part of a file column"),
    ('angles = ["f", "a", "r"]', 'angles = ["f", "a", "r"]\nsigns = [1, 2, 1]', "signs must be 1 or -1"),
    ('plane = { z = ["R", "S"] }', 'plane = { y = ["R", "S"] }', "is the primary axis too"),
    ('plane = { z = ["R", "S"] }', 'plane = { w = ["R", "S"] }', "unknown axis 'w'"),
    ('landmarks = ["P", "Q", "R"]', 'landmarks = ["P", "Q", "R"]\ncluster = ["C1", "C2"]',
     "expected at least 3 names"),
    ('landmarks = ["P", "Q", "R"]', 'landmarks = ["P", "Q", "R"]\ntag_corners = true', "needs a cluster"),
    ('method = "isb"', 'method = "cgm"', r"segments\.b\.method: 'cgm' is not one of"),
    ('origin = "Q"', 'orign = "Q"', "unknown key 'orign'"),
    ('[joints.j]', '[points.H]\nlocal = [0, 0, 0]\nsegment = "b"\n[joints.j]', "circular definition"),
    ('[joints.j]', '[points.H]\nlocal = [0, 0]\nsegment = "a"\n[joints.j]', "list of 3 numbers"),
    ('[joints.j]', '[points.H]\nmidpoint = ["P"]\n[joints.j]', "at least 2 names"),
    ('[joints.j]', '[points.H]\nregression = "davis"\nsegment = "a"\nside = "right"\n'
                   'asis = ["P", "Q"]\npsis = ["R", "S"]\n[joints.j]', "'davis' is not one of"),
])
def test_invalid_model_files_name_file_key_and_fix(tmp_path, old, new, match):
    text = _GOOD.replace(old, new, 1)
    if "circular" in match:
        text = text.replace('origin = "Q"', 'origin = "H"')
    assert text != _GOOD
    p = _write(tmp_path, text)
    with pytest.raises(ModelError, match=match) as info:
        load_model(p)
    assert str(p) in str(info.value)


def test_model_file_with_byte_order_mark_or_in_utf16(tmp_path):
    """Notepad's UTF-8 (byte-order mark, CRLF) reads as the plain file; UTF-16 is named."""
    plain = load_model(_write(tmp_path, _GOOD))
    p = tmp_path / "notepad.toml"
    p.write_bytes(b"\xef\xbb\xbf" + _GOOD.replace("\n", "\r\n").encode("utf-8"))
    assert load_model(p).definition == plain.definition
    p.write_bytes(_GOOD.encode("utf-16"))
    with pytest.raises(ModelError, match=r"expected the model file as UTF-8 text \(TOML\), got UTF-16"):
        load_model(p)


def test_good_model_parses_and_file_errors(tmp_path):
    assert load_model(_write(tmp_path, _GOOD)).landmarks == ("P", "Q", "R", "S")
    with pytest.raises(ModelError, match="Cannot read model file"):
        load_model(tmp_path / "none.toml")
    with pytest.raises(ModelError, match="not valid TOML"):
        load_model(_write(tmp_path, "[model\nname=", "bad.toml"))


def test_missing_pose_and_missing_landmarks_messages(model):
    with pytest.raises(MissingMarkersError, match="needs the pose of segment 'pelvis'"):
        model.joint_angles({})
    with pytest.raises(MissingMarkersError, match="LASI, RASI"):
        model.skeletal_poses({"RTOE": np.zeros((2, 3))})


def test_cluster_marker_missing_from_static_is_left_out_when_three_points_remain(model):
    """Tag corners make a cluster of 15 points: one tag lost in the static trial leaves ten, and
    the segment is still posed (with a warning); the walking angles are those of the full cluster."""
    rng = np.random.default_rng(8)
    static, _, _ = subject(1, rng, angle_scale=2.0)      # one frame: a steady static trial
    walk, _, _ = subject(20, rng)

    def with_corners(markers):
        out = dict(markers)
        for tag in ("RSH1", "RSH2", "RSH3"):
            for k, d in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
                out[f"{tag}_c{k}"] = markers[tag] + 0.03 * np.array([d[0], d[1], 0.5 * d[0] * d[1]])
        return out

    static, walk = with_corners(static), with_corners(walk)
    full = model.calibrate(static)
    lost = {k: (np.full_like(v, np.nan) if k.startswith("RSH2") else v) for k, v in static.items()}
    with pytest.warns(UserWarning, match="lacks cluster markers RSH2; they are left out"):
        partial = model.calibrate(lost)
    assert "RSH2" not in partial.clusters["shank_r"][0] and len(partial.clusters["shank_r"][0]) == 10
    a = full.joint_angles(full.skeletal_poses(walk))
    b = partial.joint_angles(partial.skeletal_poses(walk))
    np.testing.assert_allclose(b["knee_r"], a["knee_r"], atol=1e-9)


def test_a_cluster_reduced_to_one_tag_gives_no_pose(model):
    # shank_l's cluster is three 30 mm tags with their corners. With the lateral malleolus lost
    # (the landmark frame is incomplete, so the cluster is used), two tags still pose the shank
    # exactly; one tag alone fixes its orientation 4.9x less precisely than the cluster, over
    # MAX_ROTATION_DILUTION: no pose, and the frames are counted.
    from kinematics.model import MAX_ROTATION_DILUTION

    rng = np.random.default_rng(8)
    static, _, _ = subject(1, rng, angle_scale=1.0)     # one frame: an exact reference
    cal = model.calibrate(static)
    walk, poses, _ = subject(12, rng)
    walk = {k: v.copy() for k, v in walk.items()}
    walk["LLMA"][4:10] = np.nan
    for k in walk:
        if k.startswith("LSH3"):
            walk[k][4:10] = np.nan
        if k.startswith("LSH2"):
            walk[k][4:7] = np.nan
    est = cal.skeletal_poses(walk)["shank_l"]
    assert np.isnan(est[4:7, :3]).all()
    np.testing.assert_allclose(est[7:10], poses["shank_l"][7:10], atol=1e-10)
    np.testing.assert_allclose(est[:4], poses["shank_l"][:4], atol=1e-10)
    diluted = cal.diluted_frames(walk)
    assert np.flatnonzero(diluted["shank_l"]).tolist() == [4, 5, 6]
    assert not any(d.any() for seg, d in diluted.items() if seg != "shank_l")
    labels, reference = cal.clusters["shank_l"]
    seen = np.array([lb.startswith("LSH1") for lb in labels])
    assert frames.rotation_dilution(reference, seen) == pytest.approx(4.87, abs=0.01)
    assert frames.rotation_dilution(reference, seen) > MAX_ROTATION_DILUTION
