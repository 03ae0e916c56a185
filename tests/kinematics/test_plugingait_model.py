"""Plug-in Gait from the raw markers reproduces Vicon's own outputs (kinematics.plugingait).

Every static/dynamic pair of ../shared/data/plugingait_btk and plugingait_cadop is calibrated
from its static trial and the subject's measurements, then the dynamic trial's markers alone
give the segment frames, joint centres and angles, compared on every frame with what Vicon
stored in the same files:

* angles: POINT:ANGLES (``LHipAngles`` ..., ``...V`` in the "3_" files), within 0.01 deg;
* joint centres: the hip centre is the femur's +Z point ``<S>FEP``, the knee centre the femur
  origin ``<S>FEO``, the ankle centre the tibia origin ``<S>TIO``, the pelvis origin ``PELO`` the
  midpoint of the hip centres: within 0.1 mm;
* segment orientations from Vicon's ``<SEG>O/A/L/P`` points, within 0.01 deg;
* static offsets: the ``StaticPlantFlex`` / ``StaticRotOff`` PROCESSING parameters Vicon wrote,
  within 0.01 deg.

Inputs that the C3D files do not store: the marker diameter (16 mm for the "FlatFoot" subjects,
14 mm for the others; checked below against Vicon's own knee centres) and the flat-foot option
(on for the "FlatFoot" and "FF" trials, whose SUBJECTS:NAMES say so, off for "noFF" and cadop).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from pathlib import Path

import numpy as np
import pytest

from capture.trajectories import MarkerTrajectories
from kinematics import plugingait as pg
from kinematics.model import MissingMarkersError
from kinematics.validation import MarkerlabError
from tests.data import shared_data

ATOL_DEG = 0.01     # the bound asked for (Vicon stores float32: ~1e-5 deg of rounding)
ATOL_M = 1e-4       # 0.1 mm


@dataclasses.dataclass(frozen=True)
class Pair:
    folder: str
    static: str
    motion: str
    marker_diameter: float  # metres
    flat_foot: bool
    offsets_in: str         # which file's PROCESSING holds Vicon's static offsets ("" = none)


PAIRS = {
    "3_FF": Pair("plugingait_btk", "PiG_Calibration3_FF", "PiG_Motion3_FF", 0.014, True, "static"),
    "3_noFF": Pair("plugingait_btk", "PiG_Calibration3_noFF", "PiG_Motion3_noFF", 0.014, False, "static"),
    "3_FF_N18": Pair("plugingait_btk", "PiG_Calibration3_FF_N18", "PiG_Motion3_FF_N18", 0.014, True, "static"),
    "FlatFoot-Full": Pair("plugingait_btk", "PiG_Calibration-FlatFoot-Full", "PiG_Motion-FlatFoot-Full",
                          0.016, True, "motion"),
    "FlatFoot-One": Pair("plugingait_btk", "PiG_Calibration-FlatFoot-One", "PiG_Motion-FlatFoot-One",
                         0.016, True, ""),
    "FlatFoot-Hole": Pair("plugingait_btk", "PiG_Calibration-FlatFoot-Hole", "PiG_Motion-FlatFoot-Hole",
                          0.016, True, "motion"),
    "cadop": Pair("plugingait_cadop", "Static_trial", "Movement_trial", 0.014, False, "static"),
}
KEYS = list(PAIRS)


@functools.cache
def _traj(folder: str, name: str) -> MarkerTrajectories:
    return MarkerTrajectories.from_c3d(shared_data(folder) / f"{name}.c3d")


def _trials(key):
    p = PAIRS[key]
    return _traj(p.folder, p.static), _traj(p.folder, p.motion)


def _processing(traj) -> dict:
    return traj.c3d_extras.parameters["PROCESSING"]


def _value(traj, name) -> float:
    return float(np.ravel(_processing(traj)[name]["value"])[0])


def _write_subject(path: Path, motion, pair: Pair) -> Path:
    """A subject file with the measurements Vicon wrote into the motion file (mm)."""
    lines = ["[subject]", f"marker_diameter_mm = {1000 * pair.marker_diameter:g}"]
    for side, p in (("left", "L"), ("right", "R")):
        lines += [f"[{side}]", f"leg_length_mm = {_value(motion, p + 'LegLength'):g}",
                  f"knee_width_mm = {_value(motion, p + 'KneeWidth'):g}",
                  f"ankle_width_mm = {_value(motion, p + 'AnkleWidth'):g}",
                  f"flat_foot = {str(pair.flat_foot).lower()}"]
    path.write_text("\n".join(lines) + "\n")
    return path


def _subject(key, tmp_dir: Path) -> pg.Subject:
    pair = PAIRS[key]
    static, motion = _trials(key)
    if key in ("FlatFoot-One", "FlatFoot-Hole"):
        # their static files' PROCESSING groups are all zeros: a subject file instead
        return pg.load_subject(_write_subject(tmp_dir / f"{key}.toml", motion, pair))
    return pg.subject_from_c3d(_processing(static), marker_diameter=pair.marker_diameter,
                               flat_foot=pair.flat_foot, source=pair.static)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pig_subjects")
    return {key: pg.calibrate(_trials(key)[0], _subject(key, tmp), where=PAIRS[key].static) for key in KEYS}


def _stored_angles(traj, label) -> np.ndarray:
    for name in (label, label + "V"):
        if name in traj.quantities:
            return np.asarray(traj.quantities[name].values)
    raise AssertionError(f"{label} not stored")


def _wrapped(d):
    return (d + 180.0) % 360.0 - 180.0


def _compare_angles(ours: dict, traj, skip=()) -> dict[str, float]:
    worst = {}
    for label, v in ours.items():
        if label in skip:
            continue
        ref = _stored_angles(traj, label)
        missing = np.isnan(v).any(axis=1)
        np.testing.assert_array_equal(missing, np.isnan(ref).any(axis=1), err_msg=f"{label}: NaN frames")
        assert (~missing).any()
        err = np.abs(_wrapped(v[~missing] - ref[~missing])).max(axis=0)
        worst[label] = float(err.max())
        assert err.max() < ATOL_DEG, f"{label}: max |difference| X/Y/Z = {err} deg"
    return worst


def _stored_frame(points, seg) -> tuple[np.ndarray, np.ndarray]:
    O = np.asarray(points[seg + "O"])
    M = np.stack([np.asarray(points[seg + k]) - O for k in "ALP"], axis=-1)
    return M / np.linalg.norm(M, axis=-2, keepdims=True), O


def _rotation_error_deg(R1, R2) -> np.ndarray:
    rel = np.swapaxes(R1, -1, -2) @ R2
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


# --------------------------------------------------------------------------- Vicon's numbers


@pytest.mark.parametrize("key", KEYS)
def test_dynamic_angles_match_vicon(key, models):
    """Hip, knee, ankle, pelvis and foot progression angles of the dynamic trial, every frame."""
    _, motion = _trials(key)
    cal = models[key]
    worst = _compare_angles(cal.vicon_angles(cal.skeletal_poses(motion)), motion)
    assert len(worst) == 10
    print(f"{key}: " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))


@pytest.mark.parametrize("key", KEYS)
def test_static_trial_angles_match_vicon(key, models):
    """Vicon's static model: the foot from the heel marker in every frame of the static trial.

    One exception: the one-frame static of FlatFoot-One has too few frames for the progression
    rule, which falls back on +X (with a warning) as Vicon does; the right foot then points at
    104 deg from the progression axis with its long axis exactly horizontal (flat-foot option),
    and Vicon's RFootProgressAngles (-90.0, 1.94, 104.11) are no Y-X-Z Cardan decomposition: the
    middle angle (Z here) of such a sequence lies in [-90, 90] deg.
    """
    static, _ = _trials(key)
    cal = models[key]
    skip = ()
    if key == "FlatFoot-One":
        with pytest.warns(RuntimeWarning, match="middle 10%"):
            poses = cal.skeletal_poses(static, static=True)
        skip = ("RFootProgressAngles",)
        assert abs(_stored_angles(static, "RFootProgressAngles")[0, 2]) > 90.0
    else:
        poses = cal.skeletal_poses(static, static=True)
    worst = _compare_angles(cal.vicon_angles(poses), static, skip=skip)
    print(f"{key} static: max {max(worst.values()):.1e} deg")


@pytest.mark.parametrize("key", KEYS)
def test_joint_centres_and_origins_match_vicon(key, models):
    """Hip, knee, ankle centres and pelvis/thigh/shank origins within 0.1 mm, every frame."""
    _, motion = _trials(key)
    cal = models[key]
    points = motion.as_dict()
    centres = cal.joint_centres(motion)
    poses = cal.skeletal_poses(motion)
    pairs = {"pelvis origin": (poses["pelvis"][:, :3, 3], points["PELO"])}
    for s, p in (("_l", "L"), ("_r", "R")):
        pairs[f"hjc{s}"] = (centres["hjc" + s], points[p + "FEP"])
        pairs[f"kjc{s}"] = (centres["kjc" + s], points[p + "FEO"])
        pairs[f"ajc{s}"] = (centres["ajc" + s], points[p + "TIO"])
        pairs[f"thigh{s} origin"] = (poses["thigh" + s][:, :3, 3], points[p + "FEO"])
        pairs[f"shank{s} origin"] = (poses["shank" + s][:, :3, 3], points[p + "TIO"])
    worst = 0.0
    for name, (ours, ref) in pairs.items():
        missing = np.isnan(ours).any(axis=1)
        np.testing.assert_array_equal(missing, np.isnan(ref).any(axis=1), err_msg=name)
        err = np.linalg.norm(ours[~missing] - ref[~missing], axis=1).max()
        assert err < ATOL_M, f"{name}: {1000 * err:.4f} mm"
        worst = max(worst, err)
    print(f"{key}: joint centres max {1000 * worst:.1e} mm")


@pytest.mark.parametrize("key", KEYS)
def test_segment_frames_match_vicon(key, models):
    """Pelvis, thigh, shank and foot orientations within 0.01 deg of Vicon's O/A/L/P frames.

    Vicon's foot origin ``<S>FOO`` is a display point (the Polygon mesh's), not a model point:
    the ankle centre, our foot origin, is fixed in Vicon's foot frame (spread < 0.1 mm).
    """
    _, motion = _trials(key)
    poses = models[key].skeletal_poses(motion)
    points = motion.as_dict()
    for seg, ours in [("PEL", "pelvis")] + [(p + v, k + s) for p, s in (("L", "_l"), ("R", "_r"))
                                           for v, k in (("FE", "thigh"), ("TI", "shank"), ("FO", "foot"))]:
        R_ref, O_ref = _stored_frame(points, seg)
        R = poses[ours][:, :3, :3]
        ok = np.isfinite(R_ref).all(axis=(1, 2))
        np.testing.assert_array_equal(ok, np.isfinite(R).all(axis=(1, 2)), err_msg=seg)
        err = _rotation_error_deg(R[ok], R_ref[ok]).max()
        assert err < ATOL_DEG, f"{seg}: {err:.2e} deg"
        if seg[1:] == "FO":
            ajc_in_vicon_foot = np.einsum("nji,nj->ni", R_ref[ok], poses[ours][ok, :3, 3] - O_ref[ok])
            assert np.ptp(ajc_in_vicon_foot, axis=0).max() < ATOL_M


@pytest.mark.parametrize("key", [k for k in KEYS if PAIRS[k].offsets_in])
def test_static_offsets_match_vicon(key, models):
    """StaticPlantFlex and StaticRotOff (radians in PROCESSING) within 0.01 deg of Vicon's."""
    static, motion = _trials(key)
    ref = static if PAIRS[key].offsets_in == "static" else motion
    ours = models[key].static_parameters()
    for name in ("LStaticPlantFlex", "LStaticRotOff", "RStaticPlantFlex", "RStaticRotOff"):
        err = abs(np.degrees(ours[name] - _value(ref, name)))
        assert err < ATOL_DEG, f"{name}: ours {ours[name]:.6f} rad, Vicon {_value(ref, name):.6f} rad"
    for name in ("LAsisTrocanterDistance", "RAsisTrocanterDistance"):
        if _value(ref, name):
            assert ours[name] == pytest.approx(_value(ref, name), abs=0.01)  # mm


