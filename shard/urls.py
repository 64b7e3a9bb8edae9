"""Where a shard set's shards are and how one is opened: local paths (memory-mapped by the loader)
or any URL webdataset 1.x opens (``webdataset.gopen``: ``pipe:CMD``, ``http(s)://`` with ``curl``,
``gs://``, ``hf://``, ``ais://`` ...); any other scheme (``s3://``, ``gcs://``, ``memory://``) through
fsspec, whose ``s3://`` needs ``s3fs`` (the extra ``umi-pipeline[remote]``). A set's
``instructions.json`` is read beside its first shard, or its parent folder (as for ``val/``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import IO
from urllib.parse import urlparse
from urllib.request import url2pathname

import webdataset as wds
from webdataset.gopen import gopen, gopen_schemes

from schemas import shard_format as S
from schemas.errors import MissingExtra, UserError

__all__ = [
    "ShardReadError",
    "ShardNotFound",
    "local_path",
    "check_url",
    "open_remote",
    "shard_urls",
    "load_instructions",
]


class ShardReadError(UserError, OSError):
    """A shard (or a set's instructions) that cannot be opened or read; the message names its URL."""


class ShardNotFound(ShardReadError, FileNotFoundError):
    """A local shard file that does not exist."""


def local_path(url: str | PathLike) -> str | None:
    """The file a local shard URL names (a path, or ``file:``), or None for any other URL."""
    url = str(url)
    scheme = urlparse(url).scheme
    if scheme == "" or (len(scheme) == 1 and url[1:2] == ":"):  # a path (a drive letter too)
        return url
    if scheme == "file":
        return url2pathname(urlparse(url).path)
    return None


def _fsspec_class(url: str) -> type:
    """fsspec's filesystem for a URL of a scheme webdataset does not open itself."""
    scheme = urlparse(url).scheme
    try:
        import fsspec
    except ImportError:
        raise MissingExtra(f"reading {scheme}:// shards ({url})", "remote", "fsspec") from None
    try:
        return fsspec.get_filesystem_class(scheme)
    except ImportError:
        from fsspec.registry import known_implementations

        missing = known_implementations.get(scheme, {}).get("class", scheme).split(".")[0]
        raise MissingExtra(f"reading {scheme}:// shards ({url})", "remote", missing) from None
    except ValueError:
        known = sorted(k for k in gopen_schemes if not k.startswith("__"))
        raise ShardReadError(
            f"{url}: no reader for the scheme '{scheme}:' (a local path or file:, what webdataset "
            f"opens: {', '.join(k + ':' for k in known)}, or an fsspec protocol)"
        ) from None


def check_url(url: str) -> None:
    """Raise a :class:`UserError` naming ``url`` unless some reader opens its scheme."""
    if local_path(url) is None and urlparse(url).scheme not in gopen_schemes:
        _fsspec_class(url)


def open_remote(url: str) -> IO[bytes]:
    """A stream of a non-local URL: webdataset's ``gopen`` for the schemes it knows, else fsspec."""
    scheme = urlparse(url).scheme
    try:
        if scheme in gopen_schemes:
            if scheme in ("http", "https", "sftp", "ftps", "scp") and shutil.which("curl") is None:
                raise ShardReadError(
                    f"{url}: webdataset reads {scheme}: URLs with curl, not on PATH"
                )
            return gopen(url, "rb")
        _fsspec_class(url)
        import fsspec

        return fsspec.open(url, "rb").open()
    except UserError:
        raise
    except Exception as exn:
        raise ShardReadError(f"{url}: cannot open: {exn}") from exn


def read_remote(url: str) -> bytes:
    stream = open_remote(url)
    try:
        data = stream.read()
        stream.close()
    except Exception as exn:
        raise ShardReadError(f"{url}: cannot read: {exn}") from exn
    return data


def shard_urls(source: str | PathLike | Sequence[str | PathLike]) -> list[str]:
    """Shard URLs of a set: a folder (its ``shard-*.tar``, sorted), a shard file, a URL or a list.

    A URL string (or a path that does not exist, with braces) is expanded as webdataset expands
    one: ``::`` separates URLs, braces expand (``http://host/shard-{000000..000009}.tar``).
    """
    if not isinstance(source, str | PathLike):
        return [str(u) for u in source]
    if local_path(source) is None or ("{" in str(source) and not Path(source).exists()):
        return list(wds.shardlists.expand_urls(str(source)))
    p = Path(local_path(source) or source)
    if p.is_dir():
        urls = sorted(str(u) for u in p.glob(S.SHARD_GLOB))
        if not urls:
            raise FileNotFoundError(f"{p}: no {S.SHARD_GLOB} files")
        return urls
    return [str(p)]


def load_instructions(folder: str | PathLike) -> tuple[dict[str, str], dict[str, list[str]]]:
    """(``instructions.json``, ``instructions_augmented.json``) of a shard folder ({} if absent).

    A validation folder (``SHARDS/val``) shares its parent's files. ``folder`` may be a URL (not
    ``pipe:``): its files are read with the shards' reader.
    """
    if local_path(folder) is None:
        return remote_instructions(str(folder))
    p = Path(local_path(folder) or folder)
    for base in (p, p.parent):
        if (base / S.INSTRUCTIONS_FILE).is_file():
            plain = json.loads((base / S.INSTRUCTIONS_FILE).read_text(encoding="utf-8"))
            aug_path = base / S.INSTRUCTIONS_AUGMENTED_FILE
            aug = json.loads(aug_path.read_text(encoding="utf-8")) if aug_path.is_file() else {}
            return plain, aug
    return {}, {}


def remote_instructions(folder: str) -> tuple[dict[str, str], dict[str, list[str]]]:
    if folder.startswith("pipe:"):
        raise ShardReadError(f"{folder}: a pipe: URL is no folder to read instructions.json from")
    base = folder.rstrip("/")
    for url in (base, base.rsplit("/", 1)[0]):
        try:
            plain = json.loads(read_remote(f"{url}/{S.INSTRUCTIONS_FILE}"))
        except ShardReadError:
            continue
        try:
            aug = json.loads(read_remote(f"{url}/{S.INSTRUCTIONS_AUGMENTED_FILE}"))
        except ShardReadError:
            aug = {}
        return plain, aug
    return {}, {}
