"""Verifying artifacts on the way to training: a shard folder against its manifest, an episode
folder against its catalog. ``umi verify`` runs these; ``umi bounds`` runs the quick shard check.

A shard folder (``schemas/shard_format_v1.md``) passes when:

- ``manifest.json`` reads (``schemas.shard_manifest``), and so do ``stats.json`` and the
  instruction files when present;
- every shard the manifest lists exists with the recorded ``bytes`` and ``sha256``, and no
  ``shard-*.tar`` is there that it does not list;
- every shard is a whole tar (``schemas.shard_tar.read_index``) holding the recorded number of
  samples, and ``num_samples`` is their sum;
- with ``decode`` (the default), every sample passes ``schemas.shard_format.validate_sample``:
  each member decodes (JPEG, ``.npy`` without pickle, JSON) with the format's shapes and ranges,
  with tokens when the manifest names a tokenizer, and no pickle-based member.

An episode folder (``*.mcap`` beside ``episodes.parquet``) passes when every episode MCAP reads
whole (every record, chunk CRCs checked, as many messages as its summary counts), reads as an
episode (``schemas.episode_read.read_episode``) with the frame count its catalog row records,
and every catalog row's file is there.

Each problem is one :class:`Failure` naming the file (and the member or field) and what is wrong;
nothing stops at the first one.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

from schemas import catalog
from schemas import shard_format as S
from schemas.errors import UserError
from schemas.hashing import sha256_file
from schemas.shard_manifest import Manifest, ManifestError, read_manifest
from schemas.shard_tar import ShardTarError, iter_samples, read_index
from schemas.split import SPLITS
from schemas.stats import STATS_FILE, StatsError, read_stats

__all__ = [
    "Failure",
    "VerifyReport",
    "VerifyError",
    "verify_path",
    "verify_shards",
    "verify_episodes",
    "shard_mismatches",
    "check_shard_hash",
]

Progress = Callable[[str, int, int], None]


class VerifyError(UserError, ValueError):
    """A path that is neither a shard folder nor an episode folder, or a shard whose sha256 is
    not the one its manifest records."""


@dataclass(frozen=True)
class Failure:
    file: str
    reason: str

    def to_json(self) -> dict[str, str]:
        return {"file": self.file, "reason": self.reason}


@dataclass
class VerifyReport:
    path: Path
    kind: str  # "shards" | "episodes"
    checked: int = 0  # shards or episode files looked at
    samples: int = 0  # shards: samples read; episodes: frames read
    failures: list[Failure] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    def fail(self, file: str | PathLike[str], reason: str) -> None:
        """Record a failure; a reason that starts by naming the file does not name it twice."""
        self.failures.append(Failure(str(file), reason.removeprefix(f"{file}: ")))

    def to_json(self) -> dict[str, object]:
        return {
            "path": str(self.path),
            "kind": self.kind,
            "ok": self.ok,
            "checked": self.checked,
            "samples" if self.kind == "shards" else "frames": self.samples,
            "failures": [f.to_json() for f in self.failures],
        }


def _shard_files(folder: Path) -> list[Path]:
    return [
        p
        for s in SPLITS
        for p in sorted((folder if s == "train" else folder / s).glob(S.SHARD_GLOB))
    ]


def shard_mismatches(folder: str | PathLike[str], manifest: Manifest) -> list[Failure]:
    """Shards of ``folder`` that are missing, unlisted, or differ in size or sha256 from
    ``manifest`` (the quick check: hashes only, nothing decoded)."""
    folder = Path(folder)
    out: list[Failure] = []
    listed = {e.name for e in manifest.shards}
    for entry in manifest.shards:
        p = folder / entry.name
        if not p.is_file():
            out.append(Failure(str(p), "listed in manifest.json but missing"))
            continue
        size = p.stat().st_size
        if size != entry.bytes:
            out.append(
                Failure(str(p), f"{size} bytes, manifest.json records {entry.bytes}: damaged")
            )
            continue
        found = sha256_file(p)
        if found != entry.sha256:
            out.append(
                Failure(str(p), f"sha256 {found}, manifest.json records {entry.sha256}: damaged")
            )
    for p in _shard_files(folder):
        if p.relative_to(folder).as_posix() not in listed:
            out.append(Failure(str(p), "a shard manifest.json does not list"))
    return out


def check_shard_hash(path: str | PathLike[str]) -> bool:
    """Raise :class:`VerifyError` unless the shard has the sha256 that its folder's manifest
    records (the manifest beside it, or one folder up for ``val/``). False when no manifest lists
    it (nothing to check against), True when it matches."""
    path = Path(path)
    for folder in (path.parent, path.parent.parent):
        if not (folder / S.MANIFEST_FILE).is_file():
            continue
        try:
            manifest = read_manifest(folder / S.MANIFEST_FILE)
        except ManifestError as exc:
            raise VerifyError(f"{path}: cannot check it: {exc}") from None
        name = path.relative_to(folder).as_posix()
        entry = next((e for e in manifest.shards if e.name == name), None)
        if entry is None:
            return False
        found = sha256_file(path)
        if found != entry.sha256:
            raise VerifyError(
                f"{path}: sha256 {found}, but {folder / S.MANIFEST_FILE} records {entry.sha256}: "
                "damaged or changed since it was written (umi verify; umi shard writes it again)"
            )
        return True
    return False


def _check_json_files(folder: Path, report: VerifyReport) -> None:
    stats = folder / STATS_FILE
    if stats.exists():
        try:
            read_stats(stats)
        except StatsError as exc:
            report.fail(stats, str(exc))
    for name, augmented in ((S.INSTRUCTIONS_FILE, False), (S.INSTRUCTIONS_AUGMENTED_FILE, True)):
        p = folder / name
        if not p.exists():
            continue
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            report.fail(p, f"not readable JSON ({exc})")
            continue
        for problem in S.validate_instructions(doc, str(p), augmented=augmented)[:1]:
            report.fail(p, str(problem))


def verify_shards(
    folder: str | PathLike[str], decode: bool = True, progress: Progress | None = None
) -> VerifyReport:
    """Check a shard folder (module docstring); every problem is a failure of the report."""
    folder = Path(folder)
    report = VerifyReport(folder, "shards")
    try:
        manifest: Manifest | None = read_manifest(folder / S.MANIFEST_FILE)
    except ManifestError as exc:
        report.fail(folder / S.MANIFEST_FILE, str(exc))
        manifest = None
    _check_json_files(folder, report)
    if manifest is None:
        return report
    report.failures += shard_mismatches(folder, manifest)
    tokens = manifest.tokenizer is not None
    per_split: dict[str, int] = {}
    for i, entry in enumerate(manifest.shards):
        if progress:
            progress("verify shards", i, len(manifest.shards))
        p = folder / entry.name
        if not p.is_file():
            continue
        report.checked += 1
        n = _check_shard(p, entry.samples, decode, tokens, report)
        report.samples += n
        per_split[entry.split] = per_split.get(entry.split, 0) + n
    if progress:
        progress("verify shards", len(manifest.shards), len(manifest.shards))
    recorded = sum(e.samples for e in manifest.shards)
    if manifest.num_samples != recorded:
        report.fail(
            folder / S.MANIFEST_FILE,
            f"num_samples {manifest.num_samples}, but its shards record {recorded}",
        )
    return report


def _check_shard(
    path: Path, recorded: int, decode: bool, tokens: bool, report: VerifyReport
) -> int:
    """Samples read from one shard; its problems go into ``report``."""
    try:
        n = len(read_index(path))
    except ShardTarError as exc:
        report.fail(path, str(exc))
        return 0
    if n != recorded:
        report.fail(path, f"holds {n} samples, manifest.json records {recorded}")
    if decode:
        bad = 0
        for sample in iter_samples(path):
            problems = S.validate_sample(sample, str(path), require_tokens=tokens)
            if problems:
                bad += 1
                if bad <= 3:  # the first few name the members; the count says the rest
                    p = problems[0]
                    member = f"member {sample['__key__']}.{p.field}" if p.field else p.where
                    report.fail(path, f"{member}: {p.message}")
        if bad > 3:
            report.fail(path, f"{bad} samples in all fail to decode or validate")
    return n


def verify_episodes(folder: str | PathLike[str], progress: Progress | None = None) -> VerifyReport:
    """Check an episode folder (module docstring); every problem is a failure of the report."""
    folder = Path(folder)
    report = VerifyReport(folder, "episodes")
    cat = folder / catalog.EPISODES_FILE
    rows: dict[str, dict[str, Any]] = {}
    if cat.exists():
        try:
            rows = {str(r["path"]): r for r in catalog.read_rows(cat) if r.get("path")}
        except Exception as exc:  # pyarrow raises several kinds for a damaged file
            report.fail(cat, f"not a readable catalog ({exc})")
    files = sorted(folder.glob("*.mcap"))
    for name in sorted(set(rows) - {p.name for p in files}):
        report.fail(folder / name, f"listed in {catalog.EPISODES_FILE} but missing")
    for i, path in enumerate(files):
        if progress:
            progress("verify episodes", i, len(files))
        report.checked += 1
        frames = _check_episode(path, report)
        if frames is None:
            continue
        report.samples += frames
        row = rows.get(path.name)
        if cat.exists() and row is None:
            report.fail(path, f"not in {catalog.EPISODES_FILE}")
        elif row is not None and row.get("frames") is not None and int(row["frames"]) != frames:
            report.fail(
                path, f"{frames} frames, {catalog.EPISODES_FILE} records {int(row['frames'])}"
            )
    if progress:
        progress("verify episodes", len(files), len(files))
    return report


def _check_episode(path: Path, report: VerifyReport) -> int | None:
    """The episode's frame count, or None after recording why it cannot be read whole."""
    # Here, not at the top: the training loader imports this module for its hash check.
    from mcap.reader import make_reader

    from schemas.episode_read import read_episode

    try:
        with path.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            n = sum(1 for _ in reader.iter_messages(log_time_order=False))
        if summary is not None and summary.statistics is not None:
            expected = summary.statistics.message_count
            if n != expected:
                report.fail(path, f"{n} messages read, its summary counts {expected}")
                return None
        return read_episode(path).n_frames
    except UserError as exc:
        report.fail(path, str(exc))
    except Exception as exc:  # the mcap library's own errors for a damaged file
        report.fail(path, f"not a readable MCAP ({type(exc).__name__}: {exc})")
    return None


def verify_path(
    path: str | PathLike[str], decode: bool = True, progress: Progress | None = None
) -> VerifyReport:
    """A shard folder (``manifest.json`` or ``shard-*.tar``) or an episode folder (``*.mcap``)."""
    path = Path(path)
    if not path.is_dir():
        what = "no such folder" if not path.exists() else "not a folder"
        raise VerifyError(f"{path}: {what} (expected a shard folder or an episode folder)")
    if (path / S.MANIFEST_FILE).exists() or _shard_files(path):
        return verify_shards(path, decode=decode, progress=progress)
    if any(path.glob("*.mcap")) or (path / catalog.EPISODES_FILE).exists():
        return verify_episodes(path, progress=progress)
    raise VerifyError(
        f"{path}: neither a shard folder (manifest.json, shard-*.tar) nor an episode folder "
        "(*.mcap, episodes.parquet)"
    )
