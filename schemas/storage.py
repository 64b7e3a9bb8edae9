"""Where a command's inputs and outputs live: a local path, ``file://`` or any fsspec URL (``s3://``).

The stages do their work on local files (MP4 decoding, MCAP and tar writers need a real file), so
a remote location is used through a local copy:

- an input (:func:`fetch`) is downloaded into a scratch folder first;
- an output folder (:func:`push`) is written locally, then each file that differs from what the
  store holds is uploaded in one request (``put_file``: one PUT, or one multipart upload for a
  large file, which S3 makes visible only when it completes). An object appears whole or not at
  all; the caller names the files to upload last, its commit markers (a manifest, a per-session
  part), so a reader that trusts a marker finds everything it lists.

Local paths never come here: they keep being written in place by :mod:`schemas.atomic`.

Credentials and endpoint: the standard AWS variables (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL``, ``AWS_DEFAULT_REGION``), which botocore reads
itself; ``AWS_ENDPOINT_URL`` is also passed to s3fs as ``endpoint_url`` because botocore honours
it only from 1.31. ``--storage-options JSON`` (:func:`parse_storage_options`) adds or overrides
fsspec keyword arguments (``{"endpoint_url": ..., "key": ..., "secret": ...}``).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any
from urllib.parse import urlparse
from urllib.request import url2pathname

from schemas.errors import MissingExtra, UserError

__all__ = [
    "StorageError",
    "Location",
    "Pushed",
    "is_remote",
    "local_path",
    "parse_storage_options",
    "location",
    "scratch_dir",
    "fetch",
    "local_folder",
    "local_inputs",
    "push",
    "push_back",
]

StorageOptions = dict[str, Any]


class StorageError(UserError, OSError):
    """A location that cannot be reached, read or written; the message names its URL."""


def local_path(url: str | PathLike[str]) -> Path | None:
    """The local file a path or ``file:`` URL names; None for any other URL."""
    text = str(url)
    scheme = urlparse(text).scheme
    if scheme == "" or (len(scheme) == 1 and text[1:2] == ":"):  # a path (a drive letter too)
        return Path(text)
    if scheme == "file":
        return Path(url2pathname(urlparse(text).path))
    return None


def is_remote(url: str | PathLike[str]) -> bool:
    return local_path(url) is None


def parse_storage_options(text: str | None) -> StorageOptions:
    """``--storage-options``: a JSON object of fsspec keyword arguments (``{}`` when not given)."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise StorageError(f"--storage-options: not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise StorageError('--storage-options: expected a JSON object, e.g. {"anon": true}')
    return value


def _options(protocol: str, given: Mapping[str, Any]) -> StorageOptions:
    options = dict(given)
    endpoint = os.environ.get("AWS_ENDPOINT_URL")
    if protocol in ("s3", "s3a") and endpoint and "endpoint_url" not in options:
        options["endpoint_url"] = endpoint
    return options


@dataclass(frozen=True)
class Remote:
    """What a listing says of one stored object."""

    size: int
    etag: str = ""  # S3: the content's MD5 in hex for a single PUT ("...-N" for multipart)


@dataclass(frozen=True)
class Location:
    """A folder or file in a store: its URL as given (no trailing ``/``), the fsspec file system
    and the path inside it."""

    url: str
    fs: Any = field(repr=False, compare=False)
    path: str

    def child(self, rel: str) -> Location:
        rel = rel.strip("/")
        return Location(f"{self.url}/{rel}", self.fs, f"{self.path}/{rel}")

    def exists(self) -> bool:
        try:
            return bool(self.fs.exists(self.path))
        except Exception as exc:  # noqa: BLE001 - every fsspec backend raises its own
            raise StorageError(f"{self.url}: cannot reach: {exc}") from exc

    def read_bytes(self) -> bytes:
        try:
            return bytes(self.fs.cat_file(self.path))
        except FileNotFoundError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise StorageError(f"{self.url}: cannot read: {exc}") from exc

    def listing(self) -> dict[str, Remote]:
        """Every object under this folder, by path relative to it (``{}`` when there is none)."""
        self.fs.invalidate_cache(self.path)
        try:
            found = self.fs.find(self.path, detail=True)
        except FileNotFoundError:
            return {}
        except Exception as exc:  # noqa: BLE001
            raise StorageError(f"{self.url}: cannot list: {exc}") from exc
        out: dict[str, Remote] = {}
        prefix = self.path.rstrip("/") + "/"
        for name, info in found.items():
            if info.get("type") == "directory" or not name.startswith(prefix):
                continue
            etag = str(info.get("ETag") or info.get("etag") or "").strip('"')
            out[name[len(prefix) :]] = Remote(size=int(info.get("size") or 0), etag=etag)
        return out

    def put_file(self, local: str | PathLike[str], rel: str) -> None:
        """Upload one local file to ``rel`` under this folder in one request."""
        target = self.child(rel)
        try:
            self.fs.put_file(os.fspath(local), target.path)
        except Exception as exc:  # noqa: BLE001
            raise StorageError(f"{target.url}: cannot write: {exc}") from exc

    def put_bytes(self, rel: str, data: bytes) -> None:
        target = self.child(rel)
        try:
            self.fs.pipe_file(target.path, data)
        except Exception as exc:  # noqa: BLE001
            raise StorageError(f"{target.url}: cannot write: {exc}") from exc

    def remove(self, rels: Iterable[str]) -> None:
        paths = [self.child(r).path for r in rels]
        if not paths:
            return
        try:
            self.fs.rm(paths)
        except FileNotFoundError:
            pass
        except Exception as exc:  # noqa: BLE001
            raise StorageError(f"{self.url}: cannot delete: {exc}") from exc


