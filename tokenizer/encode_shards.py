"""Fill ``{key}.action_token.npy`` into existing shards, shard by shard, atomically.

For every ``shard-*.tar`` (in the folder and its split subfolders such as ``val/``,
:func:`sources.find_shards`): read the samples in order (``schemas.shard_tar.iter_samples``), drop
any old ``action_token.npy``, and write each sample's members followed by its tokens (int16 (27,),
``np.save``) to ``NAME.tar.tmp`` with ``schemas.shard_tar.ShardTarWriter`` (the shard format's
fixed member order and headers: mtime 0, uid/gid 0, empty uname/gname, mode 0644), then rename
it over the shard. The same shard and checkpoint give byte-identical output.

After each shard, ``manifest.json`` is rewritten atomically: that shard's ``bytes`` and ``sha256``
(``sha256:<hex>``) and ``tokenizer_checkpoint_sha256`` (which checkpoint tokenized it); at the end,
``tokenizer`` = ``{"name", "checkpoint_sha256", "num_tokens", "codebook_size"}``. Re-running with
the same checkpoint skips shards that record it and still match their manifest hash; a shard
tokenized by another checkpoint is rewritten.

Every written shard's tokens are decoded again and compared with its actions: the manifest entry
records ``round_trip_pos_mm`` (mean, p95, max over samples of each sample's mean position error,
its worse arm), and the report compares the worst shard's p95 with the checkpoint's own held-out
p95: a learned tokenizer fed motion unlike its training data reconstructs it badly, within its
training bounds too (real handheld VIVE motion through a tokenizer trained on the simulator: 68 mm
mean against 0.59 mm held-out).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.atomic import write_text_atomic
from schemas.hashing import sha256_file
from schemas.shard_format import (
    ACTION_DTYPE,
    ACTION_EXT,
    ACTION_SHAPE,
    ACTION_TOKEN_EXT,
    MANIFEST_FILE,
    SHARD_TMP_SUFFIX,
)
from schemas.shard_tar import ShardTarWriter, iter_samples
from tokenizer.api import Tokenizer
from tokenizer.checkpoint import read_config
from tokenizer.metrics import chunk_errors
from tokenizer.sources import SourceError, find_shards, read_json_object

__all__ = ["EncodeReport", "encode_shards", "rewrite_shard"]

ProgressFn = Callable[[str, int, int], None]


# Shards whose round-trip p95 exceeds the checkpoint's held-out p95 by this factor are reported.
UNLIKE_TRAINING_FACTOR = 3.0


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


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def rewrite_shard(path: Path, tok: Tokenizer) -> np.ndarray:
    """Rewrite one shard with fresh tokens (via ``NAME.tar.tmp``).

    Returns each sample's round-trip position error (mm): the mean over steps, the worse arm.
    """
    samples = []
    for sample in iter_samples(path):
        sample.pop(ACTION_TOKEN_EXT, None)  # replaced below
        key = sample["__key__"]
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
    tmp = path.with_name(path.name + SHARD_TMP_SUFFIX)
    try:
        with tmp.open("wb") as f:
            writer = ShardTarWriter(f)
            for (sample, _), t in zip(samples, tokens, strict=True):
                writer.write({**sample, ACTION_TOKEN_EXT: _npy_bytes(t)})
            writer.close()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return errors


def _read_manifest(path: Path) -> dict:
    doc = read_json_object(path, "manifest.json (is this a shard folder?)")
    if not isinstance(doc.get("shards"), list):
        raise SourceError(f"{path}: field 'shards' must be a list")
    return doc


def _check_round_trip(report: EncodeReport, rel: str, entry: dict) -> None:
    rt = entry.get("round_trip_pos_mm")
    if not isinstance(rt, dict):
        return
    p95 = float(rt["p95"])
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
    ck = tok.checkpoint_id
    assert ck is not None  # Tokenizer.load records the checkpoint's hash
    shards = find_shards(shards_dir)
    if not shards:
        raise SourceError(f"{shards_dir}: no shard-*.tar files")
    entries = {}
    for e in manifest["shards"]:
        if isinstance(e, dict) and "name" in e:
            entries[str(e["name"])] = e
    report = EncodeReport(shards=len(shards), checkpoint_sha256=ck)
    val = read_config(ckpt_dir).get("metrics", {}).get("val") or {}
    if val.get("prefixes"):
        report.heldout_pos_mm_p95 = float(val["prefixes"][-1]["pos_mm_p95"])
    for i, path in enumerate(shards):
        rel = path.relative_to(shards_dir).as_posix()
        entry = entries.get(rel)
        if entry is None:
            entry = {"name": rel}
            manifest["shards"].append(entry)
            entries[rel] = entry
        if progress:
            progress("tokenize", i, len(shards))
        if entry.get("tokenizer_checkpoint_sha256") == ck and entry.get("sha256") == sha256_file(
            path
        ):
            report.skipped.append(rel)
            report.samples += int(entry.get("samples", 0))
            _check_round_trip(report, rel, entry)
            continue
        errors = rewrite_shard(path, tok)
        n = len(errors)
        entry["samples"] = n
        entry["bytes"] = path.stat().st_size
        entry["sha256"] = sha256_file(path)
        entry["tokenizer_checkpoint_sha256"] = ck
        if n:
            entry["round_trip_pos_mm"] = {
                "mean": float(errors.mean()),
                "p95": float(np.percentile(errors, 95)),
                "max": float(errors.max()),
            }
        _check_round_trip(report, rel, entry)
        report.samples += n
        report.written.append(rel)
        write_text_atomic(manifest_path, json.dumps(manifest, indent=2) + "\n")
    manifest["tokenizer"] = {
        "name": name or ckpt_dir.resolve().name,
        "checkpoint_sha256": ck,
        "num_tokens": tok.num_tokens,
        "codebook_size": tok.codebook_size,
    }
    write_text_atomic(manifest_path, json.dumps(manifest, indent=2) + "\n")
    if progress:
        progress("tokenize", len(shards), len(shards))
    return report
