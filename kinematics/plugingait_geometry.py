"""Plug-in Gait geometry: segment frames and joint centres from the markers (pure array maths).

Every function is vectorised over frames: points are ``(..., 3)`` lab metres, rotations
``(..., 3, 3)`` with the segment axes as columns, NaN = missing (a result from any NaN input is
NaN). Plug-in Gait's axes are X anterior, Y to the subject's **left**, Z proximal (up) for the
pelvis, thigh and shank of both sides; the foot's Z runs along the foot from the toe back to the
ankle and its X points up when the foot is flat (see ``docs/plugingait.md``).

* :func:`pelvis_axes`: Y from RASI to LASI; Z normal to the plane of the ASIS and the sacrum
  (SACR, or the mid-PSIS), up; X = Y x Z, anterior.
* :func:`hip_centre_in_pelvis`: the Davis et al. (1991) regression as Vicon uses it.
* :func:`chord`: the "chord function" that places the knee and ankle centres.
* :func:`thigh_axes`, :func:`shank_axes`, :func:`foot_axes`, :func:`heel_foot_axes`.
* :func:`progression_axes`: the lab axis the subject walks along (Vicon's rule).

References
----------
Davis RB, Ounpuu S, Tyburski D, Gage JR (1991). A gait analysis data collection and reduction
technique. Hum Mov Sci 10:575-587.
Kadaba MP, Ramakrishnan HK, Wootten ME (1990). Measurement of lower extremity kinematics during
level walking. J Orthop Res 8:383-392.
Vicon Motion Systems (2016-2018). Plug-in Gait Reference Guide; "What is the Plug-in Gait
Progression Frame and how is it used?" (Vicon support FAQ).
"""

from __future__ import annotations

import warnings

import numpy as np

from kinematics.validation import MarkerlabError, check_shape

__all__ = [
    "chord",
    "foot_axes",
    "heel_foot_axes",
    "hip_centre_in_pelvis",
    "pelvis_axes",
    "progression_axes",
    "rotate_about",
    "shank_axes",
    "thigh_axes",
]

# Davis et al. (1991): the hip centre lies at distance C = 0.115 leg length - 15.3 mm from the
# ASIS-trochanter-corrected point, at theta = 28.4 deg and beta = 18 deg; Vicon uses the rounded
# values 0.5 rad and 0.314 rad, which its outputs reproduce.
HIP_THETA = 0.5
HIP_BETA = 0.314
HIP_C_SLOPE = 0.115
HIP_C_INTERCEPT = -0.0153  # metres


def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _axes(x, y, z) -> np.ndarray:
    return np.stack([x, y, z], axis=-1)


def _points(*pairs) -> list[np.ndarray]:
    arrays = [check_shape(v, "(..., 3)", name) for v, name in pairs]
    return list(np.broadcast_arrays(*arrays))


def pelvis_axes(lasi, rasi, rear) -> np.ndarray:
    """Plug-in Gait pelvis axes.

    Parameters
    ----------
    lasi, rasi : array_like of shape (..., 3)
        Left and right anterior superior iliac spines, lab metres; NaN = missing.
    rear : array_like of shape (..., 3)
        The sacrum marker SACR, or the midpoint of LPSI and RPSI, lab metres.

    Returns
    -------
    R_lab_pelvis : ndarray of shape (..., 3, 3)
        Columns X (anterior), Y (from RASI to LASI, left), Z (normal to the ASIS-sacrum plane,
        up). The origin Plug-in Gait reports is the midpoint of the hip centres; the regression
        of :func:`hip_centre_in_pelvis` is in this frame placed at mid-ASIS.
    """
    lasi, rasi, rear = _points((lasi, "lasi"), (rasi, "rasi"), (rear, "rear"))
    y = _unit(lasi - rasi)
    z = _unit(np.cross(rasi - rear, lasi - rear))
    return _axes(np.cross(y, z), y, z)


def hip_centre_in_pelvis(*, side: str, mean_leg_length: float, asis_trochanter_distance: float,
                         inter_asis_distance: float, marker_diameter: float) -> np.ndarray:
    """Hip joint centre in the pelvis frame (origin mid-ASIS), Davis et al. (1991).

    With C = 0.115 L - 15.3 mm (L the mean of the two leg lengths, as Vicon computes it),
    theta = 0.5 rad, beta = 0.314 rad, x_dis the ASIS-trochanter distance of that side, r the
    marker radius and a half the inter-ASIS distance::

        X = C cos(theta) sin(beta) - (x_dis + r) cos(beta)
        Y = S (C sin(theta) - a)             S = +1 right, -1 left
        Z = -C cos(theta) cos(beta) - (x_dis + r) sin(beta)

    Parameters
    ----------
    side : {"left", "right"}
    mean_leg_length : float
        Mean of the left and right leg lengths, metres (Vicon scales C with the mean; the
        ASIS-trochanter distance is per side).
    asis_trochanter_distance : float
        This side's ASIS-trochanter distance, metres.
    inter_asis_distance : float
        Metres.
    marker_diameter : float
        Metres.

    Returns
    -------
    p_pelvis : ndarray of shape (3,)
        Metres, in the axes of :func:`pelvis_axes` from mid-ASIS.
    """
    if side not in ("left", "right"):
        raise MarkerlabError(f"side must be 'left' or 'right', got {side!r}.")
    s = 1.0 if side == "right" else -1.0
    c = HIP_C_SLOPE * mean_leg_length + HIP_C_INTERCEPT
    d = asis_trochanter_distance + marker_diameter / 2.0
    ct, st, cb, sb = np.cos(HIP_THETA), np.sin(HIP_THETA), np.cos(HIP_BETA), np.sin(HIP_BETA)
    return np.array([c * ct * sb - d * cb,
                     s * (c * st - inter_asis_distance / 2.0),
                     -c * ct * cb - d * sb])


