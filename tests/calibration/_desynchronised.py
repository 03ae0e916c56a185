"""Unsynchronised cameras filming known smooth motion: the test oracle of synchronisation.

A ring of cameras (OpenCV pinhole, 5-term distortion) looks at the middle of the volume. The
truth paths are smooth functions of time (sums of sinusoids): a board turned to face each
camera pair in turn, and a treadmill walker's markers. Camera c's frame k shows the scene
at ``times[k] + offsets[c]`` (its exposure instant), projected by ``Camera.project``, with
Gaussian pixel noise; points outside the image, or on a board facing away, are NaN.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.camera import Camera


def ring_cameras(rng, n_cams=4, radius=1.5):
    """Cameras on a circle around the volume, 1.4-1.8 m up, looking at (0, 0, 0.8)."""
    cams = []
    for k in range(n_cams):
        a = np.deg2rad(45 + 360 / n_cams * k + rng.uniform(-10, 10))
        eye = [radius * np.cos(a), radius * np.sin(a), 1.6 + rng.uniform(-0.2, 0.2)]
        f = 900 + rng.uniform(-50, 50)
        K = [[f, 0, 640 + rng.uniform(-10, 10)], [0, f * (1 + rng.uniform(-0.005, 0.005)),
                                                    360 + rng.uniform(-10, 10)], [0, 0, 1]]
        d = np.array([-0.12, 0.08, 0.001, -0.0005, -0.02]) * rng.uniform(0.5, 1.5)
        cams.append(Camera.look_at(f"cam{k}", (1280, 720), K, eye, [0, 0, 0.8], distortion=d))
    return cams


def perturbed(cam):
    """Initial intrinsics as a camera's own calibration gives them: focal 1 % off, principal
    point 2-3 px off, distortion 20 % off; no pose."""
    K = cam.matrix.copy()
    K[0, 0] *= 1.01
    K[1, 1] *= 0.99
    K[0, 2] += 2.5
    K[1, 2] -= 2.0
    return dataclasses.replace(cam, matrix=K, distortion=cam.distortion * 0.8,
                               rotation=np.zeros(3), translation=np.zeros(3))


def board_points(nx=10, ny=7, square=0.05):
    """A planar board's inner corners (nx * ny, 3), board frame, metres, OpenCV's order."""
    g = np.stack(np.meshgrid(np.arange(1, nx + 1), np.arange(1, ny + 1)), -1).reshape(-1, 2)
    return np.concatenate([g * square, np.zeros((len(g), 1))], axis=1)


def board_pose(t, period=10.0, seed=0, still=None):
    """Rotation (n, 3, 3) and centre (n, 3) of a board at times t (s): it turns once round
    the vertical in `period` seconds (facing each camera pair in turn), tilts, rolls and
    drifts about (0, 0, 0.8) m; about 1 rad/s and 0.5 m/s. `still`: (t0, t1), an interval
    over which the board is held still (at its pose at t0)."""
    t = np.atleast_1d(np.asarray(t, float))
    if still is not None:
        t = np.where((t >= still[0]) & (t <= still[1]), still[0], t)
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi, 6)
    az = np.deg2rad(45) + 2 * np.pi * t / period + 0.3 * np.sin(2 * np.pi * 0.5 * t + ph[0])
    el = 0.35 + 0.25 * np.sin(2 * np.pi * 0.4 * t + ph[1])
    n = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], -1)
    z = -n                                   # OpenCV board z points into the print
    x = np.cross([0, 0, 1.0], z)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    R = np.stack([x, np.cross(z, x), z], -1)
    roll = 0.4 * np.sin(2 * np.pi * 0.3 * t + ph[2])
    R = R @ Rotation.from_rotvec(np.stack([0 * t, 0 * t, roll], -1)).as_matrix()
    c = np.stack([0.3 * np.sin(2 * np.pi * 0.31 * t + ph[3]), 0.3 * np.sin(2 * np.pi * 0.43 * t + ph[4]),
                  0.8 + 0.2 * np.sin(2 * np.pi * 0.57 * t + ph[5])], -1)
    return R, c


def board_views(cams, obj, times, offsets, rng, noise=0.2, **pose_options):
    """Board points (n_cams, n_frames, P, 2) px, camera c's frame k at times[k] + offsets[c];
    NaN outside the image or where the board's printed face is over 70 degrees from the
    camera."""
    img = np.full((len(cams), len(times), len(obj), 2), np.nan)
    centre = obj.mean(axis=0)
    for c, cam in enumerate(cams):
        R, ctr = board_pose(np.asarray(times) + offsets[c], **pose_options)
        X = np.einsum("fij,pj->fpi", R, obj - centre) + ctr[:, None]
        v = cam.center - ctr
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        faces = np.einsum("fi,fi->f", v, -R[:, :, 2]) > np.cos(np.deg2rad(70))
        px = cam.project(X) + rng.normal(0, noise, X.shape[:-1] + (2,))
        px[~cam.in_image(px)] = np.nan
        px[~faces] = np.nan
        img[c] = px
    return img


def walker(t, f=0.9):
    """Marker positions (n, 23, 3) lab metres of a walker on a treadmill at times t (s):
    pelvis, trunk and, per leg, hip, knee (both sides), ankle, toe, heel, thigh and shank
    markers; the legs swing at `f` strides per second (feet up to about 3 m/s)."""
    t = np.atleast_1d(np.asarray(t, float))
    pel = np.stack([-0.1 * np.sin(2 * np.pi * 0.2 * t), 0.02 * np.sin(2 * np.pi * f * t),
                    0.9 + 0.02 * np.cos(4 * np.pi * f * t)], -1)
    pts = [pel + [0.1, 0.12, 0.05], pel + [0.1, -0.12, 0.05], pel + [-0.1, 0.06, 0.1],
           pel + [-0.1, -0.06, 0.1], pel + [0.0, 0.0, 0.5], pel + [0.05, 0.15, 0.45],
           pel + [0.05, -0.15, 0.45]]
    zero = 0 * t
    for side, phase in ((1, 0.0), (-1, np.pi)):
        a = 2 * np.pi * f * t + phase
        hip_angle = np.deg2rad(25) * np.sin(a)
        knee_angle = np.deg2rad(30) * (1 - np.cos(a)) / 2 + np.deg2rad(5)
        hip = pel + [0, 0.09 * side, -0.05]
        knee = hip + 0.42 * np.stack([np.sin(hip_angle), zero, -np.cos(hip_angle)], -1)
        shank = hip_angle - knee_angle
        ankle = knee + 0.4 * np.stack([np.sin(shank), zero, -np.cos(shank)], -1)
        foot = shank + np.pi / 2 - np.deg2rad(10) * np.sin(a)
        along = np.stack([np.sin(foot), zero, -np.cos(foot)], -1)
        lateral = [0, 0.05 * side, 0]
        pts += [hip + lateral, knee + lateral, ankle + lateral, ankle + 0.15 * along,
                ankle - 0.05 * along + [0, 0, -0.03], 0.5 * (hip + knee) + [0.04, 0.06 * side, 0],
                0.5 * (knee + ankle) + [0.04, 0.05 * side, 0], knee - lateral]
    return np.stack(pts, 1)


def marker_views(cams, times, offsets, rng, noise=0.2, occlusion=0.0, still=False):
    """Walker markers (n_cams, n_frames, 23, 2) px, camera c's frame k at times[k] + offsets[c],
    and the truth (n_frames, 23, 3) at times[k]. `occlusion`: the chance per camera, frame and
    marker that a 3-frame run of views starts missing there. `still`: the walker stands
    still (its pose at t = 0)."""
    times = np.asarray(times, float)
    truth = walker(0 * times if still else times)
    obs = np.full((len(cams), len(times), truth.shape[1], 2), np.nan)
    for c, cam in enumerate(cams):
        X = walker(0 * times if still else times + offsets[c])
        px = cam.project(X) + rng.normal(0, noise, X.shape[:-1] + (2,))
        px[~cam.in_image(px)] = np.nan
        if occlusion:
            gone = rng.uniform(size=px.shape[:2]) < occlusion
            gone = gone | np.roll(gone, 1, 0) | np.roll(gone, 2, 0)
            px[gone] = np.nan
        obs[c] = px
    return obs, truth
