"""Cut a session's frames into episodes: operator START..STOP spans, split at invalid spans.

Works on the primary camera's frame grid (index = position in the paired frame list). Every frame
ends up in exactly one place: an episode, or a drop reason. UMI's rules (``schemas/external_v1.md``
section 2): split at invalid spans, drop episodes shorter than 24 frames, report every drop.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

MIN_EPISODE_FRAMES = 24


@dataclass(frozen=True)
class Episode:
    index: int  # 0-based, in time order, over the kept episodes of the session
    start: int  # first frame (inclusive)
    stop: int  # last frame + 1

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass
class EpisodePlan:
    episodes: list[Episode]
    fate: np.ndarray  # per frame: "" when in an episode, else the drop reason
    notes: list[str] = field(default_factory=list)

    @property
    def drops(self) -> Counter:
        return Counter(self.fate[self.fate != ""].tolist())


def operator_spans(t_ns: np.ndarray, events: list[tuple[int, str]]) -> tuple[np.ndarray, list[str]]:
    """Per frame: the operator span it falls in (0, 1, ...), -1 outside any, -2 in an aborted one.

    A START opens a span; STOP closes it; ABORT closes and discards it. A START while open closes
    the open span first (a missed STOP), and a STOP or ABORT with none open is ignored; each such
    oddity is noted. Without any events the whole session is one span.
    """
    label = np.full(len(t_ns), -1, dtype=np.int64)
    notes: list[str] = []
    if not events:
        label[:] = 0
        return label, ["no operator events: the whole session is one span"]
    open_at: int | None = None
    span = 0
    for t, name in sorted(events):
        if name == "START":
            if open_at is not None:
                notes.append(f"START at {t} ns while a span was open: closed it there")
                label[(t_ns >= open_at) & (t_ns < t)] = span
                span += 1
            open_at = t
        elif open_at is None:
            notes.append(f"{name} at {t} ns with no open span: ignored")
        else:
            inside = (t_ns >= open_at) & (t_ns <= t)
            label[inside] = span if name == "STOP" else -2
            span += name == "STOP"
            open_at = None
    if open_at is not None:
        notes.append("the last START has no STOP: the span runs to the end of the recording")
        label[t_ns >= open_at] = span
    return label, notes


def plan_episodes(
    t_ns: np.ndarray,
    valid: np.ndarray,
    events: list[tuple[int, str]],
    min_frames: int = MIN_EPISODE_FRAMES,
) -> EpisodePlan:
    """Episodes over frames with times ``t_ns`` where ``valid`` (pose and width usable) holds."""
    spans, notes = operator_spans(t_ns, events)
    fate = np.full(len(t_ns), "", dtype=object)
    fate[spans == -1] = "outside_operator_episode"
    fate[spans == -2] = "aborted_by_operator"
    plan = EpisodePlan(episodes=[], fate=fate, notes=notes)
    for span in np.unique(spans[spans >= 0]):
        idx = np.flatnonzero(spans == span)
        ok = valid[idx]
        fate[idx[~ok]] = "invalid_pose_or_width"
        # Runs of valid frames inside the span become episodes.
        edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            start, stop = int(idx[a]), int(idx[b - 1]) + 1
            if stop - start < min_frames:
                fate[start:stop] = "short_episode"
            else:
                plan.episodes.append(Episode(len(plan.episodes), start, stop))
    return plan
