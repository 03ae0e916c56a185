"""Whole-pattern fits of small tags against exact renders (true corners known to 1e-12 px) and
real photos."""

import cv2
import numpy as np
import pytest

from capture.detection import DetectionError, TagDetector
from capture.edges import refine_tag_corners
from capture.tag_pattern import fit_tag_patterns, tag_pattern
from synthetic_images.exact import (
    homography_to,
    random_tag_corners,
    render_tags,
    tag_bits,
    tag_corners,
)
from tests.data import shared_data

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def _scene(rng, widths, ids, *, blur=0.6, noise=2.0, inverted=False, surround=110.0, tilt=0.35):
    """Tags of the given widths (px) and ids on a grid, each with a one-module quiet zone on a
    grey surround, blurred (Gaussian, px) and noisy (grey levels); `inverted`: light on dark,
    with a dark quiet zone."""
    cell = int(2.2 * max(widths)) + 8
    cols = 8
    size = (cols * cell, -(-len(ids) // cols) * cell)
    tags, truth = [], []
    for i, (w, tag_id) in enumerate(zip(widths, ids)):
        centre = ((i % cols + 0.5) * cell + rng.uniform(-1, 1), (i // cols + 0.5) * cell + rng.uniform(-1, 1))
        H = homography_to(random_tag_corners(rng, centre, w, tilt=tilt))
        bits = tag_bits(DICT, tag_id)
        tags.append((bits, H))
        truth.append(tag_corners(H))
    img = render_tags(size, tags, background=255 - surround if inverted else surround, margin=1 / 6,
                      dark=255.0 if inverted else 0.0, light=0.0 if inverted else 255.0)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur) if blur > 0 else img
    img = img * 0.8 + 20 + rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), np.array(truth)


def _rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_small_tags_lose_the_bias_of_the_code_behind_the_border():
    """The same 8 poses of 13 px tags rendered with 10 different ids: the edge fit's error
    depends on the id (the bits behind each side), the pattern fit's does not."""
    rng = np.random.default_rng(3)
    ids = np.arange(0, 50, 5)
    errors = {"edges": [], "pattern": []}
    for _ in range(8):
        state = rng.bit_generator.state
        per = {"edges": [], "pattern": []}
        for tag_id in ids:
            rng.bit_generator.state = state                  # the same pose, another id
            img, truth = _scene(rng, [13.0], [tag_id], noise=1.0)
            start = refine_tag_corners(img, truth + 0.2, 4)
            fitted, sigma = fit_tag_patterns(img, start, tag_pattern(DICT, [tag_id]))
            assert np.isfinite(sigma).all()
            per["edges"].append(start[0] - truth[0])
            per["pattern"].append(fitted[0] - truth[0])
        for k in per:
            errors[k].append(per[k])
    for k in errors:
        errors[k] = np.array(errors[k])                      # (pose, id, 4, 2)
    by_id = {k: e - e.mean(axis=1, keepdims=True) for k, e in errors.items()}
    # measured: edges 0.108 px RMS of which 0.100 depends on the id; pattern 0.017 / 0.008
    assert _rms(errors["edges"], 0) > 0.07 and _rms(by_id["edges"], 0) > 0.06
    assert _rms(errors["pattern"], 0) < 0.03
    assert _rms(by_id["pattern"], 0) < 0.015


@pytest.mark.parametrize("width,blur,noise,limit", [(10, 0.6, 2, 0.06), (13, 0.6, 8, 0.05),
                                                    (16, 0.3, 2, 0.03), (22, 1.0, 2, 0.03)])
def test_accuracy_over_sizes_blur_and_noise(width, blur, noise, limit):
    rng = np.random.default_rng(width)
    n = 24
    img, truth = _scene(rng, rng.uniform(width, 1.15 * width, n), np.arange(n), blur=blur, noise=noise)
    start = refine_tag_corners(img, truth + rng.normal(0, 0.3, truth.shape), 4)
    fitted, sigma = fit_tag_patterns(img, start, tag_pattern(DICT, np.arange(n)))
    assert np.isfinite(sigma).all()
    assert _rms(fitted, truth) < limit
    assert _rms(fitted, truth) < 0.6 * _rms(start, truth)
    # the fitted blur is the render's together with the pixel's area (variance 1/12 px^2)
    assert np.median(sigma) == pytest.approx(np.hypot(blur, np.sqrt(1 / 12)), abs=0.1)


def test_a_start_a_module_off_is_brought_back():
    """The edge fit fails on some small tags at grazing angles and keeps OpenCV's polygon
    corners, 1-2.5 px off; the pattern fit starts from them."""
    rng = np.random.default_rng(7)
    n = 16
    img, truth = _scene(rng, rng.uniform(13, 16, n), np.arange(n))
    start = truth + rng.uniform(-1.2, 1.2, truth.shape)
    fitted, sigma = fit_tag_patterns(img, start, tag_pattern(DICT, np.arange(n)))
    kept = np.isfinite(sigma)
    assert kept.mean() >= 0.9
    assert np.abs(fitted[kept] - truth[kept]).max() < 0.15
    assert np.array_equal(fitted[~kept], start[~kept])


def test_inverted_tags_are_fitted_too():
    rng = np.random.default_rng(11)
    n = 12
    img, truth = _scene(rng, rng.uniform(13, 16, n), np.arange(n), inverted=True)
    start = refine_tag_corners(img, truth + rng.normal(0, 0.3, truth.shape), 4)
    fitted, sigma = fit_tag_patterns(img, start, tag_pattern(DICT, np.arange(n)))
    assert np.isfinite(sigma).all()
    assert _rms(fitted, truth) < 0.03
    # the border is light, its quiet zone dark
    edge_mid = 0.5 * (truth[:, 0] + truth[:, 1])
    inward = truth.mean(1) - edge_mid
    inward /= np.linalg.norm(inward, axis=-1, keepdims=True)
    module = np.linalg.norm(truth[:, 1] - truth[:, 0], axis=-1)[:, None] / 6
    inside = np.rint(edge_mid + 0.5 * module * inward).astype(int)
    outside = np.rint(edge_mid - 0.5 * module * inward).astype(int)
    assert (img[inside[:, 1], inside[:, 0]].astype(int) - img[outside[:, 1], outside[:, 0]] > 80).all()


def test_a_wrong_pattern_or_no_tag_keeps_the_start():
    rng = np.random.default_rng(5)
    img, truth = _scene(rng, [14.0, 14.0], [3, 4])
    start = refine_tag_corners(img, truth, 4)
    flat = np.full_like(img, 128)
    fitted, sigma = fit_tag_patterns(flat, start, tag_pattern(DICT, [3, 4]))
    assert np.isnan(sigma).all() and np.array_equal(fitted, start)
    # the tag's corners given a quarter turn on: the pattern does not fit, so nothing moves far
    turned = np.roll(start, 1, axis=1)
    fitted, sigma = fit_tag_patterns(img, turned, tag_pattern(DICT, [3, 4]))
    assert np.abs(fitted - turned).max() <= 1.5 * 14 / 6 + 1e-9
    empty, s = fit_tag_patterns(img, np.zeros((0, 4, 2)), np.zeros((0, 6, 6), bool))
    assert empty.shape == (0, 4, 2) and s.shape == (0,)


def test_compiled_kernel_agrees_with_the_array_code():
    rng = np.random.default_rng(2)
    n = 20
    img, truth = _scene(rng, rng.uniform(10, 22, n), np.arange(n), tilt=0.5)
    start = refine_tag_corners(img, truth + rng.normal(0, 0.3, truth.shape), 4)
    start[3] += 1.0                                   # one far start, one tag half outside the image
    start[0] -= 12.0
    bits = tag_pattern(DICT, np.arange(n))
    a, sa = fit_tag_patterns(img, start, bits, backend="numpy")
    b, sb = fit_tag_patterns(img, start, bits)
    assert np.array_equal(np.isnan(sa), np.isnan(sb))
    assert np.abs(a - b).max() < 1e-5
    assert np.nanmax(np.abs(sa - sb)) < 1e-5
    c, _ = fit_tag_patterns(img.astype(np.float32), start, bits)
    assert np.abs(c - b).max() < 1e-9


def test_the_detector_fits_small_tags_only_and_can_be_told_not_to():
    rng = np.random.default_rng(4)
    ids = np.arange(8)
    img, truth = _scene(rng, [13.0] * 4 + [40.0] * 4, ids, noise=1.0)
    fitted = TagDetector(DICT, search_upsample=2).detect(img)
    edges = TagDetector(DICT, search_upsample=2, pattern_below=0).detect(img)
    assert set(fitted.ids.tolist()) == set(ids.tolist()) == set(edges.ids.tolist())
    order = np.argsort(fitted.ids)
    small, large = order[fitted.ids[order] < 4], order[fitted.ids[order] >= 4]
    assert _rms(fitted.corners[small], truth[fitted.ids[small]]) < 0.6 * _rms(edges.corners[small],
                                                                            truth[edges.ids[small]])
    assert np.array_equal(fitted.corners[large], edges.corners[large])     # 6.7 px modules: untouched
    assert "pattern_below" in TagDetector(DICT).settings()
    assert "pattern_below" not in TagDetector(DICT, pattern_below=0).settings()
    with pytest.raises(DetectionError, match="pattern_below"):
        TagDetector(DICT, pattern_below=-1)


def test_real_charuco_photos_markers_against_the_board_pose():
    """OpenCV's ChArUco tutorial photos (real, 640 x 480, DICT_6X6_250 markers of about 3 px per
    module): each marker's corners against where the board's pose puts them (solvePnP of the
    chessboard corners with the reference intrinsics, tutorial_camera_charuco.yml). Measured:
    pattern fit 0.325 px RMS, edge fit 0.359, OpenCV's SUBPIX 0.621 (the prediction's own error,
    print and pose, is part of each)."""
    root = shared_data("opencv_aruco_charuco_tutorial")
    fs = cv2.FileStorage(str(root / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    charuco = cv2.aruco.CharucoDetector(board)
    board_ids = list(board.getIds().ravel())
    detector = TagDetector(dictionary, pattern_below=0)
    errors = {"edges": [], "pattern": []}
    for name in ("img_00", "img_01", "img_02", "img_03", "chocclusion_original"):
        grey = cv2.imread(str(root / f"{name}.jpg"), cv2.IMREAD_GRAYSCALE)
        corners, corner_ids, _, _ = charuco.detectBoard(grey)
        ok, rvec, tvec = cv2.solvePnP(board.getChessboardCorners()[corner_ids.ravel()], corners, K, dist)
        assert ok
        ids, raw = detector.detect_raw(grey)
        edges = detector.refine_corners(grey, raw)
        fitted, sigma = fit_tag_patterns(grey, edges, tag_pattern(dictionary, ids))
        assert np.isfinite(sigma).all()
        for k, tag_id in enumerate(ids):
            obj = np.asarray(board.getObjPoints()[board_ids.index(tag_id)], np.float64)
            predicted = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(4, 2)
            errors["edges"].append(edges[k] - predicted)
            errors["pattern"].append(fitted[k] - predicted)
    assert len(errors["pattern"]) == 81
    assert _rms(np.array(errors["pattern"]), 0) < 0.34
    assert _rms(np.array(errors["pattern"]), 0) < 0.95 * _rms(np.array(errors["edges"]), 0)
