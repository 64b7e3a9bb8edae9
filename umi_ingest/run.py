"""``umi ingest``: many sessions, in parallel, into one output folder (or URL) with its catalogs.

Per session, in the process that ingests it: skip it when its inputs (by content hash, with the
options) were ingested already and every episode file is whole; else ingest it, remove its stale
episode files and commit its catalog part; or, when it cannot be ingested, write a quarantine
record (``quarantine/<session>.json``) with the reason. The driver merges the parts into the
catalogs once, at the end (also when the run stops early), so no two processes write one file
(``umi_ingest.store``).
"""

from __future__ import annotations

import contextlib
import json
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Literal

from schemas import catalog
from schemas.storage import StorageError, is_remote
from schemas.versioning import software_version
from umi_ingest.inputs import IngestError, OutputError, input_hash, read_inputs
from umi_ingest.privacy import scrub_collector
from umi_ingest.session import IngestOptions, ingest_session
from umi_ingest.store import IngestStore, drop_session_copy, local_session, session_children

Status = Literal["ingested", "skipped", "quarantined"]
STATUSES: tuple[Status, ...] = ("ingested", "skipped", "quarantined")


@dataclass(frozen=True)
class SessionOutcome:
    """What became of one session: the sessions.parquet row, and the episode rows it wrote."""

    source: str
    session_id: str
    status: Status
    reason: str = ""
    episodes: list[str] = field(default_factory=list)
    frames_in: int = 0
    frames_written: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    rows: tuple[catalog.EpisodeRow, ...] = ()  # episodes.parquet rows of an ingested session
    input_hash: str = ""
    clock: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"session {self.session_id}: status {self.status!r} not in {STATUSES}")
        if self.status == "quarantined" and not self.reason:
            raise ValueError(f"session {self.session_id}: quarantined without a reason")

    @property
    def raw_used_fraction(self) -> float:
        return self.frames_written / self.frames_in if self.frames_in else 0.0

    def quarantine_json(self) -> dict:
        """The ``quarantine/<session>.json`` record."""
        return {
            "session": self.session_id,
            "source": self.source,
            "reason": self.reason,
            "details": self.notes,
        }

    def session_row(self, version: str) -> catalog.SessionRow:
        """Its sessions.parquet row."""
        return catalog.SessionRow(
            session_id=self.session_id,
            source=self.source,
            status=self.status,
            reason=self.reason,
            input_hash=self.input_hash,
            episodes=tuple(self.episodes),
            frames_in=self.frames_in,
            frames_written=self.frames_written,
            drops_json=json.dumps(self.drops, sort_keys=True),
            raw_used_fraction=self.raw_used_fraction,
            software_version=version,
        )


def find_sessions(paths: list[str | Path], storage_options: dict | None = None) -> list[str | Path]:
    """Session folders among ``paths``: each is one, or a folder whose children are. A URL
    (``s3://bucket/raw``) is listed in its store."""
    found: list[str | Path] = []
    for p in paths:
        if is_remote(p):
            urls = session_children(str(p), storage_options or {})
            found += urls or [str(p).rstrip("/")]
            continue
        p = Path(p)
        if (p / "session.json").is_file() or not p.is_dir():
            found.append(p)
        else:
            folders = sorted(c for c in p.iterdir() if (c / "session.json").is_file())
            found += folders or [p]
    return found


def _session_id(source: Path) -> str:
    """The session's id from its session.json when that much can be read, else the folder name."""
    try:
        sid = json.loads((source / "session.json").read_text()).get("session_id")
        return sid if isinstance(sid, str) and sid else source.name
    except (OSError, ValueError, AttributeError):
        return source.name


def ingest_one(
    source: str | Path,
    out_dir: str | Path,
    options: IngestOptions,
    progress=None,
    storage_options: dict | None = None,
) -> SessionOutcome:
    """One session, read, ingested and committed to ``out_dir`` (a folder or a URL) by the
    calling process; never raising for the session's own faults (they become a quarantine). The
    local copy of a remote session is removed afterwards: a node's scratch disk holds only the
    sessions it is working on (a re-run downloads a session again to hash it; it uploads nothing
    when nothing changed)."""
    try:
        return _ingest_one(source, out_dir, options, progress, storage_options)
    finally:
        if is_remote(source):
            drop_session_copy(str(source))


