"""``manifest.json`` of a shard folder as typed records (``schemas/shard_format_v1.md``).

``umi shard`` writes it (``shard.run``), ``umi tokenizer encode`` rewrites it after each shard
(``tokenizer.encode_shards``), and the tokenizer reads the episode split from it
(``tokenizer.sources``): all through :class:`Manifest`, so the keys and checks live here. The JSON
on disk is the format v1 table, key for key; :func:`write_manifest` writes it indented with
sorted keys. Reading checks every field the format requires and names the file and the field of
the first one that is wrong.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

from schemas._fields import Fields, read_json_object
from schemas.atomic import write_text_atomic
from schemas.errors import UserError
from schemas.split import SPLITS, TRAIN, VAL, EpisodeSplit
from schemas.versioning import SHARD_MANIFEST, SOFTWARE_NAME, SchemaVersionError, check_version

__all__ = [
    "MANIFEST_FILE",
    "ManifestError",
    "Software",
    "RoundTrip",
    "OutOfRangeCount",
    "ShardEntry",
    "SplitInfo",
    "EpisodeEntry",
    "FailedEpisode",
    "FilteredEpisode",
    "ImageInfo",
    "ActionInfo",
    "TokenizerInfo",
    "Manifest",
    "read_manifest",
    "write_manifest",
    "split_folder",
    "split_of_shard",
]

MANIFEST_FILE = "manifest.json"

JSONDict = dict[str, object]


class ManifestError(UserError, ValueError):
    """A manifest.json that cannot be used; the message names the file and the field."""


def split_folder(split: str) -> str:
    """Where a split's shards are, relative to the shard folder: training at the top."""
    return "." if split == TRAIN else split


def split_of_shard(name: str) -> str:
    """A shard's split by its manifest name: ``val/shard-000000.tar`` -> ``val``, else ``train``."""
    folder, _, _ = name.rpartition("/")
    return folder or TRAIN


@dataclass(frozen=True)
class Software:
    """What wrote the folder (``schemas.versioning.software_version``)."""

    version: str
    name: str = SOFTWARE_NAME

    def to_json(self) -> JSONDict:
        return {"name": self.name, "version": self.version}

    @classmethod
    def from_fields(cls, f: Fields) -> Software:
        return cls(version=f.text("version"), name=f.text("name"))


@dataclass(frozen=True)
class RoundTrip:
    """A shard's round-trip position error through the tokenizer, mm over its samples."""

    mean: float
    p95: float
    max: float

    def to_json(self) -> JSONDict:
        return {"mean": self.mean, "p95": self.p95, "max": self.max}

    @classmethod
    def from_fields(cls, f: Fields) -> RoundTrip:
        return cls(f.number("mean"), f.number("p95"), f.number("max"))


@dataclass(frozen=True)
class OutOfRangeCount:
    """A shard's samples whose action chunk left the tokenizer's training bounds.

    ``samples``: how many (clamped into the bounds before encoding, ``tokenizer.api``);
    ``by_dim``: per position / gripper dim name (``schemas.action_bounds.dim_name``), how many
    leave it; ``margin_fraction``: the margin of the bounds (fraction of each dim's range).
    """

    samples: int
    margin_fraction: float
    by_dim: dict[str, int]

    def to_json(self) -> JSONDict:
        return {
            "samples": self.samples,
            "margin_fraction": self.margin_fraction,
            "by_dim": dict(self.by_dim),
        }

    @classmethod
    def from_fields(cls, f: Fields) -> OutOfRangeCount:
        return cls(f.integer("samples"), f.number("margin_fraction"), f.counts("by_dim"))


@dataclass(frozen=True)
class ShardEntry:
    """One shard file; ``name`` is relative to the shard folder (``val/shard-000000.tar``)."""

    name: str
    samples: int
    bytes: int
    sha256: str
    split: str
    tokenizer_checkpoint_sha256: str | None = None  # set by `umi tokenizer encode`
    round_trip_pos_mm: RoundTrip | None = None  # set by `umi tokenizer encode`
    # set by `umi tokenizer encode` (schema 1.1): samples outside the tokenizer's training bounds
    tokenizer_out_of_range: OutOfRangeCount | None = None

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "name": self.name,
            "samples": self.samples,
            "bytes": self.bytes,
            "sha256": self.sha256,
            "split": self.split,
        }
        if self.tokenizer_checkpoint_sha256 is not None:
            doc["tokenizer_checkpoint_sha256"] = self.tokenizer_checkpoint_sha256
        if self.round_trip_pos_mm is not None:
            doc["round_trip_pos_mm"] = self.round_trip_pos_mm.to_json()
        if self.tokenizer_out_of_range is not None:
            doc["tokenizer_out_of_range"] = self.tokenizer_out_of_range.to_json()
        return doc

    @classmethod
    def from_fields(cls, f: Fields) -> ShardEntry:
        name = f.text("name")
        rt = f.get("round_trip_pos_mm", None)
        oor = f.get("tokenizer_out_of_range", None)
        return cls(
            name=name,
            samples=f.integer("samples"),
            bytes=f.integer("bytes"),
            sha256=f.text("sha256"),
            split=f.text("split", split_of_shard(name)),
            tokenizer_checkpoint_sha256=f.opt_text("tokenizer_checkpoint_sha256"),
            round_trip_pos_mm=None
            if rt is None
            else RoundTrip.from_fields(f.obj("round_trip_pos_mm")),
            tokenizer_out_of_range=None
            if oor is None
            else OutOfRangeCount.from_fields(f.obj("tokenizer_out_of_range")),
        )


