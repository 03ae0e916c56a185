"""A rigid synthetic lower-limb subject with known segment poses, for the model tests.

Markers are placed in each segment's ISB skeletal frame exactly where the default model's
definitions recover that frame, so the model must return the true poses to rounding error.
"""

import numpy as np

from kinematics.angles import rotation_matrix

PW, PD = 0.24, 0.15          # pelvis width (inter-ASIS) and depth, metres
L_THIGH, L_SHANK = 0.42, 0.40
HEEL = np.array([-0.05, -0.04, 0.0])  # heel marker (foot origin) from the ankle centre, foot axes
SIGNS = {"hip_r": (1, 1, 1), "hip_l": (1, -1, -1), "knee_r": (-1, 1, 1), "knee_l": (-1, -1, -1),
         "ankle_r": (1, 1, 1), "ankle_l": (1, -1, -1)}


def harrington_local(side):
    """Hip centre in the ISB pelvis frame, Harrington et al. 2007 (mm equations), metres."""
    x = (-0.24 * PD * 1000 - 9.9) / 1000
    y = (-0.30 * PW * 1000 - 10.9) / 1000
    z = (0.33 * PW * 1000 + 7.3) / 1000
    return np.array([x, y, z if side == "r" else -z])


def _T(R=None, t=None, n=None):
    T = np.zeros((n, 4, 4))
    T[:] = np.eye(4)
    if R is not None:
        T[:, :3, :3] = R
    if t is not None:
        T[:, :3, 3] = t
    return T


def _apply(T, p):
    return np.einsum("nij,j->ni", T[:, :3, :3], p) + T[:, :3, 3]


def _tag(centre, size=0.03):
    """A square tag lying in the local x-y plane: centre and its four corners (OpenCV order)."""
    h = size / 2
    c = np.asarray(centre, float)
    return [c, c + [-h, h, 0], c + [h, h, 0], c + [h, -h, 0], c + [-h, -h, 0]]


def local_markers():
    """Marker positions in each segment's skeletal frame: {segment: {label: (3,)}}."""
    w, d = PW / 2, PD
    out = {"pelvis": {"RASI": [0, 0, w], "LASI": [0, 0, -w], "RPSI": [-d, 0, 0.045],
                      "LPSI": [-d, 0, -0.045]}}
    for k, (c, z0) in enumerate((("SAC1", -0.03), ("SAC2", 0.03), ("SAC3", 0.0))):
        for j, p in enumerate(_tag([-d - 0.02, 0.03 + 0.04 * (k == 2), z0])):
            out["pelvis"][c if j == 0 else f"{c}_c{j - 1}"] = p
    for s, S in (("r", "R"), ("l", "L")):
        lat = 1.0 if s == "r" else -1.0
        out[f"thigh_{s}"] = {f"{S}LFE": [0, -L_THIGH, 0.05 * lat], f"{S}MFE": [0, -L_THIGH, -0.05 * lat],
                             f"{S}GTR": [0, 0.02, 0.06 * lat]}
        out[f"shank_{s}"] = {f"{S}LMA": [0, 0, 0.035 * lat], f"{S}MMA": [0, 0, -0.035 * lat]}
        for seg, lab, base in ((f"thigh_{s}", f"{S}TH", -0.2), (f"shank_{s}", f"{S}SH", 0.2)):
            for k in range(3):
                centre = [0.05 + 0.01 * k, base + 0.05 * k - 0.02 * (k == 2), 0.06 * lat + 0.02 * (k == 1)]
                for j, p in enumerate(_tag(centre)):
                    out[seg][f"{lab}{k + 1}" if j == 0 else f"{lab}{k + 1}_c{j - 1}"] = p
        out[f"foot_{s}"] = {f"{S}HEE": [0, 0, 0], f"{S}TOE": [0.20, 0, 0],
                            f"{S}MT1": [0.17, 0.01, -0.03 * lat], f"{S}MT5": [0.15, 0.01, 0.04 * lat]}
    return {seg: {k: np.asarray(v, float) for k, v in m.items()} for seg, m in out.items()}


def subject(n, rng, *, angle_scale=25.0):
    """Random pelvis motion and random clinical joint angles (degrees).

    Returns (markers {label: (n,3)}, poses {segment: (n,4,4)}, angles {joint: (n,3)} degrees).
    """
    angles = {j: rng.uniform(-angle_scale, angle_scale, (n, 3)) for j in SIGNS}

    def R(j):
        raw = np.deg2rad(angles[j] * np.asarray(SIGNS[j]))
        return rotation_matrix(raw, sequence="ZXY", convention="body")

    pelvis_R = rotation_matrix(rng.uniform(-0.5, 0.5, (n, 3)), sequence="ZXY", convention="body")
    poses = {"pelvis": _T(pelvis_R, rng.uniform(-1, 1, (n, 3)) + [0, 1, 0], n)}
    for s in "rl":
        hjc = harrington_local(s)
        poses[f"thigh_{s}"] = poses["pelvis"] @ _T(t=hjc, n=n) @ _T(R(f"hip_{s}"), n=n)
        knee = np.array([0, -L_THIGH, 0])
        poses[f"shank_{s}"] = (poses[f"thigh_{s}"] @ _T(t=knee, n=n) @ _T(R(f"knee_{s}"), n=n)
                               @ _T(t=[0, -L_SHANK, 0], n=n))
        poses[f"foot_{s}"] = poses[f"shank_{s}"] @ _T(R(f"ankle_{s}"), n=n) @ _T(t=HEEL, n=n)
    markers = {}
    for seg, ms in local_markers().items():
        for label, p in ms.items():
            markers[label] = _apply(poses[seg], p)
    return markers, poses, angles
