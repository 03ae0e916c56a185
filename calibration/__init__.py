"""Camera model, calibration targets, intrinsic and multi-camera calibration, the lab frame."""
