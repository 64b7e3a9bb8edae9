"""Write one planned episode as MCAP v1: streams merged in time order into the EpisodeWriter.

Each stream is a generator of ``(t_ns, order, write)`` in time order; :func:`heapq.merge` interleaves
them. Frame ``k`` of the episode is grid frame ``start + k``: the primary camera's frame at its
exposure time, with the other camera's paired frame, both TCP poses, widths and tracking quality
logged at that same time. Video frames the stream needs but that are not episode frames (the
lead-in from the previous keyframe, a frame that lost its timestamp or its partner) are written as
decode-only, at their own exposure time when known, else 1 ns after the message before them: never
at a frame's time.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import cached_property, partial
from pathlib import Path

import numpy as np

from schemas import mcap_format as M
from schemas.poses import pos_quat_xyzw_from_T
from umi_ingest.camera.video import H264Passthrough, encode_jpeg
from umi_ingest.output.mcap_writer import EpisodeWriter, Pose, orientations_xyzw

Event = tuple[int, int, Callable[[EpisodeWriter], None]]


@dataclass
class ArmTrack:
    """Per grid frame (the whole session's grid) for one arm."""

    T_world_tracker: np.ndarray
    T_world_tcp: np.ndarray
    T_world_camera: np.ndarray
    pose_valid: np.ndarray
    pose_gap_ms: np.ndarray
    pos_cov: np.ndarray
    rot_cov: np.ndarray
    width_m: np.ndarray
    width_valid: np.ndarray
    width_gap_ms: np.ndarray
    width_source: str
    rejected_before: np.ndarray  # cumulative count of rejected samples up to each grid frame
    T_tracker_tcp: np.ndarray
    T_tracker_camera: np.ndarray
    decisions: FusionDecisions | None = None  # what fusion decided per raw sample (format 1.1)


@dataclass(frozen=True, eq=False)
class FusionDecisions:
    """One tracker's raw samples and the fusion's verdict on each, for ``/{side}_tracker/fusion``."""

    t_ns: np.ndarray  # (N,) int64, sorted
    reason: np.ndarray  # (N,) Reject flags (schemas.fusion_decisions)
    T_world_tracker: np.ndarray  # (N, 4, 4) the raw poses in the world (NaN where none)
    T_universe_world: np.ndarray  # (M, 4, 4) per grid frame
    unsupported: np.ndarray  # (M,) bool per grid frame

    @cached_property
    def orientation_xyzw(self) -> np.ndarray:
        """(N, 4) the raw poses' quaternions (x, y, z, w; NaN where no pose), converted once for
        the session: one scipy call per frame's few samples cost 40 % of writing the messages."""
        return orientations_xyzw(self.T_world_tracker)

    def since(self, t_prev_ns: int | None, t_ns: int) -> slice:
        """The samples in ``(t_prev_ns, t_ns]``; from ``t_ns - LEAD_IN_NS`` when no previous."""
        lo = t_ns - LEAD_IN_NS if t_prev_ns is None else t_prev_ns
        a = int(np.searchsorted(self.t_ns, lo, side="right"))
        b = int(np.searchsorted(self.t_ns, t_ns, side="right"))
        return slice(a, b)


# The first frame's message also holds the samples this long before it (viewer context).
LEAD_IN_NS = 500_000_000


@dataclass
class CameraStream:
    side: str
    video_path: Path
    video_index: np.ndarray  # per grid frame: this camera's video frame shown at it
    t_of_video: dict[int, int]  # video frame -> own exposure time, for the usable ones


def _video_events(cam: CameraStream, grid_t: np.ndarray, start: int, stop: int) -> Iterator[Event]:
    shown = {int(cam.video_index[k]): int(grid_t[k]) for k in range(start, stop)}
    first, last = min(shown), max(shown)
    with H264Passthrough(cam.video_path) as video:
        t_prev = None
        for frame in video.frames(first, last + 1):
            decode_only = frame.lead_in or frame.index not in shown
            if not decode_only:
                t = shown[frame.index]
            else:
                # Never at a frame's time: a reader tells frames from decode-only messages by it.
                t_video = cam.t_of_video.get(frame.index)
                if t_video is not None:
                    t = t_video
                else:
                    t = t_prev + 1 if t_prev is not None else shown[first] - (first - frame.index)
                if t_prev is not None:
                    t = max(t, t_prev + 1)
            t_prev = t
            yield (
                t,
                -1 if decode_only else 0,
                partial(
                    EpisodeWriter.add_video_frame,
                    side=cam.side,
                    t_ns=t,
                    data=frame.data,
                    keyframe=frame.keyframe,
                    decode_only=decode_only,
                ),
            )


def _jpeg_events(
    cam: CameraStream, grid_t: np.ndarray, start: int, stop: int, quality: int
) -> Iterator[Event]:
    shown = {int(cam.video_index[k]): int(grid_t[k]) for k in range(start, stop)}
    with H264Passthrough(cam.video_path, decode="rgb") as video:
        for index, image in video.decoded(min(shown), max(shown) + 1):
            if index in shown:
                t, data = shown[index], encode_jpeg(image, quality)
                yield t, 0, partial(EpisodeWriter.add_jpeg, side=cam.side, t_ns=t, jpeg_bytes=data)


def _frame_events(arms: dict[str, ArmTrack], grid_t, start, stop, intrinsics) -> Iterator[Event]:
    t0 = int(grid_t[start])
    for side in arms:
        yield (
            t0,
            1,
            partial(EpisodeWriter.add_calibration, side=side, t_ns=t0, intrinsics=intrinsics[side]),
        )
    # Positions and quaternions of the whole episode at once (see mcap_writer.Pose).
    tracker = {s: pos_quat_xyzw_from_T(a.T_world_tracker[start:stop]) for s, a in arms.items()}
    tcp = {s: pos_quat_xyzw_from_T(a.T_world_tcp[start:stop]) for s, a in arms.items()}
    for k in range(start, stop):
        t = int(grid_t[k])

        def write(w: EpisodeWriter, k=k, t=t) -> None:
            tf: dict[str, tuple[str, Pose]] = {}
            i = k - start
            for side, arm in arms.items():
                p, q = tracker[side]
                tf[M.tracker_frame(side)] = (M.WORLD_FRAME, (p[i], q[i]))
                if k == start:
                    tf[M.tcp_frame(side)] = (M.tracker_frame(side), arm.T_tracker_tcp)
                    tf[M.camera_frame(side)] = (M.tracker_frame(side), arm.T_tracker_camera)
            w.add_transforms(t, tf)
            for side, arm in arms.items():
                w.add_tcp_pose(side, t, (tcp[side][0][i], tcp[side][1][i]))
                w.add_gripper_state(
                    side,
                    t,
                    float(np.nan_to_num(arm.width_m[k])),
                    bool(arm.width_valid[k]),
                    float(min(arm.width_gap_ms[k], 1e9)),
                    arm.width_source,
                )
                rejected = int(arm.rejected_before[k] - arm.rejected_before[max(k - 1, start)])
                w.add_tracking_quality(
                    side,
                    t,
                    valid=bool(arm.pose_valid[k]),
                    tracking_result=200 if arm.pose_valid[k] else 0,
                    gap_ms=float(min(arm.pose_gap_ms[k], 1e9)),
                    position_covariance=np.nan_to_num(arm.pos_cov[k]),
                    orientation_covariance=np.nan_to_num(arm.rot_cov[k]),
                    outlier_rejected=rejected > 0,
                    rejected_outliers=rejected,
                )
                d = arm.decisions
                if d is not None:
                    sl = d.since(int(grid_t[k - 1]) if k > start else None, t)
                    w.add_fusion_decisions(
                        side,
                        t,
                        sample_t_ns=d.t_ns[sl],
                        reason=d.reason[sl],
                        T_world_tracker=d.T_world_tracker[sl],
                        orientation_xyzw=d.orientation_xyzw[sl],
                        T_universe_world=d.T_universe_world[k],
                        unsupported=bool(d.unsupported[k]),
                    )

        yield t, 2, write


@dataclass(frozen=True)
class EpisodeContent:
    """What one episode MCAP holds: frames ``start..stop-1`` of the session's frame grid."""

    episode_id: str
    episode_index: int
    grid_t: np.ndarray  # (N,) int64 ns: the session's frame times
    start: int
    stop: int  # exclusive
    cameras: list[CameraStream]
    arms: dict[str, ArmTrack]
    metadata: dict[str, dict]  # MCAP metadata records, by name
    logs: list[tuple[int, str, str]]  # (t_ns, level, message)


@dataclass(frozen=True)
class ImageEncoding:
    codec: str = "video"  # "video" (H.264 passed through) or "jpeg"
    jpeg_quality: int = 90


def write_episode(
    path: Path,
    content: EpisodeContent,
    *,
    session_doc: dict,
    session_json: bytes,
    encoding: ImageEncoding = ImageEncoding(),
) -> Path:
    """Write ``content`` as one episode MCAP at ``path`` (atomically), the session's
    ``session_doc`` attached as ``session_json``."""
    c = content
    grid_t, start, stop = c.grid_t, c.start, c.stop
    intrinsics = {cam["side"]: cam["intrinsics"] for cam in session_doc["cameras"]}
    streams = [_frame_events(c.arms, grid_t, start, stop, intrinsics)]
    for cam in c.cameras:
        if encoding.codec == "jpeg":
            streams.append(_jpeg_events(cam, grid_t, start, stop, encoding.jpeg_quality))
        else:
            streams.append(_video_events(cam, grid_t, start, stop))
    # Keys (time, kind, stream, n) never tie, so the write callables are never compared.
    keyed = [
        (((t, order, i, n), fn) for n, (t, order, fn) in enumerate(stream))
        for i, stream in enumerate(streams)
    ]
    with EpisodeWriter(
        path,
        session_doc,
        c.episode_id,
        session_json=session_json,
        metadata=c.metadata,
        episode_index=c.episode_index,
    ) as writer:
        for t, level, message in c.logs:
            writer.add_log(int(t), level, message)
        for _, fn in heapq.merge(*keyed, key=lambda e: e[0]):
            fn(writer)
    return path
