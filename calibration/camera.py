"""The camera model: OpenCV's pinhole (with every distortion term) and fisheye models.

Conventions (see docs/conventions.md)
-------------------------------------
- A camera is posed as in OpenCV: ``x_cam = R @ x_lab + t`` where ``R`` is given by the
  Rodrigues vector :attr:`Camera.rotation` and ``t`` by :attr:`Camera.translation` (metres).
  Camera axes: x right, y down, z forward (the optical axis).
- Pixels are ``(x, y) = (column, row)``, origin at the centre of the top-left pixel.
- Normalised image coordinates are ``(x_cam / z_cam, y_cam / z_cam)``, before distortion.
- NaN means "missing": NaN in, NaN out. Points on or behind the camera plane (``z_cam <= 0``)
  have no image and project to NaN.

Distortion models (Zhang 2000; Brown 1971; OpenCV ``calib3d`` documentation)
-----------------------------------------------------------------------------
``model="pinhole"`` takes OpenCV's coefficient vector of length 0, 4, 5, 8, 12 or 14,
``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]])``::

    r2 = x^2 + y^2
    radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
    x'' = x radial + 2 p1 x y + p2 (r2 + 2 x^2) + s1 r2 + s2 r2^2
    y'' = y radial + p1 (r2 + 2 y^2) + 2 p2 x y + s3 r2 + s4 r2^2
    (x''', y''') = tilt(tau_x, tau_y) applied to (x'', y'')
    u = fx x''' + cx,   v = fy y''' + cy

``model="fisheye"`` takes ``(k1, k2, k3, k4)`` of OpenCV's equidistant model (Kannala &
Brandt 2006)::

    theta = atan(r),  theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    (x'', y'') = (theta_d / r) (x, y),   u = fx x'' + cx,   v = fy y'' + cy

Both agree with ``cv2.projectPoints`` / ``cv2.fisheye.projectPoints`` to 1e-9 px. The camera
matrix has no skew (OpenCV's ``projectPoints`` ignores ``K[0, 1]``, so a skewed matrix would
silently mean two different cameras). :meth:`Camera.undistort` inverts the full model with
Newton's method to an explicit pixel tolerance, not OpenCV's default of five fixed-point
iterations, which leaves pixels of error at the corners of wide lenses.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from kinematics.validation import MarkerlabError, check_shape

__all__ = ["Camera", "CameraError", "PINHOLE_DISTORTION_LENGTHS", "polynomial_distortion"]

#: Lengths of the distortion vector that OpenCV accepts for the pinhole model.
PINHOLE_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)
_MODELS = ("pinhole", "fisheye")


class CameraError(MarkerlabError):
    """A camera's parameters are invalid (shape, value or model)."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _finite(a: np.ndarray, what: str, camera: str) -> None:
    if not np.all(np.isfinite(a)):
        raise CameraError(
            f"Expected `{what}` of camera {camera!r} to be finite, got {np.asarray(a).tolist()}. "
            "A calibration that failed to converge gives NaN or inf; re-run it or fix the file.")


