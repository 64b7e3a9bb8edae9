"""Where training chunks come from: a shard folder, or episode ``.mcap`` files.

Both give a :class:`ChunkSet`: raw (not normalised) ``(N, 24, 20)`` float32 chunks, the episode of
each chunk (for splits by episode, never by chunk), the stats.json document to normalise with, and
an account of what was read and dropped.

- Shards (``schemas/shard_format_v1.md``): only the ``{key}.action.npy`` and ``{key}.meta.json``
  members are read (``np.load(allow_pickle=False)``, ``json.loads``; images are skipped), from every
  ``shard-*.tar`` in the folder and in its split subfolders, each checked whole
  (``schemas.shard_tar``: a shard cut short or with a damaged header raises ``ShardTarError``).
  ``stats.json`` of the folder is the normaliser. The split is the shards' own, never computed
  again: ``manifest.json``'s ``splits`` (``schemas.shard_manifest``) when there is one (an
  episode with samples that it does not list is an error), else the folders
  (``val/`` holds the held-out episodes).
  The folder may be a URL (``s3://bucket/shards``, credentials from the ``AWS_*`` variables;
  ``schemas.storage``): each shard is streamed (tar read in order, never stored on disk, checked as
  strictly as a file: ``schemas.shard_tar.iter_stream_samples``), stats and manifest fetched.
- Episodes: ``schemas.episode_read.read_episode`` then ``schemas.actions.action_chunks`` for every
  frame whose whole chunk (frames t..t+24) has valid poses and widths on every arm; the split is
  ``schemas.split.assign_split`` (the rule ``umi shard`` uses, so the same episodes, fraction and
  seed hold out the same episodes), or the episodes a checkpoint held out (``held_out``, what
  ``umi tokenizer eval`` uses), and stats come from the training episodes
  (``schemas.stats.StatsDocument.of_chunks``).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

import numpy as np

from schemas.actions import CHUNK_STEPS, action_chunks
from schemas.episode_read import read_episode
from schemas.errors import UserError
from schemas.shard_format import (
    ACTION_EXT,
    META_EXT,
    SHARD_GLOB,
    read_action,
)
from schemas.shard_manifest import MANIFEST_FILE, ManifestError, read_manifest
from schemas.shard_tar import iter_samples, iter_stream_samples
from schemas.split import TRAIN, assign_split
from schemas.stats import STATS_FILE, StatsDocument, StatsError, read_stats
from schemas.storage import fetch, is_remote, location, scratch_dir

__all__ = [
    "SourceError",
    "ChunkSet",
    "find_shards",
    "load_shards",
    "load_episodes",
    "load_source",
]


class SourceError(UserError, ValueError):
    """Training data that cannot be read; the message names the file and member."""


@dataclass
class ChunkSet:
    chunks: np.ndarray  # (N, 24, 20) float32, raw
    episode: np.ndarray  # (N,) int index into episode_ids
    episode_ids: list[str]  # the episodes that have chunks
    stats: StatsDocument  # its ``action`` is what normalize() takes
    train_episodes: list[str]  # the split the stats come from
    # Held out: the validation split, also its episodes without chunks (what a checkpoint records).
    val_episodes: list[str] = field(default_factory=list)
    account: dict = field(default_factory=dict)
    split_from: str = ""  # where the split came from, for the report

    def select(self, episodes: list[str]) -> np.ndarray:
        """Chunks of the episodes listed (an episode without chunks adds none)."""
        wanted = set(episodes)
        keep = np.isin(self.episode, [i for i, e in enumerate(self.episode_ids) if e in wanted])
        return self.chunks[keep]

    @property
    def train(self) -> np.ndarray:
        return self.select(self.train_episodes)

    @property
    def val(self) -> np.ndarray:
        return self.select(self.val_episodes)


def find_shards(shards_dir: Path) -> list[Path]:
    """``shard-*.tar`` in ``shards_dir`` and in its immediate subfolders (splits), sorted."""
    shards_dir = Path(shards_dir)
    found = sorted(shards_dir.glob(SHARD_GLOB))
    for sub in sorted(p for p in shards_dir.iterdir() if p.is_dir()):
        found += sorted(sub.glob(SHARD_GLOB))
    return found


def _samples(path: Path | str, options: dict | None = None) -> Iterator[dict[str, Any]]:
    """A shard's action and meta members: a local file, or a URL streamed in order."""
    if not is_remote(path):
        yield from iter_samples(path, exts=(ACTION_EXT, META_EXT))
        return
    loc = location(str(path), options)
    with loc.fs.open(loc.path, "rb", block_size=1 << 23) as stream:
        yield from iter_stream_samples(stream, str(path))


