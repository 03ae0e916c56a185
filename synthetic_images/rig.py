"""The default camera rig: N cameras on tripods round the capture volume, as small gait labs set them.

The walkway runs along lab X through the centre of the volume (the floor board's centre). The
cameras stand on a ring round it, half on each side of the walkway (even-numbered cameras on
the +Y side, which is the subject's left when walking along +X, odd-numbered on the -Y side),
each side's cameras spread evenly over the arc an evenly spaced ring of twice as many would
give that side. With four cameras that puts one at each corner of the volume, 45° off the
walkway: every camera sees the subject from the front or the back and one side at once, so a
marker facing sideways, forwards, backwards or medially (through the gap between the legs)
is seen by two of them. Neighbouring cameras are at most 90° apart (for 4 or more cameras),
so a calibration board held between two of them is seen by both.

Tripod heights alternate between about 1.9 m and 1.4 m round the ring (the lower cameras
look between the legs at the medial knee and ankle, the higher ones down at the feet and the
floor board), distances are 4.0 +- 0.15 m from the volume's vertical axis (inside a 10 m
room), and each camera is turned to the middle of the walkway's image. The focal length is
chosen so the walkway (the lower limbs and the pelvis cluster over its whole length) just
fits the image, which makes the markers as large as they can be: a 60 mm tag in the middle
of the volume is 18-22 px at 1280 x 720, seen 45 deg off face-on. Every camera has its own
intrinsics and OpenCV distortion (k1 in `k1_range` with k2 = k1² / 2 + noise, which keeps the
radial map monotonic over the whole image, and small tangential terms).

Frames and units: lab metres, Z up (DESIGN.md); azimuths in degrees about the volume's
vertical axis from lab +X.
"""

from __future__ import annotations

import numpy as np

from calibration.camera import Camera
from synthetic_images.layout import FLOOR_BOARD, SceneError, volume_centre

__all__ = ["default_rig", "rig_azimuth"]

#: Distance (m) of the cameras from the volume's vertical axis, and its random spread.
DISTANCE, DISTANCE_SPREAD = 4.0, 0.15
#: Tripod heights (m) alternating round the ring, and their random spread.
HEIGHTS, HEIGHT_SPREAD = (1.9, 1.4), 0.08
#: Height (m) of the point each camera looks at, above the volume's centre on the floor.
AIM_HEIGHT = 0.55
#: The box (m, about the volume's centre: X, Y, Z ranges) that each image must hold.
WALKWAY = ((-1.15, 1.15), (-0.25, 0.25), (0.0, 1.25))
#: Fraction of the image (from its centre) the walkway box reaches at its widest; with the
#: focal length's 3 % and the principal point's 1 % variation the box may overshoot the edge
#: by a few pixels.
FILL = 0.49


def rig_azimuth(k: int, n: int) -> float:
    """Azimuth (degrees, from lab +X about +Z) of camera k of a rig of n.

    Even k stand on the +Y side of the walkway, odd k on the -Y side; the m cameras of a side
    are spread evenly over 180° (m - 1) / m centred on broadside (90° or 270°), from the
    front (+X) to the back on the +Y side and from the back to the front on the -Y side.
    So with 4 cameras: 45° (front left), 225° (back right), 135° (back left), 315° (front
    right); with 2: broadside on either side; with 3: two on the +Y side 90° apart, one
    broadside on the -Y side.
    """
    side, j = k % 2, k // 2
    m = (n - side + 1) // 2                               # cameras on this side
    spread = 180.0 * (m - 1) / m
    a = 90.0 - spread / 2 + (spread * j / (m - 1) if m > 1 else 0.0)
    return a if side == 0 else a + 180.0


