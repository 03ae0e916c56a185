"""What a calibration measured: errors, the views used and rejected, uncertainties, coverage.

:class:`CalibrationReport` is what every calibration returns (``calibrate_camera`` a
:class:`CameraCalibrationReport`, ``calibrate_rig`` a
:class:`calibration.rig_calibration.RigCalibrationReport`). A :class:`CameraCalibrationReport`
is a plain frozen dataclass (change it with ``dataclasses.replace``); its arrays are read-only. Fields that later stages add are
optional and come last. ``summary()`` is the text shown to users; ``save_coverage_map``
draws where in the image the board's corners were seen (matplotlib, no global state).

Conventions: pixels ``(x, y) = (column, row)``, origin at the centre of the top-left pixel;
angles in degrees only in the text of ``summary()`` and in fields named ``*_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinematics.files import atomic_write

__all__ = ["CalibrationReport", "CameraCalibrationReport", "coverage_grid"]

#: Coverage grid cells across the image's longer side.
COVERAGE_CELLS = 8


def _ro(a, dtype=np.float64) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


def coverage_grid(corners_px: np.ndarray, size: tuple[int, int],
                  cells: int = COVERAGE_CELLS) -> np.ndarray:
    """Count corners per cell of a grid laid over the image.

    Parameters
    ----------
    corners_px : ndarray of shape (N, 2)
        Corner positions, pixels; NaN rows are ignored.
    size : (int, int)
        Image (width, height).
    cells : int
        Cells across the longer side (square cells).

    Returns
    -------
    ndarray of shape (rows, cols), int
    """
    w, h = size
    step = max(w, h) / cells
    cols, rows = max(1, round(w / step)), max(1, round(h / step))
    p = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    ci = np.clip(((p[:, 0] + 0.5) / w * cols).astype(int), 0, cols - 1)
    ri = np.clip(((p[:, 1] + 0.5) / h * rows).astype(int), 0, rows - 1)
    grid = np.zeros((rows, cols), dtype=np.int64)
    np.add.at(grid, (ri, ci), 1)
    return grid


class CalibrationReport:
    """What a calibration measured: the base of :class:`CameraCalibrationReport` (one
    camera's intrinsics) and of ``RigCalibrationReport`` (a rig's bundle adjustment).
    ``summary()`` is the text shown to users."""

    __slots__ = ()

    def summary(self) -> str:
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class CameraCalibrationReport(CalibrationReport):
    """The outcome of an intrinsic calibration of one camera.

    Parameters
    ----------
    camera : str
        Camera name.
    model : str
        ``"pinhole"``, ``"rational"`` or ``"fisheye"``.
    image_size : (int, int)
        (width, height), pixels.
    rms_px : float
        Overall RMS reprojection error of the final fit over the views used, pixels.
    views_used : tuple of int
        Frame indices (position in the input stream) of the views in the final fit.
    per_view_rms_px : ndarray of shape (V,)
        RMS reprojection error of each used view, pixels, in the order of `views_used`.
    views_rejected : tuple of int
        Frame indices of views dropped as outliers (error above the threshold).
    rejected_rms_px : ndarray of shape (R,)
        Their RMS error in the fit that rejected them, pixels.
    rejection_threshold_px : float
        The outlier threshold applied, max(median + k * 1.4826 * MAD, 1.5 * median) of the
        view errors; NaN
        when rejection was off.
    n_frames : int
        Frames read.
    n_detected : int
        Frames in which the board was found with enough corners.
    matrix_std : ndarray of shape (4,)
        Standard deviations of (fx, fy, cx, cy), pixels (OpenCV ``calibrateCameraExtended``;
        NaN for the fisheye model, whose solver gives none).
    distortion_std : ndarray of shape (n,)
        Standard deviations of the distortion coefficients (NaN for fisheye).
    T_cam_board : ndarray of shape (V, 4, 4)
        Board pose in the camera frame for each used view (maps board metres to camera).
    tilt_deg : ndarray of shape (V,)
        Angle between the board's normal and the optical axis in each used view, degrees.
    corners_px : ndarray of shape (N, 2)
        Every corner of the used views, pixels (for the coverage map).
    coverage : ndarray of shape (rows, cols), int
        Corners per image cell (:func:`coverage_grid`).
    warnings : tuple of str
        Problems found: poor coverage, too little tilt, few views, rejected views.
    refine : str
        Corner refinement used (``"saddle"`` or ``"opencv"``...).
    views_degenerate : dict of str to tuple of int
        Frames of the views left out as degenerate, by reason (``"too few corners"``,
        ``"corners on one line"``, ``"no homography"``;
        :func:`calibration.intrinsics.degenerate_view`).
    """

    camera: str
    model: str
    image_size: tuple[int, int]
    rms_px: float
    views_used: tuple[int, ...]
    per_view_rms_px: np.ndarray
    views_rejected: tuple[int, ...] = ()
    rejected_rms_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rejection_threshold_px: float = float("nan")
    n_frames: int = 0
    n_detected: int = 0
    matrix_std: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    distortion_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_cam_board: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    tilt_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    corners_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    coverage: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.int64))
    warnings: tuple[str, ...] = ()
    refine: str = "saddle"
    views_degenerate: dict = field(default_factory=dict)

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "image_size", tuple(int(v) for v in self.image_size))
        set_(self, "views_used", tuple(int(v) for v in self.views_used))
        set_(self, "views_rejected", tuple(int(v) for v in self.views_rejected))
        set_(self, "warnings", tuple(self.warnings))
        for name in ("per_view_rms_px", "rejected_rms_px", "matrix_std", "distortion_std",
                     "T_cam_board", "tilt_deg", "corners_px"):
            set_(self, name, _ro(getattr(self, name)))
        set_(self, "coverage", _ro(self.coverage, np.int64))

    @property
    def coverage_fraction(self) -> float:
        """Fraction of image cells in which at least one corner was seen."""
        return float(np.mean(self.coverage > 0)) if self.coverage.size else 0.0

    @property
    def border_coverage_fraction(self) -> float:
        """Fraction of the outer ring of cells with a corner (where distortion is largest)."""
        c = self.coverage
        if c.size == 0:
            return 0.0
        ring = np.ones_like(c, dtype=bool)
        if c.shape[0] > 2 and c.shape[1] > 2:
            ring[1:-1, 1:-1] = False
        return float(np.mean(c[ring] > 0))

    def summary(self) -> str:
        """A few lines for people: the error, the views, uncertainties and warnings."""
        w, h = self.image_size
        lines = [
            f"camera {self.camera!r} ({self.model}, {w} x {h} px): RMS reprojection error "
            f"{self.rms_px:.3f} px over {len(self.views_used)} views "
            f"({self.n_detected} of {self.n_frames} frames showed the board; corners: {self.refine})",
        ]
        if len(self.per_view_rms_px):
            e = self.per_view_rms_px
            lines.append(f"  per-view RMS: median {np.median(e):.3f} px, max {np.max(e):.3f} px "
                         f"(view {self.views_used[int(np.argmax(e))]})")
        if self.views_rejected:
            lines.append(f"  rejected {len(self.views_rejected)} outlier view(s) above "
                         f"{self.rejection_threshold_px:.3f} px: "
                         + ", ".join(f"{v} ({e:.2f} px)" for v, e in zip(self.views_rejected,
                                                                          self.rejected_rms_px)))
        if np.all(np.isfinite(self.matrix_std)):
            fx, fy, cx, cy = self.matrix_std
            lines.append(f"  std: fx {fx:.2f}, fy {fy:.2f}, cx {cx:.2f}, cy {cy:.2f} px")
        if len(self.tilt_deg):
            lines.append(f"  board tilt: {np.min(self.tilt_deg):.0f} to {np.max(self.tilt_deg):.0f} deg; "
                         f"image coverage {100 * self.coverage_fraction:.0f}% "
                         f"(border {100 * self.border_coverage_fraction:.0f}%)")
        lines += [f"  warning: {m}" for m in self.warnings]
        return "\n".join(lines)

    def save_coverage_map(self, path, *, dpi: int = 100) -> Path:
        """Write a PNG showing where corners were seen (dots) over the coverage grid.

        Parameters
        ----------
        path : str or Path
            Output file (PNG). Written atomically.
        dpi : int
            Resolution of the figure.

        Returns
        -------
        Path
        """
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        path = Path(path)
        w, h = self.image_size
        fig = Figure(figsize=(8, 8 * h / w + 0.6), dpi=dpi)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        if self.coverage.size:
            ax.imshow(self.coverage > 0, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="Greens",
                      vmin=0, vmax=2, alpha=0.6, interpolation="nearest")
        if len(self.corners_px):
            ax.plot(self.corners_px[:, 0], self.corners_px[:, 1], ".", ms=2, color="tab:blue")
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_title(f"{self.camera}: corners of {len(self.views_used)} views, "
                     f"coverage {100 * self.coverage_fraction:.0f}%")
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