def chord(marker, centre, wand, offset: float) -> np.ndarray:
    """Plug-in Gait's chord function: a joint centre from a lateral marker, the proximal centre and a wand.

    The joint centre J lies in the plane of the three points, at distance `offset` from
    `marker`, with the angle centre-J-marker a right angle (J is on the circle whose diameter is
    marker-centre), on the side of the marker-centre line away from the wand. Knee: marker KNE,
    centre the hip centre, wand THI, offset (knee width + marker diameter) / 2. Ankle: marker ANK,
    centre the knee centre, wand TIB, offset (ankle width + marker diameter) / 2.

    With u the unit vector from the marker to the centre, d their distance and w the unit
    component of (wand - marker) orthogonal to u::

        J = marker + offset (offset/d u - sqrt(1 - (offset/d)^2) w)

    Parameters
    ----------
    marker, centre, wand : array_like of shape (..., 3)
        Lab metres; NaN = missing.
    offset : float
        Metres, smaller than the marker-centre distance.

    Returns
    -------
    p_lab : ndarray of shape (..., 3)
        The joint centre; NaN where an input is missing or the points are collinear.
    """
    marker, centre, wand = _points((marker, "marker"), (centre, "centre"), (wand, "wand"))
    d = np.linalg.norm(centre - marker, axis=-1, keepdims=True)
    u = _unit(centre - marker)
    k = wand - marker
    w = _unit(k - np.sum(k * u, axis=-1, keepdims=True) * u)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = offset / d
        s = np.sqrt(1.0 - c**2)
    return marker + offset * (c * u - s * w)


def thigh_axes(hjc, kjc, knee, wand, *, side: str) -> np.ndarray:
    """Plug-in Gait thigh (femur) axes.

    Z from the knee centre to the hip centre; X normal to the plane of the hip centre, KNE and
    THI (anterior on both sides); Y = Z x X (left).

    Parameters
    ----------
    hjc, kjc, knee, wand : array_like of shape (..., 3)
        Hip centre, knee centre, KNE and THI markers, lab metres; NaN = missing.
    side : {"left", "right"}

    Returns
    -------
    R_lab_thigh : ndarray of shape (..., 3, 3)
    """
    hjc, kjc, knee, wand = _points((hjc, "hjc"), (kjc, "kjc"), (knee, "knee"), (wand, "wand"))
    s = _side_sign(side)
    z = _unit(hjc - kjc)
    x = s * _unit(np.cross(hjc - knee, wand - knee))
    return _axes(x, np.cross(z, x), z)


def shank_axes(kjc, ajc, wand, *, side: str) -> np.ndarray:
    """Plug-in Gait shank (tibia) axes, the ankle flexion axis from the tibial wand.

    Z from the ankle centre to the knee centre; X normal to the plane of the two centres and TIB
    (anterior); Y = Z x X (left), along the ankle flexion axis. This is Vicon's "torsioned"
    tibia; the knee uses it rotated about Z by the tibial torsion (:func:`rotate_about`).

    Parameters
    ----------
    kjc, ajc, wand : array_like of shape (..., 3)
        Knee centre, ankle centre and TIB marker, lab metres; NaN = missing.
    side : {"left", "right"}

    Returns
    -------
    R_lab_shank : ndarray of shape (..., 3, 3)
    """
    kjc, ajc, wand = _points((kjc, "kjc"), (ajc, "ajc"), (wand, "wand"))
    s = _side_sign(side)
    z = _unit(kjc - ajc)
    x = s * _unit(np.cross(z, wand - ajc))
    return _axes(x, np.cross(z, x), z)


def foot_axes(ajc, toe, R_lab_shank) -> np.ndarray:
    """Plug-in Gait "uncorrected" foot axes: the toe-to-ankle line and the ankle flexion axis.

    Z from TOE to the ankle centre; X = Y_shank x Z (up for a flat foot); Y = Z x X. The foot
    frame Plug-in Gait reports is this one rotated by the static offsets (plantar flexion about
    Y, then rotation about X).

    Parameters
    ----------
    ajc, toe : array_like of shape (..., 3)
        Ankle centre and TOE marker, lab metres; NaN = missing.
    R_lab_shank : array_like of shape (..., 3, 3)
        Shank axes (:func:`shank_axes`); its Y is the ankle flexion axis.

    Returns
    -------
    R_lab_foot : ndarray of shape (..., 3, 3)
    """
    ajc, toe = _points((ajc, "ajc"), (toe, "toe"))
    flexion = check_shape(R_lab_shank, "(..., 3, 3)", "R_lab_shank")[..., :, 1]
    z = _unit(ajc - toe)
    x = _unit(np.cross(flexion, z))
    return _axes(x, np.cross(z, x), z)


