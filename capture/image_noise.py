"""Image noise of a camera, from its frames: a sensor-noise check that needs no target.

A camera with a noisy sensor (high gain in a dark corner, a cheap webcam), defocused or heavily
compressed detects its markers and the board's corners less precisely than the others, yet
calibrates and tracks without an error. Its board residuals only show it as a ratio among
cameras that also differ in distance, slant and number of views (clean rendered cameras differ
2x there), so the acquisition check compares the images themselves.

Method
------
Immerkær's estimator (1996): the image convolved with the Laplacian difference mask
``N = [[1, -2, 1], [-2, 4, -2], [1, -2, 1]]`` cancels any locally planar grey-level surface,
so what is left in smooth regions is noise: for white Gaussian noise of standard deviation
sigma, ``E|I * N| = 6 sigma sqrt(2 / pi)``. Edges and texture leave large responses too; the
pixels with the strongest 10 % of Sobel gradients are therefore left out (adaptive edge
exclusion as in Tai & Yang 2008), and the mean absolute response of the others gives sigma
in grey levels. Video compression removes part of the noise in smooth regions, equally for
cameras encoded alike.

References: Immerkær J (1996) Fast noise variance estimation, Computer Vision and Image
Understanding 64:300-302. Tai SC, Yang SM (2008) A fast method for image noise estimation
using Laplacian operator and adaptive edge detection, ISCCSP 2008, 1077-1081.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["NOISY_IMAGE_FLOOR", "NOISY_IMAGE_RATIO", "image_noise", "noisier_cameras"]

#: A camera whose image noise is this many times the other cameras' median is named...
NOISY_IMAGE_RATIO = 3.0
#: ... when it is also above this many grey levels (below it, no camera is noisy enough to
#: matter, whatever the ratio).
NOISY_IMAGE_FLOOR = 1.0
#: Share of the pixels, those of the strongest gradients, left out as edges and texture.
_EDGE_SHARE = 0.10
_LAPLACIAN_DIFFERENCE = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def image_noise(image: np.ndarray) -> float:
    """Standard deviation of the sensor noise of one image, grey levels (see the module notes).

    Parameters
    ----------
    image : ndarray
        uint8 (or float) grey (H, W) or BGR (H, W, 3) image, at least 3 x 3 pixels.

    Returns
    -------
    float
        The noise's standard deviation, in the image's grey levels.
    """
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"Expected a grey or BGR image of at least 3 x 3 pixels, got shape {np.shape(image)}.")
    g = img.astype(np.float32)
    response = np.abs(cv2.filter2D(g, -1, _LAPLACIAN_DIFFERENCE)[1:-1, 1:-1])
    gradient = cv2.magnitude(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))[1:-1, 1:-1]
    # the edge threshold from every 4th pixel of every 4th row (the quantile of 1/16 of the
    # pixels: 57,600 of a 1280 x 720 image), the mean over all the smooth pixels
    sample = gradient[::4, ::4] if min(gradient.shape) >= 64 else gradient
    smooth = gradient <= np.quantile(sample, 1.0 - _EDGE_SHARE)
    return float(np.sqrt(np.pi / 2) * response[smooth].mean() / 6.0)


def noisier_cameras(noise: Mapping[str, float], *, ratio: float = NOISY_IMAGE_RATIO,
                    floor: float = NOISY_IMAGE_FLOOR) -> dict[str, float]:
    """The cameras whose image noise stands out: ``{camera: the other cameras' median}``.

    A camera is named when its noise is over `ratio` times the median of the other cameras'
    and over `floor` grey levels. Fewer than 3 cameras: none (two cameras cannot say which
    one is the odd one).
    """
    names = [n for n, v in noise.items() if np.isfinite(v)]
    out = {}
    if len(names) < 3:
        return out
    for name in names:
        typical = float(np.median([noise[n] for n in names if n != name]))
        if noise[name] > floor and noise[name] > ratio * typical:
            out[name] = typical
    return out
