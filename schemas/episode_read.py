"""Reading an episode MCAP (format v1) back: per-frame arrays, and the camera images.

The one reader every later stage uses (annotate, shard, tokenizer, view), so that "frame k" means the
same thing everywhere: the k-th message on ``/{side}_tcp/pose`` (``mcap_episode_v1.md``). Per-frame
arrays are indexed by that k; decode-only video messages are skipped by their ``log_time``.

Conventions: times are int64 ns (exposure time on the host clock); ``T_world_tcp`` is (n, 4, 4)
float64, metres; widths in metres; NaN where a value was not written valid.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from schemas import mcap_format as M
from schemas.fusion_decisions import decisions
from schemas.mcap_format import EpisodeReadError, episode_damage
from schemas.poses import T_from_pos_quat_xyzw

__all__ = [
    "ArmTrack",
    "FusionRecord",
    "Episode",
    "read_episode",
    "iter_camera_frames",
    "read_attachment",
    "read_session_doc",
    "EpisodeReadError",
]


@dataclass
class ArmTrack:
    """One arm's per-frame values, each indexed by episode frame."""

    T_world_tcp: np.ndarray  # (n, 4, 4) float64
    pose_valid: np.ndarray  # (n,) bool: the tracker quality says valid
    width_m: np.ndarray  # (n,) float64, NaN where not valid
    width_valid: np.ndarray  # (n,) bool
    # (n,) float64 ms to the farthest width measurement used (0 = measured at the frame, e.g. both
    # finger tags seen); NaN where no gripper message. Added in reader 1.1; None if not read.
    width_gap_ms: np.ndarray | None = None
    pose_gap_ms: np.ndarray | None = None  # (n,) float64 ms, the tracker interpolation gap
    # What fusion decided about each raw sample (format 1.1); None for 1.0 episodes.
    fusion: FusionRecord | None = None

    @property
    def valid(self) -> np.ndarray:
        """Frames whose pose and width are both valid: the ones an action may use."""
        valid: np.ndarray = self.pose_valid & self.width_valid
        return valid


@dataclass(frozen=True, eq=False)
class FusionRecord:
    """One arm's ``/{side}_tracker/fusion`` messages, concatenated (``mcap_episode_v1.md``):
    every raw sample over the episode with the fusion's verdict, and per frame the universe."""

    sample_t_ns: np.ndarray  # (N,) int64
    sample_frame: np.ndarray  # (N,) the frame whose message holds the sample
    reason: np.ndarray  # (N,) Reject flags (schemas.fusion_decisions)
    position: np.ndarray  # (N, 3) world, metres (NaN where the row held no pose)
    orientation: np.ndarray  # (N, 4) world, x y z w
    T_universe_world: np.ndarray  # (n, 4, 4) per frame
    unsupported: np.ndarray  # (n,) bool per frame

    @property
    def decision(self) -> np.ndarray:
        """Per sample, its :class:`schemas.fusion_decisions.Decision`."""
        return decisions(self.reason)


def _fusion_record(
    msgs: list[tuple[int, Any]], t_ns: np.ndarray, path: Path, topic: str
) -> FusionRecord:
    n = t_ns.size
    T_uw = np.tile(np.eye(4), (n, 1, 1))
    unsupported = np.zeros(n, dtype=bool)
    t_s: list[int] = []
    frame: list[int] = []
    reason: list[int] = []
    pos: list[float] = []
    quat: list[float] = []
    for t, msg in msgs:
        k = _frame_index(t_ns, t, path, topic)
        m = len(msg.sample_time_ns)
        if len(msg.reason) != m or len(msg.position) != 3 * m or len(msg.orientation) != 4 * m:
            raise EpisodeReadError(f"{path}: {topic} at frame {k}: per-sample fields disagree")
        t_s.extend(msg.sample_time_ns)
        frame.extend([k] * m)
        reason.extend(msg.reason)
        pos.extend(msg.position)
        quat.extend(msg.orientation)
        if len(msg.universe_to_world) == 16:
            T_uw[k] = np.asarray(msg.universe_to_world, dtype=np.float64).reshape(4, 4)
        unsupported[k] = msg.unsupported
    return FusionRecord(
        sample_t_ns=np.asarray(t_s, dtype=np.int64),
        sample_frame=np.asarray(frame, dtype=np.int64),
        reason=np.asarray(reason, dtype=np.int64),
        position=np.asarray(pos, dtype=np.float64).reshape(-1, 3),
        orientation=np.asarray(quat, dtype=np.float64).reshape(-1, 4),
        T_universe_world=T_uw,
        unsupported=unsupported,
    )


