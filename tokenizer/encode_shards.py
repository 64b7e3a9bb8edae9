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

Out-of-range samples (``tokenizer.api``: action chunks outside the checkpoint's training bounds,
with ``schemas.action_bounds.RANGE_MARGIN_FRACTION`` of margin) are clamped into the bounds before
encoding and counted per shard in the manifest (``shards[].tokenizer_out_of_range``). Before any
shard is written, every shard to write is scanned: when more than ``max_out_of_range`` of all
samples are outside, nothing is written and :class:`OutOfRangeError` says how many and where,
unless ``allow_out_of_range``.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from schemas.action_bounds import MAX_OUT_OF_RANGE_FRACTION, RangeCheck
from schemas.atomic import open_atomic
from schemas.errors import UserError
from schemas.hashing import sha256_file
from schemas.shard_format import (
    ACTION_SHAPE,
    ACTION_TOKEN_EXT,
    SHARD_TMP_SUFFIX,
    is_pickle_member,
    read_action,
)
from schemas.shard_manifest import (
    MANIFEST_FILE,
    Manifest,
    ManifestError,
    OutOfRangeCount,
    RoundTrip,
    ShardEntry,
    TokenizerInfo,
    read_manifest,
    split_of_shard,
    write_manifest,
)
from schemas.shard_tar import ShardTarError, ShardTarWriter, iter_samples, read_index
from tokenizer.api import TokenError, Tokenizer
from tokenizer.checkpoint import read_config
from tokenizer.metrics import chunk_errors
from tokenizer.sources import SourceError, find_shards

__all__ = [
    "EncodeReport",
    "ShardFailure",
    "OutOfRangeError",
    "MAX_OUT_OF_RANGE_FRACTION",
    "encode_shards",
    "rewrite_shard",
    "scan_range",
    "out_of_range_warning",
]

ProgressFn = Callable[[str, int, int], None]


# Shards whose round-trip p95 exceeds the checkpoint's held-out p95 by this factor are reported.
UNLIKE_TRAINING_FACTOR = 3.0


@dataclass(frozen=True)
class ShardFailure:
    """A shard left untouched, and why (the message names the shard and the member)."""

    shard: str  # relative to the shard folder
    error: str


class OutOfRangeError(TokenError):
    """Too many samples lie outside the tokenizer's training bounds; nothing was written."""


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
    out_of_range: int = 0  # samples outside the training bounds (clamped), over every shard
    out_of_range_by_shard: dict[str, int] = field(default_factory=dict)  # shards with any

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def out_of_range_fraction(self) -> float:
        return self.out_of_range / self.samples if self.samples else 0.0


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _read_samples(path: Path) -> list[tuple[dict, np.ndarray]]:
    """``[(sample members without old tokens, action (24, 20))]`` of one shard, in order."""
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
        samples.append((sample, read_action(sample, str(path), SourceError)))
    return samples


def _actions(samples: list[tuple[dict, np.ndarray]]) -> np.ndarray:
    return np.stack([a for _, a in samples]) if samples else np.empty((0, *ACTION_SHAPE))


def scan_range(path: Path, tok: Tokenizer) -> RangeCheck:
    """Which samples of one shard lie outside the tokenizer's training bounds (nothing written)."""
    return tok.range_check(_actions(_read_samples(path)))


def _count(check: RangeCheck) -> OutOfRangeCount:
    by_dim = {k: v for k, v in check.by_dim().items() if v}
    return OutOfRangeCount(check.out_of_range, check.margin_fraction, by_dim)


def rewrite_shard(path: Path, tok: Tokenizer) -> tuple[np.ndarray, RangeCheck]:
    """Rewrite one shard with fresh tokens (via ``NAME.tar.tmp``); out-of-range chunks clamped.

    Returns each sample's round-trip position error (mm, against the unclamped action): the mean
    over steps, the worse arm; and which samples were out of range.
    """
    samples = _read_samples(path)
    actions = _actions(samples)
    enc = tok.encode_checked(actions, "clamp")
    tokens = enc.tokens.astype("<i2")
    errors = np.zeros(len(samples))
    if samples:
        errors = chunk_errors(actions, tok.decode(tokens))["pos_mm"].mean(axis=1).max(axis=1)
    with open_atomic(path, tmp=path.with_name(path.name + SHARD_TMP_SUFFIX)) as f:
        writer = ShardTarWriter(f)
        for (sample, _), t in zip(samples, tokens, strict=True):
            writer.write({**sample, ACTION_TOKEN_EXT: _npy_bytes(t)})
        writer.close()
    return errors, enc.range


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


