"""Per-episode quality metrics (the catalog's QC columns) and the flags they raise.

Thresholds here only *flag*; nothing is dropped by them (curation decides, issue 7). Flag names
and thresholds are curate's too: they live in :mod:`schemas.qc`, with where each comes from.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from schemas import qc as Q


def jitter_mm(T_world_tcp: np.ndarray, pose_valid: np.ndarray, fps: float) -> float:
    """The largest jitter (mm) held for ``schemas.qc.JITTER_MIN_S``: curate's jitter detector's
    measure (:func:`schemas.qc.jitter_per_frame`), so the ``jitter`` flag here is raised exactly
    when that detector flags some span of the episode."""
    return Q.jitter_held_mm(Q.jitter_per_frame(T_world_tcp, pose_valid, fps), fps)


def episode_qc(
    arms: dict[str, dict],
    stats: dict[str, np.ndarray],
    T_world_camera: np.ndarray,
    clock_confidence: float,
    fps: float,
) -> dict:
    """``arms``: side -> per-frame arrays of the episode (``T_world_tcp``, ``pose_valid``,
    ``pose_gap_ms``, ``width_valid``, ``tag_measured``, ``rejected``); ``stats``: the primary
    camera's image statistics over the episode's frames; ``T_world_camera`` that camera's poses;
    ``fps`` the episode's frame rate (``schemas.qc.frame_rate_hz`` of its frame times).

    A frozen frame is one whose image did not change while its camera moved: a still camera's
    frames can be near-identical after H.264 compression, a moving one's never are."""
    coverage = min(float(np.mean(a["pose_gap_ms"] <= Q.MEASURED_GAP_MS)) for a in arms.values())
    qc: dict[str, Any] = {
        "pose_valid_fraction": coverage,
        "gripper_valid_fraction": min(float(np.mean(a["width_valid"])) for a in arms.values()),
        "max_pose_gap_ms": max(float(np.max(a["pose_gap_ms"], initial=0.0)) for a in arms.values()),
        "rejected_outliers": int(sum(a["rejected"] for a in arms.values())),
        "jitter_mm": max(jitter_mm(a["T_world_tcp"], a["pose_valid"], fps) for a in arms.values()),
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
