"""Homogeneous rigid transforms: invert, apply, compose, relative pose, checks.

Conventions (see ``docs/conventions.md``)
-----------------------------------------
``T_A_B`` is the pose of frame B in frame A, a ``(..., 4, 4)`` float64 array

    T_A_B = [[R_A_B, t_A_B],
             [0 0 0,     1]]

whose rotation columns are B's axes expressed in A and whose translation is B's
origin in A (metres). It maps points given in B to A, ``p_A = R_A_B @ p_B + t_A_B``,
and inner letters cancel: ``T_lab_skel = T_lab_seg @ T_seg_skel``. Batch axes come
first (one transform per frame) and broadcast as in numpy.

Missing data is NaN: a transform built from any NaN input is NaN in all 12 upper
entries while its bottom row stays ``0 0 0 1``, so a missing frame stays missing
through every operation here and never turns into a plausible-looking pose.
"""

from __future__ import annotations

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "NotRigidError",
    "apply",
    "check_transform",
    "compose",
    "from_rotation_translation",
    "invert",
    "relative",
]


class NotRigidError(MarkerlabError):
    """A matrix that should be a rigid transform is not one."""


def _nan_missing(T: np.ndarray) -> np.ndarray:
    """Set the 12 upper entries to NaN where any of them is NaN; bottom row 0 0 0 1 (in place)."""
    upper = T[..., :3, :]
    missing = np.isnan(upper).any(axis=(-2, -1))
    if missing.any():
        upper[missing] = np.nan
    T[..., 3, :3] = 0.0
    T[..., 3, 3] = 1.0
    return T


def from_rotation_translation(R, t=None) -> np.ndarray:
    """Build ``T`` from a rotation and a translation.

    Parameters
    ----------
    R : array_like of shape (..., 3, 3)
        Rotation matrices (columns are the frame's axes in the parent frame).
    t : array_like of shape (..., 3), optional
        Translations in metres (the frame's origin in the parent frame); zero if omitted.
        Batch axes of `R` and `t` broadcast.

    Returns
    -------
    T : ndarray of shape (..., 4, 4)
        NaN in all 12 upper entries where any input entry of that frame is NaN.
    """
    R = check_shape(R, "(..., 3, 3)", "R")
    t = np.zeros(3) if t is None else check_shape(t, "(..., 3)", "t")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    return _nan_missing(T)


