"""Figures of a calibrated camera rig, written as PNG files.

:func:`plot_camera_layout` draws the cameras (centres, optical axes, viewing pyramids), the
capture volume and, optionally, the markers tracked in it, seen from above and from the side.
The figure is drawn on its own :class:`matplotlib.figure.Figure` (never ``pyplot``, so
nothing leaks between calls or threads and no display is needed) and written atomically
(:func:`kinematics.files.atomic_write`).

Conventions (docs/conventions.md): lab metres, Z up; cameras follow OpenCV
(``x_cam = R @ x_lab + t``, z forward).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration.rig import CameraRig
from kinematics.files import atomic_write
from kinematics.validation import MarkerlabError

__all__ = ["PlotError", "plot_camera_layout"]

#: Resolution of the written figure, dots per inch.
DPI = 90
#: Most marker positions drawn; a larger cloud is thinned evenly.
MAX_POINTS = 20000


class PlotError(MarkerlabError):
    """What a figure is asked to draw has another shape than it takes."""


def plot_camera_layout(rig: CameraRig, path, *, volume=None, points=None,
                       frustum_depth: float = 0.6, title: str = "", dpi: int = DPI) -> Path:
    """The cameras and the capture volume in the lab frame: top view (X-Y) and side view (X-Z).

    Parameters
    ----------
    rig : CameraRig
        Calibrated cameras in the lab frame.
    path : str or Path
        PNG file to write (atomically; missing folders are made).
    volume : array_like of shape (2, 3) or (2, 2), optional
        Opposite corners ``[[x0, y0(, z0)], [x1, y1(, z1)]]`` of the capture volume, lab
        metres, drawn as a dashed box (in the top view only when Z is not given).
    points : array_like of shape (..., 3), optional
        Marker positions, lab metres, drawn as a faint cloud; NaN rows are left out, and a
        cloud of more than :data:`MAX_POINTS` points is thinned evenly.
    frustum_depth : float
        Depth (metres, along each camera's optical axis) at which its viewing pyramid (the
        rays through the image corners) is cut; the optical axis is drawn to the same depth.
    title : str
        Title over both views.
    dpi : int
        Resolution of the PNG, dots per inch.

    Returns
    -------
    Path

    Raises
    ------
    PlotError
        `volume` or `points` of another shape.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    box = None if volume is None else np.asarray(volume, dtype=float)
    if box is not None and box.shape not in ((2, 3), (2, 2)):
        raise PlotError(f"Expected `volume` of shape (2, 3) or (2, 2) (two opposite corners, lab "
                       f"metres), got {box.shape}.")
    cloud = None if points is None else _thinned(points)
    fig = Figure(figsize=(10.0, 4.6), dpi=dpi, layout="constrained")
    views = ((0, 1, "X (m)", "Y (m)", "top view"), (0, 2, "X (m)", "Z (m)", "side view"))
    for ax, (i, j, xlabel, ylabel, name) in zip(fig.subplots(1, 2), views):
        if cloud is not None and len(cloud):
            ax.scatter(cloud[:, i], cloud[:, j], s=1, color="0.6", alpha=0.3, lw=0)
        if box is not None and j < box.shape[1]:
            lo, hi = box.min(axis=0), box.max(axis=0)
            ax.add_patch(Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False,
                                   ls="--", lw=1.0, color="k"))
        for k, cam in enumerate(rig):
            _draw_camera(ax, cam, i, j, f"C{k % 10}", frustum_depth)
        ax.plot([0, 0.3], [0, 0], color="r", lw=2)
        ax.plot([0, 0], [0, 0.3], color="g" if j == 1 else "b", lw=2)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi))


def _thinned(points) -> np.ndarray:
    """Finite rows (N, 3) of `points` (..., 3), at most :data:`MAX_POINTS`, evenly spaced."""
    cloud = np.asarray(points, dtype=float)
    if cloud.ndim < 1 or cloud.shape[-1] != 3:
        raise PlotError(f"Expected `points` of shape (..., 3) (lab metres), got {cloud.shape}.")
    cloud = cloud.reshape(-1, 3)
    cloud = cloud[np.isfinite(cloud).all(axis=1)]
    if len(cloud) > MAX_POINTS:
        cloud = cloud[:: len(cloud) // MAX_POINTS + 1]
    return cloud


def _draw_camera(ax, cam, i: int, j: int, colour, depth: float) -> None:
    """One camera in the view of lab axes (i, j): centre, name, viewing pyramid and optical
    axis cut at `depth` metres."""
    c = cam.center
    w, h = cam.size
    corners_px = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1],
                           [(w - 1) / 2, (h - 1) / 2]], dtype=float)
    rays = cam.undistort(corners_px)                                   # normalised (5, 2)
    rays_cam = np.concatenate([rays, np.ones((5, 1))], axis=1) * depth
    far = (rays_cam - cam.translation) @ cam.rotation_matrix         # lab: R^T (x_cam - t)
    for p in far[:4]:
        ax.plot([c[i], p[i]], [c[j], p[j]], color=colour, lw=0.6, alpha=0.7)
    ring = np.vstack([far[:4], far[:1]])
    ax.plot(ring[:, i], ring[:, j], color=colour, lw=0.6, alpha=0.7)
    ax.plot([c[i], far[4, i]], [c[j], far[4, j]], color=colour, lw=1.4)
    ax.plot(c[i], c[j], "o", color=colour, ms=5)
    ax.annotate(cam.name, (c[i], c[j]), fontsize=7, xytext=(3, 3), textcoords="offset points")
