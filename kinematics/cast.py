"""Calibrated anatomical system technique (CAST): skeletal frames from technical clusters.

During a static trial both a segment's technical frame ``T_lab_seg`` (from its marker
cluster, :func:`kinematics.frames.fit_pose` or
:func:`kinematics.frames.segment_frame`) and its skeletal (anatomical) frame
``T_lab_skel`` (from landmarks, :func:`kinematics.frames.skeletal_frame`) are known.
The constant offset ``T_seg_skel = inv(T_lab_seg) @ T_lab_skel`` is fixed to the
rigid segment; in a movement trial, where the landmarks are not seen,
``T_lab_skel = T_lab_seg @ T_seg_skel`` (inner letters cancel). Cappozzo et al. 1995.

The static offset is averaged over the static trial's frames: translations by their
mean, rotations by the chordal L2 mean (the rotation nearest, in the Frobenius norm,
to the sum of the per-frame rotation matrices: its SVD projection onto SO(3);
Moakher 2002). An element-wise mean of rotation matrices is not a rotation.

Conventions (see ``docs/conventions.md``): transforms ``(..., 4, 4)``, metres,
NaN = missing.

References
----------
Cappozzo A, Catani F, Della Croce U, Leardini A (1995). Position and orientation in
space of bones during movement: anatomical frame definition and determination. Clin
Biomech 10(4):171-178.
Moakher M (2002). Means and averaging in the group of rotations. SIAM J Matrix Anal
Appl 24(1):1-16.
"""

from __future__ import annotations

import warnings

import numpy as np

from kinematics.transforms import _nan_missing, check_transform, relative
from kinematics.validation import MarkerlabError, check_shape

__all__ = ["skeletal_from_segment", "static_offset"]


def static_offset(T_lab_seg_static, T_lab_skel_static, *,
                  max_rotation_spread: float = np.deg2rad(2.0),
                  max_translation_spread: float = 0.005) -> np.ndarray:
    """Constant pose of the skeletal frame in the segment frame, from a static trial.

    Parameters
    ----------
    T_lab_seg_static : array_like of shape (N, 4, 4)
        Technical (cluster) frame in the lab, one per static frame; NaN = missing.
    T_lab_skel_static : array_like of shape (N, 4, 4)
        Skeletal (anatomical) frame in the lab, same frames; NaN = missing.
    max_rotation_spread : float
        Radians. If a frame's relative rotation is further than this from the mean, a
        ``RuntimeWarning`` says the subject or a cluster moved. Default 2 degrees.
    max_translation_spread : float
        Metres. The same for the relative translation. Default 5 mm.

    Returns
    -------
    T_seg_skel : ndarray of shape (4, 4)
        The averaged offset: a proper rigid transform (chordal L2 rotation mean, mean
        translation), over the frames where both inputs are present.

    Raises
    ------
    MarkerlabError
        If no frame has both transforms (all NaN), or the shapes differ.
    NotRigidError
        If an input is not a rigid transform (e.g. it was filtered).
    """
    seg = check_transform(check_shape(T_lab_seg_static, "(N, 4, 4)", "T_lab_seg_static"),
                          "T_lab_seg_static")
    skel = check_transform(check_shape(T_lab_skel_static, "(N, 4, 4)", "T_lab_skel_static"),
                           "T_lab_skel_static")
    if seg.shape != skel.shape:
        raise MarkerlabError(
            f"`T_lab_seg_static` has {seg.shape[0]} frames and `T_lab_skel_static` "
            f"{skel.shape[0]}; give both for the same static frames.")
    rel = relative(seg, skel)
    valid = ~np.isnan(rel).any(axis=(-2, -1))
    n = int(np.count_nonzero(valid))
    if n == 0:
        raise MarkerlabError(
            f"None of the {seg.shape[0]} static frames has both the segment and the "
            "skeletal frame (all NaN): check that the static trial sees the cluster and "
            "the landmark markers at the same time.")
    R = rel[valid, :3, :3]
    t = rel[valid, :3, 3]
    U, _, Vt = np.linalg.svd(R.sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R_mean = U @ D @ Vt
    t_mean = t.mean(axis=0)

    cos = (np.einsum("ij,nij->n", R_mean, R) - 1.0) / 2.0        # trace(R_mean^T R_n)
    spread_rot = float(np.arccos(np.clip(cos, -1.0, 1.0)).max())
    spread_tr = float(np.linalg.norm(t - t_mean, axis=-1).max())
    if spread_rot > max_rotation_spread or spread_tr > max_translation_spread:
        warnings.warn(
            f"The static offset varies across the {n} static frames by up to "
            f"{np.rad2deg(spread_rot):.2f} deg and {spread_tr * 1e3:.1f} mm (limits "
            f"{np.rad2deg(max_rotation_spread):.2f} deg, {max_translation_spread * 1e3:.1f} "
            "mm): the subject moved or a cluster slid during the static trial. Use a "
            "steadier part of the trial.", RuntimeWarning, stacklevel=2)
    T = np.eye(4)
    T[:3, :3] = R_mean
    T[:3, 3] = t_mean
    return T


def skeletal_from_segment(T_lab_seg, T_seg_skel) -> np.ndarray:
    """Skeletal frames from technical frames and the static offset.

    ``T_lab_skel = T_lab_seg @ T_seg_skel``.

    Parameters
    ----------
    T_lab_seg : array_like of shape (..., 4, 4)
        Technical (cluster) frame in the lab per frame; NaN = missing.
    T_seg_skel : array_like of shape (4, 4) or (..., 4, 4)
        Skeletal frame in the technical frame (from :func:`static_offset`); batch axes
        broadcast with `T_lab_seg`'s.

    Returns
    -------
    T_lab_skel : ndarray of shape (..., 4, 4)
        NaN (12 upper entries) where `T_lab_seg` is missing.
    """
    T_lab_seg = check_shape(T_lab_seg, "(..., 4, 4)", "T_lab_seg")
    T_seg_skel = check_shape(T_seg_skel, "(..., 4, 4)", "T_seg_skel")
    return _nan_missing(T_lab_seg @ T_seg_skel)
