"""Rotation matrices from three angles and back, for all 12 sequences, space or body.

Conventions (see ``docs/conventions.md``)
-----------------------------------------
A rotation ``R`` of shape ``(..., 3, 3)`` has as COLUMNS the rotated frame's axes
expressed in the reference frame (``R = R_A_B`` maps ``p_B`` to ``p_A``). Angles are
radians unless ``degrees=True``, shape ``(..., 3)``, batch axes first, NaN = missing.

``sequence`` is three axis letters, upper case: the six Cardan (Tait-Bryan) sequences
XYZ XZY YXZ YZX ZXY ZYX and the six Euler sequences XYX XZX YXY YZY ZXZ ZYZ.
``convention`` says which axes the rotations are about, and is always given
explicitly (never read from the letter case, unlike scipy):

* ``"space"`` (fixed axes, extrinsic; scipy's lower case ``"xyz"``): rotate about the
  reference frame's fixed axes, first the first letter. Space I-J-K with angles
  (a, b, c) is ``R = R_K(c) @ R_J(b) @ R_I(a)``.
* ``"body"`` (moving axes, intrinsic; scipy's upper case ``"XYZ"``): rotate about the
  moving frame's axes, first the first letter. Body I-J-K with angles (a, b, c) is
  ``R = R_I(a) @ R_J(b) @ R_K(c)``.

So Space X-Y-Z with angles (a, b, c) equals Body Z-Y-X with angles (c, b, a). Angles
are always returned in the order of the sequence's letters.

Elementary rotations (right-handed, positive anticlockwise looking down the axis)::

    R_X(t) = [[1, 0, 0], [0, cos t, -sin t], [0, sin t, cos t]]
    R_Y(t) = [[cos t, 0, sin t], [0, 1, 0], [-sin t, 0, cos t]]
    R_Z(t) = [[cos t, -sin t, 0], [sin t, cos t, 0], [0, 0, 1]]

Ranges of the extracted angles: first and third in (-pi, pi]; the middle one in
[-pi/2, pi/2] for Cardan sequences and [0, pi] for Euler sequences.

References
----------
Kane TR, Likins PW, Levinson DA (1983). Spacecraft Dynamics. McGraw-Hill (the space-
and body-fixed rotation sequences and their names).
Craig JJ. Introduction to Robotics: Mechanics and Control. Pearson (X-Y-Z fixed angles
and their atan2 extraction, the worked case of :func:`angles_from_matrix`).
"""

from __future__ import annotations

import warnings

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "CARDAN_SEQUENCES",
    "CONVENTIONS",
    "EULER_SEQUENCES",
    "SEQUENCES",
    "angles_from_matrix",
    "direction_cosines",
    "rotation_matrix",
    "simple_rotation",
]

CARDAN_SEQUENCES = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
EULER_SEQUENCES = ("XYX", "XZX", "YXY", "YZY", "ZXZ", "ZYZ")
SEQUENCES = CARDAN_SEQUENCES + EULER_SEQUENCES
CONVENTIONS = ("space", "body")

_AXIS = {"X": 0, "Y": 1, "Z": 2}
# A frame is in gimbal lock when cos(middle) (Cardan) or sin(middle) (Euler) is below
# this; the first and third angles are then not separable and the third is set to 0.
_GIMBAL_TOL = 1e-10


def _parse(sequence, convention) -> tuple[tuple[int, int, int], str]:
    if not isinstance(convention, str) or convention not in CONVENTIONS:
        raise MarkerlabError(
            f"convention must be one of {', '.join(map(repr, CONVENTIONS))}, got "
            f"{convention!r}. 'space' = fixed axes (extrinsic), 'body' = moving axes "
            "(intrinsic).")
    if not isinstance(sequence, str) or sequence not in SEQUENCES:
        hint = ""
        if isinstance(sequence, str) and sequence.upper() in SEQUENCES:
            hint = (f" Write axis letters in upper case ({sequence.upper()!r}); whether the "
                    "axes are fixed or moving is given by convention='space' or 'body', "
                    "not by the letter case.")
        raise MarkerlabError(
            f"sequence must be one of the 12 rotation sequences, Cardan "
            f"{', '.join(CARDAN_SEQUENCES)} or Euler {', '.join(EULER_SEQUENCES)}; got "
            f"{sequence!r}.{hint}")
    return tuple(_AXIS[c] for c in sequence), convention


