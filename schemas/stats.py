"""``stats.json``, the action normaliser statistics, as one typed record (``shard_format_v1.md``).

``umi shard`` writes it beside the shards (from the training split, streamed: ``shard.stats``);
the tokenizer builds one from in-memory chunks when trained on episodes
(:meth:`StatsDocument.of_chunks`) and keeps the one it was trained with in its checkpoint's
``config.json`` (key ``stats``); ``umi bounds`` compares two (``schemas.action_bounds``). All of
them read and write it through :class:`StatsDocument`, so the keys, the version and the checks
have this one home.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from schemas._fields import Fields, read_json_object
from schemas.actions import ACTION_DIM, compute_action_stats
from schemas.errors import UserError
from schemas.versioning import SHARD, SchemaVersionError, check_version

__all__ = [
    "STATS_FILE",
    "StatsError",
    "ActionStats",
    "Normalization",
    "StatsDocument",
    "read_stats",
]

STATS_FILE = "stats.json"

JSONDict = dict[str, object]


class StatsError(UserError, ValueError):
    """A stats document that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class ActionStats:
    """Per-dim statistics of actions, pooled over every step of every chunk (20 values each)."""

    count: int  # (sample, step) rows pooled
    min: tuple[float, ...]  # what schemas.actions.normalize maps to -1
    max: tuple[float, ...]  # ... and to +1
    mean: tuple[float, ...]
    std: tuple[float, ...]  # population std
    q01: tuple[float, ...] | None = None  # 1st / 99th percentiles, for clipped limits
    q99: tuple[float, ...] | None = None

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "count": self.count,
            "min": list(self.min),
            "max": list(self.max),
            "mean": list(self.mean),
            "std": list(self.std),
        }
        if self.q01 is not None:
            doc["q01"] = list(self.q01)
        if self.q99 is not None:
            doc["q99"] = list(self.q99)
        return doc

    @classmethod
    def from_json(
        cls, doc: object, file: str | PathLike[str] = "", where: str = "action"
    ) -> ActionStats:
        f = Fields(doc, file, StatsError, where)
        q01, q99 = (f.numbers(k, ACTION_DIM) if f.has(k) else None for k in ("q01", "q99"))
        return cls(
            count=f.integer("count"),
            min=f.numbers("min", ACTION_DIM),
            max=f.numbers("max", ACTION_DIM),
            mean=f.numbers("mean", ACTION_DIM),
            std=f.numbers("std", ACTION_DIM),
            q01=q01,
            q99=q99,
        )

    @classmethod
    def of(cls, doc: dict[str, object]) -> ActionStats:
        """From ``schemas.actions``' result dict (``compute_action_stats``, the accumulator)."""
        return cls.from_json(doc, "(computed)")


@dataclass(frozen=True)
class Normalization:
    """How the tokenizer and RDT2 normalise each kind of action dim."""

    position: str = "minmax"
    gripper: str = "minmax"
    rotation: str = "identity"  # rot6d passes through
    range: tuple[float, float] = (-1, 1)  # ints, as written since v1

    def to_json(self) -> JSONDict:
        return {
            "position": self.position,
            "gripper": self.gripper,
            "rotation": self.rotation,
            "range": list(self.range),
        }

    @classmethod
    def from_json(cls, doc: object, file: str | PathLike[str] = "") -> Normalization:
        f = Fields(doc, file, StatsError, "normalization")
        lo, hi = f.numbers("range", 2)
        return cls(f.text("position"), f.text("gripper"), f.text("rotation"), (lo, hi))


@dataclass(frozen=True)
class StatsDocument:
    """stats.json: ``action`` from the training split; ``val_action`` (ours) from validation."""

    action: ActionStats
    episodes: tuple[str, ...]  # the episodes ``action`` comes from (the training split)
    val_action: ActionStats | None = None
    normalization: Normalization = field(default_factory=Normalization)
    schema_version: str = SHARD

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "schema_version": self.schema_version,
            "action": self.action.to_json(),
            "normalization": self.normalization.to_json(),
            "episodes": list(self.episodes),
        }
        if self.val_action is not None:
            doc["val_action"] = self.val_action.to_json()
        return doc

    @classmethod
    def from_json(cls, doc: object, file: str | PathLike[str] = "") -> StatsDocument:
        """Checked: version (any 1.x), 20 finite numbers per statistic, the normalisation."""
        f = Fields(doc, file, StatsError)
        try:
            check_version(f.get("schema_version", None), SHARD, file, "stats")
        except SchemaVersionError as exc:
            raise StatsError(str(exc)) from None
        val = f.get("val_action", None)
        return cls(
            action=ActionStats.from_json(f.get("action"), file),
            episodes=f.texts("episodes", []),
            val_action=None if val is None else ActionStats.from_json(val, file, "val_action"),
            normalization=Normalization.from_json(f.get("normalization"), file),
            schema_version=f.text("schema_version"),
        )

    @classmethod
    def of_chunks(cls, chunks: np.ndarray, episodes: Sequence[str]) -> StatsDocument:
        """The stats of in-memory raw chunks (exact quantiles) of the training ``episodes``."""
        return cls(ActionStats.of(compute_action_stats(chunks)), tuple(episodes))


def read_stats(path: str | PathLike[str]) -> StatsDocument:
    """A stats.json file, checked; :class:`StatsError` naming the file (and field) otherwise."""
    return StatsDocument.from_json(read_json_object(path, StatsError, STATS_FILE), Path(path))
