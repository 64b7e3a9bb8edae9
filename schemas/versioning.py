"""Schema versions of every artifact, and the one check that readers apply.

Versions are ``"MAJOR.MINOR"`` strings stored as ``schema_version`` in the artifact itself. A reader
accepts any minor version of the major it knows (minor bumps only add optional fields) and refuses
another major version with a message naming the file and both versions.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from os import PathLike

from schemas.errors import UserError

__all__ = [
    "SESSION",
    "EPISODE_MCAP",
    "LABELS",
    "SHARD",
    "SHARD_MANIFEST",
    "SOFTWARE_NAME",
    "UNKNOWN_SOFTWARE_VERSION",
    "SchemaVersionError",
    "software_version",
    "parse_version",
    "check_version",
]


# One entry per artifact kind; bump MINOR for additive changes, MAJOR for breaking ones.
SESSION = "1.0"  # raw session directory (session.json and its CSV files)
EPISODE_MCAP = "1.1"  # one episode as MCAP (1.1: /{side}_tracker/fusion, the fusion decisions)
LABELS = "1.0"  # per-episode labels sidecar
SHARD = "1.0"  # WebDataset training shards (meta.json, stats)
# manifest.json of a shard folder; 1.1 added qc_excluded (episodes left out for QC error flags),
# 1.2 shards[].tokenizer_out_of_range (samples outside the tokenizer's training bounds).
SHARD_MANIFEST = "1.2"
CATALOG = "1.3"  # Parquet catalog tables (schemas/catalog_v1.md), in each file's metadata

# What every artifact records as the software that wrote it (MCAP metadata, manifests, catalogs).
SOFTWARE_NAME = "umi-pipeline"
UNKNOWN_SOFTWARE_VERSION = "0+unknown"  # running from a source tree that was never installed


def software_version() -> str:
    """The installed ``umi-pipeline`` version; it goes into fingerprints, so one answer for all."""
    try:
        return version(SOFTWARE_NAME)
    except PackageNotFoundError:
        return UNKNOWN_SOFTWARE_VERSION


class SchemaVersionError(UserError, ValueError):
    """An artifact's ``schema_version`` is missing, malformed or of an unsupported major version."""


def parse_version(version: str) -> tuple[int, int]:
    """``"1.2"`` -> ``(1, 2)``; raises ``ValueError`` on anything else."""
    major, _, minor = str(version).partition(".")
    if not (major.isdigit() and minor.isdigit()):
        raise ValueError(f"schema_version must look like 'MAJOR.MINOR', got {version!r}")
    return int(major), int(minor)


def check_version(found: object, supported: str, path: str | PathLike[str], kind: str) -> None:
    """Refuse ``found`` unless its major version equals ``supported``'s.

    ``kind`` names the artifact ("session.json", "labels", ...) for the message.
    """
    if found is None:
        raise SchemaVersionError(
            f"{path}: {kind} has no schema_version (this reader supports {supported})"
        )
    try:
        found_major, _ = parse_version(str(found))
    except ValueError as exc:
        raise SchemaVersionError(f"{path}: {kind} {exc}") from None
    if found_major != parse_version(supported)[0]:
        raise SchemaVersionError(
            f"{path}: {kind} has schema_version {found}, but this reader supports {supported} "
            f"(major version {parse_version(supported)[0]} only); upgrade umi-pipeline or convert the file"
        )
