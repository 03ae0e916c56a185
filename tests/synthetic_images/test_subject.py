"""The subject: model-measured truth equals the generating motion; gait looks like gait."""

import numpy as np
import pytest

from kinematics.model import load_model
from synthetic_images.scene import MarkerSet, SceneError, marker_geometry
from synthetic_images.subject import MEDIAL, SEGMENTS, Subject, SubjectError


@pytest.fixture(scope="module")
def walk():
    subject = Subject(speed=1.2, start=(-1.0, 0.0))
    times = np.arange(0, 1.1, 0.02)
    state = subject.state(times)
    return subject, state, marker_geometry(subject, state, MarkerSet())


def test_model_on_true_markers_recovers_generating_angles(walk):
    """The subject's frames were built to be the default model's anatomical frames, so the model
    applied to the true tag centres gives back the angles that posed it (an independent check of
    both: one is forward kinematics, the other frames from landmarks)."""
    _, state, geo = walk
    model = load_model()
    poses = model.skeletal_poses(geo.points)
    angles = model.joint_angles(poses, degrees=True)
    for joint, value in angles.items():
        np.testing.assert_allclose(value, state.angles[joint], atol=1e-6)   # degrees, round-off
    for seg in ("pelvis", "thigh_r", "thigh_l"):                            # same origins too
        np.testing.assert_allclose(poses[seg], state.T_lab_seg[seg], atol=1e-9)


def test_gait_ranges_and_floor_contact(walk):
    subject, state, geo = walk
    knee = state.angles["knee_r"][:, 0]
    hip = state.angles["hip_r"][:, 0]
    assert 55 < knee.max() < 70 and knee.min() < 8            # Winter (1991): ~60 deg in swing
    assert 25 < hip.max() < 35 and -15 < hip.min() < -5
    # the lower foot touches the floor in every frame, nothing goes below it
    lowest = np.min([np.minimum(a[:, 2], b[:, 2]) - r for name, a, b, r, _ in geo.capsules
                     if name.startswith("foot")], axis=0)
    assert np.all(lowest > -0.005) and np.all(lowest < 0.005)           # metres: sole on floor
    heel = np.minimum(geo.points["RHEE"][:, 2], geo.points["LHEE"][:, 2])
    assert np.all(heel > 0.0) and np.all(heel < 0.1)
    x = state.T_lab_seg["pelvis"][:, 0, 3]
    np.testing.assert_allclose(np.diff(x) / 0.02, 1.2, rtol=1e-9)         # constant speed
    assert set(state.T_lab_seg) == set(SEGMENTS)


def test_markers_outside_body_and_medial_removal(walk):
    subject, state, _ = walk
    geo = marker_geometry(subject, state, MarkerSet(), remove=MEDIAL)
    for lab in MEDIAL:
        assert lab not in geo.points and f"{lab}_c0" not in geo.points
    # every tag centre lies outside every capsule (tags sit on the skin, not inside it)
    for name, a, b, r, _ in geo.capsules:
        ab = b - a
        for lab in subject.landmarks:
            if lab in MEDIAL:
                continue
            p = geo.points[lab]
            t = np.clip(np.einsum("nk,nk->n", p - a, ab) / np.einsum("nk,nk->n", ab, ab), 0, 1)
            d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
            assert np.all(d > r), (lab, name)
    # tag corners are tag_size apart, in OpenCV order (c0 -> c1 along the print's x)
    ts = MarkerSet().tag_size
    c = [geo.points[f"RTH1_c{k}"] for k in range(4)]
    np.testing.assert_allclose(np.linalg.norm(c[1] - c[0], axis=1), ts, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(c[2] - c[0], axis=1), ts * np.sqrt(2), atol=1e-12)


def _inside_depth(points, a, b, r):
    """How far points (n, k, 3) are inside the capsule a-b (n, 3) of radius r (negative: outside)."""
    ab = (b - a)[:, None]
    t = np.clip(np.sum((points - a[:, None]) * ab, -1) / np.sum(ab * ab, -1), 0, 1)
    return r - np.linalg.norm(points - (a[:, None] + t[..., None] * ab), axis=-1)


@pytest.mark.parametrize("static", [True, False])
def test_prints_clear_the_body(static):
    """Every printed tag and cluster plate, at the sizes the session prints them, lies 2 mm or
    more outside every body capsule (a corner inside the body hides the tag's quiet zone), in
    the static pose and through a stride; the PSIS tags included."""
    from synthetic_images.session import SessionSpec

    spec = SessionSpec()
    trial = spec.trials()[0 if static else 1]
    times = np.arange(0, 1 if static else spec.frames, 3) / spec.rate
    _, _, geo = spec.geometry(trial, times)
    assert {"RPSI", "LPSI"} <= {name for name, _, _ in geo.plates}
    for name, T, tex in geo.plates:
        u0, u1, v0, v1 = tex.extent
        uv = np.array(np.meshgrid(np.linspace(u0, u1, 5), np.linspace(v0, v1, 5))).reshape(2, -1).T
        pts = T[:, None, :3, 0] * uv[None, :, :1] + T[:, None, :3, 1] * uv[None, :, 1:] + T[:, None, :3, 3]
        for cap, a, b, r, _ in geo.capsules:
            depth = _inside_depth(pts, a, b, r)
            assert depth.max() < -0.002, (name, cap, 1000 * depth.max())


