"""Camera intrinsics: one type for session.json's ``intrinsics`` object and the MCAP's copy of it.

Conventions, stated once (``schemas/json/session_v1.schema.json``, ``$defs/intrinsics``):

- Pinhole ``fx fy cx cy`` in pixels for the video's ``width x height``; pixel centres are integers
  (OpenCV), so the top-left pixel's centre is ``(0, 0)``.
- ``distortion_model``: ``none``; ``plumb_bob`` (OpenCV ``k1 k2 p1 p2 k3``); ``fisheye`` (OpenCV
  fisheye ``k1 k2 k3 k4``). ``distortion`` holds the coefficients in that order (empty or all zero
  for ``none``).
- An episode MCAP carries the same object as JSON in ``umi.calibration`` under
  ``{camera}.intrinsics`` (:func:`metadata_key`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from schemas.errors import UserError

__all__ = ["DISTORTION_MODELS", "Intrinsics", "IntrinsicsError", "metadata_key"]

# Model -> number of coefficients (``none`` takes none, or zeros).
DISTORTION_MODELS: dict[str, int] = {"none": 0, "plumb_bob": 5, "fisheye": 4}

# Plumb-bob undistortion is iterated to convergence: OpenCV's default stops after 5 iterations,
# microns off at 8 cm towards a wide lens's corners (the finger tags sit there).
_PLUMB_BOB_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)


class IntrinsicsError(UserError, ValueError):
    """An intrinsics object that does not fit the format; the message names where and the field."""


def metadata_key(camera: str) -> str:
    """The ``umi.calibration`` metadata key of a camera's intrinsics, e.g. ``right_camera.intrinsics``."""
    return f"{camera}.intrinsics"


@dataclass(frozen=True)
class Intrinsics:
    """A camera's intrinsics (module docstring for the conventions)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        n = DISTORTION_MODELS.get(self.distortion_model)
        if n is None:
            raise IntrinsicsError(
                f"distortion_model: {self.distortion_model!r} is not one of "
                f"{sorted(DISTORTION_MODELS)}"
            )
        d = self.distortion
        if self.distortion_model == "none" and any(d):
            raise IntrinsicsError("distortion: distortion_model 'none' takes no distortion")
        if self.distortion_model == "fisheye" and len(d) != n:
            raise IntrinsicsError(f"distortion: fisheye takes {n} coefficients, got {len(d)}")
        if self.distortion_model == "plumb_bob" and len(d) > n:
            raise IntrinsicsError(f"distortion: plumb_bob takes {n} coefficients, got {len(d)}")
        if self.width < 1 or self.height < 1:
            raise IntrinsicsError(f"width, height: {self.width}x{self.height} is not an image size")
        for name in ("fx", "fy", "cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise IntrinsicsError(f"{name}: {getattr(self, name)} is not finite")
        if self.fx <= 0 or self.fy <= 0:
            raise IntrinsicsError(
                f"fx, fy: focal lengths must be positive, got {self.fx}, {self.fy}"
            )

    # --- reading and writing ------------------------------------------------------------------

    @classmethod
    def from_json(cls, doc: Mapping[str, Any], where: str = "intrinsics") -> Intrinsics:
        """From a session.json ``intrinsics`` object (``where`` names it in errors). A missing
        ``distortion_model`` / ``distortion`` reads as ``none`` / empty."""

        def field(name: str, kind: type[int] | type[float]) -> Any:
            if name not in doc:
                raise IntrinsicsError(f"{where}: missing field {name!r}")
            try:
                return kind(doc[name])
            except (TypeError, ValueError):
                raise IntrinsicsError(
                    f"{where}: {name}: {doc[name]!r} is not {kind.__name__}"
                ) from None

        d = doc.get("distortion") or ()
        if not isinstance(d, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in d
        ):
            raise IntrinsicsError(f"{where}: distortion: {d!r} is not a list of numbers")
        try:
            return cls(
                width=field("width", int),
                height=field("height", int),
                fx=field("fx", float),
                fy=field("fy", float),
                cx=field("cx", float),
                cy=field("cy", float),
                distortion_model=str(doc.get("distortion_model", "none")),
                distortion=tuple(float(v) for v in d),
            )
        except IntrinsicsError as e:
            if str(e).startswith(f"{where}: "):
                raise
            raise IntrinsicsError(f"{where}: {e}") from None

    from_session_json = from_json

    @classmethod
    def from_metadata(cls, calibration: Mapping[str, str], camera: str) -> Intrinsics:
        """From an episode MCAP's ``umi.calibration`` metadata (``{camera}.intrinsics``, JSON)."""
        key = metadata_key(camera)
        if key not in calibration:
            raise IntrinsicsError(f"umi.calibration: no {key}")
        try:
            doc = json.loads(calibration[key])
        except ValueError as e:
            raise IntrinsicsError(f"umi.calibration {key}: not JSON ({e})") from None
        if not isinstance(doc, Mapping):
            raise IntrinsicsError(f"umi.calibration {key}: not a JSON object")
        return cls.from_json(doc, f"umi.calibration {key}")

    def to_json(self) -> dict[str, Any]:
        """The session.json ``intrinsics`` object (in the schema's field order)."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion_model": self.distortion_model,
            "distortion": list(self.distortion),
        }

    # --- OpenCV views ------------------------------------------------------------------------

    @property
    def K(self) -> npt.NDArray[np.float64]:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> npt.NDArray[np.float64]:
        """Coefficients as OpenCV takes them: 5 for ``none`` (zeros) and ``plumb_bob`` (missing
        trailing ones are zero), 4 for ``fisheye`` (``cv2.fisheye``)."""
        d = np.asarray(self.distortion, dtype=np.float64)
        if self.distortion_model == "fisheye":
            return d
        return np.pad(d, (0, 5 - len(d)))

    @property
    def distorted(self) -> bool:
        """Whether points need undistorting at all."""
        return self.distortion_model != "none" and any(self.distortion)

    def scaled(self, scale: float) -> Intrinsics:
        """The same camera for the image resized by ``scale`` (pixel centres stay integers)."""
        return Intrinsics(
            width=max(1, round(self.width * scale)),
            height=max(1, round(self.height * scale)),
            fx=self.fx * scale,
            fy=self.fy * scale,
            cx=(self.cx + 0.5) * scale - 0.5,
            cy=(self.cy + 0.5) * scale - 0.5,
            distortion_model=self.distortion_model,
            distortion=self.distortion,
        )

    def undistort_points(
        self, px: npt.ArrayLike, *, normalised: bool = False
    ) -> npt.NDArray[np.float64]:
        """(N, 2) distorted pixels -> (N, 2) where an undistorted camera with the same ``K`` sees
        them (ideal pinhole pixels), or with ``normalised`` the normalised image coordinates
        ``((u - cx) / fx, (v - cy) / fy)``."""
        pts = np.asarray(px, dtype=np.float64).reshape(-1, 1, 2)
        K = self.K
        if not self.distorted:
            out = pts.reshape(-1, 2)
            return (out - K[:2, 2]) / np.diag(K)[:2] if normalised else out
        P = None if normalised else K
        if self.distortion_model == "fisheye":
            und = cv2.fisheye.undistortPoints(pts, K, self.dist, P=P)
        elif hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
            und = cv2.undistortPointsIter(pts, K, self.dist, None, P, _PLUMB_BOB_CRITERIA)
        else:
            und = cv2.undistortPoints(
                pts, K, self.dist, None, None, P, criteria=_PLUMB_BOB_CRITERIA
            )
        return np.asarray(und, dtype=np.float64).reshape(-1, 2)
