"""What goes in: episode files, folders of them or episode catalogs, filtered by ``--where``.

Each episode gets a catalog row (``schemas.catalog.EPISODE_COLUMNS``): from the catalog it was found
through, else from ``episodes.parquet`` beside the file, else built from the MCAP's metadata. The
filter runs on those rows.

Filter syntax (``--where``): conditions joined by commas, all of which must hold::

    pose_valid_fraction>=0.95,task_family=surface_interaction|deformable,site!=home-0007

``COLUMN OP VALUE`` with ``OP`` one of ``>= <= > < = == !=``; numeric columns compare as numbers;
``=``/``!=`` take ``|``-separated alternatives; ``qc_flags`` (a list) matches when a flag is in it
(``qc_flags!=tag_detection_below_90pct`` keeps episodes without that flag).
"""

from __future__ import annotations

import json
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import pyarrow as pa

from schemas import catalog
from schemas import mcap_format as M

__all__ = ["EpisodeInput", "InputError", "Condition", "parse_where", "find_episodes", "matches"]


class InputError(ValueError):
    """Bad usage or input (exit code 2): names the file or the filter term."""


@dataclass(frozen=True)
class EpisodeInput:
    path: Path
    episode_id: str
    row: dict  # catalog columns; values may be None when unknown


_OPS = {
    ">=": operator.ge,
    "<=": operator.le,
    "!=": operator.ne,
    "==": operator.eq,
    ">": operator.gt,
    "<": operator.lt,
    "=": operator.eq,
}
_TERM = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(>=|<=|!=|==|>|<|=)\s*(.*?)\s*$")
_NUMERIC = {
    f.name
    for f in catalog.EPISODE_COLUMNS
    if pa.types.is_integer(f.type) or pa.types.is_floating(f.type)
}
_COLUMNS = set(catalog.EPISODE_COLUMNS.names)


@dataclass(frozen=True)
class Condition:
    column: str
    op: str
    values: tuple

    def __str__(self) -> str:
        return f"{self.column}{self.op}{'|'.join(map(str, self.values))}"

    def holds(self, row: dict) -> bool:
        value = row.get(self.column)
        if value is None:
            return False  # unknown never passes a filter: the episode is reported as filtered
        if self.column == "qc_flags":
            found = any(v in value for v in self.values)
            return found if self.op in ("=", "==") else not found
        if self.op in ("=", "=="):
            return value in self.values
        if self.op == "!=":
            return value not in self.values
        return _OPS[self.op](value, self.values[0])


def parse_where(text: str | None) -> list[Condition]:
    """Parse a ``--where`` filter (module docstring); raises :class:`InputError` naming the term."""
    if not text or not text.strip():
        return []
    conditions = []
    for term in text.split(","):
        m = _TERM.match(term)
        if not m or not m.group(3):
            raise InputError(f"--where: cannot parse {term.strip()!r}: expected COLUMN OP VALUE")
        column, op, raw = m.groups()
        if column not in _COLUMNS:
            raise InputError(
                f"--where: unknown column {column!r}; known: {', '.join(sorted(_COLUMNS))}"
            )
        values = tuple(v.strip() for v in raw.split("|"))
        if column in _NUMERIC:
            try:
                values = tuple(float(v) for v in values)
            except ValueError:
                raise InputError(f"--where: {column} needs a number, got {raw!r}") from None
        elif op not in ("=", "==", "!="):
            raise InputError(f"--where: {column} is text; use = or != with it, not {op}")
        if op not in ("=", "==", "!=") and len(values) > 1:
            raise InputError(f"--where: {op} takes one value, got {raw!r}")
        conditions.append(Condition(column, op, values))
    return conditions


def matches(row: dict, conditions: list[Condition]) -> str | None:
    """None when every condition holds, else why not (for the manifest's account)."""
    for c in conditions:
        if not c.holds(row):
            return f"{c} (is {row.get(c.column)!r})"
    return None


def _row_from_metadata(path: Path) -> dict:
    info = M.read_episode_info(path)
    session = info.metadata.get(M.META_SESSION, {})
    qc = info.metadata.get(M.META_QC, {})
    row: dict = {name: None for name in catalog.EPISODE_COLUMNS.names}
    for name in catalog.EPISODE_COLUMNS.names:
        raw = session.get(name, qc.get(name))
        if raw is None:
            continue
        if name in _NUMERIC:
            try:
                row[name] = float(raw)
            except ValueError:
                pass
        elif name == "qc_flags":
            row[name] = json.loads(raw)
        else:
            row[name] = raw
    row["frames"] = row["frames"] if row["frames"] is not None else session.get("frame_count")
    row["episode_id"] = session.get("episode_id", path.stem)
    row["path"] = path.name
    return row


def _catalog_rows(path: Path) -> list[EpisodeInput]:
    try:
        rows = catalog.read_rows(path)
    except Exception as exc:  # pyarrow raises several kinds for a bad file
        raise InputError(f"{path}: not a readable episode catalog ({exc})") from None
    out = []
    for i, row in enumerate(rows):
        if not row.get("path") or not row.get("episode_id"):
            raise InputError(f"{path}: row {i}: no 'path' or 'episode_id'")
        ep = path.parent / row["path"]
        if not ep.is_file():
            raise InputError(f"{path}: row {i} ({row['episode_id']}): episode file {ep} is missing")
        out.append(EpisodeInput(ep, row["episode_id"], row))
    return out


def _mcap_input(path: Path, beside: dict[Path, dict[str, dict]]) -> EpisodeInput:
    folder = path.parent
    if folder not in beside:
        cat = folder / catalog.EPISODES_FILE
        rows = catalog.read_rows(cat) if cat.exists() else []
        beside[folder] = {r["path"]: r for r in rows if r.get("path")}
    row = beside[folder].get(path.name)
    if row is None:
        try:
            row = _row_from_metadata(path)
        except Exception as exc:
            raise InputError(f"{path}: not a readable episode MCAP ({exc})") from None
    return EpisodeInput(path, row.get("episode_id") or path.stem, row)


def find_episodes(sources: Sequence[str | PathLike]) -> list[EpisodeInput]:
    """Episodes named by ``sources`` (files, folders of ``*.mcap``, catalogs), by id, no repeats."""
    found: dict[str, EpisodeInput] = {}
    beside: dict[Path, dict[str, dict]] = {}
    for src in map(Path, sources):
        if src.is_dir():
            items = [_mcap_input(p, beside) for p in sorted(src.glob("*.mcap"))]
            if not items:
                raise InputError(f"{src}: no *.mcap episode files in this folder")
        elif src.suffix == ".parquet" and src.is_file():
            items = _catalog_rows(src)
        elif src.suffix == ".mcap" and src.is_file():
            items = [_mcap_input(src, beside)]
        elif not src.exists():
            raise InputError(f"{src}: no such file or folder")
        else:
            raise InputError(f"{src}: expected an episode .mcap, a folder of them or a .parquet")
        for item in items:
            other = found.get(item.episode_id)
            if other is not None and other.path.resolve() != item.path.resolve():
                raise InputError(
                    f"episode id {item.episode_id} appears twice: {other.path} and {item.path}"
                )
            found[item.episode_id] = item
    return [found[k] for k in sorted(found)]