def _read_shard(path: Path | str) -> tuple[list[np.ndarray], list[str], Counter]:
    chunks, episodes = [], []
    account: Counter = Counter()
    actions: dict[str, np.ndarray] = {}
    metas: dict[str, str] = {}
    # Strict: a shard cut short or with a damaged header raises ShardTarError, never reads short.
    for sample in _samples(path):
        key = sample["__key__"]
        if ACTION_EXT in sample:
            a = read_action(sample, str(path), SourceError)
            if not np.isfinite(a).all():
                raise SourceError(
                    f"{path}: member {key}.{ACTION_EXT}: action has non-finite values"
                )
            actions[key] = a
        if META_EXT in sample:
            try:
                metas[key] = str(json.loads(sample[META_EXT].decode("utf-8"))["episode"])
            except (ValueError, KeyError, TypeError) as exc:
                raise SourceError(
                    f"{path}: member {key}.{META_EXT}: meta.json has no readable 'episode' ({exc})"
                ) from None
    for key, a in actions.items():
        if key not in metas:
            raise SourceError(f"{path}: sample {key} has an action but no meta.json")
        chunks.append(a)
        episodes.append(metas[key])
    account["samples"] += len(actions)
    return chunks, episodes, account


def _folder_split(shards_dir: Path | str, shard: Path | str) -> str:
    """The split a shard's folder holds: the top folder is training, ``val/`` validation."""
    if is_remote(shard):
        parent = str(shard).rsplit("/", 1)[0]
        return TRAIN if parent == str(shards_dir) else parent.rsplit("/", 1)[-1]
    return TRAIN if Path(shard).parent == shards_dir else Path(shard).parent.name


def _remote_shards(url: str) -> tuple[list[str], Path]:
    """A remote shard folder's shard URLs (top level and split folders, sorted) and a local
    folder holding its stats.json and manifest.json (the small files, fetched)."""
    loc = location(url)
    held = loc.listing()
    top = sorted(n for n in held if "/" not in n and fnmatch(n, SHARD_GLOB))
    sub = sorted(n for n in held if n.count("/") == 1 and fnmatch(n.split("/")[1], SHARD_GLOB))
    meta = scratch_dir(url, "tokenizer")
    for name in (STATS_FILE, MANIFEST_FILE):
        (meta / name).unlink(missing_ok=True)
        if name in held:
            fetch(loc.child(name), meta)
    return [loc.child(n).url for n in top + sub], meta


def _shards_split(shards_dir: Path, found: dict[str, set[str]]) -> tuple[list[str], list[str], str]:
    """(train, held out, where from): the manifest's split, else the folders'.

    ``found``: episode -> the splits (by folder) its samples were found in.
    """
    manifest_path = shards_dir / MANIFEST_FILE
    if manifest_path.exists():
        try:
            split = read_manifest(manifest_path).episode_split
        except ManifestError as exc:
            raise SourceError(str(exc)) from None
        unlisted = sorted(set(found) - set(split.train) - set(split.val))
        if unlisted:
            raise SourceError(
                f"{manifest_path}: field 'splits': episode {unlisted[0]!r} has samples in the "
                "shards but is in no split"
            )
        return sorted(split.train), sorted(split.val), MANIFEST_FILE
    for e, where in sorted(found.items()):
        if len(where) > 1:
            raise SourceError(
                f"{shards_dir}: episode {e!r} has samples in several split folders "
                f"({', '.join(sorted(where))}) and there is no {MANIFEST_FILE} to say which"
            )
    train = sorted(e for e, w in found.items() if w == {TRAIN})
    return train, sorted(set(found) - set(train)), "shard folders"


def load_shards(shards_dir: str | Path) -> ChunkSet:
    """Every action chunk of a shard folder (or URL), split as the shards are (module docstring)."""
    shards: Sequence[Path | str]
    if is_remote(shards_dir):
        shards_dir = str(shards_dir).rstrip("/")
        shards, meta = _remote_shards(shards_dir)
    else:
        shards_dir = meta = Path(shards_dir)
        shards = find_shards(shards_dir)
    if not shards:
        raise SourceError(f"{shards_dir}: no {SHARD_GLOB} files")
    stats_path = meta / STATS_FILE
    if not stats_path.is_file():
        raise SourceError(f"{stats_path}: no {STATS_FILE} (needed to normalise the actions)")
    try:
        stats = read_stats(stats_path)
    except StatsError as exc:
        raise SourceError(str(exc)) from None
    chunks: list[np.ndarray] = []
    episodes: list[str] = []
    found: dict[str, set[str]] = {}
    account: Counter = Counter()
    for shard in shards:
        c, e, a = _read_shard(shard)
        chunks += c
        episodes += e
        account += a
        for ep in e:
            found.setdefault(ep, set()).add(_folder_split(shards_dir, shard))
    if not chunks:
        raise SourceError(f"{shards_dir}: the shards hold no {ACTION_EXT} members")
    ids = sorted(set(episodes))
    index = {e: i for i, e in enumerate(ids)}
    train, val, split_from = _shards_split(meta, found)
    return ChunkSet(
        chunks=np.stack(chunks).astype(np.float32),
        episode=np.array([index[e] for e in episodes], dtype=np.int64),
        episode_ids=ids,
        stats=stats,
        train_episodes=train,
        val_episodes=val,
        account={"source": "shards", "shards": len(shards), **dict(account)},
        split_from=split_from,
    )


