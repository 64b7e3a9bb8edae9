"""What a PATH is, and turning it into a recording: an .rrd file, a native viewer, a web viewer.

``PATH`` is one of (``detect``):

- an episode ``.mcap`` (``schemas/mcap_episode_v1.md``), with its labels sidecar
  (``schemas.labels.labels_path_for``) when present or the ``labels`` file given;
- a raw session folder (``session.json`` inside; ``schemas/raw_session_v1.md``);
- a shard folder (``shard-*.tar`` inside; ``schemas/shard_format_v1.md``);
- any other MCAP file (``"mcap"``: a ROS 2 bag, a Foxglove recording), shown with Rerun's own MCAP
  support, with an account of every channel (:mod:`viewer.foreign`).

Every entry point returns a :class:`ViewSummary`: the rows logged per entity, what was not logged
and why. ``decode_tokens`` (``(N, 27) int16 -> (N, 24, 20)``) lets a shard view show the
tokenizer's reconstruction beside each action chunk; the viewer does not import the tokenizer.
"""

from __future__ import annotations

import os
import struct
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from mcap.exceptions import McapError

from schemas import mcap_format as M
from schemas.atomic import atomic_path
from schemas.errors import UserError
from schemas.labels import LabelsDocument, labels_path_for, load_labels
from schemas.session import load_session
from schemas.shard_format import SHARD_GLOB
from viewer import blueprint as B
from viewer.episode import log_episode
from viewer.foreign import ForeignView, is_episode_mcap, is_mcap, log_foreign
from viewer.session import log_session
from viewer.shards import log_shards
from viewer.sink import Sink

__all__ = [
    "APPLICATION_ID",
    "DecodeTokens",
    "ViewError",
    "ViewSummary",
    "Source",
    "detect",
    "open_source",
    "log_source",
    "save_rrd",
    "default_rrd_path",
]

APPLICATION_ID = "umi_view"

DecodeTokens = Callable[[np.ndarray], np.ndarray]


class ViewError(UserError, ValueError):
    """A PATH (or labels file) that cannot be viewed; the message names the file."""


@dataclass
class ViewSummary:
    kind: str  # "episode" | "session" | "shards" | "mcap"
    source: Path
    rrd: Path | None
    rows: dict[str, int]  # entity path -> time-indexed rows logged (0: static data only)
    dropped: dict[str, int] = field(default_factory=dict)  # "what: reason" -> count
    notes: list[str] = field(default_factory=list)
    frames: int = 0  # episode frames / camera frames / samples / MCAP messages shown
    channels: list[dict] = field(default_factory=list)  # a foreign MCAP's channels
    failed: list[str] = field(default_factory=list)  # inputs (shards) that could not be read

    @property
    def entities(self) -> list[str]:
        return sorted(self.rows)

    def as_dict(self) -> dict:
        return {
            "kind": self.kind,
            "source": str(self.source),
            "rrd": None if self.rrd is None else str(self.rrd),
            "frames": self.frames,
            "entities": len(self.rows),
            "rows": int(sum(self.rows.values())),
            "rows_by_entity": dict(sorted(self.rows.items())),
            "dropped": dict(self.dropped),
            "notes": list(self.notes),
            "failed": list(self.failed),
            **({"channels": list(self.channels)} if self.kind == "mcap" else {}),
        }


@dataclass
class Source:
    kind: str
    path: Path
    blueprint: rrb.Blueprint | None  # None: Rerun's own heuristics (a foreign MCAP)
    labels: LabelsDocument | None = None
    labels_path: Path | None = None
    session: Path | None = None  # an episode's raw session folder: raw tracker samples too


def detect(path: Path) -> str:
    """``"episode"``, ``"mcap"`` (a foreign MCAP), ``"session"`` or ``"shards"``;
    :class:`ViewError` for anything else, in one line."""
    if not path.exists():
        raise ViewError(f"{path}: no such file or folder")
    if path.is_file():
        mcap = is_mcap(path)
        if not mcap and path.suffix == ".mcap":
            raise ViewError(f"{path}: not an MCAP file (it does not start with MCAP's magic bytes)")
        if not mcap:
            raise ViewError(f"{path}: not an MCAP file (nor a session or shard folder)")
        try:
            return "episode" if is_episode_mcap(path) else "mcap"
        except (McapError, EOFError, struct.error) as exc:
            raise ViewError(f"{path}: not a readable MCAP ({exc})") from None
    if (path / "session.json").is_file():
        return "session"
    if any(path.glob(SHARD_GLOB)):
        return "shards"
    raise ViewError(
        f"{path}: neither a raw session folder (no session.json) nor a shard folder "
        f"(no {SHARD_GLOB})"
    )