@pytest.mark.parametrize("key", [k for k in KEYS if PAIRS[k].folder == "plugingait_btk" and PAIRS[k].offsets_in])
def test_measured_inter_asis_distance_matches_vicon(key, tmp_path):
    """Without a given inter-ASIS distance it is measured on the static trial, as Vicon does."""
    static, motion = _trials(key)
    subject = dataclasses.replace(_subject(key, tmp_path), inter_asis_distance=None)
    ours = pg.calibrate(static, subject).static_parameters()["InterAsisDistance"]
    ref = _value(static, "InterAsisDistance") or _value(motion, "InterAsisDistance")
    assert ours == pytest.approx(ref, abs=0.01)  # mm


@pytest.mark.parametrize("key", KEYS)
def test_marker_diameter_is_the_one_vicon_used(key, models):
    """The marker diameter (not stored in C3D) is Vicon's: |KJC - KNE| = (knee width + diameter) / 2."""
    _, motion = _trials(key)
    points = motion.as_dict()
    subject = models[key].subject
    for p, leg in (("L", subject.left), ("R", subject.right)):
        d = np.nanmedian(np.linalg.norm(points[p + "FEO"] - points[p + "KNE"], axis=1))
        assert 2 * d - leg.knee_width == pytest.approx(subject.marker_diameter, abs=1e-6)


