"""The walking subject dressed in Vicon Plug-in Gait's lower-body marker set, as ArUco tags.

:class:`PlugInGaitSubject` is :class:`synthetic_images.subject.Subject` (same bones, gait and
body) wearing the sixteen markers of Plug-in Gait's lower body (:data:`kinematics.plugingait.MARKERS`)
instead of markerlab's landmark tags and cluster plates. Each is a flat tag whose centre is
where the Plug-in Gait reference guide (Vicon 2016-2018; Davis et al. 1991) puts the marker's
centre, placed from the subject's bone geometry (segment frames of the subject module: x
anterior, y proximal, z to the right; left side mirrored):

====  ======================================================================================
ASI   on the anterior superior iliac spine (the subject's ASIS landmark), facing sideways
PSI   on the posterior superior iliac spine, facing back
THI   a skin tag on the lateral thigh, 60 % of the way from the hip to the knee centre, in the
      plane of the hip centre, the knee centre and the knee flexion axis (the thigh wand's plane)
KNE   on the lateral femoral epicondyle, on the knee flexion axis
TIB   a skin tag on the lateral shank, 55 % of the way from the knee to the ankle centre, in the
      plane of the knee centre, the ankle centre and the ankle flexion axis (no tibial torsion)
ANK   on the lateral malleolus, on the ankle flexion axis
TOE   over the second metatarsal head, on the dorsum of the forefoot
HEE   on the calcaneus, at the toe tag's height above the sole
====  ======================================================================================

The PSIS, knee and ankle tags are 60 mm tags (the subject module's small sites), the others
70 mm (the marker set's tag size: the foot tags are seen obliquely). The knee and ankle tags stand :data:`STANDOFF` off the skin over the epicondyle and malleolus,
as the centre of a sphere of twice that diameter would: :func:`subject_measurements` therefore
gives Plug-in Gait a marker diameter of ``2 * STANDOFF``, and the chord function puts the knee
and ankle centres exactly at the subject's when the hip centre is the subject's. The foot tags
lie at one height above the sole; in the static trial the subject stands on the front of the sole
with the heel raised (the foot 7 deg from level in the static posture of
:mod:`synthetic_images.subject`), so the flat-foot option is off: the heel tag is taken where it
is, not at the toe tag's height.

Frames and units: segment frames of :mod:`synthetic_images.subject`, metres.
"""

from __future__ import annotations

import numpy as np

from kinematics.files import atomic_write_text
from synthetic_images.subject import SITE_GEOMETRY, Site, Subject

__all__ = ["MARKERS", "STANDOFF", "PlugInGaitSubject", "subject_measurements", "subject_toml"]

#: The Plug-in Gait lower-body markers the subject wears (Vicon's labels, left then right).
MARKERS = tuple(f"{p}{m}" for p in "LR" for m in ("ASI", "PSI", "THI", "KNE", "TIB", "ANK", "HEE", "TOE"))
#: Distance of the knee and ankle tag centres from the skin over the bone, metres.
STANDOFF = SITE_GEOMETRY["standoff"]
#: Half the distance between the femoral epicondyles and between the malleoli, metres (the
#: subject module's bone geometry).
KNEE_HALF_WIDTH, ANKLE_HALF_WIDTH = 0.05, 0.037
#: Where the thigh and shank tags sit: fraction of the segment's length from its proximal joint
#: centre, and distance from the segment's long axis (metres; the thigh body is 60 mm in radius,
#: the shank 48 mm, and the tags stand a little off it so that a tilted tag clears the skin).
THIGH_TAG, SHANK_TAG = (0.60, 0.085), (0.55, 0.072)
#: Foot tags in the foot frame (x from the ankle centre, height above the sole, z lateral),
#: metres: over the second metatarsal head and on a bracket behind the heel, at one height; the
#: tags are tilted 50 deg laterally (as the subject module's foot tags) and their plane passes
#: 11 mm clear of the 27 mm forefoot body.
TOE_LOCAL, HEEL_LOCAL = (0.15, 0.060, 0.02), (-0.11, 0.060, 0.032)


def _mirror(v, side: int) -> tuple:
    return (float(v[0]), float(v[1]), side * float(v[2]))


