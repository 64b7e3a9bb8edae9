"""Where training chunks come from: a shard folder, or episode ``.mcap`` files.

Both give a :class:`ChunkSet`: raw (not normalised) ``(N, 24, 20)`` float32 chunks, the episode of
each chunk (for splits by episode, never by chunk), the stats.json document to normalise with, and
an account of what was read and dropped.

- Shards (``schemas/shard_format_v1.md``): only the ``{key}.action.npy`` and ``{key}.meta.json``
  members are read (``np.load(allow_pickle=False)``, ``json.loads``; images are skipped), from every
  ``shard-*.tar`` in the folder and in its split subfolders. ``stats.json`` of the folder is the
  normaliser; the manifest's ``episodes[].split`` says which episodes are training data.
- Episodes: ``schemas.episode_read.read_episode`` then ``schemas.actions.action_chunks`` for every
  frame whose whole chunk (frames t..t+24) has valid poses and widths on every arm; stats come from
  the training episodes with ``schemas.actions.compute_action_stats``.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.actions import CHUNK_STEPS, action_chunks, compute_action_stats
from schemas.episode_read import read_episode
from schemas.shard_format import (
    ACTION_DTYPE,
    ACTION_EXT,
    ACTION_SHAPE,
    MANIFEST_FILE,
    META_EXT,
    SHARD_GLOB,
    STATS_FILE,
    STATS_REQUIRED_KEYS,
)

__all__ = [
    "SourceError",
    "ChunkSet",
    "find_shards",
    "stats_document",
    "load_shards",
    "load_episodes",
    "load_source",
    "split_episodes",
]

NORMALIZATION = {
    "position": "minmax",
    "gripper": "minmax",
    "rotation": "identity",
    "range": [-1, 1],
}


class SourceError(ValueError):
    """Training data that cannot be read; the message names the file and member."""


@dataclass
class ChunkSet:
    chunks: np.ndarray  # (N, 24, 20) float32, raw
    episode: np.ndarray  # (N,) int index into episode_ids
    episode_ids: list[str]
    stats: dict  # a stats.json document (its "action" object is what normalize() takes)
    train_episodes: list[str]  # the split the stats come from
    val_episodes: list[str] = field(default_factory=list)
    account: dict = field(default_factory=dict)

    def select(self, episodes: list[str]) -> np.ndarray:
        """Chunks of the episodes listed."""
        keep = np.isin(self.episode, [self.episode_ids.index(e) for e in episodes])
        return self.chunks[keep]

    @property
    def train(self) -> np.ndarray:
        return self.select(self.train_episodes)

    @property
    def val(self) -> np.ndarray:
        return self.select(self.val_episodes)


def stats_document(chunks: np.ndarray, episodes: list[str]) -> dict:
    """A stats.json document (``schemas/shard_format_v1.md``) of raw chunks."""
    return {
        "schema_version": "1.0",
        "action": compute_action_stats(chunks),
        "normalization": dict(NORMALIZATION),
        "episodes": sorted(episodes),
    }


def split_episodes(episode_ids: list[str], val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic episode split: the ``val_fraction`` with the lowest id hashes are held out.

    At least one episode stays in training; with two or more, at least one is held out when
    ``val_fraction > 0``.
    """
    ids = sorted(set(episode_ids))
    n_val = 0
    if val_fraction > 0 and len(ids) >= 2:
        n_val = min(len(ids) - 1, max(1, round(val_fraction * len(ids))))
    by_hash = sorted(ids, key=lambda e: hashlib.sha256(e.encode()).hexdigest())
    val = sorted(by_hash[:n_val])
    return [e for e in ids if e not in val], val


def find_shards(shards_dir: Path) -> list[Path]:
    """``shard-*.tar`` in ``shards_dir`` and in its immediate subfolders (splits), sorted."""
    shards_dir = Path(shards_dir)
    found = sorted(shards_dir.glob(SHARD_GLOB))
    for sub in sorted(p for p in shards_dir.iterdir() if p.is_dir()):
        found += sorted(sub.glob(SHARD_GLOB))
    return found


def read_json_object(path: Path, what: str) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SourceError(f"{path}: no {what}") from None
    except json.JSONDecodeError as exc:
        raise SourceError(f"{path}: line {exc.lineno}: not valid JSON: {exc.msg}") from None
    if not isinstance(doc, dict):
        raise SourceError(f"{path}: expected a JSON object")
    return doc


def _check_stats(doc: dict, path: Path) -> None:
    missing = [k for k in STATS_REQUIRED_KEYS if k not in doc]
    action = doc.get("action")
    if not missing and isinstance(action, dict):
        missing = [f"action.{k}" for k in ("min", "max") if k not in action]
    if missing:
        raise SourceError(f"{path}: stats.json lacks {', '.join(missing)}")
    if not isinstance(action, dict):
        raise SourceError(f"{path}: field 'action' must be an object")
    for k in ("min", "max"):
        v = np.asarray(action[k], dtype=np.float64)
        if v.shape != (ACTION_SHAPE[1],) or not np.isfinite(v).all():
            raise SourceError(
                f"{path}: field 'action.{k}' must be {ACTION_SHAPE[1]} finite numbers"
            )


