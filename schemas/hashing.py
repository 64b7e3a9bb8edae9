"""Content hashes as every manifest and sidecar writes them: ``"sha256:"`` + 64 lowercase hex."""

from __future__ import annotations

import hashlib
from os import PathLike

__all__ = ["sha256_file", "sha256_bytes"]


def sha256_file(path: str | PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return "sha256:" + hashlib.sha256(data).hexdigest()
