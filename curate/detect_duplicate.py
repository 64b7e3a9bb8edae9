"""The same recording ingested twice (catalog detector), found by content, not by name.

A copy of a session under another folder or id gets another ``session_id`` and, when session.json
was edited, another ``input_hash``; its episodes still carry the same motion and the same images.
Per episode the features keep a fingerprint: frame count, each arm's TCP path at 32 instants
(world frame, m) and the dHash of 8 frames per camera. Two episodes are the same recording when
their frame counts agree within 2 % (3 frames at least), their TCP paths within 5 mm RMS (two
independent demonstrations differ by centimetres), and their images within 10 of 64 hash bits on
average. Identical ``input_hash`` and ``episode_index`` also count. Every member of a group but the
first (by session id, then episode id) is flagged, so one copy stays.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from curate.episode_view import EpisodeView
from curate.flags import ERROR, Flag, catalog_detector, feature

TRACE_POINTS = 32
TRACE_RMS_M = 0.005
HASH_BITS = 10


@feature("trace")
def trace_feature(view: EpisodeView) -> dict:
    out = {}
    k = np.linspace(0, view.n - 1, TRACE_POINTS).round().astype(int)
    for side, arm in view.episode.arms.items():
        p = arm.T_world_tcp[k, :3, 3]
        out[side] = [
            [round(float(x), 5) for x in row] if np.isfinite(row).all() else None for row in p
        ]
    return out


def _trace_rms(a: dict, b: dict) -> float:
    errs = []
    for side in set(a) & set(b):
        for pa, pb in zip(a[side], b[side], strict=False):
            if pa is not None and pb is not None:
                errs.append(np.sum((np.array(pa) - np.array(pb)) ** 2))
    return float(np.sqrt(np.mean(errs))) if errs else float("inf")


def _hash_bits(a: dict, b: dict) -> float:
    d = []
    for side in set(a) & set(b):
        for ha, hb in zip(a[side], b[side], strict=False):
            d.append(bin(int(ha) ^ int(hb)).count("1"))
    return float(np.mean(d)) if d else float("nan")


def same_recording(fa: dict, fb: dict) -> tuple[bool, str]:
    if (
        fa.get("input_hash")
        and fa.get("input_hash") == fb.get("input_hash")
        and fa.get("episode_index") == fb.get("episode_index")
    ):
        return True, "same input hash"
    na, nb = fa.get("frames", 0), fb.get("frames", 0)
    if abs(na - nb) > max(3, 0.02 * max(na, nb)):
        return False, ""
    rms = _trace_rms(fa.get("trace") or {}, fb.get("trace") or {})
    if rms > TRACE_RMS_M:
        return False, ""
    bits = _hash_bits(fa.get("image") or {}, fb.get("image") or {})
    if np.isfinite(bits) and bits > HASH_BITS:
        return False, ""
    img = f", images {bits:.0f}/64 bits apart" if np.isfinite(bits) else ""
    return True, f"TCP paths {rms * 1000:.1f} mm RMS apart{img}"


@catalog_detector("duplicate")
def duplicates(features: dict[str, dict]) -> dict[str, list[Flag]]:
    order = sorted(features, key=lambda e: (features[e].get("session_id", ""), e))
    buckets: dict[int, list[str]] = defaultdict(list)
    for eid in order:
        buckets[int(features[eid].get("frames", 0)) // 16].append(eid)
    out: dict[str, list[Flag]] = {}
    flagged: set[str] = set()
    for i, eid in enumerate(order):
        if eid in flagged:
            continue
        b = int(features[eid].get("frames", 0)) // 16
        cands = [c for k in (b - 1, b, b + 1) for c in buckets.get(k, [])]
        for other in cands:
            if order.index(other) <= i or other in flagged:
                continue
            same, why = same_recording(features[eid], features[other])
            if same:
                flagged.add(other)
                n = int(features[other].get("frames", 0))
                out[other] = [
                    Flag("duplicate", f"same recording as {eid} ({why})", 0, n, ERROR, 1.0)
                ]
    return out
