"""The Parquet catalogs that ``umi ingest`` keeps in its output folder (catalog format v1).

Later stages (shard, curation) read these columns, so they are a contract: add columns in a minor
version, never rename or drop one.

- ``episodes.parquet``: one row per episode written (columns: :data:`EPISODE_COLUMNS`); later stages
  filter on it (QC thresholds, task family, site).
- ``sessions.parquet``: one row per session ingested or quarantined, with its frame account (frames
  in = frames written + frames dropped, by reason) and the content hash that lets a re-run skip it.

Both are rewritten whole and atomically (temporary name, then rename) with rows keyed by id, so a
re-run replaces a session's rows instead of duplicating them. ``umi ingest`` writes them from parts:
each session's worker writes ``catalog_parts/<session_id>.json`` (:class:`SessionPart`: its rows and
the input hash, the session's completion marker) and the driver merges every part into the two
tables once at the end (:func:`merge_parts`), so no two processes ever rewrite one table.

Every table carries ``schema_version`` (:data:`schemas.versioning.CATALOG`) in its Parquet file
metadata; :func:`read_rows` refuses a newer major version and reads a file from before catalog 1.2
(no ``schema_version``) as the 1.x it is, mapping its old QC flag names (``schemas.qc``). The rows
as typed records: :class:`EpisodeRow`, :class:`SessionRow`, :class:`QcFlagRow`,
:class:`QcEpisodeRow` (``to_dict``/``from_dict``, :func:`to_table`/:func:`from_table`).
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any, ClassVar, Protocol, TypeVar

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.atomic import atomic_path
from schemas.errors import UserError
from schemas.qc import canonical_flags
from schemas.versioning import CATALOG, check_version

EPISODES_FILE = "episodes.parquet"
SESSIONS_FILE = "sessions.parquet"

EPISODE_COLUMNS = pa.schema(
    [
        ("episode_id", pa.string()),
        ("session_id", pa.string()),
        ("path", pa.string()),  # relative to the catalog's folder
        ("episode_index", pa.int32()),
        ("site", pa.string()),
        ("collector_id", pa.string()),
        ("task_id", pa.string()),
        ("task_family", pa.string()),
        ("arms", pa.string()),
        ("frames", pa.int64()),
        ("duration_s", pa.float64()),
        ("t_start_ns", pa.int64()),
        ("t_end_ns", pa.int64()),
        ("pose_valid_fraction", pa.float64()),  # worst arm
        ("gripper_valid_fraction", pa.float64()),
        ("max_pose_gap_ms", pa.float64()),
        ("rejected_outliers", pa.int64()),
        ("jitter_mm", pa.float64()),
        ("tag_detection_rate", pa.float64()),
        ("blur_score_min", pa.float64()),
        ("frozen_frames", pa.int64()),
        ("lost_frames", pa.int64()),
        ("clock_offset_ms", pa.float64()),
        ("clock_confidence", pa.float64()),
        ("qc_flags", pa.list_(pa.string())),
        ("input_hash", pa.string()),
        ("software_version", pa.string()),
    ]
)

SESSION_COLUMNS = pa.schema(
    [
        ("session_id", pa.string()),
        ("source", pa.string()),  # the session folder as given
        ("status", pa.string()),  # "ingested" | "quarantined"
        ("reason", pa.string()),  # why quarantined, else ""
        ("input_hash", pa.string()),
        ("episodes", pa.list_(pa.string())),
        ("frames_in", pa.int64()),
        ("frames_written", pa.int64()),
        ("drops_json", pa.string()),  # {"reason": frames}
        ("raw_used_fraction", pa.float64()),
        ("software_version", pa.string()),
        # Catalog 1.3: every note of the session (each a problem, "file: line N, field 'f':
        # message"), or the quarantine's details; null in rows written before 1.3.
        ("notes", pa.list_(pa.string())),
    ]
)


SCHEMA_VERSION_KEY = b"schema_version"


class CatalogFormatError(UserError, ValueError):
    """A catalog table that cannot be used: newer major version, or a row missing a column."""


def read_version(path: str | PathLike[str]) -> str | None:
    """The ``schema_version`` in ``path``'s Parquet metadata (``None``: written before 1.2)."""
    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(SCHEMA_VERSION_KEY)
    return raw.decode() if raw is not None else None


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of catalog table ``path`` as dicts (none when the file does not exist), its version
    checked and old QC flag names mapped to today's."""
    if not path.exists():
        return []
    return _checked_rows(pq.read_table(path), path)


def read_rows_bytes(data: bytes, where: str) -> list[dict[str, Any]]:
    """:func:`read_rows` of a table held in memory (a copy fetched from a store)."""
    return _checked_rows(pq.read_table(pa.BufferReader(data)), where)


def _checked_rows(table: pa.Table, where: str | PathLike[str]) -> list[dict[str, Any]]:
    raw = (table.schema.metadata or {}).get(SCHEMA_VERSION_KEY)
    if raw is not None:
        try:
            check_version(raw.decode(), CATALOG, where, "catalog table")
        except ValueError as exc:
            raise CatalogFormatError(str(exc)) from None
    rows: list[dict[str, Any]] = table.to_pylist()
    for r in rows:
        if "qc_flags" in r:
            r["qc_flags"] = canonical_flags(r["qc_flags"])
    return rows


