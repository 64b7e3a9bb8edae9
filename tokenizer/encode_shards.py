"""Fill ``{key}.action_token.npy`` into existing shards, shard by shard, atomically.

For every ``shard-*.tar`` (in the folder and its split subfolders such as ``val/``,
:func:`sources.find_shards`): read the samples in order (``schemas.shard_tar.iter_samples``), drop
any old ``action_token.npy``, and write each sample's members followed by its tokens (int16 (27,),
``np.save``) to ``NAME.tar.tmp`` with ``schemas.shard_tar.ShardTarWriter`` (the shard format's
fixed member order and headers: mtime 0, uid/gid 0, empty uname/gname, mode 0644), then rename
it over the shard. The same shard and checkpoint give byte-identical output.

After each shard, ``manifest.json`` (``schemas.shard_manifest.Manifest``) is rewritten
atomically: that shard's ``bytes`` and ``sha256`` (``sha256:<hex>``) and
``tokenizer_checkpoint_sha256`` (which checkpoint tokenized it); at the end, ``tokenizer`` =
``{"name", "checkpoint_sha256", "num_tokens", "codebook_size"}``. Re-running with
the same checkpoint skips shards that record it and still match their manifest hash; a shard
tokenized by another checkpoint is rewritten.

A shard is rewritten only when it was read whole: one that is not a whole tar
(``schemas.shard_tar.ShardTarError``), that no longer matches the sha256 its manifest entry
records, that carries a pickle-based member, or whose actions do not load is left as it is (and so
is its manifest entry); it is listed in ``EncodeReport.failed`` with the reason, the other shards go
on, and the command exits 1.

Every written shard's tokens are decoded again and compared with its actions: the manifest entry
records ``round_trip_pos_mm`` (mean, p95, max over samples of each sample's mean position error,
its worse arm), and the report compares the worst shard's p95 with the checkpoint's own held-out
p95: a learned tokenizer fed motion unlike its training data reconstructs it badly, within its
training bounds too (real handheld VIVE motion through a tokenizer trained on the simulator: 68 mm
mean against 0.59 mm held-out).
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from schemas.atomic import open_atomic
from schemas.errors import UserError
from schemas.hashing import sha256_file
from schemas.shard_format import (
    ACTION_DTYPE,
    ACTION_EXT,
    ACTION_SHAPE,
    ACTION_TOKEN_EXT,
    SHARD_TMP_SUFFIX,
    is_pickle_member,
)
from schemas.shard_manifest import (
    MANIFEST_FILE,
    Manifest,
    ManifestError,
    RoundTrip,
    ShardEntry,
    TokenizerInfo,
    read_manifest,
    split_of_shard,
    write_manifest,
)
from schemas.shard_tar import ShardTarError, ShardTarWriter, iter_samples, read_index
from tokenizer.api import Tokenizer
from tokenizer.checkpoint import read_config
from tokenizer.metrics import chunk_errors
from tokenizer.sources import SourceError, find_shards

__all__ = ["EncodeReport", "ShardFailure", "encode_shards", "rewrite_shard"]

ProgressFn = Callable[[str, int, int], None]


# Shards whose round-trip p95 exceeds the checkpoint's held-out p95 by this factor are reported.
UNLIKE_TRAINING_FACTOR = 3.0


@dataclass(frozen=True)
class ShardFailure:
    """A shard left untouched, and why (the message names the shard and the member)."""

    shard: str  # relative to the shard folder
    error: str


@dataclass
class EncodeReport:
    shards: int = 0
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    samples: int = 0
    checkpoint_sha256: str = ""
    worst_pos_mm_p95: float | None = None  # over every shard the manifest has a figure for
    heldout_pos_mm_p95: float | None = None  # the checkpoint's own, from its training run
    # Shards whose round-trip p95 exceeds UNLIKE_TRAINING_FACTOR x the held-out p95.
    unlike_training: list[str] = field(default_factory=list)
    failed: list[ShardFailure] = field(default_factory=list)  # left untouched

    @property
    def ok(self) -> bool:
        return not self.failed


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def rewrite_shard(path: Path, tok: Tokenizer) -> np.ndarray:
    """Rewrite one shard with fresh tokens (via ``NAME.tar.tmp``).

    Returns each sample's round-trip position error (mm): the mean over steps, the worse arm.
    """
    samples = []
    for sample in iter_samples(path):  # raises before the first sample unless the tar is whole
        sample.pop(ACTION_TOKEN_EXT, None)  # replaced below
        key = sample["__key__"]
        for ext in sample:
            if is_pickle_member(ext):
                raise SourceError(
                    f"{path}: member {key}.{ext} is pickle-based (the shard format forbids "
                    "pickle members: loaders would unpickle it); the shard is left as it is"
                )
        if ACTION_EXT not in sample:
            raise SourceError(f"{path}: sample {key} has no {ACTION_EXT}")
        try:
            a = np.load(io.BytesIO(sample[ACTION_EXT]), allow_pickle=False)
        except ValueError as exc:
            raise SourceError(
                f"{path}: member {key}.{ACTION_EXT}: not a plain .npy: {exc}"
            ) from None
        if a.dtype != ACTION_DTYPE or a.shape != ACTION_SHAPE:
            raise SourceError(
                f"{path}: member {key}.{ACTION_EXT}: action is {a.dtype} {a.shape}, expected "
                f"float32 {ACTION_SHAPE}"
            )
        samples.append((sample, a))
    errors = np.zeros(len(samples))
    if samples:
        actions = np.stack([a for _, a in samples])
        tokens = tok.encode(actions).astype("<i2")
        errors = chunk_errors(actions, tok.decode(tokens))["pos_mm"].mean(axis=1).max(axis=1)
    else:
        tokens = np.empty((0, tok.num_tokens), "<i2")
    with open_atomic(path, tmp=path.with_name(path.name + SHARD_TMP_SUFFIX)) as f:
        writer = ShardTarWriter(f)
        for (sample, _), t in zip(samples, tokens, strict=True):
            writer.write({**sample, ACTION_TOKEN_EXT: _npy_bytes(t)})
        writer.close()
    return errors


def _mismatch(path: Path, found: str, recorded: str) -> str:
    """Why a shard that does not match its manifest hash is left alone: its tar damage if any."""
    try:
        read_index(path)
        damage = ""
    except ShardTarError as exc:
        damage = f"{exc}; "
    return (
        f"{damage}{path}: does not match its {MANIFEST_FILE} entry (sha256 {found}, the manifest "
        f"records {recorded}): damaged or changed since it was written; left as it is (umi verify "
        "lists every damaged shard; umi shard writes them again)"
    )


def _read_manifest(path: Path) -> Manifest:
    if not path.is_file():
        raise SourceError(f"{path}: no {MANIFEST_FILE} (is this a shard folder?)")
    try:
        return read_manifest(path)
    except ManifestError as exc:
        raise SourceError(str(exc)) from None


def _check_round_trip(report: EncodeReport, rel: str, entry: ShardEntry) -> None:
    rt = entry.round_trip_pos_mm
    if rt is None:
        return
    p95 = float(rt.p95)
    report.worst_pos_mm_p95 = max(p95, report.worst_pos_mm_p95 or 0.0)
    limit = report.heldout_pos_mm_p95
    if limit is not None and p95 > UNLIKE_TRAINING_FACTOR * limit:
        report.unlike_training.append(rel)


def encode_shards(
    shards_dir: str | Path,
    ckpt_dir: str | Path,
    progress: ProgressFn | None = None,
    name: str | None = None,
    device: str = "cpu",
) -> EncodeReport:
    """Add RVQ tokens to every shard of ``shards_dir`` with the checkpoint ``ckpt_dir``."""
    shards_dir, ckpt_dir = Path(shards_dir), Path(ckpt_dir)
    manifest_path = shards_dir / MANIFEST_FILE
    manifest = _read_manifest(manifest_path)
    tok = Tokenizer.load(ckpt_dir, device=device)
    ck = tok.checkpoint_id or ""  # Tokenizer.load always sets it
    shards = find_shards(shards_dir)
    if not shards:
        raise SourceError(f"{shards_dir}: no shard-*.tar files")
    # Name -> entry, in the manifest's order; a shard it does not list is added at the end.
    entries = {e.name: e for e in manifest.shards}
    report = EncodeReport(shards=len(shards), checkpoint_sha256=ck)
    val = read_config(ckpt_dir).get("metrics", {}).get("val") or {}
    if val.get("prefixes"):
        report.heldout_pos_mm_p95 = float(val["prefixes"][-1]["pos_mm_p95"])
    for i, path in enumerate(shards):
        rel = path.relative_to(shards_dir).as_posix()
        entry = entries.get(rel)
        if progress:
            progress("tokenize", i, len(shards))
        found = sha256_file(path)
        if entry is not None and entry.sha256 != found:
            report.failed.append(ShardFailure(rel, _mismatch(path, found, entry.sha256)))
            continue
        if entry is not None and entry.tokenizer_checkpoint_sha256 == ck:
            report.skipped.append(rel)
            report.samples += entry.samples
            _check_round_trip(report, rel, entry)
            continue
        try:
            errors = rewrite_shard(path, tok)
        except UserError as exc:  # the shard was not rewritten: nothing of it changed
            report.failed.append(ShardFailure(rel, str(exc)))
            continue
        n = len(errors)
        entry = ShardEntry(
            name=rel,
            samples=n,
            bytes=path.stat().st_size,
            sha256=sha256_file(path),
            split=entry.split if entry is not None else split_of_shard(rel),
            tokenizer_checkpoint_sha256=ck,
            round_trip_pos_mm=(
                RoundTrip(
                    mean=float(errors.mean()),
                    p95=float(np.percentile(errors, 95)),
                    max=float(errors.max()),
                )
                if n
                else (entry.round_trip_pos_mm if entry is not None else None)
            ),
        )
        entries[rel] = entry
        _check_round_trip(report, rel, entry)
        report.samples += n
        report.written.append(rel)
        manifest = replace(manifest, shards=tuple(entries.values()))
        write_manifest(manifest_path, manifest)
    if report.failed:  # the tokenizer entry says every shard holds its tokens: not so
        if progress:
            progress("tokenize", len(shards), len(shards))
        return report
    manifest = replace(
        manifest,
        tokenizer=TokenizerInfo(
            name=name or ckpt_dir.resolve().name,
            checkpoint_sha256=ck,
            num_tokens=tok.num_tokens,
            codebook_size=tok.codebook_size,
        ),
    )
    write_manifest(manifest_path, manifest)
    if progress:
        progress("tokenize", len(shards), len(shards))
    return report