def location(url: str | PathLike[str], options: Mapping[str, Any] | None = None) -> Location:
    """The :class:`Location` of a remote ``url`` (a local one is refused: write it in place)."""
    text = str(url).rstrip("/")
    if not is_remote(text):
        raise ValueError(f"{text}: a local path is written in place, not through a Location")
    protocol = urlparse(text).scheme
    try:
        import fsspec
    except ImportError:
        raise MissingExtra(f"{protocol}:// locations ({text})", "remote", "fsspec") from None
    try:
        fs, path = fsspec.core.url_to_fs(text, **_options(protocol, options or {}))
    except ImportError as exc:
        raise MissingExtra(f"{protocol}:// locations ({text})", "remote", str(exc.name)) from None
    except ValueError as exc:
        raise StorageError(f"{text}: no storage for the scheme '{protocol}:': {exc}") from None
    return Location(text, fs, str(path).rstrip("/"))


def scratch_dir(url: str, purpose: str) -> Path:
    """A local folder kept for ``url`` across runs (``$UMI_SCRATCH``, else the system temp folder),
    so that an interrupted run resumes from its local work on the same machine. Its path mirrors
    the URL (``PURPOSE/s3/BUCKET/KEY...``), so relative paths between two copies (a labels
    sidecar naming its episode) are the relative paths between the remote objects."""
    root = Path(os.environ.get("UMI_SCRATCH") or Path(tempfile.gettempdir()) / "umi-scratch")
    parsed = urlparse(url.rstrip("/"))
    parts = [parsed.scheme, parsed.netloc, *parsed.path.split("/")]
    folder = root.joinpath(purpose, *(p for p in parts if p not in ("", ".", "..")))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def fetch(src: Location, dest: Path, patterns: Iterable[str] = ("*",)) -> list[Path]:
    """Download the objects under ``src`` whose relative path matches one of ``patterns`` into
    ``dest`` (kept when it already holds the same size), or ``src`` itself when it is a file.
    Returns the local files."""
    if not _is_dir(src):
        local = dest / src.path.rsplit("/", 1)[-1]
        _download(src, local)
        return [local]
    return fetch_dir(src, dest, patterns)


def fetch_dir(src: Location, dest: Path, patterns: Iterable[str] = ("*",)) -> list[Path]:
    """:func:`fetch` of a folder into ``dest``, its mirror: a file already there with the stored
    bytes (size and MD5 ETag) is kept, and one matching ``patterns`` that the store no longer
    holds is removed, so the copy is the folder as stored now (empty when nothing is)."""
    wanted = tuple(patterns)
    deep = any("/" in p for p in wanted)  # top level only, unless a pattern names a subfolder

    def matches(rel: str) -> bool:
        return (deep or "/" not in rel) and any(fnmatch.fnmatch(rel, p) for p in wanted)

    held = {rel: r for rel, r in src.listing().items() if matches(rel)}
    got = []
    for rel, remote in sorted(held.items()):
        local = dest / rel
        if not (local.is_file() and _same(local, remote)):
            _download(src.child(rel), local)
        got.append(local)
    if dest.is_dir():
        for p in dest.rglob("*") if deep else dest.iterdir():
            rel = str(p.relative_to(dest)).replace(os.sep, "/")
            if p.is_file() and matches(rel) and rel not in held:
                p.unlink()
    return got


def _is_dir(loc: Location) -> bool:
    try:
        return bool(loc.fs.isdir(loc.path))
    except Exception as exc:  # noqa: BLE001
        raise StorageError(f"{loc.url}: cannot reach: {exc}") from exc


def _download(src: Location, local: Path) -> None:
    from schemas.atomic import atomic_path

    local.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(local) as tmp:
            src.fs.get_file(src.path, os.fspath(tmp))
    except FileNotFoundError:
        raise StorageError(f"{src.url}: no such object") from None
    except Exception as exc:  # noqa: BLE001
        raise StorageError(f"{src.url}: cannot read: {exc}") from exc


# What a command that reads episodes needs beside each one: its labels sidecar and the catalogs.
EPISODE_FILES = ("*.mcap", "*.labels.json", "*.parquet")


