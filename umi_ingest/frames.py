"""Which video frames have a trustworthy time, and which frames of two cameras belong together.

Every frame a camera exposed is counted once: lost on the rig (frame-counter gaps), in the video
without a timestamp row, a timestamp row without a video frame, a row whose frame counter its
neighbours and its device time contradict (``bad_counter``: one frame, not a counter jump's worth
of lost ones), a timestamp that goes back in time, or usable. A row inserted between two
consecutive frames is no frame at all (``schemas.timestamp_rows``) and is only reported.
The usable ones carry their exposure time on the host clock.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from schemas.raw_logs import CameraTimestamps
from umi_ingest.clock import ClockAlignment


@dataclass
class UsableFrames:
    video_index: np.ndarray  # int64 (N,), strictly increasing
    t_ns: np.ndarray  # int64 (N,), exposure on the host clock, strictly increasing
    frames_in: int
    drops: Counter

    def __len__(self) -> int:
        return len(self.video_index)


def usable_frames(ts: CameraTimestamps, clock: ClockAlignment, n_video: int) -> UsableFrames:
    n = max(n_video, ts.n_data_rows)
    t_of = np.full(n, -1, dtype=np.int64)
    t_of[clock.frame_index] = clock.t_exposure_host_ns
    has_row = np.zeros(n, dtype=bool)
    has_row[clock.frame_index] = True
    has_video = np.arange(n) < n_video
    bad = ts.out_of_order_frames(n)
    bad_counter = ts.bad_counter_frames(n)
    drops: Counter[str] = Counter()
    drops["lost_on_rig"] = ts.n_lost_frames
    drops["no_timestamp_row"] = int(np.sum(has_video & ~has_row))
    drops["no_video_frame"] = int(np.sum(~has_video))
    drops["bad_counter"] = int(np.sum(has_video & has_row & bad_counter))
    ok = has_video & has_row & ~bad & ~bad_counter
    drops["timestamp_out_of_order"] = int(np.sum(has_video & has_row & bad & ~bad_counter))
    idx = np.flatnonzero(ok)
    t = t_of[idx]
    # Exposure times must rise; anything else is a bad stamp the flags above did not catch.
    rising = np.r_[True, np.diff(t) > 0]
    while not rising.all():
        drops["timestamp_out_of_order"] += int(np.sum(~rising))
        idx, t = idx[rising], t[rising]
        rising = np.r_[True, np.diff(t) > 0]
    return UsableFrames(idx, t, n + ts.n_lost_frames, +drops)


def pair_frames(t_primary: np.ndarray, t_other: np.ndarray, max_dt_ns: int) -> np.ndarray:
    """For each primary frame the index of the other camera's frame nearest in time (within
    ``max_dt_ns``), or -1; each other frame is used at most once (the nearer claim wins)."""
    partner = np.full(len(t_primary), -1, dtype=np.int64)
    if len(t_other) == 0 or len(t_primary) == 0:
        return partner
    j = np.clip(np.searchsorted(t_other, t_primary), 1, len(t_other) - 1)
    left, right = t_other[j - 1], t_other[j]
    nearest = np.where(np.abs(t_primary - left) <= np.abs(right - t_primary), j - 1, j)
    nearest = np.where(len(t_other) == 1, 0, nearest)
    dt = np.abs(t_other[nearest] - t_primary)
    ok = dt <= max_dt_ns
    # Resolve double claims: keep the closest primary per other frame.
    order = np.lexsort((dt, nearest))
    seen: set[int] = set()
    for i in order:
        if ok[i] and int(nearest[i]) not in seen:
            seen.add(int(nearest[i]))
            partner[i] = nearest[i]
    return partner
