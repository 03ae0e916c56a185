"""Anatomical constructions in the lab: ISB segment frames and hip joint centres.

* :func:`isb_frame` builds a frame the way the ISB recommendations word it (Wu et al. 2002):
  an origin, one exact axis between two points, a second axis made to lie in a plane, the
  third completing a right-handed frame;
* :func:`hip_joint_centre` places the hip joint centre in the ISB pelvis frame (origin
  mid-ASIS, x anterior, y superior, z right) by a published regression on the pelvis width
  PW (inter-ASIS distance) and depth PD (mid-ASIS to mid-PSIS distance): Harrington et al.
  (2007) or Bell et al. (1990).

Points are lab metres, ``(..., 3)``; frames ``T_lab_skel (..., 4, 4)``; NaN = missing, and a
frame built from any missing point is NaN in its 12 upper entries (docs/conventions.md).

References
----------
Wu G et al. (2002). ISB recommendation on definitions of joint coordinate system of various
joints for the reporting of human joint motion — part I: ankle, hip, and spine. J Biomech
35:543-548.
Harrington ME, Zavatsky AB, Lawson SEM, Yuan Z, Theologis TN (2007). Prediction of the hip
joint centre in adults, children, and patients with cerebral palsy based on magnetic
resonance imaging. J Biomech 40:595-602.
Bell AL, Pedersen DR, Brand RA (1990). A comparison of the accuracy of several hip center
location prediction methods. J Biomech 23:617-621.
"""

from __future__ import annotations

import warnings

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = ["AXES", "REGRESSIONS", "hip_joint_centre", "isb_frame"]

#: Axis letters of a frame, in column order.
AXES = "xyz"

#: Hip joint centre regressions: per method, one row per ISB pelvis axis (x, y, z) of
#: (coefficient of PW, coefficient of PD, constant in metres); z is for the right side (the
#: left side's is negated).
#:   harrington: Harrington et al. 2007, the equations without leg length:
#:       x = -0.24 PD - 9.9 mm, y = -0.30 PW - 10.9 mm, z = ±(0.33 PW + 7.3 mm)
#:   bell: Bell et al. 1990: x = -0.19 PW, y = -0.30 PW, z = ±0.36 PW
REGRESSIONS = {
    "harrington": np.array([[0.0, -0.24, -0.0099], [-0.30, 0.0, -0.0109], [0.33, 0.0, 0.0073]]),
    "bell": np.array([[-0.19, 0.0, 0.0], [-0.30, 0.0, 0.0], [0.36, 0.0, 0.0]]),
}


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def isb_frame(origin, axis_from, axis_to, plane_from, plane_to, *, axis: str, plane: str) -> np.ndarray:
    """Frame from an origin, one exact axis and a plane, as the ISB recommendations word it.

    The primary axis runs from `axis_from` to `axis_to`; the `plane` axis is the
    vector from `plane_from` to `plane_to` made orthogonal to the primary axis
    (the two lie in one plane); the third axis completes a right-handed frame.

    Parameters
    ----------
    origin, axis_from, axis_to, plane_from, plane_to : array_like of shape (..., 3)
        Points in the lab, metres; NaN = missing.
    axis, plane : {"x", "y", "z"}
        Which axes of the frame the primary and the plane vectors are.

    Returns
    -------
    T_lab_skel : ndarray of shape (..., 4, 4)
        NaN (12 upper entries) where an input is NaN or the two vectors are parallel.
    """
    ia, ib = AXES.index(axis), AXES.index(plane)
    if ia == ib:
        raise MarkerlabError(f"isb_frame: axis and plane must differ, both are {axis!r}.")
    pts = [check_shape(v, "(..., 3)", n) for v, n in
           zip((origin, axis_from, axis_to, plane_from, plane_to),
               ("origin", "axis_from", "axis_to", "plane_from", "plane_to"))]
    o, a0, a1, b0, b1 = np.broadcast_arrays(*pts)
    a = a1 - a0
    v = b1 - b0
    ic = 3 - ia - ib
    if (ib - ia) % 3 == 1:          # e.g. primary z, plane x: y = z × x, x = y × z
        c = np.cross(a, v)
        b = np.cross(c, a)
    else:                           # e.g. primary x, plane z: y = z × x, z = x × y
        c = np.cross(v, a)
        b = np.cross(a, c)
    T = np.zeros(o.shape[:-1] + (4, 4))
    T[..., :3, ia] = _unit(a)
    T[..., :3, ib] = _unit(b)
    T[..., :3, ic] = _unit(c)
    T[..., :3, 3] = o
    with np.errstate(invalid="ignore"):
        parallel = np.linalg.norm(c, axis=-1) <= 1e-9 * np.linalg.norm(a, axis=-1) * np.linalg.norm(v, axis=-1)
    missing = np.isnan(a).any(axis=-1) | np.isnan(v).any(axis=-1) | np.isnan(o).any(axis=-1)
    bad = missing | parallel | np.isnan(T[..., :3, :]).any(axis=(-2, -1))
    n_parallel = int(np.count_nonzero(parallel & ~missing))
    if bad.any():
        T[..., :3, :][bad] = np.nan
    T[..., 3, 3] = 1.0
    if n_parallel:
        warnings.warn(f"isb_frame: the axis and plane vectors are parallel in {n_parallel} frames; "
                      "those frames are NaN. Check the marker labels of the segment definition.",
                      RuntimeWarning, stacklevel=2)
    return T


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``R p + t`` for frames ``T (..., 4, 4)`` and points ``p (..., 3)`` whose batch axes
    broadcast, unchecked; NaN propagates."""
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def _pelvis_isb(lasi, rasi, lpsi, rpsi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ISB pelvis frame (Wu et al. 2002) and the pelvis width and depth, per frame."""
    mid_a = 0.5 * (lasi + rasi)
    mid_p = 0.5 * (lpsi + rpsi)
    T = isb_frame(mid_a, lasi, rasi, mid_p, mid_a, axis="z", plane="x")
    width = np.linalg.norm(rasi - lasi, axis=-1)
    depth = np.linalg.norm(mid_a - mid_p, axis=-1)
    return T, width, depth


