"""Synthetic camera rigs and lab points for the triangulation tests."""

import numpy as np

from calibration.camera import Camera
from calibration.rig import CameraRig

LENGTHS = (0, 4, 5, 8, 12, 14)


def camera_placement(rng, i, n_cams):
    """Camera i of n on a ring 2.5-4 m from the origin, 0.5-2.5 m high: (eye, K) for 1280 x 720."""
    a = 2 * np.pi * i / n_cams + rng.uniform(-0.3, 0.3)
    r = rng.uniform(2.5, 4.0)
    eye = [r * np.cos(a), r * np.sin(a), rng.uniform(0.5, 2.5)]
    f = rng.uniform(700, 1400)
    K = [[f, 0, 640 + rng.uniform(-20, 20)], [0, f * rng.uniform(0.99, 1.01), 360], [0, 0, 1]]
    return eye, K


def random_rig(n_cams, seed, fisheye_every=0):
    """Cameras 2.5-4 m from the origin, 0.5-2.5 m high, looking at the volume's centre."""
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n_cams):
        eye, K = camera_placement(rng, i, n_cams)
        if fisheye_every and i % fisheye_every == fisheye_every - 1:
            dist, model = rng.normal(0, 0.02, 4), "fisheye"
        else:
            n = LENGTHS[rng.integers(len(LENGTHS))]
            scale = np.array([0.1, 0.05, 0.001, 0.001, 0.02, 0.01, 0.01, 0.01,
                              0.001, 0.001, 0.001, 0.001, 0.005, 0.005])[:n]
            dist, model = rng.normal(0, 1, n) * scale, "pinhole"
        target = rng.uniform(-0.2, 0.2, 3) + [0, 0, 1]
        cameras.append(Camera.look_at(f"cam_{i:02d}", (1280, 720), K, eye, target,
                                      distortion=dist, model=model))
    return CameraRig(cameras)


def volume_points(rng, n):
    return rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (n, 3))


def polynomial_rig(n_cams, seed):
    """Cameras 2.5-4 m from the origin with OpenCV's 0-, 4- and 5-coefficient lenses (the
    first without distortion), k1 up to -0.35 (barrel), looking at the volume's centre."""
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n_cams):
        eye, K = camera_placement(rng, i, n_cams)
        n = (0, 4, 5)[min(i, 1 + i % 2)]
        dist = (np.array([rng.uniform(-0.35, 0.1), 0.05, 0.001, -0.001, 0.01])
                * rng.uniform(0.5, 1.0, 5))[:n]
        target = rng.uniform(-0.2, 0.2, 3) + [0, 0, 1]
        cameras.append(Camera.look_at(f"cam_{i}", (1280, 720), K, eye, target, distortion=dist))
    return CameraRig(cameras)