def test_one_frame_motion_stores_the_hole_calibration(models):
    """PiG_Motion-FlatFoot-One's PROCESSING calibration values are the Hole calibration's, not its own.

    Its StaticPlantFlex, StaticRotOff and InterAsisDistance equal PiG_Motion-FlatFoot-Hole's to
    the bit (and our Hole calibration reproduces them); its angles, though, were computed with
    the one-frame static's offsets: with them the ankle angles match to 0.01 deg, with the stored
    ones they miss by 0.08 deg.
    """
    _, one = _trials("FlatFoot-One")
    _, hole = _trials("FlatFoot-Hole")
    names = ("LStaticPlantFlex", "LStaticRotOff", "RStaticPlantFlex", "RStaticRotOff", "InterAsisDistance")
    assert [_value(one, n) for n in names] == [_value(hole, n) for n in names]
    cal = models["FlatFoot-One"]
    stored = dataclasses.replace(cal, foot_offsets={
        side: (_value(one, p + "StaticPlantFlex"), _value(one, p + "StaticRotOff"))
        for side, p in (("left", "L"), ("right", "R"))})
    ref = _stored_angles(one, "LAnkleAngles")
    good = cal.vicon_angles(cal.skeletal_poses(one))["LAnkleAngles"]
    bad = stored.vicon_angles(stored.skeletal_poses(one))["LAnkleAngles"]
    assert np.nanmax(np.abs(good - ref)) < ATOL_DEG
    assert np.nanmax(np.abs(bad - ref)) > 5 * ATOL_DEG
    own = cal.static_parameters()
    assert max(abs(np.degrees(own[n] - _value(one, n))) for n in names[:4]) > ATOL_DEG
    assert abs(own["InterAsisDistance"] - _value(one, "InterAsisDistance")) > 1.0  # mm: 228.69 vs 227.04