def _tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor projection matrix (computeTiltProjectionMatrix)."""
    cx, sx = math.cos(tau_x), math.sin(tau_x)
    cy, sy = math.cos(tau_y), math.sin(tau_y)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, sx], [0.0, -sx, cx]])
    rot_y = np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([[rot_xy[2, 2], 0.0, -rot_xy[0, 2]],
                       [0.0, rot_xy[2, 2], -rot_xy[1, 2]],
                       [0.0, 0.0, 1.0]])
    return proj_z @ rot_xy


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera: intrinsics, distortion and its pose in the lab.

    Parameters
    ----------
    name : str
        Unique name within a rig (``"cam_00"``).
    size : (int, int)
        Image ``(width, height)`` in pixels.
    matrix : array_like of shape (3, 3)
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; ``fx, fy > 0``.
    distortion : array_like of shape (n,)
        OpenCV distortion coefficients: n in 0, 4, 5, 8, 12, 14 for ``model="pinhole"``,
        n = 4 for ``model="fisheye"``.
    rotation : array_like of shape (3,)
        Rodrigues vector (radians) of the lab-to-camera rotation ``R``.
    translation : array_like of shape (3,)
        ``t`` in ``x_cam = R @ x_lab + t``, metres (the lab origin in camera coordinates).
    model : {"pinhole", "fisheye"}
        Distortion model.
    pixel_noise : float, optional
        Standard deviation of the camera's image noise per pixel coordinate, pixels, as its
        calibration measured it (:func:`calibration.calibrate_rig`); None = not measured.
        :func:`capture.triangulate` weighs the camera's views by it.
    lab_frame_covariance : array_like of shape (6, 6), optional
        Covariance of the lab frame the camera is posed in, as the floor views that set it
        measured it (:func:`calibration.lab_frame.lab_frame_covariance`): a small rotation
        ``omega`` (radians, about the lab origin) and translation ``tau`` (metres) of the lab
        frame against the cameras, ``(omega, tau)``. The cameras of one calibration share it;
        :func:`capture.triangulate` adds its effect to each point's covariance. None = not
        measured (a rig in the first camera's frame, a file written by another tool).

    Notes
    -----
    All arrays are stored as read-only float64 copies. Change a camera with
    ``dataclasses.replace(camera, translation=...)``; the new one is validated again.
    """

    name: str
    size: tuple[int, int]
    matrix: np.ndarray
    distortion: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    model: str = "pinhole"
    pixel_noise: float | None = None
    lab_frame_covariance: np.ndarray | None = None

    # ------------------------------------------------------------------ construction
    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise CameraError(f"Expected the camera `name` to be a non-empty string, got {self.name!r}.")
        name = self.name
        set_ = object.__setattr__

        size = self.size
        if not isinstance(size, tuple):
            size = tuple(np.asarray(size).tolist()) if np.ndim(size) == 1 else (size,)
        if (len(size) != 2 or not all(isinstance(s, int | np.integer) and not isinstance(s, bool)
                                      for s in size) or min(size) <= 0):
            raise CameraError(
                f"Expected `size` of camera {name!r} to be (width, height) in pixels, two positive "
                f"integers, got {self.size!r}. Write it as [1280, 720].")
        set_(self, "size", (int(size[0]), int(size[1])))

        if self.model not in _MODELS:
            raise CameraError(f"Expected `model` of camera {name!r} to be one of {_MODELS}, "
                              f"got {self.model!r}.")

        matrix = check_shape(self.matrix, "(3, 3)", f"matrix` of camera `{name}",
                             hint="Give the 3x3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].")
        _finite(matrix, "matrix", name)
        if not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
            raise CameraError(
                f"Expected positive focal lengths fx = matrix[0, 0] and fy = matrix[1, 1] for camera "
                f"{name!r}, got fx = {matrix[0, 0]}, fy = {matrix[1, 1]}. A negative focal length "
                "usually means the image was flipped; flip the pose instead.")
        if matrix[0, 1] != 0 or matrix[1, 0] != 0 or not np.array_equal(matrix[2], [0.0, 0.0, 1.0]):
            raise CameraError(
                f"Expected camera {name!r} matrix of the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                f"got {matrix.tolist()}. Skew is not supported (OpenCV's projectPoints ignores it); "
                "re-calibrate without it, and divide the matrix by matrix[2, 2] if it is scaled.")

        dist = np.asarray(self.distortion, dtype=np.float64)
        if dist.ndim == 2 and 1 in dist.shape:       # OpenCV returns (1, n)
            dist = dist.reshape(-1)
        allowed = PINHOLE_DISTORTION_LENGTHS if self.model == "pinhole" else (4,)
        if dist.ndim != 1 or dist.size not in allowed:
            raise CameraError(
                f"Expected `distortion` of camera {name!r} ({self.model} model) to have one of the "
                f"lengths {allowed}, got shape {np.shape(self.distortion)}. OpenCV orders it "
                + ("(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]]); pad with zeros."
                   if self.model == "pinhole" else "(k1, k2, k3, k4) for cv2.fisheye."))
        _finite(dist, "distortion", name)

        rotation = check_shape(self.rotation, "(3,)", f"rotation` of camera `{name}",
                               hint="Give a Rodrigues vector (cv2.Rodrigues turns a 3x3 matrix into one), "
                                    "or use Camera.from_T_cam_lab.")
        _finite(rotation, "rotation", name)
        translation = check_shape(self.translation, "(3,)", f"translation` of camera `{name}",
                                  hint="Give t of x_cam = R @ x_lab + t in metres.")
        _finite(translation, "translation", name)

        noise = self.pixel_noise
        if noise is not None:
            if (isinstance(noise, bool) or not isinstance(noise, int | float | np.integer | np.floating)
                    or not (math.isfinite(noise) and noise > 0)):
                raise CameraError(
                    f"Expected `pixel_noise` of camera {name!r} to be a positive number of pixels "
                    f"or None (not measured), got {noise!r}.")
            set_(self, "pixel_noise", float(noise))
        if self.lab_frame_covariance is not None:
            cov = check_shape(self.lab_frame_covariance, "(6, 6)",
                              f"lab_frame_covariance` of camera `{name}",
                              hint="Give the 6 x 6 covariance of (rotation, translation), or None.")
            _finite(cov, "lab_frame_covariance", name)
            cov = 0.5 * (cov + cov.T)
            if np.any(np.diag(cov) < 0):
                raise CameraError(f"Expected `lab_frame_covariance` of camera {name!r} to be a "
                                  f"covariance (non-negative diagonal), got diagonal "
                                  f"{np.diag(cov).tolist()}.")
            set_(self, "lab_frame_covariance", _readonly(cov))

        set_(self, "matrix", _readonly(matrix))
        set_(self, "distortion", _readonly(dist))
        set_(self, "rotation", _readonly(rotation))
        set_(self, "translation", _readonly(translation))

    @classmethod
    def from_T_cam_lab(cls, name, size, matrix, distortion, T_cam_lab, model="pinhole",
                       pixel_noise=None) -> Camera:
        """Build a camera from its extrinsic transform.

        Parameters
        ----------
        T_cam_lab : array_like of shape (4, 4) or (3, 4)
            Maps lab points (metres) to camera coordinates; its rotation part must be a
            proper rotation (checked to 1e-6).
        name, size, matrix, distortion, model, pixel_noise
            As for :class:`Camera`.
        """
        T = np.asarray(T_cam_lab, dtype=np.float64)
        if T.shape not in ((4, 4), (3, 4)):
            raise CameraError(f"Expected `T_cam_lab` to have shape (4, 4) or (3, 4), got {T.shape}.")
        R = T[:3, :3]
        if not np.all(np.isfinite(T)):
            raise CameraError(f"Expected `T_cam_lab` of camera {name!r} to be finite, got {T.tolist()}.")
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
            raise CameraError(
                f"Expected the rotation part of `T_cam_lab` of camera {name!r} to be a proper rotation "
                f"(R R^T = I, det R = +1), got det = {np.linalg.det(R):.6g}. A det of -1 means a "
                "left-handed frame; a scaled matrix means the transform includes scale.")
        rvec = Rotation.from_matrix(np.array(R)).as_rotvec()
        return cls(name, size, matrix, distortion, rvec, T[:3, 3], model=model,
                   pixel_noise=pixel_noise)

    @classmethod
    def look_at(cls, name, size, matrix, eye, target, up=(0.0, 0.0, 1.0), distortion=(),
                model="pinhole") -> Camera:
        """A camera at `eye` (lab, metres) whose optical axis points at `target`.

        The image's "up" (negative camera y) is as close to the lab direction `up` as
        possible; ``up`` must not be parallel to the viewing direction.
        """
        eye = check_shape(eye, "(3,)", "eye")
        target = check_shape(target, "(3,)", "target")
        up = check_shape(up, "(3,)", "up")
        z = target - eye
        if not np.linalg.norm(z) > 0:
            raise CameraError(f"Expected `eye` and `target` to differ, got both {eye.tolist()}.")
        z = z / np.linalg.norm(z)
        x = np.cross(z, up)
        if not np.linalg.norm(x) > 1e-9 * np.linalg.norm(up):
            raise CameraError(f"Expected `up` {up.tolist()} not parallel to the viewing direction "
                              f"{z.tolist()}; pick another `up`.")
        x = x / np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ eye
        return cls.from_T_cam_lab(name, size, matrix, distortion, T, model=model)

    # ------------------------------------------------------------------ identity
    def __eq__(self, other):
        if not isinstance(other, Camera):
            return NotImplemented
        lab_a, lab_b = self.lab_frame_covariance, other.lab_frame_covariance
        return (self.name == other.name and self.size == other.size and self.model == other.model
                and self.pixel_noise == other.pixel_noise
                and (lab_a is None) == (lab_b is None)
                and (lab_a is None or np.array_equal(lab_a, lab_b))
                and all(np.array_equal(getattr(self, f), getattr(other, f))
                        for f in ("matrix", "distortion", "rotation", "translation")))

    __hash__ = None  # arrays inside; compare with ==

    def replace(self, **changes) -> Camera:
        """A copy with some fields changed (``dataclasses.replace``), validated again."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ derived quantities
    @cached_property
    def rotation_matrix(self) -> np.ndarray:
        """``R`` (3, 3) of ``x_cam = R @ x_lab + t``, read-only."""
        return _readonly(Rotation.from_rotvec(np.array(self.rotation)).as_matrix())

    @cached_property
    def T_cam_lab(self) -> np.ndarray:
        """(4, 4) transform mapping lab points to camera coordinates, read-only."""
        T = np.eye(4)
        T[:3, :3] = self.rotation_matrix
        T[:3, 3] = self.translation
        return _readonly(T)

    @cached_property
    def center(self) -> np.ndarray:
        """Camera centre (3,) in the lab frame, metres: ``-R.T @ t``."""
        return _readonly(-self.rotation_matrix.T @ self.translation)

    @cached_property
    def _coefficients(self) -> dict:
        """Distortion coefficients padded to the full model, and which terms are active."""
        d = np.zeros(14)
        d[: self.distortion.size] = self.distortion
        K = self.matrix
        c = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
        if self.model == "fisheye":
            c["k"] = tuple(self.distortion)
            return c
        c.update(k1=d[0], k2=d[1], p1=d[2], p2=d[3], k3=d[4], k4=d[5], k5=d[6], k6=d[7],
                 s=tuple(d[8:12]), rational=bool(np.any(d[5:8])), prism=bool(np.any(d[8:12])),
                 tangential=bool(np.any(d[2:4])))
        c["tilt"] = _tilt_matrix(d[12], d[13]) if np.any(d[12:14]) else None
        return c

    # ------------------------------------------------------------------ the model
    def _distort(self, x, y, jacobian=False):
        """Normalised undistorted (x, y) -> pixels (u, v) [and the 2x2 Jacobian entries]."""
        c = self._coefficients
        if self.model == "fisheye":
            return self._distort_fisheye(x, y, jacobian)
        k1, k2, k3 = c["k1"], c["k2"], c["k3"]
        xx = x * x
        yy = y * y
        xy = x * y
        r2 = xx + yy
        num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if c["rational"]:
            k4, k5, k6 = c["k4"], c["k5"], c["k6"]
            den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
            radial = num / den
        else:
            radial = num
        xd = x * radial
        yd = y * radial
        p1, p2 = c["p1"], c["p2"]
        if c["tangential"]:
            xd += 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
            yd += p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        s1, s2, s3, s4 = c["s"]
        if c["prism"]:
            xd += r2 * (s1 + s2 * r2)
            yd += r2 * (s3 + s4 * r2)
        tilt = c["tilt"]
        if jacobian:
            dnum = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            if c["rational"]:
                dden = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
                drad = (dnum - radial * dden) / den          # d radial / d r2
            else:
                drad = dnum
            drad2 = 2.0 * drad               # d radial/dx = drad2 x, d radial/dy = drad2 y
            j00 = radial + drad2 * xx
            j01 = drad2 * xy                 # radial and tangential parts are symmetric
            j11 = radial + drad2 * yy
            if c["tangential"]:
                j00 += (2.0 * p1) * y + (6.0 * p2) * x
                j01 += (2.0 * p1) * x + (2.0 * p2) * y
                j11 += (6.0 * p1) * y + (2.0 * p2) * x
            j10 = j01
            if c["prism"]:
                j10 = j01.copy()
                gx = 2.0 * (s1 + 2.0 * s2 * r2)
                gy = 2.0 * (s3 + 2.0 * s4 * r2)
                j00 += gx * x
                j01 += gx * y
                j10 += gy * x
                j11 += gy * y
        if tilt is not None:
            v0 = tilt[0, 0] * xd + tilt[0, 1] * yd + tilt[0, 2]
            v1 = tilt[1, 0] * xd + tilt[1, 1] * yd + tilt[1, 2]
            v2 = tilt[2, 0] * xd + tilt[2, 1] * yd + tilt[2, 2]
            inv = 1.0 / v2
            xt = v0 * inv
            yt = v1 * inv
            if jacobian:
                # d(xt, yt)/d(xd, yd), then chain with d(xd, yd)/d(x, y)
                t00 = (tilt[0, 0] - xt * tilt[2, 0]) * inv
                t01 = (tilt[0, 1] - xt * tilt[2, 1]) * inv
                t10 = (tilt[1, 0] - yt * tilt[2, 0]) * inv
                t11 = (tilt[1, 1] - yt * tilt[2, 1]) * inv
                j00, j01, j10, j11 = (t00 * j00 + t01 * j10, t00 * j01 + t01 * j11,
                                      t10 * j00 + t11 * j10, t10 * j01 + t11 * j11)
            xd, yd = xt, yt
        fx, fy = c["fx"], c["fy"]
        u = fx * xd + c["cx"]
        v = fy * yd + c["cy"]
        if not jacobian:
            return u, v
        return u, v, (fx * j00, fx * j01, fy * j10, fy * j11)

    def _radial(self, r2):
        c = self._coefficients
        num = 1.0 + r2 * (c["k1"] + r2 * (c["k2"] + r2 * c["k3"]))
        if c["rational"]:
            num = num / (1.0 + r2 * (c["k4"] + r2 * (c["k5"] + r2 * c["k6"])))
        return num

    def _distort_fisheye(self, x, y, jacobian):
        c = self._coefficients
        k1, k2, k3, k4 = c["k"]
        r2 = x * x + y * y
        r = np.sqrt(r2)
        small = r < 1e-8
        r_safe = np.where(small, 1.0, r)
        theta = np.arctan(r)
        t2 = theta * theta
        poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        theta_d = theta * poly
        scale = np.where(small, 1.0, theta_d / r_safe)
        u = c["fx"] * x * scale + c["cx"]
        v = c["fy"] * y * scale + c["cy"]
        if not jacobian:
            return u, v
        dtheta_d = poly + t2 * (2.0 * k1 + t2 * (4.0 * k2 + t2 * (6.0 * k3 + t2 * 8.0 * k4)))
        dtheta_dr = 1.0 / (1.0 + r2)
        # (d scale / d r) / r, with its limit 2 (k1 - 1/3) at r -> 0
        g = np.where(small, 2.0 * (k1 - 1.0 / 3.0),
                     (dtheta_d * dtheta_dr * r_safe - theta_d) / (r_safe * r_safe * r_safe))
        j00 = scale + g * x * x
        j01 = g * x * y
        j11 = scale + g * y * y
        return u, v, (c["fx"] * j00, c["fx"] * j01, c["fy"] * j01, c["fy"] * j11)

    def project(self, p_lab, *, return_jacobian: bool = False):
        """Project lab points to distorted pixel coordinates.

        Parameters
        ----------
        p_lab : array_like of shape (..., 3)
            Points in the lab frame, metres. NaN rows project to NaN.
        return_jacobian : bool
            Also return ``d(pixel)/d(p_lab)``.

        Returns
        -------
        pixels : ndarray of shape (..., 2)
            ``(x, y)`` = (column, row) in pixels; NaN for NaN input and for points with
            ``z_cam <= 0`` (on or behind the camera plane). Points outside the image are
            projected all the same.
        jacobian : ndarray of shape (..., 2, 3), only if `return_jacobian`
            Pixels per metre; NaN where `pixels` is NaN.
        """
        p = check_shape(p_lab, "(..., 3)", "p_lab")
        rows = p.reshape(-1, 3).T
        out = self.project_rows(rows, jacobian=return_jacobian)
        pixels = np.stack(out[:2], axis=-1).reshape(p.shape[:-1] + (2,))
        if not return_jacobian:
            return pixels
        J = np.stack(out[2:], axis=0).transpose(2, 0, 1).reshape(p.shape[:-1] + (2, 3))
        return pixels, J

    def project_rows(self, P, *, jacobian: bool = False):
        """:meth:`project` for points stored as rows of coordinates, for batched solvers.

        Parameters
        ----------
        P : ndarray of shape (3, n)
            Lab coordinates ``(x, y, z)`` of n points as three rows, metres (not validated).
        jacobian : bool
            Also return the Jacobian rows.

        Returns
        -------
        u, v : ndarray of shape (n,)
            Pixels; NaN as in :meth:`project`.
        du, dv : ndarray of shape (3, n), only if `jacobian`
            ``d(u)/d(p_lab)`` and ``d(v)/d(p_lab)``, pixels per metre.
        """
        R = self.rotation_matrix
        X, Y, Z = R @ P + self.translation[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            iz = 1.0 / Z
            in_front = Z > 0
            if not np.all(in_front):
                iz[~in_front] = np.nan
            x = X * iz
            y = Y * iz
            out = self._distort(x, y, jacobian=jacobian)
            if not jacobian:
                return out
            u, v, (j00, j01, j10, j11) = out
            # d(x, y)/d(X, Y, Z) = [[1/Z, 0, -x/Z], [0, 1/Z, -y/Z]]; d(X, Y, Z)/d(p_lab) = R
            A = np.empty((2, 3, Z.size))
            np.multiply(j00, iz, out=A[0, 0])
            np.multiply(j01, iz, out=A[0, 1])
            np.multiply(j10, iz, out=A[1, 0])
            np.multiply(j11, iz, out=A[1, 1])
            A[0, 2] = -(A[0, 0] * x + A[0, 1] * y)
            A[1, 2] = -(A[1, 0] * x + A[1, 1] * y)
            J = np.matmul(R.T, A)
            return u, v, J[0], J[1]

    def undistort(self, pixels, *, tol_px: float = 1e-10, max_iter: int = 50) -> np.ndarray:
        """Distorted pixels to normalised (undistorted) image coordinates.

        Inverts the full distortion model with Newton's method on the pixel residual
        (vectorised; each point stops once ``|project(undistort(px)) - px| <= tol_px``).

        Parameters
        ----------
        pixels : array_like of shape (..., 2)
            Distorted pixel coordinates ``(x, y)`` = (column, row). NaN = unseen.
        tol_px : float
            Convergence tolerance on the reprojected pixel error, pixels.
        max_iter : int
            Newton iterations before giving up on a point.

        Returns
        -------
        ndarray of shape (..., 2)
            ``(x_cam / z_cam, y_cam / z_cam)``. NaN for NaN input and for pixels the model
            cannot invert (beyond the fold of a strongly distorting lens, where the model's
            Jacobian is singular, or no convergence in `max_iter` iterations).
        """
        px = check_shape(pixels, "(..., 2)", "pixels")
        flat = px.reshape(-1, 2)
        x, y = self.undistort_rows(flat[:, 0], flat[:, 1], tol_px=tol_px, max_iter=max_iter)
        return np.stack([x, y], axis=-1).reshape(px.shape)

    def undistort_rows(self, u, v, *, tol_px: float = 1e-10, max_iter: int = 50):
        """:meth:`undistort` for pixel coordinates given as two arrays, for batched solvers.

        Parameters
        ----------
        u, v : ndarray of shape (n,)
            Distorted pixel coordinates (not validated); NaN = unseen.
        tol_px, max_iter
            As for :meth:`undistort`.

        Returns
        -------
        x, y : ndarray of shape (n,)
            Normalised image coordinates; NaN as in :meth:`undistort`.
        """
        c = self._coefficients
        xd = (u - c["cx"]) * (1.0 / c["fx"])
        yd = (v - c["cy"]) * (1.0 / c["fy"])
        if self.model == "fisheye":
            xy = self._undistort_fisheye(xd, yd, tol_px, max_iter)
            return xy[:, 0], xy[:, 1]
        n = len(xd)
        finite = np.isfinite(xd) & np.isfinite(yd)
        if np.all(finite):
            ox = np.empty(n)
            oy = np.empty(n)
            idx = slice(None)
            ut, vt = u, v
        else:
            ox = np.full(n, np.nan)
            oy = np.full(n, np.nan)
            idx = np.flatnonzero(finite)
            ut, vt, xd, yd = u[idx], v[idx], xd[idx], yd[idx]
        x, y = self._initial_undistorted(ut, vt, xd, yd)
        self._newton_undistort(ox, oy, idx, ut, vt, x, y, tol_px, max_iter)
        return ox, oy

    # Spacing (pixels) of the grid of exact inverses that starts Newton's method in undistort.
    _GRID_STEP = 8.0

    @cached_property
    def _undistort_grid(self):
        """Exact undistorted coordinates on a pixel grid covering the image and a margin."""
        w, h = self.size
        step = self._GRID_STEP
        margin = 2 * step
        us = np.arange(-margin, w + margin + step, step)
        vs = np.arange(-margin, h + margin + step, step)
        U, V = (a.ravel() for a in np.meshgrid(us, vs))
        c = self._coefficients
        nx = np.full(U.size, np.nan)
        ny = np.full(U.size, np.nan)
        self._newton_undistort(nx, ny, np.arange(U.size), U, V, (U - c["cx"]) / c["fx"],
                               (V - c["cy"]) / c["fy"], 1e-10, 100)
        return us[0], vs[0], 1.0 / step, us.size, vs.size, nx, ny

    def _initial_undistorted(self, ut, vt, xd, yd):
        """Start for Newton: bilinear interpolation in the grid of exact inverses (linear
        extrapolation beyond it), else the distorted point itself."""
        c = self._coefficients
        if not (c["tangential"] or c["prism"] or c["tilt"] is not None or c["rational"]
                or c["k1"] or c["k2"] or c["k3"]):
            return xd, yd                   # no distortion: exact already
        u0, v0, inv_step, nu, nv, nx, ny = self._undistort_grid
        gu = (ut - u0) * inv_step
        gv = (vt - v0) * inv_step
        iu = np.clip(gu, 0, nu - 2).astype(np.intp)
        iv = np.clip(gv, 0, nv - 2).astype(np.intp)
        a = gu - iu
        b = gv - iv
        k = iv * nu + iu
        ab = a * b
        est = []
        for nodes in (nx, ny):
            n00 = nodes.take(k)
            n01 = nodes.take(k + 1)
            n10 = nodes.take(k + nu)
            n11 = nodes.take(k + (nu + 1))
            est.append(n00 + a * (n01 - n00) + b * (n10 - n00) + ab * (n11 - n10 - n01 + n00))
        x, y = est
        ok = np.isfinite(x) & np.isfinite(y)
        if not np.all(ok):
            x = np.where(ok, x, xd)
            y = np.where(ok, y, yd)
        return x, y

    def _newton_undistort(self, ox, oy, idx, ut, vt, x, y, tol_px, max_iter):
        """Newton's method on pixel(x, y) = (ut, vt); writes converged roots to ox/oy[idx].

        The lens's own root has a positive radial factor and Jacobian determinant; beyond the
        fold of a strongly distorting model Newton can reach a spurious mirror root, which is
        rejected (left NaN).
        """
        with np.errstate(all="ignore"):
            # First check without the Jacobian: a good start is often within tolerance.
            u, v = self._distort(x, y)
            ru = u - ut
            rv = v - vt
            done = (np.abs(ru) <= tol_px) & (np.abs(rv) <= tol_px) & (self._radial(x * x + y * y) > 0)
            if np.all(done):
                ox[idx] = x
                oy[idx] = y
                return
            if isinstance(idx, slice):
                ox[:] = np.nan          # filled in below as points converge
                oy[:] = np.nan
                idx = np.arange(x.size)
            if np.any(done):
                ox[idx[done]] = x[done]
                oy[idx[done]] = y[done]
                keep = ~done
                idx, x, y, ut, vt = idx[keep], x[keep], y[keep], ut[keep], vt[keep]
            for it in range(max_iter + 1):
                u, v, (j00, j01, j10, j11) = self._distort(x, y, jacobian=True)
                ru = u - ut
                rv = v - vt
                det = j00 * j11 - j01 * j10
                if it > 0:
                    done = (np.abs(ru) <= tol_px) & (np.abs(rv) <= tol_px)
                    n_done = np.count_nonzero(done)
                    if n_done == idx.size or n_done > 0.3 * idx.size or it == max_iter:
                        good = done & (det > 0) & (self._radial(x * x + y * y) > 0)
                        ox[idx[good]] = x[good]
                        oy[idx[good]] = y[good]
                        if n_done == idx.size or it == max_iter:
                            return
                        keep = ~done & np.isfinite(det)
                        idx, x, y, ut, vt = idx[keep], x[keep], y[keep], ut[keep], vt[keep]
                        ru, rv, det = ru[keep], rv[keep], det[keep]
                        j00, j01, j10, j11 = j00[keep], j01[keep], j10[keep], j11[keep]
                        if idx.size == 0:
                            return
                # Newton step: solve J d = r (points already converged move by round-off only)
                inv = 1.0 / det
                x = x - (j11 * ru - j01 * rv) * inv
                y = y - (j00 * rv - j10 * ru) * inv

    def _undistort_fisheye(self, xd, yd, tol_px, max_iter):
        """Invert theta_d(theta) by 1-D Newton; the fisheye model is purely radial."""
        k1, k2, k3, k4 = self._coefficients["k"]
        f = max(self._coefficients["fx"], self._coefficients["fy"])
        theta_d = np.hypot(xd, yd)
        theta = np.clip(theta_d, 0.0, np.pi / 2)
        tol = tol_px / f
        with np.errstate(all="ignore"):
            converged = ~np.isfinite(theta_d)
            for _ in range(max_iter):
                t2 = theta * theta
                poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
                res = theta * poly - theta_d
                converged = np.abs(res) <= 0.5 * tol
                if np.all(converged | ~np.isfinite(res)):
                    break
                dpoly = poly + t2 * (2.0 * k1 + t2 * (4.0 * k2 + t2 * (6.0 * k3 + t2 * 8.0 * k4)))
                theta = np.where(converged, theta, theta - res / dpoly)
            t2 = theta * theta
            dpoly = poly + t2 * (2.0 * k1 + t2 * (4.0 * k2 + t2 * (6.0 * k3 + t2 * 8.0 * k4)))
            ok = converged & (dpoly > 0) & (theta >= 0) & (theta < np.pi / 2)
            scale = np.where(theta_d > 1e-15, np.tan(theta) / np.where(theta_d > 1e-15, theta_d, 1.0),
                             1.0)
            scale = np.where(ok, scale, np.nan)
        return np.stack([xd * scale, yd * scale], axis=-1)

    def backproject(self, pixels, **undistort_options) -> np.ndarray:
        """Unit ray directions in the lab frame through distorted pixels.

        Parameters
        ----------
        pixels : array_like of shape (..., 2)
            Distorted pixel coordinates; NaN = unseen.
        **undistort_options
            Passed to :meth:`undistort` (``tol_px``, ``max_iter``).

        Returns
        -------
        ndarray of shape (..., 3)
            Unit vectors (lab frame) from :attr:`center` through each pixel; NaN where
            :meth:`undistort` is NaN. The lab point of a pixel at depth ``z_cam = d`` is
            ``center + s * ray`` with ``s = d / (ray @ R[2])``.
        """
        xy = self.undistort(pixels, **undistort_options)
        d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
        return d_cam @ self.rotation_matrix   # R.T @ d for each row

    def in_image(self, pixels) -> np.ndarray:
        """True (...,) where pixels (..., 2) fall inside the image (pixel centres -0.5 .. size-0.5)."""
        px = check_shape(pixels, "(..., 2)", "pixels")
        w, h = self.size
        with np.errstate(invalid="ignore"):
            return ((px[..., 0] >= -0.5) & (px[..., 0] <= w - 0.5)
                    & (px[..., 1] >= -0.5) & (px[..., 1] <= h - 0.5))


def polynomial_distortion(x, y, k1, k2, k3, p1, p2, jacobian=False):
    """OpenCV's 5-coefficient lens at normalised (x, y): distorted (x_d, y_d), the radial factor
    and, if `jacobian`, d(x_d, y_d)/d(x, y) = [[j00, j01], [j01, j11]] (symmetric; else zeros).

    The polynomial case of :meth:`Camera.project`, written with scalar operations only so that
    numba compiles it as it stands (capture.triangulation's kernels) and numpy evaluates it on
    arrays (calibration.bundle)."""
    xx = x * x
    yy = y * y
    xy = x * y
    r2 = xx + yy
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = rad * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = rad * y + 2.0 * p2 * xy + p1 * (r2 + 2.0 * yy)
    if not jacobian:
        return xd, yd, rad, 0.0, 0.0, 0.0
    drad = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)       # 2 d(radial)/d(r2)
    return (xd, yd, rad, rad + xx * drad + 2.0 * p1 * y + 6.0 * p2 * x,
            xy * drad + 2.0 * p1 * x + 2.0 * p2 * y, rad + yy * drad + 6.0 * p1 * y + 2.0 * p2 * x)
