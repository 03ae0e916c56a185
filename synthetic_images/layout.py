"""The fixed layout of a rendered session: the capture volume, the printed boards and where
the floor board lies (its centre is the volume's centre on the floor). Lab metres, Z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinematics.validation import MarkerlabError
from synthetic_images.textures import Texture, charuco_texture

__all__ = ["BoardSpec", "CALIBRATION_BOARD", "FLOOR_BOARD", "SceneError", "VOLUME_SIZE", "volume_centre"]

#: The capture volume: centre (lab metres) and size (X, Y, Z) — the floor board lies at its centre.
VOLUME_SIZE = (3.0, 3.0, 2.0)


class SceneError(MarkerlabError):
    """A scene parameter is invalid."""


@dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board (OpenCV layout), as session.toml describes it."""

    squares: tuple = (8, 6)
    square_length: float = 0.075
    marker_length: float = 0.056
    dictionary: str = "DICT_5X5_100"
    inverted: bool = False
    legacy: bool = False

    def texture(self) -> Texture:
        return charuco_texture(self.squares, self.square_length, self.marker_length, self.dictionary,
                               legacy=self.legacy, inverted=self.inverted)

    def corners_local(self) -> np.ndarray:
        """Inner chessboard corners (n, 3) in the board frame, OpenCV's id order."""
        import cv2

        b = cv2.aruco.CharucoBoard(tuple(self.squares), self.square_length, self.marker_length,
                                   cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)))
        b.setLegacyPattern(self.legacy)
        return np.array(b.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def size(self) -> tuple[float, float]:
        return self.squares[0] * self.square_length, self.squares[1] * self.square_length

    def as_dict(self) -> dict:
        return {"squares": list(self.squares), "square_length": self.square_length,
                "marker_length": self.marker_length, "dictionary": self.dictionary,
                "inverted": self.inverted, "legacy": self.legacy}


CALIBRATION_BOARD = BoardSpec()
FLOOR_BOARD = BoardSpec(squares=(10, 7), square_length=0.12, marker_length=0.09,
                        dictionary="DICT_5X5_100")


def volume_centre(floor_board: BoardSpec = FLOOR_BOARD) -> np.ndarray:
    """Centre of the capture volume on the floor: the centre of the floor board."""
    w, h = floor_board.size
    return np.array([w / 2, -h / 2, 0.0])