@dataclass
class Episode:
    path: Path
    episode_id: str
    session_id: str
    t_ns: np.ndarray  # (n,) int64, frame times
    arms: dict[str, ArmTrack]  # "right" / "left", as the episode has them
    metadata: dict[str, dict[str, str]]
    cameras: dict[str, str] = field(default_factory=dict)  # side -> "video" | "image"
    logs: list[tuple[int, str]] = field(default_factory=list)  # (t_ns, message) from /log
    # side -> every /{side}_camera/video message as (log_time ns, Annex B bytes), in file order;
    # filled only by read_episode(video=True)
    video: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.t_ns.size)

    @property
    def task_id(self) -> str:
        return self.metadata.get(M.META_SESSION, {}).get("task_id", "")

    @property
    def task_brief(self) -> str:
        return self.metadata.get(M.META_SESSION, {}).get("task_brief", "")


def _time(row: tuple[Any, ...]) -> int:
    return int(row[0])


def _columns(rows: list[tuple[Any, ...]]) -> list[np.ndarray]:
    """Rows ``(log_time, value, ...)`` as one array per field (times int64, the rest float64)."""
    times, *values = zip(*rows, strict=True)
    return [np.asarray(times, dtype=np.int64)] + [np.asarray(v, dtype=np.float64) for v in values]


def _frame_indices(t_ns: np.ndarray, t: np.ndarray, path: Path, topic: str) -> np.ndarray:
    """:func:`_frame_index` of many messages at once (the first that is no frame time raises)."""
    k = np.searchsorted(t_ns, t)
    bad = (k >= t_ns.size) | (t_ns[np.minimum(k, t_ns.size - 1)] != t)
    if bad.any():
        _frame_index(t_ns, int(t[np.argmax(bad)]), path, topic)
    return k


def _frame_index(t_ns: np.ndarray, log_time: int, path: Path, topic: str) -> int:
    k = int(np.searchsorted(t_ns, log_time))
    if k >= t_ns.size or t_ns[k] != log_time:
        raise EpisodeReadError(f"{path}: {topic} has a message at {log_time} ns, not a frame time")
    return k


