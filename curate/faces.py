"""Face blurring for shards (``umi shard --blur-faces``): find faces, blur them beyond recognition.

Detector: scikit-image's LBP frontal-face cascade (``skimage.feature.Cascade`` with
``skimage.data.lbp_frontal_face_cascade_filename()``), which ships inside the scikit-image wheel
(BSD-3-Clause; the cascade XML is OpenCV's, under OpenCV's BSD licence) and runs offline. It finds
frontal and near-frontal faces of 24 px and up; profiles and faces under ~24 px are missed, so treat
blurring as a best-effort privacy pass, not a guarantee.

``FaceBlurrer()(side, rgb) -> rgb`` has the ``image_transform`` hook's signature. Each detected face
box, enlarged by 25 %, gets a Gaussian blur with sigma = box size / 6 (the face's features are then
smaller than the blur); images without faces come back unchanged (the same array).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from schemas.errors import MissingExtra

MIN_FACE_PX = 24
GROW = 0.25


def _cascade():
    try:
        from skimage import data
        from skimage.feature import Cascade
    except ImportError:
        raise MissingExtra("--blur-faces", "privacy", "scikit-image") from None

    return Cascade(data.lbp_frontal_face_cascade_filename())


@dataclass
class FaceBlurrer:
    """Callable ``(side, rgb uint8 (H, W, 3)) -> rgb``; ``detected`` counts faces per side."""

    scale_factor: float = 1.2
    step_ratio: float = 1.0
    min_neighbor_number: int = 4
    max_size_frac: float = 0.9
    detected: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._detector = _cascade()

    def detect(self, rgb: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Face boxes ``(x, y, w, h)`` in pixels."""
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
        h, w = gray.shape
        size = int(min(h, w) * self.max_size_frac)
        found = self._detector.detect_multi_scale(
            img=gray,
            scale_factor=self.scale_factor,
            step_ratio=self.step_ratio,
            min_size=(MIN_FACE_PX, MIN_FACE_PX),
            max_size=(size, size),
            min_neighbor_number=self.min_neighbor_number,
        )
        return [(int(d["c"]), int(d["r"]), int(d["width"]), int(d["height"])) for d in found]

    def __call__(self, side: str, rgb: np.ndarray) -> np.ndarray:
        boxes = self.detect(rgb)
        self.detected[side] = self.detected.get(side, 0) + len(boxes)
        if not boxes:
            return rgb
        out = rgb.copy()
        H, W = rgb.shape[:2]
        for x, y, w, h in boxes:
            gx, gy = int(w * GROW / 2), int(h * GROW / 2)
            x0, y0 = max(0, x - gx), max(0, y - gy)
            x1, y1 = min(W, x + w + gx), min(H, y + h + gy)
            sigma = max(w, h) / 6
            out[y0:y1, x0:x1] = cv2.GaussianBlur(out[y0:y1, x0:x1], (0, 0), sigma)
        return out