@dataclass(frozen=True)
class SplitInfo:
    """One split: its folder, its episodes in write order, how many shards and samples."""

    folder: str
    episodes: tuple[str, ...]
    shards: int
    samples: int

    def to_json(self) -> JSONDict:
        return {
            "folder": self.folder,
            "episodes": list(self.episodes),
            "shards": self.shards,
            "samples": self.samples,
        }

    @classmethod
    def from_fields(cls, f: Fields) -> SplitInfo:
        return cls(f.text("folder"), f.texts("episodes"), f.integer("shards"), f.integer("samples"))


@dataclass(frozen=True)
class EpisodeEntry:
    """One input episode that was selected (written, or failed)."""

    episode: str
    session: str
    file: str  # the episode's file name
    sha256: str
    labels_sha256: str | None  # None: no labels sidecar
    frames: int
    samples: int
    arms: tuple[str, ...]
    split: str
    dropped: dict[str, int]  # reason -> frames not written

    def to_json(self) -> JSONDict:
        return {
            "episode": self.episode,
            "session": self.session,
            "file": self.file,
            "sha256": self.sha256,
            "labels_sha256": self.labels_sha256,
            "frames": self.frames,
            "samples": self.samples,
            "arms": list(self.arms),
            "split": self.split,
            "dropped": dict(self.dropped),
        }

    @classmethod
    def from_fields(cls, f: Fields) -> EpisodeEntry:
        return cls(
            episode=f.text("episode"),
            session=f.text("session"),
            file=f.text("file"),
            sha256=f.text("sha256"),
            labels_sha256=f.opt_text("labels_sha256"),
            frames=f.integer("frames"),
            samples=f.integer("samples"),
            arms=f.texts("arms"),
            split=f.text("split"),
            dropped=f.counts("dropped"),
        )


@dataclass(frozen=True)
class FailedEpisode:
    """An episode (or its labels) that could not be read; its frames count as ``episode_failed``."""

    episode: str
    file: str
    error: str

    def to_json(self) -> JSONDict:
        return {"episode": self.episode, "file": self.file, "error": self.error}

    @classmethod
    def from_fields(cls, f: Fields) -> FailedEpisode:
        return cls(f.text("episode"), f.text("file"), f.text("error"))


@dataclass(frozen=True)
class FilteredEpisode:
    """An episode that failed ``--where`` (its frames count as ``filtered_out``), or that QC flagged
    with error severity (in ``qc_excluded``; its frames count as ``qc_flagged``)."""

    episode: str
    file: str
    frames: int
    reason: str

    def to_json(self) -> JSONDict:
        return {
            "episode": self.episode,
            "file": self.file,
            "frames": self.frames,
            "reason": self.reason,
        }

    @classmethod
    def from_fields(cls, f: Fields) -> FilteredEpisode:
        return cls(f.text("episode"), f.text("file"), f.integer("frames"), f.text("reason"))


@dataclass(frozen=True)
class ImageInfo:
    shape: tuple[int, ...]
    side_order: tuple[str, ...]
    jpeg_quality: int | None

    def to_json(self) -> JSONDict:
        return {
            "shape": list(self.shape),
            "side_order": list(self.side_order),
            "jpeg_quality": self.jpeg_quality,
        }

    @classmethod
    def from_fields(cls, f: Fields) -> ImageInfo:
        q = f.get("jpeg_quality")
        return cls(
            tuple(int(x) for x in f.numbers("shape")),
            f.texts("side_order"),
            None if q is None else f.integer("jpeg_quality"),
        )


@dataclass(frozen=True)
class ActionInfo:
    shape: tuple[int, ...]
    fps: int
    relative: bool

    def to_json(self) -> JSONDict:
        return {"shape": list(self.shape), "fps": self.fps, "relative": self.relative}

    @classmethod
    def from_fields(cls, f: Fields) -> ActionInfo:
        return cls(tuple(int(x) for x in f.numbers("shape")), f.integer("fps"), f.flag("relative"))


@dataclass(frozen=True)
class TokenizerInfo:
    """The checkpoint whose tokens every shard holds (``umi tokenizer encode``)."""

    name: str
    checkpoint_sha256: str
    num_tokens: int
    codebook_size: int

    def to_json(self) -> JSONDict:
        return {
            "name": self.name,
            "checkpoint_sha256": self.checkpoint_sha256,
            "num_tokens": self.num_tokens,
            "codebook_size": self.codebook_size,
        }

    @classmethod
    def from_fields(cls, f: Fields) -> TokenizerInfo:
        return cls(
            f.text("name"),
            f.text("checkpoint_sha256"),
            f.integer("num_tokens"),
            f.integer("codebook_size"),
        )


