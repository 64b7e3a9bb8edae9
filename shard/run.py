"""``run_shard``: episodes in, training shards + instructions + stats + manifest out, resumable.

Order and splits (all a function of the episode ids and ``seed``, so reproducible): episodes are
split and ordered by ``schemas.split.assign_split`` (the one rule the tokenizer uses too), and
each episode's samples go in frame order; training shards in ``OUT/``, validation shards in
``OUT/val/``, each numbered from 0. ``manifest.json`` (``schemas.shard_manifest.Manifest``)
records the split.

Work happens in ``OUT/.work/``: each episode's account and chunks go there (``shard.episode``).
With ``jobs > 1`` or the Ray executor, tasks of consecutive episodes (``episode_groups``; spawned
processes or Ray tasks, ``schemas.executor``) also spool the episodes' samples there and this
process copies them into the shards in the order above; with one local job the samples go straight
into the shards. The order is the same either way, so neither ``--jobs`` nor ``--executor`` ever
changes a byte. ``OUT/.work/journal.json`` records every shard renamed into place and how many
samples of each split they hold; a re-run with the same inputs and options reads it, keeps those
shards, skips what they hold (without encoding their images) and carries on, so an interrupted run
ends with the same shards as an uninterrupted one. When everything is written, ``.work`` is
removed; a re-run that finds a manifest with the same fingerprint and its shards, each with the
size and sha256 it records, is up to date and writes nothing. A shard that no longer matches
(damaged since) makes the run write the folder again, and the account lists it
(``ShardAccount.redone``).

Inputs, ``--labels-dir`` and ``OUT`` may be URLs (``schemas.storage``): remote inputs are
downloaded into a scratch folder first; a remote ``OUT`` is built in a local scratch folder kept
for its URL (so an interrupted run resumes there) and then pushed: each file the store does not
already hold uploaded in one request, ``manifest.json`` last (the set's commit marker), shards of
an earlier, longer set removed after it. A remote set whose manifest has the fingerprint and whose
shards have the listed sizes is up to date: nothing is uploaded.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from fnmatch import fnmatch
from itertools import islice
from os import PathLike
from pathlib import Path

import numpy as np

from schemas import shard_format as S
from schemas.atomic import write_text_atomic
from schemas.executor import Executor, ExecutorKind, ExecutorOptions, TaskFailed
from schemas.hashing import sha256_file
from schemas.labels import labels_path_for
from schemas.shard_manifest import (
    ActionInfo,
    EpisodeEntry,
    FailedEpisode,
    FilteredEpisode,
    ImageInfo,
    Manifest,
    ManifestError,
    ShardEntry,
    Software,
    SplitInfo,
    read_manifest,
    split_folder,
    write_manifest,
)
from schemas.shard_tar import iter_samples
from schemas.split import SPLITS, EpisodeSplit, assign_split
from schemas.stats import STATS_FILE
from schemas.storage import (
    Location,
    fetch,
    is_remote,
    local_folder,
    local_inputs,
    location,
    push,
    scratch_dir,
)
from schemas.verify import Failure, shard_mismatches
from schemas.versioning import SHARD, SHARD_MANIFEST, software_version
from shard.episode import (
    EpisodeJob,
    EpisodePlan,
    ImageTransform,
    encode_group,
    failed_account,
    plan_episode,
    plan_samples,
    save_account,
    spool_paths,
)
from shard.inputs import EpisodeInput, InputError, find_episodes, matches, parse_where, qc_errors
from shard.stats import action_stats, stats_document
from shard.writer import RollingShards

__all__ = ["ShardOptions", "ShardAccount", "run_shard", "SPLITS", "WORK_DIR"]

WORK_DIR = ".work"
JOURNAL = "journal.json"

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class ShardOptions:
    val_fraction: float = 0.05
    seed: int = 0
    shard_samples: int = 20_000
    shard_bytes: int = 1_000_000_000
    jpeg_quality: int = 90
    where: str | None = None
    labels_dir: str | Path | None = None  # sidecars as DIR/{episode_id}.labels.json; else beside
    jobs: int = 1
    image_transform: ImageTransform | None = None  # (side, rgb) -> rgb, before the resize
    executor: ExecutorKind = "local"  # where the episode groups are encoded (schemas.executor)
    ray_address: str | None = None  # with executor "ray": the cluster to join; None: start one
    include_flagged: bool = False  # also episodes `umi qc detect` flagged with error severity
    storage_options: dict | None = None  # fsspec options of URL inputs and outputs (not in key)

    def check(self) -> None:
        if not 0 <= self.val_fraction < 1:
            raise InputError(f"--split: val fraction must be in [0, 1), got {self.val_fraction}")
        if self.shard_samples < 1 or self.shard_bytes < 1:
            raise InputError("--shard-samples and --shard-bytes must be positive")
        if not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"--jpeg-quality must be 1..100, got {self.jpeg_quality}")
        if self.jobs < 1:
            raise InputError(f"--jobs must be at least 1, got {self.jobs}")

    def key(self) -> dict:
        """What the output depends on besides the inputs (``jobs`` and the executor are not)."""
        t = self.image_transform
        return {
            "val_fraction": self.val_fraction,
            "seed": self.seed,
            "shard_samples": self.shard_samples,
            "shard_bytes": self.shard_bytes,
            "jpeg_quality": self.jpeg_quality,
            "where": self.where or "",
            "image_transform": None if t is None else _transform_name(t),
            "include_flagged": self.include_flagged,
        }


@dataclass(frozen=True)
class ShardAccount:
    """What a run did: frames in = samples written + frames dropped (by reason)."""

    out_dir: Path | str  # a URL for a remote set
    manifest: Manifest
    up_to_date: bool = False
    # Shards of an up-to-date folder that no longer matched its manifest: the run wrote them again.
    redone: tuple[Failure, ...] = ()

    @property
    def frames_in(self) -> int:
        m = self.manifest
        left_out = (*m.filtered, *m.qc_excluded)
        return sum(e.frames for e in m.episodes) + sum(f.frames for f in left_out)

    @property
    def samples(self) -> dict[str, int]:  # per split
        return {s: v.samples for s, v in self.manifest.splits.items()}

    @property
    def shards(self) -> dict[str, int]:  # per split
        return {s: v.shards for s, v in self.manifest.splits.items()}

    @property
    def dropped(self) -> dict[str, int]:
        return dict(self.manifest.dropped)

    @property
    def filtered(self) -> tuple[FilteredEpisode, ...]:
        return self.manifest.filtered

    @property
    def qc_excluded(self) -> tuple[FilteredEpisode, ...]:
        return self.manifest.qc_excluded

    @property
    def failed(self) -> tuple[FailedEpisode, ...]:
        return self.manifest.failed

    @property
    def ok(self) -> bool:
        return not self.failed and sum(self.samples.values()) > 0


def _split_dir(out_dir: Path, split: str) -> Path:
    return out_dir / split_folder(split)


def _shard_files(out_dir: Path) -> list[Path]:
    return [p for s in SPLITS for p in sorted(_split_dir(out_dir, s).glob(S.SHARD_GLOB))]


def _up_to_date(out_dir: Path, fingerprint: str) -> tuple[Manifest | None, list[Failure]]:
    """(the manifest, []) when the folder holds exactly what this run would write; else (None,
    the shards that no longer match it: damaged since, so written again)."""
    try:
        manifest = read_manifest(out_dir / S.MANIFEST_FILE)
    except ManifestError:  # missing or damaged: written again
        return None, []
    if manifest.fingerprint != fingerprint:
        return None, []
    damaged = shard_mismatches(out_dir, manifest)  # sha256 of every shard, not just the size
    return (None, damaged) if damaged else (manifest, [])


def _remote_up_to_date(dest: Location, fingerprint: str) -> Manifest | None:
    held = dest.listing()
    if S.MANIFEST_FILE not in held:
        return None
    with tempfile.TemporaryDirectory() as scratch:
        try:
            manifest = read_manifest(fetch(dest.child(S.MANIFEST_FILE), Path(scratch))[0])
        except ManifestError:
            return None
    if manifest.fingerprint != fingerprint:
        return None
    if any(
        held.get(shard.name) is None or held[shard.name].size != shard.bytes
        for shard in manifest.shards
    ):
        return None
    listed = {s.name for s in manifest.shards}
    if any(fnmatch(rel, p) and rel not in listed for rel in held for p in PUBLISHED_SHARDS):
        return None
    return manifest


# A remote set's shards: objects of these names that the manifest does not list are stale.
PUBLISHED_SHARDS = (S.SHARD_GLOB, f"{split_folder('val')}/{S.SHARD_GLOB}")


def _publish(out_dir: Path, dest: Location) -> None:
    """Upload a set built in ``out_dir`` to ``dest``: manifest.json last, stale shards removed."""
    push(
        out_dir,
        dest,
        skip=[f"{WORK_DIR}/*"],
        last=[S.MANIFEST_FILE],
        prune=[*PUBLISHED_SHARDS, STATS_FILE],
    )


def _prepare(out_dir: Path, fingerprint: str) -> dict:
    """The journal to resume from, or a fresh one (clearing our own earlier output)."""
    work = out_dir / WORK_DIR
    journal_path = work / JOURNAL
    if journal_path.exists():
        try:
            journal = json.loads(journal_path.read_text(encoding="utf-8"))
        except ValueError:
            journal = {}
        if journal.get("fingerprint") == fingerprint:
            for p in out_dir.rglob("*" + S.SHARD_TMP_SUFFIX):
                p.unlink()
            return journal
    ours = (out_dir / S.MANIFEST_FILE).exists() or work.exists()
    if _shard_files(out_dir) and not ours:
        raise InputError(
            f"{out_dir}: holds shard-*.tar files that `umi shard` did not write (no manifest.json); "
            "use an empty or new folder"
        )
    if work.exists():
        shutil.rmtree(work)
    for p in _shard_files(out_dir):
        p.unlink()
    (work / "spool").mkdir(parents=True)
    journal = {
        "fingerprint": fingerprint,
        "shards": {s: [] for s in SPLITS},
        "committed": {s: 0 for s in SPLITS},
    }
    write_text_atomic(journal_path, json.dumps(journal, sort_keys=True))
    return journal


def _load_result(json_path: Path) -> dict | None:
    try:
        return json.loads(json_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


# About this many frames make one task of the executor (a couple of minutes of video at 30 fps):
# short episodes travel together, a long one alone.
GROUP_FRAMES = 3600


def episode_groups(
    episodes: Sequence[str], frames: Callable[[str], int | None], workers: int
) -> list[tuple[str, ...]]:
    """``episodes`` cut, in order, into the executor's tasks: consecutive episodes of about
    ``GROUP_FRAMES`` frames (one of unknown length alone), and at least two tasks per worker while
    there are episodes enough."""
    most = max(1, -(-len(episodes) // (2 * workers)))
    groups: list[tuple[str, ...]] = []
    group: list[str] = []
    n = 0
    for e in episodes:
        f = frames(e)
        if group and (len(group) >= most or f is None or n + f > GROUP_FRAMES):
            groups.append(tuple(group))
            group, n = [], 0
        group.append(e)
        n += GROUP_FRAMES if f is None else f
    if group:
        groups.append(tuple(group))
    return groups


class _Runner:
    """Hands out each episode's account, then its samples, in the shard order: spooled by the
    executor's tasks (``--jobs N > 1`` or ``--executor ray``), left in the spool by an earlier run,
    or (one local job) planned right here. In-process, the next episode is planned (its file read,
    its chunks computed) in a thread while this one's images are encoded: one plan ahead, so memory
    stays that of two episodes however many there are."""

    def __init__(
        self,
        jobs: dict[str, EpisodeJob],
        order: list[str],
        executor: ExecutorOptions,
        frames: Callable[[str], int | None],
    ):
        self.jobs = jobs
        self.after = dict(zip(order, order[1:], strict=False))  # the next episode in shard order
        # In-process: the plan behind an account just made.
        self.plans: dict[str, EpisodePlan | dict] = {}
        self.ready: dict[str, dict] = {}  # accounts from the executor, not yet handed out
        pending = [e for e in order if not spool_paths(jobs[e].spool, e)[2].exists()]
        self.by_task = set() if executor.in_process else set(pending)
        self.pool: Executor | None = None
        self.planner: ThreadPoolExecutor | None = None
        self.ahead: dict[str, Future] = {}  # in-process: the next episode's plan, being made
        if self.by_task:
            self.pool = Executor(executor).__enter__()
            groups = episode_groups(pending, frames, executor.jobs)
            self.accounts = self.pool.map(
                encode_group, (tuple(jobs[e] for e in g) for g in groups), ordered=True
            )
        elif pending:
            self.planner = ThreadPoolExecutor(1, thread_name_prefix="plan")

    def _plan(self, episode_id: str) -> EpisodePlan | dict:
        planned = self.ahead.pop(episode_id, None)
        return planned.result() if planned is not None else plan_episode(self.jobs[episode_id])

    def _plan_next(self, episode_id: str) -> None:
        """Start planning the episode after ``episode_id`` if this process will plan it."""
        if self.planner is None:
            return
        e = self.after.get(episode_id)
        if (
            e is not None
            and e not in self.ahead
            and not spool_paths(self.jobs[e].spool, e)[2].exists()
        ):
            self.ahead[e] = self.planner.submit(plan_episode, self.jobs[e])

    def result(self, episode_id: str) -> dict:
        """The episode's account; with tasks, its spool is written (or there from a past run)."""
        job = self.jobs[episode_id]
        if episode_id in self.by_task:
            while episode_id not in self.ready:
                group, accounts = next(self.accounts)
                if isinstance(accounts, TaskFailed):
                    accounts = [failed_account(j, f"{j.path}: {accounts.reason}") for j in group]
                self.ready.update((j.episode_id, a) for j, a in zip(group, accounts, strict=True))
            self.by_task.discard(episode_id)
            return self.ready.pop(episode_id)
        result = _load_result(spool_paths(job.spool, episode_id)[2])
        if result is not None:
            return result
        plan = self._plan(episode_id)
        if not isinstance(plan, dict):
            self.plans[episode_id] = plan
        return save_account(plan)

    def samples(self, episode_id: str, skip: int) -> Iterator[dict]:
        """The episode's samples from the ``skip``-th: from its spool, else encoded right here."""
        tar_path = spool_paths(self.jobs[episode_id].spool, episode_id)[0]
        plan = self.plans.pop(episode_id, None)
        samples: Iterator[dict]
        if tar_path.exists():
            samples = islice(iter_samples(tar_path), skip, None)
        else:
            plan = plan if plan is not None else self._plan(episode_id)
            samples = iter(()) if isinstance(plan, dict) else plan_samples(plan, skip)
        # The next plan (a file read: Python, holding the GIL) starts once this episode's first
        # sample is out, not while its camera streams start.
        first = next(samples, None)
        self._plan_next(episode_id)
        if first is not None:
            yield first
            yield from samples

    def forget(self, episode_id: str) -> None:
        self.plans.pop(episode_id, None)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
        if self.planner is not None:
            self.planner.shutdown(wait=True, cancel_futures=True)