def test_example_subject_file_reproduces_vicon():
    """The shipped example subject file holds the "3_FF" subject: with it, Vicon's angles again."""
    subject = pg.load_subject(pg.EXAMPLE_SUBJECT)
    assert subject.left.leg_length == pytest.approx(0.920)
    assert subject.marker_diameter == pytest.approx(0.014)
    assert subject.inter_asis_distance is None and subject.left.flat_foot
    static, motion = _trials("3_FF")
    cal = pg.calibrate(static, subject)
    _compare_angles(cal.vicon_angles(cal.skeletal_poses(motion)), motion)


# --------------------------------------------------------------------------- model properties


def test_column_names_and_joints(models):
    cal = models["3_FF"]
    assert cal.name == "plugingait"
    assert "hip_l_flexion" in cal.angle_columns and "ankle_r_dorsiflexion" in cal.angle_columns
    assert "foot_progression_l_internal_rotation" in cal.angle_columns
    assert len(cal.angle_columns) == 30
    for joint in cal.joints.values():
        assert len(joint.columns) == 3
    _, motion = _trials("3_FF")
    poses = cal.skeletal_poses(motion)
    assert set(poses) == set(cal.segments)
    table = cal.angle_table(poses)
    vicon = cal.vicon_angles(poses)
    np.testing.assert_array_equal(table["knee_r_flexion"], vicon["RKneeAngles"][:, 0])
    np.testing.assert_array_equal(table["ankle_l_inversion"], vicon["LAnkleAngles"][:, 1])
    radians = cal.joint_angles(poses)
    np.testing.assert_allclose(np.degrees(radians["hip_l"][:, 0]), table["hip_l_flexion"], atol=1e-9)
    # the ankle translation is zero: shank and foot both have their origin at the ankle centre
    np.testing.assert_allclose(cal.joint_translations(poses)["ankle_l"], 0.0, atol=1e-12)


