"""Queries over the Parquet episode catalog (``schemas/catalog_v1.md``): list, filter, summarise.

A catalog is a folder with ``episodes.parquet`` and ``sessions.parquet`` as ``umi ingest`` writes
them, plus ``qc_flags.parquet`` once ``umi qc detect`` ran there.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

from schemas import catalog
from schemas import catalog_filter as F
from schemas.errors import UserError


class CatalogError(UserError, ValueError):
    """A catalog that cannot be read; the message names the file."""


@dataclass
class Catalog:
    root: Path
    episodes: list[dict]
    sessions: list[dict]
    qc_flags: list[dict] = field(default_factory=list)
    qc: F.QcIndex = field(default_factory=lambda: F.QcIndex({}, {}))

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
        qc = F.load_qc(root)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds for a bad file
        raise CatalogError(f"{root}: cannot read the catalog: {exc}") from exc
    missing = set(catalog.EPISODE_COLUMNS.names) - set(episodes[0]) if episodes else set()
    if missing:
        raise CatalogError(f"{ep}: missing columns {sorted(missing)}")
    return Catalog(root, episodes, sessions, flags, qc)


@dataclass
class Filter:
    """``umi catalog filter``'s options. Each criterion is ignored when None; lists match any of
    their values. :meth:`expression` translates them to the catalog filter language
    (:mod:`schemas.catalog_filter`), which is what runs."""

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
    where: str | None = None  # a filter expression, and-ed with the rest

    def expression(self) -> str:
        """The options as one filter expression (empty when none is given)."""
        terms = []
        for col, op, v in (
            ("duration_s", ">=", self.min_duration_s),
            ("duration_s", "<=", self.max_duration_s),
            ("pose_valid_fraction", ">=", self.min_pose_valid),
            ("gripper_valid_fraction", ">=", self.min_gripper_valid),
            ("tag_detection_rate", ">=", self.min_tag_detection),
            ("jitter_mm", "<=", self.max_jitter_mm),
            ("max_pose_gap_ms", "<=", self.max_pose_gap_ms),
            ("lost_frames", "<=", self.max_lost_frames),
        ):
            if v is not None:
                terms.append(f"{col}{op}{float(v)!r}")
        for col, allowed in (
            ("task_family", self.task_family),
            ("task_id", self.task_id),
            ("site", self.site),
        ):
            if allowed:
                terms.append(f"{col} in ({', '.join(F.quote(a) for a in allowed)})")
        if self.no_ingest_flags:
            terms.append("not qc_flags has *")
        # "not flag(...)": an episode never checked by `umi qc detect` passes, as it always did.
        if self.no_qc_errors:
            terms.append("not flag(severity=error)")
        for d in self.exclude_detectors or []:
            terms.append(f"not flag({F.quote(d)})")
        if self.where and self.where.strip():
            terms.append(f"({self.where})")
        return " and ".join(terms)


def parse_filter(f: Filter | str) -> F.Expr:
    """A :class:`Filter` or an expression, parsed; raises :class:`schemas.catalog_filter.FilterError`."""
    if isinstance(f, str):
        return F.parse(f, "--where")
    where = F.parse(f.where, "--where")  # its errors point into what the user typed
    rest = replace(f, where=None).expression()
    return F.all_of([F.parse(rest, "options"), where])


def filter_episodes(
    cat: Catalog, f: Filter | str | F.Expr
) -> tuple[list[dict], dict[str, list[str]]]:
    """``(kept rows, {episode_id: reasons}`` for the rows dropped)."""
    expr = f if isinstance(f, F.Expr) else parse_filter(f)
    kept, dropped = [], {}
    for row in cat.episodes:
        why = expr.reasons(cat.qc.facts(row))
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
