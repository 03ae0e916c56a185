"""The rig, the board motion and the floor board that defines the lab frame."""

import numpy as np
import pytest

from synthetic_images.render import point_visibility
from synthetic_images.scene import (
    CALIBRATION_BOARD,
    FLOOR_BOARD,
    MarkerSet,
    SceneError,
    board_motion,
    default_rig,
    floor_board_pose,
    volume_centre,
)


@pytest.mark.parametrize("n", [2, 4, 7, 12])
def test_rig_sees_the_volume_with_monotonic_lenses(n):
    rig = default_rig(n, (640, 360), seed=3)
    assert [c.name for c in rig] == [f"cam_{k:02d}" for k in range(n)]
    centre = volume_centre() + [0.0, 0.0, 0.55]
    for cam in rig:
        k1, k2 = cam.distortion[:2]
        assert -0.3 <= k1 <= -0.1 and abs(cam.distortion[2]) < 2e-3
        # every border pixel inverts (no fold of the radial map inside the image)
        w, h = cam.size
        border = np.concatenate([np.stack([np.arange(w), np.zeros(w)], 1),
                                 np.stack([np.arange(w), np.full(w, h - 1)], 1),
                                 np.stack([np.zeros(h), np.arange(h)], 1)]).astype(float)
        assert np.all(np.isfinite(cam.undistort(border)))
        px = cam.project(centre)
        assert np.linalg.norm(px - np.array([w, h]) / 2) < 0.1 * w     # looking at the volume


def test_board_motion_seen_by_two_cameras():
    rig = default_rig(4, (640, 360))
    times = np.linspace(0.0, 30.0, 60, endpoint=False)
    T = board_motion(times, rig, duration=30.0)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    corners = np.einsum("nij,kj->nki", R, CALIBRATION_BOARD.corners_local()) + T[:, None, :3, 3]
    normals = np.broadcast_to(-T[:, None, :3, 2], corners.shape)
    seen = np.array([point_visibility(c, corners, normals=normals)["visible"].mean(axis=1) > 0.5
                     for c in rig])
    assert np.mean(seen.sum(axis=0) >= 2) > 0.7          # most frames: two views or more
    assert np.all(seen.any(axis=1))                      # every camera gets the board
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 0.5                             # smooth: < 0.5 m per 0.5 s


def test_floor_board_defines_the_lab_frame():
    T = floor_board_pose()
    local = FLOOR_BOARD.corners_local()
    lab = local @ T[:3, :3].T + T[:3, 3]
    # outer corner of the first square at the origin; X along the board's x; Z up out of the print
    np.testing.assert_allclose(T[:3, 3], 0.0)
    np.testing.assert_allclose(lab[1] - lab[0], [FLOOR_BOARD.square_length, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(-T[:3, 2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(lab[:, 2], 0.0)
    assert np.all(lab[:, 1] < 0)                        # Y = Z x X: the board lies at -Y


def test_marker_set_ids_and_errors():
    ms = MarkerSet()
    ids = ms.ids(["RASI", "LASI"])
    assert ids["RASI"] == 0 and ids["SAC1"] == 2 and len(set(ids.values())) == len(ids)
    with pytest.raises(SceneError, match="metres"):
        MarkerSet(tag_size=70)
    with pytest.raises(SceneError, match="2..12"):
        default_rig(13)
