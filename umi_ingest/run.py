"""``umi ingest``: many sessions, in parallel, into one output folder with its catalogs.

Per session: skip it when its inputs (by content hash, with the options) were ingested already and
every episode file is whole; else ingest it and replace its catalog rows and stale episode files;
or, when it cannot be ingested, write a quarantine record (``quarantine/<session>.json``) with the
reason. Each session is a task of an executor (``schemas.executor``: a local process pool, or
Ray); the catalogs are written by this process only, after each session, atomically.
"""

from __future__ import annotations

import hashlib
import json
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

from schemas import catalog
from schemas.atomic import OutputPathError, writable_dir, write_text_atomic
from schemas.executor import Executor, ExecutorOptions, Report, TaskFailed
from schemas.mcap_format import read_episode_info
from schemas.versioning import software_version
from umi_ingest.inputs import IngestError, OutputError, input_hash, read_inputs
from umi_ingest.privacy import scrub_collector
from umi_ingest.session import IngestOptions, ingest_session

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


def find_sessions(paths: list[Path]) -> list[Path]:
    """Session folders among ``paths``: each is one, or a folder whose children are."""
    found = []
    for p in paths:
        p = Path(p)
        if (p / "session.json").is_file() or not p.is_dir():
            found.append(p)
        else:
            children = sorted(c for c in p.iterdir() if (c / "session.json").is_file())
            found += children or [p]
    return found


def _session_id(source: Path) -> str:
    """The session's id from its session.json when that much can be read, else the folder name."""
    try:
        sid = json.loads((source / "session.json").read_text()).get("session_id")
        return sid if isinstance(sid, str) and sid else source.name
    except (OSError, ValueError, AttributeError):
        return source.name


def _same_source(a: str, b: Path) -> bool:
    """Whether catalog source ``a`` (as it was given) names folder ``b``."""
    if a == str(b):
        return True
    try:
        return Path(a).resolve() == b.resolve()
    except OSError:
        return False


def _clash(source: Path, sid: str, holder: str, where: str) -> SessionOutcome:
    return SessionOutcome(
        str(source),
        sid,
        "quarantined",
        f"session id {sid} is already taken by {holder} ({where}): not ingested, so that "
        "session's episodes stay as they are; give this session its own session_id in its "
        "session.json, or ingest it into another folder",
        clashes_with=holder,
    )


def split_clashes(sources: list[Path]) -> tuple[list[Path], list[SessionOutcome]]:
    """(sources to ingest, clash outcomes): of several sources with one session id in this run
    the first is ingested, every later one is a clash."""
    first: dict[str, Path] = {}
    keep, clashes = [], []
    for source in map(Path, sources):
        sid = _session_id(source)
        holder = first.setdefault(sid, source)
        if _same_source(str(holder), source):  # the same folder twice: skipped the second time
            keep.append(source)
        else:
            clashes.append(_clash(source, sid, str(holder), "an earlier folder of this run"))
    return keep, clashes


def _whole(path: Path) -> bool:
    try:
        read_episode_info(path)
        return True
    except Exception:  # noqa: BLE001 - any unreadable file is simply not done
        return False


def _previous(out_dir: Path, session_id: str) -> dict | None:
    rows = catalog.read_rows(out_dir / catalog.SESSIONS_FILE)
    return next((r for r in rows if r["session_id"] == session_id), None)


