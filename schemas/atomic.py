"""Atomic file writes: the one way every stage puts a file (or a folder) in place.

The data goes to a temporary name in the target's own folder (same file system, so the rename is
atomic), the file is fsynced, renamed over the target, and then the folder is fsynced so that the
rename itself survives a power cut. A reader sees the old file or the new one, never half of
either; any failure removes the temporary file, and a crash leaves at most a temporary name
beside the target (``.NAME.XXXX.tmp``, or the fixed ``tmp`` name a format asks for, which that
stage clears on its next run).

Three shapes, for three kinds of writer:

- :func:`write_bytes_atomic` / :func:`write_text_atomic`: the data is already in memory.
- :func:`open_atomic` (a ``with`` block yielding the file object) and :func:`atomic_path` (yielding
  a temporary path, for libraries that insist on writing to a path themselves, e.g. Parquet or
  Rerun). :class:`AtomicFile` is the same thing for a writer that stays open across calls
  (a rolling shard, an episode MCAP): ``commit()`` or ``abort()``.
- :func:`atomic_directory`: a whole folder built under a temporary sibling name, then renamed.

Before any work starts, a command checks where it will write with :func:`writable_dir` (an output
folder: created if need be, a file there refused, a probe file written and removed) or
:func:`writable_file` (an output file: not a folder, its folder writable), which raise
:class:`OutputPathError` naming the path and what is wrong, so that a long run never ends on a
traceback from its last write. URLs (``scheme://``) are left to the storage layer that opens them.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from os import PathLike
from pathlib import Path
from typing import IO

from schemas.errors import UserError

__all__ = [
    "OutputPathError",
    "writable_dir",
    "writable_file",
    "AtomicFile",
    "atomic_directory",
    "atomic_path",
    "fsync_dir",
    "open_atomic",
    "write_bytes_atomic",
    "write_text_atomic",
]

StrPath = str | PathLike[str]


class OutputPathError(UserError, OSError):
    """An output path that cannot be written: a file where a folder is wanted (or the reverse),
    a folder that cannot be created, no permission, a read-only or full disk."""


def _is_url(path: StrPath) -> bool:
    return "://" in str(path)


def writable_dir(path: StrPath, what: str = "output folder") -> None:
    """Check that ``path`` is a folder this process can write into (created with its parents if
    missing). A URL (``s3://...``) is left to the storage layer, which commits objects whole."""
    if _is_url(path):
        return
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{path}: cannot write the {what}: it is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputPathError(
            f"{path}: cannot write the {what}: {exc.strerror or exc}" + _blocker(path)
        ) from None


def writable_file(path: StrPath, what: str = "output file") -> None:
    """Check that ``path`` is a file this process can create or replace (its folder created if
    missing). A URL is left to the storage layer, as in :func:`writable_dir`."""
    if _is_url(path):
        return
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{path}: cannot write the {what}: it is a folder; give a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputPathError(f"{path}: cannot write the {what}: permission denied")
    writable_dir(path.parent, f"folder of the {what}")


def _blocker(path: Path) -> str:
    """Which parent of ``path`` is a file, when one is (what ENOTDIR / EEXIST mean)."""
    for parent in path.parents:
        if parent.exists():
            return "" if parent.is_dir() else f" ({parent} is a file, not a folder)"
    return ""


def fsync_dir(directory: StrPath) -> None:
    """Make a rename inside ``directory`` durable (POSIX). Harmless where a folder cannot be
    opened or fsynced (Windows, some network file systems): there the rename is all we have."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    """fsync a file that a library wrote and closed by name."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _usual_permissions(path: Path, mode: int = 0o666) -> None:
    # mkstemp creates 0600 (mkdtemp 0700); a result gets what open() or mkdir() would give it.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, mode & ~umask)


def _temp_name(target: Path) -> Path:
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    return Path(tmp)


def _put_in_place(tmp: Path, target: Path) -> None:
    """The end of every write: usual permissions, rename over ``target``, fsync the folder."""
    _usual_permissions(tmp)
    os.replace(tmp, target)
    fsync_dir(target.parent)


class AtomicFile:
    """A binary file written under a temporary name beside ``target``; :meth:`commit` fsyncs it,
    renames it over ``target`` and fsyncs the folder, :meth:`abort` (or a failing commit) removes
    it. ``tmp`` fixes the temporary name where a format documents one (``NAME.tar.tmp``); by
    default it is a fresh unique ``.NAME.XXXX.tmp``. As a context manager: commit on success,
    abort on any exception."""

    def __init__(self, target: StrPath, *, tmp: StrPath | None = None) -> None:
        self.target = Path(target)
        self.tmp = Path(tmp) if tmp is not None else _temp_name(self.target)
        # A stale fixed-name temp file is a previous run that died: never a result, overwrite it.
        self.file: IO[bytes] = open(self.tmp, "wb")  # noqa: SIM115 (closed by commit or abort)
        self.done = False

    def commit(self) -> None:
        if self.done:
            raise ValueError(f"{self.target}: already committed or aborted")
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            _put_in_place(self.tmp, self.target)
        except BaseException:
            self.abort()
            raise
        self.done = True

    def abort(self) -> None:
        """Drop everything written: no temporary file, the target untouched."""
        self.done = True
        if not self.file.closed:
            self.file.close()
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> AtomicFile:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


@contextmanager
def open_atomic(target: StrPath, *, tmp: StrPath | None = None) -> Iterator[IO[bytes]]:
    """``with open_atomic(path) as f: f.write(...)``: ``path`` appears whole when the block ends
    without an exception, and is untouched (no temporary file left) when it raises."""
    with AtomicFile(target, tmp=tmp) as af:
        yield af.file


@contextmanager
def atomic_path(target: StrPath, *, tmp: StrPath | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``target`` for a library that writes (and closes) the file
    itself; when the block ends the file is fsynced and renamed over ``target``. On an exception
    the temporary file is removed and ``target`` is untouched."""
    target = Path(target)
    path = Path(tmp) if tmp is not None else _temp_name(target)
    try:
        yield path
        _fsync_file(path)
        _put_in_place(path, target)
    except BaseException:
        path.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: StrPath, data: bytes) -> None:
    with AtomicFile(path) as af:
        af.file.write(data)


def write_text_atomic(path: StrPath, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def _fsync_tree(root: Path) -> None:
    for folder, _, files in os.walk(root):
        for name in files:
            _fsync_file(Path(folder) / name)
        fsync_dir(folder)


@contextmanager
def atomic_directory(target: StrPath) -> Iterator[Path]:
    """Yield a fresh temporary sibling folder of ``target``; when the block ends its files are
    fsynced and it is renamed to ``target`` (which must not exist, or be an empty folder), then
    the parent is fsynced. On an exception the temporary folder is removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".partial"))
    try:
        yield tmp
        _fsync_tree(tmp)
        _usual_permissions(tmp, 0o777)
        if target.exists():
            target.rmdir()  # empty (the caller checked); a non-empty one raises here
        tmp.rename(target)
        fsync_dir(target.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
