"""Joint kinematics: the distal skeletal frame relative to the proximal one.

A joint's pose is ``T_prox_dist = inv(T_lab_prox) @ T_lab_dist`` (inner letters
cancel), the distal segment's skeletal frame in the proximal segment's skeletal
frame. Its rotation gives the joint angles (a three-angle sequence, see
:mod:`kinematics.angles`), its translation the joint translations (the distal
origin in the proximal frame, metres).

The joint coordinate system (JCS) of Grood & Suntay (1983) rotates first about the
proximal segment's flexion axis, last about the distal segment's long axis, and in
between about the floating axis, their common normal. These three rotations are
exactly a body-fixed (moving axes, intrinsic) Cardan sequence of the distal frame in
the proximal frame whose first letter is the proximal flexion axis and whose last is
the distal long axis: with ISB frames (Wu et al. 2002: X anterior, Y proximal along
the long axis, Z to the right), flexion about Z, adduction/abduction about the
floating X, internal/external rotation about Y, i.e. ``sequence="ZXY",
convention="body"``. The floating axis is the second body axis after the first
rotation, ``R_Z(a) e_X``, which is perpendicular to both the proximal Z and the
distal Y, as Grood & Suntay define it. (The JCS translations along the three
non-orthogonal JCS axes differ from :func:`joint_translations`, which are in the
proximal frame's orthogonal axes.)

Clinical sign conventions (so that e.g. adduction or internal rotation are positive
on both sides although the left side is a mirror image) are not applied here: the
model layer applies them as one sign per angle and side.

Conventions (see ``docs/conventions.md``): transforms ``(..., 4, 4)``, batch axes
first, angles radians unless ``degrees=True``, NaN = missing.

References
----------
Grood ES, Suntay WJ (1983). A joint coordinate system for the clinical description
of three-dimensional motions: application to the knee. J Biomech Eng 105:136-144.
Wu G, Siegler S, Allard P, et al. (2002). ISB recommendation on definitions of joint
coordinate system of various joints for the reporting of human joint motion, part I:
ankle, hip, and spine. J Biomech 35:543-548.
"""

from __future__ import annotations

import numpy as np

from kinematics.angles import _angles_from_matrix
from kinematics.transforms import check_transform, relative

__all__ = ["joint_angles", "joint_translations"]


def joint_angles(T_lab_prox, T_lab_dist, *, sequence: str, convention: str,
                 degrees: bool = False, unwrap: bool = False) -> np.ndarray:
    """Angles of the distal skeletal frame relative to the proximal one.

    Parameters
    ----------
    T_lab_prox, T_lab_dist : array_like of shape (..., 4, 4)
        Skeletal frames of the proximal and distal segments in the lab, one per frame
        (batch axes broadcast); NaN = missing.
    sequence : str
        One of the 12 sequences, e.g. ``"ZXY"`` for ISB frames (Grood & Suntay).
    convention : {"space", "body"}
        ``"body"`` for the Grood & Suntay JCS.
    degrees : bool
        Return degrees instead of radians.
    unwrap : bool
        Unwrap along the first (time) axis (no 360 deg jumps).

    Returns
    -------
    angles : ndarray of shape (..., 3)
        Angles of ``R_prox_dist`` in the order of `sequence`'s letters, without
        clinical sign conventions; NaN where either frame is missing.

    Warns
    -----
    RuntimeWarning
        Once per call if frames are in gimbal lock (see
        :func:`kinematics.angles.angles_from_matrix`).

    Raises
    ------
    NotRigidError
        If a frame is not a rigid transform (e.g. the transforms were filtered).
    MarkerlabError
        Unknown `sequence` or `convention`.
    """
    T_prox_dist = relative(check_transform(T_lab_prox, "T_lab_prox"),
                           check_transform(T_lab_dist, "T_lab_dist"))
    return _angles_from_matrix(T_prox_dist[..., :3, :3], sequence, convention, degrees,
                               unwrap, stacklevel=2)


def joint_translations(T_lab_prox, T_lab_dist) -> np.ndarray:
    """Distal frame origin expressed in the proximal frame.

    Parameters
    ----------
    T_lab_prox, T_lab_dist : array_like of shape (..., 4, 4)
        Skeletal frames of the proximal and distal segments in the lab; NaN = missing.

    Returns
    -------
    ndarray of shape (..., 3)
        Metres, along the proximal frame's axes (``t_prox_dist``); NaN where either
        frame is missing.

    Raises
    ------
    NotRigidError
        If a frame is not a rigid transform.
    """
    return relative(check_transform(T_lab_prox, "T_lab_prox"),
                    check_transform(T_lab_dist, "T_lab_dist"))[..., :3, 3]
