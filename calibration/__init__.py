"""Camera model, calibration targets, intrinsic and multi-camera calibration, the lab frame.

Cameras follow OpenCV (``x_cam = R @ x_lab + t``, x right, y down, z forward); the lab frame
comes from a ChArUco board lying on the floor (``docs/conventions.md``).
"""

from calibration.boards import (
    BoardDetection,
    BoardDiagnosis,
    BoardError,
    CharucoBoard,
    Chessboard,
    diagnose_board,
)
from calibration.bundle import (
    BundleError,
    BundleResult,
    BundleSettings,
    WandObservations,
    bundle_adjust,
    triangulate_linear,
)
from calibration.camera import Camera, CameraError
from calibration.corners import refine_saddle
from calibration.images import ImageError, to_grey
from calibration.interpolation import resample_observations
from calibration.intrinsics import CalibrationError, calibrate_camera
from calibration.plots import PlotError, plot_camera_layout
from calibration.printing import board_image, save_board
from calibration.report import CalibrationReport, CameraCalibrationReport
from calibration.rig import CameraRig, RigError, RigFileError
from calibration.rig_calibration import (
    RigCalibrationError,
    RigCalibrationReport,
    calibrate_rig,
    lab_frame_from_detections,
    set_lab_frame,
    wand_lengths,
)
from calibration.synchronisation import SynchronisationError, TimeOffsets, estimate_time_offsets

__all__ = [
    "BoardDetection", "BoardDiagnosis", "BoardError", "CharucoBoard", "Chessboard",
    "diagnose_board", "BundleError", "WandObservations", "Camera", "CameraError",
    "refine_saddle", "CalibrationError", "calibrate_camera", "board_image", "save_board",
    "CalibrationReport", "CameraCalibrationReport", "CameraRig", "RigError", "RigFileError",
    "RigCalibrationError", "RigCalibrationReport", "calibrate_rig", "PlotError",
    "plot_camera_layout", "set_lab_frame",
    "BundleResult", "bundle_adjust", "triangulate_linear", "lab_frame_from_detections", "wand_lengths",
    "BundleSettings", "ImageError", "to_grey",
    "SynchronisationError", "TimeOffsets", "estimate_time_offsets", "resample_observations",
]
