"""``stats.json``: normaliser statistics of the written actions, in bounded memory.

Pooled over every step of every chunk (``schemas.actions`` conventions). count / min / max / mean /
std are exact (``ActionStatsAccumulator``); q01 / q99 come from a second pass that fills a
:data:`HIST_BINS`-bin histogram per dim between the exact min and max, so they are within
``(max - min) / HIST_BINS`` of ``np.quantile``'s (linear) value (each order statistic is placed
within its bin, then interpolated as numpy does), and memory does not grow with data. The
document itself is ``schemas.stats.StatsDocument``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from schemas.actions import ACTION_DIM, ActionStatsAccumulator
from schemas.stats import ActionStats, StatsDocument

__all__ = ["HIST_BINS", "action_stats", "stats_document"]

HIST_BINS = 1 << 16


def _quantiles(
    chunks: Callable[[], Iterable[np.ndarray]], lo: np.ndarray, hi: np.ndarray, qs
) -> list[list[float]]:
    counts = np.zeros((ACTION_DIM, HIST_BINS), np.int64)
    span = np.where(hi > lo, hi - lo, 1.0)
    for a in chunks():
        x = np.asarray(a, np.float64).reshape(-1, ACTION_DIM)
        b = np.clip(((x - lo) / span * HIST_BINS).astype(np.int64), 0, HIST_BINS - 1)
        for d in range(ACTION_DIM):
            counts[d] += np.bincount(b[:, d], minlength=HIST_BINS)
    cum = np.cumsum(counts, axis=1)
    total = cum[:, -1]

    def order_stat(d: int, k: int) -> float:
        """The k-th smallest value of dim d (0-based), to within its bin."""
        i = int(np.searchsorted(cum[d], k, side="right"))
        before = cum[d, i - 1] if i else 0
        return float(lo[d] + (i + (k - before + 0.5) / counts[d, i]) / HIST_BINS * span[d])

    out = []
    for q in qs:
        vals = []
        for d in range(ACTION_DIM):
            rank = q * (total[d] - 1)  # np.quantile's default (linear) rank, 0-based
            k = int(np.floor(rank))
            v0, v1 = order_stat(d, k), order_stat(d, min(k + 1, int(total[d]) - 1))
            vals.append(min(max(v0 + (rank - k) * (v1 - v0), lo[d]), hi[d]))
        out.append(vals)
    return out


def action_stats(chunks: Callable[[], Iterable[np.ndarray]]) -> ActionStats | None:
    """The ``action`` object of stats.json for the chunks ``chunks()`` yields (called twice).

    None when there are no chunks.
    """
    acc = ActionStatsAccumulator()
    for a in chunks():
        if len(a):
            acc.update(a)
    if acc.count == 0:
        return None
    stats = acc.result()
    lo, hi = np.asarray(stats["min"]), np.asarray(stats["max"])
    stats["q01"], stats["q99"] = _quantiles(chunks, lo, hi, (0.01, 0.99))
    return ActionStats.of(stats)


def stats_document(
    train: ActionStats | None, val: ActionStats | None, episodes: list[str]
) -> StatsDocument | None:
    """stats.json: ``action`` from the training split; ``val_action`` (ours) from validation.

    None when the training split has no actions (then there is no stats.json).
    """
    if train is None:
        return None
    return StatsDocument(action=train, episodes=tuple(episodes), val_action=val)
