"""Identical markers reconstructed from 2D blobs: synthetic walking subject, default 4-camera rig.

Truth comes from tests/capture/spheres_scene.py: each blob knows the marker it was projected
from, so every reconstructed point is either a marker (most of its views are that marker's
blobs, and it lies within 10 mm of it) or a ghost.
"""

from functools import cache

import numpy as np
import pytest

from calibration.rig import CameraRig
from capture.blobs import BlobTable
from capture.correspondence import CorrespondenceError, FramePoints, reconstruct_frames
from capture.triangulation import triangulate
from tests.capture import spheres_scene as S

# 40 identical markers: the walking set with 4-sphere cluster plates, medial malleoli off
FORTY = dict(four_sphere_plates=True, remove=("LMMA", "RMMA"), frames=100)


@cache
def _forty(seed: int = 0, noise: float = 0.3, dropout: float = 0.03, groups: bool = False):
    scene = S.sphere_scene(seed=seed, **FORTY)
    rig = S.rig()
    names = ("left", "right", "centre") if groups else ("spheres",)
    g = S.side_groups(scene.labels) if groups else None
    tables, ids = S.observe(rig, scene, noise_px=noise, dropout=dropout, seed=seed, groups=g,
                            group_names=names)
    return scene, rig, tables, ids, reconstruct_frames(rig, tables)


def _scores(scene, tables, ids, pts):
    truth = S.point_truth(pts, ids, scene)
    can = S.reconstructable(tables, ids, scene.n_frames, len(scene.labels))
    got = np.zeros_like(can)
    ok = truth >= 0
    got[pts.frame[ok], truth[ok]] = True
    return truth, (truth < 0).mean(), (can & ~got).sum() / can.sum()


def test_exact_blobs_give_every_marker_and_no_ghost():
    scene, rig, tables, ids, pts = _forty(noise=0.0, dropout=0.0)
    assert len(scene.labels) == 40
    truth, ghosts, missed = _scores(scene, tables, ids, pts)
    assert ghosts == 0 and missed < 0.004           # measured: 0 ghosts, 0.03 % missed
    err = np.linalg.norm(pts.points - scene.positions[pts.frame, truth], axis=1)
    # exact blobs give exact points, but for merged blobs split with 0.25 px error
    exact = err < 1e-6
    assert exact.mean() > 0.95 and np.all(pts.reprojection_error[exact] < 1e-3)


