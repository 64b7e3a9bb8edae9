"""Cheap per-frame image statistics for QC, measured on the small grayscale frames ingest decodes.

- ``sharpness``: variance of the Laplacian (a standard focus / motion-blur measure; lower = blurrier).
- ``brightness``: mean grey level (0..255), for over- and under-exposure.
- ``change``: mean absolute grey-level difference to the previous frame, on the copy
  :func:`schemas.qc.qc_image` makes (the unit curate's frozen-frame detector uses too); a frozen
  camera repeats its last image, so its frames change by (almost) nothing while a live sensor
  always adds noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from schemas.qc import frame_change, qc_image


@dataclass
class ImageStats:
    sharpness: list[float] = field(default_factory=list)
    brightness: list[float] = field(default_factory=list)
    change: list[float] = field(default_factory=list)
    _prev: np.ndarray | None = None

    def add(self, gray_small: np.ndarray) -> None:
        # OpenCV's reductions: one pass each in C, where numpy's var makes temporaries. An 8-bit
        # image's Laplacian fits int16 exactly, and int16 is the cheaper one to write.
        _, std = cv2.meanStdDev(cv2.Laplacian(gray_small, cv2.CV_16S))
        self.sharpness.append(float(std[0, 0]) ** 2)
        self.brightness.append(cv2.mean(gray_small)[0])
        tiny = qc_image(gray_small)
        if self._prev is None or self._prev.shape != tiny.shape:
            self.change.append(float("nan"))
        else:
            self.change.append(frame_change(self._prev, tiny))
        self._prev = tiny

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "sharpness": np.asarray(self.sharpness),
            "brightness": np.asarray(self.brightness),
            "change": np.asarray(self.change),
        }
