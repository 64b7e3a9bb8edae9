"""Rolling shards: samples in, ``shard-%06d.tar`` files out, each complete or absent.

A shard is written as ``shard-NNNNNN.tar.tmp`` and put in place by ``schemas.atomic``; it closes when it holds
``max_samples`` samples or the next sample would take it past ``max_bytes`` (a shard always holds at
least one sample, so one huge sample still gets written).

Putting a shard in place waits for the disk (the file and then its folder fsynced: tens of ms for
a shard of 20 MB), so it happens in one closing thread, in shard order, while the next shard is
written; ``on_close`` runs there too. Once a close fails, the shards closed after it are dropped
(never renamed), and the error is raised by the next ``write``, ``close_shard`` or ``flush``.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor, wait
from pathlib import Path

from schemas import shard_format as S
from schemas.atomic import AtomicFile
from schemas.shard_tar import ShardTarWriter, sample_tar_size

__all__ = ["RollingShards"]


class _HashingFile:
    """A write-only file that hashes what passes through (tarfile needs write and tell)."""

    def __init__(self, final: Path):
        self._atomic = AtomicFile(final, tmp=final.with_name(final.name + S.SHARD_TMP_SUFFIX))
        self._f = self._atomic.file
        self._h = hashlib.sha256()
        self._n = 0

    def write(self, data: bytes) -> int:
        self._h.update(data)
        self._n += len(data)
        return self._f.write(data)

    def tell(self) -> int:
        return self._n

    def finish(self) -> tuple[int, str]:
        """Put the shard in place (fsynced, renamed, folder fsynced); its size and digest."""
        self._atomic.commit()
        return self._n, "sha256:" + self._h.hexdigest()

    def abandon(self) -> None:
        self._atomic.abort()


class RollingShards:
    """Write samples into numbered shards in ``folder``, starting at ``start_index``.

    ``on_close(info)`` runs after each shard is renamed into place, with ``{"name", "samples",
    "bytes", "sha256"}`` (the manifest entry; ``name`` relative to ``folder``), in the closing
    thread (module docstring), one shard at a time, in order. :meth:`flush` waits for them all.
    """

    def __init__(
        self,
        folder: Path,
        max_samples: int,
        max_bytes: int,
        on_close: Callable[[dict], None],
        start_index: int = 0,
    ):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_samples, self.max_bytes = max_samples, max_bytes
        self.on_close = on_close
        self.index = start_index
        self._file: _HashingFile | None = None
        self._tar: ShardTarWriter | None = None
        self._closer: ThreadPoolExecutor | None = None
        self._closing: deque[Future] = deque()
        self._failed: BaseException | None = None

    def _path(self) -> Path:
        return self.folder / S.shard_name(self.index)

    def _raise_failure(self) -> None:
        if self._failed is not None:
            raise self._failed

    def write(self, sample: Mapping[str, object]) -> None:
        self._raise_failure()
        if self._tar is not None:
            full = self._tar.samples >= self.max_samples
            too_big = self._tar.bytes_written + sample_tar_size(sample) > self.max_bytes
            if full or too_big:
                self.close_shard()
        if self._tar is None:
            self._file = _HashingFile(self._path())
            self._tar = ShardTarWriter(self._file)
        self._tar.write(sample)

    def close_shard(self) -> None:
        """End the open shard (if any) and hand it to the closing thread."""
        self._raise_failure()
        if self._tar is None:
            return
        samples = self._tar.samples
        self._tar.close()
        assert self._file is not None  # opened with the tar
        file, final = self._file, self._path()
        self._tar = self._file = None
        self.index += 1
        if self._closer is None:
            self._closer = ThreadPoolExecutor(1, thread_name_prefix="shard-close")
        self._closing.append(self._closer.submit(self._finish, file, final, samples))
        while self._closing and self._closing[0].done():
            self._closing.popleft()
        self._raise_failure()

    def _finish(self, file: _HashingFile, final: Path, samples: int) -> None:
        if self._failed is not None:
            file.abandon()
            return
        try:
            size, digest = file.finish()
            self.on_close({"name": final.name, "samples": samples, "bytes": size, "sha256": digest})
        except BaseException as exc:  # noqa: BLE001 - raised in the writing thread
            self._failed = exc

    def flush(self) -> None:
        """Wait until every closed shard is in place and its ``on_close`` has run."""
        wait(self._closing)
        self._closing.clear()
        self._raise_failure()

    def abandon(self) -> None:
        """Drop the open shard (after an error): its ``.tmp`` is removed, nothing is renamed.

        Shards closed before it still go in place (a failed close drops the rest)."""
        if self._file is not None:
            self._file.abandon()
        self._tar = self._file = None
        self._stop_closer()

    def shutdown(self) -> None:
        """:meth:`flush`, then stop the closing thread."""
        try:
            self.flush()
        finally:
            self._stop_closer()

    def _stop_closer(self) -> None:
        # Waits for the shards handed over (an executor's shutdown runs what was submitted).
        if self._closer is not None:
            self._closer.shutdown()
            self._closer = None
        self._closing.clear()
