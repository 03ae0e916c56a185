"""The default rig: cameras at the corners of the volume; what they see of the static subject."""

import numpy as np
import pytest

from kinematics.model import load_model
from synthetic_images.render import CameraRenderer, finish, point_visibility
from synthetic_images.rig import WALKWAY, default_rig, rig_azimuth
from synthetic_images.scene import SceneError, room, volume_centre
from synthetic_images.session import SessionSpec


@pytest.mark.parametrize("n", [2, 4, 7, 12])
def test_rig_sees_the_volume_with_monotonic_lenses(n):
    rig = default_rig(n, (640, 360), seed=3)
    assert [c.name for c in rig] == [f"cam_{k:02d}" for k in range(n)]
    centre = volume_centre()
    box = centre + np.array(np.meshgrid(*WALKWAY)).reshape(3, -1).T
    for cam in rig:
        k1, k2 = cam.distortion[:2]
        assert -0.3 <= k1 <= -0.1 and abs(cam.distortion[2]) < 2e-3
        # every border pixel inverts (no fold of the radial map inside the image)
        w, h = cam.size
        border = np.concatenate([np.stack([np.arange(w), np.zeros(w)], 1),
                                 np.stack([np.arange(w), np.full(w, h - 1)], 1),
                                 np.stack([np.zeros(h), np.arange(h)], 1)]).astype(float)
        assert np.all(np.isfinite(cam.undistort(border)))
        # the walkway fills the image: its corners reach within 6 % of an edge and overshoot
        # none by more than 1.5 % (the focal length and principal point vary by 3 % and 1 %)
        px = cam.project(box)
        margin = np.minimum(px, [w - 1, h - 1] - px).min(axis=0) / [w, h]
        assert -0.015 < margin.min() < 0.06, (cam.name, margin)
        # on tripods (1.2-2.3 m) 3.8-4.2 m from the volume's axis
        d = cam.center - centre
        assert 1.2 <= d[2] <= 2.3 and 3.8 <= np.hypot(d[0], d[1]) <= 4.2


def test_ring_layout():
    # four cameras: one at each corner of the volume, 45 deg off the walkway (along X)
    assert [rig_azimuth(k, 4) for k in range(4)] == [45.0, 225.0, 135.0, 315.0]
    assert [rig_azimuth(k, 2) for k in range(2)] == [90.0, 270.0]
    assert [rig_azimuth(k, 3) for k in range(3)] == [45.0, 270.0, 135.0]
    centre = volume_centre()
    for n in range(2, 13):
        rig = default_rig(n, (640, 360))
        az = np.degrees([np.arctan2(*(c.center - centre)[[1, 0]]) for c in rig])
        np.testing.assert_allclose(np.mod(az, 360.0), [rig_azimuth(k, n) for k in range(n)], atol=1e-9)
        ring = np.sort(np.mod(az, 360.0))
        gaps = np.diff(np.concatenate([ring, ring[:1] + 360.0]))
        if n >= 4:                      # the board links every camera to its neighbours
            assert gaps.max() <= 90.0 + 1e-9, (n, gaps)
        # even cameras on the +Y side, odd ones on the -Y side of the walkway
        side = np.sign([c.center[1] - centre[1] for c in rig])
        assert np.all(side[::2] > 0) and np.all(side[1::2] < 0)
        # heights alternate round the ring (neighbours differ by 0.15 m or more)
        z = np.array([c.center[2] for c in rig])[np.argsort(np.mod(az, 360.0))]
        if n % 2 == 0:
            assert np.all(np.abs(z - np.roll(z, 1)) > 0.15)


def test_bad_rigs():
    with pytest.raises(SceneError, match="2..12"):
        default_rig(13)
    with pytest.raises(SceneError, match="64 x 48"):
        default_rig(4, (32, 32))


@pytest.fixture(scope="module")
def static_view():
    """The demo's static trial (1280 x 720), frame 0: marker geometry and per-camera truth."""
    spec = SessionSpec()
    trial = spec.trials()[0]
    subject, _, geo = spec.geometry(trial, np.zeros(1))
    cams = spec.rig()
    labels = list(geo.points)
    pos = np.stack([geo.points[lab] for lab in labels], 1)
    nrm = np.stack([geo.normals[lab] for lab in labels], 1)
    caps = (np.stack([c[1] for c in geo.capsules], 1), np.stack([c[2] for c in geo.capsules], 1),
            np.array([c[3] for c in geo.capsules]))
    plates = (np.stack([p[1] for p in geo.plates], 1), np.array([p[2].extent for p in geo.plates]))
    vis = [point_visibility(cam, pos, normals=nrm, owners=[geo.owners[lab] for lab in labels],
                            capsules=caps, plates=plates)["visible"][0] for cam in cams]
    return spec, subject, geo, cams, labels, np.array(vis)


def _needed(subject):
    """Every tag the default model's static calibration needs: landmarks and clusters."""
    model = load_model()
    return [*model.landmarks, *model.cluster_markers]


def test_static_trial_shows_every_landmark_whole_to_two_cameras(static_view):
    """Renderer truth: each tag the model needs has its centre and four corners visible to 2+
    cameras, at under 65 deg from face-on and 16 px or more (the square root of its area)."""
    _, subject, geo, cams, labels, vis = static_view
    for lab in _needed(subject):
        idx = [labels.index(lab)] + [labels.index(f"{lab}_c{q}") for q in range(4)]
        good = []
        for k, cam in enumerate(cams):
            sight = cam.center - geo.points[lab][0]
            oblique = np.degrees(np.arccos(geo.normals[lab][0] @ sight / np.linalg.norm(sight)))
            uv = cam.project(np.stack([geo.points[f"{lab}_c{q}"][0] for q in range(4)]))
            d1, d2 = uv[2] - uv[0], uv[3] - uv[1]
            side = np.sqrt(abs(d1[0] * d2[1] - d1[1] * d2[0]) / 2)
            good.append(vis[k, idx].all() and oblique < 65.0 and side >= 16.0)
        assert sum(good) >= 2, (lab, good)


def test_static_trial_tags_are_detected_by_two_cameras(static_view):
    """One rendered static frame per camera (the session's noise and blur): every tag the model
    needs is found by detect_aruco in two images or more."""
    from capture.detection import detect_aruco

    spec, subject, geo, cams, _, _ = static_view
    ids = spec.marker_set.ids(subject.landmarks)
    found = {lab: 0 for lab in _needed(subject)}
    for k, cam in enumerate(cams):
        renderer = CameraRenderer(cam, supersample=1, static=room(seed=spec.seed))
        img = finish(renderer.render(geo.objects(0)), rng=np.random.default_rng([0, 2, k, 0]),
                     noise=spec.noise, blur=spec.blur)
        got = set(detect_aruco(img, spec.dictionary).ids.tolist())
        for lab in found:
            found[lab] += ids[lab] in got
    missing = {lab: n for lab, n in found.items() if n < 2}
    assert not missing, missing