def invert(T) -> np.ndarray:
    """Inverse of rigid transforms, ``T_B_A`` from ``T_A_B``.

    Uses the rigid-body closed form ``[R^T, -R^T t]`` (no general matrix inverse),
    so the input must be rigid (see :func:`check_transform`).

    Parameters
    ----------
    T : array_like of shape (..., 4, 4)
        Rigid transforms ``T_A_B``; NaN frames are missing.

    Returns
    -------
    ndarray of shape (..., 4, 4)
        ``T_B_A``; NaN (12 upper entries) where the input frame has any NaN.
    """
    T = check_shape(T, "(..., 4, 4)", "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros(T.shape)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    return _nan_missing(out)


def apply(T, p) -> np.ndarray:
    """Map points from frame B to frame A: ``p_A = R_A_B @ p_B + t_A_B``.

    Parameters
    ----------
    T : array_like of shape (..., 4, 4)
        Transforms ``T_A_B``.
    p : array_like of shape (..., 3)
        Points in frame B, metres; NaN = missing. Batch axes broadcast with `T`'s,
        e.g. ``T (n_frames, 1, 4, 4)`` with ``p (n_frames, n_markers, 3)``, or one
        ``T (4, 4)`` with any ``p``.

    Returns
    -------
    ndarray of shape (broadcast batch, 3)
        Points in frame A; NaN where the point or the transform is missing.
    """
    T = check_shape(T, "(..., 4, 4)", "T")
    p = check_shape(p, "(..., 3)", "p")
    try:
        out = (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]
    except ValueError:
        raise MarkerlabError(
            f"Cannot broadcast transforms of batch shape {T.shape[:-2]} with points of batch "
            f"shape {p.shape[:-1]}. For one transform per frame and several points per frame, "
            "give T an axis of length 1: T[:, None]."
        ) from None
    missing = np.isnan(T[..., :3, :]).any(axis=(-2, -1))[..., None] | np.isnan(p).any(
        axis=-1, keepdims=True)
    return np.where(missing, np.nan, out)


def compose(*Ts) -> np.ndarray:
    """Chain transforms left to right: ``compose(T_A_B, T_B_C) = T_A_C``.

    Parameters
    ----------
    *Ts : array_like of shape (..., 4, 4)
        One or more transforms whose batch axes broadcast.

    Returns
    -------
    ndarray of shape (..., 4, 4)
        The product; NaN (12 upper entries) where any factor's frame is missing.
    """
    if not Ts:
        raise MarkerlabError("compose() needs at least one transform, got none.")
    out = check_shape(Ts[0], "(..., 4, 4)", "Ts[0]").copy()
    for n, T in enumerate(Ts[1:], start=1):
        out = out @ check_shape(T, "(..., 4, 4)", f"Ts[{n}]")
    return _nan_missing(out)


def relative(T_lab_a, T_lab_b) -> np.ndarray:
    """Pose of frame b in frame a: ``T_a_b = inv(T_lab_a) @ T_lab_b``.

    Parameters
    ----------
    T_lab_a, T_lab_b : array_like of shape (..., 4, 4)
        Poses of frames a and b in the lab, one per frame (batch axes broadcast).

    Returns
    -------
    ndarray of shape (..., 4, 4)
        ``T_a_b``; NaN (12 upper entries) where either pose is missing.
    """
    a = check_shape(T_lab_a, "(..., 4, 4)", "T_lab_a")
    b = check_shape(T_lab_b, "(..., 4, 4)", "T_lab_b")
    Ra_t = np.swapaxes(a[..., :3, :3], -1, -2)
    R = Ra_t @ b[..., :3, :3]
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = (Ra_t @ (b[..., :3, 3] - a[..., :3, 3])[..., None])[..., 0]
    return _nan_missing(out)


def check_transform(T, name: str = "T", *, atol: float = 1e-6) -> np.ndarray:
    """Check that `T` holds rigid transforms, naming the likely cause if not.

    A rigid transform has a rotation block with ``R @ R.T = I`` and ``det R = +1``
    and a bottom row ``0 0 0 1``. Frames containing NaN are missing data and pass.

    Parameters
    ----------
    T : array_like of shape (..., 4, 4)
        Transforms to check.
    name : str
        Name used in the message (e.g. ``"T_lab_thigh"``).
    atol : float
        Absolute tolerance on ``R @ R.T - I``, ``det R - 1`` and the bottom row.
        The default 1e-6 accepts matrices built from float32 data.

    Returns
    -------
    ndarray of shape (..., 4, 4)
        `T` as float64.

    Raises
    ------
    ShapeError
        If `T` is not ``(..., 4, 4)``.
    NotRigidError
        With the number of bad frames, the first one, the size of the error and the
        likely cause.
    """
    T = check_shape(T, "(..., 4, 4)", name)
    flat = T.reshape(-1, 4, 4)
    # Errors of a frame containing NaN are NaN, and NaN > atol is False: missing frames
    # pass without being singled out.
    # Entry-wise on (n,) views: much faster than batched 3x3 products.
    r = [[flat[:, i, j] for j in range(3)] for i in range(3)]
    bottom_err = np.maximum.reduce([np.abs(flat[:, 3, 0]), np.abs(flat[:, 3, 1]),
                                    np.abs(flat[:, 3, 2]), np.abs(flat[:, 3, 3] - 1.0)])
    ortho_err = np.maximum.reduce([
        np.abs(r[i][0] * r[k][0] + r[i][1] * r[k][1] + r[i][2] * r[k][2] - (i == k))
        for i in range(3) for k in range(i, 3)])
    det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
           - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
           + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
    R = flat[:, :3, :3]
    n_total = flat.shape[0]

    def fail(bad, what, cause):
        k = int(np.count_nonzero(bad))
        first = np.unravel_index(np.flatnonzero(bad)[0], T.shape[:-2]) if T.ndim > 2 else ()
        where = f" (first at index {tuple(int(i) for i in first)})" if first else ""
        raise NotRigidError(
            f"`{name}` is not a rigid transform in {k} of {n_total} frames{where}: {what}. "
            f"Likely cause: {cause}"
        )

    if np.isinf(flat).any():
        bad = np.isinf(flat).any(axis=(-2, -1))
        fail(bad, "it contains inf", "a division by zero upstream (coincident markers?).")
    bad = bottom_err > atol
    if bad.any():
        fail(bad, f"its bottom row is not [0, 0, 0, 1] (off by up to {bottom_err.max():.3g})",
             "this is not a homogeneous transform (a projection matrix, or rows and columns "
             "swapped?).")
    bad = det < 0
    if bad.any():
        fail(bad, f"det R = {det[bad][0]:.3g} < 0, a reflection",
             "a left-handed frame: two axes or a cross product's operands are swapped, or one "
             "axis was negated (e.g. to mirror a left-side segment); negate two axes instead.")
    bad = ortho_err > atol
    if bad.any():
        scale = np.sqrt(np.abs(np.einsum("nii->n", R[bad] @ np.swapaxes(R[bad], -1, -2))) / 3)
        cause = ("a filtered, interpolated or averaged transform is no longer a rotation: "
                 "filter the marker positions instead, or average rotations with "
                 "kinematics.cast.static_offset.")
        if np.abs(scale - 1).max() > 10 * atol and np.allclose(
                R[bad] @ np.swapaxes(R[bad], -1, -2),
                scale[:, None, None] ** 2 * np.eye(3), atol=10 * atol):
            cause = ("the rotation is scaled by about "
                     f"{scale[0]:.4g}: axes were not normalised, or units were mixed.")
        fail(bad, f"R @ R.T differs from I by up to {ortho_err[bad].max():.3g}", cause)
    bad = np.abs(det - 1) > atol
    if bad.any():
        fail(bad, f"det R = {det[bad][0]:.6g}, not +1",
             "the rotation block is not orthonormal (filtered or averaged?).")
    return T
