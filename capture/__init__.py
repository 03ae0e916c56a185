"""Frame sources, marker detection, triangulation, marker trajectories and the session pipeline.

The public names below load on first use, so that ``markerlab --help`` stays quick.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "capture.sources": ["VideoSource", "ImageFolderSource", "MultiCameraSource", "open_source",
                        "FrameSourceError"],
    "capture.detection": ["detect_aruco", "ArucoDetections", "TagDetector", "labelled_points",
                          "points_from_detections", "tag_point_labels", "tag_centres",
                          "get_dictionary"],
    "capture.edges": ["refine_tag_corners", "EdgeRefineSettings"],
    "capture.colour": ["detect_colour_markers", "learn_colour_range", "ColourRange", "ColourMarkers",
                       "DEFAULT_COLOURS"],
    "capture.trial_detection": ["detect_trial", "TrialDetections", "TrackingSettings",
                             "TrialDetectionSettings"],
    "capture.triangulation": ["triangulate", "Triangulation"],
    "capture.trajectories": ["MarkerTrajectories", "PointQuantity", "C3DExtras",
                             "TrajectoryFileError", "UnknownLabelError"],
    "capture.gapfill": ["fill_gaps", "rigid_body_fill"],
    "capture.filtering": ["lowpass"],
    "capture.synchronisation": ["estimate_offsets_from_markers", "resample_observations",
                                "TimeOffsets", "SynchronisationError"],
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'capture' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
