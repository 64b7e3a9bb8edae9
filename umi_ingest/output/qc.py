"""Per-episode quality metrics (the catalog's QC columns) and the flags they raise.

Thresholds here only *flag*; nothing is dropped by them (curation decides, issue 7). Flag names
and thresholds are curate's too: they live in :mod:`schemas.qc`, with where each comes from.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from schemas import qc as Q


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
    coverage = min(float(np.mean(a["pose_gap_ms"] <= Q.MEASURED_GAP_MS)) for a in arms.values())
    qc: dict[str, Any] = {
        "pose_valid_fraction": coverage,
        "gripper_valid_fraction": min(float(np.mean(a["width_valid"])) for a in arms.values()),
        "max_pose_gap_ms": max(float(np.max(a["pose_gap_ms"], initial=0.0)) for a in arms.values()),
        "rejected_outliers": int(sum(a["rejected"] for a in arms.values())),
        "jitter_mm": max(jitter_mm(a["T_world_tcp"]) for a in arms.values()),
        "tag_detection_rate": min(float(np.mean(a["tag_measured"])) for a in arms.values()),
        "blur_score_min": float(np.percentile(stats["sharpness"], 5)),
        "frozen_frames": int(np.sum(Q.frozen(stats["change"]) & Q.moved(T_world_camera))),
    }
    flags: list[str] = []
    if qc["tag_detection_rate"] < Q.TAG_DETECTION_MIN:
        flags.append(Q.TAG_DETECTION)
    if qc["jitter_mm"] > Q.JITTER_MAX_MM:
        flags.append(Q.JITTER)
    if qc["frozen_frames"] > 0:
        flags.append(Q.FROZEN_FRAMES)
    if clock_confidence < Q.CLOCK_CONFIDENCE_MIN:
        flags.append(Q.CLOCK_OFFSET)
    qc["qc_flags"] = flags
    return qc