def read_episode(path: str | PathLike[str], *, video: bool = False) -> Episode:
    """Per-frame poses, widths and validity of every arm, the metadata and the log of one episode.

    Refuses another major schema version (via :func:`mcap_format.read_episode_info`) and a
    truncated, empty or damaged file (:class:`EpisodeReadError`, naming it). Reads every message but
    the video ones; images come from :func:`iter_camera_frames`. ``video``: keep the H.264 messages
    too (``Episode.video``), from the same pass over the file, for a reader that needs both (an
    exporter copying the stream) without reading the file twice.
    """
    path = Path(path)
    info = M.read_episode_info(path)
    arms_md = info.metadata.get(M.META_SESSION, {}).get("arms", "")
    sides = [s for s in arms_md.split(",") if s] or [
        s for s in M.SIDES if M.topic(s, "tcp_pose") in info.channels
    ]
    pose_topics = {M.topic(s, "tcp_pose"): s for s in sides}
    grip_topics = {M.topic(s, "gripper"): s for s in sides}
    qual_topics = {M.topic(s, "tracking"): s for s in sides}
    fusion_topics = {
        M.topic(s, "fusion"): s for s in sides if M.topic(s, "fusion") in info.channels
    }
    fusions: dict[str, list[Any]] = {s: [] for s in fusion_topics.values()}
    poses: dict[str, list[Any]] = {s: [] for s in sides}
    grips: dict[str, list[Any]] = {s: [] for s in sides}
    quals: dict[str, list[Any]] = {s: [] for s in sides}
    logs: list[tuple[int, str]] = []
    video_topics = {M.topic(s, "video"): s for s in M.SIDES} if video else {}
    videos: dict[str, list[tuple[int, bytes]]] = {}
    topics = [*pose_topics, *grip_topics, *qual_topics, *fusion_topics, M.LOG_TOPIC, *video_topics]
    with episode_damage(path), path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        # File order, then each topic sorted by time below (stably: ties stay in file order),
        # which is the log-time order the reader's heap would give, at a fraction of its cost.
        messages = reader.iter_decoded_messages(topics=topics, log_time_order=False)
        for _, channel, message, msg in messages:
            t, topic = message.log_time, channel.topic
            if topic in pose_topics:
                p, q = msg.pose.position, msg.pose.orientation
                poses[pose_topics[topic]].append((t, [p.x, p.y, p.z], [q.x, q.y, q.z, q.w]))
            elif topic in grip_topics:
                grips[grip_topics[topic]].append((t, msg.width_m, msg.valid, msg.gap_ms))
            elif topic in qual_topics:
                quals[qual_topics[topic]].append((t, msg.valid, msg.gap_ms))
            elif topic in video_topics:
                videos.setdefault(video_topics[topic], []).append((t, bytes(msg.data)))
            elif topic in fusion_topics:
                fusions[fusion_topics[topic]].append((t, msg))
            else:
                logs.append((t, msg.message))
    for lists in (poses, grips, quals, videos, fusions):
        for rows in lists.values():
            rows.sort(key=_time)
    logs.sort(key=_time)
    if not sides or not poses[sides[0]]:
        raise EpisodeReadError(f"{path}: no TCP pose messages (topics {sorted(pose_topics)})")
    t_ns = np.array([p[0] for p in poses[sides[0]]], dtype=np.int64)
    n = t_ns.size
    arms: dict[str, ArmTrack] = {}
    for s in sides:
        T = np.full((n, 4, 4), np.nan)
        width = np.full(n, np.nan)
        width_ok = np.zeros(n, bool)
        pose_ok = np.zeros(n, bool)
        width_gap = np.full(n, np.nan)
        pose_gap = np.full(n, np.nan)
        if poses[s]:
            at, pos, quat = _columns(poses[s])
            k = _frame_indices(t_ns, at, path, M.topic(s, "tcp_pose"))
            T[k] = T_from_pos_quat_xyzw(pos, quat)
        if grips[s]:
            at, w, ok, gap = _columns(grips[s])
            k = _frame_indices(t_ns, at, path, M.topic(s, "gripper"))
            width_ok[k] = ok.astype(bool) & np.isfinite(w)
            width[k] = np.where(width_ok[k], w, np.nan)
            width_gap[k] = gap
        if quals[s]:
            at, ok, gap = _columns(quals[s])
            k = _frame_indices(t_ns, at, path, M.topic(s, "tracking"))
            pose_ok[k] = ok.astype(bool)
            pose_gap[k] = gap
        pose_ok &= np.isfinite(T).all(axis=(1, 2))
        fusion = None
        if s in fusions:
            fusion = _fusion_record(fusions[s], t_ns, path, M.topic(s, "fusion"))
        arms[s] = ArmTrack(T, pose_ok, width, width_ok, width_gap, pose_gap, fusion)
    session_md = info.metadata.get(M.META_SESSION, {})
    cameras = {}
    for s in M.SIDES:
        if M.topic(s, "video") in info.channels:
            cameras[s] = "video"
        elif M.topic(s, "image") in info.channels:
            cameras[s] = "image"
    return Episode(
        path=path,
        episode_id=session_md.get("episode_id", path.stem),
        session_id=session_md.get("session_id", ""),
        t_ns=t_ns,
        arms=arms,
        metadata=info.metadata,
        cameras=cameras,
        logs=logs,
        video=videos,
    )


