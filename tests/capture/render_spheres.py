"""Exact renders of spheres through a camera's lens model, for the sphere-blob tests.

Every sub-pixel sample is back-projected through the camera (``Camera.undistort``) and the
ray is intersected with the spheres analytically, so a sphere's silhouette is the true
section of its tangent cone, distorted by the lens: the perspective shift of the silhouette's
centre and the lens distortion are both in the image, as a real camera records them.
"""

from __future__ import annotations

import numpy as np


def render_spheres(camera, spheres, *, background=(40, 40, 40), supersample: int = 6,
                   noise: float = 0.0, seed: int = 0, shading: float = 0.3) -> np.ndarray:
    """Render spheres into a uint8 BGR image of the camera's size.

    Parameters
    ----------
    camera : calibration.Camera
    spheres : list of (centre (3,) lab metres, radius metres, bgr (3,) 0..255)
        Nearer spheres hide farther ones.
    shading : float
        Lambertian darkening towards the rim, lit from the camera (the silhouette is unchanged).
    """
    w, h = camera.size
    img = np.empty((h, w, 3))
    img[:] = np.asarray(background, float)
    C = camera.center
    order = sorted(range(len(spheres)), key=lambda k: -np.linalg.norm(spheres[k][0] - C))
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    for k in order:                                      # far to near: painter's order
        S, r, bgr = spheres[k]
        S = np.asarray(S, float)
        u, v = camera.project(S)
        dist = np.linalg.norm(S - C)
        f = camera.matrix[0, 0]
        rad = 1.6 * f * r / np.sqrt(max(dist ** 2 - r ** 2, 1e-12)) + 3
        x0, y0 = max(int(u - rad), 0), max(int(v - rad), 0)
        x1, y1 = min(int(u + rad) + 2, w), min(int(v + rad) + 2, h)
        if x1 <= x0 or y1 <= y0:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(float)
        sx, sy = np.broadcast_arrays(xs[..., None, None] + offs[None, :],
                                     ys[..., None, None] + offs[:, None])
        xy = camera.undistort(np.stack([sx.reshape(-1), sy.reshape(-1)], axis=-1), tol_px=1e-9)
        d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ camera.rotation_matrix
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        q = S - C
        along = d @ q
        miss2 = q @ q - along ** 2
        hit = (along > 0) & (miss2 < r * r)
        cos = np.sqrt(np.clip(1.0 - miss2 / (r * r), 0.0, 1.0))
        gain = (1.0 - shading * (1.0 - cos))[:, None] * np.asarray(bgr, float)
        patch = img[y0:y1, x0:x1]
        base = np.broadcast_to(patch[:, :, None, None, :], sx.shape + (3,)).reshape(-1, 3)
        samples = np.where(hit[:, None], gain, base).reshape(sx.shape + (3,))
        img[y0:y1, x0:x1] = samples.mean(axis=(2, 3))
    if noise:
        img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def silhouette_outline(camera, centre, radius, n: int = 4096) -> np.ndarray:
    """Distorted pixel outline (n, 2) of a sphere's silhouette: the projected tangent circle."""
    C = camera.center
    q = np.asarray(centre, float) - C
    D = np.linalg.norm(q)
    axis = q / D
    a = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(axis, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    # tangent circle: at distance D cos^2(alpha)... from C along the axis, radius r cos(alpha)
    sin_a = radius / D
    cos_a = np.sqrt(1 - sin_a ** 2)
    centre_t = C + axis * (D - radius * sin_a)
    rho = radius * cos_a
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = centre_t + rho * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    return camera.project(pts)


def polygon_centroid_area(poly: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid (2,) and area of a closed polygon (n, 2) (shoelace formulas)."""
    x, y = poly.T
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    cx = ((x + xn) * cross).sum() / (6 * area)
    cy = ((y + yn) * cross).sum() / (6 * area)
    return np.array([cx, cy]), abs(area)
