"""Image noise (capture.image_noise): Immerkær's estimator with edges left out, against images
with a known amount of Gaussian noise."""

import numpy as np
import pytest

from capture.image_noise import image_noise, noisier_cameras


def _scene(h=240, w=320):
    """A smooth shading with a checkerboard of hard edges and a few soft blobs (0-255)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    shading = 50 + 0.3 * xx + 0.2 * yy
    board = 90.0 * ((((xx // 20) + (yy // 20)) % 2) * ((xx > 100) & (xx < 260) & (yy > 40) & (yy < 200)))
    blobs = 40 * np.exp(-((xx - 60) ** 2 + (yy - 60) ** 2) / 400.0)
    return shading + board + blobs


@pytest.mark.parametrize("sigma", [1.0, 2.0, 5.0, 10.0])
def test_the_noise_of_a_textured_image_is_its_gaussian_noise(sigma):
    # within 10 % of the noise added, through the board's edges (grey, uint8 rounding included:
    # its 1/12 grey level^2 of variance matters at sigma = 1)
    rng = np.random.default_rng(int(sigma * 10))
    img = np.clip(np.round(_scene() + rng.normal(scale=sigma, size=(240, 320))), 0, 255).astype(np.uint8)
    assert image_noise(img) == pytest.approx(np.hypot(sigma, np.sqrt(1 / 12)), rel=0.10)
    assert image_noise(np.dstack([img] * 3)) == pytest.approx(image_noise(img), rel=1e-6)   # BGR


def test_a_clean_image_has_little_noise_and_edges_do_not_count():
    assert image_noise(_scene()) < 1e-3
    assert image_noise(np.round(_scene()).astype(np.uint8)) < 0.4      # rounding: 0.29 grey levels
    with pytest.raises(ValueError, match="3 x 3"):
        image_noise(np.zeros((2, 5), np.uint8))


def test_the_noisier_camera_is_named_against_the_others_median():
    noise = {"a": 0.24, "b": 0.26, "c": 2.45, "d": 0.23, "e": 0.23}
    assert noisier_cameras(noise) == {"c": pytest.approx(0.235)}
    assert noisier_cameras({"a": 0.21, "b": 0.29, "c": 0.16, "d": 0.16}) == {}      # cameras alike
    assert noisier_cameras({"a": 0.1, "b": 0.1, "c": 0.9}) == {}                  # under the floor
    assert noisier_cameras({"a": 0.3, "b": 3.0}) == {}                            # 2 cameras: no odd one
    assert noisier_cameras({"a": 0.3, "b": 0.3, "c": float("nan"), "d": 3.0}) == {"d": 0.3}
