"""Write one episode MCAP in format v1 (``schemas/mcap_episode_v1.md``), atomically.

Conventions, stated once:

- Times are int64 ns, the frame's exposure time on the host clock; every message gets
  ``log_time == publish_time ==`` its ``timestamp`` field. Messages must come in non-decreasing
  time order (the writer refuses one that goes back), except logs: :meth:`EpisodeWriter.add_log`
  buffers them and writes each when the stream reaches its time, so notes may be added early.
- Poses are 4x4 ``T_parent_child`` (``schemas/poses.py``); quaternions go out as Foxglove's
  ``x, y, z, w``.
- Frame ``k`` is the ``k``-th message on the frame camera's topic (the right camera's when the
  episode has one). Video messages written with ``decode_only=True`` (the lead-in from the
  keyframe before the episode start, see :mod:`umi_ingest.camera.video`, or a second camera's frames that
  pairing dropped but the stream needs) are not frames: they are excluded from counts and checks,
  and their number is recorded as ``umi.session`` ``video_decode_only.{camera}``.
- With ``strict`` (the default) closing checks the format's promise that every per-frame topic
  has exactly one message per frame, at the frame's time, and fails otherwise.
- The file is written as ``NAME.mcap.tmp`` and renamed to ``NAME.mcap`` only after the summary and
  footer are on disk, so a ``*.mcap`` is always whole; any exception inside the ``with`` block
  (or :meth:`EpisodeWriter.abort`) removes the temporary file and leaves no ``.mcap``.
"""

from __future__ import annotations

import heapq
import itertools
import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.writer import CompressionType
from mcap_protobuf.writer import Writer
from scipy.spatial.transform import Rotation

from schemas import mcap_format as M
from schemas.atomic import AtomicFile
from schemas.intrinsics import Intrinsics, metadata_key
from schemas.versioning import EPISODE_MCAP, software_version
from umi_ingest.camera.video import nal_unit_types

__all__ = [
    "EpisodeWriter",
    "LOG_LEVELS",
    "best_compression",
    "orientations_xyzw",
    "tmp_path_for",
]

LOG_LEVELS = {"debug": Log.DEBUG, "info": Log.INFO, "warning": Log.WARNING, "error": Log.ERROR}
LOG_NAME = "umi.ingest"
_SOURCES = {
    "finger_tags": M.GripperState.SOURCE_FINGER_TAGS,
    "encoder": M.GripperState.SOURCE_ENCODER,
}
_PER_FRAME_KINDS = ("tcp_pose", "gripper", "tracking", "fusion")
_KEYFRAME_NALS = {5, 7, 8}  # H.264 IDR slice, SPS, PPS


def best_compression() -> CompressionType:
    """zstd (the format's choice) when its codec is installed, else lz4, else none."""
    for name, kind in (("zstandard", CompressionType.ZSTD), ("lz4", CompressionType.LZ4)):
        try:
            __import__(name)
            return kind
        except ImportError:
            continue
    return CompressionType.NONE


def tmp_path_for(path: str | os.PathLike) -> Path:
    """Where an episode is written before it is complete: ``x.mcap`` -> ``x.mcap.tmp``."""
    return Path(path).with_suffix(".mcap.tmp")


def _stamp(msg, t_ns: int):
    msg.timestamp.FromNanoseconds(t_ns)
    return msg


# A pose as the writer takes it: a 4x4 ``T_parent_child``, or ``(position (3,), quaternion (4,)
# x, y, z, w)`` converted beforehand (one scipy call for a whole episode's poses costs what a
# few single ones do: ``schemas.poses.pos_quat_xyzw_from_T``).
Pose = np.ndarray | tuple[np.ndarray, np.ndarray]


