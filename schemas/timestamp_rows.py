"""Which rows of a camera timestamps file stand for a video frame, and which counters are bad.

Row ``i`` of the file is video frame ``i`` (``raw_session_v1.md``), with two kinds of damage that a
frame counter and the camera's own clock reveal together (``device_time_ns`` steps by one frame
period per frame, lost frames included):

- *Inserted row* (not a frame): across it, the rows before and after step the counter by exactly
  1 and the device clock by one period, so no frame is missing between them for it to be; and its
  own counter repeats the previous row's or lies outside the counters around it (a duplicated or
  junk line, parsed or not). Counting it as a frame would shift every later row onto the wrong frame.
- *Bad counter* (a frame, its counter wrong): the rows around it agree with each other (counter
  step = device-clock step in periods) and it agrees with neither. Its counter jump is not lost
  frames; the frame is dropped once, as ``bad_counter``.

Everything else, frame-counter gaps included, is what the file says. Rows at the file's ends have
one neighbour only and are taken as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RowCheck", "check_rows"]

# Rows either side whose counters bound a genuine (e.g. swapped) row's counter.
_WINDOW = 3


@dataclass(frozen=True)
class RowCheck:
    inserted: np.ndarray  # int64: data-row positions (0-based, parsed or not) that are no frame
    bad_counter: np.ndarray  # bool (parsed rows,): a frame whose counter is wrong


def _period(counter: np.ndarray, device: np.ndarray, pos: np.ndarray) -> float | None:
    """The device clock's frame period: the median step between adjacent rows one count apart."""
    one = (np.diff(pos) == 1) & (np.diff(counter) == 1)
    steps = np.diff(device)[one]
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) >= 3 else None


def check_rows(counter: np.ndarray, device: np.ndarray, pos: np.ndarray, n_rows: int) -> RowCheck:
    """``counter``, ``device``: the parsed rows' values; ``pos``: their data-row positions
    (increasing); ``n_rows``: data rows in the file, unparsable ones included."""
    none = RowCheck(np.zeros(0, np.int64), np.zeros(len(pos), bool))
    period = _period(counter, device, pos)
    if period is None or n_rows < 3:
        return none
    at = np.full(n_rows, -1, np.int64)  # data-row position -> parsed row, or -1
    at[pos] = np.arange(len(pos))
    p = np.arange(1, n_rows - 1)
    a, b, me = at[p - 1], at[p + 1], at[p]
    both = (a >= 0) & (b >= 0)
    p, a, b, me = p[both], a[both], b[both], me[both]
    step = counter[b] - counter[a]
    # The neighbours agree with each other (else there is nothing to judge the row by).
    agree = step == np.round((device[b] - device[a]) / period)
    own = np.round((device[me] - device[a]) / period)
    judged = agree & (me >= 0)
    bad = np.zeros(len(pos), bool)
    bad[me[judged & (step > 1) & (counter[me] - counter[a] != own)]] = True
    candidates = agree & (step == 1)
    inserted: list[int] = []
    for q, m in zip(p[candidates].tolist(), me[candidates].tolist(), strict=True):
        # One row of a pair judged by each other is enough (the neighbours of the second
        # included the first).
        if (not inserted or inserted[-1] != q - 1) and (m < 0 or _stray(counter, at, q, m)):
            inserted.append(q)
    return RowCheck(np.asarray(inserted, np.int64), bad)


def _stray(counter: np.ndarray, at: np.ndarray, p: int, me: int) -> bool:
    """Whether row ``p``'s counter repeats the previous row's (a duplicated line) or lies outside
    the ones around it (a swapped row's counter lies inside: it fills the gap its partner left)."""
    c = int(counter[me])
    near = at[max(p - _WINDOW, 0) : p + _WINDOW + 1]
    around = counter[near[(near >= 0) & (near != me)]]
    return c == int(counter[at[p - 1]]) or not (around.min() <= c <= around.max())