def _elementary(axis: int, theta: np.ndarray) -> np.ndarray:
    """Rotation about lab axis 0/1/2 by theta (...,) radians -> (..., 3, 3)."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros(np.shape(theta) + (3, 3))
    p, q = (axis + 1) % 3, (axis + 2) % 3
    R[..., axis, axis] = 1.0
    R[..., p, p] = c
    R[..., p, q] = -s
    R[..., q, p] = s
    R[..., q, q] = c
    return R


def _angle_about(axis: int, M: np.ndarray) -> np.ndarray:
    """Angle of M (..., 3, 3), a rotation about `axis`, by atan2 of its sin and cos entries."""
    p, q = (axis + 1) % 3, (axis + 2) % 3
    return np.arctan2(M[..., q, p], M[..., p, p])


def rotation_matrix(angles, *, sequence: str, convention: str, degrees: bool = False):
    """Rotation matrices from three angles about the axes of a sequence.

    Parameters
    ----------
    angles : array_like of shape (..., 3)
        Angles in the order of `sequence`'s letters; radians, or degrees if
        `degrees`. NaN = missing.
    sequence : str
        One of the 12 sequences ``"XYZ" "XZY" "YXZ" "YZX" "ZXY" "ZYX" "XYX" "XZX" "YXY"
        "YZY" "ZXZ" "ZYZ"``.
    convention : {"space", "body"}
        Fixed (extrinsic) or moving (intrinsic) axes. Space I-J-K is
        ``R_K(c) @ R_J(b) @ R_I(a)``, body I-J-K is ``R_I(a) @ R_J(b) @ R_K(c)``.
    degrees : bool
        Angles are in degrees.

    Returns
    -------
    R : ndarray of shape (..., 3, 3)
        Proper rotation matrices (columns = rotated axes in the reference frame); all
        NaN where any of the frame's angles is NaN.

    Raises
    ------
    MarkerlabError
        Unknown `sequence` or `convention` (the message lists the valid values).
    """
    (i, j, k), convention = _parse(sequence, convention)
    ang = check_shape(angles, "(..., 3)", "angles")
    if degrees:
        ang = np.deg2rad(ang)
    Ra, Rb, Rc = (_elementary(ax, ang[..., n]) for n, ax in enumerate((i, j, k)))
    R = Ra @ Rb @ Rc if convention == "body" else Rc @ Rb @ Ra
    missing = np.isnan(ang).any(axis=-1)
    if missing.any():
        R[missing] = np.nan
    return R


def _body_angles(R, i, j, k, zero_first):
    """Angles (a, b, c) of body sequence i-j-k (R = R_i(a) R_j(b) R_k(c)), and the lock mask.

    At gimbal lock the angle that is set to 0 is the third (c) unless `zero_first`,
    then it is the first (a); the other one is solved from the matrix.
    """
    if i != k:                                    # Cardan
        eps = 1.0 if (j - i) % 3 == 1 else -1.0
        cos_b = np.hypot(R[..., i, i], R[..., i, j])
        b = np.arctan2(eps * R[..., i, k], cos_b)
        a = np.arctan2(-eps * R[..., j, k], R[..., k, k])
        lock = cos_b < _GIMBAL_TOL
    else:                                         # Euler
        m = 3 - i - j
        eps = 1.0 if (j - i) % 3 == 1 else -1.0
        sin_b = np.hypot(R[..., j, i], R[..., m, i])
        b = np.arctan2(sin_b, R[..., i, i])
        a = np.arctan2(R[..., j, i], -eps * R[..., m, i])
        lock = sin_b < _GIMBAL_TOL
    # Third angle from the matrix with the first rotation removed,
    # R_i(a)^T R = R_j(b) R_k(c), whose row j is row j of R_k(c): stable near lock.
    Rp = np.swapaxes(_elementary(i, a), -1, -2) @ R
    o = 3 - j - k
    s = -1.0 if (j - k) % 3 == 1 else 1.0
    c = np.arctan2(s * Rp[..., j, o], Rp[..., j, j])
    if lock.any():
        Rl, bl = R[lock], b[lock]
        if zero_first:      # R = R_j(b) R_k(c)  ->  R_k(c) = R_j(b)^T R
            c[lock] = _angle_about(k, np.swapaxes(_elementary(j, bl), -1, -2) @ Rl)
            a[lock] = 0.0
        else:               # R = R_i(a) R_j(b)  ->  R_i(a) = R R_j(b)^T
            a[lock] = _angle_about(i, Rl @ np.swapaxes(_elementary(j, bl), -1, -2))
            c[lock] = 0.0
    return np.stack([a, b, c], axis=-1), lock


def _unwrap_time(ang: np.ndarray) -> np.ndarray:
    """Unwrap (n_frames, ..., 3) radians along axis 0, skipping NaN frames."""
    valid = ~np.isnan(ang)
    n = ang.shape[0]
    idx = np.arange(n).reshape((n,) + (1,) * (ang.ndim - 1))
    last = np.maximum.accumulate(np.where(valid, idx, -1), axis=0)
    first_valid = np.argmax(valid, axis=0)
    src = np.where(last >= 0, last, first_valid)          # leading NaNs: first valid sample
    filled = np.take_along_axis(ang, src, axis=0)
    out = np.unwrap(np.nan_to_num(filled), axis=0)
    out[~valid] = np.nan
    return out


def _angles_from_matrix(R, sequence, convention, degrees, unwrap, stacklevel):
    (i, j, k), convention = _parse(sequence, convention)
    R = check_shape(R, "(..., 3, 3)", "R")
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    if convention == "body":
        ang, lock = _body_angles(R, i, j, k, zero_first=False)
    else:   # space I-J-K (a, b, c) = body K-J-I (c, b, a): the space third is the body first
        ang, lock = _body_angles(R, k, j, i, zero_first=True)
        ang = ang[..., ::-1]
    missing = np.isnan(R).any(axis=(-2, -1))
    ang[missing] = np.nan
    ang = ang.reshape(batch + (3,))
    n_lock = int(np.count_nonzero(lock & ~missing))
    if n_lock:
        middle = "+-90 deg" if i != k else "0 or 180 deg"
        warnings.warn(
            f"Gimbal lock ({convention} {sequence}, middle angle at {middle}) in {n_lock} of "
            f"{lock.size} frames: the first and third angles are not separable there; the "
            "third is set to 0 and the first carries the whole rotation.",
            RuntimeWarning, stacklevel=stacklevel + 1)
    if unwrap and ang.ndim >= 2:
        ang = _unwrap_time(ang)
    return np.rad2deg(ang) if degrees else ang


def angles_from_matrix(R, *, sequence: str, convention: str, degrees: bool = False,
                       unwrap: bool = False):
    """Three angles of a sequence from rotation matrices (atan2 extraction).

    Worked case, Space X-Y-Z with angles (g, b, a) about X, Y, Z (the seed's
    X-Y-Z fixed angles), ``c = cos``, ``s = sin``::

        R = R_Z(a) R_Y(b) R_X(g)
          = [[ca cb, ca sb sg - sa cg, ca sb cg + sa sg],
             [sa cb, sa sb sg + ca cg, sa sb cg - ca sg],
             [  -sb,            cb sg,            cb cg]]

        b = atan2(-r31, sqrt(r11^2 + r21^2))      in [-90, 90] deg
        a = atan2(r21 / cb, r11 / cb)
        g = atan2(r32 / cb, r33 / cb)

    (1-based ``rIJ``). At gimbal lock, b = +-90 deg, only g -+ a is defined: a = 0
    (the third angle) and g = atan2(r12, r22) for b = +90 deg, -atan2(r12, r22) for
    b = -90 deg. Every other sequence and the body convention follow the same
    pattern: the middle angle from the one entry equal to +-sin b (Cardan) or cos b
    (Euler), the first from the entries of the same column, and the third from the
    matrix with the first rotation removed (which equals the seed's formula away from
    gimbal lock and stays accurate next to it).

    Parameters
    ----------
    R : array_like of shape (..., 3, 3)
        Proper rotation matrices (columns = rotated axes in the reference frame), e.g.
        the rotation block of ``T_prox_dist``; a frame with any NaN is missing.
    sequence : str
        One of the 12 sequences (see :func:`rotation_matrix`).
    convention : {"space", "body"}
        Fixed (extrinsic) or moving (intrinsic) axes.
    degrees : bool
        Return degrees instead of radians.
    unwrap : bool
        Unwrap along the first (time) axis so that a time series has no 360 deg jumps
        (NaN frames are skipped; the first and third angles may then leave
        (-180, 180]).

    Returns
    -------
    angles : ndarray of shape (..., 3)
        In the order of `sequence`'s letters; the middle one in [-90, 90] deg (Cardan)
        or [0, 180] deg (Euler), the others in (-180, 180] deg unless unwrapped. NaN
        where the frame is missing.

    Warns
    -----
    RuntimeWarning
        Once per call, with the number of frames in gimbal lock (cos of the Cardan
        middle angle, or sin of the Euler middle angle, below 1e-10). Those frames
        get finite angles that rebuild the matrix, with the third angle 0.

    Raises
    ------
    MarkerlabError
        Unknown `sequence` or `convention`.
    """
    return _angles_from_matrix(R, sequence, convention, degrees, unwrap, stacklevel=2)


def simple_rotation(axis, angle, degrees: bool = False) -> np.ndarray:
    """Rotation by `angle` about one axis (right-hand rule).

    Parameters
    ----------
    axis : {"X", "Y", "Z"} or array_like of shape (..., 3)
        A coordinate axis, or a direction vector (normalised here; batch axes broadcast
        with `angle`).
    angle : float or array_like of shape (...)
        Radians, or degrees if `degrees`. NaN = missing.
    degrees : bool
        `angle` is in degrees.

    Returns
    -------
    R : ndarray of shape (..., 3, 3)
        Rotation matrices (Rodrigues' formula for a vector axis); NaN where the
        angle or the axis is NaN.

    Raises
    ------
    MarkerlabError
        Unknown axis letter or a zero axis vector.
    """
    theta = np.asarray(angle, dtype=float)
    if degrees:
        theta = np.deg2rad(theta)
    if isinstance(axis, str):
        if axis not in _AXIS:
            raise MarkerlabError(
                f"axis must be 'X', 'Y', 'Z' or a 3-vector, got {axis!r}.")
        return _elementary(_AXIS[axis], theta)
    v = check_shape(axis, "(..., 3)", "axis")
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise MarkerlabError("axis vector has zero length; give a direction such as [0, 0, 1].")
    u = v / norm
    c, s = np.cos(theta)[..., None, None], np.sin(theta)[..., None, None]
    K = np.zeros(u.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -u[..., 2], u[..., 1], -u[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = u[..., 2], -u[..., 1], u[..., 0]
    return c * np.eye(3) + s * K + (1 - c) * (u[..., :, None] * u[..., None, :])


def direction_cosines(v) -> np.ndarray:
    """Direction cosines of vectors: the cosines of their angles with the X, Y, Z axes.

    The columns of a rotation matrix ``R_A_B`` are the direction cosines of B's axes
    in A.

    Parameters
    ----------
    v : array_like of shape (..., 3)
        Vectors in some frame (any unit); NaN = missing.

    Returns
    -------
    ndarray of shape (..., 3)
        ``v / |v|``: ``(cos alpha, cos beta, cos gamma)``, with sum of squares 1. NaN for
        a zero or missing vector.
    """
    v = check_shape(v, "(..., 3)", "v")
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0, v / norm, np.nan)