def test_save_and_load_round_trip(models, tmp_path):
    cal = models["cadop"]
    path = cal.save(tmp_path / "plugingait_calibration.toml")
    again = pg.CalibratedPlugInGait.load(path)
    assert again.static_parameters() == pytest.approx(cal.static_parameters(), abs=1e-12)
    assert again.subject == cal.subject
    _, motion = _trials("cadop")
    a = cal.angle_table(cal.skeletal_poses(motion))
    b = again.angle_table(again.skeletal_poses(motion))
    for col in a:
        np.testing.assert_allclose(b[col], a[col], atol=1e-9, equal_nan=True)


def test_sacr_marker_replaces_the_psis(models):
    """A SACR marker at the mid-PSIS gives the same model as the two PSIS markers."""
    static, motion = _trials("3_FF")
    cal = models["3_FF"]

    def with_sacr(traj):
        d = traj.as_dict()
        d["SACR"] = 0.5 * (d.pop("LPSI") + d.pop("RPSI"))
        return d

    cal2 = pg.calibrate(with_sacr(static), cal.subject)
    assert cal2.static_parameters() == pytest.approx(cal.static_parameters(), abs=1e-12)
    a = cal.angle_table(cal.skeletal_poses(motion))
    b = cal2.angle_table(cal2.skeletal_poses(with_sacr(motion)))
    for col in a:
        np.testing.assert_allclose(b[col], a[col], atol=1e-9, equal_nan=True)


def test_tibial_torsion_turns_the_knee_only(models):
    """Tibial torsion t rotates the knee's (untorsioned) shank: knee internal rotation + t, rest unchanged."""
    static, motion = _trials("3_FF")
    cal = models["3_FF"]
    t = np.radians(12.0)
    twisted = dataclasses.replace(cal.subject, left=dataclasses.replace(cal.subject.left, tibial_torsion=t),
                                  right=dataclasses.replace(cal.subject.right, tibial_torsion=t))
    cal_t = pg.calibrate(static, twisted)
    a = cal.angle_table(cal.skeletal_poses(motion))
    b = cal_t.angle_table(cal_t.skeletal_poses(motion))
    for col in a:
        expected = a[col] + (12.0 if col.startswith("knee") and col.endswith("internal_rotation") else 0.0)
        np.testing.assert_allclose(_wrapped(b[col] - expected), 0.0, atol=1e-9, err_msg=col)


