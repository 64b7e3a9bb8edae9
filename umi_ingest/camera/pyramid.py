"""Power-of-two downscaling: 2x2 box averages, repeated.

Why not one ``cv2.resize(..., INTER_AREA)`` by 4: OpenCV has a fast path only for a factor of 2
(0.06 ms against 0.6-0.8 ms for 4x at 1440x1080), and two 2x steps give the same 4x4 box average
(within one grey level of rounding). Pixel ``u`` of an image halved ``k`` times covers
full-resolution pixels ``2**k * u .. 2**k * u + 2**k - 1`` (the caller crops to a multiple of
``2**k`` first, so no pixel is averaged with a missing neighbour).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["halve", "halvings_to"]


def halve(image: np.ndarray, times: int) -> np.ndarray:
    """``image`` 2x2-box-averaged ``times`` times (odd edge rows and columns are dropped)."""
    for _ in range(times):
        h, w = image.shape[:2]
        image = cv2.resize(image[: h - h % 2, : w - w % 2], (w // 2, h // 2), cv2.INTER_AREA)
    return image


def halvings_to(width_px: int, min_width_px: int) -> int:
    """How many halvings keep an image ``width_px`` wide at least ``min_width_px`` wide."""
    if width_px < 2 * min_width_px:
        return 0
    return int(math.floor(math.log2(width_px / min_width_px)))
