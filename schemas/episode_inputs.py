"""Which episodes a command reads: episode files, folders of them or episode catalogs, filtered by
``--where``; ``umi shard`` and ``umi export`` both take their inputs this way.

Each episode gets a catalog row (``schemas.catalog.EPISODE_COLUMNS``): from the catalog it was found
through, else from ``episodes.parquet`` beside the file, else built from the MCAP's metadata. The
filter runs on those rows.

``--where`` is the catalog filter language of :mod:`schemas.catalog_filter` (the same as
``umi catalog filter --where``), e.g.::

    pose_valid_fraction>=0.95,task_family=surface_interaction|deformable,site!=home-0007
    duration_s>=2 and no_flag(swapped_grippers, severity=error)

QC flags (``flag(...)``, ``no_flag(...)``) come from the ``qc_flags.parquet`` and
``qc_episodes.parquet`` that ``umi qc detect`` keeps beside the episodes' catalog.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

from schemas import catalog
from schemas import catalog_filter as F
from schemas import mcap_format as M
from schemas.errors import UserError
from schemas.qc import canonical_flags

__all__ = [
    "EpisodeInput",
    "EpisodeInputError",
    "parse_where",
    "find_episodes",
    "matches",
    "qc_errors",
    "select",
]


QC_ERROR = F.SEVERITIES[0]  # "error": do not train on these frames


class EpisodeInputError(UserError, ValueError):
    """Bad usage or input (exit code 2): names the file or the filter term."""


@dataclass(frozen=True)
class EpisodeInput:
    path: Path
    episode_id: str
    row: dict[str, Any]  # catalog columns; values may be None when unknown
    catalog_dir: Path = field(compare=False)  # where its QC flags are kept
    # Why its MCAP could not be read (no catalog row to stand in): the command that reads it
    # records it as that episode's failure; a filter never drops it silently.
    unreadable: str = ""


_NUMERIC = F.NUMERIC_COLUMNS


def parse_where(text: str | None) -> F.Expr:
    """Parse a ``--where`` filter (module docstring); raises :class:`EpisodeInputError` naming the column."""
    try:
        return F.parse(text, "--where")
    except F.FilterError as exc:
        raise EpisodeInputError(str(exc)) from None


def matches(
    item: EpisodeInput, where: F.Expr, qc: dict[Path, F.QcIndex] | None = None
) -> str | None:
    """None when ``item`` passes ``where``, else why not (for the manifest's account). ``qc``
    caches each catalog folder's QC flags between calls."""
    if item.unreadable:
        return None
    why = where.reasons(_qc_index(item.catalog_dir, qc).facts(item.row))
    return "; ".join(why) if why else None


def _qc_index(folder: Path, qc: dict[Path, F.QcIndex] | None) -> F.QcIndex:
    qc = {} if qc is None else qc
    if folder not in qc:
        try:
            qc[folder] = F.load_qc(folder)
        except Exception as exc:  # pyarrow raises several kinds for a bad file
            raise EpisodeInputError(f"{folder}: cannot read its QC flags ({exc})") from None
    return qc[folder]


def qc_errors(item: EpisodeInput, qc: dict[Path, F.QcIndex] | None = None) -> str | None:
    """None when ``umi qc detect`` gave ``item`` no error-severity flag (or never ran), else the
    flags, for an account ("swapped_grippers (frames 0..899): ..."). ``qc`` caches as in
    :func:`matches`. Error severity means: do not train on these frames (``curate.flags``)."""
    if item.unreadable:
        return None  # it fails later with its own reason
    found = [
        f"{f['detector']} (frames {f['frame_start']}..{int(f['frame_end']) - 1}): {f['reason']}"
        for f in _qc_index(item.catalog_dir, qc).facts(item.row).flags
        if f["severity"] == QC_ERROR
    ]
    return "; ".join(found) if found else None


def _row_from_metadata(path: Path) -> dict[str, Any]:
    info = M.read_episode_info(path)
    session = info.metadata.get(M.META_SESSION, {})
    qc = info.metadata.get(M.META_QC, {})
    row: dict[str, Any] = {name: None for name in catalog.EPISODE_COLUMNS.names}
    for name in catalog.EPISODE_COLUMNS.names:
        raw = session.get(name, qc.get("flags" if name == "qc_flags" else name))
        if raw is None:
            continue
        if name in _NUMERIC:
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


def _catalog_rows(path: Path) -> list[EpisodeInput]:
    try:
        rows = catalog.read_rows(path)
    except Exception as exc:  # pyarrow raises several kinds for a bad file
        raise EpisodeInputError(f"{path}: not a readable episode catalog ({exc})") from None
    out = []
    for i, row in enumerate(rows):
        if not row.get("path") or not row.get("episode_id"):
            raise EpisodeInputError(f"{path}: row {i}: no 'path' or 'episode_id'")
        ep = path.parent / row["path"]
        if not ep.is_file():
            raise EpisodeInputError(
                f"{path}: row {i} ({row['episode_id']}): episode file {ep} is missing"
            )
        out.append(EpisodeInput(ep, row["episode_id"], row, path.parent))
    return out


def _mcap_input(path: Path, beside: dict[Path, dict[str, dict[str, Any]]]) -> EpisodeInput:
    folder = path.parent
    if folder not in beside:
        cat = folder / catalog.EPISODES_FILE
        rows = catalog.read_rows(cat) if cat.exists() else []
        beside[folder] = {r["path"]: r for r in rows if r.get("path")}
    row = beside[folder].get(path.name)
    if row is None:
        try:
            row = _row_from_metadata(path)
        except (UserError, ValueError) as exc:  # damaged: EpisodeReadError, bad metadata
            row = {name: None for name in catalog.EPISODE_COLUMNS.names}
            row.update(episode_id=path.stem, path=path.name)
            return EpisodeInput(path, path.stem, row, folder, unreadable=str(exc))
    return EpisodeInput(path, row.get("episode_id") or path.stem, row, folder)


def find_episodes(sources: Sequence[str | PathLike[str]]) -> list[EpisodeInput]:
    """Episodes named by ``sources`` (files, folders of ``*.mcap``, catalogs), by id, no repeats."""
    found: dict[str, EpisodeInput] = {}
    beside: dict[Path, dict[str, dict[str, Any]]] = {}
    for src in map(Path, sources):
        if src.is_dir():
            items = [_mcap_input(p, beside) for p in sorted(src.glob("*.mcap"))]
            if not items:
                raise EpisodeInputError(f"{src}: no *.mcap episode files in this folder")
        elif src.suffix == ".parquet" and src.is_file():
            items = _catalog_rows(src)
        elif src.suffix == ".mcap" and src.is_file():
            items = [_mcap_input(src, beside)]
        elif not src.exists():
            raise EpisodeInputError(f"{src}: no such file or folder")
        else:
            raise EpisodeInputError(
                f"{src}: expected an episode .mcap, a folder of them or a .parquet"
            )
        for item in items:
            other = found.get(item.episode_id)
            if other is not None and other.path.resolve() != item.path.resolve():
                raise EpisodeInputError(
                    f"episode id {item.episode_id} appears twice: {other.path} and {item.path}"
                )
            found[item.episode_id] = item
    return [found[k] for k in sorted(found)]


def select(
    items: list[EpisodeInput], where: str | None
) -> tuple[list[EpisodeInput], dict[str, str]]:
    """(kept, {episode_id: why filtered out}) under the ``--where`` filter."""
    expr = parse_where(where)
    if where is None or not where.strip():
        return items, {}
    qc: dict[Path, F.QcIndex] = {}
    kept: list[EpisodeInput] = []
    dropped: dict[str, str] = {}
    for item in items:
        why = matches(item, expr, qc)
        if why is None:
            kept.append(item)
        else:
            dropped[item.episode_id] = why
    return kept, dropped
