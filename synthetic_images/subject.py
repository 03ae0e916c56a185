"""A lower-limb subject: segments, landmark sites, tag clusters and body capsules in gait.

The subject is posed by forward kinematics. Its internal segment frames follow ISB (Wu et
al. 2002) as the default model does: x anterior, y superior (proximal), z to the subject's
right on both sides; the pelvis origin is mid-ASIS, the thigh origin the hip centre placed by
the Harrington et al. (2007) regression, the shank and foot origins the knee and ankle
centres. Joint rotations are body Z-X-Y (Grood & Suntay 1983): flexion about z, ab/adduction
about the floating x, rotation about y, with the default model's signs (left ab/adduction and
rotation mirrored), so the internal angles are close to what the model measures. The truth
written by a session is nevertheless computed by applying the model to the true marker
positions (see :mod:`synthetic_images.session`).

Gait: each angle is a periodic cubic spline through values read off the mean adult curves
of Winter (1991, *The biomechanics and motor control of human gait*) and Perry (1992), at
0, 10, ..., 100 % of the stride (right heel strike at 0 %); the left side lags half a stride.
The pelvis travels at constant speed; its height is set each frame so that the lower foot
sole touches the floor (z = 0). Segment lengths scale with the height (Winter's
anthropometric fractions).

Frames and units: lab metres, Z up; the subject walks along +X. Times in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from kinematics.validation import MarkerlabError

__all__ = [
    "CLUSTERS",
    "MEDIAL",
    "SEGMENTS",
    "SITE_GEOMETRY",
    "SPHERE_SITES",
    "Subject",
    "SubjectError",
    "SubjectState",
]

SEGMENTS = ("pelvis", "thigh_r", "thigh_l", "shank_r", "shank_l", "foot_r", "foot_l")
MEDIAL = ("LMFE", "RMFE", "LMMA", "RMMA")
CLUSTERS = {
    "pelvis": ("SAC1", "SAC2", "SAC3"),
    "thigh_r": ("RTH1", "RTH2", "RTH3"),
    "thigh_l": ("LTH1", "LTH2", "LTH3"),
    "shank_r": ("RSH1", "RSH2", "RSH3"),
    "shank_l": ("LSH1", "LSH2", "LSH3"),
}

# stride phase 0, 0.1, ..., 1.0 (right heel strike at 0), degrees, right side
_PHASE = np.linspace(0.0, 1.0, 11)
_CURVES = {
    "hip": {"flexion": [30, 25, 15, 5, -3, -10, -5, 15, 28, 32, 30],
            "adduction": [2, 6, 5, 3, 0, -3, -6, -4, -2, 0, 2],
            "internal_rotation": [3, 5, 4, 2, 0, -3, -5, -2, 2, 3, 3]},
    "knee": {"flexion": [5, 18, 15, 8, 5, 10, 35, 60, 55, 25, 5],
             "adduction": [0, 1, 1, 1, 0, 0, 2, 3, 2, 1, 0],
             "internal_rotation": [2, 4, 5, 3, 0, -3, -6, -4, 0, 2, 2]},
    "ankle": {"dorsiflexion": [0, -5, 3, 8, 10, 5, -15, -8, 0, 2, 0],
              "inversion": [2, -2, -3, -2, 0, 4, 8, 6, 4, 3, 2],
              "internal_rotation": [-2, 0, 2, 3, 2, 0, -3, -4, -3, -2, -2]},
}
# Static trial: feet apart (each hip abducted 8 deg, ankles about 0.45 m apart) and toes turned
# out, as labs ask, so that the medial knee and ankle tags look through the gap between the legs
_STATIC = {"hip": (3.0, -8.0, -5.0), "knee": (4.0, 0.5, 1.0), "ankle": (2.0, 1.0, 0.0)}
#: Static trial: standing facing this many degrees from the walking direction (about +Z).
STATIC_TURN = 0.0
#: Body capsules: thigh capsule's lower end above the knee centre and its radius (slimmer than
#: mid-thigh, so the knee is about as wide as the epicondyles), shank capsule's upper end below
#: the knee centre (its end sphere is the knee), metres.
BODY = {"thigh_end": 0.10, "thigh_radius": 0.06, "shank_top": 0.01}
#: Tag sites (right side; the left mirrors z): print normals in the segment frame, the stand-off
#: of the epicondyle and malleolus tags from the skin (m), the tag size of the small sites (m),
#: and the foot tags: on the dorsum of the forefoot and heel, tilted 50 deg from the vertical
#: (medially for the first metatarsal, laterally for the others), their centre (x, height above
#: the sole, z) 15 mm off the skin; the heel tag on a bracket behind the heel (11 cm behind the
#: ankle centre, clear of the lateral malleolus tag for the front camera). The cameras stand at
#: the corners of the volume, 45 deg off the walkway (synthetic_images.rig), so the tags face
#: straight sideways (the PSIS straight back), 14 deg up: each is seen by the front and the back
#: camera of its side (the PSIS by both back cameras, the medial tags by the other side's
#: cameras between the legs) at about 45 deg, whichever way the thigh and shank swing (a lateral
#: normal is their flexion axis). The medial malleolus tag is not tilted (tilted, its upper
#: edge would dip into the shank above it).
SITE_GEOMETRY = {
    "standoff": 0.01, "small": 0.06,
    "asi": (0.0, 0.25, 1.0), "psi": (-1.0, 0.25, 0.0),
    "lfe": (0.0, 0.25, 1.0), "mfe": (0.0, 0.25, -1.0), "lma": (0.0, 0.25, 1.0), "mma": (0.0, 0.0, -1.0),
    "hee_local": (-0.11, 0.053, 0.032), "hee": (0.0, 0.643, 0.766),
    "toe_local": (0.20, 0.053, 0.032), "toe": (0.0, 0.643, 0.766),
    "mt": (0.15, 0.13, 0.053, 0.032), "mt1": (0.0, 0.643, -0.766), "mt5": (0.0, 0.643, 0.766),
}
#: Sphere markers (``Subject(site_geometry=SPHERE_SITES)``): the sites of SITE_GEOMETRY, except
#: the fifth metatarsal head, whose sphere sits on the lateral border of the forefoot (facing
#: sideways, 2.5 cm lower than the heel and toe, whose lateral sites it shares with the tags'
#: roof otherwise). Heel, toe and fifth metatarsal are then the corners of a triangle, so the
#: three pose the foot while the first metatarsal sphere (medial) is hidden; at the tags' sites
#: the three centres are in a line (the tags' corners, not their centres, pose the foot).
SPHERE_SITES = {**SITE_GEOMETRY,
                "mt5_local": (0.13, 0.028, 0.0268), "mt5": (0.0, 0.126, 0.992)}
#: The pelvis cluster: a plate on the right flank between the iliac crest and the trochanter, its
#: three tags in a row (fore and aft), facing laterally and a little up (centre, normal, up).
PELVIS_CLUSTER = ((-0.10, 0.13, 0.11), (0.0, 0.25, 1.0), (0.0, 1.0, 0.0))
#: Thigh and shank cluster plates: where they sit round the limb (direction from its axis in the
#: segment frame, right side: antero-lateral, clear of the trochanter and epicondyle tags) and
#: which way they face (straight out sideways, on an angled base; tilted up, the long plates'
#: upper ends would dip into the limb).
LIMB_CLUSTERS = {"thigh": ((0.5, 0.0, 0.87), (0.0, 0.0, 1.0)),
                 "shank": ((0.55, 0.0, 0.84), (0.0, 0.0, 1.0))}
# Pelvis angles (degrees): anterior tilt about z (negative raw), obliquity about x, rotation about y
_PELVIS_MEAN_TILT = -9.0


class SubjectError(MarkerlabError):
    """A subject parameter is invalid."""


@dataclass(frozen=True)
class Site:
    """A landmark tag on a segment: its centre and the outward normal of its print in the segment
    frame, and its size (side of the black square, metres; None = the marker set's)."""

    segment: str
    local: tuple
    normal: tuple
    size: float | None = None


@dataclass(frozen=True)
class SubjectState:
    """The subject at a set of times.

    Attributes
    ----------
    T_lab_seg : dict str -> ndarray (n, 4, 4)
        Internal segment frames (ISB-like, see module docstring).
    angles : dict str -> ndarray (n, 3)
        The internal joint angles used to pose it, degrees, in the model's sign convention.
    """

    times: np.ndarray
    T_lab_seg: dict
    angles: dict


@dataclass(frozen=True)
class Subject:
    """Body geometry and gait of a lower-limb subject.

    Parameters
    ----------
    height : float
        Standing height, metres; segment lengths scale with it.
    speed : float
        Walking speed, m/s.
    start : (float, float)
        Lab (X, Y) of mid-ASIS at time 0 of the walking trial, metres.
    heading : float
        Walking direction, radians from lab +X about +Z.
    stride_time : float
        Seconds per stride.
    phase : float
        Stride phase at time 0 (0 = right heel strike).
    site_geometry : mapping, optional
        Where the landmark markers sit (the keys of :data:`SITE_GEOMETRY`, its default;
        :data:`SPHERE_SITES` for sphere markers).
    """

    height: float = 1.75
    speed: float = 1.1
    start: tuple = (-1.5, 0.0)
    heading: float = 0.0
    stride_time: float = 1.1
    phase: float = 0.0
    site_geometry: dict | None = field(default=None, repr=False)
    sites: dict = field(init=False, repr=False)

    def __post_init__(self):
        if not 1.0 <= float(self.height) <= 2.3:
            raise SubjectError(f"Expected a subject `height` between 1.0 and 2.3 m, got {self.height!r}.")
        if not float(self.stride_time) > 0:
            raise SubjectError(f"Expected a positive `stride_time`, got {self.stride_time!r}.")
        object.__setattr__(self, "sites", self._sites())

    # -------------------------------------------------------------- geometry
    @property
    def pelvis_width(self) -> float:
        """Inter-ASIS distance, metres."""
        return 0.134 * self.height

    @property
    def pelvis_depth(self) -> float:
        """Mid-ASIS to mid-PSIS, metres."""
        return 0.088 * self.height

    @property
    def thigh_length(self) -> float:
        return 0.245 * self.height

    @property
    def shank_length(self) -> float:
        return 0.246 * self.height

    @property
    def ankle_height(self) -> float:
        return 0.039 * self.height

    def hip_centre(self, side: int) -> np.ndarray:
        """Harrington et al. (2007) hip centre in the pelvis frame; side +1 right, -1 left."""
        pw, pd = self.pelvis_width, self.pelvis_depth
        return np.array([-0.24 * pd - 0.0099, -0.30 * pw - 0.0109, side * (0.33 * pw + 0.0073)])

    def _sites(self) -> dict:
        pw, pd = self.pelvis_width, self.pelvis_depth
        lt, ls, ah = self.thigh_length, self.shank_length, self.ankle_height
        g = SITE_GEOMETRY if self.site_geometry is None else self.site_geometry
        so, sm = g["standoff"], g["small"]
        s = {}
        for side, p in ((1, "R"), (-1, "L")):
            sd = "r" if side > 0 else "l"
            s[f"{p}ASI"] = Site("pelvis", (0.0, 0.0, side * pw / 2), _side(g["asi"], side))
            s[f"{p}PSI"] = Site("pelvis", (-pd, 0.0, side * 0.055), _side(g["psi"], side), sm)
            s[f"{p}GTR"] = Site(f"thigh_{sd}", (0.0, -0.02, side * 0.088), (0.0, 0.0, side))
            # epicondyles and malleoli: tags on stand-off bases, lateral and medial at the same
            # distance from the segment's long axis (their midpoints are the joint centres)
            ze = 0.05 + so
            s[f"{p}LFE"] = Site(f"thigh_{sd}", (0.0, -lt, side * ze), _side(g["lfe"], side), sm)
            s[f"{p}MFE"] = Site(f"thigh_{sd}", (0.0, -lt, -side * ze), _side(g["mfe"], side), sm)
            zm = 0.037 + so
            s[f"{p}LMA"] = Site(f"shank_{sd}", (0.0, -ls - 0.005, side * zm), _side(g["lma"], side), sm)
            s[f"{p}MMA"] = Site(f"shank_{sd}", (0.0, -ls + 0.005, -side * zm), _side(g["mma"], side), sm)
            # heel and toe: lateral, at one height and one distance from the foot's long axis
            # (the line through them is parallel to it)
            for name in ("HEE", "TOE"):
                x, y, z = g[f"{name.lower()}_local"]
                s[f"{p}{name}"] = Site(f"foot_{sd}", (x, -ah + y, side * z), _side(g[name.lower()], side), sm)
            # first and fifth metatarsal heads: tags on the dorsum of the forefoot, turned
            # medially and laterally like a roof
            x1, x5, y, z = g["mt"]
            s[f"{p}MT1"] = Site(f"foot_{sd}", (x1, -ah + y, -side * z), _side(g["mt1"], side), sm)
            if "mt5_local" in g:                         # the fifth metatarsal placed on its own
                x5, y5, z5 = g["mt5_local"]
                s[f"{p}MT5"] = Site(f"foot_{sd}", (x5, -ah + y5, side * z5), _side(g["mt5"], side), sm)
            else:
                s[f"{p}MT5"] = Site(f"foot_{sd}", (x5, -ah + y, side * z), _side(g["mt5"], side), sm)
        return s

    @property
    def landmarks(self) -> tuple[str, ...]:
        return tuple(self.sites)

    @property
    def clusters(self) -> dict:
        """Cluster tag labels per segment (:data:`CLUSTERS`)."""
        return CLUSTERS

    def capsules(self) -> dict:
        """Body capsules per segment: (a (3,), b (3,), radius) in the segment frame. The pelvis is
        narrower than the inter-ASIS width and its back 12 mm in front of the PSIS, so the ASIS
        and PSIS tags (on stand-offs over the bone) clear it."""
        lt, ls, ah = self.thigh_length, self.shank_length, self.ankle_height
        caps = {"pelvis": ((-0.07, -0.045, -0.04), (-0.07, -0.045, 0.04), 0.072)}
        tb, tr, sa = BODY["thigh_end"], BODY["thigh_radius"], BODY["shank_top"]
        for side, sd in ((1, "r"), (-1, "l")):
            caps[f"thigh_{sd}"] = ((0.0, -0.06, side * 0.01), (0.0, -lt + tb, 0.0), tr)
            caps[f"shank_{sd}"] = ((0.0, -sa, 0.0), (0.0, -ls + 0.07, 0.0), 0.048)
            caps[f"foot_{sd}"] = ((-0.03, -ah + 0.028, 0.0), (0.16, -ah + 0.024, 0.0), 0.027)
        return caps

    def cluster_mounts(self) -> dict:
        """Pose of each cluster plate in its segment frame: (centre (3,), normal (3,), up (3,))."""
        lt, ls = self.thigh_length, self.shank_length
        mounts = {"pelvis": PELVIS_CLUSTER}
        for side, sd in ((1, "r"), (-1, "l")):
            # thigh plate between the trochanter and epicondyle tags, shank plate above the
            # malleoli; both antero-lateral, facing sideways (LIMB_CLUSTERS)
            at, n = (np.asarray(_side(v, side)) for v in LIMB_CLUSTERS["thigh"])
            mounts[f"thigh_{sd}"] = (tuple(0.085 * at / np.linalg.norm(at) + [0, -(0.02 + lt) / 2, 0]),
                                     tuple(n), (0, 1, 0))
            at, n = (np.asarray(_side(v, side)) for v in LIMB_CLUSTERS["shank"])
            mounts[f"shank_{sd}"] = (tuple(0.064 * at / np.linalg.norm(at) + [0, -0.49 * ls, 0]),
                                     tuple(n), (0, 1, 0))
        return mounts

    # -------------------------------------------------------------- motion
    def _gait_angles(self, phase: np.ndarray) -> dict:
        out = {}
        for joint, curves in _CURVES.items():
            for side, sd in ((0.0, "r"), (0.5, "l")):
                ph = np.mod(phase - side, 1.0)
                cols = [CubicSpline(_PHASE, np.asarray(v, float), bc_type="periodic")(ph)
                        for v in curves.values()]
                out[f"{joint}_{sd}"] = np.stack(cols, axis=-1)
        return out

    def state(self, times, *, static: bool = False, position=(0.3, -0.3)) -> SubjectState:
        """Segment poses at `times`.

        Parameters
        ----------
        times : array_like of shape (n,)
            Seconds from the start of the trial.
        static : bool
            Standing still at `position` (lab X, Y of mid-ASIS), facing :data:`STATIC_TURN`
            degrees from `heading` (anticlockwise seen from above).
        """
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        n = t.size
        heading = self.heading + (np.deg2rad(STATIC_TURN) if static else 0.0)
        if static:
            angles = {f"{j}_{sd}": np.tile(v, (n, 1)) for j, v in _STATIC.items() for sd in "rl"}
            phase = np.zeros(n)
            xy = np.tile(np.asarray(position, float), (n, 1))
            pelvis = np.tile([_PELVIS_MEAN_TILT, 0.0, 0.0], (n, 1))
        else:
            phase = self.phase + t / self.stride_time
            angles = self._gait_angles(phase)
            d = np.array([np.cos(self.heading), np.sin(self.heading)])
            lateral = np.array([-d[1], d[0]])
            sway = 0.02 * np.sin(2 * np.pi * phase)
            xy = np.asarray(self.start, float) + np.outer(self.speed * t, d) + np.outer(sway, lateral)
            w = 2 * np.pi * phase
            pelvis = np.stack([_PELVIS_MEAN_TILT + 2.0 * np.sin(2 * w),
                               4.0 * np.sin(w + 0.3), -5.0 * np.sin(w)], axis=-1)
        # pelvis orientation: ISB axes x anterior -> heading, y -> lab Z, z -> right
        c, s = np.cos(heading), np.sin(heading)
        R0 = np.array([[c, 0.0, s], [s, 0.0, -c], [0.0, 1.0, 0.0]])
        R_pel = R0 @ _zxy(pelvis)
        T = {}
        Tp = np.tile(np.eye(4), (n, 1, 1))
        Tp[:, :3, :3] = R_pel
        Tp[:, :2, 3] = xy
        T["pelvis"] = Tp
        mirror = {"r": np.array([1.0, 1.0, 1.0]), "l": np.array([1.0, -1.0, -1.0])}
        for side, sd in ((1, "r"), (-1, "l")):
            m = mirror[sd]
            hip = angles[f"hip_{sd}"] * m
            knee = angles[f"knee_{sd}"] * m * np.array([-1.0, 1.0, 1.0])
            ankle = angles[f"ankle_{sd}"] * m
            T[f"thigh_{sd}"] = T["pelvis"] @ _joint(hip, self.hip_centre(side))
            T[f"shank_{sd}"] = T[f"thigh_{sd}"] @ _joint(knee, [0.0, -self.thigh_length, 0.0])
            T[f"foot_{sd}"] = T[f"shank_{sd}"] @ _joint(ankle, [0.0, -self.shank_length, 0.0])
        # height: the lower sole point of either foot on the floor
        ah = self.ankle_height
        soles = np.array([[-0.04, -ah, 0.0, 1.0], [0.17, -ah, 0.0, 1.0]])
        z = np.min([np.min((T[f"foot_{sd}"] @ soles.T)[:, 2, :], axis=1) for sd in "rl"], axis=0)
        for name in T:
            T[name] = T[name].copy()
            T[name][:, 2, 3] -= z
        return SubjectState(t, {k: T[k] for k in SEGMENTS}, angles)


def _side(v, side: int) -> tuple:
    """A right-side vector of a segment frame mirrored to `side` (+1 right, -1 left): z flips."""
    return (float(v[0]), float(v[1]), side * float(v[2]))


def _zxy(angles_deg: np.ndarray) -> np.ndarray:
    """Body Z-X-Y rotation matrices (n, 3, 3) from (n, 3) degrees."""
    return Rotation.from_euler("ZXY", np.asarray(angles_deg, float), degrees=True).as_matrix()


def _joint(angles_deg: np.ndarray, offset) -> np.ndarray:
    n = angles_deg.shape[0]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = _zxy(angles_deg)
    T[:, :3, 3] = offset
    return T