def _ingest_one(source, out_dir, options, progress, storage_options) -> SessionOutcome:
    store = IngestStore(str(out_dir), storage_options or {})
    sid = str(source).rstrip("/").rsplit("/", 1)[-1]
    before = None
    try:
        root = local_session(str(source), store.options)
        sid = _session_id(root)
        inputs = scrub_collector(read_inputs(root), options.pseudonym_secret)
        sid = inputs.session_id
        digest = input_hash(inputs, options.key() + software_version())
        before = store.previous(sid)
        if store.is_done(before, digest):
            assert before is not None
            return SessionOutcome(
                str(source),
                sid,
                "skipped",
                "unchanged since the last ingest",
                episodes=list(before.session["episodes"]),
                frames_in=before.session["frames_in"],
                frames_written=before.session["frames_written"],
                drops=json.loads(before.session["drops_json"]),
                input_hash=digest,
            )
        with store.episode_folder() as work:
            result = ingest_session(inputs, work, options, digest, progress)
            outcome = SessionOutcome(
                str(source),
                sid,
                "ingested",
                episodes=[r.episode_id for r in result.episodes],
                frames_in=result.frames_in,
                frames_written=result.frames_written,
                drops=dict(result.drops),
                notes=list(result.notes),
                rows=result.episodes,
                input_hash=digest,
                clock=dict(result.clock),
            )
            return _commit(store, outcome, work, before)
    except IngestError as exc:
        notes = [str(p) for p in exc.problems]
        outcome = SessionOutcome(
            str(source), sid, "quarantined", str(exc).splitlines()[0], notes=notes
        )
    except (OutputError, StorageError):
        raise
    except Exception as exc:  # noqa: BLE001 - a bug must not hide a session: quarantine it
        outcome = SessionOutcome(
            str(source),
            sid,
            "quarantined",
            f"unexpected {type(exc).__name__}: {exc}",
            notes=traceback.format_exc().splitlines(),
        )
    if before is None:
        before = store.previous(sid)
    return _commit(store, outcome, None, before)


def _commit(store: IngestStore, outcome: SessionOutcome, work, before) -> SessionOutcome:
    """Commit one finished session (its worker's last step); the outcome as recorded (a
    quarantined session keeps the episodes, and their rows, of its last good ingest)."""
    quarantine = None
    if outcome.status == "quarantined":
        quarantine = outcome.quarantine_json()
        kept = before.episodes if before else ()
        outcome = replace(outcome, episodes=sorted(e.episode_id for e in kept), rows=kept)
    try:
        store.commit(
            outcome.session_row(software_version()), outcome.rows, work, before, quarantine
        )
    except StorageError:
        raise
    except OSError as exc:
        raise OutputError(f"{store.url}: cannot write the session's output: {exc}") from exc
    return outcome


def merge_catalogs(out_dir: str | Path, storage_options: dict | None = None) -> None:
    """``episodes.parquet`` and ``sessions.parquet`` from the sessions' parts (the driver, once)."""
    try:
        IngestStore(str(out_dir), storage_options or {}).merge()
    except StorageError:
        raise
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot write the catalogs: {exc}") from exc


def _worker(
    source: str, out_dir: str, options: IngestOptions, queue, storage_options: dict | None = None
) -> SessionOutcome:
    def progress(name: str, done: int, total: int) -> None:
        queue.put((source, name, done, total))

    return ingest_one(source, out_dir, options, progress, storage_options)


def ingest_many(
    sources: list[str | Path],
    out_dir: str | Path,
    options: IngestOptions,
    jobs: int = 1,
    progress: Callable[[str, str, int, int], None] | None = None,
    on_done: Callable[[SessionOutcome], None] | None = None,
    storage_options: dict | None = None,
) -> list[SessionOutcome]:
    """Ingest ``sources`` (folders or URLs) into ``out_dir`` (a folder or a URL); each session is
    committed by the process that ingests it, the catalogs merged here at the end."""
    out_dir = out_dir if is_remote(out_dir) else Path(out_dir)
    storage_options = storage_options or {}
    try:
        IngestStore(str(out_dir), storage_options).check_writable()
    except StorageError as exc:  # it names the URL and why
        raise OutputError(str(exc)) from exc
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot write the output folder: {exc}") from exc
    outcomes: list[SessionOutcome] = []
    try:
        _ingest_all(sources, out_dir, options, jobs, progress, on_done, storage_options, outcomes)
    except BaseException:
        # Whatever stopped the run, the sessions committed so far reach the catalogs if they can.
        with contextlib.suppress(Exception):
            merge_catalogs(out_dir, storage_options)
        raise
    merge_catalogs(out_dir, storage_options)
    return outcomes


def _ingest_all(sources, out_dir, options, jobs, progress, on_done, storage_options, outcomes):

    def finish(outcome: SessionOutcome) -> None:
        outcomes.append(outcome)
        if on_done:
            on_done(outcome)

    if jobs <= 1 or len(sources) <= 1:
        for s in sources:
            cb = (lambda n, d, t, s=s: progress(str(s), n, d, t)) if progress else None
            finish(ingest_one(s, out_dir, options, cb, storage_options))
        return outcomes
    # Spawned, not forked: forking a process that already runs decoder and BLAS threads can leave
    # a child holding a lock no thread will release (seen as crashes under load).
    context = get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=context) as pool:
        queue = manager.Queue()
        futures = [
            pool.submit(_worker, str(s), str(out_dir), options, queue, storage_options)
            for s in sources
        ]
        pending = set(futures)
        while pending:
            while not queue.empty():
                item = queue.get()
                if progress:
                    progress(*item)
            done = [f for f in pending if f.done()]
            for f in done:
                pending.discard(f)
                finish(f.result())
            if pending:
                try:
                    item = queue.get(timeout=0.2)
                    if progress:
                        progress(*item)
                except Exception:  # noqa: BLE001 - queue.Empty: nothing new to show yet
                    pass
    return outcomes
