"""``umi ingest``: many sessions, in parallel, into one output folder (or URL) with its catalogs.

Per session, in the process that ingests it (a task of an executor, ``schemas.executor``: a local
process pool, or Ray): skip it when its inputs (by content hash, with the options) were ingested
already and every episode file is whole; else ingest it, remove its stale episode files and commit
its catalog part; or, when it cannot be ingested, write a quarantine record
(``quarantine/<session>.json``) with the reason. A session id belongs to one source folder: a second
folder with the same id (in this run, or against what the output already holds) is a clash,
recorded as ``quarantine/<session>.clash-<tag>.json`` and never written over the first. The driver
merges the parts into the catalogs once, at the end (also when the run stops early), so no two
processes write one file (``umi_ingest.store``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from schemas import catalog
from schemas.atomic import OutputPathError
from schemas.executor import Executor, ExecutorOptions, Report, TaskFailed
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
    # The other source that holds this session id (in this run, or in the output folder): this
    # outcome is then a clash, recorded beside that session's rows and never over them.
    clashes_with: str = ""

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
            notes=tuple(self.notes),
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


def _session_id(source: str | Path) -> str:
    """The session's id from its session.json when that much can be read, else the folder name
    (a URL's last part: its session.json is read where it is downloaded, by its worker)."""
    if is_remote(source):
        return str(source).rstrip("/").rsplit("/", 1)[-1]
    source = Path(source)
    try:
        sid = json.loads((source / "session.json").read_text()).get("session_id")
        return sid if isinstance(sid, str) and sid else source.name
    except (OSError, ValueError, AttributeError):
        return source.name


def _source_key(source: str | Path) -> str:
    """A source as one string: a URL as given, a folder resolved."""
    if is_remote(source):
        return str(source).rstrip("/")
    try:
        return str(Path(source).resolve())
    except OSError:
        return str(source)


def _same_source(a: str | Path, b: str | Path) -> bool:
    """Whether catalog source ``a`` (as it was given) names the same folder or URL as ``b``."""
    return str(a) == str(b) or _source_key(a) == _source_key(b)


def _source_tag(source: str | Path) -> str:
    return hashlib.sha256(_source_key(source).encode()).hexdigest()[:8]


def _clash(source: str | Path, sid: str, holder: str, where: str) -> SessionOutcome:
    return SessionOutcome(
        str(source),
        sid,
        "quarantined",
        f"session id {sid} is already taken by {holder} ({where}): not ingested, so that "
        "session's episodes stay as they are; give this session its own session_id in its "
        "session.json, or ingest it into another folder",
        clashes_with=holder,
    )


def _record_clash(store: IngestStore, outcome: SessionOutcome) -> SessionOutcome:
    """Its own record, named by its folder too: the rows and the quarantine record under this
    session id belong to the session that holds it."""
    doc = {**outcome.quarantine_json(), "clashes_with": outcome.clashes_with}
    store.write_clash(outcome.session_id, _source_tag(outcome.source), doc)
    return outcome


def split_clashes(sources: list[str | Path]) -> tuple[list[str | Path], list[SessionOutcome]]:
    """(sources to ingest, clash outcomes): of several sources with one session id in this run
    the first is ingested, every later one is a clash. (A remote source's id is its folder name
    here; its session.json is read by its worker.)"""
    first: dict[str, str | Path] = {}
    keep: list[str | Path] = []
    clashes = []
    for source in sources:
        sid = _session_id(source)
        holder = first.setdefault(sid, source)
        if holder is source:
            keep.append(source)
        elif _same_source(holder, source):
            continue  # the same folder given twice: one task, not two writing the same files
        else:
            clashes.append(_clash(source, sid, str(holder), "an earlier folder of this run"))
    return keep, clashes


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
    sid = str(source).rstrip("/").rsplit("/", 1)[-1]  # the folder's name until it is read
    before = None
    try:
        root = local_session(str(source), store.options)
        sid = _session_id(root)
        inputs = scrub_collector(read_inputs(root), options.pseudonym_secret)
        sid = inputs.session_id
        digest = input_hash(inputs, options.key() + software_version())
        before = store.previous(sid)
        if (
            before
            and not _same_source(before.session["source"], source)
            and before.session["input_hash"] != digest
        ):
            return _record_clash(
                store, _clash(source, sid, before.session["source"], f"in {out_dir}")
            )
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
        if outcome.status == "ingested":  # a clash of this folder, since given its own id
            store.clear_clashes(_source_tag(outcome.source))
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


@dataclass(frozen=True)
class SessionTask:
    """One session to ingest: the unit of work an executor runs."""

    source: str
    out_dir: str
    options: IngestOptions
    storage_options: dict = field(default_factory=dict)


def ingest_task(task: SessionTask, report: Report) -> SessionOutcome:
    """What an executor runs per session; ``report(source, name, done, total)`` shows progress."""

    def progress(name: str, done: int, total: int) -> None:
        report(task.source, name, done, total)

    return ingest_one(task.source, task.out_dir, task.options, progress, task.storage_options)


def _unfinished(task: SessionTask, failed: TaskFailed) -> SessionOutcome:
    """The quarantine of a session whose task gave no outcome (its worker died, or a bug),
    committed by the driver since no worker did."""
    if isinstance(failed.error, OutputError | StorageError):
        raise failed.error  # the output cannot be written: no session can be
    notes = (
        traceback.format_exception(failed.error) if failed.error is not None else [failed.reason]
    )
    source = task.source
    sid = _session_id(source)
    outcome = SessionOutcome(
        task.source,
        sid,
        "quarantined",
        failed.reason,
        notes=[line for chunk in notes for line in chunk.rstrip().splitlines()],
    )
    store = IngestStore(task.out_dir, task.storage_options)
    return _commit(store, outcome, None, store.previous(sid))


def ingest_many(
    sources: Iterable[str | Path],
    out_dir: str | Path,
    options: IngestOptions,
    jobs: int = 1,
    progress: Callable[[str, str, int, int], None] | None = None,
    on_done: Callable[[SessionOutcome], None] | None = None,
    executor: ExecutorOptions | None = None,
    storage_options: dict | None = None,
) -> list[SessionOutcome]:
    """Ingest ``sources`` (folders or URLs) into ``out_dir`` (a folder or a URL), each session a
    task of ``executor`` (default: local, ``jobs`` processes) that commits its own results; the
    catalogs are merged here at the end. The outcomes as recorded, in the order sessions finished."""
    out_dir = out_dir if is_remote(out_dir) else Path(out_dir)
    storage_options = storage_options or {}
    store = IngestStore(str(out_dir), storage_options)
    try:
        store.check_writable()
    except (OutputPathError, StorageError) as exc:  # it names the folder or URL and why
        raise OutputError(str(exc)) from exc
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot write the output folder: {exc}") from exc
    outcomes: list[SessionOutcome] = []

    def finish(outcome: SessionOutcome) -> None:
        # Its episode rows are in its catalog part now: the driver keeps only the account.
        outcomes.append(replace(outcome, rows=()))
        if on_done:
            on_done(outcome)

    try:
        sources, clashes = split_clashes(list(sources))
        for clash in clashes:
            finish(_record_clash(store, clash))
        run_on = executor or ExecutorOptions(jobs=jobs)
        if run_on.kind == "local" and len(sources) <= 1:
            run_on = ExecutorOptions()  # no pool to start for one session
        tasks = (SessionTask(str(s), str(out_dir), options, storage_options) for s in sources)
        with Executor(run_on, progress) as pool:
            for task, result in pool.map(ingest_task, tasks):
                finish(_unfinished(task, result) if isinstance(result, TaskFailed) else result)
    except BaseException:
        # Whatever stopped the run, the sessions committed so far reach the catalogs if they can.
        with contextlib.suppress(Exception):
            merge_catalogs(out_dir, storage_options)
        raise
    merge_catalogs(out_dir, storage_options)
    return outcomes
