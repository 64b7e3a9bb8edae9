"""One camera of a session: which frames to measure, the offset to use, per-frame times."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.raw_logs import CameraTimestamps, TrackerLog, read_timestamps_csv, read_tracker_log
from schemas.session import load_session
from umi_ingest.clock._units import MS, SECOND
from umi_ingest.clock.device import ClockMap, device_to_host
from umi_ingest.clock.image_motion import DEFAULT_EXCLUDE_BOTTOM, camera_rotation_rate
from umi_ingest.clock.offset import (
    DEFAULT_SEARCH_MS,
    DriftEstimate,
    OffsetEstimate,
    estimate_drift,
    estimate_offset,
)
from umi_ingest.clock.tracker_motion import PoseTrack, tracker_camera_poses

SOURCE_ESTIMATED = "estimated"
SOURCE_SESSION_JSON = "session.json"
SOURCE_ARGUMENT = "--offset-ms"
# Image motion (optical flow) is measured on at most this many frames, the windows where the
# tracker moves most: 20 s at 30 Hz. benchmarks/clock.py --minutes 1 (7 seeds x 2 cameras):
# max |error| 0.91 ms, median 0.31 ms, none confidently wrong; 900 frames gave 0.42 / 0.26 ms
# for half as much optical flow again (in a one-minute session, a third of ingest's own work).
MAX_MOTION_FRAMES = 600


def select_motion_frames(
    t_frame_ns: np.ndarray,
    poses: PoseTrack,
    *,
    valid=None,
    max_frames: int = MAX_MOTION_FRAMES,
    window_s: float = 4.0,
    distance_m: float = 0.3,
    spread: int = 5,
) -> np.ndarray:
    """bool per frame: the ``valid`` ones (default all) when there are at most ``max_frames``,
    else whole windows of ``window_s`` with the most motion by the tracker, up to ``max_frames``:
    first the best window of each of ``spread`` equal parts of the session (so that a drift of
    the offset stays measurable), then the best of the rest. Motion is ``|omega|^2 + (|v| /
    distance_m)^2``: translation counts as the image motion it makes at a typical distance to
    the table."""
    t = np.asarray(t_frame_ns, dtype=np.int64)
    n = len(t)
    valid = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid.sum() <= max_frames or len(poses) < 2:
        return valid.copy()
    t = np.where(valid, t, t[valid].min())
    rate = poses.rotation_rate()
    speed = np.linalg.norm(np.diff(poses.p, axis=0), axis=1) / (poses.step_ns * 1e-9)
    motion = np.nan_to_num(np.sum(rate.omega**2, axis=1) + (speed / distance_m) ** 2)
    energy = np.r_[0.0, np.cumsum(motion)]
    edges = np.arange(t.min(), t.max() + window_s * SECOND, window_s * SECOND)
    lo = np.searchsorted(rate.t_ns, edges[:-1])
    hi = np.searchsorted(rate.t_ns, edges[1:])
    score = (energy[hi] - energy[lo]) / np.maximum(hi - lo, 1)
    parts = np.array_split(np.arange(len(score)), max(1, min(spread, len(score))))
    firsts = [int(p[np.argmax(score[p])]) for p in parts if len(p)]
    rest = [int(k) for k in np.argsort(-score, kind="stable") if k not in set(firsts)]
    select = np.zeros(n, dtype=bool)
    for k in firsts + rest:
        inside = valid & (t >= edges[k]) & (t < edges[k + 1])
        if select.sum() + inside.sum() > max_frames:
            continue
        select |= inside
    return select


@dataclass(frozen=True, eq=False)
class ClockAlignment:
    """The clock alignment of one camera: the offset used, where it came from, per-frame times.

    Per-frame arrays follow the timestamps file's rows; ``frame_index`` maps each to its video
    frame. ``t_exposure_host_ns = t_arrival_host_ns - offset_ns`` (minus ``offset drift`` times the
    time since ``drift.t_ref_ns`` when that drift is significant). ``estimate`` is None when an
    override made estimation unnecessary.
    """

    camera_name: str
    source: str  # SOURCE_ESTIMATED | SOURCE_SESSION_JSON | SOURCE_ARGUMENT
    offset_ns: int
    estimate: OffsetEstimate | None
    drift: DriftEstimate | None
    clock: ClockMap
    frame_index: np.ndarray  # int64 (N,)
    t_arrival_host_ns: np.ndarray  # int64 (N,)
    t_exposure_host_ns: np.ndarray  # int64 (N,)
    n_frames_used: int = 0  # frames whose image motion was measured
    calibrated: dict | None = None  # the session.json clock_offsets entry, if any

    @property
    def offset_ms(self) -> float:
        return self.offset_ns / MS

    @property
    def confidence(self) -> float:
        """1 for an override; the estimate's otherwise."""
        if self.source != SOURCE_ESTIMATED:
            return 1.0
        return self.estimate.confidence if self.estimate is not None else 0.0

    def to_dict(self) -> dict:
        """A JSON-ready summary (no per-frame arrays), for ingest reports and episode metadata."""
        return {
            "camera": self.camera_name,
            "offset_ns": self.offset_ns,
            "offset_ms": self.offset_ms,
            "source": self.source,
            "confidence": self.confidence,
            "estimate": self.estimate.to_dict() if self.estimate else None,
            "offset_drift": self.drift.to_dict() if self.drift else None,
            "device_clock": self.clock.to_dict(),
            "n_frames": int(len(self.frame_index)),
            "n_frames_used": self.n_frames_used,
            "calibrated": self.calibrated,
        }