@pytest.mark.parametrize("seed", [0, 1])
def test_ghosts_and_misses_with_40_identical_markers(seed):
    """The issue's figure: 40 identical markers, 4 cameras, 0.3 px noise, body occlusion."""
    scene, rig, tables, ids, pts = _forty(seed)
    truth, ghosts, missed = _scores(scene, tables, ids, pts)
    assert ghosts < 0.005                           # share of points (measured 0.15, 0.23 %)
    assert missed < 0.01                            # share of markers seen twice (0.20, 0.28 %)
    ok = truth >= 0
    err = np.linalg.norm(pts.points[ok] - scene.positions[pts.frame[ok], truth[ok]], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 1.2e-3      # metres (measured 1.02, 1.05 mm)
    # the points are what the triangulation makes of their views
    obs = np.full((len(rig), len(pts), 2), np.nan)
    for c, t in enumerate(tables):
        has = pts.views[:, c] >= 0
        obs[c, has] = t.centres[pts.views[has, c]]
    ref = triangulate(rig, obs, pixel_noise=0.3, outlier_threshold=None)
    np.testing.assert_allclose(pts.points, ref.points, atol=1e-7)


def test_each_blob_is_used_once():
    scene, rig, tables, ids, pts = _forty(1)
    for c in range(len(rig)):
        v = pts.views[:, c]
        v = v[v >= 0]
        assert len(np.unique(v)) == len(v)
        np.testing.assert_array_equal(tables[c].frame[pts.views[pts.views[:, c] >= 0, c]],
                                      pts.frame[pts.views[:, c] >= 0])
    assert np.all(pts.n_views == (pts.views >= 0).sum(axis=1)) and pts.n_views.min() >= 2
    assert np.all(np.diff(pts.frame) >= 0)


def test_colour_groups_are_matched_apart():
    scene, rig, tables, ids, pts = _forty(0, groups=True)
    assert pts.groups == ("left", "right", "centre")
    for c, t in enumerate(tables):
        has = pts.views[:, c] >= 0
        np.testing.assert_array_equal(t.group[pts.views[has, c]], pts.group[has])
    truth, ghosts, missed = _scores(scene, tables, ids, pts)
    np.testing.assert_array_equal(pts.group[truth >= 0], S.side_groups(scene.labels)[truth[truth >= 0]])
    one = _forty(0)
    _, ghosts_one, _ = _scores(one[0], one[2], one[3], one[4])
    assert ghosts <= ghosts_one and missed < 0.01


def test_spurious_blobs_add_ghosts():
    """Two stray reflections per image near the subject: more ghosts (short-lived: see
    test_tracking3d.py), and a few markers lose a view to them."""
    scene = S.sphere_scene(seed=2, **FORTY)
    rig = S.rig()
    tables, ids = S.observe(rig, scene, spurious=2.0, seed=2)
    pts = reconstruct_frames(rig, tables)
    truth, ghosts, missed = _scores(scene, tables, ids, pts)
    assert 0.005 < ghosts < 0.03 and missed < 0.02   # measured 1.1 % ghosts, 0.8 % missed


def test_a_marker_behind_another_is_found_from_its_other_views():
    """Marker A is seen by cameras 0 and 1 only: camera 2 sees marker B in front of it, on the
    same line of sight, so B's blob is where A would project. A's pair of views is supported by
    B's blob in camera 2; B's own point takes that blob, and A is reconstructed from its pair."""
    rig = S.rig()
    B = np.array([0.3, -0.2, 1.0])
    A = B + 0.15 * (B - rig[2].center) / np.linalg.norm(B - rig[2].center)   # behind B for cam 2
    assert np.linalg.norm(rig[2].project(A) - rig[2].project(B)) < 1e-6
    tables = []
    for c, cam in enumerate(rig):
        pts = [B] + ([A] if c in (0, 1) else [])
        tables.append(BlobTable(np.zeros(len(pts), np.int64), cam.project(np.array(pts)), n_frames=1))
    got = reconstruct_frames(rig, tables)
    assert len(got) == 2
    d = np.linalg.norm(got.points[:, None] - np.array([A, B])[None], axis=-1)
    assert d.min(axis=0).max() < 1e-6                              # both, exact
    np.testing.assert_array_equal(np.sort(got.n_views), [2, 4])


def test_a_sliver_of_a_hidden_sphere_is_not_a_view():
    """A sphere seen whole by cameras 0 and 1, and by camera 2 only as a sliver past the limb
    hiding it (a blob a third of its size, 2 px off its centre): with the spheres' radius known
    the sliver is refused, and the point is the two whole views'."""
    rig = S.rig()
    A = np.array([0.3, -0.2, 1.0])
    radius = 0.0125
    tables = []
    for c, cam in enumerate(rig):
        z = A @ cam.rotation_matrix[2] + cam.translation[2]
        r_px = 0.5 * (cam.matrix[0, 0] + cam.matrix[1, 1]) * radius / z
        uv = cam.project(A[None]) + ([[2.0, 0.0]] if c == 2 else 0.0)
        tables.append(BlobTable(np.zeros(1, np.int64), uv, radii=np.array([r_px / 3 if c == 2 else r_px]),
                                n_frames=1) if c < 3 else BlobTable(np.zeros(0, np.int64), np.zeros((0, 2)),
                                                                    n_frames=1))
    loose = reconstruct_frames(rig, tables)
    sized = reconstruct_frames(rig, tables, sphere_radius=radius)
    assert loose.n_views[0] == 3 and np.linalg.norm(loose.points[0] - A) > 1e-3    # pulled by the sliver
    assert sized.n_views[0] == 2 and np.linalg.norm(sized.points[0] - A) < 1e-6
    np.testing.assert_array_equal(sized.views[0] >= 0, [True, True, False, False])


def test_residuals_are_ray_distances():
    scene, rig, tables, ids, pts = _forty(0)
    k = np.argmax(pts.n_views)
    p = pts.points[k]
    d2 = []
    for c, cam in enumerate(rig):
        if pts.views[k, c] >= 0:
            ray = cam.backproject(tables[c].centres[pts.views[k, c]])
            ray = ray / np.linalg.norm(ray)
            q = p - cam.center
            d2.append(q @ q - (q @ ray) ** 2)
    np.testing.assert_allclose(pts.residual[k], np.sqrt(np.mean(d2)), rtol=0.05)


def test_frame_points_select_and_slices():
    _, _, _, _, pts = _forty(0)
    s = pts.frame_slices()
    assert s[0] == 0 and s[-1] == len(pts) and len(s) == pts.n_frames + 1
    sub = pts.select(pts.n_views >= 3)
    assert len(sub) == int((pts.n_views >= 3).sum()) and sub.cameras == pts.cameras
    direct = FramePoints.from_arrays([2, 0, 1], np.eye(3), n_frames=4)
    np.testing.assert_array_equal(direct.frame, [0, 1, 2])
    assert direct.n_frames == 4


def test_bad_input():
    rig = S.rig(2)
    t = BlobTable(np.array([0]), np.array([[1.0, 2.0]]))
    with pytest.raises(CorrespondenceError, match="one BlobTable per camera"):
        reconstruct_frames(rig, [t])
    with pytest.raises(CorrespondenceError, match="CameraRig"):
        reconstruct_frames(list(rig), [t, t])
    other = BlobTable(np.array([0]), np.array([[1.0, 2.0]]), groups=("red",))
    with pytest.raises(CorrespondenceError, match="same colour groups"):
        reconstruct_frames(rig, [t, other])
    with pytest.raises(CorrespondenceError, match="epipolar_px"):
        reconstruct_frames(rig, [t, t], epipolar_px=0.0)
    assert isinstance(rig, CameraRig)