def run_shard(
    sources: Sequence[str | PathLike],
    out_dir: str | PathLike,
    options: ShardOptions = ShardOptions(),
    *,
    progress: Progress | None = None,
    on_shard: Callable[[str, dict], None] | None = None,
    after_write: Callable[[Path], None] | None = None,
) -> ShardAccount:
    """Write the shards of ``sources`` (episode files, folders, catalogs) into ``out_dir``.

    ``progress(name, done, total)`` for a progress bar; ``on_shard(split, entry)`` after each shard
    is in place and journaled (from the writer's closing thread, ``shard.writer``, in order);
    ``after_write(out_dir)`` once everything is written (also when it was already up to date):
    where ``umi shard --tokenizer`` adds the action tokens. Raises
    :class:`InputError` for bad usage or input.
    """
    options.check()
    executor = ExecutorOptions(
        kind=options.executor, jobs=options.jobs, ray_address=options.ray_address
    )
    dest = location(out_dir, options.storage_options) if is_remote(out_dir) else None
    out_dir = scratch_dir(dest.url, "shards") if dest else Path(out_dir)
    progress = progress or (lambda *_: None)
    conditions = parse_where(options.where)
    if options.labels_dir is not None and is_remote(options.labels_dir):
        copy = local_folder(str(options.labels_dir), options.storage_options, ["*.labels.json"])
        options = replace(options, labels_dir=copy)
    inputs = find_episodes(local_inputs(sources, options.storage_options))
    if not inputs:
        raise InputError("no episodes given")
    selected: list[EpisodeInput] = []
    filtered: list[FilteredEpisode] = []
    qc_excluded: list[FilteredEpisode] = []
    qc: dict = {}
    for item in inputs:
        why = matches(item, conditions, qc)
        flagged = None if options.include_flagged or why else qc_errors(item, qc)
        if why is None and flagged is None:
            selected.append(item)
            continue
        frames = item.row.get("frames")
        left_out = FilteredEpisode(
            episode=item.episode_id,
            file=item.path.name,
            frames=int(frames) if frames is not None else 0,
            reason=why or f"QC error flags: {flagged} (--include-flagged shards it anyway)",
        )
        (filtered if why else qc_excluded).append(left_out)
    if options.labels_dir is not None and not Path(options.labels_dir).is_dir():
        raise InputError(f"--labels: {options.labels_dir} is not a folder")

    def labels_of(item: EpisodeInput) -> Path | None:
        if options.labels_dir is not None:
            p = Path(options.labels_dir) / f"{item.episode_id}.labels.json"
        else:
            p = labels_path_for(item.path)
        return p if p.is_file() else None

    by_id = {item.episode_id: item for item in selected}
    labels = {e: labels_of(item) for e, item in by_id.items()}
    hashes = {e: sha256_file(item.path) for e, item in by_id.items()}
    labels_hashes = {e: (sha256_file(p) if p else None) for e, p in labels.items()}
    splits = assign_split(by_id, options.val_fraction, options.seed)
    fingerprint = (
        "sha256:"
        + hashlib.sha256(
            json.dumps(
                {
                    "software": software_version(),
                    "schema_version": SHARD,
                    "options": options.key(),
                    "episodes": [[e, hashes[e], labels_hashes[e]] for e in sorted(by_id)],
                    "filtered": sorted(f.episode for f in filtered),
                    "qc_excluded": sorted(f.episode for f in qc_excluded),
                },
                sort_keys=True,
            ).encode()
        ).hexdigest()
    )

    out_dir.mkdir(parents=True, exist_ok=True)
    if dest is not None and after_write is None:
        manifest = _remote_up_to_date(dest, fingerprint)
        if manifest is not None:
            return _account(dest.url, manifest, up_to_date=True)
    manifest, damaged = _up_to_date(out_dir, fingerprint)
    if manifest is not None:
        if after_write is not None:
            after_write(out_dir)
        if dest is not None:
            _publish(out_dir, dest)
            return _account(dest.url, manifest, up_to_date=True)
        return _account(out_dir, manifest, up_to_date=True)

    journal = _prepare(out_dir, fingerprint)
    work = out_dir / WORK_DIR
    spool = work / "spool"
    jobs = {
        e: EpisodeJob(
            path=by_id[e].path,
            episode_id=e,
            labels_path=labels[e],
            spool=spool,
            jpeg_quality=options.jpeg_quality,
            image_transform=options.image_transform,
        )
        for e in by_id
    }
    order = [e for s in SPLITS for e in splits.episodes(s)]

    def frames_of(e: str) -> int | None:
        frames = by_id[e].row.get("frames")
        return int(frames) if frames is not None else None

    runner = _Runner(jobs, order, executor, frames_of)
    results: dict[str, dict] = {}
    done = 0
    progress("episodes", 0, len(order))
    try:
        for split in SPLITS:
            folder = _split_dir(out_dir, split)
            committed = journal["committed"][split]
            # Episodes whose samples are all in closed shards, waiting for their spool to go.
            consumed: list[tuple[int, str]] = []

            def on_close(entry: dict, split=split, consumed=consumed) -> None:
                journal["shards"][split].append(entry)
                journal["committed"][split] += entry["samples"]
                write_text_atomic(work / JOURNAL, json.dumps(journal, sort_keys=True))
                while consumed and consumed[0][0] <= journal["committed"][split]:
                    spool_paths(spool, consumed.pop(0)[1])[0].unlink(missing_ok=True)
                progress(f"{split} shards", len(journal["shards"][split]), 0)
                if on_shard is not None:
                    on_shard(split, entry)

            sink = RollingShards(
                folder,
                options.shard_samples,
                options.shard_bytes,
                on_close,
                start_index=len(journal["shards"][split]),
            )
            pos = 0
            try:
                for e in splits.episodes(split):
                    result = runner.result(e)
                    results[e] = result
                    n = result.get("samples", 0)
                    if pos + n > committed:
                        for sample in runner.samples(e, skip=max(0, committed - pos)):
                            sink.write(sample)
                        consumed.append((pos + n, e))
                    else:
                        runner.forget(e)
                        spool_paths(spool, e)[0].unlink(missing_ok=True)
                    pos += n
                    done += 1
                    progress("episodes", done, len(order))
                sink.close_shard()
                sink.shutdown()
            except BaseException:
                sink.abandon()
                raise
            # A resumed run may find shards past the end from an earlier, longer attempt.
            n_shards = len(journal["shards"][split])
            for p in sorted(folder.glob(S.SHARD_GLOB)):
                if int(p.stem.split("-")[1]) >= n_shards:
                    p.unlink()
    finally:
        runner.close()

    _write_instructions(out_dir, results)
    _write_stats(out_dir, spool, splits, results)
    manifest = _manifest(journal, splits, results, by_id, hashes, labels_hashes)
    manifest = replace(
        manifest,
        fingerprint=fingerprint,
        filtered=tuple(filtered),
        qc_excluded=tuple(qc_excluded),
        options=options.key(),
        image=replace(manifest.image, jpeg_quality=options.jpeg_quality),
    )
    dropped = dict(manifest.dropped)
    for reason, out_of_split in (("filtered_out", filtered), ("qc_flagged", qc_excluded)):
        if out_of_split:
            dropped[reason] = sum(f.frames for f in out_of_split)
    manifest = replace(manifest, dropped=dict(sorted(dropped.items())))
    write_manifest(out_dir / S.MANIFEST_FILE, manifest)
    shutil.rmtree(work)
    if after_write is not None:
        after_write(out_dir)
    if dest is not None:
        _publish(out_dir, dest)
        return replace(_account(dest.url, manifest), redone=tuple(damaged))
    return replace(_account(out_dir, manifest), redone=tuple(damaged))


