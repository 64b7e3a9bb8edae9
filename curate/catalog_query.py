"""Queries over the Parquet episode catalog (``schemas/catalog_v1.md``): list, filter, summarise.

A catalog is a folder with ``episodes.parquet`` and ``sessions.parquet`` as ``umi ingest`` writes
them, plus ``qc_flags.parquet`` once ``umi qc detect`` ran there.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from schemas import catalog
from schemas.errors import UserError


class CatalogError(UserError, ValueError):
    """A catalog that cannot be read; the message names the file."""


@dataclass
class Catalog:
    root: Path
    episodes: list[dict]
    sessions: list[dict]
    qc_flags: list[dict] = field(default_factory=list)

    def flags_of(self, episode_id: str) -> list[dict]:
        return [f for f in self.qc_flags if f["episode_id"] == episode_id]


def load_catalog(path: str | Path) -> Catalog:
    """``path``: the catalog folder or its ``episodes.parquet``."""
    path = Path(path)
    root = path.parent if path.suffix == ".parquet" else path
    ep = root / catalog.EPISODES_FILE
    if not ep.is_file():
        raise CatalogError(f"{ep}: no episode catalog here (run `umi ingest -o {root}` first)")
    try:
        episodes = catalog.read_rows(ep)
        sessions = catalog.read_rows(root / catalog.SESSIONS_FILE)
        flags = catalog.read_rows(root / catalog.QC_FLAGS_FILE)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds for a bad file
        raise CatalogError(f"{root}: cannot read the catalog: {exc}") from exc
    missing = set(catalog.EPISODE_COLUMNS.names) - set(episodes[0]) if episodes else set()
    if missing:
        raise CatalogError(f"{ep}: missing columns {sorted(missing)}")
    return Catalog(root, episodes, sessions, flags)


@dataclass
class Filter:
    """Each criterion is ignored when None. Lists match any of their values."""

    min_duration_s: float | None = None
    max_duration_s: float | None = None
    task_family: list[str] | None = None
    task_id: list[str] | None = None
    site: list[str] | None = None
    min_pose_valid: float | None = None
    min_gripper_valid: float | None = None
    min_tag_detection: float | None = None
    max_jitter_mm: float | None = None
    max_pose_gap_ms: float | None = None
    max_lost_frames: int | None = None
    no_ingest_flags: bool = False  # drop episodes with any ingest qc_flags
    no_qc_errors: bool = False  # drop episodes with an error-severity flag in qc_flags.parquet
    exclude_detectors: list[str] | None = None  # drop episodes flagged by these detectors


def _reasons(cat: Catalog, row: dict, f: Filter) -> list[str]:
    """Why ``row`` fails ``f`` (empty when it passes)."""
    why = []

    def bound(col, lo=None, hi=None):
        v = row.get(col)
        if v is None:
            return
        if lo is not None and v < lo:
            why.append(f"{col} {v:.3g} < {lo:g}")
        if hi is not None and v > hi:
            why.append(f"{col} {v:.3g} > {hi:g}")

    bound("duration_s", f.min_duration_s, f.max_duration_s)
    bound("pose_valid_fraction", f.min_pose_valid)
    bound("gripper_valid_fraction", f.min_gripper_valid)
    bound("tag_detection_rate", f.min_tag_detection)
    bound("jitter_mm", None, f.max_jitter_mm)
    bound("max_pose_gap_ms", None, f.max_pose_gap_ms)
    bound("lost_frames", None, f.max_lost_frames)
    for col, allowed in (("task_family", f.task_family), ("task_id", f.task_id), ("site", f.site)):
        if allowed and row.get(col) not in allowed:
            why.append(f"{col} {row.get(col)!r} not in {allowed}")
    if f.no_ingest_flags and row.get("qc_flags"):
        why.append("ingest flags " + ",".join(row["qc_flags"]))
    flags = cat.flags_of(row["episode_id"]) if (f.no_qc_errors or f.exclude_detectors) else []
    if f.no_qc_errors and any(x["severity"] == "error" for x in flags):
        why.append(
            "qc " + ",".join(sorted({x["detector"] for x in flags if x["severity"] == "error"}))
        )
    if f.exclude_detectors and any(x["detector"] in f.exclude_detectors for x in flags):
        why.append(
            "qc " + ",".join(sorted({x["detector"] for x in flags} & set(f.exclude_detectors)))
        )
    return why


def filter_episodes(cat: Catalog, f: Filter) -> tuple[list[dict], dict[str, list[str]]]:
    """``(kept rows, {episode_id: reasons}`` for the rows dropped)."""
    kept, dropped = [], {}
    for row in cat.episodes:
        why = _reasons(cat, row, f)
        if why:
            dropped[row["episode_id"]] = why
        else:
            kept.append(row)
    return kept, dropped


def summarize(cat: Catalog, rows: list[dict] | None = None) -> dict:
    """Hours per task family and per site, the share of raw frames used, drop reasons (frames, from
    ingest's accounts), quarantined sessions by reason, and QC flags by detector."""
    rows = cat.episodes if rows is None else rows
    hours_family: dict[str, float] = defaultdict(float)
    hours_site: dict[str, float] = defaultdict(float)
    for r in rows:
        hours_family[r["task_family"] or "?"] += (r["duration_s"] or 0) / 3600
        hours_site[r["site"] or "?"] += (r["duration_s"] or 0) / 3600
    drops: Counter = Counter()
    quarantined: Counter = Counter()
    frames_in = frames_written = 0
    for s in cat.sessions:
        frames_in += s.get("frames_in") or 0
        frames_written += s.get("frames_written") or 0
        try:
            drops.update(json.loads(s.get("drops_json") or "{}"))
        except ValueError:
            drops["unreadable_drops_json"] += 1
        if s.get("status") == "quarantined":
            quarantined[s.get("reason") or "?"] += 1
    ids = {r["episode_id"] for r in rows}
    flags = Counter(f["detector"] for f in cat.qc_flags if f["episode_id"] in ids)
    flagged = {f["episode_id"] for f in cat.qc_flags if f["episode_id"] in ids}
    return {
        "episodes": len(rows),
        "sessions": len({r["session_id"] for r in rows}),
        "hours": sum(hours_family.values()),
        "hours_by_task_family": dict(sorted(hours_family.items())),
        "hours_by_site": dict(sorted(hours_site.items())),
        "frames_in": frames_in,
        "frames_written": frames_written,
        "raw_used_fraction": frames_written / frames_in if frames_in else 0.0,
        "drop_reasons_frames": dict(drops.most_common()),
        "quarantined_sessions": dict(quarantined.most_common()),
        "qc_flags_by_detector": dict(flags.most_common()),
        "episodes_flagged": len(flagged),
    }
