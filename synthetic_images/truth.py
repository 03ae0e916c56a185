"""The ground truth of a synthetic session: the files under ``truth/``, written and read here.

Layout (:class:`TruthFolder`; lab metres, seconds, pixels as in docs/conventions.md)::

    truth/calibration.toml          the true rig (CameraRig format)
    truth/calibration/board.npz     the hand-held board: T_lab_board (n, 4, 4), corners (n, k, 3),
                                    time (n,), uv (n_cams, n, k, 2), visible (n_cams, n, k),
                                    cameras (n_cams,)
    truth/floor.npz                 the floor board: T_lab_board (4, 4), corners (k, 3),
                                    uv (n_cams, k, 2), visible (n_cams, k), cameras (n_cams,)
    truth/<trial>/markers.csv       frame,label,x,y,z: every marker point worn, every frame
    truth/<trial>/poses.npz         segment -> T_lab_skel (n, 4, 4) of the model
    truth/<trial>/angles.csv        the model's joint angles (kinematics.io angles CSV, degrees)
    truth/<trial>/projections.npz   labels (m,), cameras (n_cams,), time (n,), and per camera,
                                    frame and point: uv (n_cams, n, m, 2) (Camera.project; NaN
                                    behind the camera) and booleans in_image, facing,
                                    unoccluded, visible (n_cams, n, m)

Every write is atomic (:func:`kinematics.files.atomic_write`). The ``.npz`` files are
``numpy.savez_compressed`` archives, whose bytes depend only on the arrays (the same session
arguments give the same files).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinematics.files import atomic_write, atomic_write_text

__all__ = [
    "TruthFolder",
    "read_angles",
    "read_board",
    "read_floor",
    "read_markers",
    "read_poses",
    "read_projections",
    "read_rig",
    "write_angles",
    "write_board",
    "write_floor",
    "write_markers",
    "write_poses",
    "write_projections",
    "write_rig",
]

#: Names of the per-camera visibility arrays of projections.npz, in file order.
VISIBILITY = ("uv", "in_image", "facing", "unoccluded", "visible")


@dataclass(frozen=True)
class TruthFolder:
    """Where each truth file lives, under `root` (a session's ``truth/`` folder)."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def rig(self) -> Path:
        """``calibration.toml``: the true cameras."""
        return self.root / "calibration.toml"

    @property
    def board(self) -> Path:
        """``calibration/board.npz``: the hand-held calibration board."""
        return self.root / "calibration" / "board.npz"

    @property
    def floor(self) -> Path:
        """``floor.npz``: the floor board."""
        return self.root / "floor.npz"

    def trial(self, trial: str) -> Path:
        """The folder of a trial's truth."""
        return self.root / trial

    def markers(self, trial: str) -> Path:
        """``<trial>/markers.csv``."""
        return self.trial(trial) / "markers.csv"

    def poses(self, trial: str) -> Path:
        """``<trial>/poses.npz``."""
        return self.trial(trial) / "poses.npz"

    def angles(self, trial: str) -> Path:
        """``<trial>/angles.csv``."""
        return self.trial(trial) / "angles.csv"

    def projections(self, trial: str) -> Path:
        """``<trial>/projections.npz``."""
        return self.trial(trial) / "projections.npz"


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """``numpy.savez_compressed`` of `arrays` (in their order) to `path`, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda tmp: np.savez_compressed(tmp, **arrays))


def _load_npz(path) -> dict[str, np.ndarray]:
    with np.load(Path(path)) as z:
        return {k: z[k] for k in z.files}


# ----------------------------------------------------------------------------- cameras
def write_rig(path, cameras) -> Path:
    """The true cameras (sequence of :class:`calibration.camera.Camera`) as a calibration file."""
    from calibration.rig import CameraRig

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    CameraRig(list(cameras)).save(path)
    return path


def read_rig(path):
    """The true cameras, a :class:`calibration.rig.CameraRig`."""
    from calibration.rig import CameraRig

    return CameraRig.load(path)


# ----------------------------------------------------------------------------- markers
def write_markers(path, labels: Sequence[str], positions: np.ndarray) -> Path:
    """Marker paths as the long table ``frame,label,x,y,z`` (``repr`` of each float: exact).

    Parameters
    ----------
    path : str or Path
    labels : sequence of str
        One per point, in column order.
    positions : array_like of shape (n_frames, n_labels, 3)
        Lab metres; NaN = absent.
    """
    positions = np.asarray(positions, dtype=float)
    n, m = positions.shape[:2]
    frames = np.repeat(np.arange(n), m)
    labs = np.tile(np.asarray(labels, dtype=object), n)
    xyz = positions.reshape(-1, 3)
    body = "\n".join(f"{f},{lab},{x!r},{y!r},{z!r}" for f, lab, (x, y, z)
                     in zip(frames.tolist(), labs, xyz.tolist()))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, "frame,label,x,y,z\n" + body + "\n")


def read_markers(path) -> tuple[list[str], np.ndarray]:
    """Read a ``markers.csv`` written by :func:`write_markers`.

    Returns
    -------
    labels : list of str
        In order of first appearance.
    positions : ndarray of shape (n_frames, n_labels, 3)
        Lab metres; NaN where the table has no row for a label and frame.
    """
    raw = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    frames = np.atleast_1d(np.asarray(raw["frame"], dtype=int))
    labels_all = np.atleast_1d(np.asarray(raw["label"]).astype(str))
    labels = list(dict.fromkeys(labels_all.tolist()))
    index = {lab: k for k, lab in enumerate(labels)}
    pos = np.full((frames.max() + 1, len(labels), 3), np.nan)
    cols = np.array([index[lab] for lab in labels_all])
    pos[frames, cols] = np.stack([np.atleast_1d(raw[c]) for c in ("x", "y", "z")], axis=1)
    return labels, pos


# ----------------------------------------------------------------------------- model truth
def write_poses(path, poses: Mapping[str, np.ndarray]) -> Path:
    """Segment poses: mapping segment -> ``T_lab_skel`` (n_frames, 4, 4), in model order."""
    return _save_npz(path, {k: np.asarray(v) for k, v in poses.items()})


def read_poses(path) -> dict[str, np.ndarray]:
    """Segment -> ``T_lab_skel`` (n_frames, 4, 4), in file order (NaN = no frame)."""
    return _load_npz(path)


def write_angles(path, times, table: Mapping[str, np.ndarray]) -> Path:
    """Joint angles: `times` (n_frames,) seconds and columns ``<joint>_<angle>`` in degrees."""
    from kinematics.io import write_angles_csv

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_angles_csv(path, times, table)


def read_angles(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(times (n_frames,), {column: degrees (n_frames,)})`` of an ``angles.csv``."""
    from kinematics.io import read_angles_csv

    return read_angles_csv(path)


# ----------------------------------------------------------------------------- images
def write_projections(path, *, labels: Sequence[str], cameras: Sequence[str], time,
                      visibility: Mapping[str, np.ndarray]) -> Path:
    """Where each marker point appears in each camera, and whether it is seen.

    Parameters
    ----------
    path : str or Path
    labels : sequence of str
        The m points, as in ``markers.csv``.
    cameras : sequence of str
        Camera names.
    time : array_like of shape (n_frames,)
        Seconds.
    visibility : mapping
        The arrays of :data:`VISIBILITY`, each stacked over cameras: ``uv`` (n_cams,
        n_frames, m, 2) pixels, and booleans (n_cams, n_frames, m).
    """
    arrays = {"labels": np.array(labels), "cameras": np.array(cameras), "time": time}
    arrays.update({k: visibility[k] for k in VISIBILITY})
    return _save_npz(path, arrays)


def read_projections(path) -> dict[str, np.ndarray]:
    """The arrays of a ``projections.npz``: labels, cameras, time and :data:`VISIBILITY`."""
    return _load_npz(path)


def write_board(path, *, T_lab_board, corners, time, uv, visible, cameras: Sequence[str]) -> Path:
    """The hand-held calibration board over its frames (shapes in the module docstring)."""
    return _save_npz(path, {"T_lab_board": T_lab_board, "corners": corners, "time": time, "uv": uv,
                            "visible": visible, "cameras": np.array(cameras)})


def read_board(path) -> dict[str, np.ndarray]:
    """The arrays of ``calibration/board.npz``."""
    return _load_npz(path)


def write_floor(path, *, T_lab_board, corners, uv, visible, cameras: Sequence[str]) -> Path:
    """The floor board (shapes in the module docstring)."""
    return _save_npz(path, {"T_lab_board": T_lab_board, "corners": corners, "uv": uv,
                            "visible": visible, "cameras": np.array(cameras)})


def read_floor(path) -> dict[str, np.ndarray]:
    """The arrays of ``floor.npz``."""
    return _load_npz(path)
