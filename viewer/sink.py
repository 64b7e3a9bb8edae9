"""Where logged data goes, and the account of what went there.

:class:`Sink` wraps one ``rr.RecordingStream`` (never the global one, so several recordings can be
built in one process) and counts the rows sent per entity, which is the summary ``save_rrd``
returns and what the tests check against the .rrd read back. It also keeps the list of things
that were *not* logged, with their reasons ("nothing dropped silently").

Timelines, stated once:

- ``time``: a duration since the recording's reference instant ``t0_ns`` (the first episode frame,
  the earliest raw sample of a session). Episode frames sit at their exposure time on the host
  clock minus ``t0_ns``; video lead-in messages before frame 0 get negative times.
- ``frame``: the episode frame index ``k`` (``mcap_episode_v1.md``); only on per-frame rows.
- ``sample``: the running sample index over a shard folder, in file order.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence

import numpy as np
import rerun as rr

__all__ = ["Sink", "TIME", "FRAME", "SAMPLE", "GREEN", "RED", "ORANGE", "GREY", "BLUE"]

TIME = "time"
FRAME = "frame"
SAMPLE = "sample"

GREEN = (40, 200, 80, 255)
RED = (230, 40, 40, 255)
ORANGE = (255, 150, 0, 255)
GREY = (150, 150, 150, 255)
BLUE = (60, 130, 255, 255)


class Sink:
    """One recording being written, with a per-entity row count and a list of dropped items."""

    def __init__(self, rec: rr.RecordingStream, t0_ns: int = 0):
        self.rec = rec
        self.t0_ns = int(t0_ns)
        self.rows: Counter[str] = Counter()  # temporal rows per entity
        self.static_entities: set[str] = set()
        self.dropped: Counter[str] = Counter()  # "what: reason" -> count
        self.notes: list[str] = []
        self.failed: list[str] = []  # inputs not shown at all, each with why

    # --- indexes --------------------------------------------------------------------------

    def time(self, t_ns: np.ndarray) -> rr.TimeColumn:
        d = np.asarray(t_ns, dtype=np.int64) - self.t0_ns
        return rr.TimeColumn(TIME, duration=d.astype("timedelta64[ns]"))

    def frame_indexes(self, t_ns: np.ndarray, frames: np.ndarray) -> list[rr.TimeColumn]:
        """Both episode timelines for per-frame rows."""
        return [self.time(t_ns), rr.TimeColumn(FRAME, sequence=np.asarray(frames, np.int64))]

    # --- sending --------------------------------------------------------------------------

    def columns(
        self, entity: str, indexes: Sequence[rr.TimeColumn], columns: Iterable, n: int
    ) -> None:
        """``send_columns`` of ``n`` rows (nothing is sent for ``n == 0``)."""
        if n == 0:
            return
        self.rec.send_columns(entity, indexes=indexes, columns=columns)
        self.rows[entity] += int(n)

    def static(self, entity: str, *archetypes) -> None:
        self.rec.log(entity, *archetypes, static=True)
        self.static_entities.add(entity)

    def drop(self, what: str, reason: str, n: int = 1) -> None:
        if n:
            self.dropped[f"{what}: {reason}"] += int(n)

    def note(self, text: str) -> None:
        self.notes.append(text)

    def fail(self, reason: str) -> None:
        """A whole input (a shard) that could not be read: shown as failed, exit code 1."""
        self.failed.append(reason)
