"""A foreign MCAP (not an episode: a ROS 2 bag, a Foxglove recording) shown with Rerun's own MCAP
support, and an account of every channel.

What Rerun shows comes from its MCAP importer (``rerun mcap convert``, the loader ``rerun FILE.mcap``
uses): ROS 2 messages it knows (``ros2msg``: e.g. ``std_msgs/String`` as text, ``rcl_interfaces/Log``
as a text log), any other ROS 2 message decoded by reflection, Foxglove and protobuf schemas, and the
raw bytes of a message it cannot interpret (``McapMessage:data``). Each channel becomes the entity
named after its topic, on the ``message_log_time`` / ``message_publish_time`` timelines; the file's
statistics and metadata go to ``__mcap_properties`` / ``__mcap_metadata``.

Rerun's importer gives up on a whole file when one schema does not parse (its ROS 2 reflection
decoder fails on service types, whose ``.srv`` text has a ``---`` line), so the conversion is tried
with fewer decoders until every channel that has messages shows: Rerun's defaults, then without
ROS 2 reflection (the ROS 2 messages Rerun knows are still decoded, others shown as raw bytes),
then raw bytes only. The chunks of the best attempt are forwarded into the recording
(``RecordingStream.send_chunks``), so a saved .rrd, the native viewer and the web viewer get the same
data, with ``mcap/channels``: a table of every channel (id, topic, schema name and encoding, message
encoding, messages in the file, rows shown and how).

A channel is ``decoded`` (Rerun interpreted its messages), ``raw`` (only the bytes are shown) or
``no`` (not shown: no messages in the file, or Rerun could not import it; ``why`` says which).
Message counts come from the file's summary (the ``mcap`` library), or from reading every message
when the file has no statistics.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import rerun as rr
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from schemas import mcap_format as M
from schemas.errors import UserError
from viewer.sink import Sink

__all__ = [
    "MCAP_MAGIC",
    "CHANNELS_ENTITY",
    "ChannelSummary",
    "ForeignView",
    "is_mcap",
    "is_episode_mcap",
    "read_channels",
    "log_foreign",
    "rerun_executable",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
CHANNELS_ENTITY = "mcap/channels"
# Rerun's own bookkeeping of the temporary recording: ours has its own.
_SKIP_ENTITIES = {"/__properties"}
# Attempts, best first: (what, rerun mcap convert arguments).
_ALL_BUT_REFLECTION = [
    "attachments", "foxglove", "metadata", "protobuf", "raw", "recording_info", "ros2msg", "schema",
    "stats", "urdf",
]  # fmt: skip
_RAW_ONLY = ["metadata", "raw", "recording_info", "schema", "stats"]
ATTEMPTS: list[tuple[str, list[str]]] = [
    ("Rerun's default decoders", []),
    ("without ROS 2 reflection", [a for d in _ALL_BUT_REFLECTION for a in ("-d", d)]),
    ("raw message bytes only", [a for d in _RAW_ONLY for a in ("-d", d)]),
]
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class ForeignMcapError(UserError, ValueError):
    """A file that cannot be shown as MCAP; the message names it."""


@dataclass
class ChannelSummary:
    id: int
    topic: str
    schema: str  # schema name ("" for a schemaless channel)
    schema_encoding: str
    message_encoding: str
    messages: int  # in the file
    shown: str = "no"  # "decoded" | "raw" | "no"
    rows: int = 0  # rows Rerun logged for it
    entity: str = ""
    why: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ForeignView:
    channels: list[ChannelSummary]
    attempt: str  # which decoders the rows came from
    notes: list[str] = field(default_factory=list)

    @property
    def messages_shown(self) -> int:
        return sum(c.rows for c in self.channels)


def is_mcap(path: Path) -> bool:
    """Whether ``path`` starts with the MCAP magic bytes."""
    with path.open("rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def is_episode_mcap(path: Path) -> bool:
    """An MCAP written by ``umi ingest`` (``umi.software`` metadata with a ``schema_version``), as
    opposed to a foreign one. Raises the mcap library's errors for a damaged file."""
    with path.open("rb") as f:
        reader = make_reader(f)
        for record in reader.iter_metadata():
            if record.name == M.META_SOFTWARE and "schema_version" in record.metadata:
                return True
    return False


