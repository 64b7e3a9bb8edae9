"""Where ``umi ingest`` puts a session's results: a local folder, or any fsspec URL (``s3://``).

Each session's worker commits its own session and nothing else: its episode files, its quarantine
record (or the removal of an old one), the removal of its stale episodes, and last its catalog part
``catalog_parts/<session_id>.json`` (``schemas.catalog.SessionPart``), the completion marker with
the input hash. The driver merges the parts into ``episodes.parquet`` and ``sessions.parquet`` once,
at the end (:meth:`IngestStore.merge`), so two processes never rewrite one table.

A local folder is written in place (``schemas.atomic``), as before; for a remote one the episodes
are written into a local scratch folder and each is uploaded in one request, then the part, so a
store that fails mid-session leaves whole objects of a session whose part is missing or old: the
re-run redoes it. Remote raw sessions are downloaded into a scratch folder before they are read
(and removed after).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from schemas import catalog
from schemas.atomic import writable_dir, write_bytes_atomic
from schemas.mcap_format import read_episode_info
from schemas.storage import (
    Location,
    StorageError,
    fetch,
    is_remote,
    local_path,
    location,
    scratch_dir,
)

QUARANTINE_DIR = "quarantine"


def _whole(path: Path) -> bool:
    try:
        read_episode_info(path)
        return True
    except Exception:  # noqa: BLE001 - any unreadable file is simply not done
        return False


def _child(url: str, name: str) -> str:
    return f"{url.rstrip('/')}/{name}"


def local_session(source: str, options: Mapping[str, Any]) -> Path:
    """A raw session as a local folder: itself, or its download into a scratch folder (video
    decoding needs a file). Files already there with the same size are not fetched again."""
    path = local_path(source)
    if path is not None:
        return path
    dest = scratch_dir(source, "sessions")
    fetch(location(source, options), dest, ("*", "*/*"))  # the whole tree: trackers/ too
    return dest


def drop_session_copy(source: str) -> None:
    """Remove the local copy :func:`local_session` made of a remote session."""
    shutil.rmtree(scratch_dir(source, "sessions"), ignore_errors=True)


def session_children(url: str, options: Mapping[str, Any]) -> list[str] | None:
    """The session URLs under a remote folder of sessions (None when ``url`` is one itself)."""
    loc = location(url, options)
    names = loc.listing()
    if "session.json" in names:
        return None
    return sorted(_child(url, rel.rsplit("/", 1)[0]) for rel in names if rel.count("/") == 1
                  and rel.endswith("/session.json"))  # fmt: skip


@dataclass(frozen=True)
class Previous:
    """A session's last recorded state: from its part, else (an output folder from before parts)
    from the catalog tables."""

    session: dict[str, Any]
    episodes: tuple[catalog.EpisodeRow, ...]
    file_bytes: Mapping[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class IngestStore:
    """An ingest output: ``url`` (a local folder or a remote URL) and its fsspec options."""

    url: str
    options: Mapping[str, Any] = field(default_factory=dict)

    @property
    def remote(self) -> bool:
        return is_remote(self.url)

    @property
    def folder(self) -> Path:
        path = local_path(self.url)
        assert path is not None, "a remote store has no folder"
        return path

    def _loc(self) -> Location:
        return location(self.url, self.options)

    def _read(self, rel: str) -> bytes | None:
        if not self.remote:
            p = self.folder / rel
            return p.read_bytes() if p.is_file() else None
        try:
            return self._loc().child(rel).read_bytes()
        except FileNotFoundError:
            return None

    def _write(self, rel: str, data: bytes) -> None:
        if self.remote:
            self._loc().put_bytes(rel, data)
        else:
            (self.folder / rel).parent.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(self.folder / rel, data)

    def _remove(self, rels: list[str]) -> None:
        if self.remote:
            self._loc().remove(rels)
        else:
            for rel in rels:
                (self.folder / rel).unlink(missing_ok=True)

    def check_writable(self) -> None:
        """Raise ``OutputPathError``/``StorageError`` when the output cannot be written (before
        any work): a folder as ``schemas.atomic.writable_dir`` checks one, a URL by reaching it."""
        if self.remote:
            self._loc().exists()  # reachable, with working credentials
            return
        writable_dir(self.folder)

    # -- one session (in its worker) --------------------------------------------------------------
    def previous(self, session_id: str) -> Previous | None:
        rel = f"{catalog.PARTS_DIR}/{session_id}.json"
        data = self._read(rel)
        if data is not None:
            part = catalog.SessionPart.loads(data, _child(self.url, rel))
            return Previous(part.session.to_dict(), part.episodes, part.file_bytes)
        if self.remote:
            return None
        rows = catalog.read_rows(self.folder / catalog.SESSIONS_FILE)
        row = next((r for r in rows if r["session_id"] == session_id), None)
        if row is None:
            return None
        episodes = catalog.read_records(self.folder / catalog.EPISODES_FILE, catalog.EpisodeRow)
        return Previous(row, tuple(e for e in episodes if e.session_id == session_id))

    def is_done(self, before: Previous | None, digest: str) -> bool:
        """Whether ``before`` is an ingest of these inputs whose every episode file is whole."""
        if before is None or before.session["status"] != "ingested":
            return False
        if before.session["input_hash"] != digest:
            return False
        names = [f"{e}.mcap" for e in before.session["episodes"]]
        if not self.remote:
            return all(_whole(self.folder / n) for n in names)
        # Uploads are whole or absent: the size each had when its part was written suffices.
        loc = self._loc()
        try:
            return all(loc.fs.size(loc.child(n).path) == before.file_bytes.get(n) for n in names)
        except FileNotFoundError:
            return False

    @contextmanager
    def episode_folder(self):
        """Where ``ingest_session`` writes the episode files: the folder itself, or (remote) a
        fresh local scratch folder, removed afterwards."""
        if not self.remote:
            yield self.folder
            return
        work = Path(tempfile.mkdtemp(dir=scratch_dir(self.url, "ingest"), prefix="session-"))
        try:
            yield work
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def commit(
        self,
        session: catalog.SessionRow,
        rows: tuple[catalog.EpisodeRow, ...],
        work: Path | None,
        before: Previous | None,
        quarantine: dict[str, Any] | None,
    ) -> None:
        """Put one finished session in place: episodes (uploaded from ``work`` when remote), its
        quarantine record, stale files removed, then its part. A quarantined session keeps the
        episodes of its last good ingest (``rows`` are those)."""
        names = [f"{e}.mcap" for e in session.episodes]
        if self.remote and work is not None and quarantine is None:
            loc = self._loc()
            for n in names:
                loc.put_file(work / n, n)
        q_rel = f"{QUARANTINE_DIR}/{session.session_id}.json"
        if quarantine is not None:
            self._write(q_rel, json.dumps(quarantine, indent=2).encode())
            sizes = dict(before.file_bytes) if before else {}
        else:
            self._remove([q_rel])
            written = work if work is not None else self.folder
            sizes = {n: (written / n).stat().st_size for n in names}
        old = set(before.session["episodes"]) if before else set()
        self._remove([f"{s}.mcap" for s in sorted(old - set(session.episodes))])
        part = catalog.SessionPart(session=session, episodes=rows, file_bytes=sizes)
        self._write(f"{catalog.PARTS_DIR}/{session.session_id}.json", part.dumps().encode())

    def write_clash(self, session_id: str, tag: str, record: dict[str, Any]) -> None:
        """The record of a source whose session id another source holds (``tag``: its source's)."""
        self._write(
            f"{QUARANTINE_DIR}/{session_id}.clash-{tag}.json", json.dumps(record, indent=2).encode()
        )

    def clear_clashes(self, tag: str) -> None:
        """Remove the clash records of source ``tag`` (it has since been ingested)."""
        suffix = f".clash-{tag}.json"
        if self.remote:
            loc = self._loc().child(QUARANTINE_DIR)
            names = [n for n in loc.listing() if n.endswith(suffix) and "/" not in n]
            if names:
                self._loc().remove([f"{QUARANTINE_DIR}/{n}" for n in names])
            return
        for old in (self.folder / QUARANTINE_DIR).glob(f"*{suffix}"):
            old.unlink(missing_ok=True)

    # -- the driver, at the end -------------------------------------------------------------------
    def merge(self) -> None:
        """``episodes.parquet`` and ``sessions.parquet`` from every part and the rows of the old
        tables that no part replaces; each written only when its bytes change."""
        parts = [catalog.SessionPart.loads(data, where) for where, data in self._parts()]
        old_e = self._old_rows(catalog.EPISODES_FILE)
        old_s = self._old_rows(catalog.SESSIONS_FILE)
        episodes, sessions = catalog.merge_parts(parts, old_e, old_s)
        for name, table in ((catalog.EPISODES_FILE, episodes), (catalog.SESSIONS_FILE, sessions)):
            data = catalog.table_bytes(table)
            if self._read(name) != data:
                self._write(name, data)

    def _parts(self) -> list[tuple[str, bytes]]:
        if not self.remote:
            folder = self.folder / catalog.PARTS_DIR
            files = sorted(folder.glob("*.json")) if folder.is_dir() else []
            return [(str(p), p.read_bytes()) for p in files]
        loc = self._loc().child(catalog.PARTS_DIR)
        names = sorted(n for n in loc.listing() if n.endswith(".json") and "/" not in n)
        if not names:
            return []
        try:
            data = loc.fs.cat([loc.child(n).path for n in names], on_error="raise")
        except Exception as exc:  # noqa: BLE001
            raise StorageError(f"{loc.url}: cannot read the catalog parts: {exc}") from exc
        return [(loc.child(n).url, bytes(data[loc.child(n).path])) for n in names]

    def _old_rows(self, name: str) -> list[dict[str, Any]]:
        if not self.remote:
            return catalog.read_rows(self.folder / name)
        data = self._read(name)
        return catalog.read_rows_bytes(data, _child(self.url, name)) if data else []