@pytest.mark.parametrize("quarter_turns", [1, 2, 3])
def test_angles_do_not_depend_on_the_walking_direction(models, quarter_turns):
    """Turning the whole lab about the vertical by 90, 180 or 270 deg (and shifting it) changes no angle.

    The progression frame turns with the subject, whichever lab axis the walk (dynamic trial)
    or the pelvis (static trial) points along.
    """
    static, motion = _trials("3_FF")
    c, s = np.cos(quarter_turns * np.pi / 2), np.sin(quarter_turns * np.pi / 2)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    shift = np.array([1.5, -2.0, 0.1])

    def turned(traj):
        return {k: v @ R.T + shift for k, v in traj.as_dict().items()}

    cal = models["3_FF"]
    cal2 = pg.calibrate(turned(static), cal.subject)
    assert cal2.static_parameters() == pytest.approx(cal.static_parameters(), abs=1e-9)
    for trial, static_model in ((motion, False), (static, True)):
        a = cal.angle_table(cal.skeletal_poses(trial, static=static_model))
        b = cal2.angle_table(cal2.skeletal_poses(turned(trial), static=static_model))
        for col in a:
            np.testing.assert_allclose(_wrapped(b[col] - a[col]), 0.0, atol=1e-8, err_msg=col)


def test_chord_function_geometry():
    """The chord point: at `offset` from the marker, right angle at it, in the plane, away from the wand."""
    from kinematics.plugingait_geometry import chord

    rng = np.random.default_rng(7)
    marker = rng.normal(size=(200, 3))
    centre = marker + rng.normal(size=(200, 3)) * 0.3 + np.array([0.0, 0.0, 0.4])
    wand = marker + rng.normal(size=(200, 3)) * 0.2
    offset = 0.05
    j = chord(marker, centre, wand, offset)
    np.testing.assert_allclose(np.linalg.norm(j - marker, axis=1), offset, atol=1e-12)
    np.testing.assert_allclose(np.sum((j - marker) * (j - centre), axis=1), 0.0, atol=1e-12)
    normal = np.cross(centre - marker, wand - marker)
    np.testing.assert_allclose(np.sum((j - marker) * normal, axis=1), 0.0, atol=1e-12)
    u = (centre - marker) / np.linalg.norm(centre - marker, axis=1, keepdims=True)

    def across(p):  # component across the marker-centre line
        v = p - marker
        return v - np.sum(v * u, axis=1, keepdims=True) * u

    assert (np.sum(across(j) * across(wand), axis=1) < 0).all()
    assert np.isnan(chord(np.full(3, np.nan), centre[0], wand[0], offset)).all()


def test_pipeline_compute_kinematics_runs_the_model(models):
    """capture.app.pipeline.compute_kinematics runs the calibrated model unchanged."""
    from capture.app.pipeline import compute_kinematics

    _, motion = _trials("cadop")
    cal = models["cadop"]
    kin = compute_kinematics(cal, motion)
    expected = cal.angle_table(cal.skeletal_poses(motion))
    assert set(kin.angles) == set(expected)
    np.testing.assert_allclose(kin.angles["hip_r_flexion"], expected["hip_r_flexion"], equal_nan=True)
    assert kin.joints["ankle_l"] == ("ankle_l_dorsiflexion", "ankle_l_internal_rotation", "ankle_l_inversion")


# --------------------------------------------------------------------------- bad input


def test_missing_measurements_in_processing_are_named():
    """PiG_Calibration-FlatFoot-One's PROCESSING group holds zeros: every missing one is named."""
    static, _ = _trials("FlatFoot-One")
    with pytest.raises(pg.MissingMeasurementError,
                       match=r"LLegLength \(left leg length: ASIS to medial malleolus.*RAnkleWidth \(right "
                             r"ankle width: distance between the malleoli"):
        pg.subject_from_c3d(_processing(static), source="PiG_Calibration-FlatFoot-One.c3d")


def test_missing_measurement_in_subject_file_is_named(tmp_path):
    path = tmp_path / "subject.toml"
    path.write_text("[subject]\nmarker_diameter_mm = 14\n[left]\nleg_length_mm = 900\nknee_width_mm = 100\n"
                    "ankle_width_mm = 70\n[right]\nleg_length_mm = 900\nankle_width_mm = 70\n")
    with pytest.raises(pg.MissingMeasurementError,
                       match=r"\[right\] knee_width_mm \(knee width: distance between the femoral epicondyles\)"):
        pg.load_subject(path)


