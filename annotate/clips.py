"""Stage 1: task-level clips of an episode, from operator events, still periods and tracking gaps.

An episode is already one operator START..STOP span (or a piece of one, cut by ingest at invalid
frames), so the operator events bound every clip. Inside it a clip is a run of activity:
- leading and trailing stillness is trimmed (the operator presses START before moving and STOP after
  finishing);
- a pause with both hands still for ``Params.idle_s`` or more separates two clips;
- a tracking gap (an arm's pose invalid for ``Params.gap_s`` or more) ends a clip;
- a stroke still under way at the episode's last frame that began less than ``Params.leave_max_s``
  before is the hand leaving for rest as STOP is pressed, not a step: the clip ends at the speed
  minimum where it began (a longer one is a step cut short by the end of the episode, and stays).
Each clip gets the session's task id and an instruction made from its brief.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from annotate.motion import runs, split_at_dips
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
    arms = [sig.arms[s] for s in _considered_arms(sig)]
    if sig.n < 2 or not arms:
        return []
    valid = np.logical_and.reduce([a.valid for a in arms])
    activity = np.max([a.activity_mps for a in arms], axis=0)
    grip = np.max([np.abs(a.width_rate_mps) for a in arms], axis=0)
    active = ((activity > params.moving_mps) | (grip > params.grip_rate_mps)) & valid
    gap_frames = sig.frames(params.gap_s)
    pieces, start = [], 0
    for a, b in runs(~valid, gap_frames):
        pieces.append((start, a))
        start = b
    pieces.append((start, sig.n))
    clips = []
    for lo, hi in pieces:
        act = runs(active[lo:hi], sig.frames(params.min_stroke_s))
        if not act:
            continue
        groups = [[act[0]]]
        for r in act[1:]:
            if r[0] - groups[-1][-1][1] >= sig.frames(params.idle_s):
                groups.append([r])
            else:
                groups[-1].append(r)
        for g in groups:
            s, e = g[0][0] + lo, g[-1][1] + lo
            if e == sig.n and hi == sig.n:
                # Still moving at the last frame: a stroke that began less than leave_max_s before
                # is the hand leaving; cut at the speed minimum where it began.
                dips = split_at_dips(activity, g[-1][0] + lo, e, params)
                begun = dips[-1] if dips else g[-1][0] + lo
                if e - begun <= sig.frames(params.leave_max_s):
                    e = begun if dips or len(g) == 1 else g[-2][1] + lo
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