def test_colour_markers_are_spheres_off_the_skin(walk):
    subject, state, _ = walk
    ms = MarkerSet(kind="colour")
    geo = marker_geometry(subject, state, ms)
    assert len(geo.spheres) == len(subject.landmarks)
    assert "RASI_c0" not in geo.points and "RTH1_c0" in geo.points      # clusters stay tags
    colours = ms.colours(subject.landmarks)
    assert len(set(colours.values())) == len(colours)                   # one hue each


def _line_distance(p, a, b):
    """Distance of points p from the line through a and b (all (n, 3))."""
    u = (b - a) / np.linalg.norm(b - a, axis=-1, keepdims=True)
    q = p - a
    return np.linalg.norm(q - np.sum(q * u, axis=-1, keepdims=True) * u, axis=-1)


def test_identical_spheres_on_every_marker(walk):
    """kind="spheres": a sphere on every landmark and three on each cluster plate, where the tag
    plates' tag centres are, one radius off the plate; every sphere outside the body."""
    from synthetic_images.session import SessionSpec
    from synthetic_images.subject import CLUSTERS, SPHERE_SITES

    subject, state, tags = walk
    ms = MarkerSet(kind="spheres", sphere_diameter=0.025)
    spheres = marker_geometry(subject, state, ms)
    clusters = [lab for labs in CLUSTERS.values() for lab in labs]
    assert len(spheres.spheres) == len(subject.landmarks) + len(clusters)
    assert set(spheres.points) == set(subject.landmarks) | set(clusters)      # no tag corners
    assert ms.ids(subject.landmarks) == {}
    for lab in clusters:
        # the plate's outward normal is the tag's print normal
        np.testing.assert_allclose(spheres.points[lab], tags.points[lab] + 0.0125 * tags.normals[lab], atol=1e-12)
    for name, a, b, r, _ in spheres.capsules:
        P = np.stack([c for _, c, _, _ in spheres.spheres], axis=1)
        assert _inside_depth(P, a, b, r).max() < -0.0125 + 1e-3, name       # a sphere's radius out
    # the feet: heel, toe and fifth metatarsal are a triangle with the sphere sites (they pose the
    # foot when the first metatarsal is hidden); the tags' centres are in a line
    feet = Subject(speed=1.2, start=(-1.0, 0.0), site_geometry=SPHERE_SITES)
    geo = marker_geometry(feet, feet.state(state.times), ms)
    for side in "RL":
        d = _line_distance(geo.points[f"{side}MT5"], geo.points[f"{side}HEE"], geo.points[f"{side}TOE"])
        assert d.min() > 0.025, side                                     # m (measured 31 mm)
        d_tags = _line_distance(tags.points[f"{side}MT5"], tags.points[f"{side}HEE"], tags.points[f"{side}TOE"])
        assert d_tags.max() < 1e-6
    assert SessionSpec(markers="spheres").subject().site_geometry is SPHERE_SITES


def test_sphere_colour_groups(walk):
    subject = walk[0]
    labels = list(subject.landmarks) + ["SAC1", "RTH1", "LSH2"]
    by_n = {n: MarkerSet(kind="spheres", colour_groups=n).sphere_colours(subject.landmarks) for n in (1, 2, 3, 4)}
    assert set(by_n[1].values()) == {"white"} and set(by_n[1]) >= set(labels)
    assert (by_n[2]["LASI"], by_n[2]["RASI"], by_n[2]["SAC1"]) == ("red", "blue", "blue")
    assert (by_n[3]["LASI"], by_n[3]["RASI"], by_n[3]["SAC1"]) == ("red", "green", "blue")
    assert (by_n[4]["LASI"], by_n[4]["RASI"], by_n[4]["LSH2"], by_n[4]["RTH1"], by_n[4]["SAC1"]) == \
        ("red", "green", "blue", "yellow", "yellow")
    reflective = MarkerSet(kind="spheres", reflective=True).sphere_colours(subject.landmarks)
    assert set(reflective.values()) == {"bright"}
    mixed = MarkerSet(kind="spheres", cluster_tags=True)
    assert "RTH1" not in mixed.sphere_colours(subject.landmarks)
    assert set(mixed.ids(subject.landmarks)) == {lab for lab in labels[-3:]} | {
        f"{p}{k}" for p in ("SAC", "RTH", "LTH", "RSH", "LSH") for k in (1, 2, 3)}
    assert MarkerSet().sphere_colours(subject.landmarks) == {}
    with pytest.raises(SceneError, match="one colour group"):
        MarkerSet(kind="spheres", reflective=True, colour_groups=3)
    with pytest.raises(SceneError, match="1 to 4"):
        MarkerSet(kind="spheres", colour_groups=5)
    with pytest.raises(SceneError, match="millimetres"):
        MarkerSet(kind="spheres", sphere_diameter=25)


def test_labelling_template_is_where_the_spheres_are():
    """The default model's labelling template (kinematics/models/lower_limb_template.toml) is the
    sphere session's subject standing (1.75 m): body frame x forward, y left, z up, origin on the
    floor below mid-ASIS."""
    from capture.marker_template import LabellingTemplate
    from synthetic_images.session import SessionSpec

    spec = SessionSpec(markers="spheres")
    _, _, geo = spec.geometry(spec.trials()[0], np.zeros(1), worn=False)
    template = LabellingTemplate.for_model(load_model())
    assert set(template.labels) == set(geo.points)
    origin = (geo.points["RASI"][0] + geo.points["LASI"][0]) / 2 * [1, 1, 0]
    for lab, p in zip(template.labels, template.positions):
        assert np.linalg.norm(geo.points[lab][0] - origin - p) < 1.5e-3, lab   # m (rounded to mm)


def test_bad_subject():
    with pytest.raises(SubjectError, match="height"):
        Subject(height=175)
