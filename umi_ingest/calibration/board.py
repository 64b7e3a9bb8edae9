"""The ChArUco board in wrist-camera frames: decoding the frames, detecting the corners, and the
board's pose.

Conventions: pixels are OpenCV's (centre of pixel ``(u, v)`` at integer ``(u, v)``); poses are
``T_camera_board`` (4x4, metres), the board frame of :mod:`schemas.charuco`, the camera's OpenCV
optical frame. Corners are first mapped to an ideal pinhole camera with the same ``K`` (the lens
model of session.json undone), so that everything after works without distortion.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np

from schemas.charuco import CharucoSpec
from schemas.intrinsics import Intrinsics
from schemas.poses import make_T

__all__ = ["BoardView", "decode_gray_frames", "detect_corners", "board_view"]

# A pose needs corners over an area, not along a line: at least this many, over 2 rows and columns.
MIN_CORNERS = 8
# ChArUco corners are refined to a fraction of a pixel; more than a pixel of RMS reprojection
# error means a misread corner or a frame that was not still, not noise.
MAX_RMS_PX = 1.0


@dataclass(frozen=True)
class BoardView:
    """The board as seen over the frames of one still window."""

    ids: np.ndarray  # (N,) ChArUco corner ids
    corners_px: np.ndarray  # (N, 2) pinhole pixels, median over the frames
    n_frames: int  # frames the board was found in
    T_camera_board: np.ndarray  # (4, 4)
    rms_px: float  # reprojection error of the pose


def decode_gray_frames(video: Path, wanted: Iterable[int]) -> dict[int, np.ndarray]:
    """Frames ``wanted`` (0-based, in video order) of an MP4 as grey images; stops after the last.

    Missing frames (a truncated video) are simply absent from the result.
    """
    wanted = set(int(i) for i in wanted)
    out: dict[int, np.ndarray] = {}
    if not wanted:
        return out
    last = max(wanted)
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        try:
            for i, frame in enumerate(container.decode(stream)):
                if i in wanted:
                    out[i] = frame.to_ndarray(format="gray")
                if i >= last:
                    break
        except av.error.FFmpegError:
            pass  # a damaged tail: keep the frames decoded so far
    return out


def detect_corners(
    detector: cv2.aruco.CharucoDetector, gray: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """(ids (N,), corners (N, 2) px) of the ChArUco corners in one image, or None."""
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) == 0:
        return None
    return ids.reshape(-1).astype(np.int64), corners.reshape(-1, 2).astype(np.float64)


def board_view(
    detections: list[tuple[np.ndarray, np.ndarray]], spec: CharucoSpec, camera: Intrinsics
) -> BoardView | None:
    """The board's pose from the detections of several frames of one still window, or None.

    Each corner's pixel position is its median over the frames that saw it, kept when at least
    half of them did (a corner at the edge of the view comes and goes with noise); the median
    also removes most of the sensor and compression noise before the pose is solved.
    """
    if not detections:
        return None
    seen: dict[int, list[np.ndarray]] = {}
    for ids, px in detections:
        for i, p in zip(ids.tolist(), px, strict=True):
            seen.setdefault(i, []).append(p)
    need = 0.5 * len(detections)
    ids = np.array(sorted(i for i, ps in seen.items() if len(ps) >= need), dtype=np.int64)
    if len(ids) < MIN_CORNERS:
        return None
    cols = spec.squares_x - 1
    if len(np.unique(ids // cols)) < 2 or len(np.unique(ids % cols)) < 2:
        return None
    px = camera.undistort_points(np.array([np.median(seen[i], axis=0) for i in ids]))
    obj = spec.corners_board()[ids]
    ok, rvec, tvec = cv2.solvePnP(obj, px, camera.K, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, px, camera.K, None, rvec, tvec)
    proj = cv2.projectPoints(obj, rvec, tvec, camera.K, None)[0].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((proj - px) ** 2, axis=1))))
    if rms > MAX_RMS_PX or tvec[2, 0] <= 0:
        return None
    T = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    return BoardView(ids, px, len(detections), T, rms)