def local_folder(
    url: str, options: Mapping[str, Any] | None, patterns: Iterable[str] = ("*",)
) -> Path:
    """A remote folder's local copy (its top-level files matching ``patterns``) in the scratch
    folder kept for its URL; an empty one when nothing is stored there yet (an output folder)."""
    loc = location(url, options)
    dest = scratch_dir(loc.url, "inputs")
    fetch_dir(loc, dest, patterns)
    return dest


def local_inputs(
    sources: Iterable[str | PathLike[str]],
    options: Mapping[str, Any] | None = None,
    patterns: Iterable[str] = EPISODE_FILES,
) -> list[Path]:
    """Each source as a local path: a local one as it is; a remote folder downloaded (its files
    matching ``patterns``, top level only) into a scratch folder kept for its URL; a remote file
    with the files beside it that match ``patterns`` (its sidecar, the catalogs)."""
    out: list[Path] = []
    wanted = tuple(patterns)
    for src in sources:
        path = local_path(src)
        if path is not None:
            out.append(path)
            continue
        loc = location(src, options)
        if _is_dir(loc):
            out.append(local_folder(loc.url, options, wanted))
            continue
        parent_url, name = loc.url.rsplit("/", 1)
        parent = location(parent_url, options)
        stem = name.rsplit(".", 1)[0]
        dest = scratch_dir(parent.url, "inputs")
        # Its sidecar, and the catalogs its rows and QC flags come from.
        fetch_dir(
            parent, dest, [name, f"{stem}.labels.json", *(p for p in wanted if p == "*.parquet")]
        )
        out.append(dest / name)
    return out


@dataclass(frozen=True)
class Pushed:
    """What :func:`push` did: files uploaded, files the store already held, objects removed."""

    uploaded: tuple[str, ...] = ()
    unchanged: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()


def _md5(path: Path) -> str:
    h = hashlib.md5(usedforsecurity=False)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _same(local: Path, remote: Remote | None) -> bool:
    """Whether the store holds ``local``'s bytes: same size and MD5 (a single PUT's ETag). An
    object without an MD5 ETag (multipart, or a store that gives none) is never taken as the
    same: it is transferred again."""
    if remote is None or remote.size != local.stat().st_size:
        return False
    return bool(remote.etag) and "-" not in remote.etag and remote.etag == _md5(local)


def push(
    local_dir: Path,
    dest: Location,
    *,
    only: Iterable[str] = ("*",),
    skip: Iterable[str] = (),
    last: Iterable[str] = (),
    prune: Iterable[str] = (),
) -> Pushed:
    """Upload the files of ``local_dir`` (relative paths matching ``only`` and not ``skip``) that
    ``dest`` does not already hold byte for byte; those matching ``last`` (commit markers) after
    all others. Then objects matching ``prune`` that ``local_dir`` does not have are removed."""
    only, skip, last, prune = tuple(only), tuple(skip), tuple(last), tuple(prune)
    held = dest.listing()
    files = sorted(
        str(p.relative_to(local_dir)).replace(os.sep, "/")
        for p in local_dir.rglob("*")
        if p.is_file()
    )
    files = [
        f
        for f in files
        if any(fnmatch.fnmatch(f, o) for o in only) and not any(fnmatch.fnmatch(f, s) for s in skip)
    ]
    markers = [f for f in files if any(fnmatch.fnmatch(f, m) for m in last)]
    uploaded, unchanged = [], []
    for rel in [f for f in files if f not in markers] + markers:
        if _same(local_dir / rel, held.get(rel)):
            unchanged.append(rel)
        else:
            dest.put_file(local_dir / rel, rel)
            uploaded.append(rel)
    have = set(files)
    stale = [r for r in held if r not in have and any(fnmatch.fnmatch(r, p) for p in prune)]
    dest.remove(stale)
    return Pushed(tuple(uploaded), tuple(unchanged), tuple(sorted(stale)))


def push_back(
    sources: Sequence[str | PathLike[str]],
    local: Sequence[Path],
    options: Mapping[str, Any] | None,
    patterns: Iterable[str],
) -> list[Pushed]:
    """After a command ran on ``local`` (:func:`local_inputs` of ``sources``), upload what it
    wrote beside its inputs back beside the remote ones: the files matching ``patterns`` of each
    remote folder, or beside each remote file (``{stem}`` in a pattern: that file's stem; ``*``
    for a folder)."""
    done = []
    for src, path in zip(sources, local, strict=True):
        if not is_remote(src):
            continue
        if path.is_dir():
            only = [p.replace("{stem}", "*") for p in patterns]
            done.append(push(path, location(src, options), only=only))
        else:
            only = [p.replace("{stem}", path.stem) for p in patterns]
            parent = location(str(src).rstrip("/").rsplit("/", 1)[0], options)
            done.append(push(path.parent, parent, only=only))
    return done