def _write_instructions(out_dir: Path, results: dict[str, dict]) -> None:
    instructions, augmented = {}, {}
    for e in sorted(results):
        instructions.update(results[e].get("instructions", {}))
        augmented.update(results[e].get("instructions_augmented", {}))
    write_text_atomic(
        out_dir / S.INSTRUCTIONS_FILE,
        json.dumps(instructions, indent=2, sort_keys=True, ensure_ascii=False) + "\n",
    )
    write_text_atomic(
        out_dir / S.INSTRUCTIONS_AUGMENTED_FILE,
        json.dumps(augmented, indent=2, sort_keys=True, ensure_ascii=False) + "\n",
    )


def _write_stats(
    out_dir: Path, spool: Path, splits: EpisodeSplit, results: dict[str, dict]
) -> None:
    """stats.json of the written chunks; none (and an old one removed) when training has none."""

    def chunks_of(split: str):
        def gen():
            for e in splits.episodes(split):
                p = spool_paths(spool, e)[1]
                if results[e].get("status") == "ok" and p.exists():
                    yield np.load(p, mmap_mode="r", allow_pickle=False)

        return gen

    train_eps = [e for e in splits.train if results[e].get("samples")]
    stats = stats_document(
        action_stats(chunks_of("train")), action_stats(chunks_of("val")), train_eps
    )
    if stats is not None:
        text = json.dumps(stats.to_json(), indent=2, sort_keys=True) + "\n"
        write_text_atomic(out_dir / STATS_FILE, text)
    else:
        (out_dir / STATS_FILE).unlink(missing_ok=True)