def _versioned(table: pa.Table) -> pa.Table:
    meta = dict(table.schema.metadata or {})
    meta[SCHEMA_VERSION_KEY] = CATALOG.encode()
    return table.replace_schema_metadata(meta)


def write_table(path: Path, table: pa.Table) -> None:
    """Write ``table`` to ``path`` atomically, with ``schema_version`` in its file metadata."""
    with atomic_path(path) as tmp:
        pq.write_table(_versioned(table), tmp)


def table_bytes(table: pa.Table) -> bytes:
    """The bytes :func:`write_table` writes for ``table``."""
    buf = io.BytesIO()
    pq.write_table(_versioned(table), buf)
    return buf.getvalue()


def merged_rows(
    old: Sequence[Mapping[str, Any]],
    key: str,
    rows: Sequence[Mapping[str, Any] | _Row],
    replace: set[str],
) -> list[dict[str, Any]]:
    """``old`` without the rows whose ``key`` is in ``replace`` or ``rows``, plus ``rows``, sorted."""
    new = [r.to_dict() if isinstance(r, _Row) else dict(r) for r in rows]
    new_keys = {r[key] for r in new} | replace
    kept = [dict(r) for r in old if r[key] not in new_keys]
    return sorted(kept + new, key=lambda r: r[key])


def rows_table(rows: Sequence[Mapping[str, Any]], schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pylist([{c: r.get(c) for c in schema.names} for r in rows], schema)


def upsert(
    path: Path,
    schema: pa.Schema,
    key: str,
    rows: Sequence[Mapping[str, Any] | _Row],
    replace: set[str],
) -> None:
    """Rewrite ``path`` with ``rows``, dropping old rows whose ``key`` is in ``replace`` or ``rows``."""
    write_table(path, rows_table(merged_rows(read_rows(path), key, rows, replace), schema))


# Added in catalog 1.1 by ``umi qc detect`` (curate): QC flags and what was checked, beside the
# episode catalog in the same folder (schemas/catalog_v1.md). Upserted by episode_id.
QC_FLAGS_FILE = "qc_flags.parquet"
QC_EPISODES_FILE = "qc_episodes.parquet"

QC_FLAG_COLUMNS = pa.schema(
    [
        ("episode_id", pa.string()),
        ("detector", pa.string()),
        ("reason", pa.string()),
        ("frame_start", pa.int64()),  # first flagged episode frame
        ("frame_end", pa.int64()),  # one past the last (half-open)
        ("severity", pa.string()),  # "error" | "warning"
        ("value", pa.float64()),  # the measurement that tripped the detector
        ("t_start_ns", pa.int64()),  # frame_start's time (null for flags stored without times)
        ("t_end_ns", pa.int64()),  # the last flagged frame's time
    ]
)

QC_EPISODE_COLUMNS = pa.schema(
    [
        ("episode_id", pa.string()),
        ("detectors", pa.list_(pa.string())),  # the detectors run on it
        ("n_flags", pa.int64()),
        ("features_json", pa.string()),  # fingerprints for the catalog detectors (JSON)
        ("qc_version", pa.string()),
    ]
)


# -- Typed rows -----------------------------------------------------------------------------------
class _Row:
    """Shared behaviour of the row records: one field per column of ``COLUMNS``, same order."""

    COLUMNS: ClassVar[pa.Schema]

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)  # type: ignore[call-overload]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


R = TypeVar("R", bound="_RowLike")


class _RowLike(Protocol):
    COLUMNS: ClassVar[pa.Schema]

    def to_dict(self) -> dict[str, Any]: ...


def _from_dict(cls: type[R], values: Mapping[str, Any], where: str) -> R:
    missing = [c for c in cls.COLUMNS.names if c not in values]
    if missing:
        raise CatalogFormatError(f"{where}: {cls.__name__} lacks column(s) {missing}")
    kw = {c: values[c] for c in cls.COLUMNS.names}
    for c in cls.COLUMNS.names:
        if isinstance(kw[c], list):
            kw[c] = tuple(kw[c])
    return cls(**kw)


def from_dict(cls: type[R], values: Mapping[str, Any], where: str = "row") -> R:
    """One record of ``cls`` from a row dict; extra keys are ignored, a missing column named."""
    return _from_dict(cls, values, where)


