"""Per-frame episode data for the exporters: both arms' TCP pose and width, times, task text, video.

Shared by every export (LeRobot, UMI zarr): what "frame k" holds is decided here once, from
:mod:`schemas.episode_read` (frame ``k`` is the ``k``-th message on ``/{side}_tcp/pose``).

- Arms in :data:`schemas.actions.ARMS` order (right, then left), those the episode has.
- Positions in metres (``T_world_tcp`` translation, world frame), orientations as unit quaternions
  in scipy's order **x, y, z, w**, made sign-continuous along the episode (``q`` and ``-q`` are the
  same rotation: each frame takes the sign closer to the frame before it; the first has w >= 0).
- A frame whose pose or width is not valid keeps its row (the video is continuous): the value is
  held from the nearest valid frame before it (after it, for leading invalid frames) and
  ``valid[arm]`` is False there. An arm with no valid frame at all is refused.
- Tasks: the step sentence where a labels step covers the frame, else the instruction of the clip
  covering it, else the session's task brief (``umi.session`` ``task_brief``), else its task id.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError

from schemas import mcap_format as M
from schemas.actions import ARMS
from schemas.episode_inputs import EpisodeInputError
from schemas.episode_read import Episode, EpisodeReadError, read_episode
from schemas.h264 import NAL_IDR, nal_unit_types
from schemas.labels import LabelsDocument, labels_path_for, load_labels
from schemas.poses import pos_quat_xyzw_from_T
from schemas.problems import ValidationError
from schemas.versioning import SchemaVersionError

__all__ = [
    "ExportInputError",
    "read_export_episode",
    "decode_only_inside",
    "EpisodeFrames",
    "VideoPacket",
    "find_labels",
    "read_labels",
    "tasks_per_frame",
    "read_frames",
    "hold_invalid",
    "continuous_quaternions",
    "iter_video_packets",
]


# An input an export cannot use (the message names the file and the field): the error of the
# shared episode finder, so one except clause covers both.
ExportInputError = EpisodeInputError


@dataclass
class EpisodeFrames:
    """One episode, frame by frame, as the exporters write it (module docstring)."""

    episode: Episode
    arms: tuple[str, ...]
    t_ns: np.ndarray  # (n,) int64 exposure times, host clock
    position_m: dict[str, np.ndarray]  # arm -> (n, 3) float64, world frame
    quat_xyzw: dict[str, np.ndarray]  # arm -> (n, 4) float64, sign-continuous
    width_m: dict[str, np.ndarray]  # arm -> (n,) float64
    valid: dict[str, np.ndarray]  # arm -> (n,) bool: pose and width measured at this frame
    tasks: list[str]  # (n,) task text per frame
    labels_path: Path | None

    @property
    def n_frames(self) -> int:
        return int(self.t_ns.size)

    @property
    def cameras(self) -> dict[str, str]:
        """side -> "video" (H.264) or "image" (JPEG)."""
        return self.episode.cameras


def find_labels(episode_path: Path, episode_id: str, labels_dir: Path | None) -> Path | None:
    """The labels sidecar of an episode: ``DIR/{episode_id}.labels.json`` with ``labels_dir``,
    else beside the MCAP; None when there is none."""
    p = labels_dir / f"{episode_id}.labels.json" if labels_dir else labels_path_for(episode_path)
    return p if p.is_file() else None


def read_labels(labels_path: Path, episode: Episode) -> LabelsDocument:
    """Load and check a sidecar against its episode (id and frame count)."""
    try:
        labels = load_labels(labels_path)
    except (ValidationError, SchemaVersionError, OSError, ValueError) as exc:
        raise ExportInputError(f"{labels_path}: invalid labels: {exc}") from None
    if labels.episode_id != episode.episode_id:
        raise ExportInputError(
            f"{labels_path}: field 'episode_id': labels are for {labels.episode_id}, "
            f"the episode {episode.path} is {episode.episode_id}"
        )
    if labels.frame_count != episode.n_frames:
        raise ExportInputError(
            f"{labels_path}: field 'frame_count': {labels.frame_count}, but {episode.path} "
            f"has {episode.n_frames} frames"
        )
    return labels


def tasks_per_frame(labels: LabelsDocument | None, n: int, fallback: str) -> list[str]:
    """Task text per frame: step sentence, else clip instruction, else ``fallback``."""
    tasks = [fallback] * n
    if labels is None:
        return tasks
    for clip in labels.clips:
        for k in range(clip.frame_start, min(clip.frame_end, n)):
            tasks[k] = clip.instruction
    for step in labels.steps:
        for k in range(step.frame_start, min(step.frame_end, n)):
            tasks[k] = step.sentence
    return tasks


def hold_invalid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``values`` (n, ...) with each invalid row replaced by the nearest valid row before it
    (after it, for leading invalid rows). ``valid`` must have at least one True."""
    idx = np.where(valid, np.arange(valid.size), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(valid))
    return values[idx]