def _set_pose(position, orientation, pose: Pose) -> None:
    if isinstance(pose, tuple):
        p, q = (np.asarray(v, dtype=np.float64) for v in pose)
        if (
            p.shape != (3,)
            or q.shape != (4,)
            or not (np.isfinite(p).all() and np.isfinite(q).all())
        ):
            raise ValueError(f"expected a finite position (3,) and quaternion (4,), got {p} {q}")
    else:
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"expected a finite 4x4 pose, got shape {T.shape}")
        p, q = T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    position.x, position.y, position.z = p.tolist()
    orientation.x, orientation.y, orientation.z, orientation.w = q.tolist()


def orientations_xyzw(T: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions (x, y, z, w) of ``(n, 4, 4)`` poses, NaN rows where a pose is not finite."""
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    quat = np.full((len(T), 4), np.nan)
    ok = np.isfinite(T).all(axis=(1, 2))
    if ok.any():
        quat[ok] = Rotation.from_matrix(T[ok, :3, :3]).as_quat()
    return quat


class EpisodeWriter:
    """Context manager writing one episode; see the module docstring for the rules.

    ``session_doc``: the raw session's ``session.json`` as a dict (metadata comes from it);
    ``session_json``: its exact bytes for the attachment (when None, ``session_doc`` is serialised,
    which is not byte for byte). ``metadata``: ``{record name: {key: value}}`` added to or
    overriding what the writer fills in itself (values go through ``mcap_format.metadata_strings``);
    more can be given later with :meth:`set_metadata`. ``episode_index`` defaults to the number in
    ``episode_id`` (``..._ep0003`` -> 3).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        session_doc: Mapping,
        episode_id: str,
        *,
        session_json: bytes | None = None,
        metadata: Mapping[str, Mapping[str, object]] | None = None,
        episode_index: int | None = None,
        compression: CompressionType | None = None,
        chunk_size: int = 1024 * 1024,
        strict: bool = True,
    ):
        self.path = Path(path)
        self.tmp_path = tmp_path_for(self.path)
        self.session_doc = session_doc
        self.episode_id = episode_id
        if episode_index is None:
            m = re.search(r"_ep(\d+)$", episode_id)
            if m is None:
                raise ValueError(
                    f"episode_id {episode_id!r} has no _epNNNN suffix; pass episode_index"
                )
            episode_index = int(m.group(1))
        self.episode_index = episode_index
        self.session_json = (
            session_json
            if session_json is not None
            else json.dumps(session_doc, indent=2).encode("utf-8")
        )
        self.strict = strict
        self._metadata: dict[str, dict[str, object]] = {name: {} for name in M.METADATA_NAMES}
        for name, values in (metadata or {}).items():
            self.set_metadata(name, values)
        self._compression = best_compression() if compression is None else compression
        self._chunk_size = chunk_size
        self._file: AtomicFile | None = None
        self._writer: Writer | None = None
        self._last_t: int | None = None
        self._logs: list[tuple[int, int, Log]] = []  # heap of (t, order, message)
        self._log_order = itertools.count()
        self._times: dict[str, list[int]] = {}  # per-frame topic -> times of its frame messages
        self._decode_only: dict[str, int] = {}  # camera topic -> messages that are not frames
        self._started_video: set[str] = set()
        self._closed = False

    # --- lifetime ---------------------------------------------------------------------------

    def __enter__(self) -> EpisodeWriter:
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = AtomicFile(self.path, tmp=self.tmp_path)  # committed or aborted by close()
        self._writer = Writer(
            self._file.file,
            chunk_size=self._chunk_size,
            compression=self._compression,
            profile=M.PROFILE,
        )

    def close(self) -> None:
        """Write pending logs, metadata, the attachment and the summary; then rename into place."""
        if self._closed:
            return
        try:
            writer, file = self._require_open()
            self._flush_logs(None)
            frames = self._frame_times()
            if self.strict:
                self._check_frames(frames)
            t0 = frames[0]
            for name, values in self._auto_metadata(frames).items():
                writer.add_metadata(name, M.metadata_strings(values))
            writer.add_attachment(
                create_time=t0,
                log_time=t0,
                name=M.SESSION_ATTACHMENT,
                media_type=M.SESSION_ATTACHMENT_MEDIA_TYPE,
                data=self.session_json,
            )
            writer.finish()
            file.commit()  # fsynced, renamed, folder fsynced
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def abort(self) -> None:
        """Drop everything written: no ``.mcap``, no ``.tmp``."""
        self._closed = True
        if self._file is not None:
            self._file.abort()
        self.tmp_path.unlink(missing_ok=True)

    def _require_open(self) -> tuple[Writer, AtomicFile]:
        if self._writer is None or self._file is None or self._closed:
            raise RuntimeError(f"{self.path}: the writer is not open (use it as a context manager)")
        return self._writer, self._file

    # --- messages ---------------------------------------------------------------------------

    def _write(self, topic: str, msg, t_ns: int, frame: bool = True) -> None:
        writer, _ = self._require_open()
        t_ns = int(t_ns)
        self._flush_logs(t_ns)
        self._check_time(topic, t_ns)
        writer.write_message(topic, msg, log_time=t_ns, publish_time=t_ns)
        if frame and topic != M.LOG_TOPIC and not topic.endswith("/calibration"):
            self._times.setdefault(topic, []).append(t_ns)

    def _check_time(self, topic: str, t_ns: int) -> None:
        if self._last_t is not None and t_ns < self._last_t:
            raise ValueError(
                f"{self.path}: message on {topic} at {t_ns} ns is earlier than the last one "
                f"written ({self._last_t} ns); messages must come in time order"
            )
        self._last_t = t_ns

    def add_video_frame(
        self, side: str, t_ns: int, data: bytes, keyframe: bool, *, decode_only: bool = False
    ) -> None:
        """One H.264 Annex B access unit on ``/{side}_camera/video``; a stream must start at a
        keyframe (carrying SPS/PPS, as :mod:`umi_ingest.camera.video` delivers it)."""
        topic = M.topic(side, "video")
        self._one_camera_kind(side, "video")
        if topic not in self._started_video:
            if not keyframe:
                raise ValueError(f"{topic}: the first video message must be a keyframe")
            self._started_video.add(topic)
        if keyframe and not _KEYFRAME_NALS <= set(nal_unit_types(data)):
            raise ValueError(f"{topic} at {t_ns} ns: a keyframe must carry SPS, PPS and an IDR")
        msg = _stamp(CompressedVideo(frame_id=M.camera_frame(side), format="h264"), t_ns)
        msg.data = bytes(data)
        self._write(topic, msg, t_ns, frame=not decode_only)
        if decode_only:
            self._decode_only[topic] = self._decode_only.get(topic, 0) + 1

    def add_jpeg(self, side: str, t_ns: int, jpeg_bytes: bytes) -> None:
        """One JPEG on ``/{side}_camera/image`` (the alternative to video)."""
        self._one_camera_kind(side, "image")
        msg = _stamp(CompressedImage(frame_id=M.camera_frame(side), format="jpeg"), t_ns)
        msg.data = bytes(jpeg_bytes)
        self._write(M.topic(side, "image"), msg, t_ns)

    def _one_camera_kind(self, side: str, kind: str) -> None:
        other = M.topic(side, "image" if kind == "video" else "video")
        if other in self._times or other in self._decode_only:
            raise ValueError(f"{side} camera already has {other}: a camera has video or image")

    def add_calibration(self, side: str, t_ns: int, intrinsics: Mapping) -> None:
        """The camera's intrinsics (a session.json ``intrinsics`` object), once, at the first frame."""
        intr = Intrinsics.from_json(intrinsics, f"{side} camera intrinsics")
        fx, fy, cx, cy = intr.fx, intr.fy, intr.cx, intr.cy
        model, d = intr.distortion_model, list(intr.distortion)
        if model == "fisheye":
            model = "kannala_brandt"
        elif model == "none":
            model, d = "plumb_bob", [0.0] * 5
        msg = _stamp(
            CameraCalibration(
                frame_id=M.camera_frame(side),
                width=intr.width,
                height=intr.height,
                distortion_model=model,
            ),
            t_ns,
        )
        msg.D.extend(d)
        msg.K.extend([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
        msg.R.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
        msg.P.extend([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
        self._write(M.topic(side, "calibration"), msg, t_ns, frame=False)

    def add_transforms(self, t_ns: int, transforms: Mapping[str, tuple[str, Pose]]) -> None:
        """One ``/tf`` message: ``{child_frame: (parent_frame, T_parent_child)}`` (see ``Pose``)."""
        msg = FrameTransforms()
        for child, (parent, T) in transforms.items():
            unknown = {child, parent} - set(M.FRAMES)
            if unknown:
                raise ValueError(f"unknown frame(s) {sorted(unknown)}; the format's: {M.FRAMES}")
            tf = _stamp(msg.transforms.add(), t_ns)
            tf.parent_frame_id, tf.child_frame_id = parent, child
            _set_pose(tf.translation, tf.rotation, T)
        self._write(M.TF_TOPIC, msg, t_ns)

    def add_tcp_pose(self, side: str, t_ns: int, T_world_tcp: Pose) -> None:
        msg = _stamp(PoseInFrame(frame_id=M.WORLD_FRAME), t_ns)
        _set_pose(msg.pose.position, msg.pose.orientation, T_world_tcp)
        self._write(M.topic(side, "tcp_pose"), msg, t_ns)

    def add_gripper_state(
        self, side: str, t_ns: int, width_m: float, valid: bool, gap_ms: float, source: int | str
    ) -> None:
        """``source``: ``umi.GripperState.Source`` or ``"finger_tags"`` / ``"encoder"``."""
        if isinstance(source, str):
            source = _SOURCES[source]
        msg = _stamp(M.GripperState(frame_id=M.tcp_frame(side)), t_ns)
        msg.width_m, msg.valid, msg.gap_ms = float(width_m), bool(valid), float(gap_ms)
        msg.source = int(source)
        self._write(M.topic(side, "gripper"), msg, t_ns)

    def add_tracking_quality(
        self,
        side: str,
        t_ns: int,
        *,
        valid: bool,
        tracking_result: int,
        gap_ms: float,
        position_covariance: Sequence[float] | np.ndarray | None = None,
        orientation_covariance: Sequence[float] | np.ndarray | None = None,
        outlier_rejected: bool = False,
        rejected_outliers: int = 0,
        tracker_serial: str | None = None,
    ) -> None:
        """Covariances are 3x3 (or 9 values, row-major); ``tracker_serial`` defaults to the
        session's ``{side}_gripper`` tracker."""
        msg = _stamp(M.TrackingQuality(frame_id=M.tracker_frame(side)), t_ns)
        msg.valid, msg.tracking_result, msg.gap_ms = (
            bool(valid),
            int(tracking_result),
            float(gap_ms),
        )
        for field, cov in (
            (msg.position_covariance, position_covariance),
            (msg.orientation_covariance, orientation_covariance),
        ):
            if cov is not None:
                cov = np.asarray(cov, dtype=np.float64).ravel()
                if cov.shape != (9,):
                    raise ValueError(f"a covariance needs 9 values, got {cov.shape}")
                field.extend(cov.tolist())
        msg.outlier_rejected, msg.rejected_outliers = bool(outlier_rejected), int(rejected_outliers)
        serial = tracker_serial if tracker_serial is not None else self._tracker(side).get("serial")
        msg.tracker_serial = serial or ""
        self._write(M.topic(side, "tracking"), msg, t_ns)

    def add_fusion_decisions(
        self,
        side: str,
        t_ns: int,
        *,
        sample_t_ns: np.ndarray,
        reason: np.ndarray,
        T_world_tracker: np.ndarray,
        T_universe_world: np.ndarray,
        unsupported: bool = False,
        orientation_xyzw: np.ndarray | None = None,
    ) -> None:
        """The fusion's decision on the raw samples since the previous frame (format 1.1):
        ``sample_t_ns`` ``(n,)``, ``reason`` ``(n,)`` Reject flags, ``T_world_tracker`` ``(n, 4, 4)``
        the raw poses in the world (NaN where none), ``T_universe_world`` ``(4, 4)``;
        ``orientation_xyzw``: :func:`orientations_xyzw` of ``T_world_tracker`` when the caller
        has it already (converted for many frames at once)."""
        msg = _stamp(M.FusionDecisions(frame_id=M.tracker_frame(side)), t_ns)
        T = np.asarray(T_world_tracker, dtype=np.float64).reshape(-1, 4, 4)
        msg.sample_time_ns.extend(np.asarray(sample_t_ns, dtype=np.int64).tolist())
        msg.reason.extend(np.asarray(reason, dtype=np.int64).tolist())
        msg.position.extend(T[:, :3, 3].ravel().tolist())
        quat = orientations_xyzw(T) if orientation_xyzw is None else orientation_xyzw
        if quat.shape != (len(T), 4):
            raise ValueError(f"{len(T)} poses, but orientations of shape {quat.shape}")
        msg.orientation.extend(np.asarray(quat, dtype=np.float64).ravel().tolist())
        msg.universe_to_world.extend(
            np.asarray(T_universe_world, dtype=np.float64).ravel().tolist()
        )
        msg.unsupported = bool(unsupported)
        self._write(M.topic(side, "fusion"), msg, t_ns)

    def add_log(self, t_ns: int, level: int | str, message: str, name: str = LOG_NAME) -> None:
        """An ingest note at ``t_ns`` (buffered until the stream reaches it); ``level`` is a
        ``foxglove.Log.Level`` or ``"debug"``, ``"info"``, ``"warning"``, ``"error"``."""
        if isinstance(level, str):
            level = LOG_LEVELS[level.lower()]
        t_ns = int(t_ns)
        if self._last_t is not None and t_ns < self._last_t:
            raise ValueError(
                f"{self.path}: log at {t_ns} ns is earlier than the last message written "
                f"({self._last_t} ns)"
            )
        msg = _stamp(Log(level=Log.Level.ValueType(int(level)), message=message, name=name), t_ns)
        heapq.heappush(self._logs, (t_ns, next(self._log_order), msg))

    def _flush_logs(self, until_ns: int | None) -> None:
        while self._logs and (until_ns is None or self._logs[0][0] <= until_ns):
            t_ns, _, msg = heapq.heappop(self._logs)
            self._check_time(M.LOG_TOPIC, t_ns)
            writer, _ = self._require_open()
            writer.write_message(M.LOG_TOPIC, msg, log_time=t_ns, publish_time=t_ns)

    # --- metadata ---------------------------------------------------------------------------

    def set_metadata(self, name: str, values: Mapping[str, object]) -> None:
        """Add keys to one of the five records (``umi.qc``, ``umi.clock``, ...), before closing."""
        if name not in M.METADATA_NAMES:
            raise ValueError(
                f"unknown metadata record {name!r}; expected one of {M.METADATA_NAMES}"
            )
        self._metadata[name].update(values)

    def _tracker(self, side: str) -> dict:
        for tr in self.session_doc.get("trackers", []):
            if tr.get("role") == f"{side}_gripper":
                return tr
        return {}

    def _camera(self, side: str) -> dict:
        for cam in self.session_doc.get("cameras", []):
            if cam.get("side") == side:
                return cam
        return {}

    def _arms(self) -> list[str]:
        topics = set(self._times) | set(self._decode_only)
        return [
            s
            for s in M.SIDES
            if any(M.topic(s, k) in topics for k in ("video", "image", *_PER_FRAME_KINDS))
        ]

    def _frame_topic(self) -> str:
        for side in self._arms():
            for kind in ("video", "image"):
                if M.topic(side, kind) in self._times:
                    return M.topic(side, kind)
        for side in self._arms():
            if M.topic(side, "tcp_pose") in self._times:
                return M.topic(side, "tcp_pose")
        raise ValueError(f"{self.path}: the episode has no frames (no camera or pose messages)")

    def _frame_times(self) -> list[int]:
        return self._times[self._frame_topic()]

    def _check_frames(self, frames: list[int]) -> None:
        problems = []
        for topic, times in self._times.items():
            if times != frames:
                problems.append(
                    f"{topic} has {len(times)} frame messages, the frame topic "
                    f"{self._frame_topic()} {len(frames)}"
                    + ("" if len(times) != len(frames) else " (at other times)")
                )
        if problems:
            raise ValueError(
                f"{self.path}: every per-frame topic needs one message per frame at the frame's "
                "time: " + "; ".join(problems)
            )

    def _auto_metadata(self, frames: list[int]) -> dict[str, dict[str, object]]:
        doc, arms = self.session_doc, self._arms()
        task = doc.get("task", {})
        session = {
            "session_id": doc.get("session_id", ""),
            "episode_id": self.episode_id,
            "episode_index": self.episode_index,
            "arms": ",".join(arms),
            "frame_count": len(frames),
            "t_start_ns": frames[0],
            "t_end_ns": frames[-1],
            "task_id": task.get("task_id", ""),
        }
        for key, value in (
            ("task_brief", task.get("brief")),
            ("task_family", task.get("family")),
            ("site", doc.get("site")),
            ("collector_id", doc.get("collector_id")),
            ("recorded_at_utc", doc.get("recorded_at_utc")),
        ):
            if value is not None:
                session[key] = value
        for topic, n in self._decode_only.items():
            session[f"video_decode_only.{topic.split('/')[1]}"] = n

        reference = [t for t in doc.get("trackers", []) if t.get("role") == "static_reference"]
        calibration: dict[str, object] = {
            "world_frame": (
                f"static_reference:{reference[0]['serial']}" if reference else "openvr_universe"
            )
        }
        clock: dict[str, object] = {}
        offsets = doc.get("clock_offsets") or {}
        for side in arms:
            tracker = self._tracker(side)
            ext = tracker.get("extrinsics", {})
            if tracker:
                calibration[f"{side}.tracker_serial"] = tracker["serial"]
            for key in ("T_tracker_tcp", "T_tracker_camera", "calibration_hash"):
                if key in ext:
                    calibration[f"{side}.{key}"] = ext[key]
            for key in ("residual_mm", "residual_deg"):
                if ext.get(key) is not None:
                    calibration[f"{side}.{key}"] = ext[key]
            cam = self._camera(side)
            if cam:
                calibration[metadata_key(cam["name"])] = cam["intrinsics"]
                known = offsets.get(cam["name"])
                if known:  # a calibrated offset; the ingest's estimate, when given, overrides it
                    clock[f"{cam['name']}.offset_ns"] = known["offset_ns"]
                    if "drift_ppm" in known:
                        clock[f"{cam['name']}.drift_ppm"] = known["drift_ppm"]
                    clock[f"{cam['name']}.source"] = known.get("source", "calibrated")
        software = {
            "software": M.SOFTWARE_NAME,
            "software_version": software_version(),
            "schema_version": EPISODE_MCAP,
            "session_schema_version": str(doc.get("schema_version", "")),
        }
        qc = {"frames": len(frames), "flags": []}
        auto = {
            M.META_SESSION: session,
            M.META_CALIBRATION: calibration,
            M.META_CLOCK: clock,
            M.META_SOFTWARE: software,
            M.META_QC: qc,
        }
        out = {name: {**auto[name], **self._metadata[name]} for name in M.METADATA_NAMES}
        for name, keys in M.METADATA_REQUIRED_KEYS.items():
            missing = [k for k in keys if k not in out[name]]
            if missing:
                raise ValueError(f"{self.path}: metadata {name} lacks {missing}")
        return out
