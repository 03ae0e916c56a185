"""Images as the detectors take them: one 8-bit grey channel.

OpenCV's detectors (ArUco markers, ChArUco boards, chessboards, ``cornerSubPix``) and the
saddle-point fit of :mod:`calibration.corners` work on 8-bit grey images. :func:`to_grey` is
the one conversion the board detection (:mod:`calibration.boards`), the corner refinement
and the tag detection (:mod:`capture.detection`) use, so that an image gives the same grey
levels to all of them.

Conventions (docs/conventions.md): an image is ``(H, W)`` grey or ``(H, W, 3)`` / ``(H, W, 4)``
colour in OpenCV's channel order (BGR, BGRA), rows first.
"""

from __future__ import annotations

import cv2
import numpy as np

from kinematics.validation import MarkerlabError

__all__ = ["ImageError", "to_grey"]


class ImageError(MarkerlabError):
    """An image that is not a grey or colour picture of finite numbers."""


def to_grey(image) -> np.ndarray:
    """The image as one 8-bit grey channel.

    Parameters
    ----------
    image : array_like of shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
        Grey, or colour in OpenCV's order (BGR, BGRA), converted by ``cv2.cvtColor``
        (``COLOR_BGR2GRAY`` / ``COLOR_BGRA2GRAY``: 0.299 R + 0.587 G + 0.114 B, alpha
        ignored) after the values are made 8-bit. The values, by dtype:

        - uint8: kept.
        - uint16: the high byte (``value >> 8``).
        - bool: False is 0, True is 255.
        - other integers: grey levels, clipped to 0..255.
        - floats: on 0..1 when no value exceeds 1 (scaled by 255), otherwise grey levels on
          0..255; rounded to the nearest integer (halves to even, as OpenCV's
          ``saturate_cast``) and clipped to 0..255. NaN or infinite pixels are an error.

    Returns
    -------
    ndarray of shape (H, W), uint8
        C-contiguous; the input itself when it already is one (no copy).

    Raises
    ------
    ImageError
        Another shape (a stack of frames, say), an empty image, NaN or infinite pixels, or
        values that are not numbers.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))):
        raise ImageError(
            f"Expected a grey image of shape (H, W) or BGR / BGRA colour of shape (H, W, 3) / "
            f"(H, W, 4), got an array of shape {img.shape}. Pass one video frame at a time "
            "(a (n_frames, H, W, 3) stack is a list of frames).")
    if img.size == 0:
        raise ImageError(f"Expected a non-empty image, got shape {img.shape}.")
    img = np.ascontiguousarray(_as_uint8(img))
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(img, code)
    return img


def _as_uint8(img: np.ndarray) -> np.ndarray:
    """The values of `img` (any shape) as uint8 grey levels (see :func:`to_grey`)."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        return (img >> 8).astype(np.uint8)
    if img.dtype == bool:
        return img.astype(np.uint8) * np.uint8(255)
    if np.issubdtype(img.dtype, np.integer):
        return np.clip(img, 0, 255).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        finite = np.isfinite(img)
        if not finite.all():
            raise ImageError(
                f"Expected finite pixel values, got {int((~finite).sum())} NaN or infinite "
                "pixels. Replace them first (np.nan_to_num(image) makes them 0).")
        f = img.astype(np.float64)
        if f.max() <= 1.0:
            f = f * 255.0
        return np.clip(np.rint(f), 0, 255).astype(np.uint8)
    raise ImageError(f"Expected an image of numbers (uint8, uint16, bool, integer or float), "
                     f"got dtype {img.dtype}.")
