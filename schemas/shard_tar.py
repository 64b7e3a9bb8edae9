"""The exact tar bytes of a training shard, so every writer of shards produces identical files.

Two stages write shard tars: ``umi shard`` and the tokenizer, which rewrites each shard adding
``{key}.action_token.npy``. Both go through :class:`ShardTarWriter`, and the rules are also spelled
out in ``schemas/shard_format_v1.md`` ("Tar bytes") for any other writer:

- POSIX tar as Python's ``tarfile`` writes it with ``format=tarfile.PAX_FORMAT`` (ASCII names under
  100 bytes need no PAX header, so this is plain ustar), default 20 x 512-byte records at the end;
- every member a regular file, ``mtime = 0``, ``uid = gid = 0``, ``uname = gname = ""``,
  ``mode = 0o644``;
- members of a sample are consecutive, in :data:`MEMBER_ORDER` (extensions not listed come after,
  sorted); samples in the writer's order.

:func:`iter_samples` reads a shard back raw (``{"__key__": key, ext: bytes}`` per sample, as
``webdataset`` yields them undecoded) without webdataset, for rewriting.
"""

from __future__ import annotations

import io
import tarfile
from collections.abc import Iterable, Iterator, Mapping
from os import PathLike
from typing import Any, BinaryIO, Protocol

__all__ = [
    "TAR_FORMAT",
    "MEMBER_MTIME",
    "MEMBER_MODE",
    "MEMBER_ORDER",
    "member_info",
    "ordered_exts",
    "ShardTarWriter",
    "sample_tar_size",
    "iter_samples",
]

TAR_FORMAT = tarfile.PAX_FORMAT
MEMBER_MTIME = 0
MEMBER_MODE = 0o644
MEMBER_ORDER = ("image.jpg", "action.npy", "meta.json", "action_token.npy")  # tokens added last


def member_info(name: str, size: int) -> tarfile.TarInfo:
    """The header of one member: fixed time, owner and mode, so bytes depend on content only."""
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = MEMBER_MTIME
    info.mode = MEMBER_MODE
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info


def ordered_exts(exts: Iterable[str]) -> list[str]:
    """Extensions of one sample in member order: :data:`MEMBER_ORDER`, then the rest sorted."""
    exts = list(exts)
    known = [e for e in MEMBER_ORDER if e in exts]
    return known + sorted(e for e in exts if e not in MEMBER_ORDER)


class WritableFile(Protocol):
    """All a :class:`ShardTarWriter` uses of its file (tarfile's mode "w"): write and tell."""

    def write(self, data: bytes, /) -> int: ...

    def tell(self) -> int: ...


class ShardTarWriter:
    """Write samples (``{"__key__": key, ext: bytes}``) into an open binary file.

    ``bytes_written`` counts the tar bytes so far (headers and padding included, end records not),
    which is what a writer needs to cap a shard's size.
    """

    def __init__(self, fileobj: BinaryIO | WritableFile):
        # typeshed's tarfile wants read, seek and close too, which mode "w" never calls.
        tar = tarfile.open(fileobj=fileobj, mode="w", format=TAR_FORMAT)  # type: ignore[call-overload]
        self._tar: tarfile.TarFile = tar
        self.samples = 0

    @property
    def bytes_written(self) -> int:
        return self._tar.offset

    def write(self, sample: Mapping[str, object]) -> None:
        key = sample["__key__"]
        for ext in ordered_exts(k for k in sample if not k.startswith("__")):
            data = bytes(_member(sample, ext))
            self._tar.addfile(member_info(f"{key}.{ext}", len(data)), io.BytesIO(data))
        self.samples += 1

    def close(self) -> None:
        self._tar.close()


def _member(sample: Mapping[str, object], ext: str) -> bytes | bytearray | memoryview:
    """One member's data; anything but bytes is a programming error, named here."""
    value = sample[ext]
    if not isinstance(value, bytes | bytearray | memoryview):
        raise TypeError(
            f"sample {sample.get('__key__')!r}: .{ext} is {type(value).__name__}, not bytes"
        )
    return value


def sample_tar_size(sample: Mapping[str, object]) -> int:
    """Bytes one sample adds to a shard: a 512-byte header per member plus data padded to 512."""
    sizes = (len(_member(sample, k)) for k in sample if not k.startswith("__"))
    return sum(512 + -(-n // 512) * 512 for n in sizes)


def iter_samples(path: str | PathLike[str]) -> Iterator[dict[str, Any]]:
    """Samples of a shard, raw, in file order: ``{"__key__": key, ext: bytes, ...}``.

    (``Any``: the key is a str, every other value bytes, which a dict type cannot say.)

    Splits a member name at its first dot, as webdataset does.
    """
    current: dict[str, Any] | None = None
    with tarfile.open(path, mode="r:") as tar:
        for info in tar:
            if not info.isfile():
                continue
            key, _, ext = info.name.partition(".")
            if current is not None and current["__key__"] != key:
                yield current
                current = None
            if current is None:
                current = {"__key__": key}
            f = tar.extractfile(info)
            current[ext] = f.read() if f is not None else b""
    if current is not None:
        yield current
