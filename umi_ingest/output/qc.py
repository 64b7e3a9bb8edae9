"""Per-episode quality metrics (the catalog's QC columns) and the flags they raise.

Thresholds here only *flag*; nothing is dropped by them (curation decides, issue 7). Each is a
physical or UMI rule, not a fit to the simulator: UMI warns under 90 % tag detection; a VIVE's
jitter is sub-millimetre, so several mm of high-frequency motion on a fused pose is a fault.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from umi_ingest.camera.image_stats import frozen

MIN_TAG_DETECTION = 0.9
MAX_JITTER_MM = 2.0
MIN_CLOCK_CONFIDENCE = 0.5
MEASURED_GAP_MS = 20.0  # a frame this close to an accepted tracker sample is measured, not bridged


def jitter_mm(T_world_tcp: np.ndarray) -> float:
    """RMS of the TCP path minus its 5-frame moving average (mm): a hand is smooth at 6 Hz, so
    what remains is noise the fusion let through."""
    p = T_world_tcp[:, :3, 3]
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 7:
        return 0.0
    kernel = np.ones(5) / 5
    smooth = np.stack([np.convolve(p[:, k], kernel, mode="valid") for k in range(3)], axis=1)
    return float(np.sqrt(np.mean(np.sum((p[2:-2] - smooth) ** 2, axis=1))) * 1e3)


def camera_moved(T_world_camera: np.ndarray) -> np.ndarray:
    """bool per frame: the camera moved enough since the previous frame that its image must change
    (more than 2 mm or 0.3 deg); the first frame counts as not moved."""
    d = np.linalg.norm(np.diff(T_world_camera[:, :3, 3], axis=0), axis=1)
    R = np.swapaxes(T_world_camera[:-1, :3, :3], 1, 2) @ T_world_camera[1:, :3, :3]
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    return np.r_[False, (d > 0.002) | (angle > np.deg2rad(0.3))]


def episode_qc(
    arms: dict[str, dict],
    stats: dict[str, np.ndarray],
    T_world_camera: np.ndarray,
    clock_confidence: float,
) -> dict:
    """``arms``: side -> per-frame arrays of the episode (``T_world_tcp``, ``pose_gap_ms``,
    ``width_valid``, ``tag_measured``, ``rejected``); ``stats``: the primary camera's image
    statistics over the episode's frames; ``T_world_camera`` that camera's poses.

    A frozen frame is one whose image did not change while its camera moved: a still camera's
    frames can be near-identical after H.264 compression, a moving one's never are."""
    coverage = min(float(np.mean(a["pose_gap_ms"] <= MEASURED_GAP_MS)) for a in arms.values())
    qc: dict[str, Any] = {
        "pose_valid_fraction": coverage,
        "gripper_valid_fraction": min(float(np.mean(a["width_valid"])) for a in arms.values()),
        "max_pose_gap_ms": max(float(np.max(a["pose_gap_ms"], initial=0.0)) for a in arms.values()),
        "rejected_outliers": int(sum(a["rejected"] for a in arms.values())),
        "jitter_mm": max(jitter_mm(a["T_world_tcp"]) for a in arms.values()),
        "tag_detection_rate": min(float(np.mean(a["tag_measured"])) for a in arms.values()),
        "blur_score_min": float(np.percentile(stats["sharpness"], 5)),
        "frozen_frames": int(np.sum(frozen(stats["change"]) & camera_moved(T_world_camera))),
    }
    flags = []
    if qc["tag_detection_rate"] < MIN_TAG_DETECTION:
        flags.append("tag_detection_below_90pct")
    if qc["jitter_mm"] > MAX_JITTER_MM:
        flags.append("pose_jitter")
    if qc["frozen_frames"] > 0:
        flags.append("frozen_frames")
    if clock_confidence < MIN_CLOCK_CONFIDENCE:
        flags.append("clock_offset_low_confidence")
    qc["qc_flags"] = flags
    return qc
