"""Tests of calibration.simulation: simulated detections against OpenCV's projection."""

import cv2
import numpy as np

from calibration.simulation import (
    VOLUME_CENTRE,
    board_views,
    grid_points,
    ring_of_cameras,
    unposed_guess,
)


def test_ring_of_cameras_looks_at_the_volume_centre():
    cams = ring_of_cameras(np.random.default_rng(0), n_cams=5, radius=2.0)
    assert [c.name for c in cams] == ["cam0", "cam1", "cam2", "cam3", "cam4"]
    for cam in cams:
        assert abs(np.hypot(*cam.center[:2]) - 2.0) < 1e-9                 # on the circle
        assert 1.4 <= cam.center[2] <= 1.8
        # the volume's centre is on the optical axis: it projects to the principal point
        np.testing.assert_allclose(cam.project(np.array(VOLUME_CENTRE)), cam.matrix[:2, 2],
                                   atol=1e-9)
    start = unposed_guess(cams[0])
    np.testing.assert_allclose(np.diag(start.matrix)[:2] / np.diag(cams[0].matrix)[:2],
                               [1.01, 0.99])
    np.testing.assert_allclose(start.matrix[:2, 2] - cams[0].matrix[:2, 2], [2.5, -2.0])
    np.testing.assert_allclose(start.distortion, 0.8 * cams[0].distortion)
    assert not start.rotation.any() and not start.translation.any()


def test_simulated_views_are_opencv_projections():
    rng = np.random.default_rng(3)
    cams = ring_of_cameras(rng)
    obj = grid_points(6, 4, 0.04)
    np.testing.assert_allclose(obj[1] - obj[0], [0.04, 0, 0])                # x fastest
    np.testing.assert_allclose(obj[6] - obj[0], [0, 0.04, 0])
    img, T = board_views(cams, obj, 30, rng, noise=0.0)
    assert img.shape == (4, 30, 24, 2) and T.shape == (30, 4, 4)
    seen = np.isfinite(img[..., 0])
    assert 0.2 < seen.mean() < 0.9                           # boards face some cameras only
    for c, cam in enumerate(cams):
        for f in np.flatnonzero(seen[c].any(axis=1)):
            T_cam_board = cam.T_cam_lab @ T[f]
            px, _ = cv2.projectPoints(obj, cv2.Rodrigues(T_cam_board[:3, :3])[0],
                                      T_cam_board[:3, 3], cam.matrix, cam.distortion)
            # noise-free: OpenCV's projection (float32 inside) to 1e-6 px
            np.testing.assert_allclose(img[c, f][seen[c, f]], px[:, 0][seen[c, f]], atol=1e-6)
            # seen: inside the image, the printed face (-z) within 70 degrees of the camera
            to_cam = cam.center - T[f, :3, 3]
            assert to_cam @ -T[f, :3, 2] > np.cos(np.deg2rad(70)) * np.linalg.norm(to_cam)
    # a seed gives the same board motion; the noise is Gaussian with the sigma asked for
    exact, T5 = board_views(cams, obj, 60, np.random.default_rng(5), noise=0.0)
    noisy, T5_again = board_views(cams, obj, 60, np.random.default_rng(5), noise=0.5)
    np.testing.assert_array_equal(T5, T5_again)
    err = (noisy - exact)[np.isfinite(noisy - exact)]
    assert err.size > 2000
    assert abs(err.std() - 0.5) < 0.05 and abs(err.mean()) < 0.05  # sampling error ~0.01 px
