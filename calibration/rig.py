"""An ordered set of calibrated cameras, and its calibration files.

Two file formats are read and written:

- **anipose / Pose2Sim** ``calibration.toml`` (the default): one table per camera with the keys
  ``name``, ``size``, ``matrix``, ``distortions`` (aniposelib's spelling; ``distortion`` is
  accepted on reading), ``rotation`` (Rodrigues vector), ``translation`` and ``fisheye``
  (written by Pose2Sim, whose sizes are floats such as ``[1920.0, 1080.0]``; both optional on
  reading), plus a ``[metadata]`` table. A camera whose noise was measured also has
  ``pixel_noise`` (pixels, :attr:`Camera.pixel_noise`), and a camera posed in a floor board's
  lab frame ``lab_frame_covariance`` (6 x 6, :attr:`Camera.lab_frame_covariance`): keys
  aniposelib and Pose2Sim ignore. We write ``units = "m"`` in the metadata and read ``"m"``, ``"cm"``
  or ``"mm"``. aniposelib sorts the tables by name when it loads a file, so we name them
  ``cam_00``, ``cam_01``, ... (zero-padded) to keep the cameras in order for it; our loader
  keeps the order of the file whatever the names.
- **caliscope** ``camera_array.toml``: tables ``[cameras.<id>]`` with ``cam_id``, ``size``,
  ``matrix``, ``distortions``, ``rotation``, ``translation`` and more; ``x_cam = R x_world +
  t`` in metres, as ours. Cameras named ``cam_<id>``. caliscope 0.11 writes ``rotation`` as a
  Rodrigues vector, older versions as a 3x3 matrix; both are read (we write the matrix, which
  every version reads).

Also read, as Pose2Sim reads them: anipose-style files with other top-level content. The
tables ``[capture_volume]``, ``[charuco]`` and ``[checkerboard]`` (board and volume settings,
not cameras) and top-level values that are not tables (``CreationDate = ...``) are skipped
with a note on the ``markerlab`` logger; camera tables may carry caliscope's own keys
(``cam_id`` instead of ``name``, ``error``, ``exposure``, ``grid_count``, ``ignore``,
``verified_resolutions``, ``rotation_count``) and a 3x3 ``rotation``. That is older
caliscope's project file ``config.toml``: ``[cam_<id>]`` tables beside ``[charuco]``,
``[capture_volume]`` and ``CreationDate``. A camera marked ``ignore = true`` is left out, with
a warning.

Conventions: ``x_cam = R @ x_lab + t`` (OpenCV), metres; see :mod:`calibration.camera`.
Writes are atomic (a temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from calibration.camera import Camera
from kinematics.files import atomic_write_text
from kinematics.schema import read_toml
from kinematics.validation import MarkerlabError, check_shape

__all__ = ["CameraRig", "RigError", "RigFileError"]

_ANIPOSE_KEYS = ("name", "size", "matrix", "distortions", "rotation", "translation")
_ANIPOSE_OPTIONAL = ("fisheye", "pixel_noise", "lab_frame_covariance")
# caliscope's own keys in a camera table (old config.toml [cam_<id>], camera_array.toml)
_CALISCOPE_EXTRA = ("cam_id", "rotation_count", "error", "exposure", "grid_count", "ignore",
                    "verified_resolutions")
# top-level tables that hold no camera (Pose2Sim's reader skips the same names)
_NOT_CAMERAS = ("capture_volume", "charuco", "checkerboard")
_ANIPOSE_ALIASES = {"distortion": "distortions"}
_CALISCOPE_KEYS = ("size", "matrix", "distortions", "rotation", "translation")
_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_FORMATS = ("anipose", "caliscope")


class RigError(MarkerlabError):
    """A camera rig is inconsistent (duplicate or unknown camera names, no cameras)."""


class RigFileError(MarkerlabError):
    """A calibration file cannot be read: missing or unknown keys, bad values."""


@dataclass(frozen=True, eq=False)
class CameraRig:
    """An ordered, immutable set of cameras with unique names.

    Parameters
    ----------
    cameras : iterable of Camera
        In the order of the observation arrays' first axis ``(n_cams, ..., 2)``.

    Examples
    --------
    >>> rig = CameraRig.load("calibration.toml")        # doctest: +SKIP
    >>> rig.names, len(rig), rig["cam_00"].center         # doctest: +SKIP
    """

    cameras: tuple[Camera, ...]

    def __post_init__(self):
        cameras = tuple(self.cameras)
        if not cameras:
            raise RigError("Expected at least one camera in the rig, got none.")
        for i, camera in enumerate(cameras):
            if not isinstance(camera, Camera):
                raise RigError(f"Expected Camera objects in the rig, got {type(camera).__name__} "
                               f"at position {i}.")
        names = [c.name for c in cameras]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise RigError(f"Expected unique camera names, got {dup} more than once in {names}. "
                           "Rename the cameras (e.g. cam_00, cam_01, ...).")
        object.__setattr__(self, "cameras", cameras)

    # ------------------------------------------------------------------ container
    @property
    def names(self) -> tuple[str, ...]:
        """Camera names, in order."""
        return tuple(c.name for c in self.cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def __contains__(self, name) -> bool:
        return name in self.names

    def __getitem__(self, key) -> Camera:
        """The camera called `key` (str), or at position `key` (int)."""
        if isinstance(key, int | np.integer):
            return self.cameras[key]
        for camera in self.cameras:
            if camera.name == key:
                return camera
        raise KeyError(f"No camera named {key!r} in the rig; its cameras are {list(self.names)}.")

    def index(self, name: str) -> int:
        """Position of the camera called `name` (its row in observation arrays)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"No camera named {name!r} in the rig; its cameras are "
                           f"{list(self.names)}.") from None

    def __eq__(self, other):
        if not isinstance(other, CameraRig):
            return NotImplemented
        return self.cameras == other.cameras

    __hash__ = None

    def __repr__(self):
        return f"CameraRig({len(self)} cameras: {', '.join(self.names)})"

    def subset(self, names) -> CameraRig:
        """A rig of the named cameras, in the order given."""
        return CameraRig([self[n] for n in names])

    def project(self, p_lab, *, return_jacobian: bool = False):
        """Project lab points (..., 3), metres, into every camera.

        Returns
        -------
        pixels : ndarray of shape (n_cams, ..., 2)
            Distorted pixels; NaN for NaN points and points behind a camera.
        jacobian : ndarray of shape (n_cams, ..., 2, 3), only if `return_jacobian`
            ``d(pixel)/d(p_lab)``, pixels per metre.
        """
        p = check_shape(p_lab, "(..., 3)", "p_lab")
        if not return_jacobian:
            return np.stack([c.project(p) for c in self.cameras])
        out = [c.project(p, return_jacobian=True) for c in self.cameras]
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])

    # ------------------------------------------------------------------ files
    @classmethod
    def load(cls, path, *, format: str | None = None) -> CameraRig:
        """Read a calibration file: anipose/Pose2Sim ``calibration.toml``, caliscope's
        ``camera_array.toml`` (any version) or older caliscope's ``config.toml``.

        Parameters
        ----------
        path : str or Path
        format : {"anipose", "caliscope"}, optional
            Detected from the contents when omitted (caliscope files have a ``[cameras]``
            table).

        Returns
        -------
        CameraRig
            Cameras in the order of the file's tables.

        Raises
        ------
        RigFileError
            Unreadable file (absent, binary, not UTF-8, not TOML), missing or unknown keys,
            wrong shapes, non-finite values, duplicate names; the message names the key, the
            table and the file.

        Notes
        -----
        What is skipped (tables and values that are not cameras) is said on the ``markerlab``
        logger, at INFO level; see the module notes.
        """
        path = Path(path)
        doc = read_toml(path, what="calibration file", error=RigFileError,
                        fix="check the path (a calibration.toml written by markerlab, anipose or "
                            "Pose2Sim, or caliscope's camera_array.toml or config.toml).")
        if format is None:
            format = "caliscope" if _looks_like_caliscope(doc) else "anipose"
        if format not in _FORMATS:
            raise RigFileError(f"Expected `format` to be one of {_FORMATS}, got {format!r}.")
        cameras = _read_caliscope(doc, path) if format == "caliscope" else _read_anipose(doc, path)
        try:
            return cls(cameras)
        except RigError as exc:
            raise RigFileError(f"In {path}: {exc}") from None

    @classmethod
    def from_caliscope(cls, path) -> CameraRig:
        """Read caliscope's ``camera_array.toml`` (same as ``load(path, format="caliscope")``)."""
        return cls.load(path, format="caliscope")

    def save(self, path, *, format: str = "anipose", metadata: dict | None = None) -> Path:
        """Write the rig atomically.

        Parameters
        ----------
        path : str or Path
            Destination; its folder must exist.
        format : {"anipose", "caliscope"}
            ``"anipose"`` writes ``calibration.toml`` readable by aniposelib and Pose2Sim
            (tables ``cam_00``, ``cam_01``, ... in rig order, ``[metadata] units = "m"``);
            ``"caliscope"`` writes ``camera_array.toml``.
        metadata : dict, optional
            Extra ``[metadata]`` entries for the anipose format (e.g. ``error`` in px).

        Returns
        -------
        Path
        """
        path = Path(path)
        if format == "anipose":
            doc = self._anipose_dict(metadata or {})
        elif format == "caliscope":
            doc = self._caliscope_dict()
        else:
            raise RigFileError(f"Expected `format` to be one of {_FORMATS}, got {format!r}.")
        atomic_write_text(path, tomli_w.dumps(doc))
        return path

    def _anipose_dict(self, metadata: dict) -> dict:
        width = max(2, len(str(len(self) - 1)))
        doc = {}
        for i, c in enumerate(self.cameras):
            doc[f"cam_{i:0{width}d}"] = {
                "name": c.name,
                "size": list(c.size),
                "matrix": c.matrix.tolist(),
                "distortions": c.distortion.tolist(),
                "rotation": c.rotation.tolist(),
                "translation": c.translation.tolist(),
                "fisheye": c.model == "fisheye",
            }
            if c.pixel_noise is not None:
                doc[f"cam_{i:0{width}d}"]["pixel_noise"] = c.pixel_noise
            if c.lab_frame_covariance is not None:
                doc[f"cam_{i:0{width}d}"]["lab_frame_covariance"] = c.lab_frame_covariance.tolist()
        meta = {"adjusted": False, "error": 0.0}
        meta.update(metadata)
        meta["units"] = "m"
        doc["metadata"] = meta
        return doc

    def _caliscope_dict(self) -> dict:
        ids = []
        for c in self.cameras:
            tail = c.name.rsplit("_", 1)[-1]
            ids.append(int(tail) if tail.isdigit() else None)
        if None in ids or len(set(ids)) != len(ids):
            ids = list(range(len(self)))
        cams = {}
        for cam_id, c in zip(ids, self.cameras):
            if c.model != "pinhole" or c.distortion.size not in (0, 5):
                raise RigFileError(
                    f"caliscope stores the 5-coefficient pinhole model; camera {c.name!r} is "
                    f"{c.model} with {c.distortion.size} coefficients. Save it as anipose instead.")
            dist = c.distortion.tolist() if c.distortion.size else [0.0] * 5
            cams[str(cam_id)] = {
                "cam_id": cam_id, "rotation_count": 0, "ignore": False,
                "size": list(c.size), "matrix": c.matrix.tolist(), "distortions": dist,
                "translation": c.translation.tolist(), "rotation": c.rotation_matrix.tolist(),
            }
        return {"cameras": cams}


