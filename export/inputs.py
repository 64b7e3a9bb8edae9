"""What an export reads: episode files, folders of them or ``episodes.parquet`` catalogs, filtered
by ``--where`` (the catalog filter language of :mod:`schemas.catalog_filter`, the same as
``umi shard --where`` and ``umi catalog filter --where``).

Each episode gets a catalog row: from the catalog it was found through, else from
``episodes.parquet`` beside the file, else from the MCAP's metadata (``umi.session``, ``umi.qc``).
QC flags for ``flag(...)`` / ``no_flag(...)`` come from the QC files beside the catalog.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from export.frames import ExportInputError
from schemas import catalog
from schemas import catalog_filter as F
from schemas import mcap_format as M
from schemas.qc import canonical_flags

__all__ = ["EpisodeInput", "find_episodes", "select"]


@dataclass(frozen=True)
class EpisodeInput:
    path: Path
    episode_id: str
    row: dict[str, Any]  # catalog columns; None where unknown
    catalog_dir: Path  # where its QC flags are kept


def _row_from_metadata(path: Path) -> dict[str, Any]:
    info = M.read_episode_info(path)
    session = info.metadata.get(M.META_SESSION, {})
    qc = info.metadata.get(M.META_QC, {})
    row: dict[str, Any] = {name: None for name in catalog.EPISODE_COLUMNS.names}
    for name in catalog.EPISODE_COLUMNS.names:
        raw = session.get(name, qc.get("flags" if name == "qc_flags" else name))
        if raw is None:
            continue
        if name in F.NUMERIC_COLUMNS:
            try:
                row[name] = float(raw)
            except ValueError:
                pass
        elif name == "qc_flags":
            row[name] = canonical_flags(json.loads(raw))
        else:
            row[name] = raw
    if row["frames"] is None and session.get("frame_count") is not None:
        row["frames"] = float(session["frame_count"])
    row["episode_id"] = session.get("episode_id", path.stem)
    row["path"] = path.name
    return row


def _read_catalog(path: Path) -> list[dict[str, Any]]:
    try:
        return catalog.read_rows(path)
    except Exception as exc:  # pyarrow raises several kinds for a bad file
        raise ExportInputError(f"{path}: not a readable episode catalog ({exc})") from None


def _mcap_input(path: Path, beside: dict[Path, dict[str, dict[str, Any]]]) -> EpisodeInput:
    folder = path.parent
    if folder not in beside:
        cat = folder / catalog.EPISODES_FILE
        rows = _read_catalog(cat) if cat.exists() else []
        beside[folder] = {r["path"]: r for r in rows if r.get("path")}
    row = beside[folder].get(path.name)
    if row is None:
        try:
            row = _row_from_metadata(path)
        except Exception as exc:
            raise ExportInputError(f"{path}: not a readable episode MCAP ({exc})") from None
    return EpisodeInput(path, row.get("episode_id") or path.stem, row, folder)


def find_episodes(sources: list[Path]) -> list[EpisodeInput]:
    """Episodes named by ``sources`` (files, folders of ``*.mcap``, catalogs), sorted by id."""
    found: dict[str, EpisodeInput] = {}
    beside: dict[Path, dict[str, dict[str, Any]]] = {}
    for src in sources:
        if src.is_dir():
            items = [_mcap_input(p, beside) for p in sorted(src.glob("*.mcap"))]
            if not items:
                raise ExportInputError(f"{src}: no *.mcap episode files in this folder")
        elif src.suffix == ".parquet" and src.is_file():
            items = []
            for i, row in enumerate(_read_catalog(src)):
                if not row.get("path") or not row.get("episode_id"):
                    raise ExportInputError(f"{src}: row {i}: no 'path' or 'episode_id'")
                ep = src.parent / row["path"]
                if not ep.is_file():
                    raise ExportInputError(
                        f"{src}: row {i} ({row['episode_id']}): episode file {ep} is missing"
                    )
                items.append(EpisodeInput(ep, row["episode_id"], row, src.parent))
        elif src.suffix == ".mcap" and src.is_file():
            items = [_mcap_input(src, beside)]
        elif not src.exists():
            raise ExportInputError(f"{src}: no such file or folder")
        else:
            raise ExportInputError(
                f"{src}: expected an episode .mcap, a folder of them or a .parquet"
            )
        for item in items:
            other = found.get(item.episode_id)
            if other is not None and other.path.resolve() != item.path.resolve():
                raise ExportInputError(
                    f"episode id {item.episode_id} appears twice: {other.path} and {item.path}"
                )
            found[item.episode_id] = item
    return [found[k] for k in sorted(found)]


def select(
    items: list[EpisodeInput], where: str | None
) -> tuple[list[EpisodeInput], dict[str, str]]:
    """(kept, {episode_id: why filtered out}) under the ``--where`` filter."""
    expr = F.parse(where, "--where")  # FilterError is a UserError naming the column
    if where is None or not where.strip():
        return items, {}
    qc: dict[Path, F.QcIndex] = {}
    kept, dropped = [], {}
    for item in items:
        if item.catalog_dir not in qc:
            try:
                qc[item.catalog_dir] = F.load_qc(item.catalog_dir)
            except Exception as exc:  # pyarrow raises several kinds for a bad file
                raise ExportInputError(
                    f"{item.catalog_dir}: cannot read its QC flags ({exc})"
                ) from None
        why = expr.reasons(qc[item.catalog_dir].facts(item.row))
        if why:
            dropped[item.episode_id] = "; ".join(why)
        else:
            kept.append(item)
    return kept, dropped
