"""``umi bounds`` per chunk: the fraction of a shard set's action chunks inside a tokenizer's bounds.

The stats comparison (``schemas.action_bounds.bounds_cover``) says pass or fail from the extremes
alone; one wild chunk fails a whole set. Here every shard's ``action.npy`` members are read and
each chunk is checked with the tokenizer's own per-chunk rule (``chunk_range``: trained min/max
widened by ``RANGE_MARGIN_FRACTION``), so the report says, per dim, what share of the chunks the
tokenizer will encode unclamped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.action_bounds import RANGE_MARGIN_FRACTION, RangeCheck, chunk_range
from schemas.errors import UserError
from schemas.shard_format import ACTION_SHAPE, SHARD_GLOB, read_action
from schemas.shard_tar import iter_samples
from schemas.stats import StatsDocument

__all__ = ["ChunkCoverage", "chunk_coverage", "shard_actions"]


@dataclass(frozen=True)
class ChunkCoverage:
    shards: int
    check: RangeCheck  # per chunk and dim

    @property
    def chunks(self) -> int:
        return len(self.check.outside)


def shard_actions(shards_dir: Path) -> tuple[int, np.ndarray]:
    """``(shards, actions (N, 24, 20))`` of every ``shard-*.tar`` in the folder and its splits."""
    paths = sorted(shards_dir.glob(SHARD_GLOB))
    for sub in sorted(p for p in shards_dir.iterdir() if p.is_dir()):
        paths += sorted(sub.glob(SHARD_GLOB))
    actions = []
    for path in paths:
        actions += [read_action(s, str(path), UserError) for s in iter_samples(path)]
    return len(paths), (np.stack(actions) if actions else np.empty((0, *ACTION_SHAPE)))


def chunk_coverage(
    trained: StatsDocument, shards_dir: Path, margin_fraction: float = RANGE_MARGIN_FRACTION
) -> ChunkCoverage | None:
    """Per-chunk coverage of a shard folder's actions; None for a folder without shards."""
    n, actions = shard_actions(shards_dir)
    if n == 0:
        return None
    return ChunkCoverage(n, chunk_range(actions, trained, margin_fraction))
