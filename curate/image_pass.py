"""One decode of an episode's camera: the per-frame image statistics every image detector uses.

Measured on a grey copy downscaled to about 160 px wide (blur, exposure and motion do not need
more, and decoding dominates the cost anyway):

- ``sharpness``: variance of the Laplacian (lower = blurrier), the usual focus / motion-blur measure.
- ``brightness``: mean grey level 0..255; ``saturated``: share of pixels >= 250; ``p99``: the 99th
  percentile grey level (an under-exposed image never reaches the top of the range).
- ``change``: mean absolute grey difference to the previous frame (NaN for the first).
- ``dhash``: a 64-bit difference hash of each frame (perceptual fingerprint, for duplicates).
- ``flow_px``: median optical-flow length since the previous frame, in pixels of the 160 px copy.
- ``flow_x`` / ``flow_u``: up to ``FLOW_POINTS`` corners tracked from frame k-1 to k (sparse
  Lucas-Kanade), as normalised image coordinates in frame k-1 (x right, y down: ``K^-1 [u v 1]``)
  and their displacement in the same units; NaN-padded. What the swap detector compares with each
  tracker's motion (``focal_px`` converts back to pixels of the small copy).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from schemas.episode_read import iter_camera_frames
from schemas.qc import QC_IMAGE_WIDTH_PX, frame_change, qc_image

SMALL_WIDTH_PX = QC_IMAGE_WIDTH_PX  # the copy every image QC measure is taken on (schemas.qc)
FLOW_POINTS = 48
# Frame transform hook (side, k, rgb) -> rgb; benchmarks inject image faults with it.
FrameHook = Callable[[str, int, np.ndarray], np.ndarray]


@dataclass
class ImageStats:
    sharpness: np.ndarray
    brightness: np.ndarray
    saturated: np.ndarray
    p99: np.ndarray
    change: np.ndarray
    dhash: np.ndarray  # (n,) uint64
    flow_px: np.ndarray  # (n,)
    flow_x: np.ndarray  # (n, FLOW_POINTS, 2) normalised coordinates in frame k-1
    flow_u: np.ndarray  # (n, FLOW_POINTS, 2) their displacement to frame k, normalised
    focal_px: float = float("nan")  # focal length of the small copy, px


def dhash64(gray: np.ndarray) -> np.uint64:
    small = cv2.resize(gray, (9, 8), interpolation=cv2.INTER_AREA).astype(np.int16)
    bits = (small[:, 1:] > small[:, :-1]).ravel()
    return np.uint64(int("".join("1" if b else "0" for b in bits), 2))


def _camera_matrix(K: np.ndarray | None, scale: float, shape: tuple[int, int]) -> np.ndarray:
    if K is None:  # assume a 90 deg horizontal field of view
        h, w = shape
        f = w / 2
        return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    S = np.diag([scale, scale, 1.0])
    return S @ K


def _flow(prev: np.ndarray, cur: np.ndarray, K: np.ndarray):
    """Corners of ``prev`` tracked into ``cur``: (normalised points, normalised flow, median px)."""
    pts = cv2.goodFeaturesToTrack(prev, maxCorners=FLOW_POINTS, qualityLevel=0.01, minDistance=6)
    if pts is None or len(pts) < 8:
        return None, None, np.nan
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, winSize=(15, 15), maxLevel=2)
    ok = status.ravel() == 1
    p0, p1 = pts[ok].reshape(-1, 2), nxt[ok].reshape(-1, 2)
    if len(p0) < 8:
        return None, None, np.nan
    x0 = (p0 - K[:2, 2]) / [K[0, 0], K[1, 1]]
    u = (p1 - p0) / [K[0, 0], K[1, 1]]
    return x0, u, float(np.median(np.linalg.norm(p1 - p0, axis=1)))


def frame_measures(small: np.ndarray) -> dict[str, float]:
    """The per-frame measures of one :func:`schemas.qc.qc_image` copy (all but those that compare
    it with the previous frame)."""
    return {
        "sharpness": float(cv2.Laplacian(small, cv2.CV_32F).var()),
        "brightness": float(small.mean()),
        "saturated": float(np.mean(small >= 250)),
        "p99": float(np.percentile(small, 99)),
    }


def image_stats(
    path,
    side: str,
    t_ns: np.ndarray,
    K: np.ndarray | None = None,
    full_width: int | None = None,
    hook: FrameHook | None = None,
    motion: bool = True,
) -> ImageStats:
    """Decode camera ``side`` of episode ``path`` once and measure every frame.

    ``K``: the camera's 3x3 intrinsics at ``full_width`` pixels (for the flow's coordinates)."""
    n = t_ns.size
    out = {k: np.full(n, np.nan) for k in ("sharpness", "brightness", "saturated", "p99", "change")}
    dh = np.zeros(n, np.uint64)
    fx = np.full((n, FLOW_POINTS, 2), np.nan)
    fu = np.full((n, FLOW_POINTS, 2), np.nan)
    flow = np.full(n, np.nan)
    prev, prev_k, Ks = None, -2, None
    for k, rgb in iter_camera_frames(path, side, t_ns):
        if hook is not None:
            rgb = hook(side, k, rgb)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        w = gray.shape[1]
        small = qc_image(gray)
        if Ks is None:
            Ks = _camera_matrix(K, SMALL_WIDTH_PX / (full_width or w), small.shape)
        for name, value in frame_measures(small).items():
            out[name][k] = value
        dh[k] = dhash64(small)
        if prev is not None and prev_k == k - 1:
            out["change"][k] = frame_change(prev, small)
            if motion:
                x0, u, flow[k] = _flow(prev, small, Ks)
                if x0 is not None:
                    fx[k, : len(x0)], fu[k, : len(x0)] = x0, u
        prev, prev_k = small, k
    focal = float(Ks[0, 0]) if Ks is not None else float("nan")
    return ImageStats(**out, dhash=dh, flow_px=flow, flow_x=fx, flow_u=fu, focal_px=focal)