def _manifest(journal, splits: EpisodeSplit, results, by_id, hashes, labels_hashes) -> Manifest:
    """The manifest of what the journal and the episodes' accounts say was written."""
    shards = [
        ShardEntry(
            name=entry["name"] if split == "train" else f"{split}/{entry['name']}",
            samples=entry["samples"],
            bytes=entry["bytes"],
            sha256=entry["sha256"],
            split=split,
        )
        for split in SPLITS
        for entry in journal["shards"][split]
    ]
    episodes: list[EpisodeEntry] = []
    dropped: dict[str, int] = {}
    failed: list[FailedEpisode] = []
    for split in SPLITS:
        for e in splits.episodes(split):
            r = results[e]
            for reason, n in r.get("dropped", {}).items():
                dropped[reason] = dropped.get(reason, 0) + n
            if r.get("status") != "ok":
                failed.append(FailedEpisode(episode=e, file=r["file"], error=r["error"]))
            episodes.append(
                EpisodeEntry(
                    episode=e,
                    session=r.get("session", ""),
                    file=by_id[e].path.name,
                    sha256=hashes[e],
                    labels_sha256=labels_hashes[e],
                    frames=r.get("frames", 0),
                    samples=r.get("samples", 0),
                    arms=tuple(r.get("arms", [])),
                    split=split,
                    dropped=dict(r.get("dropped", {})),
                )
            )
    return Manifest(
        schema_version=SHARD_MANIFEST,
        software=Software(version=software_version()),
        created_at_utc=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        num_samples=sum(s.samples for s in shards),
        shards=tuple(shards),
        splits={
            s: SplitInfo(
                folder=split_folder(s),
                episodes=splits.episodes(s),
                shards=len(journal["shards"][s]),
                samples=journal["committed"][s],
            )
            for s in SPLITS
        },
        episodes=tuple(episodes),
        failed=tuple(failed),
        dropped=dict(sorted(dropped.items())),
        image=ImageInfo(
            shape=S.IMAGE_SHAPE, side_order=S.IMAGE_SIDE_ORDER, jpeg_quality=None
        ),  # jpeg_quality: the caller's options
        action=ActionInfo(shape=S.ACTION_SHAPE, fps=30, relative=True),
        tokenizer=None,
    )


def _account(out_dir: Path | str, manifest: Manifest, up_to_date: bool = False) -> ShardAccount:
    return ShardAccount(out_dir=out_dir, manifest=manifest, up_to_date=up_to_date)


def _transform_name(t) -> str:
    """A function's or a callable object's qualified name (an instance names its class)."""
    named = t if hasattr(t, "__qualname__") else type(t)
    return f"{named.__module__}.{named.__qualname__}"