class PlugInGaitSubject(Subject):
    """The subject of :class:`synthetic_images.subject.Subject` wearing Plug-in Gait's markers
    (see the module docstring): no cluster plates; :attr:`landmarks` is :data:`MARKERS`."""

    def _sites(self) -> dict:
        pw, pd = self.pelvis_width, self.pelvis_depth
        lt, ls, ah = self.thigh_length, self.shank_length, self.ankle_height
        g, so, small = SITE_GEOMETRY, STANDOFF, SITE_GEOMETRY["small"]
        s = {}
        for side, p in ((-1, "L"), (1, "R")):
            sd = "r" if side > 0 else "l"
            s[f"{p}ASI"] = Site("pelvis", (0.0, 0.0, side * pw / 2), _mirror(g["asi"], side))
            s[f"{p}PSI"] = Site("pelvis", (-pd, 0.0, side * 0.055), _mirror(g["psi"], side), small)
            s[f"{p}THI"] = Site(f"thigh_{sd}", (0.0, -THIGH_TAG[0] * lt, side * THIGH_TAG[1]),
                                _mirror(g["lfe"], side))
            s[f"{p}KNE"] = Site(f"thigh_{sd}", (0.0, -lt, side * (KNEE_HALF_WIDTH + so)),
                                _mirror(g["lfe"], side), small)
            s[f"{p}TIB"] = Site(f"shank_{sd}", (0.0, -SHANK_TAG[0] * ls, side * SHANK_TAG[1]),
                                _mirror(g["lma"], side))
            s[f"{p}ANK"] = Site(f"shank_{sd}", (0.0, -ls, side * (ANKLE_HALF_WIDTH + so)),
                                _mirror(g["lma"], side), small)
            for name, (x, y, z) in (("HEE", HEEL_LOCAL), ("TOE", TOE_LOCAL)):
                s[f"{p}{name}"] = Site(f"foot_{sd}", (x, -ah + y, side * z),
                                       _mirror(g[name.lower()], side))
        return {label: s[label] for label in MARKERS}

    @property
    def clusters(self) -> dict:
        """No cluster plates: Plug-in Gait poses every segment from its landmarks."""
        return {}

    def cluster_mounts(self) -> dict:
        return {}


def subject_measurements(subject: Subject) -> dict:
    """Plug-in Gait's measurements of `subject`, taken from its bone geometry.

    Leg length: ASIS to the knee centre plus the knee centre to the medial malleolus, with the
    joints straight; knee and ankle widths: between the epicondyles and the malleoli; marker
    diameter: ``2 * STANDOFF`` (see the module docstring); flat foot off on both sides (the
    static stance has the heel raised).

    Returns
    -------
    dict
        A subject file's tables (:func:`kinematics.plugingait.load_subject`): ``subject``,
        ``left``, ``right``, lengths in millimetres.
    """
    hip = subject.hip_centre(1)
    asis = np.array([0.0, 0.0, subject.pelvis_width / 2])
    knee = hip + [0.0, -subject.thigh_length, 0.0]
    malleolus = knee + [0.0, -subject.shank_length, -ANKLE_HALF_WIDTH]
    leg = float(np.linalg.norm(knee - asis) + np.linalg.norm(malleolus - knee))
    side = {"leg_length_mm": round(1000.0 * leg, 3), "knee_width_mm": round(2000.0 * KNEE_HALF_WIDTH, 3),
            "ankle_width_mm": round(2000.0 * ANKLE_HALF_WIDTH, 3), "flat_foot": False}
    return {"subject": {"name": "synthetic", "height_mm": round(1000.0 * subject.height, 3),
                        "marker_diameter_mm": round(2000.0 * STANDOFF, 3)},
            "left": dict(side), "right": dict(side)}


def subject_toml(path, subject: Subject):
    """Write :func:`subject_measurements` of `subject` as a subject file at `path`, atomically."""
    import tomli_w

    head = ("# Plug-in Gait subject measurements of the synthetic subject, from its bone geometry\n"
            "# (synthetic_images.plugingait): millimetres.\n\n")
    return atomic_write_text(path, head + tomli_w.dumps(subject_measurements(subject)))
