"""Coloured markers on exact renders of discs and shaded spheres with known centres."""

import cv2
import numpy as np
import pytest

from capture.colour import (
    DEFAULT_COLOURS,
    ColourRange,
    detect_colour_markers,
    learn_colour_range,
)
from kinematics.validation import MarkerlabError
from synthetic_images.exact import render_discs

# printable marker colours (BGR) and the default colour each should be found as
PAINTS = {"red": (40, 30, 220), "orange": (20, 120, 240), "yellow": (30, 220, 230),
          "green": (60, 180, 40), "cyan": (220, 210, 30), "blue": (200, 70, 20),
          "magenta": (200, 40, 210)}


def _scene(rng, radius, shading=0.0, noise=1.5, size=(560, 160)):
    discs, truth = [], {}
    for k, (name, bgr) in enumerate(PAINTS.items()):
        c = np.array([40 + 80 * k, 80]) + rng.uniform(-3, 3, 2)
        discs.append((c, radius, bgr))
        truth[name] = c
    img = render_discs(size, discs, background=(170, 175, 165), shading=shading)
    img = img + rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), truth


@pytest.mark.parametrize("radius", [4.0, 7.5, 15.0])
def test_disc_centres_are_sub_pixel(radius):
    rng = np.random.default_rng(int(radius * 10))
    img, truth = _scene(rng, radius)
    found = detect_colour_markers(img, list(PAINTS))
    assert found.labels == list(PAINTS)                       # each colour once, in the order asked
    err = np.array([found.points[n] - truth[n] for n in PAINTS])
    assert np.abs(err).max() < 0.03                           # px; binary-mask moments err 0.05 .. 0.16
    np.testing.assert_allclose(found.areas, np.pi * radius ** 2, rtol=0.01)   # coverage-weighted area
    assert (found.circularities > 0.8).all()


def test_shaded_spheres():
    rng = np.random.default_rng(9)
    img, truth = _scene(rng, 10.0, shading=0.5)
    found = detect_colour_markers(img, list(PAINTS))
    assert found.labels == list(PAINTS)
    err = np.array([found.points[n] - truth[n] for n in PAINTS])
    assert np.abs(err).max() < 0.03                           # px: limb darkening is symmetric


def test_area_and_circularity_filters_and_largest_blob_wins():
    rng = np.random.default_rng(2)
    img = render_discs((300, 120), [((60.3, 60.7), 9.0, PAINTS["green"]), ((150, 60), 2.0, PAINTS["green"]),
                                    ((240, 60), 5.0, PAINTS["green"])], background=(170, 175, 165))
    cv2.rectangle(img, (100, 10), (160, 24), PAINTS["red"], thickness=cv2.FILLED)   # 61 x 15: elongated
    img = np.clip(np.rint(img + rng.normal(0, 1.0, img.shape)), 0, 255).astype(np.uint8)
    found = detect_colour_markers(img, ["green", "red"], min_area=20)
    assert found.labels == ["green"]                          # the red bar is not round
    assert found.n_candidates == {"green": 2, "red": 0}       # the 2 px disc is below min_area
    np.testing.assert_allclose(found.points["green"], [60.3, 60.7], atol=0.06)
    loose = detect_colour_markers(img, ["red"], min_circularity=0.2)
    assert loose.labels == ["red"]
    np.testing.assert_allclose(loose.points["red"], [130, 17], atol=0.1)


def test_red_hue_wraps_through_zero():
    rng = np.random.default_rng(3)
    # two reds either side of hue 0: slightly orange-red and slightly purple-red
    img = render_discs((200, 100), [((50, 50), 8.0, (20, 30, 220)), ((150, 50), 8.0, (60, 20, 220))],
                       background=(170, 175, 165))
    img = np.clip(np.rint(img + rng.normal(0, 1.0, img.shape)), 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(img[[50, 50], [50, 150]][None], cv2.COLOR_BGR2HSV)[0]
    assert hsv[0, 0] < 10 and hsv[1, 0] > 170                 # the two sides of the wrap
    found = detect_colour_markers(img, ["red"])
    assert found.n_candidates["red"] == 2


def test_learn_colour_range_from_clicks():
    rng = np.random.default_rng(4)
    paint = np.array(PAINTS["magenta"], float)
    img = render_discs((200, 100), [((50.4, 50.2), 9.0, paint), ((150, 50), 9.0, PAINTS["blue"])],
                       background=(170, 175, 165), shading=0.3)
    img = np.clip(np.rint(img + rng.normal(0, 1.5, img.shape)), 0, 255).astype(np.uint8)
    clicks = img[[48, 50, 52, 50, 46], [50, 47, 52, 54, 49]]      # five clicks on the magenta sphere
    rng_learned = learn_colour_range(clicks)
    found = detect_colour_markers(img, {"mine": rng_learned})
    assert found.labels == ["mine"]
    np.testing.assert_allclose(found.points["mine"], [50.4, 50.2], atol=0.1)
    # a red learned across the wrap gives a wrapping range
    red = learn_colour_range([(20, 30, 220), (60, 20, 220), (40, 25, 215)])
    assert red.hue[0] > red.hue[1]


def test_bad_input():
    with pytest.raises(MarkerlabError, match=r"shape \(H, W, 3\)"):
        detect_colour_markers(np.zeros((10, 10)), ["red"])
    with pytest.raises(MarkerlabError, match="Unknown colour 'mauve'"):
        detect_colour_markers(np.zeros((10, 10, 3), np.uint8), ["mauve"])
    with pytest.raises(MarkerlabError, match="finite"):
        detect_colour_markers(np.full((10, 10, 3), np.nan), ["red"])
    with pytest.raises(MarkerlabError, match="at least 3"):
        learn_colour_range([(0, 0, 255)])
    with pytest.raises(MarkerlabError, match="unsaturated"):
        learn_colour_range([(128, 128, 128), (130, 129, 131), (200, 200, 200)])
    with pytest.raises(MarkerlabError, match="hue range within 0..180"):
        ColourRange((0, 200))
    with pytest.raises(MarkerlabError, match=r"saturation range as \(low, high\)"):
        ColourRange((0, 10), saturation=(200, 100))
    assert len(detect_colour_markers(np.full((20, 20, 3), 128, np.uint8))) == 0
    assert set(DEFAULT_COLOURS) >= {"red", "orange", "yellow", "green", "cyan", "blue", "magenta"}


def test_colourful_scene_and_image_border():
    """Hundreds of saturated specks (the whole-frame path) and a disc cut by the image border."""
    rng = np.random.default_rng(6)
    img = render_discs((400, 200), [((100.2, 100.6), 10.0, PAINTS["blue"]), ((3.0, 40.0), 6.0, PAINTS["green"])],
                       background=(170, 175, 165))
    ys, xs = rng.integers(150, 200, 400), rng.integers(200, 400, 400)
    img[ys, xs] = PAINTS["magenta"]                      # isolated pixels: removed by the opening
    img = np.clip(np.rint(img + rng.normal(0, 1.0, img.shape)), 0, 255).astype(np.uint8)
    found = detect_colour_markers(img, ["blue", "green", "magenta"], min_circularity=0.3)
    np.testing.assert_allclose(found.points["blue"], [100.2, 100.6], atol=0.03)
    assert "green" in found.points and "magenta" not in found.points