def align_session(
    session_dir: str | os.PathLike,
    camera_name: str,
    *,
    override_offset_ms: float | None = None,
    frames: Iterable[np.ndarray] | None = None,
    search_ms: tuple[float, float] = DEFAULT_SEARCH_MS,
    max_frames: int = MAX_MOTION_FRAMES,
    exclude_bottom: float = DEFAULT_EXCLUDE_BOTTOM,
    estimate_when_overridden: bool = False,
) -> ClockAlignment:
    """Align one camera of a session to its gripper's tracker.

    Reads ``session.json`` (validated), the camera's timestamps and the tracker whose role is the
    camera side's gripper. The offset is, in order of precedence: ``override_offset_ms``
    (``--offset-ms``), the camera's ``clock_offsets`` entry in session.json, or the estimate. With
    an override nothing is decoded unless ``estimate_when_overridden`` (to report the estimate
    next to it). ``frames``: the video's frames already decoded (grayscale, in video order, any
    size; e.g. what ingest decodes once for everything); otherwise the video is decoded here.
    A calibrated ``drift_ppm`` in session.json is reported in ``calibrated``, not applied: the
    device clock's drift is measured from the timestamps themselves.

    Raises what :func:`~schemas.session.load_session` raises for a bad session.json, ``KeyError``
    for an unknown camera or a side without a gripper tracker, and ``av.FFmpegError`` when the
    video (decoded here) cannot be opened; a truncated video is used as far as it decodes.
    """
    session_dir = Path(session_dir)
    doc = load_session(session_dir)
    cams = {c["name"]: c for c in doc["cameras"]}
    if camera_name not in cams:
        raise KeyError(f"{session_dir}: no camera named {camera_name!r} (have {sorted(cams)})")
    cam = cams[camera_name]
    ts = read_timestamps_csv(session_dir / cam["timestamps_file"])
    return align_camera(
        session_dir,
        doc,
        cam,
        ts,
        None,
        override_offset_ms=override_offset_ms,
        frames=frames,
        search_ms=search_ms,
        max_frames=max_frames,
        exclude_bottom=exclude_bottom,
        estimate_when_overridden=estimate_when_overridden,
    )


