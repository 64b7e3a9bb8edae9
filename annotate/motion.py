"""Motion cues shared by both stages: sub-movements of each arm, and gripper actions.

People move a hand-held tool as a chain of *sub-movements*, each a bell-shaped speed profile aimed at
one goal; successive ones overlap in time (co-articulation), so the speed between them need not fall
to rest (Flash & Henis 1991; Meyer et al. 1988). A stroke here is one sub-movement, found by three
cues, none of them a fixed speed level that drift could cross:
- it contains a speed peak of at least ``Params.purposeful_mps`` (slower bumps are drift, fidget);
- it is separated from its neighbours by a pronounced speed minimum (below ``dip_ratio`` of both
  peaks) *or* by a turn of the direction of motion (the 6-D twist turning by ``turn_rad`` between
  the ``turn_window_s`` before and after), which is where one goal hands over to the next;
- its ends are where the speed crosses ``onset_frac`` of its peak, the movement onset / offset rule
  of kinematic analysis, so a drifting hand's slow creep is not counted as part of the step.
A *gripper action* is a run where the width changes faster than ``Params.grip_rate_mps`` by at
least ``Params.grip_change_m``. Ranges are half-open episode frame ranges ``[start, end)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import find_peaks

from annotate.signals import ArmSignals, Params, Signals

__all__ = ["runs", "strokes", "gripper_actions", "GripAction"]


def runs(mask: np.ndarray, min_len: int = 1) -> list[tuple[int, int]]:
    """Half-open ranges where ``mask`` holds, at least ``min_len`` long."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    return [
        (int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=False) if b - a >= min_len
    ]


def split_at_dips(a: np.ndarray, lo: int, hi: int, params: Params) -> list[int]:
    """Frames inside ``[lo, hi)`` where activity dips below ``dip_ratio`` of the peaks around it."""
    peaks = find_peaks(a[lo:hi], height=params.moving_mps)[0] + lo
    splits: list[int] = []
    if peaks.size < 2:
        return splits
    left = a[peaks[0]]
    for p1, p2 in zip(peaks[:-1], peaks[1:], strict=False):
        m = int(np.argmin(a[p1 : p2 + 1])) + int(p1)
        right = float(a[p2])
        if a[m] < params.dip_ratio * min(left, right):
            splits.append(m)
            left = right
        else:
            left = max(left, right)
    return splits


def strokes(sig: Signals, arm: ArmSignals, lo: int, hi: int, params: Params) -> list[tuple]:
    """Sub-movements of one arm inside ``[lo, hi)`` (see the module's docstring)."""
    a = arm.activity_mps
    active = (a > params.moving_mps) & arm.valid
    out = []
    for s, e in runs(active[lo:hi], sig.frames(params.min_stroke_s)):
        s, e = s + lo, e + lo
        cuts = [s, *split_at_dips(a, s, e, params), e]
        for x, y in zip(cuts[:-1], cuts[1:], strict=False):
            sub = [x, *split_at_turns(sig, arm, x, y, params), y]
            for u, w in zip(sub[:-1], sub[1:], strict=False):
                piece = _trim(a, u, w, params)
                if piece is not None:
                    out.append(piece)
    return out


def _trim(a: np.ndarray, s: int, e: int, params: Params) -> tuple[int, int] | None:
    """``[s, e)`` cut to its movement; None for drift. A movement starts where the hand starts
    to accelerate into its first speed hump and ends where it stops decelerating out of its last
    one: walking out from each hump while the speed keeps falling away from it and stays above
    ``onset_frac`` of the peak; below purposeful speed, only while the flank is still steep
    (``onset_steep_frac`` of its steepest rate). A drifting hand creeps at a few cm/s before and
    after it moves, with almost no acceleration, so its creep is not counted as part of the step
    even where it blends into the movement's own onset.
    """
    if e - s < 2:
        return None
    seg = a[s:e]
    peak = float(seg.max())
    if peak < params.purposeful_mps:
        return None
    humps = find_peaks(np.r_[0.0, seg, 0.0], height=0.5 * peak)[0] - 1
    first, last = (int(humps[0]), int(humps[-1])) if humps.size else (int(np.argmax(seg)),) * 2
    floor = params.onset_frac * peak
    rise = np.diff(seg[: first + 1])  # rise[k]: seg[k + 1] - seg[k]
    fall = -np.diff(seg[last:])  # fall[k]: seg[last + k] - seg[last + k + 1]
    steep_rise = params.onset_steep_frac * float(rise.max()) if rise.size else 0.0
    steep_fall = params.onset_steep_frac * float(fall.max()) if fall.size else 0.0
    i = first
    while i > 0 and seg[i - 1] >= floor and rise[i - 1] > 0:
        if seg[i - 1] < params.purposeful_mps and rise[i - 1] < steep_rise:
            break
        i -= 1
    j = last
    while j < len(seg) - 1 and seg[j + 1] >= floor and fall[j - last] > 0:
        if seg[j + 1] < params.purposeful_mps and fall[j - last] < steep_fall:
            break
        j += 1
    return (s + i, s + j + 1) if j + 1 - i >= 2 else None


def split_at_turns(sig: Signals, arm: ArmSignals, lo: int, hi: int, params: Params) -> list[int]:
    """Frames inside ``[lo, hi)`` where the direction of the twist turns by ``turn_rad``: the mean
    twist over ``turn_window_s`` before and after, at the frame where the turn is sharpest."""
    w = sig.frames(params.turn_window_s)
    if hi - lo < 2 * w + 2:
        return []
    c = np.cumsum(np.vstack([np.zeros(6), arm.twist[lo:hi]]), axis=0)
    idx = np.arange(w, hi - lo - w + 1)
    before = c[idx] - c[idx - w]
    after = c[idx + w] - c[idx]
    nb, na = np.linalg.norm(before, axis=1), np.linalg.norm(after, axis=1)
    ok = (nb > 1e-9) & (na > 1e-9)
    cos = np.where(ok, (before * after).sum(axis=1) / np.maximum(nb * na, 1e-18), 1.0)
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    # Both sides must move on purpose, or a wobble at the start or end of a stroke would count.
    moving = (nb / w >= params.purposeful_mps / 2) & (na / w >= params.purposeful_mps / 2)
    score = np.where(moving, angle, 0.0)
    peaks = find_peaks(score, height=params.turn_rad, distance=w)[0]
    return [int(lo + idx[p]) for p in peaks]


@dataclass(frozen=True)
class GripAction:
    start: int
    end: int
    closing: bool
    width_before_m: float
    width_after_m: float


def gripper_actions(sig: Signals, arm: ArmSignals, lo: int, hi: int, params: Params) -> list:
    moving = np.abs(arm.width_rate_mps) > params.grip_rate_mps
    out = []
    for s, e in runs(moving[lo:hi], 2):
        s, e = s + lo, e + lo
        w0, w1 = float(arm.width_m[max(s - 1, 0)]), float(arm.width_m[min(e, sig.n - 1)])
        if abs(w1 - w0) >= params.grip_change_m:
            out.append(GripAction(s, e, w1 < w0, w0, w1))
    return out
