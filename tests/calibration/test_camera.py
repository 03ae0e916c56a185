"""Tests of calibration.camera: the model against OpenCV, its Jacobian, its inverse, validation."""

import dataclasses

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.camera import Camera, CameraError
from kinematics.validation import MarkerlabError

K = np.array([[1000.0, 0.0, 640.0], [0.0, 990.0, 360.0], [0.0, 0.0, 1.0]])
SIZE = (1280, 720)
# Realistic coefficients for every length OpenCV accepts (k1 k2 p1 p2 k3 k4 k5 k6 s1..s4 tx ty).
FULL = np.array([-0.28, 0.09, 0.0012, -0.0008, -0.015, 0.05, 0.01, -0.004,
                 0.002, -0.0005, 0.0015, 0.0003, 0.01, -0.015])
LENGTHS = (0, 4, 5, 8, 12, 14)
FISHEYE = np.array([0.08, -0.02, 0.004, -0.0006])


def posed_camera(distortion, model="pinhole", seed=0):
    rng = np.random.default_rng(seed)
    return Camera("cam", SIZE, K, distortion, rng.normal(0.0, 0.5, 3), [0.2, -0.1, 2.5], model=model)


def points_in_view(camera, n, half_width, seed=1):
    """Lab points whose normalised image coordinates are within +-half_width, depth 0.5-6 m."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 6.0, (n, 1))
    p_cam = np.column_stack([rng.uniform(-half_width, half_width, (n, 2)), np.ones(n)]) * depth
    return (p_cam - camera.translation) @ camera.rotation_matrix


@pytest.mark.parametrize("n", LENGTHS)
def test_project_matches_opencv_for_every_distortion_length(n):
    camera = posed_camera(FULL[:n])
    p_lab = points_in_view(camera, 2000, 0.7)
    ours = camera.project(p_lab)
    theirs = cv2.projectPoints(p_lab, camera.rotation, camera.translation, K,
                               FULL[:n] if n else None)[0][:, 0]
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9)  # float64 round-off only


def test_project_matches_opencv_fisheye():
    camera = posed_camera(FISHEYE, model="fisheye")
    p_lab = points_in_view(camera, 2000, 2.0)       # up to 70 degrees off axis
    ours = camera.project(p_lab)
    theirs = cv2.fisheye.projectPoints(p_lab[None], camera.rotation, camera.translation, K,
                                       FISHEYE)[0][0]
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9)


def test_project_keeps_batch_shape_and_gives_nan_for_nan_and_behind():
    camera = Camera("c", SIZE, K, FULL[:5], [0, 0, 0], [0, 0, 0])
    p = np.array([[[0.1, 0.0, 1.0], [np.nan, 0.0, 1.0]],
                  [[0.1, 0.0, -1.0], [0.2, 0.1, 0.0]]])
    px, J = camera.project(p, return_jacobian=True)
    assert px.shape == (2, 2, 2) and J.shape == (2, 2, 2, 3)
    assert np.all(np.isfinite(px[0, 0])) and np.all(np.isfinite(J[0, 0]))
    assert np.all(np.isnan(px[0, 1])) and np.all(np.isnan(px[1])) and np.all(np.isnan(J[1]))


@pytest.mark.parametrize(("distortion", "model"),
                         [(FULL[:n], "pinhole") for n in LENGTHS] + [(FISHEYE, "fisheye")])
def test_jacobian_matches_finite_differences(distortion, model):
    camera = posed_camera(distortion, model=model)
    p_lab = points_in_view(camera, 300, 0.7)
    _, J = camera.project(p_lab, return_jacobian=True)
    h = 1e-6  # metres; central differences have O(h^2) truncation, ~1e-7 px/m here
    numeric = np.stack([(camera.project(p_lab + h * e) - camera.project(p_lab - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(J, numeric, rtol=1e-6, atol=1e-4)  # px/m; |J| ~ 1e2-1e3


def test_fisheye_jacobian_on_the_optical_axis():
    camera = Camera("f", SIZE, K, FISHEYE, [0, 0, 0], [0, 0, 0], model="fisheye")
    _, J = camera.project([0.0, 0.0, 2.0], return_jacobian=True)
    np.testing.assert_allclose(J, [[500.0, 0, 0], [0, 495.0, 0]], atol=1e-9)  # fx/z, fy/z


def wide_lens_grid():
    # k1 = -0.4: undistorted corners sit at r = 1.12, cv2.undistortPoints' default 5 iterations
    # are 7 px off there.
    camera = Camera("wide", SIZE, [[1000, 0, 640], [0, 1000, 360], [0, 0, 1]],
                    [-0.4, 0.1, 0.001, -0.001, 0.0], [0, 0, 0], [0, 0, 0])
    u, v = np.meshgrid(np.linspace(-0.5, SIZE[0] - 0.5, 129), np.linspace(-0.5, SIZE[1] - 0.5, 73))
    return camera, np.stack([u, v], axis=-1)


def test_undistort_round_trips_over_the_whole_image_of_a_wide_lens():
    camera, px = wide_lens_grid()
    xy = camera.undistort(px)
    assert xy.shape == px.shape and np.all(np.isfinite(xy))
    back = camera.project(np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1))
    np.testing.assert_allclose(back, px, rtol=0, atol=1e-9)


def test_undistort_agrees_with_opencv_run_to_convergence():
    camera, px = wide_lens_grid()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-12)
    theirs = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.matrix, camera.distortion,
                                 criteria=criteria).reshape(px.shape)
    np.testing.assert_allclose(camera.undistort(px), theirs, rtol=0, atol=1e-11)  # ~1e-8 px


@pytest.mark.parametrize(("distortion", "model"),
                         [(FULL[:n], "pinhole") for n in LENGTHS] + [(FISHEYE, "fisheye")])
def test_undistort_inverts_project(distortion, model):
    camera = posed_camera(distortion, model=model)
    half = 2.0 if model == "fisheye" else 0.7
    p_lab = points_in_view(camera, 2000, half)
    p_cam = p_lab @ camera.rotation_matrix.T + camera.translation
    xy = camera.undistort(camera.project(p_lab))
    np.testing.assert_allclose(xy, p_cam[:, :2] / p_cam[:, 2:], rtol=0, atol=1e-12)


def test_undistort_nan_in_nan_out_and_beyond_the_fold_is_nan():
    camera = Camera("c", SIZE, K, [-0.4, 0.0, 0.0, 0.0], [0, 0, 0], [0, 0, 0])
    # r_d = r (1 - 0.4 r^2) peaks at 0.609: a pixel at r_d = 0.8 has no preimage.
    xy = camera.undistort([[np.nan, 10.0], [640.0 + 800.0, 360.0], [700.0, 400.0]])
    assert np.all(np.isnan(xy[:2])) and np.all(np.isfinite(xy[2]))


def test_backproject_gives_unit_rays_through_the_pixels():
    camera = posed_camera(FULL[:8])
    p_lab = points_in_view(camera, 500, 0.6)
    rays = camera.backproject(camera.project(p_lab))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-14)
    to_point = p_lab - camera.center
    to_point /= np.linalg.norm(to_point, axis=-1, keepdims=True)
    np.testing.assert_allclose(rays, to_point, atol=1e-12)  # directions, unitless


def test_pose_properties():
    camera = posed_camera(FULL[:5])
    R = camera.rotation_matrix
    np.testing.assert_allclose(R, cv2.Rodrigues(camera.rotation)[0], atol=1e-15)
    np.testing.assert_allclose(camera.T_cam_lab[:3, :3], R)
    np.testing.assert_allclose(camera.T_cam_lab[:3, 3], camera.translation)
    np.testing.assert_array_equal(camera.T_cam_lab[3], [0, 0, 0, 1])
    np.testing.assert_allclose(R @ camera.center + camera.translation, 0, atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(rvec=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       tvec=st.lists(st.floats(-5.0, 5.0), min_size=3, max_size=3))
def test_from_T_cam_lab_round_trips(rvec, tvec):
    camera = Camera("c", SIZE, K, (), rvec, tvec)
    again = Camera.from_T_cam_lab("c", SIZE, K, (), camera.T_cam_lab)
    np.testing.assert_allclose(again.T_cam_lab, camera.T_cam_lab, atol=1e-12)


def test_look_at_centres_the_target_with_up_at_the_top():
    camera = Camera.look_at("c", SIZE, K, eye=[3.0, -2.0, 1.5], target=[0.0, 0.0, 0.8])
    np.testing.assert_allclose(camera.center, [3.0, -2.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(camera.project([0.0, 0.0, 0.8]), [640.0, 360.0], atol=1e-9)
    above = camera.project([0.0, 0.0, 1.2])
    assert above[1] < 360.0 and abs(above[0] - 640.0) < 1e-6   # lab up is image up


def test_arrays_are_read_only_float64_and_replace_validates():
    camera = Camera("c", [1280, 720], K.astype(int), [0, 0, 0, 0, 0], [0, 0, 0], [0, 0, 1])
    assert camera.size == (1280, 720)
    for name in ("matrix", "distortion", "rotation", "translation", "rotation_matrix", "T_cam_lab",
                 "center"):
        array = getattr(camera, name)
        assert array.dtype == np.float64
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        camera.name = "other"
    moved = camera.replace(translation=[0, 0, 2])
    assert moved.translation[2] == 2 and camera.translation[2] == 1
    assert moved != camera and camera == Camera("c", (1280, 720), K, np.zeros(5), [0, 0, 0], [0, 0, 1])
    with pytest.raises(CameraError, match="translation"):
        camera.replace(translation=[0, np.nan, 2])


@pytest.mark.parametrize(("changes", "match"), [
    ({"matrix": np.eye(4)}, r"Expected `matrix` of camera `c` to have shape \(3, 3\), got \(4, 4\)"),
    ({"matrix": [[-1000, 0, 640], [0, 1000, 360], [0, 0, 1]]}, "positive focal lengths"),
    ({"matrix": [[1000, 2, 640], [0, 1000, 360], [0, 0, 1]]}, "Skew is not supported"),
    ({"matrix": [[1000, 0, np.inf], [0, 1000, 360], [0, 0, 1]]}, "finite"),
    ({"distortion": np.zeros(6)}, r"lengths \(0, 4, 5, 8, 12, 14\), got shape \(6,\)"),
    ({"distortion": np.zeros(5), "model": "fisheye"}, r"lengths \(4,\)"),
    ({"distortion": [0.1, np.nan, 0, 0]}, "finite"),
    ({"rotation": np.eye(3)}, r"Expected `rotation` of camera `c` to have shape \(3,\)"),
    ({"translation": [0, 0]}, "translation"),
    ({"size": (1280.5, 720)}, "two positive integers"),
    ({"size": (1280, 0)}, "two positive integers"),
    ({"size": 1280}, "two positive integers"),
    ({"model": "kannala"}, "model"),
    ({"name": ""}, "name"),
])
def test_bad_parameters_are_rejected_with_a_clear_message(changes, match):
    fields = {"name": "c", "size": SIZE, "matrix": K, "distortion": np.zeros(4),
              "rotation": np.zeros(3), "translation": np.zeros(3)}
    fields.update(changes)
    with pytest.raises(MarkerlabError, match=match):   # CameraError or ShapeError
        Camera(**fields)


def test_opencv_shaped_distortion_and_bad_transforms():
    camera = Camera("c", SIZE, K, np.zeros((1, 5)), np.zeros((3,)), np.zeros(3))
    assert camera.distortion.shape == (5,)
    with pytest.raises(CameraError, match="proper rotation"):
        Camera.from_T_cam_lab("c", SIZE, K, (), np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(CameraError, match="parallel"):
        Camera.look_at("c", SIZE, K, eye=[0, 0, 3], target=[0, 0, 0])
    with pytest.raises(MarkerlabError, match=r"Expected `p_lab` to have shape \(\.\.\., 3\)"):
        camera.project(np.zeros((4, 2)))


def test_in_image_uses_pixel_centre_convention():
    camera = Camera("c", (640, 480), K, (), [0, 0, 0], [0, 0, 0])
    px = [[-0.5, -0.5], [639.5, 479.5], [-0.51, 10.0], [10.0, 479.6], [np.nan, 1.0]]
    assert camera.in_image(px).tolist() == [True, True, False, False, False]


def test_pixel_noise_is_validated_kept_and_compared():
    camera = Camera("c", (1280, 720), K, (), [0, 0, 0], [0, 0, 1])
    assert camera.pixel_noise is None                      # not measured
    noisy = camera.replace(pixel_noise=np.float32(0.25))
    assert type(noisy.pixel_noise) is float and noisy.pixel_noise == 0.25
    assert noisy != camera and noisy == camera.replace(pixel_noise=0.25)
    moved = Camera.from_T_cam_lab("c", (1280, 720), K, (), noisy.T_cam_lab, pixel_noise=0.25)
    assert moved == noisy
    for bad in (0.0, -1.0, float("nan"), float("inf"), "0.3", True):
        with pytest.raises(CameraError, match=r"`pixel_noise` of camera 'c'.*positive number"):
            camera.replace(pixel_noise=bad)