def heel_foot_axes(heel, toe, R_lab_shank, *, flat_foot: bool, sole_delta: float = 0.0,
                   up: int = 2) -> np.ndarray:
    """Plug-in Gait static foot axes: the toe-to-heel line and the ankle flexion axis.

    As :func:`foot_axes` with Z from TOE to HEE. With the flat-foot option the heel is taken at
    the toe marker's height plus `sole_delta` along the lab vertical, so that the foot's long axis
    is parallel to the floor.

    Parameters
    ----------
    heel, toe : array_like of shape (..., 3)
        HEE and TOE markers, lab metres; NaN = missing.
    R_lab_shank : array_like of shape (..., 3, 3)
    flat_foot : bool
    sole_delta : float
        Heel minus toe sole thickness, metres.
    up : int
        Index of the lab's vertical axis (2: Z up, markerlab's and Vicon's lab frame).

    Returns
    -------
    R_lab_foot : ndarray of shape (..., 3, 3)
    """
    heel, toe = _points((heel, "heel"), (toe, "toe"))
    if flat_foot:
        heel = heel.copy()
        heel[..., up] = toe[..., up] + sole_delta
    return foot_axes(heel, toe, R_lab_shank)


def rotate_about(R, angle, axis: int) -> np.ndarray:
    """Rotate frames about one of their own axes: ``R @ R_axis(angle)``.

    Parameters
    ----------
    R : array_like of shape (..., 3, 3)
    angle : float or array_like of shape (...)
        Radians, right-handed.
    axis : {0, 1, 2}
        X, Y or Z of the frame.

    Returns
    -------
    ndarray of shape (..., 3, 3)
    """
    R = check_shape(R, "(..., 3, 3)", "R")
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    E = np.zeros(np.shape(c) + (3, 3))
    E[..., axis, axis] = 1.0
    E[..., i, i] = c
    E[..., j, j] = c
    E[..., i, j] = -s
    E[..., j, i] = s
    return R @ E


def progression_axes(lasi, rasi, rear, *, threshold: float = 0.8, up: int = 2,
                     where: str = "the trial") -> np.ndarray:
    """The progression frame: the lab axis the subject walks along (Vicon's rule).

    If LASI moves more than `threshold` between its first and last valid frames, the direction
    of progression is the horizontal lab axis (X or Y) along which it moved most, signed. Else it
    is the axis closest to the direction the pelvis faces (rear to mid-ASIS) averaged over the
    middle 10% of the trial's frames (frames with all pelvis markers only); if there is no such
    frame (a trial shorter than 10 frames), it is +X, with a warning.

    Parameters
    ----------
    lasi, rasi, rear : array_like of shape (n_frames, 3)
        Lab metres; NaN = missing.
    threshold : float
        Metres (Vicon: 800 mm).
    up : int
        Index of the lab's vertical axis.
    where : str
        Named in the warning.

    Returns
    -------
    R_lab_progression : ndarray of shape (3, 3)
        Columns: X forward (the progression axis), Y = Z x X (left), Z the lab vertical; NaN
        when LASI is never seen.
    """
    lasi = check_shape(lasi, "(n, 3)", "lasi")
    rasi = check_shape(rasi, "(n, 3)", "rasi")
    rear = check_shape(rear, "(n, 3)", "rear")
    horizontal = [k for k in range(3) if k != up]
    seen = np.flatnonzero(np.isfinite(lasi).all(axis=1))
    if seen.size == 0:
        return np.full((3, 3), np.nan)
    travel = lasi[seen[-1]] - lasi[seen[0]]
    if np.linalg.norm(travel) > threshold:
        direction = travel
    else:
        n = lasi.shape[0]
        k = n // 10
        start = (n - k) // 2
        facing = (0.5 * (lasi + rasi) - rear)[start:start + k]
        facing = facing[np.isfinite(facing).all(axis=1)]
        if facing.shape[0] == 0:
            warnings.warn(f"{where}: the pelvis is not seen in the middle 10% of the frames, so the "
                          "direction of progression is taken as the lab's +X axis.", RuntimeWarning,
                          stacklevel=2)
            direction = np.zeros(3)
            direction[horizontal[0]] = 1.0
        else:
            direction = facing.mean(axis=0)
    axis = horizontal[int(np.argmax(np.abs(direction[horizontal])))]
    x = np.zeros(3)
    x[axis] = 1.0 if direction[axis] >= 0 else -1.0
    z = np.zeros(3)
    z[up] = 1.0
    return _axes(x, np.cross(z, x), z)


def _side_sign(side: str) -> float:
    if side not in ("left", "right"):
        raise MarkerlabError(f"side must be 'left' or 'right', got {side!r}.")
    return -1.0 if side == "left" else 1.0
