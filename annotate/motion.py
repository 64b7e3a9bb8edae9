"""Motion cues shared by both stages: active runs, strokes split at speed minima, gripper actions.

A *stroke* is one movement of one arm from rest (or a pronounced speed minimum) to rest: people move
a hand-held tool in such strokes, and step boundaries fall between them. A *gripper action* is a run
where the width changes faster than ``Params.grip_rate_mps`` by at least ``Params.grip_change_m``.
Ranges are half-open episode frame ranges ``[start, end)``.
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
    """Strokes of one arm inside ``[lo, hi)``: active runs split at pronounced speed minima."""
    a = arm.activity_mps
    active = (a > params.moving_mps) & arm.valid
    out = []
    for s, e in runs(active[lo:hi], sig.frames(params.min_stroke_s)):
        s, e = s + lo, e + lo
        cuts = [s, *split_at_dips(a, s, e, params), e]
        out += [(x, y) for x, y in zip(cuts[:-1], cuts[1:], strict=False) if y - x >= 2]
    return out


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