def _looks_like_caliscope(doc: dict) -> bool:
    cams = doc.get("cameras")
    return isinstance(cams, dict) and all(isinstance(v, dict) and "name" not in v
                                          for v in cams.values())


def _read_anipose(doc: dict, path: Path) -> list[Camera]:
    metadata = doc.get("metadata", {})
    if not isinstance(metadata, dict):
        raise RigFileError(f"Expected [metadata] in {path} to be a table, got {metadata!r}.")
    units = metadata.get("units", "m")
    if units not in _UNITS:
        raise RigFileError(f"Expected [metadata] units in {path} to be one of {list(_UNITS)}, "
                           f"got {units!r}.")
    scale = _UNITS[units]
    cameras = []
    skipped = []
    for section, table in doc.items():
        if section == "metadata":
            continue
        if not isinstance(table, dict):
            skipped.append(section)
            continue
        if section in _NOT_CAMERAS:
            skipped.append(f"[{section}]")
            continue
        where = f"table [{section}] of {path}"
        if table.get("ignore", False) is True:
            warnings.warn(f"Camera [{section}] is marked ignore = true in {path}; it is left out "
                          "of the rig.", stacklevel=3)
            continue
        if "name" not in table and "cam_id" in table:  # caliscope names its cameras cam_<id>
            table = {"name": f"cam_{table['cam_id']}", **table}
        for alias, key in _ANIPOSE_ALIASES.items():
            if alias in table:
                if key in table:
                    raise RigFileError(f"Both {alias!r} and {key!r} in {where}; keep one.")
                table = {(key if k == alias else k): v for k, v in table.items()}
        unknown = [k for k in table if k not in _ANIPOSE_KEYS + _ANIPOSE_OPTIONAL + _CALISCOPE_EXTRA]
        if unknown:
            raise RigFileError(f"Unknown key {unknown[0]!r} in {where}; the keys are "
                               f"{list(_ANIPOSE_KEYS + _ANIPOSE_OPTIONAL)} (and caliscope's "
                               f"{list(_CALISCOPE_EXTRA)}). Remove it or fix its spelling.")
        missing = [k for k in _ANIPOSE_KEYS if k not in table]
        if missing:
            raise RigFileError(f"Missing key {missing[0]!r} in {where}; every camera needs "
                               f"{list(_ANIPOSE_KEYS)}.")
        fisheye = table.get("fisheye", False)
        if not isinstance(fisheye, bool):
            raise RigFileError(f"Expected `fisheye` in {where} to be true or false, got {fisheye!r}.")
        translation = _array(table["translation"], "translation", where) * scale
        lab = table.get("lab_frame_covariance")
        if lab is not None:       # (rotation, translation): the translation rows in the file's unit
            lab = _array(lab, "lab_frame_covariance", where)
            if lab.shape == (6, 6):
                unit = np.r_[np.ones(3), np.full(3, scale)]
                lab = lab * np.outer(unit, unit)
        cameras.append(_camera(where, str(table["name"]), table["size"], table["matrix"],
                               table["distortions"], _rotation_vector(table["rotation"], where),
                               translation, "fisheye" if fisheye else "pinhole", table.get("pixel_noise"),
                               lab))
    if skipped:
        logging.getLogger("markerlab").info(
            "calibration file %s: skipped %s (not cameras)", path, ", ".join(skipped))
    if not cameras:
        raise RigFileError(f"No camera tables in {path}; expected [cam_00], [cam_01], ... ")
    if scale == 1.0 and "units" not in metadata:
        far = max(float(np.max(np.abs(c.translation))) for c in cameras)
        if far > 100.0:
            warnings.warn(f"Camera translations in {path} reach {far:.0f} with no [metadata] units; "
                          "they are read as metres. If the calibration was made in millimetres "
                          "(anipose with a board in mm), add units = \"mm\" under [metadata].",
                          stacklevel=3)
    return cameras


