"""The board motion, the floor board that defines the lab frame, and the marker set (the rig:
test_rig.py)."""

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
)


@pytest.mark.parametrize("n", [3, 4])
def test_board_motion_shows_every_camera_the_board_over_its_image(n):
    """60 frames over 30 s, 640 x 480, the sessions' rig: with three cameras too (cam_01 alone
    on its side of the walkway), every camera gets the board in a third of the frames or more,
    large enough to detect, over its whole image, often tilted; neighbours share views."""
    w, h = 640, 480
    rig = default_rig(n, (w, h))
    times = np.linspace(0.0, 30.0, 60, endpoint=False)
    T = board_motion(times, rig, duration=30.0)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    corners = np.einsum("nij,kj->nki", R, CALIBRATION_BOARD.corners_local()) + T[:, None, :3, 3]
    normals = np.broadcast_to(-T[:, None, :3, 2], corners.shape)
    vis = [point_visibility(c, corners, normals=normals) for c in rig]
    seen = np.array([v["visible"].mean(axis=1) > 0.5 for v in vis])
    nx, ny = CALIBRATION_BOARD.squares[0] - 1, CALIBRATION_BOARD.squares[1] - 1
    for cam, v, s in zip(rig, vis, seen):
        assert s.sum() >= 20, cam.name
        # squares of 15 px or more in most views (the views shared by two cameras 90 deg apart
        # are ~4 m from them; those shown to one camera alone are 30-40 px)
        uv = v["uv"][s].reshape(-1, ny, nx, 2)
        square = np.linalg.norm(np.diff(uv, axis=2), axis=-1).mean(axis=(1, 2))
        assert np.median(square) > 15.0, (cam.name, square)
        # corners in every cell of a 4 x 4 grid over the image (the lens model needs them all)
        pts = v["uv"][s][v["visible"][s]]
        cells = set(zip((pts[:, 0] * 4 // w).astype(int), (pts[:, 1] * 4 // h).astype(int)))
        assert len(cells & {(i, j) for i in range(4) for j in range(4)}) == 16, (cam.name, cells)
        # tilted views (> 25 deg from facing the camera) for the focal length
        to = cam.center - corners[s].mean(axis=1)
        to /= np.linalg.norm(to, axis=1, keepdims=True)
        tilt = np.degrees(np.arccos(np.sum(-T[s, :3, 2] * to, axis=1)))
        assert (tilt > 25.0).sum() >= 10, (cam.name, tilt)
    # cameras less than 100 deg apart share views (three: cam_00 and cam_02; four: each
    # with both neighbours, 90 deg away)
    for a, b in [(0, 2)] if n == 3 else [(0, 2), (2, 1), (1, 3), (3, 0)]:
        assert (seen[a] & seen[b]).sum() >= 5, (a, b)
    # carried at a brisk walk round the 9 m ring: under 1.2 m per 0.5 s (the board's centre)
    centre = T[:, :3, 3] + R @ np.array([*CALIBRATION_BOARD.size, 0.0]) / 2
    assert np.linalg.norm(np.diff(centre, axis=0), axis=1).max() < 1.2
    assert 0.3 < centre[:, 2].min() and centre[:, 2].max() < 2.0      # held at 0.3-2 m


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
