"""The Parquet catalogs that ``umi ingest`` keeps in its output folder (catalog format v1).

Later stages (shard, curation) read these columns, so they are a contract: add columns in a minor
version, never rename or drop one.

- ``episodes.parquet``: one row per episode written (columns: :data:`EPISODE_COLUMNS`); later stages
  filter on it (QC thresholds, task family, site).
- ``sessions.parquet``: one row per session ingested or quarantined, with its frame account (frames
  in = frames written + frames dropped, by reason) and the content hash that lets a re-run skip it.

Both are rewritten whole and atomically (temporary name, then rename) with rows keyed by id, so a
re-run replaces a session's rows instead of duplicating them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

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
    ]
)


def read_rows(path: Path) -> list[dict[str, Any]]:
    return pq.read_table(path).to_pylist() if path.exists() else []


def upsert(
    path: Path, schema: pa.Schema, key: str, rows: list[dict[str, Any]], replace: set[str]
) -> None:
    """Rewrite ``path`` with ``rows``, dropping old rows whose ``key`` is in ``replace`` or ``rows``."""
    new_keys = {r[key] for r in rows} | replace
    kept = [r for r in read_rows(path) if r[key] not in new_keys]
    merged = sorted(kept + rows, key=lambda r: r[key])
    table = pa.Table.from_pylist([{c: r.get(c) for c in schema.names} for r in merged], schema)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def session_row(**values: Any) -> dict[str, Any]:
    values = dict(values)
    values["drops_json"] = json.dumps(values.pop("drops"), sort_keys=True)
    return values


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
