"""Do a tokenizer's training bounds cover a shard set's actions? (``umi bounds``)

A tokenizer normalises position and gripper dims with the limits of the ``stats.json`` it was trained
on (``schemas.actions.normalize``); actions outside them map outside [-1, 1], where it has never
seen data. :func:`bounds_cover` compares, per position / gripper dim (``NORMALIZED_DIMS``), the
``min``/``max`` of the data's stats (``action``, and ``val_action`` when present, ``shard_format_v1``)
with the trained ones, ``tol`` of slack in metres. Rotation dims are not normalised, so not compared;
both must say rotation ``identity``.

:func:`chunk_range` applies the same limits per chunk, with a margin (``RANGE_MARGIN_FRACTION``):
which chunks a tokenizer never saw the like of, per dim; the tokenizer clamps and flags them when
it encodes, and ``umi bounds`` reports the fraction of chunks inside per dim.

Where the stats come from (:func:`load_stats`): a ``stats.json`` file; a shard folder holding one;
a tokenizer checkpoint folder whose ``config.json`` has the key ``"stats"`` (the stats.json document
it was trained with); or such a ``config.json`` itself. Either way it is read as a
:class:`schemas.stats.StatsDocument`.
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from schemas._fields import read_json_object
from schemas.actions import ACTION_DIM, GRIPPER_DIMS, NORMALIZED_DIMS, POS_DIMS
from schemas.problems import Problem
from schemas.stats import STATS_FILE, ActionStats, StatsDocument, StatsError

__all__ = [
    "DEFAULT_TOL",
    "RANGE_MARGIN_FRACTION",
    "MAX_OUT_OF_RANGE_FRACTION",
    "RangeCheck",
    "StatsError",
    "load_stats",
    "bounds_cover",
    "dim_name",
    "allowed_range",
    "chunk_range",
]

DEFAULT_TOL = 1e-4  # 0.1 mm: float32 storage and JSON round trips stay far below it

CONFIG_FILE = "config.json"


def dim_name(d: int) -> str:
    """``0`` -> ``"right.pos.x"``, ``19`` -> ``"left.gripper"``."""
    arm = "right" if d < 10 else "left"
    i = d % 10
    if d in POS_DIMS:
        return f"{arm}.pos.{'xyz'[i]}"
    if d in GRIPPER_DIMS:
        return f"{arm}.gripper"
    return f"{arm}.rot6d[{i - 3}]"


def load_stats(source: str | PathLike[str]) -> tuple[StatsDocument, Path]:
    """(the stats document, the file it came from) for any source in the module docstring."""
    p = Path(source)
    if p.is_dir():
        if (p / CONFIG_FILE).is_file():
            p = p / CONFIG_FILE
        elif (p / STATS_FILE).is_file():
            p = p / STATS_FILE
        else:
            raise StatsError(f"{source}: has neither {CONFIG_FILE} (tokenizer) nor {STATS_FILE}")
    doc = read_json_object(p, StatsError, "stats")
    if not isinstance(doc, dict):
        raise StatsError(f"{p}: expected a JSON object")
    if "action" not in doc and isinstance(doc.get("stats"), dict):
        doc = doc["stats"]
    if not isinstance(doc.get("action"), dict):
        raise StatsError(f"{p}: no 'action' statistics (nor a 'stats' object holding them)")
    return StatsDocument.from_json(doc, p), p


def bounds_cover(
    trained_stats: StatsDocument,
    data_stats: StatsDocument,
    tol: float = DEFAULT_TOL,
    file: str = "",
) -> list[Problem]:
    """Every position / gripper dim where the data leaves the trained limits by more than ``tol``.

    Empty when covered. ``file`` names the data's stats in each :class:`Problem`.
    """
    lo, hi = trained_stats.action.min, trained_stats.action.max
    problems = []
    parts: list[tuple[str, ActionStats | None]] = [
        ("action", data_stats.action),
        ("val_action", data_stats.val_action),
    ]
    for part, data in parts:
        if data is None:
            continue
        for d in NORMALIZED_DIMS:
            name = f"dim {d} ({dim_name(d)})"
            if data.min[d] < lo[d] - tol:
                problems.append(
                    Problem(
                        file,
                        name,
                        f"{part}.min",
                        f"data min {data.min[d]:.6g} is below the trained min {lo[d]:.6g}",
                    )
                )
            if data.max[d] > hi[d] + tol:
                problems.append(
                    Problem(
                        file,
                        name,
                        f"{part}.max",
                        f"data max {data.max[d]:.6g} is above the trained max {hi[d]:.6g}",
                    )
                )
    t_rot = trained_stats.normalization.rotation
    d_rot = data_stats.normalization.rotation
    if t_rot != d_rot:
        problems.append(
            Problem(
                file,
                "normalization",
                "rotation",
                f"trained with rotation {t_rot!r}, data uses {d_rot!r}",
            )
        )
    return problems


# --- Per chunk: is it inside the trained bounds? (the tokenizer's encode, `umi bounds`) ---------

# A chunk counts as inside when every position / gripper value lies within the trained
# [min, max] widened on each side by this fraction of the dim's trained range, plus DEFAULT_TOL.
# Why 5 %: the stats' min/max are the extremes of the training chunks, so held-out chunks of the
# very motion trained on step a little past them: in benchmarks/tokenizer.py, 3 % of the
# simulator's held-out chunks lie past [min, max], all by under 5 % of the range (5.3 mm against
# 0.92 mm inside). With no margin, encoding the tokenizer's own held-out split would be refused
# (3 % > MAX_OUT_OF_RANGE_FRACTION); with 5 % none of it is flagged, while real VIVE chunks past
# by more reconstruct 10-150x worse than inside (12-57 mm past by 5-25 %, 17-153 mm beyond).
# A flat dim (an absent arm, a gripper never moved) has range 0, so only DEFAULT_TOL: the
# tokenizer standardises every dim, and any motion in a dim it never saw move is far outside.
RANGE_MARGIN_FRACTION = 0.05
# Above this fraction of chunks outside, `umi tokenizer encode` / `umi shard --tokenizer` refuse
# (unless --allow-out-of-range) and `umi bounds` fails: one chunk in a hundred decoding to its
# clamped self is as much as a policy should be trained on unasked.
MAX_OUT_OF_RANGE_FRACTION = 0.01


@dataclass(frozen=True)
class RangeCheck:
    """Which chunks leave the trained bounds, and by how much (``chunk_range``)."""

    lo: np.ndarray  # (20,) allowed minimum per dim (trained min - margin); -inf on rotation dims
    hi: np.ndarray  # (20,) allowed maximum
    outside: np.ndarray  # (N, 20) bool: the chunk leaves the allowed range in that dim
    # (N,) the largest excursion past the trained [min, max] as a fraction of the dim's range
    # (0 inside; a flat dim's excursion counts in units of DEFAULT_TOL)
    excess: np.ndarray
    margin_fraction: float

    @property
    def in_range(self) -> np.ndarray:
        """(N,) bool: inside in every dim."""
        return np.asarray(~self.outside.any(axis=1))

    @property
    def out_of_range(self) -> int:
        return int((~self.in_range).sum())

    @property
    def fraction_out(self) -> float:
        n = len(self.outside)
        return self.out_of_range / n if n else 0.0

    def by_dim(self) -> dict[str, int]:
        """``{dim name: chunks outside in that dim}``, position / gripper dims only."""
        counts = self.outside.sum(axis=0)
        return {dim_name(d): int(counts[d]) for d in NORMALIZED_DIMS}

    def coverage(self) -> dict[str, float]:
        """``{dim name: fraction of chunks inside in that dim}`` (1.0 with no chunks)."""
        n = len(self.outside)
        counts = self.outside.sum(axis=0)
        return {dim_name(d): 1.0 - int(counts[d]) / n if n else 1.0 for d in NORMALIZED_DIMS}

    def clamp(self, chunks: np.ndarray) -> np.ndarray:
        """``chunks`` (N, 24, 20) with every value moved into the allowed range (a copy)."""
        return np.asarray(
            np.clip(chunks, self.lo.astype(chunks.dtype), self.hi.astype(chunks.dtype))
        )


def allowed_range(
    trained: StatsDocument, margin_fraction: float = RANGE_MARGIN_FRACTION
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(lo, hi, span)`` per dim: the trained limits widened by the margin; rotation unbounded."""
    tmin = np.asarray(trained.action.min, dtype=np.float64)
    tmax = np.asarray(trained.action.max, dtype=np.float64)
    lo = np.full(ACTION_DIM, -np.inf)
    hi = np.full(ACTION_DIM, np.inf)
    span = np.ones(ACTION_DIM)
    dims = list(NORMALIZED_DIMS)
    rng = tmax[dims] - tmin[dims]
    slack = margin_fraction * rng + DEFAULT_TOL
    lo[dims] = tmin[dims] - slack
    hi[dims] = tmax[dims] + slack
    span[dims] = np.where(rng > DEFAULT_TOL, rng, DEFAULT_TOL)
    return lo, hi, span


def chunk_range(
    chunks: np.ndarray, trained: StatsDocument, margin_fraction: float = RANGE_MARGIN_FRACTION
) -> RangeCheck:
    """Per chunk ``(N, 24, 20)`` (raw actions) and dim: inside the trained bounds or not."""
    a = np.asarray(chunks, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    lo, hi, span = allowed_range(trained, margin_fraction)
    if len(a) == 0:
        empty = np.zeros((0, ACTION_DIM), bool)
        return RangeCheck(lo, hi, empty, np.zeros(0), margin_fraction)
    amin, amax = a.min(axis=1), a.max(axis=1)  # (N, 20)
    outside = (amin < lo) | (amax > hi)
    tmin = np.asarray(trained.action.min, dtype=np.float64)
    tmax = np.asarray(trained.action.max, dtype=np.float64)
    dims = list(NORMALIZED_DIMS)
    over = np.maximum(tmin[dims] - amin[:, dims], amax[:, dims] - tmax[dims]).clip(min=0.0)
    excess = (over / span[dims]).max(axis=1)
    outside[:, [d for d in range(ACTION_DIM) if d not in NORMALIZED_DIMS]] = False
    return RangeCheck(lo, hi, outside, excess, margin_fraction)
