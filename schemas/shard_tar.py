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
``webdataset`` yields them undecoded) without webdataset, for rewriting; :func:`read_index` lists
where each member's bytes are (what the loader maps); :func:`iter_stream_samples` reads a stream.

Reading is strict: Python's ``tarfile`` (and so webdataset) ends an archive quietly at the first
damaged header after the first, or at a file cut at a header, which turns a damaged shard into a
shorter one. Every reader here checks that each member's data lies inside the file and that what
follows the last member is the end-of-archive marker (at least two zero blocks, nothing else), and
raises :class:`ShardTarError` naming the shard, the member and the byte offset otherwise.
"""

from __future__ import annotations

import os
import tarfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from os import PathLike
from typing import IO, Any, BinaryIO, Literal, Protocol

from schemas.errors import UserError

__all__ = [
    "TAR_FORMAT",
    "MEMBER_MTIME",
    "MEMBER_MODE",
    "MEMBER_ORDER",
    "member_info",
    "ordered_exts",
    "ShardTarWriter",
    "sample_tar_size",
    "ShardTarError",
    "SampleIndex",
    "read_index",
    "iter_samples",
    "iter_stream_samples",
]

TAR_FORMAT: Literal[2] = tarfile.PAX_FORMAT
BLOCK = tarfile.BLOCKSIZE  # 512
END_BLOCKS = 2  # the end-of-archive marker: two zero blocks
_ENCODING = tarfile.ENCODING  # what tarfile.open uses by default
_ZEROS = bytes(BLOCK)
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

    The bytes are ``tarfile``'s in ``TAR_FORMAT``: each header is ``tarfile.TarInfo.tobuf``'s, the
    data follows padded to a block, and :meth:`close` ends the archive as ``TarFile.close`` does
    (two zero blocks, then zeros to a whole record). A sample goes out in one ``write``: at a few
    hundred samples a second, ``TarFile.addfile``'s three writes per member and its copy through
    a file object were a fifth of a shard writer's own time.
    """

    def __init__(self, fileobj: BinaryIO | WritableFile):
        self._file = fileobj
        self._offset = 0
        self.samples = 0

    @property
    def bytes_written(self) -> int:
        return self._offset

    def write(self, sample: Mapping[str, object]) -> None:
        key = sample["__key__"]
        parts: list[bytes | bytearray | memoryview] = []
        for ext in ordered_exts(k for k in sample if not k.startswith("__")):
            data = _member(sample, ext)
            size = len(data)
            info = member_info(f"{key}.{ext}", size)
            parts += (info.tobuf(TAR_FORMAT, _ENCODING, "surrogateescape"), data)
            if size % BLOCK:
                parts.append(_ZEROS[: BLOCK - size % BLOCK])
        blob = b"".join(parts)
        self._file.write(blob)
        self._offset += len(blob)
        self.samples += 1

    def close(self) -> None:
        end = self._offset + END_BLOCKS * BLOCK
        self._file.write(bytes(END_BLOCKS * BLOCK + -end % tarfile.RECORDSIZE))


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


class ShardTarError(UserError, ValueError):
    """A shard that is not a whole tar: cut short, a damaged header, not a tar at all. The message
    names the shard, and the member and byte offset where reading stopped."""


@dataclass(frozen=True)
class SampleIndex:
    """Where one sample's members are in its shard: ``ext -> (data offset, size)``, file order."""

    key: str
    members: dict[str, tuple[int, int]]


