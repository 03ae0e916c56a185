"""Tests of calibration.images.to_grey against OpenCV's own conversions."""

import cv2
import numpy as np
import pytest

import calibration.corners
import capture.detection
from calibration.images import ImageError, to_grey


def test_to_grey_matches_opencv_and_scales_floats():
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (10, 12, 3), dtype=np.uint8)
    bgra = np.dstack([bgr, rng.integers(0, 256, (10, 12), dtype=np.uint8)])
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(to_grey(bgr), grey)
    np.testing.assert_array_equal(to_grey(bgra), cv2.cvtColor(bgra, cv2.COLOR_BGRA2GRAY))
    np.testing.assert_array_equal(to_grey(grey[..., None]), grey)
    np.testing.assert_array_equal(to_grey(np.full((4, 4), 0.5)), np.full((4, 4), 128, np.uint8))
    # floats on 0..1 and on 0..255 as OpenCV's saturating conversion makes them 8-bit
    # (convertScaleAbs: |alpha x| rounded and clipped; the values here are not negative)
    levels = rng.uniform(0, 300, (10, 12))
    np.testing.assert_array_equal(to_grey(levels), cv2.convertScaleAbs(levels))
    unit = rng.uniform(0, 1, (10, 12))
    np.testing.assert_array_equal(to_grey(unit), cv2.convertScaleAbs(unit, alpha=255.0))
    np.testing.assert_array_equal(to_grey(-levels), np.zeros((10, 12), np.uint8))
    np.testing.assert_array_equal(to_grey(bgr.astype(np.float32)), grey)
    # 16-bit: the high byte; a mask: black and white; other integers: grey levels
    deep = rng.integers(0, 65536, (10, 12), dtype=np.uint16)
    np.testing.assert_array_equal(to_grey(deep), (deep // 256).astype(np.uint8))
    np.testing.assert_array_equal(to_grey(grey > 100), np.where(grey > 100, 255, 0))
    np.testing.assert_array_equal(to_grey(grey.astype(np.int64) + 100),
                                  np.minimum(grey.astype(np.int64) + 100, 255))
    # the one conversion: the tag detector's and the corner fit's are this one
    assert capture.detection.to_grey is to_grey
    assert calibration.corners.to_gray is to_grey


def test_to_grey_bad_input_says_what_was_expected():
    with pytest.raises(ImageError, match=r"shape \(H, W\).*got an array of shape \(2, 20, 20, 3\)"):
        to_grey(np.zeros((2, 20, 20, 3), np.uint8))
    with pytest.raises(ImageError, match="Expected finite pixel values, got 1 NaN"):
        bgr = np.full((3, 3, 3), 0.5)
        bgr[1, 2, 0] = np.nan
        to_grey(bgr)
    with pytest.raises(ImageError, match="non-empty image"):
        to_grey(np.zeros((0, 5), np.uint8))
    with pytest.raises(ImageError, match="image of numbers"):
        to_grey(np.full((3, 3), "a"))
