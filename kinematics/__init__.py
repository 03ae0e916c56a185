"""Joint kinematics from marker positions: the maths of markerlab (numpy/scipy, no cv2, no I/O).

Conventions (units, array shapes, frame notation, rotation sequences) are in
``docs/conventions.md``.
"""

from kinematics.validation import MarkerlabError, ShapeError, check_shape

__all__ = ["MarkerlabError", "ShapeError", "check_shape"]