def open_source(
    path: str | os.PathLike,
    labels: str | os.PathLike | None = None,
    session: str | os.PathLike | None = None,
) -> Source:
    """Detect what ``path`` is, read what the layout needs, load and validate the labels."""
    path = Path(path)
    kind = detect(path)
    if kind == "mcap":
        if labels is not None or session is not None:
            raise ViewError(
                f"{path}: a foreign MCAP (no umi.software metadata): --labels and --session "
                "apply to an episode"
            )
        return Source(kind, path, None)
    if labels is not None and kind != "episode":
        raise ViewError(f"{labels}: --labels applies to an episode .mcap, and {path} is a {kind}")
    if session is not None:
        if kind != "episode":
            raise ViewError(f"{session}: --session applies to an episode .mcap, not a {kind}")
        if not (Path(session) / "session.json").is_file():
            raise ViewError(f"{session}: not a raw session folder (no session.json)")
        session = Path(session)
    if kind == "episode":
        try:
            info = M.read_episode_info(path)
        except (McapError, EOFError, struct.error) as exc:
            raise ViewError(f"{path}: not a readable MCAP episode ({exc})") from None
        arms = info.metadata.get(M.META_SESSION, {}).get("arms", "")
        sides = [s for s in arms.split(",") if s] or [
            s for s in M.SIDES if M.topic(s, "tcp_pose") in info.channels
        ]
        labels_path = Path(labels) if labels is not None else labels_path_for(path)
        sidecar: LabelsDocument | None = None
        if labels is not None or labels_path.exists():
            if not labels_path.is_file():
                raise ViewError(f"{labels_path}: labels file not found")
            sidecar = load_labels(labels_path)
        blueprint = B.episode_blueprint(sides, sidecar is not None)
        # The labels file is named only when it was read.
        return Source(
            kind, path, blueprint, sidecar, labels_path if sidecar is not None else None, session
        )
    if kind == "session":
        doc = load_session(path)
        return Source(kind, path, B.session_blueprint([c["name"] for c in doc["cameras"]]))
    return Source(kind, path, B.shard_blueprint(["right", "left"]))


def log_source(
    rec: rr.RecordingStream, source: Source, decode_tokens: DecodeTokens | None = None
) -> ViewSummary:
    """Log everything ``source`` holds into ``rec``; the account of it."""
    sink = Sink(rec)
    foreign: ForeignView | None = None
    if source.kind == "mcap":
        try:
            foreign = log_foreign(sink, source.path)
        except (McapError, EOFError, struct.error) as exc:
            raise ViewError(f"{source.path}: damaged MCAP ({exc})") from None
        frames = foreign.messages_shown
    elif source.kind == "episode":
        try:
            ep = log_episode(sink, source.path, source.labels, source.session)
        except (McapError, EOFError, struct.error) as exc:
            raise ViewError(f"{source.path}: damaged MCAP ({exc})") from None
        frames = ep.n_frames
    elif source.kind == "session":
        frames = log_session(sink, source.path)
    else:
        frames = log_shards(sink, source.path, decode_tokens)
    rows = {e: 0 for e in sink.static_entities}
    rows.update(sink.rows)
    channels = [c.as_dict() for c in foreign.channels] if foreign is not None else []
    return ViewSummary(
        source.kind,
        source.path,
        None,
        rows,
        dict(sink.dropped),
        sink.notes,
        frames,
        channels,
        failed=list(sink.failed),
    )


def new_recording(source: Source) -> rr.RecordingStream:
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
    rec.send_recording_name(source.path.name)
    return rec


def default_rrd_path(path: str | os.PathLike) -> Path:
    """``EP.mcap`` -> ``EP.rrd`` beside it; a folder ``F`` -> ``F.rrd`` beside it; in the current
    folder instead when that place is not writable."""
    path = Path(path).resolve()
    name = (path.stem if path.is_file() else path.name) + ".rrd"
    target = path.parent / name
    return target if os.access(path.parent, os.W_OK) else Path.cwd() / name


def save_rrd(
    path_in: str | os.PathLike,
    rrd_out: str | os.PathLike | None = None,
    *,
    labels: str | os.PathLike | None = None,
    decode_tokens: DecodeTokens | None = None,
    session: str | os.PathLike | None = None,
) -> ViewSummary:
    """Write the view of ``path_in`` to ``rrd_out`` (default :func:`default_rrd_path`), with its
    blueprint; written under a temporary name and renamed when complete. ``session``: an
    episode's raw session folder, to draw its raw tracker samples beside the fused poses."""
    source = open_source(path_in, labels, session)
    out = Path(rrd_out) if rrd_out is not None else default_rrd_path(path_in)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = new_recording(source)
    with atomic_path(out) as tmp:
        rec.save(tmp, default_blueprint=source.blueprint)
        summary = log_source(rec, source, decode_tokens)
        rec.flush()
        rec.disconnect()  # closes the file sink: the footer is written
    summary.rrd = out
    return summary
