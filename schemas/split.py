"""The train/validation split of episodes: one rule, for the shards and for the tokenizer.

Splits are by episode, never by chunk or frame, and a function of the episode ids and ``seed``
only (so reproducible, and independent of the order the episodes were found in):

- validation: the ``round(val_fraction * n)`` episodes (at least 1 when ``val_fraction > 0`` and
  there are 2 or more, never all) with the smallest ``sha256(f"{seed}:split:{episode_id}")``;
- within a split, episodes in order of ``sha256(f"{seed}:order:{episode_id}")``: the seeded
  shuffle ``umi shard`` writes them in (a consumer that only needs membership ignores the order).

``umi shard`` records the split it wrote in ``manifest.json`` (``splits``); whoever reads shards
takes it from there rather than computing it again, so the two never disagree.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["SPLITS", "TRAIN", "VAL", "EpisodeSplit", "assign_split"]

TRAIN = "train"
VAL = "val"
SPLITS = (TRAIN, VAL)  # in the order they are written


@dataclass(frozen=True)
class EpisodeSplit:
    """Episode ids of each split, in write order (the seeded shuffle)."""

    train: tuple[str, ...]
    val: tuple[str, ...]

    def episodes(self, split: str) -> tuple[str, ...]:
        if split == TRAIN:
            return self.train
        if split == VAL:
            return self.val
        raise ValueError(f"unknown split {split!r} (expected one of {', '.join(SPLITS)})")


def _rank(seed: int, what: str, episode_id: str) -> str:
    return hashlib.sha256(f"{seed}:{what}:{episode_id}".encode()).hexdigest()


def assign_split(episode_ids: Iterable[str], val_fraction: float, seed: int) -> EpisodeSplit:
    """The split of ``episode_ids`` (duplicates count once) by the rule in the module docstring."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val fraction must be in [0, 1), got {val_fraction}")
    ids = sorted(set(episode_ids))
    n_val = 0
    if val_fraction > 0 and len(ids) >= 2:
        n_val = min(max(1, round(val_fraction * len(ids))), len(ids) - 1)
    val = set(sorted(ids, key=lambda e: _rank(seed, "split", e))[:n_val])
    order = sorted(ids, key=lambda e: _rank(seed, "order", e))
    return EpisodeSplit(
        train=tuple(e for e in order if e not in val),
        val=tuple(e for e in order if e in val),
    )
