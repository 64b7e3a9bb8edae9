"""Stage 1: task-level clips of an episode, found from what the hands do.

An episode is one operator START..STOP span (or a piece of one, cut by ingest at invalid frames),
but operators press START and STOP anywhere from a fraction of a second to seconds away from the
task, and one recording may hold several tasks; so the operator events bound the clips but do not
make them. A clip is a run of *acting*: the strokes and gripper actions the step labeller counts as
work (``annotate.atoms.arm_activity``: a free hand's movement counts only when it heads for a
contact, so fidgeting, drift and going back to rest after the task do not):
- a clip starts at the first acting of either hand and ends at the last one;
- a pause of ``Params.idle_s`` or more in which neither hand acts separates two clips (people
  pause between tasks; within a task the hands hand over to each other without such a pause);
- so does a shorter pause in which a hand *withdraws* (an idle movement of ``Params.withdraw_m`` or
  more: going back towards rest, not a fidget) while neither hand holds anything: nobody puts
  everything down and withdraws a hand in the middle of a task;
- a tracking gap (an arm's pose invalid for ``Params.gap_s`` or more) ends a clip.
Each clip gets the session's task id and an instruction made from its brief.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from annotate.atoms import arm_activity
from annotate.motion import runs
from annotate.signals import Params, Signals

__all__ = ["ClipSpan", "find_clips", "brief_instruction"]


@dataclass(frozen=True)
class ClipSpan:
    start: int
    end: int


def _considered_arms(sig: Signals) -> list[str]:
    # An arm that is almost never tracked (a dead tracker) says nothing about the task.
    return [s for s, a in sig.arms.items() if a.valid.mean() >= 0.5] or list(sig.arms)


def find_clips(sig: Signals, params: Params = Params()) -> list[ClipSpan]:
    sides = _considered_arms(sig)
    if sig.n < 2 or not sides:
        return []
    valid = np.logical_and.reduce([sig.arms[s].valid for s in sides])
    pieces, start = [], 0
    for a, b in runs(~valid, sig.frames(params.gap_s)):
        pieces.append((start, a))
        start = b
    pieces.append((start, sig.n))
    clips = []
    for lo, hi in pieces:
        if hi - lo < 2:
            continue
        found = [arm_activity(sig, s, lo, hi, params) for s in sides]
        acts = sorted(sp for f in found for sp in f.acting)
        # A hand going back to rest while no hand holds anything: the task is over.
        holding = [h for f in found for h in f.holding]
        withdrawals = [
            (ws, we)
            for f in found
            for ws, we in f.withdrawals
            if not any(hs < we and ws < he for hs, he in holding)
        ]
        if not acts:
            continue
        groups = [list(acts[0])]
        for a, b in acts[1:]:
            end = groups[-1][1]
            # (A withdrawal that begins before the next acting does: that acting may be the
            # other hand coming back part-way too, and belongs to the next task at the earliest.)
            withdrawn = any(end <= ws <= a for ws, _ in withdrawals)
            if a - end >= sig.frames(params.idle_s) or (a > end and withdrawn):
                groups.append([a, b])
            else:
                groups[-1][1] = max(end, b)
        for s, e in groups:
            if e - s >= sig.frames(params.min_stroke_s):
                clips.append(ClipSpan(int(s), int(e)))
    return clips


_ID_PREFIX = re.compile(r"^\s*[A-Z]+\d+\s+")


def brief_instruction(brief: str, fallback: str = "Perform the task.") -> str:
    """A task-level instruction from a session brief.

    ``"A038 Wiping: clean diverse household surfaces with a damp cloth for 20 minutes; ..."`` ->
    ``"Clean diverse household surfaces with a damp cloth."``: the task id and title go, the first
    clause stays, a trailing duration ("for 20 minutes") goes.
    """
    text = _ID_PREFIX.sub("", " ".join(brief.split()))
    if ":" in text:
        text = text.split(":", 1)[1]
    text = re.split(r"[;.]", text, maxsplit=1)[0]
    text = re.sub(r"\s+for\s+\d+\s*(minutes?|min|hours?|h|seconds?|s)\b.*$", "", text.strip())
    text = text.strip(" ,")
    if not text:
        return fallback
    return text[0].upper() + text[1:] + "."
