"""Joint kinematics from marker positions: the maths of markerlab (numpy/scipy, no cv2, no I/O
beyond its own small formats in :mod:`kinematics.io`).

Conventions (units, array shapes, frame notation, rotation sequences) are in
``docs/conventions.md``.
"""

from kinematics import angles, cast, frames, io, joints, model, transforms
from kinematics.angles import (
    CONVENTIONS,
    SEQUENCES,
    angles_from_matrix,
    direction_cosines,
    rotation_matrix,
    simple_rotation,
)
from kinematics.cast import skeletal_from_segment, static_offset
from kinematics.frames import fit_pose, segment_frame, skeletal_frame
from kinematics.io import AnglesFileError, read_angles_csv, read_mot, write_angles_csv, write_mot
from kinematics.joints import joint_angles, joint_translations
from kinematics.model import (
    DEFAULT_MODEL,
    CalibratedModel,
    MissingMarkersError,
    Model,
    ModelError,
    load_model,
)
from kinematics.transforms import (
    NotRigidError,
    apply,
    check_transform,
    compose,
    from_rotation_translation,
    invert,
    relative,
)
from kinematics.validation import MarkerlabError, ShapeError, check_shape

__all__ = [
    "angles", "cast", "frames", "io", "joints", "model", "transforms",
    "CONVENTIONS", "SEQUENCES", "angles_from_matrix", "direction_cosines", "rotation_matrix",
    "simple_rotation", "skeletal_from_segment", "static_offset", "fit_pose", "segment_frame",
    "skeletal_frame", "AnglesFileError", "read_angles_csv", "read_mot", "write_angles_csv",
    "write_mot", "joint_angles", "joint_translations", "DEFAULT_MODEL", "CalibratedModel",
    "MissingMarkersError", "Model", "ModelError", "load_model", "NotRigidError", "apply",
    "check_transform", "compose", "from_rotation_translation", "invert", "relative",
    "MarkerlabError", "ShapeError", "check_shape",
]