@dataclass(frozen=True)
class Manifest:
    """manifest.json (format v1 table). ``splits`` maps split name -> :class:`SplitInfo`."""

    software: Software
    created_at_utc: str  # the only field that is not a function of the inputs
    num_samples: int
    shards: tuple[ShardEntry, ...]
    splits: Mapping[str, SplitInfo]
    episodes: tuple[EpisodeEntry, ...]
    dropped: dict[str, int]
    image: ImageInfo
    action: ActionInfo
    tokenizer: TokenizerInfo | None = None
    failed: tuple[FailedEpisode, ...] = ()
    filtered: tuple[FilteredEpisode, ...] = ()
    fingerprint: str | None = None  # hash of inputs, options and software version
    options: Mapping[str, object] | None = None  # what the output depends on besides inputs
    qc_excluded: tuple[FilteredEpisode, ...] = ()  # error-severity QC flags (1.1)
    schema_version: str = SHARD_MANIFEST

    @property
    def episode_split(self) -> EpisodeSplit:
        """The episodes ``umi shard`` put in each split (``schemas.split``), in write order."""
        none = SplitInfo(".", (), 0, 0)
        return EpisodeSplit(
            train=self.splits.get(TRAIN, none).episodes, val=self.splits.get(VAL, none).episodes
        )

    def to_json(self) -> JSONDict:
        doc: JSONDict = {
            "schema_version": self.schema_version,
            "software": self.software.to_json(),
            "created_at_utc": self.created_at_utc,
            "num_samples": self.num_samples,
            "shards": [s.to_json() for s in self.shards],
            "splits": {name: s.to_json() for name, s in self.splits.items()},
            "episodes": [e.to_json() for e in self.episodes],
            "failed": [e.to_json() for e in self.failed],
            "filtered": [e.to_json() for e in self.filtered],
            "qc_excluded": [e.to_json() for e in self.qc_excluded],
            "dropped": dict(self.dropped),
            "image": self.image.to_json(),
            "action": self.action.to_json(),
            "tokenizer": None if self.tokenizer is None else self.tokenizer.to_json(),
        }
        if self.fingerprint is not None:
            doc["fingerprint"] = self.fingerprint
        if self.options is not None:
            doc["options"] = dict(self.options)
        return doc

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, doc: object, file: str | PathLike[str] = "") -> Manifest:
        f = Fields(doc, file, ManifestError)
        try:
            check_version(f.get("schema_version", None), SHARD_MANIFEST, file, MANIFEST_FILE)
        except SchemaVersionError as exc:
            raise ManifestError(str(exc)) from None
        tok = f.get("tokenizer")
        options = f.get("options", None)
        if options is not None and not isinstance(options, Mapping):
            f.fail("options", "expected an object")
        episodes = tuple(EpisodeEntry.from_fields(e) for e in f.objs("episodes"))
        splits = {
            name: SplitInfo.from_fields(f.obj("splits").obj(name)) for name in _keys(f, "splits")
        }
        for i, e in enumerate(episodes):
            listed = splits.get(e.split)
            if listed is None or e.episode not in listed.episodes:
                f.fail(
                    f"episodes[{i}].split",
                    f"episode {e.episode!r} is in split {e.split!r}, but splits.{e.split}.episodes "
                    "does not list it",
                )
        return cls(
            schema_version=f.text("schema_version"),
            software=Software.from_fields(f.obj("software")),
            created_at_utc=f.text("created_at_utc"),
            num_samples=f.integer("num_samples"),
            shards=tuple(ShardEntry.from_fields(s) for s in f.objs("shards")),
            splits=splits,
            episodes=episodes,
            failed=tuple(FailedEpisode.from_fields(e) for e in f.objs("failed", [])),
            filtered=tuple(FilteredEpisode.from_fields(e) for e in f.objs("filtered", [])),
            qc_excluded=tuple(FilteredEpisode.from_fields(e) for e in f.objs("qc_excluded", [])),
            dropped=f.counts("dropped"),
            image=ImageInfo.from_fields(f.obj("image")),
            action=ActionInfo.from_fields(f.obj("action")),
            tokenizer=None if tok is None else TokenizerInfo.from_fields(f.obj("tokenizer")),
            fingerprint=f.opt_text("fingerprint"),
            options=None if options is None else dict(options),
        )


def _keys(f: Fields, key: str) -> list[str]:
    """The keys of the object ``key``, split names in write order first."""
    names = list(f.obj(key).doc)
    return [s for s in SPLITS if s in names] + [s for s in names if s not in SPLITS]


def read_manifest(path: str | PathLike[str]) -> Manifest:
    """A manifest.json, checked; :class:`ManifestError` naming the file (and field) otherwise."""
    return Manifest.from_json(read_json_object(path, ManifestError, MANIFEST_FILE), Path(path))


def write_manifest(path: str | PathLike[str], manifest: Manifest) -> None:
    """Atomically, indented, keys sorted (so the same manifest gives the same bytes)."""
    write_text_atomic(path, manifest.dumps())