@pytest.mark.parametrize("text, match", [
    ("[subject]\nmarker_diameter_mm = 14\n[left]\nleg_length_mm = 0.92\nknee_width_mm = 100\n"
     "ankle_width_mm = 70\n[right]\nleg_length_mm = 900\nknee_width_mm = 100\nankle_width_mm = 70\n",
     r"\[left\] leg_length .* = 0\.92 mm is not plausible"),
    ("[subject]\nmarker_diameter_mm = 14\nmarker_size = 3\n", r"unknown key 'marker_size'"),
    ("[subject]\nmarker_diameter_mm = '14'\n", r"marker_diameter_mm must be a number"),
    ("[subject\n", r"not valid TOML"),
])
def test_invalid_subject_file(tmp_path, text, match):
    path = tmp_path / "subject.toml"
    path.write_text(text)
    with pytest.raises(pg.SubjectFileError, match=match):
        pg.load_subject(path)


def test_missing_marker_in_static_is_named(models):
    static, _ = _trials("3_FF")
    markers = static.as_dict()
    del markers["LTIB"]
    with pytest.raises(MissingMarkersError, match=r"LTIB \(left tibial wand"):
        pg.calibrate(markers, models["3_FF"].subject)


def test_missing_marker_in_trial_is_named(models):
    _, motion = _trials("3_FF")
    markers = motion.as_dict()
    del markers["RKNE"]
    with pytest.raises(MissingMarkersError, match=r"RKNE \(right lateral femoral epicondyle"):
        models["3_FF"].skeletal_poses(markers)


def test_marker_mostly_unseen_in_static_is_named(models):
    static, _ = _trials("3_FF")
    markers = static.as_dict()
    markers["LANK"] = markers["LANK"].copy()
    markers["LANK"][: int(0.8 * static.n_frames)] = np.nan
    with pytest.raises(MissingMarkersError, match=r"LANK \(left lateral malleolus; seen in 20% of the frames\)"):
        pg.calibrate(markers, models["3_FF"].subject)


def test_walking_trial_as_static_is_refused(models):
    _, motion = _trials("3_FF")
    with pytest.raises(pg.StaticTrialError, match=r"not standing still: the pelvis moved \d+ mm"):
        pg.calibrate(motion, models["3_FF"].subject, where="PiG_Motion3_FF")


def test_lying_subject_as_static_is_refused(models):
    """The static trial turned 90 deg about the lab X axis: the subject lies on the floor."""
    static, _ = _trials("3_FF")
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    markers = {k: v @ R.T for k, v in static.as_dict().items()}
    with pytest.raises(pg.StaticTrialError, match=r"not standing: the pelvis's long axis is 90 deg from the lab vertical"):
        pg.calibrate(markers, models["3_FF"].subject)


def test_subject_must_be_a_subject():
    static, _ = _trials("3_FF")
    with pytest.raises(MarkerlabError, match="must be a plugingait.Subject"):
        pg.calibrate(static, {"leg_length": 0.9})


def test_implausible_processing_value_is_refused():
    with pytest.raises(pg.SubjectFileError, match="knee_width .* not plausible"):
        pg.subject_from_c3d({"LLegLength": 920, "RLegLength": 920, "LKneeWidth": 0.1, "RKneeWidth": 102,
                             "LAnkleWidth": 70, "RAnkleWidth": 70})


def test_nan_frames_give_nan_angles(models):
    """A gap in a marker makes the frames that need it NaN, not an error."""
    _, motion = _trials("3_FF")
    markers = motion.as_dict()
    markers["LTOE"] = markers["LTOE"].copy()
    markers["LTOE"][10:20] = np.nan
    cal = models["3_FF"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = cal.angle_table(cal.skeletal_poses(markers))
    assert np.isnan(table["ankle_l_dorsiflexion"][10:20]).all()
    assert np.isfinite(table["ankle_l_dorsiflexion"][:10]).all()
    assert np.isfinite(table["knee_l_flexion"][10:20]).all()
    assert np.isfinite(table["ankle_r_dorsiflexion"][10:20]).all()