def _read_caliscope(doc: dict, path: Path) -> list[Camera]:
    cams = doc.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise RigFileError(f"Expected [cameras.<id>] tables in caliscope file {path}, found none.")
    cameras = []
    for key, table in cams.items():
        where = f"table [cameras.{key}] of {path}"
        if not isinstance(table, dict):
            raise RigFileError(f"Expected {where} to be a table, got {table!r}.")
        if table.get("ignore", False):
            warnings.warn(f"Camera {key} is marked ignore = true in {path}; it is left out of the "
                          "rig.", stacklevel=3)
            continue
        missing = [k for k in _CALISCOPE_KEYS if k not in table]
        if missing:
            raise RigFileError(
                f"Missing key {missing[0]!r} in {where}; a calibrated caliscope camera has "
                f"{list(_CALISCOPE_KEYS)}. A camera without rotation/translation has only "
                "intrinsics: run caliscope's extrinsic calibration first.")
        rvec = _rotation_vector(table["rotation"], where)
        cam_id = table.get("cam_id", key)
        model = "fisheye" if table.get("fisheye", False) else "pinhole"
        cameras.append(_camera(where, f"cam_{cam_id}", table["size"], table["matrix"],
                               table["distortions"], rvec, table["translation"], model))
    return cameras


def _rotation_vector(value, where: str):
    """A camera's rotation as given (Rodrigues vector (3,), or (3, 1) as cv2 returns it), or
    the Rodrigues vector of a 3x3 rotation matrix (caliscope before 0.11)."""
    R = _array(value, "rotation", where)
    if R.shape in ((3, 1), (1, 3)):
        return R.ravel()
    if R.shape != (3, 3):
        return value  # the camera's own check says what shape was expected
    if not (np.all(np.isfinite(R)) and np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            and np.linalg.det(R) > 0):
        raise RigFileError(f"Expected `rotation` in {where} to be a Rodrigues vector or a finite "
                           f"proper rotation matrix (R R^T = I, det R = +1), got {R.tolist()}.")
    return Rotation.from_matrix(R).as_rotvec()


def _array(value, key: str, where: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RigFileError(f"Expected `{key}` in {where} to be numbers, got {value!r}.") from None


def _camera(where, name, size, matrix, distortion, rotation, translation, model,
            pixel_noise=None, lab_frame_covariance=None) -> Camera:
    try:
        if isinstance(size, list):     # Pose2Sim writes [1920.0, 1080.0]
            size = tuple(int(s) if isinstance(s, float) and s.is_integer() else s for s in size)
        return Camera(name, size, _array(matrix, "matrix", where),
                      _array(distortion, "distortion", where), _array(rotation, "rotation", where),
                      _array(translation, "translation", where), model=model,
                      pixel_noise=pixel_noise, lab_frame_covariance=lab_frame_covariance)
    except RigFileError:
        raise
    except MarkerlabError as exc:
        raise RigFileError(f"In {where}: {exc}") from None