def ingest_one(
    source: Path, out_dir: Path, options: IngestOptions, progress=None
) -> SessionOutcome:
    """One session, never raising for the session's own faults (they become a quarantine)."""
    sid = _session_id(source)
    try:
        inputs = scrub_collector(read_inputs(source), options.pseudonym_secret)
        sid = inputs.session_id
        digest = input_hash(inputs, options.key() + software_version())
        before = _previous(out_dir, sid)
        if before and not _same_source(before["source"], source) and before["input_hash"] != digest:
            return _clash(source, sid, before["source"], f"in {out_dir / catalog.SESSIONS_FILE}")
        if (
            before
            and before["status"] == "ingested"
            and before["input_hash"] == digest
            and all(_whole(out_dir / f"{e}.mcap") for e in before["episodes"])
        ):
            return SessionOutcome(
                str(source),
                sid,
                "skipped",
                "unchanged since the last ingest",
                episodes=list(before["episodes"]),
                frames_in=before["frames_in"],
                frames_written=before["frames_written"],
                drops=json.loads(before["drops_json"]),
                input_hash=digest,
            )
        result = ingest_session(inputs, out_dir, options, digest, progress)
    except IngestError as exc:
        notes = [str(p) for p in exc.problems]
        return SessionOutcome(
            str(source), sid, "quarantined", str(exc).splitlines()[0], notes=notes
        )
    except OutputError:
        raise
    except Exception as exc:  # noqa: BLE001 - a bug must not hide a session: quarantine it
        return SessionOutcome(
            str(source),
            sid,
            "quarantined",
            f"unexpected {type(exc).__name__}: {exc}",
            notes=traceback.format_exc().splitlines(),
        )
    return SessionOutcome(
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


def _source_tag(source: str) -> str:
    return hashlib.sha256(str(Path(source).resolve()).encode()).hexdigest()[:8]


def record(out_dir: Path, outcome: SessionOutcome) -> SessionOutcome:
    """Catalog rows, stale files and quarantine records for one finished session; the outcome
    as recorded (a quarantined session keeps the episodes of its last good ingest)."""
    if outcome.status == "skipped":
        return outcome
    tag = _source_tag(outcome.source)
    if outcome.clashes_with:
        # Its own record, named by its folder too: the rows and the quarantine record under this
        # session id belong to the session that holds it.
        record_path = out_dir / "quarantine" / f"{outcome.session_id}.clash-{tag}.json"
        record_path.parent.mkdir(exist_ok=True)
        doc = {**outcome.quarantine_json(), "clashes_with": outcome.clashes_with}
        write_text_atomic(record_path, json.dumps(doc, indent=2))
        return outcome
    quarantine = out_dir / "quarantine" / f"{outcome.session_id}.json"
    before = _previous(out_dir, outcome.session_id)
    old_episodes = set(before["episodes"]) if before else set()
    if outcome.status == "quarantined":
        quarantine.parent.mkdir(exist_ok=True)
        write_text_atomic(quarantine, json.dumps(outcome.quarantine_json(), indent=2))
    elif quarantine.exists():
        quarantine.unlink()
    if outcome.status == "ingested":  # a clash of this folder, since given its own session id
        for old_clash in (out_dir / "quarantine").glob(f"*.clash-{tag}.json"):
            old_clash.unlink()
    if outcome.status == "quarantined":
        # Whole episodes of an earlier good ingest stay: they were made from data that was fine.
        outcome = replace(outcome, episodes=sorted(old_episodes))
    for stale in old_episodes - set(outcome.episodes):
        (out_dir / f"{stale}.mcap").unlink(missing_ok=True)
    version = software_version()
    catalog.upsert(
        out_dir / catalog.EPISODES_FILE,
        catalog.EPISODE_COLUMNS,
        "episode_id",
        outcome.rows,
        replace=old_episodes if outcome.status == "ingested" else set(),
    )
    catalog.upsert(
        out_dir / catalog.SESSIONS_FILE,
        catalog.SESSION_COLUMNS,
        "session_id",
        [outcome.session_row(version)],
        replace=set(),
    )
    return outcome


@dataclass(frozen=True)
class SessionTask:
    """One session to ingest: the unit of work an executor runs."""

    source: str
    out_dir: str
    options: IngestOptions


def ingest_task(task: SessionTask, report: Report) -> SessionOutcome:
    """What an executor runs per session; ``report(source, name, done, total)`` shows progress."""

    def progress(name: str, done: int, total: int) -> None:
        report(task.source, name, done, total)

    return ingest_one(Path(task.source), Path(task.out_dir), task.options, progress)


def _unfinished(task: SessionTask, failed: TaskFailed) -> SessionOutcome:
    """The quarantine of a session whose task gave no outcome (its worker died, or a bug)."""
    if isinstance(failed.error, OutputError):
        raise failed.error  # the output folder cannot be written: no session can be
    source = Path(task.source)
    notes = (
        traceback.format_exception(failed.error) if failed.error is not None else [failed.reason]
    )
    return SessionOutcome(
        task.source,
        _session_id(source),
        "quarantined",
        failed.reason,
        notes=[line for chunk in notes for line in chunk.rstrip().splitlines()],
    )


def ingest_many(
    sources: Iterable[Path],
    out_dir: Path,
    options: IngestOptions,
    jobs: int = 1,
    progress: Callable[[str, str, int, int], None] | None = None,
    on_done: Callable[[SessionOutcome], None] | None = None,
    executor: ExecutorOptions | None = None,
) -> list[SessionOutcome]:
    """Ingest ``sources`` into ``out_dir``, each session a task of ``executor`` (default: local,
    ``jobs`` processes); the outcomes as recorded, in the order the sessions finished."""
    out_dir = Path(out_dir)
    try:
        writable_dir(out_dir)
    except OutputPathError as exc:
        raise OutputError(str(exc)) from None
    outcomes: list[SessionOutcome] = []
    sources, clashes = split_clashes(list(sources))

    def finish(outcome: SessionOutcome) -> None:
        try:
            outcome = record(out_dir, outcome)
        except OSError as exc:
            raise OutputError(f"{out_dir}: cannot write the catalogs: {exc}") from exc
        # Its episode rows are in the catalog now: the driver keeps only the account.
        outcomes.append(replace(outcome, rows=()))
        if on_done:
            on_done(outcome)

    for clash in clashes:
        finish(clash)
    run_on = executor or ExecutorOptions(jobs=jobs)
    if run_on.kind == "local" and len(sources) <= 1:
        run_on = ExecutorOptions()  # no pool to start for one session
    tasks = (SessionTask(str(s), str(out_dir), options) for s in sources)
    with Executor(run_on, progress) as pool:
        for task, result in pool.map(ingest_task, tasks):
            finish(_unfinished(task, result) if isinstance(result, TaskFailed) else result)
    return outcomes