def read_channels(path: Path) -> list[ChannelSummary]:
    """Every channel of the file with its schema and message count, from the summary section
    (or, without statistics, by reading every message)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    counts: Counter[int] = Counter()
    if summary is None or summary.statistics is None:
        with path.open("rb") as f:
            for _, channel, _ in make_reader(f).iter_messages():
                counts[channel.id] += 1
    else:
        counts.update(summary.statistics.channel_message_counts)
    if summary is None:
        raise ForeignMcapError(f"{path}: MCAP without a summary section (channels unknown)")
    out = []
    for cid, ch in sorted(summary.channels.items()):
        schema = summary.schemas.get(ch.schema_id)
        out.append(
            ChannelSummary(
                id=cid,
                topic=ch.topic,
                schema=schema.name if schema else "",
                schema_encoding=schema.encoding if schema else "",
                message_encoding=ch.message_encoding,
                messages=int(counts.get(cid, 0)),
            )
        )
    return out


def rerun_executable() -> str:
    beside = Path(sys.executable).parent / "rerun"
    exe = str(beside) if beside.is_file() else shutil.which("rerun")
    if exe is None:
        raise ForeignMcapError("the `rerun` command (from rerun-sdk) is not on PATH")
    return exe


@dataclass
class _Attempt:
    what: str
    chunks: list[Any]
    rows: Counter[str]  # entity -> temporal rows
    components: dict[str, set[str]]  # entity -> temporal component columns
    static: set[str]
    entity_of: dict[int, str]  # channel id -> entity
    errors: list[str]

    def shown(self, channels: Sequence[ChannelSummary]) -> int:
        return sum(1 for c in channels if self.rows.get(self.entity_of.get(c.id, ""), 0) > 0)


def _convert(path: Path, what: str, args: list[str], tmp: Path) -> _Attempt:
    rrd = tmp / f"attempt{len(list(tmp.iterdir()))}.rrd"
    r = subprocess.run(
        [rerun_executable(), "mcap", "convert", str(path), "-o", str(rrd), *args],
        capture_output=True,
        text=True,
        check=False,
    )
    errors = [
        _ANSI.sub("", line).split(": ", 1)[-1].strip()
        for line in r.stderr.splitlines()
        if "ERROR" in _ANSI.sub("", line)
    ]
    if r.returncode != 0:
        errors.append(f"rerun mcap convert exited {r.returncode}")
    attempt = _Attempt(what, [], Counter(), {}, set(), {}, errors)
    if r.returncode != 0 or not rrd.is_file():
        return attempt
    try:
        store = RrdReader(rrd).store()
    except ValueError as exc:  # "No recording store found": the importer gave up on the file
        if not errors:
            attempt.errors.append(f"no recording written ({exc})")
        return attempt
    for chunk in store.stream():
        entity = chunk.entity_path
        if entity in _SKIP_ENTITIES:
            continue
        attempt.chunks.append(chunk)
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]
        if chunk.is_static:
            attempt.static.add(entity)
            if "McapChannel:id" in names:
                for ids in batch.column("McapChannel:id").to_pylist():
                    for cid in ids if isinstance(ids, list) else [ids]:
                        attempt.entity_of[int(cid)] = entity
            continue
        attempt.rows[entity] += chunk.num_rows
        attempt.components.setdefault(entity, set()).update(names)
    return attempt


def _account(channels: list[ChannelSummary], best: _Attempt) -> None:
    for c in channels:
        c.entity = best.entity_of.get(c.id, "")
        c.rows = best.rows.get(c.entity, 0) if c.entity else 0
        comps = best.components.get(c.entity, set())
        if c.rows == 0:
            c.shown = "no"
            c.why = "no messages in the file" if c.messages == 0 else "Rerun did not import it"
        elif comps and all(n.startswith("McapMessage:") for n in comps):
            c.shown, c.why = "raw", "message bytes only: Rerun cannot interpret this schema"
        else:
            c.shown, c.why = "decoded", ""
        if c.rows and c.rows != c.messages:
            c.why = (c.why + "; " if c.why else "") + f"{c.rows} of {c.messages} messages"


def _channels_table(path: Path, view: ForeignView) -> str:
    lines = [
        f"# {path.name}: foreign MCAP",
        "",
        f"Shown with Rerun's MCAP importer ({view.attempt}).",
        "",
        "| id | topic | schema | schema encoding | message encoding | messages | shown | rows | why |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in view.channels:
        lines.append(
            f"| {c.id} | `{c.topic}` | {c.schema or '-'} | {c.schema_encoding or '-'} | "
            f"{c.message_encoding or '-'} | {c.messages} | {c.shown} | {c.rows} | {c.why} |"
        )
    if view.notes:
        lines += ["", *(f"- {n}" for n in view.notes)]
    return "\n".join(lines) + "\n"


def log_foreign(sink: Sink, path: Path) -> ForeignView:
    """Log what Rerun's MCAP importer makes of ``path`` into the sink's recording, and the
    channel table; the per-channel account."""
    channels = read_channels(path)
    wanted = sum(1 for c in channels if c.messages > 0)
    with tempfile.TemporaryDirectory(prefix="umi_view_mcap_") as tmp:
        attempts: list[_Attempt] = []
        for what, args in ATTEMPTS:
            attempts.append(_convert(path, what, args, Path(tmp)))
            if attempts[-1].shown(channels) >= wanted:
                break
        best = max(attempts, key=lambda a: a.shown(channels))  # the first of the best
        notes = []
        for a in attempts:
            if a is not best or a.errors:
                for e in dict.fromkeys(a.errors):
                    notes.append(f"rerun ({a.what}): {e}")
        if best is not attempts[0]:
            notes.append(f"shown {best.what}: Rerun's default import showed fewer channels")
        _account(channels, best)
        view = ForeignView(channels, best.what, notes)
        if best.chunks:
            sink.rec.send_chunks(best.chunks)
        for entity, n in best.rows.items():
            sink.rows[entity.lstrip("/")] += n
        sink.static_entities.update(e.lstrip("/") for e in best.static)
    sink.static(
        CHANNELS_ENTITY, rr.TextDocument(_channels_table(path, view), media_type="text/markdown")
    )
    for c in channels:
        if c.shown == "no":
            sink.drop(f"channel {c.topic}", c.why, c.messages)  # none when it has no messages
        elif c.shown == "raw":
            sink.note(f"{c.topic} ({c.schema}): {c.why}")
    for text in notes:
        sink.note(text)
    return view