def align_camera(
    session_dir: Path,
    doc: dict,
    cam: dict,
    ts: CameraTimestamps,
    tracker_log: TrackerLog | None,
    *,
    override_offset_ms: float | None = None,
    frames: Iterable[np.ndarray] | None = None,
    search_ms: tuple[float, float] = DEFAULT_SEARCH_MS,
    max_frames: int = MAX_MOTION_FRAMES,
    exclude_bottom: float = DEFAULT_EXCLUDE_BOTTOM,
    estimate_when_overridden: bool = False,
) -> ClockAlignment:
    """:func:`align_session` on what the caller has already read and validated: the session's
    ``doc``, the camera's entry ``cam``, its timestamps and its gripper tracker's log (read here,
    and only when an estimate is needed, when None)."""
    camera_name = cam["name"]
    clock = device_to_host(ts)
    t_arrival = clock.t_arrival_host_ns(ts.device_time_ns)
    calibrated = (doc.get("clock_offsets") or {}).get(camera_name)

    if override_offset_ms is not None:
        source, offset_ns = SOURCE_ARGUMENT, int(round(override_offset_ms * MS))
    elif calibrated is not None:
        source, offset_ns = SOURCE_SESSION_JSON, int(calibrated["offset_ns"])
    else:
        source, offset_ns = SOURCE_ESTIMATED, 0

    estimate = drift = None
    n_used = 0
    if source == SOURCE_ESTIMATED or estimate_when_overridden:
        tracker = _gripper_tracker(session_dir, doc, cam)
        if tracker_log is None:
            tracker_log = read_tracker_log(
                session_dir / tracker["pose_log"], tracker["pose_format"]
            )
        T_tracker_camera = np.asarray(tracker["extrinsics"]["T_tracker_camera"], dtype=np.float64)
        poses = tracker_camera_poses(
            tracker_log.host_time_ns, tracker_log.T, tracker_log.trustworthy, T_tracker_camera
        )
        trk = poses.rotation_rate()
        image, n_used = _image_motion(
            session_dir,
            cam,
            ts,
            t_arrival,
            poses,
            frames=frames,
            max_frames=max_frames,
            exclude_bottom=exclude_bottom,
        )
        estimate = estimate_offset(
            image.t_ns,
            image.omega,
            trk.t_ns,
            trk.omega,
            search_ms,
            cam_dt_ns=image.dt_ns,
            cam_translation=image.translation,
            cam_normal=image.normal,
            trk_poses=poses,
        )
        if estimate.confidence > 0:
            drift = estimate_drift(image, trk, estimate, trk_poses=poses)
        if source == SOURCE_ESTIMATED:
            offset_ns = estimate.offset_ns

    t_exposure = t_arrival - offset_ns
    if source == SOURCE_ESTIMATED and drift is not None and drift.significant:
        t_exposure = t_exposure - np.round(
            (t_arrival - drift.t_ref_ns) * (drift.drift_ppm * 1e-6)
        ).astype(np.int64)
    return ClockAlignment(
        camera_name=camera_name,
        source=source,
        offset_ns=offset_ns,
        estimate=estimate,
        drift=drift,
        clock=clock,
        frame_index=ts.frame_index.copy(),
        t_arrival_host_ns=t_arrival,
        t_exposure_host_ns=t_exposure,
        n_frames_used=n_used,
        calibrated=dict(calibrated) if calibrated is not None else None,
    )


def _gripper_tracker(session_dir: Path, doc: dict, cam: dict) -> dict:
    role = f"{cam['side']}_gripper"
    tracker = next((t for t in doc["trackers"] if t["role"] == role), None)
    if tracker is None:
        raise KeyError(f"{session_dir}: no tracker with role {role!r}")
    return tracker


def _image_motion(session_dir, cam, ts, t_arrival, poses, *, frames, max_frames, exclude_bottom):
    """(camera motion over the selected frames, how many frames were selected)."""
    n_video = int(ts.n_data_rows)
    t_video = np.zeros(n_video, dtype=np.int64)
    has_row = np.zeros(n_video, dtype=bool)
    rows = ts.frame_index < n_video
    t_video[ts.frame_index[rows]] = t_arrival[rows]
    has_row[ts.frame_index[rows]] = True
    has_row &= ~ts.out_of_order_frames(n_video)
    select = select_motion_frames(t_video, poses, valid=has_row, max_frames=max_frames)
    source = frames if frames is not None else session_dir / cam["video_file"]
    rate = camera_rotation_rate(
        source, cam["intrinsics"], t_video, select=select, exclude_bottom=exclude_bottom
    )
    return rate, int(select.sum())