def default_rig(n_cameras: int = 4, size=(1280, 720), *, seed: int = 0, floor_board=None,
                k1_range=(-0.3, -0.1)) -> list[Camera]:
    """N cameras round the capture volume, looking at the middle of the walkway.

    Parameters
    ----------
    n_cameras : int
        2..12. Azimuths from :func:`rig_azimuth`; heights alternate round the ring between
        about 1.9 m and 1.4 m, distances 3.85..4.15 m from the volume's vertical axis.
    size : (int, int)
        Image (width, height).
    seed : int
        Draws the small per-camera variations (placement, focal length, principal point,
        distortion).
    floor_board : scene.BoardSpec, optional
        The floor board, whose centre is the volume's centre (default ``scene.FLOOR_BOARD``).
    k1_range : (float, float)
        Range of the first radial distortion coefficient.

    Returns
    -------
    list of Camera
        Named ``cam_00`` ... (even numbers on the +Y side of the walkway, odd on the -Y side).
    """
    if not 2 <= int(n_cameras) <= 12:
        raise SceneError(f"Expected 2..12 cameras, got {n_cameras!r}.")
    w, h = int(size[0]), int(size[1])
    if w < 64 or h < 48:
        raise SceneError(f"Expected an image size of at least 64 x 48, got {size!r}.")
    n = int(n_cameras)
    rng = np.random.default_rng([seed, 7])
    centre = volume_centre(FLOOR_BOARD if floor_board is None else floor_board)
    ring = np.argsort([rig_azimuth(k, n) for k in range(n)], kind="stable")
    rank = np.empty(n, dtype=int)
    rank[ring] = np.arange(n)
    box = np.array(np.meshgrid(*WALKWAY)).reshape(3, -1).T
    cams = []
    for k in range(n):
        az = np.deg2rad(rig_azimuth(k, n))
        dist = DISTANCE + rng.uniform(-DISTANCE_SPREAD, DISTANCE_SPREAD)
        height = HEIGHTS[rank[k] % 2] + rng.uniform(-HEIGHT_SPREAD, HEIGHT_SPREAD)
        eye = centre + [dist * np.cos(az), dist * np.sin(az), height]
        target = centre + [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), AIM_HEIGHT]
        target, f = _frame_walkway(eye, target, centre + box, w, h)
        f *= rng.uniform(0.97, 1.03)
        K = np.array([[f, 0.0, (w - 1) / 2 + rng.uniform(-0.01, 0.01) * w],
                      [0.0, f * rng.uniform(0.998, 1.002), (h - 1) / 2 + rng.uniform(-0.01, 0.01) * h],
                      [0.0, 0.0, 1.0]])
        k1 = rng.uniform(*k1_range)
        k2 = 0.5 * k1 * k1 + rng.uniform(0.0, 0.02)
        dist_coeffs = [k1, k2, rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0]
        cams.append(Camera.look_at(f"cam_{k:02d}", (w, h), K, eye, target, distortion=dist_coeffs))
    return cams


def _frame_walkway(eye, target, box, w: int, h: int) -> tuple[np.ndarray, float]:
    """Aim and focal length that fit the `box` corners (lab, (8, 3)) into a w x h image.

    The camera first looks at `target`; it is then turned to the middle of the box's image
    (seen from a corner of the volume, the near end of the walkway is farther off the axis
    than the far end), and the focal length (pixels) is the largest that keeps the box within
    FILL of the half-image, so that the markers are as large as they can be.
    """
    target = np.asarray(target, float)
    for _ in range(4):
        probe = Camera.look_at("probe", (w, h), np.eye(3), eye, target)
        xy = probe.project(box)                                   # normalised (f = 1, c = 0)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        mid = (lo + hi) / 2
        ray = probe.rotation_matrix.T @ np.array([mid[0], mid[1], 1.0])
        target = eye + ray * np.linalg.norm(np.asarray(target) - eye) / np.linalg.norm(ray)
    probe = Camera.look_at("probe", (w, h), np.eye(3), eye, target)
    xy = probe.project(box)
    f = min(FILL * w / np.abs(xy[:, 0]).max(), FILL * h / np.abs(xy[:, 1]).max())
    return target, float(f)