def to_table(rows: Sequence[_RowLike], schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pylist([r.to_dict() for r in rows], schema)


def from_table(table: pa.Table, cls: type[R], where: str = "table") -> list[R]:
    return [_from_dict(cls, r, f"{where}: row {i}") for i, r in enumerate(table.to_pylist())]


def read_records(path: Path, cls: type[R]) -> list[R]:
    """The rows of catalog table ``path`` as ``cls`` records (checked as :func:`read_rows`)."""
    return [_from_dict(cls, r, f"{path}: row {i}") for i, r in enumerate(read_rows(path))]


@dataclass(frozen=True)
class EpisodeRow(_Row):
    """One row of episodes.parquet (``schemas/catalog_v1.md`` says what each column means)."""

    COLUMNS: ClassVar[pa.Schema] = EPISODE_COLUMNS

    episode_id: str
    session_id: str
    path: str
    episode_index: int
    site: str
    collector_id: str
    task_id: str
    task_family: str
    arms: str
    frames: int
    duration_s: float
    t_start_ns: int
    t_end_ns: int
    pose_valid_fraction: float
    gripper_valid_fraction: float
    max_pose_gap_ms: float
    rejected_outliers: int
    jitter_mm: float
    tag_detection_rate: float
    blur_score_min: float
    frozen_frames: int
    lost_frames: int
    clock_offset_ms: float
    clock_confidence: float
    qc_flags: tuple[str, ...]
    input_hash: str
    software_version: str

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], where: str = "episode row") -> EpisodeRow:
        return _from_dict(cls, values, where)


@dataclass(frozen=True)
class SessionRow(_Row):
    """One row of sessions.parquet."""

    COLUMNS: ClassVar[pa.Schema] = SESSION_COLUMNS

    session_id: str
    source: str
    status: str  # "ingested" | "quarantined"
    reason: str
    input_hash: str
    episodes: tuple[str, ...]
    frames_in: int
    frames_written: int
    drops_json: str
    raw_used_fraction: float
    software_version: str
    notes: tuple[str, ...] = ()  # catalog 1.3

    @property
    def drops(self) -> dict[str, int]:
        out: dict[str, int] = json.loads(self.drops_json or "{}")
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], where: str = "session row") -> SessionRow:
        # A row from before catalog 1.3 has no notes (or null ones).
        return _from_dict(cls, {**values, "notes": values.get("notes") or ()}, where)


@dataclass(frozen=True)
class QcFlagRow(_Row):
    """One row of qc_flags.parquet: one flag raised by ``umi qc detect``."""

    COLUMNS: ClassVar[pa.Schema] = QC_FLAG_COLUMNS

    episode_id: str
    detector: str
    reason: str
    frame_start: int
    frame_end: int
    severity: str  # "error" | "warning"
    value: float
    t_start_ns: int | None
    t_end_ns: int | None

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], where: str = "qc flag row") -> QcFlagRow:
        return _from_dict(cls, {"t_start_ns": None, "t_end_ns": None, **values}, where)


@dataclass(frozen=True)
class QcEpisodeRow(_Row):
    """One row of qc_episodes.parquet: what ``umi qc detect`` checked on one episode."""

    COLUMNS: ClassVar[pa.Schema] = QC_EPISODE_COLUMNS

    episode_id: str
    detectors: tuple[str, ...]
    n_flags: int
    features_json: str
    qc_version: str

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], where: str = "qc episode row") -> QcEpisodeRow:
        return _from_dict(cls, values, where)


# -- Per-session parts ----------------------------------------------------------------------------
PARTS_DIR = "catalog_parts"


@dataclass(frozen=True)
class SessionPart:
    """``catalog_parts/<session_id>.json``: one session's rows as its worker recorded them, and the
    byte size of each episode file it committed. Written after the episodes, so its presence with
    the session's input hash says the session is done (a re-run skips it)."""

    session: SessionRow
    episodes: tuple[EpisodeRow, ...]
    file_bytes: Mapping[str, int]  # episode file name (relative) -> bytes

    @property
    def input_hash(self) -> str:
        return self.session.input_hash

    def dumps(self) -> str:
        doc = {
            "session": self.session.to_dict(),
            "episodes": [e.to_dict() for e in self.episodes],
            "file_bytes": dict(sorted(self.file_bytes.items())),
        }
        return json.dumps(doc, indent=1, sort_keys=True) + "\n"

    @classmethod
    def loads(cls, text: str | bytes, where: str) -> SessionPart:
        try:
            doc = json.loads(text)
            return cls(
                session=SessionRow.from_dict(doc["session"], f"{where}: session"),
                episodes=tuple(
                    EpisodeRow.from_dict(e, f"{where}: episode {i}")
                    for i, e in enumerate(doc["episodes"])
                ),
                file_bytes={str(k): int(v) for k, v in doc["file_bytes"].items()},
            )
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise CatalogFormatError(f"{where}: not a session part: {exc}") from None


def merge_parts(
    parts: Sequence[SessionPart],
    old_episodes: Sequence[Mapping[str, Any]],
    old_sessions: Sequence[Mapping[str, Any]],
) -> tuple[pa.Table, pa.Table]:
    """(episodes, sessions) tables: the old tables' rows, each session that has a part replaced
    by it (all its episode rows go; the part's come in)."""
    sids = {p.session.session_id for p in parts}
    gone = {r["episode_id"] for r in old_episodes if r["session_id"] in sids}
    episodes = merged_rows(old_episodes, "episode_id", [e for p in parts for e in p.episodes], gone)
    sessions = merged_rows(old_sessions, "session_id", [p.session for p in parts], set())
    return rows_table(episodes, EPISODE_COLUMNS), rows_table(sessions, SESSION_COLUMNS)