def out_of_range_warning(report: EncodeReport) -> str | None:
    """The warning to print when some samples were out of range (None when none were)."""
    if not report.out_of_range:
        return None
    worst = max(report.out_of_range_by_shard.items(), key=lambda kv: kv[1])
    return (
        f"{report.out_of_range} of {report.samples} samples "
        f"({100 * report.out_of_range_fraction:.2f} %) lie outside the tokenizer's training "
        f"bounds: clamped into them before encoding, so their tokens decode to the clamped "
        f"motion; counted per shard in manifest.json (shards[].tokenizer_out_of_range), most in "
        f"{worst[0]} ({worst[1]})"
    )


def _add_out_of_range(report: EncodeReport, rel: str, count: OutOfRangeCount | None) -> None:
    if count is not None and count.samples:
        report.out_of_range += count.samples
        report.out_of_range_by_shard[rel] = count.samples


def _refuse_out_of_range(
    tok: Tokenizer,
    shards: list[Path],
    rels: list[str],
    done: set[str],
    entries: dict[str, ShardEntry],
    max_fraction: float,
    progress: ProgressFn | None,
) -> None:
    """Scan every shard to write (recorded counts for the others); raise when too many are out."""
    out, total = 0, 0
    worst: tuple[int, str] = (0, "")
    dims: dict[str, int] = {}
    for i, (rel, path) in enumerate(zip(rels, shards, strict=True)):
        if progress:
            progress("check range", i, len(shards))
        entry = entries.get(rel)
        if rel in done and entry is not None and entry.tokenizer_out_of_range is not None:
            count, n = entry.tokenizer_out_of_range, entry.samples
        else:
            try:
                check = scan_range(path, tok)
            except UserError:  # unreadable: the loop below lists it as failed, untouched
                continue
            count, n = _count(check), len(check.outside)
        out, total = out + count.samples, total + n
        worst = max(worst, (count.samples, rel))
        for k, v in count.by_dim.items():
            dims[k] = dims.get(k, 0) + v
    if total and out / total > max_fraction:
        top = ", ".join(f"{k} {v}" for k, v in sorted(dims.items(), key=lambda kv: -kv[1])[:4])
        raise OutOfRangeError(
            f"{out} of {total} samples ({100 * out / total:.1f} %) lie outside the tokenizer's "
            f"training bounds (over the {100 * max_fraction:g} % allowed); most in {worst[1]} "
            f"({worst[0]}); samples outside per dim: {top}. Nothing was written. Train the "
            "tokenizer on such motion (umi tokenizer train), or pass --allow-out-of-range to "
            "encode them clamped into the bounds and counted in manifest.json"
        )


def encode_shards(
    shards_dir: str | Path,
    ckpt_dir: str | Path,
    progress: ProgressFn | None = None,
    name: str | None = None,
    device: str = "cpu",
    allow_out_of_range: bool = False,
    max_out_of_range: float = MAX_OUT_OF_RANGE_FRACTION,
) -> EncodeReport:
    """Add RVQ tokens to every shard of ``shards_dir`` with the checkpoint ``ckpt_dir``.

    Refuses (:class:`OutOfRangeError`, before writing anything) when more than
    ``max_out_of_range`` of the samples lie outside the training bounds, unless
    ``allow_out_of_range``; either way they are clamped, flagged and counted.
    """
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
    rels = [p.relative_to(shards_dir).as_posix() for p in shards]
    # Each shard read once for its hash: what decides both "already done" and "damaged since".
    found = {rel: sha256_file(path) for rel, path in zip(rels, shards, strict=True)}
    done = {
        rel
        for rel in rels
        if (e := entries.get(rel)) is not None
        and e.tokenizer_checkpoint_sha256 == ck
        and e.tokenizer_out_of_range is not None
        and e.sha256 == found[rel]
    }
    if not allow_out_of_range and len(done) < len(rels):  # nothing to write: nothing to refuse
        _refuse_out_of_range(tok, shards, rels, done, entries, max_out_of_range, progress)
    for i, (rel, path) in enumerate(zip(rels, shards, strict=True)):
        entry = entries.get(rel)
        if progress:
            progress("tokenize", i, len(shards))
        if entry is not None and entry.sha256 != found[rel]:
            report.failed.append(ShardFailure(rel, _mismatch(path, found[rel], entry.sha256)))
            continue
        if rel in done and entry is not None:
            report.skipped.append(rel)
            report.samples += entry.samples
            _add_out_of_range(report, rel, entry.tokenizer_out_of_range)
            _check_round_trip(report, rel, entry)
            continue
        try:
            errors, check = rewrite_shard(path, tok)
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
            tokenizer_out_of_range=_count(check),
        )
        entries[rel] = entry
        _add_out_of_range(report, rel, entry.tokenizer_out_of_range)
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