def continuous_quaternions(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternions (n, 4), x y z w, with signs chosen so that consecutive ones are close
    (dot >= 0) and the first has w >= 0: the same rotations, without sign jumps."""
    q = np.array(q_xyzw, dtype=np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    if len(q) and q[0, 3] < 0:
        q[0] = -q[0]
    for k in range(1, len(q)):
        if float(np.dot(q[k], q[k - 1])) < 0:
            q[k] = -q[k]
    return q


def read_export_episode(path: Path) -> Episode:
    """:func:`schemas.episode_read.read_episode`, with a damaged or foreign file (the mcap library's
    own errors included) as one :data:`ExportInputError` naming it."""
    try:
        return read_episode(path)
    except (
        EpisodeReadError,
        SchemaVersionError,
        McapError,
        EOFError,
        struct.error,
        ValueError,  # UnicodeDecodeError too
        OSError,
    ) as exc:
        raise ExportInputError(f"{path}: not a readable episode MCAP: {exc}") from None


def read_frames(
    path: Path, labels_path: Path | None, *, require_labels: bool = True
) -> EpisodeFrames:
    """Read one episode for export. ``require_labels``: refuse an episode without a sidecar
    (else its frames get the session's task brief, or its task id)."""
    ep = read_export_episode(path)
    labels = None
    if labels_path is not None:
        labels = read_labels(labels_path, ep)
    elif require_labels:
        raise ExportInputError(
            f"{path}: no labels sidecar ({labels_path_for(path).name} beside it, or in "
            "--labels-dir): label it with `umi annotate tasks/steps`, or pass --unlabelled brief "
            "to use the session's task brief as the task"
        )
    fallback = ep.task_brief or ep.task_id or "unlabelled"
    arms = tuple(a for a in ARMS if a in ep.arms)
    if not arms:
        raise ExportInputError(f"{path}: no arm in the episode")
    position, quat, width, valid = {}, {}, {}, {}
    for arm in arms:
        track = ep.arms[arm]
        ok = track.pose_valid & track.width_valid
        if not ok.any():
            raise ExportInputError(
                f"{path}: arm {arm}: no frame with a valid pose and width ({M.topic(arm, 'tcp_pose')})"
            )
        T = hold_invalid(track.T_world_tcp, ok)
        p, q = pos_quat_xyzw_from_T(T)
        position[arm] = np.asarray(p, dtype=np.float64)
        quat[arm] = continuous_quaternions(np.asarray(q))
        width[arm] = hold_invalid(track.width_m, ok).astype(np.float64)
        valid[arm] = ok
    return EpisodeFrames(
        episode=ep,
        arms=arms,
        t_ns=ep.t_ns,
        position_m=position,
        quat_xyzw=quat,
        width_m=width,
        valid=valid,
        tasks=tasks_per_frame(labels, ep.n_frames, fallback),
        labels_path=labels_path,
    )


@dataclass(frozen=True)
class VideoPacket:
    """One ``/{side}_camera/video`` message: an H.264 Annex B access unit."""

    frame: int | None  # episode frame index; None for a decode-only message
    data: bytes
    keyframe: bool  # holds an IDR slice


def decode_only_inside(packets: Sequence[VideoPacket]) -> bool:
    """Whether a decode-only message lies between two of the episode's frames (one before the
    first frame is a lead-in from an earlier keyframe, which a copied stream can hold)."""
    lead = next((i for i, p in enumerate(packets) if p.frame is not None), len(packets))
    return any(p.frame is None for p in packets[lead:])


def iter_video_packets(path: Path, side: str, t_ns: np.ndarray) -> Iterator[VideoPacket]:
    """Every video message of one camera in stream order, with its episode frame (or None)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    topic = M.topic(side, "video")
    with M.episode_damage(path), path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, message, msg in reader.iter_decoded_messages(topics=[topic]):
            k = int(np.searchsorted(t_ns, message.log_time))
            is_frame = k < t_ns.size and t_ns[k] == message.log_time
            data = bytes(msg.data)
            yield VideoPacket(k if is_frame else None, data, NAL_IDR in nal_unit_types(data))