def _padded(n: int) -> int:
    return -(-n // BLOCK) * BLOCK


def _split_name(name: str) -> tuple[str, str]:
    """(key, extension) of a member, as webdataset splits it: at the first dot of the base name
    (a folder in the name stays in the key)."""
    folder, slash, base = name.rpartition("/")
    key, _, ext = base.partition(".")
    return folder + slash + key, ext


def _after(last: str | None) -> str:
    return f"after member {last}" if last else "at the first member"


def _check_tail(shard: str, tail: bytes | None, offset: int, size: int, last: str | None) -> None:
    """``tail``: the bytes from ``offset`` (the end of the last member) to the end of the file."""
    if tail is None or size - offset < END_BLOCKS * BLOCK:
        raise ShardTarError(
            f"{shard}: the tar ends early at byte {size} {_after(last)} (no end-of-archive "
            "marker): the file was cut short; write the shard again (umi shard)"
        )
    zeros = len(tail) - len(tail.lstrip(b"\0"))
    if zeros < len(tail):
        raise ShardTarError(
            f"{shard}: damaged tar header at byte {offset + zeros - zeros % BLOCK} {_after(last)}: "
            "the members after it cannot be read; write the shard again (umi shard)"
        )


def _tar_problem(exc: tarfile.TarError) -> str:
    if "unexpected end" in str(exc):
        return "the tar was cut short (a member's data ends early)"
    return f"not a readable tar ({exc})"


def read_index(path: str | PathLike[str]) -> list[SampleIndex]:
    """Every sample of a local shard with its members' data offsets, checked whole (module
    docstring); raises :class:`ShardTarError` naming the shard and member."""
    shard = os.fspath(path)
    size = os.path.getsize(shard)
    samples: list[SampleIndex] = []
    end, last = 0, None
    try:
        with tarfile.open(shard, mode="r:") as tar:
            for info in tar:
                if info.offset_data + info.size > size:
                    raise ShardTarError(
                        f"{shard}: member {info.name} (at byte {info.offset}) needs "
                        f"{info.size} bytes of data, but the file ends at byte {size}: the tar "
                        "was cut short; write the shard again (umi shard)"
                    )
                end, last = info.offset_data + _padded(info.size), info.name
                if not info.isfile():
                    continue
                key, ext = _split_name(info.name)
                if not samples or samples[-1].key != key:
                    samples.append(SampleIndex(key, {}))
                samples[-1].members[ext] = (info.offset_data, info.size)
    except tarfile.TarError as exc:
        if size == 0:
            raise ShardTarError(f"{shard}: empty (0 bytes), not a tar") from None
        raise ShardTarError(f"{shard}: {_tar_problem(exc)} {_after(last)}") from None
    with open(shard, "rb") as f:
        f.seek(end)
        _check_tail(shard, f.read(), end, size, last)
    return samples


def iter_samples(
    path: str | PathLike[str], exts: Iterable[str] | None = None
) -> Iterator[dict[str, Any]]:
    """Samples of a shard, raw, in file order: ``{"__key__": key, ext: bytes, ...}``; only the
    members in ``exts`` when given (the others are not read).

    (``Any``: the key is a str, every other value bytes, which a dict type cannot say.)

    The whole shard is checked (:func:`read_index`) before the first sample is yielded, so a
    rewrite never starts on a shard that cannot be read whole.
    """
    wanted = None if exts is None else set(exts)
    index = read_index(path)
    with open(path, "rb") as f:
        for s in index:
            sample: dict[str, Any] = {"__key__": s.key}
            for ext, (offset, size) in s.members.items():
                if wanted is None or ext in wanted:
                    f.seek(offset)
                    sample[ext] = f.read(size)
            yield sample


class _Tail:
    """A stream that keeps the last bytes read, so the end of an archive can be checked after
    ``tarfile`` (which reads ahead in 10 kB records) stops."""

    KEEP = 1 << 16

    def __init__(self, stream: IO[bytes]):
        self.stream, self.read_bytes, self.kept = stream, 0, b""

    def read(self, n: int = -1) -> bytes:
        data = self.stream.read(n)
        self.read_bytes += len(data)
        self.kept = (self.kept + data)[-self.KEEP :]
        return data

    def rest(self, offset: int) -> bytes | None:
        """Bytes from ``offset`` to the end of the stream (None if they are no longer kept)."""
        ahead = self.read_bytes - offset
        if ahead > len(self.kept):
            return None
        rest = [self.kept[len(self.kept) - ahead :] if ahead > 0 else b""]
        while chunk := self.read(1 << 20):
            if chunk.strip(b"\0"):  # damage: no need to read what follows
                rest.append(chunk)
                break
            rest.append(chunk)
        return b"".join(rest)


def iter_stream_samples(stream: IO[bytes], url: str) -> Iterator[dict[str, Any]]:
    """Samples of a shard read as a stream (no seeking), raw, checked as :func:`read_index`
    checks a file: the last sample is yielded only once the end of the archive is seen whole."""
    tail = _Tail(stream)
    sample: dict[str, Any] | None = None
    end, last = 0, None
    try:
        with tarfile.open(fileobj=tail, mode="r|") as tar:  # type: ignore[call-overload]
            for info in tar:
                if info.isfile():
                    key, ext = _split_name(info.name)
                    member = tar.extractfile(info)
                    data = member.read() if member is not None else b""
                    if len(data) != info.size:
                        raise ShardTarError(
                            f"{url}: member {info.name} (at byte {info.offset}) is cut short: "
                            f"{len(data)} of {info.size} bytes"
                        )
                    if sample is None or sample["__key__"] != key:
                        if sample is not None:
                            yield sample
                        sample = {"__key__": key}
                    sample[ext] = data
                end, last = info.offset_data + _padded(info.size), info.name
    except tarfile.TarError as exc:
        raise ShardTarError(f"{url}: {_tar_problem(exc)} {_after(last)}") from None
    _check_tail(url, tail.rest(end), end, max(tail.read_bytes, end), last)
    if sample is not None:
        yield sample
