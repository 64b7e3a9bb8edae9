"""Do a tokenizer's training bounds cover a shard set's actions? (``umi bounds``)

A tokenizer normalises position and gripper dims with the limits of the ``stats.json`` it was trained
on (``schemas.actions.normalize``); actions outside them map outside [-1, 1], where it has never
seen data. :func:`bounds_cover` compares, per position / gripper dim (``NORMALIZED_DIMS``), the
``min``/``max`` of the data's stats (``action``, and ``val_action`` when present, ``shard_format_v1``)
with the trained ones, ``tol`` of slack in metres. Rotation dims are not normalised, so not compared;
both must say rotation ``identity``.

Where the stats come from (:func:`load_stats`): a ``stats.json`` file; a shard folder holding one;
a tokenizer checkpoint folder whose ``config.json`` has the key ``"stats"`` (the stats.json document
it was trained with); or such a ``config.json`` itself.
"""

from __future__ import annotations

import json
from os import PathLike
from pathlib import Path
from typing import Any

from schemas.actions import ACTION_DIM, GRIPPER_DIMS, NORMALIZED_DIMS, POS_DIMS
from schemas.problems import Problem

__all__ = ["DEFAULT_TOL", "StatsError", "load_stats", "bounds_cover", "dim_name"]

DEFAULT_TOL = 1e-4  # 0.1 mm: float32 storage and JSON round trips stay far below it

STATS_FILE = "stats.json"
CONFIG_FILE = "config.json"


class StatsError(ValueError):
    """A stats source that cannot be read; the message names the file."""


def dim_name(d: int) -> str:
    """``0`` -> ``"right.pos.x"``, ``19`` -> ``"left.gripper"``."""
    arm = "right" if d < 10 else "left"
    i = d % 10
    if d in POS_DIMS:
        return f"{arm}.pos.{'xyz'[i]}"
    if d in GRIPPER_DIMS:
        return f"{arm}.gripper"
    return f"{arm}.rot6d[{i - 3}]"


def _read(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise StatsError(f"{path}: cannot read: {exc}") from None
    except ValueError as exc:
        raise StatsError(f"{path}: not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise StatsError(f"{path}: expected a JSON object")
    return doc


def load_stats(source: str | PathLike[str]) -> tuple[dict[str, Any], Path]:
    """(the stats.json document, the file it came from) for any source in the module docstring."""
    p = Path(source)
    if p.is_dir():
        if (p / CONFIG_FILE).is_file():
            p = p / CONFIG_FILE
        elif (p / STATS_FILE).is_file():
            p = p / STATS_FILE
        else:
            raise StatsError(f"{source}: has neither {CONFIG_FILE} (tokenizer) nor {STATS_FILE}")
    doc = _read(p)
    if "action" not in doc and isinstance(doc.get("stats"), dict):
        doc = doc["stats"]
    action = doc.get("action")
    if not isinstance(action, dict):
        raise StatsError(f"{p}: no 'action' statistics (nor a 'stats' object holding them)")
    for key in ("min", "max"):
        v = action.get(key)
        if not isinstance(v, list) or len(v) != ACTION_DIM:
            raise StatsError(f"{p}: field 'action.{key}' must be a list of {ACTION_DIM} numbers")
    return doc, p


def bounds_cover(
    trained_stats: dict[str, Any],
    data_stats: dict[str, Any],
    tol: float = DEFAULT_TOL,
    file: str = "",
) -> list[Problem]:
    """Every position / gripper dim where the data leaves the trained limits by more than ``tol``.

    Empty when covered. ``file`` names the data's stats in each :class:`Problem`.
    """
    lo, hi = trained_stats["action"]["min"], trained_stats["action"]["max"]
    problems = []
    for part in ("action", "val_action"):
        data = data_stats.get(part)
        if not isinstance(data, dict):
            continue
        for d in NORMALIZED_DIMS:
            name = f"dim {d} ({dim_name(d)})"
            if data["min"][d] < lo[d] - tol:
                problems.append(
                    Problem(
                        file,
                        name,
                        f"{part}.min",
                        f"data min {data['min'][d]:.6g} is below the trained min {lo[d]:.6g}",
                    )
                )
            if data["max"][d] > hi[d] + tol:
                problems.append(
                    Problem(
                        file,
                        name,
                        f"{part}.max",
                        f"data max {data['max'][d]:.6g} is above the trained max {hi[d]:.6g}",
                    )
                )
    t_rot = trained_stats.get("normalization", {}).get("rotation", "identity")
    d_rot = data_stats.get("normalization", {}).get("rotation", "identity")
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