def hip_joint_centre(lasi, rasi, lpsi, rpsi, *, side: str, method: str = "harrington") -> np.ndarray:
    """Hip joint centre from the pelvis landmarks by a published regression.

    Parameters
    ----------
    lasi, rasi, lpsi, rpsi : array_like of shape (..., 3)
        Left/right anterior and posterior superior iliac spines, lab metres; NaN = missing.
    side : {"right", "left"}
    method : {"harrington", "bell"}
        ``"harrington"`` (Harrington et al. 2007, without leg length):
        x = -0.24 PD - 9.9 mm, y = -0.30 PW - 10.9 mm, z = ±(0.33 PW + 7.3 mm);
        ``"bell"`` (Bell et al. 1990): x = -0.19 PW, y = -0.30 PW, z = ±0.36 PW;
        PW = inter-ASIS distance, PD = mid-ASIS to mid-PSIS distance, in the ISB
        pelvis frame (origin mid-ASIS, x anterior, y superior, z right).

    Returns
    -------
    p_lab : ndarray of shape (..., 3)
        The joint centre in the lab, metres; NaN where a landmark is missing.
    """
    if method not in REGRESSIONS:
        raise MarkerlabError(f"Unknown hip-centre regression {method!r}; use one of {', '.join(REGRESSIONS)}.")
    if side not in ("right", "left"):
        raise MarkerlabError(f"side must be 'right' or 'left', got {side!r}.")
    arrs = [check_shape(v, "(..., 3)", n) for v, n in
            zip((lasi, rasi, lpsi, rpsi), ("lasi", "rasi", "lpsi", "rpsi"))]
    T, width, depth = _pelvis_isb(*np.broadcast_arrays(*arrs))
    return _apply(T, _regression_local(width, depth, method, side))


def _regression_local(width, depth, method, side) -> np.ndarray:
    C = REGRESSIONS[method]
    local = (C[:, 0] * width[..., None] + C[:, 1] * depth[..., None] + C[:, 2])
    if side == "left":
        local = local * np.array([1.0, 1.0, -1.0])
    return local
