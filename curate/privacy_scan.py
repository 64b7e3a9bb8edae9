"""Prove that outputs leak nothing personal (``schemas/privacy_v1.md``).

``scan_outputs(paths, raw_ids, host_names=None)`` walks files and folders: episode MCAP (every
metadata record and attachment, plus JPEG frames on ``/…/image`` topics), Parquet (every string
value), tar shards (every member; JPEG members checked for EXIF/XMP), JSON and other text files. A
raw collector id, the host name or a ``/home/<user>`` path anywhere is a problem, as is a JPEG with
an APP1 Exif or XMP segment (GPS coordinates live there). Matching is on bytes, case-insensitive
for host names, so a raw id inside an attached session.json or a tar's JSON is found too.
"""

from __future__ import annotations

import re
import socket
import tarfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import pyarrow.parquet as pq
from mcap.reader import make_reader

from schemas.problems import Problem

HOME_RE = re.compile(rb"/(?:home|Users)/[A-Za-z0-9_.-]+")


def jpeg_metadata_segments(data: bytes) -> list[str]:
    """Names of APP segments that carry personal metadata (``Exif``, ``XMP``) in a JPEG."""
    found: list[str] = []
    i = 2
    if data[:2] != b"\xff\xd8":
        return found
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no more headers
            break
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        body = data[i + 4 : i + 2 + length]
        if marker == 0xE1 and body.startswith(b"Exif\x00"):
            found.append("Exif")
        elif marker == 0xE1 and body.startswith(b"http://ns.adobe.com/xap/"):
            found.append("XMP")
        i += 2 + length
    return found


class _Scanner:
    def __init__(self, raw_ids: Iterable[str], host_names: Iterable[str] | None):
        self.needles = [(r, r.encode()) for r in raw_ids if r]
        hosts = list(host_names) if host_names is not None else [socket.gethostname()]
        self.hosts = [(h, h.lower().encode()) for h in hosts if h and len(h) >= 3]
        self.problems: list[Problem] = []

    def bytes_(self, file: str, where: str, data: bytes, jpeg: bool = False) -> None:
        for raw, b in self.needles:
            if b in data:
                self.problems.append(Problem(file, where, "", f"raw collector id {raw!r}"))
        low = data.lower()
        for host, b in self.hosts:
            if re.search(rb"(?<![a-z0-9-])" + re.escape(b) + rb"(?![a-z0-9-])", low):
                self.problems.append(Problem(file, where, "", f"host name {host!r}"))
        m = HOME_RE.search(data)
        if m:
            self.problems.append(
                Problem(file, where, "", f"user path {m.group().decode(errors='replace')!r}")
            )
        if jpeg or data[:3] == b"\xff\xd8\xff":
            for seg in jpeg_metadata_segments(data):
                self.problems.append(Problem(file, where, "", f"JPEG carries an {seg} block"))

    def mcap(self, path: Path) -> None:
        with path.open("rb") as f:
            reader = make_reader(f)
            for rec in reader.iter_metadata():
                text = "\n".join(f"{k}={v}" for k, v in rec.metadata.items()).encode()
                self.bytes_(str(path), f"metadata {rec.name}", text)
            for att in reader.iter_attachments():
                self.bytes_(str(path), f"attachment {att.name}", att.data)
            for _, channel, message in reader.iter_messages():
                # Message payloads: protobuf with strings as plain bytes, images as JPEG.
                self.bytes_(str(path), f"{channel.topic} @ {message.log_time}", message.data)

    def parquet(self, path: Path) -> None:
        table = pq.read_table(path)
        meta = table.schema.metadata or {}
        self.bytes_(str(path), "schema metadata", b"\n".join(k + b"=" + v for k, v in meta.items()))
        for i, row in enumerate(table.to_pylist()):
            for col, v in row.items():
                for s in _strings(v):
                    before = len(self.problems)
                    self.bytes_(str(path), f"row {i}", s.encode())
                    self.problems[before:] = [
                        Problem(p.file, p.where, col, p.message) for p in self.problems[before:]
                    ]

    def tar(self, path: Path) -> None:
        with tarfile.open(path) as tf:
            for m in tf.getmembers():
                self.bytes_(
                    str(path), f"member {m.name} (header)", f"{m.uname} {m.gname} {m.name}".encode()
                )
                if m.isfile():
                    member = tf.extractfile(m)
                    assert member is not None  # a regular file (isfile above) has data
                    data = member.read()
                    self.bytes_(
                        str(path), f"member {m.name}", data, jpeg=m.name.endswith((".jpg", ".jpeg"))
                    )


def _strings(v) -> Iterator[str]:
    if isinstance(v, str):
        yield v
    elif isinstance(v, list | tuple):
        for x in v:
            yield from _strings(x)
    elif isinstance(v, dict):
        for x in v.values():
            yield from _strings(x)


def _files(paths: Iterable[str | Path]) -> Iterator[Path]:
    for p in map(Path, paths):
        if p.is_dir():
            yield from sorted(f for f in p.rglob("*") if f.is_file())
        else:
            yield p


def scan_outputs(
    paths: Iterable[str | Path], raw_ids: Iterable[str], host_names: Iterable[str] | None = None
) -> list[Problem]:
    """Every privacy problem in the files under ``paths``; empty when clean.

    ``host_names``: names that must not appear (default: this machine's ``socket.gethostname()``)."""
    sc = _Scanner(list(raw_ids), host_names)
    for f in _files(paths):
        try:
            if f.suffix == ".mcap":
                sc.mcap(f)
            elif f.suffix == ".parquet":
                sc.parquet(f)
            elif f.suffix == ".tar":
                sc.tar(f)
            else:
                sc.bytes_(str(f), "", f.read_bytes(), jpeg=f.suffix in (".jpg", ".jpeg"))
        except Exception as exc:  # noqa: BLE001 - an unreadable output is itself a finding
            sc.problems.append(Problem(str(f), "", "", f"cannot be scanned: {exc}"))
    return sc.problems
