"""Geometrically exact rendering of planar prints, spheres and capsules through a lens model.

Method
------
Every output pixel is split into ``s × s`` samples (supersampling, ``s = supersample``). Each
sample position is back-projected once per camera through the full lens model with
:meth:`calibration.camera.Camera.undistort` (Newton's method to 1e-10 px), giving an exact
unnormalised ray ``(x_n, y_n, 1)`` in camera coordinates. Each frame the rays are
intersected analytically with the scene's surfaces (planes, spheres, capsules), so the
geometry has no interpolation or resampling step at all: a point of a surface appears where
``Camera.project`` puts it, whatever the distortion.

Anti-aliasing is done twice over, which keeps straight edges free of any systematic shift:

* **prefiltering**: a printed pattern (ArUco tag, ChArUco board, floor) is a piecewise-constant
  image on a rectilinear grid of breakpoints (:mod:`synthetic_images.textures`), so its
  box-filtered value over any axis-aligned box is exact from a summed-area table (Crow 1984)
  evaluated bilinearly inside a cell. Each
  sample takes the box that bounds its footprint on the surface (its 1/s-pixel square mapped
  through the local ray Jacobian). Silhouettes of spheres and capsules get a linear coverage
  ramp one footprint wide, centred on the true outline;
* **supersampling**: the ``s × s`` samples of a pixel are averaged (a box filter in the image).

Both filters are symmetric about the sample, so an edge keeps its exact position; the tests
show ChArUco corners within 0.05 px RMS of ``Camera.project`` under k1 = -0.3 at 60° tilt.

Visibility: surfaces are drawn far to near into a per-sample depth buffer (``z_cam``); a
sample is written where the surface is nearer; partially covered samples blend over what is
behind (premultiplied alpha).

Light: one directional light (:data:`LIGHT_DIRECTION`) with an ambient term shades planes,
capsules and matte spheres (Lambert); ``exposure`` scales all of it. A retro-reflective sphere
(``Sphere(retro=True)``) is lit by a ring light round the lens instead: it returns the light
towards the camera, so its brightness does not depend on the scene's light or the exposure and
falls off only a little towards its limb (:data:`RETRO_FALLOFF`). A short exposure then gives
what optical motion-capture cameras see: bright discs on a dark image.

Conventions
-----------
- Pixels ``(x, y)`` = (column, row), origin at the centre of the top-left pixel (OpenCV).
- A :class:`Plane` is posed by ``T_lab_obj``: its local x (``u``) runs along the printed rows,
  local y (``v``) down the printed columns, local z = x × y points *into* the printed face,
  exactly OpenCV's board frame; the print is seen from the side where local z is negative.
- Images are float32 BGR in grey levels 0..255 until :func:`finish` makes them uint8.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.camera import Camera
from kinematics.validation import check_shape
from synthetic_images.textures import (  # noqa: F401  (the renderer's public names include the prints')
    INK,
    PAPER,
    RenderError,
    Texture,
    charuco_texture,
    compose_textures,
    marker_bits,
    tag_texture,
    uniform_texture,
)

__all__ = [
    "Capsule",
    "CameraRenderer",
    "Plane",
    "RenderError",
    "Sphere",
    "Texture",
    "charuco_texture",
    "compose_textures",
    "finish",
    "tag_texture",
    "uniform_texture",
]

#: Light: unit vector towards the light in the lab (from above, in front), ambient and diffuse.
LIGHT_DIRECTION = np.array([0.3, -0.4, 0.866])
AMBIENT = 0.62
DIFFUSE = 0.38
#: Retro-reflective spheres: brightness ``1 - RETRO_FALLOFF (1 - cos)``, ``cos`` between the
#: surface normal and the line of sight (1 at the disc's centre, 0 at its limb).
RETRO_FALLOFF = 0.3


# ----------------------------------------------------------------------------- primitives
def _front_colour(colour) -> np.ndarray:
    return np.asarray(colour, dtype=np.float64).reshape(3)


_T9 = np.linspace(0.0, 1.0, 9)
_EDGE_U = np.concatenate([_T9, np.ones(9), 1.0 - _T9, np.zeros(9)])
_EDGE_V = np.concatenate([np.zeros(9), _T9, np.ones(9), 1.0 - _T9])


@dataclass(frozen=True, eq=False)
class Plane:
    """A flat printed plate.

    Parameters
    ----------
    T_lab_obj : array_like of shape (4, 4)
        Pose of the plate in the lab (metres); local x, y span the print, local z points into
        the printed face (OpenCV's board frame).
    texture : Texture
        The print; its extent is the plate's outline.
    back : (3,) BGR 0..1
        Colour of the back of the plate.
    name : str
        For the caller's bookkeeping.
    """

    T_lab_obj: np.ndarray
    texture: Texture
    back: tuple = (0.35, 0.35, 0.38)
    name: str = ""
    shaded: bool = True

    def outline(self) -> np.ndarray:
        """Points (36, 3) along the plate's edges, lab metres (edges bow under distortion)."""
        u0, u1, v0, v1 = self.texture.extent
        u = u0 + (u1 - u0) * _EDGE_U
        v = v0 + (v1 - v0) * _EDGE_V
        T = np.asarray(self.T_lab_obj, dtype=np.float64)
        return u[:, None] * T[:3, 0] + v[:, None] * T[:3, 1] + T[:3, 3]

    def depth_key(self, centre_lab) -> float:
        return float(np.linalg.norm(np.asarray(self.T_lab_obj)[:3, 3] - centre_lab))


@dataclass(frozen=True, eq=False)
class Sphere:
    """A coloured sphere: centre (3,) lab metres, radius metres, BGR colour 0..1.

    Matte (lit by the scene's light), or retro-reflective (``retro=True``: lit by a ring light
    at the camera, see the module docstring; a colour above 1 saturates the image).
    """

    centre: np.ndarray
    radius: float
    colour: tuple = (0.2, 0.2, 0.9)
    name: str = ""
    retro: bool = False

    def outline(self) -> np.ndarray:
        c = np.asarray(self.centre, dtype=np.float64)
        s = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        return c + 1.05 * self.radius * s

    def depth_key(self, centre_lab) -> float:
        return float(np.linalg.norm(np.asarray(self.centre) - centre_lab))


@dataclass(frozen=True, eq=False)
class Capsule:
    """An opaque capsule (body segment): axis from `a` to `b` (3,) lab metres, `radius` metres."""

    a: np.ndarray
    b: np.ndarray
    radius: float
    colour: tuple = (0.45, 0.5, 0.62)
    name: str = ""

    def outline(self) -> np.ndarray:
        a = np.asarray(self.a, dtype=np.float64)
        b = np.asarray(self.b, dtype=np.float64)
        r = 1.05 * self.radius
        axis = b - a
        length = np.linalg.norm(axis)
        e = axis / length if length > 0 else np.array([0.0, 0.0, 1.0])
        h = np.array([1.0, 0.0, 0.0]) if abs(e[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        p = np.cross(e, h)
        p /= np.linalg.norm(p)
        q = np.cross(e, p)
        pts = []
        for t in np.linspace(0.0, 1.0, 5):
            base = a + t * axis
            for sp, sq in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                pts.append(base + r * (sp * p + sq * q))
        pts = np.array(pts)
        return np.concatenate([pts - r * e, pts + r * e])

    def depth_key(self, centre_lab) -> float:
        mid = 0.5 * (np.asarray(self.a) + np.asarray(self.b))
        return float(np.linalg.norm(mid - centre_lab))


# ----------------------------------------------------------------------------- the renderer
def _safe_radius(camera: Camera, r_image: float) -> float:
    """Normalised radius up to which the radial distortion is monotonic (a bound for culling)."""
    d = np.zeros(8)
    d[: min(8, camera.distortion.size)] = camera.distortion[:8]
    if camera.model == "fisheye":
        return 1.3 * r_image
    r = np.linspace(0.0, 4.0 * max(r_image, 0.1), 4001)
    r2 = r * r
    f = r * (1 + r2 * (d[0] + r2 * (d[1] + r2 * d[4]))) / (1 + r2 * (d[5] + r2 * (d[6] + r2 * d[7])))
    bad = np.flatnonzero(np.diff(f) <= 0)
    fold = r[bad[0]] if bad.size else np.inf
    return float(min(1.25 * r_image, 0.97 * fold))


def _undistort_grid(camera: Camera, xs: np.ndarray, ys: np.ndarray, *, step: int = 4,
                    tol_px: float = 1e-4) -> np.ndarray:
    """``camera.undistort`` of every grid point ``(xs[i], ys[j])``, shape (len(ys), len(xs), 2).

    The inverse lens map is analytic, so it is evaluated exactly on a grid ``step`` pixels
    apart and interpolated by bicubic splines; 4000 random grid points are then checked
    against the exact inverse and, if any is off by more than `tol_px` (re-projected
    through the local scale), the whole grid is computed exactly instead (e.g. near a fold).
    """
    from scipy.interpolate import RectBivariateSpline

    w, h = camera.size
    cx = np.arange(-2.0 * step, w + 2.0 * step, step)
    cy = np.arange(-2.0 * step, h + 2.0 * step, step)
    coarse = camera.undistort(np.stack(np.meshgrid(cx, cy), axis=-1))
    exact = None
    if np.all(np.isfinite(coarse)):
        sx = RectBivariateSpline(cy, cx, coarse[..., 0], kx=3, ky=3)
        sy = RectBivariateSpline(cy, cx, coarse[..., 1], kx=3, ky=3)
        out = np.stack([sx(ys, xs), sy(ys, xs)], axis=-1)
        rng = np.random.default_rng(0)
        j = rng.integers(0, ys.size, 4000)
        i = rng.integers(0, xs.size, 4000)
        truth = camera.undistort(np.stack([xs[i], ys[j]], axis=-1))
        f = float(np.asarray(camera.matrix)[0, 0])
        if np.all(np.isfinite(truth)) and np.max(np.abs(out[j, i] - truth)) * f <= tol_px:
            exact = out
    if exact is None:
        exact = camera.undistort(np.stack(np.meshgrid(xs, ys), axis=-1))
    return exact


class CameraRenderer:
    """Renders scenes through one camera.

    Parameters
    ----------
    camera : Camera
        Intrinsics, distortion and pose.
    supersample : int
        Samples per pixel along each axis (1..4).
    static : sequence of Plane, Sphere or Capsule
        Objects that never move (floor, walls); rendered once and reused every frame.
    light : (3,) array_like
        Lab direction towards the light.
    exposure : float
        Gain on everything the scene's light shades (1 = as lit; e.g. 0.12 for the short
        exposure of an optical motion-capture camera, under which only retro-reflective
        spheres stay bright).

    Notes
    -----
    The rays of all ``W s × H s`` samples are computed once (``Camera.undistort``), together
    with the local scale ``g`` of normalised coordinates per pixel, which sizes each sample's
    footprint for prefiltering. Samples whose pixel the lens model cannot invert stay black.
    """

    def __init__(self, camera: Camera, *, supersample: int = 2, static=(), light=LIGHT_DIRECTION,
                 exposure: float = 1.0):
        if not isinstance(camera, Camera):
            raise RenderError(f"Expected a calibration.camera.Camera, got {type(camera).__name__}.")
        s = int(supersample)
        if not 1 <= s <= 4:
            raise RenderError(f"Expected `supersample` in 1..4, got {supersample!r}.")
        if not (np.isfinite(exposure) and exposure > 0):
            raise RenderError(f"Expected `exposure` > 0, got {exposure!r}.")
        self.camera = camera
        self.s = s
        self.exposure = float(exposure)
        w, h = camera.size
        self.size = (w, h)
        sub = (np.arange(s) + 0.5) / s - 0.5
        xs = (np.arange(w)[:, None] + sub[None, :]).reshape(-1)
        ys = (np.arange(h)[:, None] + sub[None, :]).reshape(-1)
        xy = _undistort_grid(camera, xs, ys)                       # (H s, W s, 2)
        self.xn = xy[..., 0].astype(np.float32)
        self.yn = xy[..., 1].astype(np.float32)
        # local scale of normalised coordinates per pixel (sqrt |det J|), from neighbours
        gx = np.gradient(xy, axis=1) * s
        gy = np.gradient(xy, axis=0) * s
        det = np.abs(gx[..., 0] * gy[..., 1] - gx[..., 1] * gy[..., 0])
        g = np.sqrt(det) / s                                       # per sample step
        self.g = np.where(np.isfinite(g), g, np.nanmedian(g)).astype(np.float32)
        self.dn = np.sqrt(self.xn.astype(np.float64) ** 2 + self.yn ** 2 + 1.0).astype(np.float32)
        corner_r = np.sqrt(self.xn ** 2 + self.yn ** 2)
        self._safe_r = _safe_radius(camera, float(np.nanmax(corner_r)))
        self.R = np.asarray(camera.rotation_matrix)
        self.t = np.asarray(camera.translation)
        self.centre = np.asarray(camera.center)
        light = np.asarray(light, dtype=np.float64)
        self.light_lab = light / np.linalg.norm(light)
        self.light_cam = self.R @ self.light_lab
        H, W = self.xn.shape
        static = list(static)
        if s > 1 and static:
            # prints are prefiltered, so the static background is drawn once per pixel and
            # its colour and depth repeated over the samples
            base = CameraRenderer(camera, supersample=1, static=static, light=light, exposure=exposure)
            self.bg_colour = np.repeat(np.repeat(base.bg_colour, s, axis=0), s, axis=1)
            self.bg_depth = np.repeat(np.repeat(base.bg_depth, s, axis=0), s, axis=1)
        else:
            self.bg_colour = np.zeros((H, W, 3), np.float32)
            self.bg_depth = np.full((H, W), np.inf, np.float32)
            self._colour = self.bg_colour
            self._depth = self.bg_depth
            for obj in self._sorted(static):
                self._draw(obj)
        self.bg_out = self._downsample(self.bg_colour)
        self._colour = self.bg_colour.copy()
        self._depth = self.bg_depth.copy()

    # ---------------------------------------------------------------- public
    def render(self, objects) -> np.ndarray:
        """Render the moving `objects` over the static background.

        Parameters
        ----------
        objects : iterable of Plane, Sphere or Capsule

        Returns
        -------
        ndarray of shape (H, W, 3), float32
            BGR grey levels 0..255 (not yet quantised, blurred or noisy; see :func:`finish`).
        """
        out = self.bg_out.copy()
        boxes = []
        for obj in self._sorted(objects):
            box = self._draw(obj)
            if box is not None:
                boxes.append(box)
        s = self.s
        for r0, r1, c0, c1 in boxes:
            out[r0 // s:r1 // s, c0 // s:c1 // s] = self._downsample(self._colour[r0:r1, c0:c1])
        for r0, r1, c0, c1 in boxes:                     # restore the background
            self._colour[r0:r1, c0:c1] = self.bg_colour[r0:r1, c0:c1]
            self._depth[r0:r1, c0:c1] = self.bg_depth[r0:r1, c0:c1]
        return out

    # ---------------------------------------------------------------- helpers
    def _sorted(self, objects):
        objs = list(objects)
        keys = [o.depth_key(self.centre) for o in objs]
        return [objs[i] for i in np.argsort(keys)[::-1]]

    def _downsample(self, img: np.ndarray) -> np.ndarray:
        s = self.s
        if s == 1:
            return img.copy()
        h, w = img.shape[:2]
        return img.reshape(h // s, s, w // s, s, -1).mean(axis=(1, 3), dtype=np.float32)

    def _to_cam(self, p_lab):
        return p_lab @ self.R.T + self.t

    def _box(self, obj) -> tuple[int, int, int, int] | None:
        """Bounding box (r0, r1, c0, c1) in sample coordinates, multiples of s; None if unseen."""
        H, W = self.xn.shape
        outline = obj.outline()
        pc = self._to_cam(outline)
        z = pc[:, 2]
        if np.all(z <= 1e-6):
            return None
        s = self.s
        if np.any(z <= 1e-6):
            return 0, H, 0, W
        xn = pc[:, 0] / z
        yn = pc[:, 1] / z
        if np.any(np.hypot(xn, yn) > self._safe_r):
            # part of it lies beyond the field where the lens model is monotonic: its image
            # there is not bounded by projected points, so test every sample
            return 0, H, 0, W
        px = self.camera.project(outline)
        margin = 3.0
        c0 = int(np.floor(px[:, 0].min() - margin + 0.5))
        c1 = int(np.ceil(px[:, 0].max() + margin + 0.5))
        r0 = int(np.floor(px[:, 1].min() - margin + 0.5))
        r1 = int(np.ceil(px[:, 1].max() + margin + 0.5))
        w, h = self.size
        c0, c1 = max(c0, 0), min(c1, w)
        r0, r1 = max(r0, 0), min(r1, h)
        if c0 >= c1 or r0 >= r1:
            return None
        return r0 * s, r1 * s, c0 * s, c1 * s

    def _draw(self, obj):
        box = self._box(obj)
        if box is None:
            return None
        r0, r1, c0, c1 = box
        sl = (slice(r0, r1), slice(c0, c1))
        xn, yn, g, dn = self.xn[sl], self.yn[sl], self.g[sl], self.dn[sl]
        if isinstance(obj, Plane):
            res = self._plane(obj, xn, yn, g)
        elif isinstance(obj, Sphere):
            res = self._round(obj, xn, yn, g, dn, sphere=True)
        elif isinstance(obj, Capsule):
            res = self._round(obj, xn, yn, g, dn, sphere=False)
        else:
            raise RenderError(f"Cannot render a {type(obj).__name__}; expected Plane, Sphere or Capsule.")
        if res is None:
            return None
        premult, alpha, z = res
        colour = self._colour[sl]
        depth = self._depth[sl]
        with np.errstate(invalid="ignore"):
            m = (alpha > 1e-4) & (z > 0) & (z < depth)
        a = alpha[m][:, None]
        colour[m] = premult[m] + (1.0 - a) * colour[m]
        m2 = m & (alpha >= 0.5)
        depth[m2] = z[m2]
        return box

    def _shade(self, normal_cam) -> np.ndarray:
        lam = normal_cam @ self.light_cam
        return (AMBIENT + DIFFUSE * np.clip(lam, 0.0, None)) * self.exposure

    def _plane(self, obj: Plane, xn, yn, g):
        T = np.asarray(obj.T_lab_obj, dtype=np.float64)
        Rc = self.R @ T[:3, :3]
        o = self.R @ T[:3, 3] + self.t                 # plate origin in camera coordinates
        eu, ev, n = Rc[:, 0], Rc[:, 1], Rc[:, 2]
        front = float(n @ o) > 0                       # camera on the -z side of the print
        denom = n[0] * xn + n[1] * yn + n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (n @ o) / denom
        z = z.astype(np.float64)
        px = z * xn - o[0]
        py = z * yn - o[1]
        pz = z - o[2]
        u = eu[0] * px + eu[1] * py + eu[2] * pz
        v = ev[0] * px + ev[1] * py + ev[2] * pz
        ext = obj.texture.extent
        big = max(ext[1] - ext[0], ext[3] - ext[2])
        u0, u1, v0, v1 = ext
        with np.errstate(invalid="ignore"):            # a footprint is at most `big`: none is hit
            if not np.any((z > 0) & (u > u0 - big) & (u < u1 + big) & (v > v0 - big) & (v < v1 + big)):
                return None
        # footprint of one sample: rays step by g in x_n and in y_n
        with np.errstate(divide="ignore", invalid="ignore"):
            k = z * g
            qu = (eu[0] * xn + eu[1] * yn + eu[2]) / denom
            qv = (ev[0] * xn + ev[1] * yn + ev[2]) / denom
            hu = 0.5 * np.abs(k) * (np.abs(eu[0] - qu * n[0]) + np.abs(eu[1] - qu * n[1]))
            hv = 0.5 * np.abs(k) * (np.abs(ev[0] - qv * n[0]) + np.abs(ev[1] - qv * n[1]))
        hu = np.minimum(np.nan_to_num(hu, nan=big), big)
        hv = np.minimum(np.nan_to_num(hv, nan=big), big)
        shade = 1.0
        if obj.shaded:
            shade = float(AMBIENT + DIFFUSE * max(0.0, float(-(T[:3, 2] @ self.light_lab))))
        shade = shade * self.exposure
        with np.errstate(invalid="ignore"):
            sel = ((z > 0) & (u > u0 - hu) & (u < u1 + hu) & (v > v0 - hv) & (v < v1 + hv))
        if not np.any(sel):
            return None
        us, vs, hus, hvs = u[sel], v[sel], hu[sel], hv[sel]
        if front:
            sampled = obj.texture.sample(us, vs, hus, hvs)
            col = sampled[:, :3] * (255.0 * shade)
            a = sampled[:, 3]
        else:
            cover = ((np.clip(us + hus, u0, u1) - np.clip(us - hus, u0, u1))
                     * (np.clip(vs + hvs, v0, v1) - np.clip(vs - hvs, v0, v1)) / (4 * hus * hvs))
            back_shade = (AMBIENT + DIFFUSE * max(0.0, float(T[:3, 2] @ self.light_lab))) * self.exposure
            col = cover[:, None] * (np.asarray(obj.back) * 255.0 * back_shade)
            a = cover
        premult = np.zeros(u.shape + (3,), np.float32)
        alpha = np.zeros(u.shape, np.float32)
        premult[sel] = col
        alpha[sel] = a
        z = np.where(sel, z, -1.0)
        return premult, alpha, z.astype(np.float32)

    def _round(self, obj, xn, yn, g, dn, sphere: bool):
        """Spheres and capsules: exact hits, a one-footprint coverage ramp on the outline.

        The closest approach of each ray to the centre (sphere) or axis segment (capsule)
        is computed for every sample of the box; the exact intersection and shading only
        for the samples within a footprint of the outline.
        """
        r = float(obj.radius)
        # closest approach on the unnormalised rays e = (x_n, y_n, 1), float32 (the distance
        # is needed to a fraction of a footprint, about 1e-3 of it)
        inv = 1.0 / dn
        if sphere:
            c = self.R @ np.asarray(obj.centre, dtype=np.float64) + self.t
            tc, dist2 = _sphere_approach(c, xn, yn, inv)
        else:
            a = self.R @ np.asarray(obj.a, dtype=np.float64) + self.t
            b = self.R @ np.asarray(obj.b, dtype=np.float64) + self.t
            ba = b - a
            baba = float(ba @ ba)
            tc, dist2, tau = _capsule_approach(a, ba, baba, xn, yn, inv)
        dist = np.sqrt(np.maximum(dist2, 0.0))
        width = np.maximum(tc * g * inv, 1e-9)          # footprint of a sample at that range
        alpha = np.clip((r - dist) / width + 0.5, 0.0, 1.0)
        alpha = np.where(tc > 0, alpha, 0.0)
        near = alpha > 0
        if not np.any(near):
            return None
        # the samples near the outline again, in float64 on unit rays d
        d = (np.stack([xn[near], yn[near], np.ones(int(near.sum()), np.float32)], axis=-1)
             .astype(np.float64) / dn[near][:, None].astype(np.float64))
        if sphere:
            tc_ = np.einsum("nk,nk->n", d, np.broadcast_to(c, d.shape))
            offs_ = d * tc_[:, None] - c
        else:
            tau_ = tau[near].astype(np.float64)
            q_ = a + tau_[:, None] * ba
            tc_ = np.einsum("nk,nk->n", d, q_)
            offs_ = d * tc_[:, None] - q_
        dist_ = np.linalg.norm(offs_, axis=-1)
        alpha = alpha.astype(np.float64)
        alpha[near] = np.where(tc_ > 0, np.clip((r - dist_) / width[near] + 0.5, 0.0, 1.0), 0.0)
        if sphere:
            hit, t_hit, normal = _sphere_hit(d, tc_, offs_, dist_, c, r)
        else:
            hit, t_hit, normal = _capsule_hit(d, tc_, offs_, dist_, a, b, ba, baba, r)
        z = np.full(alpha.shape, np.inf)
        z[near] = np.where(hit, t_hit, tc_) / dn[near]
        shade = np.zeros(alpha.shape)
        if sphere and obj.retro:            # a ring light at the lens: brightest face-on
            cos = np.clip(-np.einsum("nk,nk->n", normal, d), 0.0, 1.0)
            shade[near] = 1.0 - RETRO_FALLOFF * (1.0 - cos)
        else:
            shade[near] = self._shade(normal)
        colour = np.asarray(obj.colour, dtype=np.float64) * 255.0
        premult = (alpha * shade)[..., None] * colour
        return premult.astype(np.float32), alpha.astype(np.float32), z.astype(np.float32)


def _sphere_approach(c, xn, yn, inv):
    """Range along each ray (x_n, y_n, 1) of its closest approach to the centre `c` (camera
    metres), and the squared distance there (float32 arrays of the rays' shape)."""
    tc = (xn * np.float32(c[0]) + yn * np.float32(c[1]) + np.float32(c[2])) * inv
    return tc, np.float32(c @ c) - tc * tc


def _capsule_approach(a, ba, baba, xn, yn, inv):
    """The same for the axis segment ``a + tau ba``, tau in [0, 1]; also returns tau.

    The distance from ``a + tau ba`` to the ray line is convex in tau, so the line-line
    solution clamped to [0, 1] is the closest point of the segment.
    """
    f32 = np.float32
    bard = (xn * f32(ba[0]) + yn * f32(ba[1]) + f32(ba[2])) * inv
    rda = (xn * f32(a[0]) + yn * f32(a[1]) + f32(a[2])) * inv
    den = f32(baba) - bard * bard
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = (rda * bard - f32(a @ ba)) / den
    tau = np.where(den > 1e-9 * baba, tau, f32(0.5))
    tau = np.clip(np.nan_to_num(tau, nan=0.5), 0.0, 1.0)
    tc = rda + tau * bard
    q2 = f32(a @ a) + tau * (f32(2.0 * (a @ ba)) + tau * f32(baba))
    return tc, q2 - tc * tc, tau


def _sphere_hit(d, tc_, offs_, dist_, c, r):
    """Exact ray-sphere intersection of unit rays `d` (n, 3): (hit (n,), range (n,), unit
    normal (n, 3)); rays that miss get the outward normal at their closest approach."""
    h2 = r * r - dist_ * dist_
    hit = h2 >= 0
    t_hit = tc_ - np.sqrt(np.where(hit, h2, 0.0))
    p = d * t_hit[:, None]
    normal = np.where(hit[:, None], (p - c) / r, offs_ / np.maximum(dist_, 1e-12)[:, None])
    return hit, t_hit, normal


def _capsule_hit(d, tc_, offs_, dist_, a, b, ba, baba, r):
    """Exact ray-capsule intersection (the cylinder, then the end spheres), as
    :func:`_sphere_hit`."""
    bard_ = d @ ba
    rdoa = -(d @ a)
    baoa = -float(ba @ a)
    A = baba - bard_ * bard_
    B = baba * rdoa - baoa * bard_
    C = baba * float(a @ a) - baoa * baoa - r * r * baba
    disc = B * B - A * C
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cyl = np.where(A > 1e-12, (-B - np.sqrt(np.maximum(disc, 0.0))) / A, np.inf)
    y = baoa + t_cyl * bard_
    cyl_ok = (disc >= 0) & (y > 0) & (y < baba) & np.isfinite(t_cyl)
    t_best = np.where(cyl_ok, t_cyl, np.inf)
    for end in (a, b):
        tce = d @ end
        h2 = r * r - (float(end @ end) - tce * tce)
        te = tce - np.sqrt(np.maximum(h2, 0.0))
        t_best = np.where((h2 >= 0) & (te < t_best), te, t_best)
    hit = np.isfinite(t_best)
    t_hit = np.where(hit, t_best, tc_)
    p = d * t_hit[:, None]
    tau_p = np.clip(((p - a) @ ba) / baba, 0.0, 1.0)
    nrm = p - (a + tau_p[:, None] * ba)
    normal = np.where(hit[:, None], nrm / np.maximum(np.linalg.norm(nrm, axis=-1), 1e-12)[:, None],
                      offs_ / np.maximum(dist_, 1e-12)[:, None])
    return hit, t_hit, normal


# ----------------------------------------------------------------------------- post
@functools.lru_cache(maxsize=1)
def _normal_table() -> np.ndarray:
    from scipy.special import ndtri

    return ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


def finish(image, *, rng=None, noise: float = 0.0, blur: float = 0.0, previous=None,
           motion: float = 0.0) -> np.ndarray:
    """Camera effects, then quantisation to uint8.

    Parameters
    ----------
    image : ndarray of shape (H, W, 3)
        Rendered float image, grey levels.
    rng : numpy.random.Generator, optional
        Needed when ``noise > 0``.
    noise : float
        Standard deviation of additive Gaussian sensor noise, grey levels.
    blur : float
        Defocus: standard deviation of a Gaussian point-spread function, pixels.
    previous, motion : optional
        Motion blur by blending with the previous exposure (`previous`, same shape) with
        weight `motion` (0..1); the session renders sub-frames for exact motion blur instead.

    Returns
    -------
    ndarray of shape (H, W, 3), uint8
    """
    img = np.asarray(image, dtype=np.float32)
    if previous is not None and motion > 0:
        img = (1.0 - motion) * img + motion * np.asarray(previous, dtype=np.float32)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(blur), sigmaY=float(blur),
                               borderType=cv2.BORDER_REFLECT)
    # round to nearest and saturate to 0..255 (rendered grey levels are never negative)
    out = cv2.convertScaleAbs(img)
    if noise > 0:
        if rng is None:
            raise RenderError("Expected a numpy Generator `rng` when `noise` > 0.")
        # Gaussian by inverse transform of 16-bit uniforms through a table of the normal
        # quantiles (2^16 equiprobable values), rounded to whole grey levels (the variance
        # grows by 1/12 grey level^2); added with saturation
        table = np.rint(_normal_table() * np.float32(noise)).astype(np.int16)
        n = np.take(table, rng.integers(0, 65536, out.shape, dtype=np.uint16))
        out = cv2.add(out, n, dtype=cv2.CV_8U)
    return out



# ----------------------------------------------------------------------------- truth visibility
def _segment_distance(p0, p1, q0, q1):
    """Shortest distance between segments p0-p1 and q0-q1 (broadcast over leading axes).

    Ericson, *Real-Time Collision Detection* (2005), 5.1.9, vectorised.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("...k,...k->...", d1, d1)
    e = np.einsum("...k,...k->...", d2, d2)
    f = np.einsum("...k,...k->...", d2, r)
    c = np.einsum("...k,...k->...", d1, r)
    b = np.einsum("...k,...k->...", d1, d2)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-15, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = np.where(e > 1e-15, (b * s + f) / e, 0.0)      # q a point: t = 0
        t_c = np.clip(t, 0.0, 1.0)
        s = np.where((t != t_c) | (e <= 1e-15), np.clip((b * t_c - c) / a, 0.0, 1.0), s)
    close_p = p0 + s[..., None] * d1
    close_q = q0 + t_c[..., None] * d2
    return np.linalg.norm(close_p - close_q, axis=-1)


def point_visibility(camera: Camera, points, *, normals=None, owners=None, capsules=None,
                     plates=None, spheres=None, clearance: float = 5e-4) -> dict:
    """Whether each point is seen by `camera`: in the image, facing it, not occluded.

    Parameters
    ----------
    camera : Camera
    points : array_like of shape (n_frames, n_points, 3)
        Lab metres; NaN = absent (never visible).
    normals : array_like of shape (n_frames, n_points, 3), optional
        Outward normal of the surface carrying each point (the visible side of a tag); NaN
        or None = omnidirectional (a sphere centre).
    owners : sequence of (kind, index) or None, one per point
        The occluder carrying the point (``("plate", k)`` or ``("sphere", k)``), ignored when
        testing that point.
    capsules : (a (n_frames, n_c, 3), b (n_frames, n_c, 3), radius (n_c,)), optional
    plates : (T_lab_obj (n_frames, n_p, 4, 4), extent (n_p, 4)), optional
        Rectangles ``u_min, u_max, v_min, v_max`` in each plate's frame.
    spheres : (centre (n_frames, n_s, 3), radius (n_s,)), optional
    clearance : float
        The last `clearance` metres of each sight line are not tested, so a surface carrying
        a point does not hide it.

    Returns
    -------
    dict of str to ndarray
        ``uv`` (n_frames, n_points, 2) pixels (NaN behind the camera) and boolean
        (n_frames, n_points) ``in_image``, ``facing``, ``unoccluded`` and
        ``visible`` (all three).
    """
    p = check_shape(points, "(F, P, 3)", "points")
    F, P = p.shape[:2]
    uv = camera.project(p)
    in_image = camera.in_image(uv) & np.all(np.isfinite(uv), axis=-1)
    C = np.asarray(camera.center)
    sight = C - p
    dist = np.linalg.norm(sight, axis=-1)
    if normals is None:
        facing = np.ones((F, P), dtype=bool)
    else:
        n = check_shape(normals, "(F, P, 3)", "normals")
        dot = np.einsum("fpk,fpk->fp", n, sight)
        facing = np.where(np.all(np.isfinite(n), axis=-1), dot > 0, True)
    with np.errstate(invalid="ignore", divide="ignore"):
        end = p + sight * (clearance / dist)[..., None]       # stop short of the point
    occluded = np.zeros((F, P), dtype=bool)
    owners = list(owners) if owners is not None else [None] * P
    if capsules is not None:
        a, b, r = capsules
        a = np.asarray(a, float)[:, None]
        b = np.asarray(b, float)[:, None]
        d = _segment_distance(np.broadcast_to(C, end.shape)[:, :, None], end[:, :, None], a, b)
        occluded |= np.any(d < np.asarray(r, float), axis=-1)
    if plates is not None:
        T, ext = plates
        T = np.asarray(T, float)                              # (F, n_p, 4, 4)
        ext = np.asarray(ext, float)
        n_p = T.shape[1]
        o = T[:, None, :, :3, 3]
        nz = T[:, None, :, :3, 2]
        seg = end[:, :, None] - C                             # (F, P, 1, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.einsum("fpqk,fpqk->fpq", nz, o - C) / np.einsum("fpqk,fpqk->fpq", nz, seg)
        x = C + t[..., None] * seg - o
        u = np.einsum("fpqk,fpqk->fpq", x, T[:, None, :, :3, 0])
        v = np.einsum("fpqk,fpqk->fpq", x, T[:, None, :, :3, 1])
        hit = ((t > 0) & (t < 1) & (u >= ext[:, 0]) & (u <= ext[:, 1])
               & (v >= ext[:, 2]) & (v <= ext[:, 3]))
        for k, own in enumerate(owners):
            if own is not None and own[0] == "plate":
                hit[:, k, own[1]] = False
        occluded |= np.any(hit, axis=-1) if n_p else False
    if spheres is not None:
        c, r = spheres
        c = np.asarray(c, float)[:, None]
        d = _segment_distance(np.broadcast_to(C, end.shape)[:, :, None], end[:, :, None], c, c)
        hit = d < np.asarray(r, float)
        for k, own in enumerate(owners):
            if own is not None and own[0] == "sphere":
                hit[:, k, own[1]] = False
        occluded |= np.any(hit, axis=-1)
    finite = np.all(np.isfinite(p), axis=-1)
    unoccluded = ~occluded & finite
    return {"uv": uv, "in_image": in_image, "facing": facing & finite, "unoccluded": unoccluded,
            "visible": in_image & facing & unoccluded}