def _read_shard(path: Path) -> tuple[list[np.ndarray], list[str], Counter]:
    chunks, episodes = [], []
    account: Counter = Counter()
    actions: dict[str, np.ndarray] = {}
    metas: dict[str, str] = {}
    try:
        with tarfile.open(path, "r:") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                base = member.name.rsplit("/", 1)[-1]
                key, _, ext = base.partition(".")
                if ext not in (ACTION_EXT, META_EXT):
                    continue
                f = tar.extractfile(member)
                assert f is not None  # a regular file (isfile above) always has data
                data = f.read()
                where = f"{path}: member {member.name}"
                if ext == ACTION_EXT:
                    try:
                        a = np.load(io.BytesIO(data), allow_pickle=False)
                    except ValueError as exc:
                        raise SourceError(f"{where}: not a plain .npy array: {exc}") from None
                    if a.dtype != ACTION_DTYPE or a.shape != ACTION_SHAPE:
                        raise SourceError(
                            f"{where}: action is {a.dtype} {a.shape}, expected float32 "
                            f"{ACTION_SHAPE}"
                        )
                    if not np.isfinite(a).all():
                        raise SourceError(f"{where}: action has non-finite values")
                    actions[key] = a
                else:
                    try:
                        metas[key] = str(json.loads(data.decode("utf-8"))["episode"])
                    except (ValueError, KeyError, TypeError) as exc:
                        raise SourceError(
                            f"{where}: meta.json has no readable 'episode' ({exc})"
                        ) from None
    except tarfile.TarError as exc:
        raise SourceError(f"{path}: not a readable tar file: {exc}") from None
    for key, a in actions.items():
        if key not in metas:
            raise SourceError(f"{path}: sample {key} has an action but no meta.json")
        chunks.append(a)
        episodes.append(metas[key])
    account["samples"] += len(actions)
    return chunks, episodes, account


def load_shards(shards_dir: str | Path) -> ChunkSet:
    """Every action chunk of a shard folder; train/val split from the manifest when it has one."""
    shards_dir = Path(shards_dir)
    shards = find_shards(shards_dir)
    if not shards:
        raise SourceError(f"{shards_dir}: no {SHARD_GLOB} files")
    stats_path = shards_dir / STATS_FILE
    stats = read_json_object(stats_path, f"{STATS_FILE} (needed to normalise the actions)")
    _check_stats(stats, stats_path)
    chunks: list[np.ndarray] = []
    episodes: list[str] = []
    account: Counter = Counter()
    for shard in shards:
        c, e, a = _read_shard(shard)
        chunks += c
        episodes += e
        account += a
    if not chunks:
        raise SourceError(f"{shards_dir}: the shards hold no {ACTION_EXT} members")
    ids = sorted(set(episodes))
    index = {e: i for i, e in enumerate(ids)}
    split: dict[str, str] = {}
    manifest_path = shards_dir / MANIFEST_FILE
    if manifest_path.exists():
        manifest = read_json_object(manifest_path, MANIFEST_FILE)
        for ep in manifest.get("episodes") or []:
            if isinstance(ep, dict) and "episode" in ep:
                split[str(ep["episode"])] = str(ep.get("split", "train"))
    train = [e for e in ids if split.get(e, "train") == "train"]
    val = [e for e in ids if split.get(e, "train") != "train"]
    return ChunkSet(
        chunks=np.stack(chunks).astype(np.float32),
        episode=np.array([index[e] for e in episodes], dtype=np.int64),
        episode_ids=ids,
        stats=stats,
        train_episodes=train,
        val_episodes=val,
        account={"source": "shards", "shards": len(shards), **dict(account)},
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


def load_episodes(path: str | Path, val_fraction: float = 0.1) -> ChunkSet:
    """Chunks of every episode under ``path`` (a ``.mcap`` file or a folder searched recursively)."""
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
    train, val = split_episodes(ids, val_fraction)
    episode = np.array([index[e] for e in episodes], dtype=np.int64)
    keep = np.isin(episode, [index[e] for e in train])
    return ChunkSet(
        chunks=all_chunks.astype(np.float32),
        episode=episode,
        episode_ids=ids,
        stats=stats_document(all_chunks[keep], train),
        train_episodes=train,
        val_episodes=val,
        account={"source": "episodes", "episodes": len(paths), **dict(account)},
    )


def load_source(path: str | Path, val_fraction: float = 0.1) -> ChunkSet:
    """A shard folder (has ``shard-*.tar``) or episodes (an ``.mcap`` file or a folder of them)."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_dir() and find_shards(path):
        return load_shards(path)
    return load_episodes(path, val_fraction)