def _episode_paths(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(path.rglob("*.mcap"))


def episode_chunks(path: str | Path) -> tuple[np.ndarray, str, Counter]:
    """Chunks of every frame of one episode whose whole chunk is valid, and the drop account."""
    ep = read_episode(path)
    n = ep.n_frames
    account: Counter = Counter()
    starts = np.arange(max(n - CHUNK_STEPS, 0))
    account["chunk_past_end"] += n - starts.size
    ok = np.ones(n, dtype=bool)
    for arm in ep.arms.values():
        ok &= arm.valid
    # A chunk of frame t uses frames t..t+24: all must be valid.
    window = (
        np.lib.stride_tricks.sliding_window_view(ok, CHUNK_STEPS + 1) if n > CHUNK_STEPS else None
    )
    good = starts[window.all(axis=1)] if window is not None else starts
    account["invalid_pose_or_width"] += starts.size - good.size
    account["chunks"] += good.size
    if good.size == 0:
        return np.empty((0, CHUNK_STEPS, 20), np.float32), ep.episode_id, account
    arms = {}
    for side in ("right", "left"):
        a = ep.arms.get(side)
        T = None if a is None else np.where(ok[:, None, None], a.T_world_tcp, np.eye(4))
        w = None if a is None else np.where(ok, a.width_m, 0.0)
        arms[side] = (T, w)
    chunks = action_chunks(*arms["right"], *arms["left"], good)
    return chunks, ep.episode_id, account


def load_episodes(
    path: str | Path,
    val_fraction: float = 0.1,
    seed: int = 0,
    held_out: Sequence[str] | None = None,
) -> ChunkSet:
    """Chunks of every episode under ``path`` (a ``.mcap`` file or a folder searched recursively).

    Held out: the episodes listed in ``held_out`` (a checkpoint's ``held_out_episodes``; those
    not under ``path`` add no chunks), else ``schemas.split.assign_split(episodes, val_fraction,
    seed)``. Stats are of the training episodes' chunks; of all chunks when every episode is held
    out (evaluating on them, where the checkpoint's own stats normalise).
    """
    path = Path(path)
    paths = _episode_paths(path)
    if not paths:
        raise SourceError(f"{path}: no .mcap episodes")
    chunks, episodes = [], []
    account: Counter = Counter()
    for p in paths:
        try:
            c, eid, a = episode_chunks(p)
        except ValueError as exc:  # EpisodeReadError and friends name the file already
            raise SourceError(str(exc)) from None
        chunks.append(c)
        episodes += [eid] * len(c)
        account += a
    all_chunks = np.concatenate(chunks) if chunks else np.empty((0, CHUNK_STEPS, 20), np.float32)
    if len(all_chunks) == 0:
        raise SourceError(f"{path}: no episode has a full valid {CHUNK_STEPS}-step chunk")
    ids = sorted(set(episodes))
    index = {e: i for i, e in enumerate(ids)}
    if held_out is None:
        split = assign_split(ids, val_fraction, seed)
        train, val = sorted(split.train), sorted(split.val)
        split_from = f"assign_split(val_fraction={val_fraction}, seed={seed})"
    else:
        val = sorted(set(held_out))
        train = sorted(set(ids) - set(val))
        split_from = "the checkpoint's held_out_episodes"
    episode = np.array([index[e] for e in episodes], dtype=np.int64)
    keep = np.isin(episode, [index[e] for e in train])
    stats = (
        StatsDocument.of_chunks(all_chunks[keep], train)
        if keep.any()
        else StatsDocument.of_chunks(all_chunks, ids)
    )
    return ChunkSet(
        chunks=all_chunks.astype(np.float32),
        episode=episode,
        episode_ids=ids,
        stats=stats,
        train_episodes=train,
        val_episodes=val,
        account={"source": "episodes", "episodes": len(paths), **dict(account)},
        split_from=split_from,
    )


def load_source(
    path: str | Path,
    val_fraction: float = 0.1,
    seed: int = 0,
    held_out: Sequence[str] | None = None,
) -> ChunkSet:
    """A shard folder (has ``shard-*.tar``) or episodes (an ``.mcap`` file or a folder of them).

    ``held_out``, else ``val_fraction`` and ``seed``, split episodes (:func:`load_episodes`);
    shards keep their own split.
    """
    if is_remote(path):
        return load_shards(str(path))
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_dir() and find_shards(path):
        return load_shards(path)
    return load_episodes(path, val_fraction, seed, held_out)
