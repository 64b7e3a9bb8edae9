"""The printed ChArUco board of the extrinsics calibration: what the rig prints and the calibrator
expects, in one place.

Board frame (OpenCV's ``cv2.aruco.CharucoBoard``): origin at the outer corner of the first square
(top-left of ``generateImage``), x along the rows of squares (image right), y down the columns
(image down), z into the board; metres. Chessboard corner ``i`` (the ChArUco id) is at
``cv_board().getChessboardCorners()[i]``. The dictionary must differ from the finger tags'
(DICT_4X4_50), so that a finger tag can never be read as a board marker or the reverse.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

__all__ = ["CharucoSpec", "DEFAULT_BOARD"]


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_m``, markers of
    ``marker_m`` from the predefined dictionary ``dictionary`` (a ``cv2.aruco`` constant name).

    The default prints on A4 landscape (280 x 200 mm); its 30 mm markers of 7 x 7 cells stay about
    3 px per cell at 35 cm from a 480 px wide, 90 degree camera, which ArUco still decodes.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.040
    marker_m: float = 0.030
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise ValueError("a ChArUco board needs at least 2 x 2 squares")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError("marker_m must be positive and smaller than square_m")
        if not isinstance(getattr(cv2.aruco, self.dictionary, None), int):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the squared area, metres."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def centre_board(self) -> np.ndarray:
        """(3,) the middle of the squared area in the board frame."""
        w, h = self.size_m
        return np.array([0.5 * w, 0.5 * h, 0.0])

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        return _cv_board(self)

    def corners_board(self) -> np.ndarray:
        """(N, 3) chessboard corners in the board frame, row i = ChArUco id i."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def image(self, px_per_square: int, margin_px: int = 0) -> np.ndarray:
        """(H, W) uint8 print of the board (0 black, 255 white), ``margin_px`` of white around."""
        w = self.squares_x * px_per_square + 2 * margin_px
        h = self.squares_y * px_per_square + 2 * margin_px
        image: np.ndarray = self.cv_board().generateImage(
            (w, h), marginSize=margin_px, borderBits=1
        )
        return image


@lru_cache(maxsize=8)
def _cv_board(spec: CharucoSpec) -> cv2.aruco.CharucoBoard:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    return cv2.aruco.CharucoBoard(
        (spec.squares_x, spec.squares_y), spec.square_m, spec.marker_m, dictionary
    )


DEFAULT_BOARD = CharucoSpec()
