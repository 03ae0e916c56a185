"""Simulated board detections from known cameras: a rig with its truth, for planning and checks.

Before a rig is built, or when a calibration's accuracy is in question, the detections a
known rig would make of a known board can be simulated and calibrated: the calibrated
cameras, compared with the true ones, show what the views, the noise and the layout allow.
The detections are exact projections (:meth:`calibration.camera.Camera.project`, OpenCV's
model with distortion) plus Gaussian pixel noise; no image is rendered (for rendered
footage see the ``synthetic_images`` package).

- :func:`ring_of_cameras`: cameras on a circle around the volume, looking at its centre.
- :func:`grid_points`: a planar board's inner corners.
- :func:`board_views`: the board moved through the volume, and what every camera sees of it.
- :func:`unposed_guess`: a camera's intrinsics moved off the truth, its pose forgotten: the
  start of a calibration.

Conventions (docs/conventions.md): lab metres, Z up; pixels ``(x, y)`` = (column, row),
origin at the centre of the top-left pixel; NaN marks an unseen point. Random draws come
from the `rng` given (``numpy.random.default_rng(seed)``), so a seed gives the same rig.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.camera import Camera

__all__ = ["board_views", "grid_points", "ring_of_cameras", "unposed_guess"]

#: Centre of the simulated capture volume, lab metres.
VOLUME_CENTRE = (0.0, 0.0, 0.8)


def ring_of_cameras(rng: np.random.Generator, n_cams: int = 4, radius: float = 1.5) -> list[Camera]:
    """Cameras on a circle around the volume, 1.4-1.8 m up, looking at its centre.

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the random placement and lens.
    n_cams : int
        Number of cameras, named ``cam0``, ``cam1``, ... evenly spaced in azimuth from
        45 degrees (each turned by up to 10 degrees at random).
    radius : float
        Horizontal distance from the volume's vertical axis, metres.

    Returns
    -------
    list of Camera
        1280 x 720 pixel cameras looking at :data:`VOLUME_CENTRE`: focal length 900 +/- 50 px
        (fy within 0.5 % of fx), principal point within 10 px of the image centre, OpenCV
        distortion ``(-0.12, 0.08, 0.001, -0.0005, -0.02)`` scaled by 0.5-1.5.
    """
    cams = []
    for k in range(n_cams):
        a = np.deg2rad(45 + 360 / n_cams * k + rng.uniform(-10, 10))
        eye = [radius * np.cos(a), radius * np.sin(a), 1.6 + rng.uniform(-0.2, 0.2)]
        f = 900 + rng.uniform(-50, 50)
        K = [[f, 0, 640 + rng.uniform(-10, 10)], [0, f * (1 + rng.uniform(-0.005, 0.005)),
                                                    360 + rng.uniform(-10, 10)], [0, 0, 1]]
        d = np.array([-0.12, 0.08, 0.001, -0.0005, -0.02]) * rng.uniform(0.5, 1.5)
        cams.append(Camera.look_at(f"cam{k}", (1280, 720), K, eye, list(VOLUME_CENTRE),
                                   distortion=d))
    return cams


def grid_points(nx: int = 10, ny: int = 7, square: float = 0.05) -> np.ndarray:
    """A planar board's inner corners, in OpenCV's order (row-major, x fastest).

    Parameters
    ----------
    nx, ny : int
        Corners along the board's x and y.
    square : float
        Corner spacing, metres.

    Returns
    -------
    ndarray of shape (nx * ny, 3)
        Board frame, metres: corner ``(i, j)`` (1-based) at ``(i, j, 0) * square``.
    """
    g = np.stack(np.meshgrid(np.arange(1, nx + 1), np.arange(1, ny + 1)), -1).reshape(-1, 2)
    return np.concatenate([g * square, np.zeros((len(g), 1))], axis=1)


def board_views(cameras, object_points, n_frames: int, rng: np.random.Generator, *,
                noise: float = 0.2, spread: float = 0.6, tilt: float = 0.8):
    """The board moved through the volume, and its points as each camera sees them.

    In each frame the board's centroid is placed uniformly within `spread` of
    :data:`VOLUME_CENTRE` (each axis), its printed face (board -z) turned toward a random
    camera, then tilted by a random rotation vector (normal, `tilt` radians per axis) and
    spun about its normal uniformly.

    Parameters
    ----------
    cameras : sequence of Camera
        The true cameras (lab frame).
    object_points : array_like of shape (n_points, 3)
        The board's points in its own frame, metres.
    n_frames : int
        Board poses to draw.
    rng : numpy.random.Generator
    noise : float
        Standard deviation of the Gaussian pixel noise per coordinate, pixels.
    spread : float
        Half-width of the cube of board positions, metres.
    tilt : float
        Standard deviation of the tilt away from facing the chosen camera, radians per axis.

    Returns
    -------
    image_points : ndarray of shape (n_cams, n_frames, n_points, 2)
        Projections plus noise, pixels; NaN where the point falls outside the image or the
        camera sees the board's face at more than 70 degrees from its normal (or its back).
    T_lab_board : ndarray of shape (n_frames, 4, 4)
        The true board poses.
    """
    obj = np.asarray(object_points, dtype=np.float64)
    centers = np.array([c.center for c in cameras])
    img = np.full((len(cameras), n_frames, len(obj), 2), np.nan)
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    for f in range(n_frames):                   # draws in frame order: a seed gives one motion
        pos = np.array(VOLUME_CENTRE) + rng.uniform(-spread, spread, 3)
        n = centers[rng.integers(len(cameras))] - pos
        n = Rotation.from_rotvec(rng.normal(0, tilt, 3)).apply(n / np.linalg.norm(n))
        z = -n
        x = np.cross([0, 0, 1], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], 1) @ Rotation.from_rotvec(
            [0, 0, rng.uniform(-np.pi, np.pi)]).as_matrix()
        T[f, :3, :3] = R
        T[f, :3, 3] = pos - R @ obj.mean(0)
    X = np.einsum("fij,pj->fpi", T[:, :3, :3], obj) + T[:, None, :3, 3]
    for c, cam in enumerate(cameras):
        v = cam.center - T[:, :3, 3]
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        faces = np.einsum("fi,fi->f", v, -T[:, :3, 2]) > np.cos(np.deg2rad(70))
        px = cam.project(X) + rng.normal(0, noise, X.shape[:-1] + (2,))
        px[~cam.in_image(px)] = np.nan
        px[~faces] = np.nan
        img[c] = px
    return img, T


def unposed_guess(camera: Camera) -> Camera:
    """The start of a calibration: `camera` with its intrinsics moved off and no pose.

    Returns
    -------
    Camera
        fx 1 % larger, fy 1 % smaller, the principal point moved by (+2.5, -2.0) px, the
        distortion coefficients scaled by 0.8, rotation and translation zero.
    """
    K = camera.matrix.copy()
    K[0, 0] *= 1.01
    K[1, 1] *= 0.99
    K[0, 2] += 2.5
    K[1, 2] -= 2.0
    return dataclasses.replace(camera, matrix=K, distortion=camera.distortion * 0.8,
                               rotation=np.zeros(3), translation=np.zeros(3))
