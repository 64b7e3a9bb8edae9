"""Detectors on the gripper width: low finger-tag detection, and a gripper that never closes.

- tag detection: UMI warns under 90 % finger-tag detection over a video; here both over the whole
  episode (``warning``) and over any 1 s window under 50 % (``error``: the width there is bridged
  or missing for most frames). A frame counts as detected when its width was measured at the frame
  (``GripperState.gap_ms == 0``); only for finger-tag widths.
- stuck gripper (catalog detector, per session and side): the width spans less than 3 mm over every
  episode of the session while that hand moved over 0.5 m in all. An idle hand (moving less) is not
  flagged; a hand that works a whole session without ever opening or closing its gripper is either
  stuck or mis-measured, and its width teaches nothing.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from curate.episode_view import EpisodeView
from curate.flags import ERROR, WARNING, Flag, catalog_detector, episode_detector, feature, runs
from schemas import qc as Q

MIN_TAG_RATE_EPISODE = Q.TAG_DETECTION_MIN  # what ingest flags too
MIN_TAG_RATE_WINDOW = 0.5
TAG_WINDOW_S = 1.0
STUCK_SPAN_M = 0.003
STUCK_MIN_PATH_M = 0.5


def tag_measured(view: EpisodeView, side: str) -> np.ndarray | None:
    arm = view.episode.arms[side]
    if arm.width_gap_ms is None:
        return None
    return np.nan_to_num(arm.width_gap_ms, nan=np.inf) <= 0.0


@episode_detector(Q.TAG_DETECTION)
def tag_detection(view: EpisodeView) -> list[Flag]:
    flags = []
    for side in view.episode.arms:
        m = tag_measured(view, side)
        if m is None or m.size == 0:
            continue
        rate = float(m.mean())
        w = max(1, int(round(TAG_WINDOW_S * view.fps)))
        if m.size >= w:
            win_rate = np.convolve(m.astype(float), np.ones(w) / w, mode="valid")
            low = np.zeros(m.size, bool)
            for s, e in runs(win_rate < MIN_TAG_RATE_WINDOW):
                low[s : e + w - 1] = True
            for s, e in runs(low):
                missed = np.flatnonzero(~m[s:e])  # trim the window's smear to missed frames
                s, e = s + int(missed[0]), s + int(missed[-1]) + 1
                r = float(m[s:e].mean())
                flags.append(
                    Flag(
                        "tag_detection",
                        f"{side} finger tags seen in {r:.0%} of frames {s}..{e - 1}",
                        s,
                        e,
                        ERROR,
                        r,
                    )
                )
        if rate < MIN_TAG_RATE_EPISODE and not flags:
            flags.append(
                Flag(
                    "tag_detection",
                    f"{side} finger tags seen in {rate:.0%} of the episode (< 90 %)",
                    0,
                    m.size,
                    WARNING,
                    rate,
                )
            )
    return flags


@feature("gripper")
def gripper_features(view: EpisodeView) -> dict:
    out = {}
    for side, arm in view.episode.arms.items():
        w = arm.width_m[arm.width_valid]
        p = arm.T_world_tcp[arm.pose_valid, :3, 3]
        path = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
        out[side] = {
            "width_p1_m": float(np.percentile(w, 1)) if w.size else None,
            "width_p99_m": float(np.percentile(w, 99)) if w.size else None,
            "path_m": path,
            "frames": int(view.n),
        }
    return out


@catalog_detector(Q.GRIPPER_STUCK)
def gripper_stuck(features: dict[str, dict]) -> dict[str, list[Flag]]:
    by_session: dict[tuple[str, str], list[tuple[str, dict]]] = defaultdict(list)
    for eid, f in features.items():
        for side, g in (f.get("gripper") or {}).items():
            by_session[(f.get("session_id", ""), side)].append((eid, g))
    out: dict[str, list[Flag]] = defaultdict(list)
    for (_, side), items in by_session.items():
        lo = [g["width_p1_m"] for _, g in items if g["width_p1_m"] is not None]
        hi = [g["width_p99_m"] for _, g in items if g["width_p99_m"] is not None]
        path = sum(g["path_m"] for _, g in items)
        if not lo or path < STUCK_MIN_PATH_M:
            continue
        span = max(hi) - min(lo)
        if span < STUCK_SPAN_M:
            for eid, g in items:
                out[eid].append(
                    Flag(
                        "gripper_stuck",
                        f"{side} gripper width stays within {span * 1000:.1f} mm over the "
                        f"session's {len(items)} episode(s) while the hand moved {path:.1f} m",
                        0,
                        g["frames"],
                        ERROR,
                        span,
                    )
                )
    return dict(out)
