"""Is a fitted quadrilateral the marker it should be? Its cells, read against the dictionary.

While a gripper's finger tags are tracked, each frame's corners can be re-fitted from the
previous frame's (``tag_corners``) without running the ArUco detector, which skips the
detector's candidate search and also its identification. This restores the identification: the
marker's cells are sampled through the homography of the fitted corners (a 3 x 3 grid in the
middle half of each cell, so blur across cell borders does not count) and must show exactly the
id's pattern, border included: every cell that should be white brighter than every cell that
should be black, by at least ``MIN_CONTRAST_GREY`` on average. Anything less sends the frame back
to the detector, so a doubtful frame costs time, never accuracy.

Corners are ArUco's: ``(4, 2)`` pixels, TL, TR, BR, BL of the marker's outer border, in the
marker's own orientation (as the detector returned them); pixel centres at integers (OpenCV).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["MarkerPattern", "MIN_CONTRAST_GREY", "all_match"]

# Mean white cell minus mean black cell, grey levels: far below any print a detector reads, so
# it refuses only what is not a marker (a blank or washed-out patch), not a dim one.
MIN_CONTRAST_GREY = 16.0


class MarkerPattern:
    """The cell pattern of one marker id (``dictionary``: a ``cv2.aruco.Dictionary``)."""

    def __init__(self, dictionary: cv2.aruco.Dictionary, marker_id: int, border_bits: int = 1):
        self.cells = int(dictionary.markerSize) + 2 * border_bits
        image = cv2.aruco.generateImageMarker(
            dictionary, int(marker_id), self.cells, None, border_bits
        )
        self.white = image.ravel() > 127  # (cells * cells,), row-major from the TL cell
        sub = np.array([0.25, 0.5, 0.75])
        # (cells*cells*9, 2) cell-unit points, grouped by cell in row-major order.
        cv_, cu_ = np.meshgrid(np.arange(self.cells), np.arange(self.cells), indexing="ij")
        su, sv = np.meshgrid(sub, sub, indexing="xy")
        pu = cu_.reshape(-1, 1) + su.reshape(1, -1)
        pv = cv_.reshape(-1, 1) + sv.reshape(1, -1)
        self._points = np.stack([pu.ravel(), pv.ravel()], axis=1).astype(np.float32)[None]
        n = float(self.cells)
        self._square = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32)

    def matches(self, gray: np.ndarray, corners: np.ndarray) -> bool:
        """Whether ``gray`` shows this marker, in this orientation, inside ``corners``."""
        return all_match(gray, [self], [corners])

    def cell_points(self, corners: np.ndarray) -> np.ndarray:
        """(cells*cells*9, 2) float32 image points sampling the cells inside ``corners``."""
        H = cv2.getPerspectiveTransform(self._square, np.asarray(corners, dtype=np.float32))
        return cv2.perspectiveTransform(self._points, H)[0]  # corners are already centre-based

    def shown(self, cell: np.ndarray) -> bool:
        """Whether the mean grey levels of the cells (row-major) show this marker's pattern."""
        white, black = cell[self.white], cell[~self.white]
        return bool(white.min() > black.max() and white.mean() - black.mean() >= MIN_CONTRAST_GREY)


def all_match(
    gray: np.ndarray, patterns: Sequence[MarkerPattern], corners: Sequence[np.ndarray]
) -> bool:
    """:meth:`MarkerPattern.matches` for several markers, their cells sampled in one remap."""
    xy = np.concatenate([p.cell_points(c) for p, c in zip(patterns, corners, strict=True)])
    values = cv2.remap(
        gray,
        xy[:, 0].reshape(-1, 9),
        xy[:, 1].reshape(-1, 9),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    cell = values.mean(axis=1, dtype=np.float64)
    start = 0
    for p in patterns:
        n = p.cells * p.cells
        if not p.shown(cell[start : start + n]):
            return False
        start += n
    return True
