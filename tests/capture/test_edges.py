"""Edge-fitted tag corners against exact renders (true corners known to 1e-12 px)."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.edges import EdgeRefineSettings, refine_tag_corners
from synthetic_images.exact import (
    homography_to,
    random_tag_corners,
    render_tags,
    tag_bits,
    tag_corners,
)

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)


def _opencv(img, refine):
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = refine
    p.detectInvertedMarker = True
    corners, ids, _ = cv2.aruco.ArucoDetector(DICT, p).detectMarkers(img)
    assert ids is not None, "the test render must be detectable"
    return ids.ravel(), np.asarray(corners, float).reshape(-1, 4, 2)


def _scene(rng, width, n=12, noise=2.0, inverted=False, tilt=0.35):
    """n tags of about `width` px on a grid, tilted up to `tilt` rad, grey 30..221, Gaussian noise."""
    cell = int(3 * width)
    cols = 4
    size = (cols * cell, -(-n // cols) * cell)
    tags, truth = [], []
    for i in range(n):
        centre = ((i % cols + 0.5) * cell + rng.uniform(-1, 1), (i // cols + 0.5) * cell + rng.uniform(-1, 1))
        H = homography_to(random_tag_corners(rng, centre, width * rng.uniform(1.0, 1.2), tilt=tilt))
        bits = tag_bits(DICT, i)
        tags.append((~bits if inverted else bits, H))
        truth.append(tag_corners(H))
    bg = 0.0 if inverted else 255.0
    img = render_tags(size, tags, background=bg)
    img = img * 0.75 + 30 + rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), np.array(truth)


def _errors(found_ids, found, truth):
    return found - truth[found_ids]


def _radial_bias(err, truth_of_found):
    centre = truth_of_found.mean(1, keepdims=True)
    u = truth_of_found - centre
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return (err * u).sum(-1).mean()        # > 0: outward


@pytest.mark.parametrize("width,tilt", [(20, 0.35), (30, 0.35), (50, 0.35), (80, 0.35), (30, 0.7)])
def test_edge_fit_accuracy_and_bias_on_rendered_tags(width, tilt):
    rng = np.random.default_rng(width)
    img, truth = _scene(rng, width, tilt=tilt)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    assert len(ids) == len(truth)
    refined = refine_tag_corners(img, raw, 6)
    err = _errors(ids, refined, truth)
    rms = np.sqrt((err ** 2).sum(-1).mean())
    assert rms <= 0.08                            # the accuracy target (px RMS)
    assert abs(_radial_bias(err, truth[ids])) < 0.02   # no inward/outward bias (px)
    assert np.abs(err.reshape(-1, 2).mean(0)).max() < 0.02
    # OpenCV's own sub-pixel step on the same image is several times worse
    ids_s, sub = _opencv(img, cv2.aruco.CORNER_REFINE_SUBPIX)
    rms_sub = np.sqrt((_errors(ids_s, sub, truth) ** 2).sum(-1).mean())
    assert rms_sub > 2 * rms


def test_inverted_tags_are_refined_too():
    rng = np.random.default_rng(7)
    img, truth = _scene(rng, 30, n=4, inverted=True)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    assert len(ids) == 4
    err = _errors(ids, refine_tag_corners(img, raw, 6), truth)
    assert np.sqrt((err ** 2).sum(-1).mean()) <= 0.08


def test_refinement_does_not_depend_on_the_initial_corners():
    rng = np.random.default_rng(3)
    img, truth = _scene(rng, 40, n=4, noise=1.0)
    start = truth + rng.uniform(-1.0, 1.0, truth.shape)        # 1 px off in each coordinate
    err = refine_tag_corners(img, start, 6) - truth
    assert np.sqrt((err ** 2).sum(-1).mean()) <= 0.08


def test_low_contrast_or_empty_input_keeps_initial_corners():
    flat = np.full((100, 100), 128, np.uint8)
    start = np.array([[[30.0, 30], [70, 30], [70, 70], [30, 70]]])
    np.testing.assert_array_equal(refine_tag_corners(flat, start, 6), start)
    assert refine_tag_corners(flat, np.zeros((0, 4, 2)), 6).shape == (0, 4, 2)


def test_float_image_gives_the_same_corners_as_uint8():
    rng = np.random.default_rng(11)
    img, truth = _scene(rng, 30, n=4)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    a = refine_tag_corners(img, raw, 6)
    b = refine_tag_corners(img.astype(np.float64), raw, 6)
    np.testing.assert_allclose(a, b, atol=0.02)   # 8-bit remap rounds each sample to a grey level


def test_more_samples_do_not_change_the_answer_much():
    rng = np.random.default_rng(5)
    img, truth = _scene(rng, 60, n=4)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    dense = refine_tag_corners(img, raw, 6, settings=EdgeRefineSettings(n_along=60, n_across=17, max_window_px=4))
    err = dense - truth[ids]
    assert np.sqrt((err ** 2).sum(-1).mean()) <= 0.05


class _CvCamera:
    """A pinhole camera with OpenCV distortion at the lab origin, written with cv2 only."""

    def __init__(self, K, dist):
        self.matrix = np.asarray(K, float)
        self.distortion = np.asarray(dist, float)
        self.T_cam_lab = np.eye(4)

    def undistort(self, px):
        px = np.asarray(px, float)
        out = cv2.undistortPoints(px.reshape(-1, 1, 2), self.matrix, self.distortion, None, None,
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
        return out.reshape(px.shape)

    def project(self, p_lab):
        p = np.asarray(p_lab, float)
        out, _ = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.matrix, self.distortion)
        return out.reshape(p.shape[:-1] + (2,))

    def from_plane(self, xy):
        xy = np.asarray(xy, float)
        return self.project(np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1))


def _distorted_scene(rng, camera, width_px, n=6):
    f = camera.matrix[0, 0]
    size = (640, 480)
    tags, truth = [], []
    for i in range(n):
        # tags towards the image edges, where a strong barrel lens bends their sides most
        centre_px = np.array([80 + (i % 3) * 240, 90 + (i // 3) * 300]) + rng.uniform(-5, 5, 2)
        c_px = random_tag_corners(rng, centre_px, width_px, tilt=0.3)
        c_plane = (c_px - camera.matrix[:2, 2]) / f        # plane coordinates of an undistorted view
        H = homography_to(c_plane)
        tags.append((tag_bits(DICT, i), H))
        truth.append(tag_corners(H, camera.from_plane))
    img = render_tags(size, tags, to_plane=camera.undistort, from_plane=camera.from_plane)
    img = img * 0.75 + 30 + rng.normal(0, 1.5, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), np.array(truth)


def test_with_lens_distortion_lines_are_fitted_in_undistorted_coordinates():
    rng = np.random.default_rng(21)
    camera = _CvCamera([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]], [-0.35, 0.15, 0, 0, 0])
    img, truth = _distorted_scene(rng, camera, 70)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    assert len(ids) == len(truth)
    with_camera = refine_tag_corners(img, raw, 6, camera=camera) - truth[ids]
    without = refine_tag_corners(img, raw, 6) - truth[ids]
    rms_with = np.sqrt((with_camera ** 2).sum(-1).mean())
    rms_without = np.sqrt((without ** 2).sum(-1).mean())
    assert rms_with <= 0.08
    assert rms_without > 1.5 * rms_with          # straight lines in the image are measurably wrong


def test_with_the_calibration_camera_model():
    camera_mod = pytest.importorskip("calibration.camera")
    try:
        camera = camera_mod.Camera("c", (640, 480), [[400.0, 0, 320], [0, 400, 240], [0, 0, 1]],
                                   [-0.35, 0.15, 0, 0, 0], [0.1, -0.2, 0.05], [0.1, 0.0, 2.0])
    except Exception as exc:   # the camera model is still being written
        pytest.skip(f"calibration.camera.Camera not usable yet: {exc}")
    ref = _CvCamera(camera.matrix, camera.distortion)
    rng = np.random.default_rng(22)
    img, truth = _distorted_scene(rng, ref, 70)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    err = refine_tag_corners(img, raw, 6, camera=camera) - truth[ids]
    assert np.sqrt((err ** 2).sum(-1).mean()) <= 0.08


def test_compiled_kernel_agrees_with_the_array_code():
    pytest.importorskip("numba")
    rng = np.random.default_rng(8)
    img, truth = _scene(rng, 30, n=8)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    fast = refine_tag_corners(img, raw, 6)
    ref = refine_tag_corners(img, raw, 6, backend="numpy")
    # the array code samples through cv2.remap (1/32 px weights, 8-bit rounding), the kernel exactly
    np.testing.assert_allclose(fast, ref, atol=0.02)
    assert np.sqrt(((ref - truth[ids]) ** 2).sum(-1).mean()) <= 0.08


def test_bad_settings():
    from kinematics.validation import MarkerlabError

    with pytest.raises(MarkerlabError, match="n_along >= 4"):
        EdgeRefineSettings(n_along=2)
    with pytest.raises(MarkerlabError, match="min_window_px <= max_window_px"):
        EdgeRefineSettings(min_window_px=3.0, max_window_px=2.0)


@settings(max_examples=15, deadline=None)
@given(st.floats(22, 70), st.floats(-np.pi, np.pi), st.floats(0.0, 0.6), st.integers(0, 2 ** 32 - 1))
def test_any_pose_is_refined(width, rotation, tilt, seed):
    rng = np.random.default_rng(seed)
    size = int(3 * width)
    c = random_tag_corners(rng, (size / 2 + rng.uniform(-0.5, 0.5), size / 2 + rng.uniform(-0.5, 0.5)),
                           width, tilt=tilt, rotation=rotation)
    H = homography_to(c)
    img = render_tags((size, size), [(tag_bits(DICT, 7), H)], supersample=6)
    img = np.clip(np.rint(img * 0.75 + 30 + rng.normal(0, 2.0, img.shape)), 0, 255).astype(np.uint8)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    err = refine_tag_corners(img, raw, 6) - tag_corners(H)
    # no pose breaks the fit: the worst corner of a single small, nearly axis-aligned tag can reach
    # 0.2 px (its edge points share one sub-pixel phase); the RMS over poses is tested above
    assert np.linalg.norm(err, axis=-1).max() < 0.3


def test_far_off_initial_corners_are_retried_from_cornersubpix():
    """A pose found by hypothesis where OpenCV's polygon corners are up to 2.9 px off (a 34 px
    tag): a side lies outside its window, so the fit restarts from cornerSubPix corners."""
    rng = np.random.default_rng(67108865)
    c = random_tag_corners(rng, (51 + rng.uniform(-0.5, 0.5), 51 + rng.uniform(-0.5, 0.5)), 34.0,
                           tilt=0.25, rotation=0.02)
    H = homography_to(c)
    img = render_tags((102, 102), [(tag_bits(DICT, 7), H)], supersample=6)
    img = np.clip(np.rint(img * 0.75 + 30 + rng.normal(0, 2.0, img.shape)), 0, 255).astype(np.uint8)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    assert np.linalg.norm(raw - tag_corners(H), axis=-1).max() > 2.5
    for backend in ("auto", "numpy"):
        err = refine_tag_corners(img, raw, 6, backend=backend) - tag_corners(H)
        assert np.linalg.norm(err, axis=-1).max() < 0.15


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_a_failed_tag_reaching_outside_the_image_keeps_its_corners(backend):
    """A tag cut by the image border whose fit fails is not retried from cornerSubPix (which
    needs its start inside the image): it keeps its initial corners."""
    flat = np.full((120, 160), 128, np.uint8)
    corners = np.array([[[-20.0, 10.0], [40.0, 12.0], [42.0, 70.0], [-18.0, 68.0]],
                        [[60.0, 20.0], [100.0, 20.0], [100.0, 60.0], [60.0, 60.0]]])
    out = refine_tag_corners(flat, corners, 6, backend=backend)
    np.testing.assert_array_equal(out, corners)


def test_compiled_kernel_with_a_lens_agrees_with_the_array_code():
    """With a polynomial lens the compiled kernel fits in undistorted coordinates too."""
    pytest.importorskip("numba")
    from calibration.camera import Camera

    camera = Camera("c", (640, 480), [[400.0, 0, 320], [0, 400, 240], [0, 0, 1]],
                    [-0.35, 0.15, 0.001, -0.002, 0.01], [0.1, -0.2, 0.05], [0.1, 0.0, 2.0])
    img, truth = _distorted_scene(np.random.default_rng(23), _CvCamera(camera.matrix,
                                                                        camera.distortion), 70)
    ids, raw = _opencv(img, cv2.aruco.CORNER_REFINE_NONE)
    fast = refine_tag_corners(img, raw, 6, camera=camera)
    ref = refine_tag_corners(img, raw, 6, camera=camera, backend="numpy")
    np.testing.assert_allclose(fast, ref, atol=0.02)
    assert np.sqrt(((fast - truth[ids]) ** 2).sum(-1).mean()) <= 0.08
    # a lens the kernel does not handle (rational, 8 coefficients) goes through the array code
    rational = Camera("r", (640, 480), camera.matrix, list(camera.distortion) + [0.0, 0.0, 0.0],
                      camera.rotation, camera.translation)
    np.testing.assert_allclose(refine_tag_corners(img, raw, 6, camera=rational), fast, atol=0.02)
