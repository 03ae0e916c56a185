"""The subject dressed in Plug-in Gait's marker set: where the tags are, the subject file, the
truth, and session.toml (a tiny rendered session; sessions without the option keep their bytes:
tests/synthetic_images/test_session.py)."""

import tomllib

import numpy as np
import pytest

from kinematics import plugingait as pg
from kinematics.io import read_angles_csv
from kinematics.plugingait_geometry import chord
from synthetic_images.plugingait import MARKERS
from synthetic_images.session import SessionError, SessionSpec, make_session
from synthetic_images.truth import read_markers

TINY = dict(cameras=2, size=(320, 180), frames=3, static_frames=1, calibration_frames=2,
            images=True, processes=1, model="plugingait")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_session(tmp_path_factory.mktemp("pig") / "session", **TINY)


@pytest.fixture(scope="module")
def walk():
    """A PiG subject's walking trial (100 frames): subject, its state, its tags; the subject file."""
    spec = SessionSpec(model="plugingait", frames=100)
    static, walking = spec.trials()
    subject, state, geo = spec.geometry(walking, np.arange(100) / spec.rate)
    _, _, still = spec.geometry(static, np.arange(5) / spec.rate)
    return subject, state, geo.points, still.points


def test_session_toml_names_plugingait_and_its_subject_file(tiny):
    doc = tomllib.loads((tiny / "session.toml").read_text())
    assert doc["model"] == {"file": "plugingait", "subject": "subject.toml"}
    assert sorted(doc["markers"]["ids"]) == sorted(MARKERS) == sorted(
        m for m in pg.MARKERS if m != "SACR")
    for trial in ("static", "walking"):           # every marker worn in both trials, no clusters
        assert sorted(doc["trials"][trial]["landmarks"]) == sorted(MARKERS)
    subject = pg.load_subject(tiny / "subject.toml")
    assert subject.left.knee_width == pytest.approx(0.100) and subject.right.ankle_width == pytest.approx(0.074)
    assert subject.marker_diameter == pytest.approx(0.020) and not subject.left.flat_foot


def test_truth_is_plugingait_on_the_true_marker_paths(tiny):
    """truth/<trial>/markers.csv holds each PiG tag's path; angles.csv is Plug-in Gait calibrated
    on the true static paths and applied to the true walking paths (recomputed here from the
    files: 1e-9 deg)."""
    paths = {}
    for trial in ("static", "walking"):
        labels, pos = read_markers(tiny / "truth" / trial / "markers.csv")
        assert set(MARKERS) <= set(labels)
        paths[trial] = {lab: pos[:, k] for k, lab in enumerate(labels)}
    model = pg.calibrate(paths["static"], pg.load_subject(tiny / "subject.toml"))
    with pytest.warns(RuntimeWarning, match="progression"):      # 3 frames: no middle 10 %
        expected = model.angle_table(model.skeletal_poses(paths["walking"]))
    _, angles = read_angles_csv(tiny / "truth" / "walking" / "angles.csv")
    assert list(angles) == model.angle_columns
    for col, values in expected.items():
        np.testing.assert_allclose(angles[col], values, atol=1e-9, err_msg=col)


def test_tags_are_where_the_chord_function_expects_them(walk):
    """With the subject's own hip centre, the chord function (KNE, THI, knee width + marker
    diameter; ANK, TIB, ankle width + marker diameter) puts the knee and ankle centres at the
    subject's own (its shank and foot origins) in every frame: the tags are on the flexion axes
    and in the wands' planes, and the subject file's widths and diameter fit the tags (1e-9 m)."""
    subject, state, points, _ = walk
    from synthetic_images.plugingait import subject_measurements

    m = subject_measurements(subject)
    diameter = m["subject"]["marker_diameter_mm"] / 1000
    T = state.T_lab_seg
    for side, p, s in ((1, "R", "r"), (-1, "L", "l")):
        leg = m["right" if side > 0 else "left"]
        hjc = T["pelvis"][:, :3, :3] @ subject.hip_centre(side) + T["pelvis"][:, :3, 3]
        knee = chord(points[p + "KNE"], hjc, points[p + "THI"], (leg["knee_width_mm"] / 1000 + diameter) / 2)
        np.testing.assert_allclose(knee, T[f"shank_{s}"][:, :3, 3], atol=1e-9)
        ankle = chord(points[p + "ANK"], knee, points[p + "TIB"], (leg["ankle_width_mm"] / 1000 + diameter) / 2)
        np.testing.assert_allclose(ankle, T[f"foot_{s}"][:, :3, 3], atol=1e-9)
        # the heel and toe tags at one height above the sole
        R_foot = T[f"foot_{s}"][:, :3, :3]
        up = np.einsum("nij,ni->nj", R_foot, points[p + "HEE"] - points[p + "TOE"])[:, 1]
        np.testing.assert_allclose(up, 0.0, atol=1e-12)


def test_plugingait_flexion_follows_the_subjects_own(walk):
    """Plug-in Gait's hip, knee and ankle flexion from the true tag paths follow the joint angles
    that posed the subject (Winter's curves; 1.6 strides, ranges 26-57 deg): within 1 deg RMS once
    their constant offset is removed, the offset within 2 deg (measured: 0.17-0.52 deg and
    0.33-0.97 deg; the Davis hip centre is not the subject's Harrington one). With the flat-foot
    option on, the ankle's offset would be 6.9 deg: the static stance has the heel raised."""
    subject, state, points, still = walk
    from synthetic_images.plugingait import subject_measurements

    model = pg.calibrate(still, pg.Subject.from_dict(_si(subject_measurements(subject))))
    table = model.angle_table(model.skeletal_poses(points))
    for joint, column in (("hip", "flexion"), ("knee", "flexion"), ("ankle", "dorsiflexion")):
        for s in "lr":
            d = table[f"{joint}_{s}_{column}"] - state.angles[f"{joint}_{s}"][:, 0]
            assert abs(d.mean()) < 2.0, (joint, s, d.mean())
            assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 1.0, (joint, s)


def _si(tables: dict) -> dict:
    """A subject file's tables (mm) as Subject.from_dict's SI values."""
    def leg(t):
        return {"leg_length": t["leg_length_mm"] / 1000, "knee_width": t["knee_width_mm"] / 1000,
                "ankle_width": t["ankle_width_mm"] / 1000, "flat_foot": t["flat_foot"]}

    return {"left": leg(tables["left"]), "right": leg(tables["right"]),
            "marker_diameter": tables["subject"]["marker_diameter_mm"] / 1000}


def test_bad_model_option(tmp_path):
    with pytest.raises(SessionError, match="model"):
        SessionSpec(model="cgm2")
    with pytest.raises(SessionError, match="aruco"):
        SessionSpec(model="plugingait", markers="colour")