def iter_camera_frames(
    path: str | PathLike[str],
    side: str,
    t_ns: np.ndarray,
    frames: Iterable[int] | None = None,
    color: str = "rgb",
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(k, image)`` for the episode frames ``frames`` (all when None) of one camera.

    ``t_ns``: the episode's frame times (``Episode.t_ns``), which tell frames from decode-only
    messages. ``color``: ``"rgb"`` (H, W, 3) uint8 or ``"gray"`` (H, W) uint8. H.264 is decoded in
    stream order (every message must be decoded, wanted or not); JPEG only where wanted. A damaged
    file or video stream raises :class:`EpisodeReadError` naming the file.
    """
    path = Path(path)
    wanted = None if frames is None else set(int(k) for k in frames)
    if wanted is not None and not wanted:
        return
    last = None if wanted is None else max(wanted)
    fmt = "rgb24" if color == "rgb" else "gray"
    video_topic, image_topic = M.topic(side, "video"), M.topic(side, "image")
    codec = None
    pending: deque[int | None] = deque()  # frame index (None: decode-only) of each packet sent

    def frames_out(decoded: Iterable[av.VideoFrame]) -> Iterator[tuple[int, np.ndarray]]:
        for frame in decoded:
            k = pending.popleft()
            if k is not None and (wanted is None or k in wanted):
                yield k, frame.to_ndarray(format=fmt)

    with _video_damage(path), path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(
            topics=[video_topic, image_topic]
        ):
            k = int(np.searchsorted(t_ns, message.log_time))
            is_frame = k < t_ns.size and t_ns[k] == message.log_time
            if channel.topic == image_topic:
                if is_frame and (wanted is None or k in wanted):
                    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                    if img is None:
                        raise EpisodeReadError(f"{path}: {image_topic} frame {k}: bad JPEG")
                    code = cv2.COLOR_BGR2RGB if color == "rgb" else cv2.COLOR_BGR2GRAY
                    yield k, cv2.cvtColor(img, code)
            else:
                if codec is None:
                    codec = av.CodecContext.create("h264", "r")
                pending.append(k if is_frame else None)
                # One access unit per message: decode it as one packet (no parser delay).
                yield from frames_out(codec.decode(av.Packet(msg.data)))
            if last is not None and is_frame and k >= last and not pending:
                return
        if codec is not None:
            yield from frames_out(codec.decode(None))


@contextmanager
def _video_damage(path: Path) -> Iterator[None]:
    """:func:`episode_damage`, and a video stream the H.264 decoder refuses."""
    with episode_damage(path):
        try:
            yield
        except av.FFmpegError as exc:
            raise EpisodeReadError(f"{path}: video stream does not decode: {exc}") from None


def read_attachment(path: str | PathLike[str], name: str) -> bytes | None:
    """The bytes of the episode's attachment called ``name`` (e.g. ``session.json``), or None."""
    with episode_damage(path), Path(path).open("rb") as f:
        for att in make_reader(f).iter_attachments():
            if att.name == name:
                return bytes(att.data)
    return None


def read_session_doc(path: str | PathLike[str]) -> dict[str, Any]:
    """The raw session's ``session.json`` attached to an episode, parsed; ``{}`` when absent.

    Raises :class:`EpisodeReadError` when the attachment is there but is not a JSON object.
    """
    data = read_attachment(path, "session.json")
    if data is None:
        return {}
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise EpisodeReadError(f"{path}: attachment session.json is not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise EpisodeReadError(f"{path}: attachment session.json is not a JSON object")
    return doc
