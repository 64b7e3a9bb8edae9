"""Atomic file writes, the one way every stage writes a small file.

The data goes to a temporary file in the target's own folder (same file system, so the rename is
atomic), is flushed to disk, then renamed over the target: a reader sees the old file or the new
one, never half of either, and a crash leaves at most a ``.*.tmp`` beside it.
"""

from __future__ import annotations

import os
import tempfile
from os import PathLike
from pathlib import Path


def write_bytes_atomic(path: str | PathLike[str], data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600; a result file gets the usual permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | PathLike[str], text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))
