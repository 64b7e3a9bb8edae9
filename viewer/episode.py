"""Log one episode MCAP (format v1, ``schemas/mcap_episode_v1.md``) into a recording.

What goes where (entity paths, all under the recording root):

- ``world``: the episode's world frame (OpenVR's conventions: right-handed, +y up).
- ``world/{side}_tcp``: the fused ``T_world_tcp`` per frame (Transform3D), with axes drawn.
- ``world/{side}_camera``: ``T_world_camera = T_world_tcp @ inv(T_tracker_tcp) @ T_tracker_camera``
  per frame, and the camera's Pinhole (OpenCV optical frame, as the episode defines it).
- ``world/{side}_camera/image``: the wrist camera: ``VideoStream`` samples copied byte for byte from
  the MCAP's ``CompressedVideo`` messages (H.264 Annex B, no re-encode; decode-only messages
  included, at their own times, so every frame decodes), or ``EncodedImage`` for JPEG topics.
- ``world/{side}_trajectory``: the TCP path as line strips, green where the pose is valid, red
  where not; ``world/{side}_outliers``: TCP positions of frames whose tracker samples had an
  outlier rejected; ``world/{side}_raw_samples``: every raw sample as fusion decided it (format
  1.1; for 1.0 episodes only with the session folder, see :mod:`viewer.raw_overlay`).
- ``plots/gripper/{side}``: width (m) at frames where it is valid; ``plots/validity/{side}/*``:
  pose valid, width valid, OpenVR Running_OK, outlier rejected (0/1); ``plots/tracking/{side}/*``:
  interpolation gap (ms), position standard deviation (mm, from the covariance trace).
- ``log/ingest``: the episode's ``/log`` notes; ``log/qc``: one warning per QC flag;
  ``episode/info`` and ``episode/qc``: text documents (metadata, QC values).
- Labels, when given: see :mod:`viewer.labels`.

Video rows are on the ``time`` timeline only (decode-only messages have no frame index); every
per-frame row is on both ``time`` and ``frame``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from schemas import mcap_format as M
from schemas.episode_read import Episode, read_episode
from schemas.intrinsics import Intrinsics, IntrinsicsError
from schemas.labels import LabelsDocument
from viewer.labels import log_labels
from viewer.raw_overlay import has_fusion_decisions, log_fusion_decisions, log_raw_samples
from viewer.sink import GREEN, ORANGE, RED, Sink

__all__ = ["CameraStream", "EpisodeExtras", "read_extras", "log_episode", "camera_entity"]

RUNNING_OK = 200


def camera_entity(side: str) -> str:
    return f"world/{side}_camera"


@dataclass
class CameraStream:
    """One camera topic's messages, in file order (``log_time`` order)."""

    kind: str  # "video" | "image"
    t_ns: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    fmt: str = ""


@dataclass
class QualityExtras:
    """Per-frame fields of ``umi.TrackingQuality`` that ``read_episode`` does not return."""

    tracking_result: np.ndarray  # (n,) int, 0 where no message
    outlier_rejected: np.ndarray  # (n,) bool
    rejected_outliers: np.ndarray  # (n,) int
    position_std_mm: np.ndarray  # (n,) float, NaN where no message


@dataclass
class EpisodeExtras:
    cameras: dict[str, CameraStream]
    quality: dict[str, QualityExtras]


def read_extras(ep: Episode) -> EpisodeExtras:
    """One pass over the camera and tracking-quality topics (the video bytes stay undecoded)."""
    n = ep.n_frames
    cam_topics = {}
    for side, kind in ep.cameras.items():
        cam_topics[M.topic(side, kind)] = (side, kind)
    qual_topics = {M.topic(s, "tracking"): s for s in ep.arms}
    cameras = {side: CameraStream(kind) for side, kind in ep.cameras.items()}
    quality = {
        s: QualityExtras(
            np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, np.int64), np.full(n, np.nan)
        )
        for s in ep.arms
    }
    with M.episode_damage(ep.path), ep.path.open("rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(topics=[*cam_topics, *qual_topics]):
            topic = channel.topic
            if topic in cam_topics:
                side, kind = cam_topics[topic]
                msg = (CompressedVideo if kind == "video" else CompressedImage).FromString(
                    message.data
                )
                cam = cameras[side]
                cam.t_ns.append(message.log_time)
                cam.data.append(msg.data)
                cam.fmt = cam.fmt or msg.format
            else:
                q = M.TrackingQuality.FromString(message.data)
                k = int(np.searchsorted(ep.t_ns, message.log_time))
                if k >= n or ep.t_ns[k] != message.log_time:
                    continue  # read_episode already refused such a file
                ex = quality[qual_topics[topic]]
                ex.tracking_result[k] = q.tracking_result
                ex.outlier_rejected[k] = q.outlier_rejected
                ex.rejected_outliers[k] = q.rejected_outliers
                cov = np.asarray(q.position_covariance, dtype=np.float64)
                if cov.size == 9:
                    ex.position_std_mm[k] = 1e3 * np.sqrt(max(np.trace(cov.reshape(3, 3)), 0.0))
    return EpisodeExtras(cameras, quality)


def _transform_columns(T: np.ndarray) -> rr.ComponentColumnList:
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # scipy: x, y, z, w (Rerun's order too)
    return rr.Transform3D.columns(translation=T[:, :3, 3], quaternion=quat)


def _runs(mask: np.ndarray) -> list[tuple[int, int, bool]]:
    """Maximal runs ``[a, b)`` of equal values of a bool array."""
    if mask.size == 0:
        return []
    edges = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [mask.size]])
    return [(int(a), int(b), bool(mask[a])) for a, b in zip(starts, ends, strict=True)]


def _log_arm(sink: Sink, ep: Episode, side: str, extras: EpisodeExtras) -> None:
    arm = ep.arms[side]
    n = ep.n_frames
    frames = np.arange(n)
    finite = np.isfinite(arm.T_world_tcp).all(axis=(1, 2))
    sink.drop(f"{side} TCP pose", "no pose message at the frame", int(n - finite.sum()))
    k = frames[finite]
    T = arm.T_world_tcp[finite]
    tcp = f"world/{side}_tcp"
    sink.static(tcp, rr.TransformAxes3D(0.05))
    sink.columns(tcp, sink.frame_indexes(ep.t_ns[k], k), _transform_columns(T), k.size)

    calib = ep.metadata.get(M.META_CALIBRATION, {})
    T_tracker_tcp = M.metadata_matrix(calib, f"{side}.T_tracker_tcp")
    T_tracker_cam = M.metadata_matrix(calib, f"{side}.T_tracker_camera")
    cam = camera_entity(side)
    if T_tracker_tcp is not None and T_tracker_cam is not None:
        T_tcp_cam = np.linalg.inv(T_tracker_tcp) @ T_tracker_cam
        sink.columns(
            cam, sink.frame_indexes(ep.t_ns[k], k), _transform_columns(T @ T_tcp_cam), k.size
        )
    else:
        sink.note(
            f"{side}: no T_tracker_tcp / T_tracker_camera in umi.calibration; camera not placed"
        )

    # The trajectory: one strip per run of equal validity, each sharing its first point with the
    # previous run's last, so the path stays continuous.
    valid = arm.pose_valid[finite]
    pos = T[:, :3, 3]
    strips, colors = [], []
    for a, b, ok in _runs(valid):
        strips.append(pos[max(a - 1, 0) : b])
        colors.append(GREEN if ok else RED)
    if strips:
        sink.static(f"world/{side}_trajectory", rr.LineStrips3D(strips, colors=colors, radii=0.002))
    q = extras.quality[side]
    out = q.outlier_rejected & finite
    if out.any():
        sink.static(
            f"world/{side}_outliers",
            rr.Points3D(
                arm.T_world_tcp[out, :3, 3],
                colors=[ORANGE],
                radii=0.006,
                labels=[f"frame {i}: outlier rejected" for i in np.flatnonzero(out)],
            ),
        )

    idx = sink.frame_indexes(ep.t_ns, frames)
    wk = np.flatnonzero(np.isfinite(arm.width_m))
    sink.columns(
        f"plots/gripper/{side}",
        sink.frame_indexes(ep.t_ns[wk], wk),
        rr.Scalars.columns(scalars=arm.width_m[wk]),
        wk.size,
    )
    for name, values in (
        ("pose_valid", arm.pose_valid),
        ("width_valid", arm.width_valid),
        ("running_ok", q.tracking_result == RUNNING_OK),
        ("outlier_rejected", q.outlier_rejected),
    ):
        sink.columns(
            f"plots/validity/{side}/{name}",
            idx,
            rr.Scalars.columns(scalars=values.astype(np.float64)),
            n,
        )
    series = {"position_std_mm": q.position_std_mm}
    if arm.pose_gap_ms is not None:
        series["pose_gap_ms"] = arm.pose_gap_ms
    if arm.width_gap_ms is not None:
        series["width_gap_ms"] = arm.width_gap_ms
    for name, values in series.items():
        finite = np.flatnonzero(np.isfinite(values))
        sink.columns(
            f"plots/tracking/{side}/{name}",
            sink.frame_indexes(ep.t_ns[finite], finite),
            rr.Scalars.columns(scalars=values[finite]),
            finite.size,
        )
    # Tracking result changes as log lines: where OpenVR stopped (or resumed) Running_OK.
    changes = np.flatnonzero(np.diff(q.tracking_result, prepend=RUNNING_OK) != 0)
    if changes.size:
        sink.columns(
            "log/tracking",
            sink.frame_indexes(ep.t_ns[changes], changes),
            rr.TextLog.columns(
                text=[f"{side}: tracking result {q.tracking_result[i]}" for i in changes],
                level=["WARN" if q.tracking_result[i] != RUNNING_OK else "INFO" for i in changes],
            ),
            changes.size,
        )


def _log_camera(sink: Sink, ep: Episode, side: str, cam: CameraStream) -> None:
    entity = f"{camera_entity(side)}/image"
    calib = ep.metadata.get(M.META_CALIBRATION, {})
    try:
        intr = Intrinsics.from_metadata(calib, f"{side}_camera")
        sink.static(
            camera_entity(side),
            rr.Pinhole(
                image_from_camera=intr.K,
                resolution=[intr.width, intr.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=0.1,
            ),
        )
    except IntrinsicsError:
        sink.note(f"{side}_camera: no intrinsics in umi.calibration; no pinhole")
    t = np.asarray(cam.t_ns, dtype=np.int64)
    if cam.kind == "video":
        if cam.fmt and cam.fmt != "h264":
            sink.drop(f"{side} camera video", f"format {cam.fmt!r} is not h264", len(cam.data))
            return
        sink.static(entity, rr.VideoStream(codec=rr.VideoCodec.H264))
        sink.columns(entity, [sink.time(t)], rr.VideoStream.columns(sample=cam.data), len(cam.data))
        return
    k = np.searchsorted(ep.t_ns, t)
    is_frame = (k < ep.n_frames) & (ep.t_ns[np.minimum(k, ep.n_frames - 1)] == t)
    sink.drop(f"{side} camera image", "not at a frame time", int((~is_frame).sum()))
    keep = np.flatnonzero(is_frame)
    media = "image/png" if cam.fmt == "png" else "image/jpeg"
    sink.columns(
        entity,
        sink.frame_indexes(t[keep], k[keep]),
        rr.EncodedImage.columns(blob=[cam.data[i] for i in keep], media_type=[media] * keep.size),
        keep.size,
    )


def _markdown_table(title: str, values: dict[str, str]) -> str:
    lines = [f"## {title}", "", "| key | value |", "|---|---|"]
    lines += [f"| `{k}` | {v} |" for k, v in sorted(values.items())]
    return "\n".join(lines) + "\n"


def _log_metadata(sink: Sink, ep: Episode) -> list[str]:
    session = ep.metadata.get(M.META_SESSION, {})
    qc = ep.metadata.get(M.META_QC, {})
    try:
        flags = [str(f) for f in json.loads(qc.get("flags", "[]"))]
    except ValueError:
        flags = [f"unreadable flags: {qc.get('flags')!r}"]
    duration_s = (ep.t_ns[-1] - ep.t_ns[0]) / 1e9
    head = (
        f"# {ep.episode_id}\n\nsession `{ep.session_id}`, task `{ep.task_id}`: {ep.task_brief}\n\n"
        f"{ep.n_frames} frames, {duration_s:.2f} s, arms {', '.join(ep.arms)}, "
        f"cameras {', '.join(f'{s} ({k})' for s, k in ep.cameras.items())}\n\n"
        f"QC flags: {', '.join(flags) if flags else 'none'}\n\n"
    )
    doc = head + _markdown_table("umi.session", session)
    doc += _markdown_table("umi.clock", ep.metadata.get(M.META_CLOCK, {}))
    sink.static("episode/info", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN))
    sink.static(
        "episode/qc",
        rr.TextDocument(
            f"QC flags: {', '.join(flags) if flags else 'none'}\n\n"
            + _markdown_table("umi.qc", qc),
            media_type=rr.MediaType.MARKDOWN,
        ),
    )
    if flags:
        t = np.full(len(flags), ep.t_ns[0])
        sink.columns(
            "log/qc",
            sink.frame_indexes(t, np.zeros(len(flags), np.int64)),
            rr.TextLog.columns(text=[f"QC flag: {f}" for f in flags], level=["WARN"] * len(flags)),
            len(flags),
        )
    if ep.logs:
        t = np.array([t for t, _ in ep.logs], dtype=np.int64)
        sink.columns(
            "log/ingest",
            [sink.time(t)],
            rr.TextLog.columns(text=[m for _, m in ep.logs], level=["INFO"] * len(ep.logs)),
            len(ep.logs),
        )
    return flags


def log_episode(
    sink: Sink, path: Path, labels: LabelsDocument | None = None, session: Path | None = None
) -> Episode:
    """Everything of one episode (and its labels document, already validated) into ``sink``;
    with ``session`` (its raw session folder) the raw tracker samples beside the fused poses."""
    ep = read_episode(path)
    extras = read_extras(ep)
    sink.t0_ns = int(ep.t_ns[0])
    sink.static("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP)
    for side in ep.arms:
        _log_arm(sink, ep, side, extras)
    for side, cam in extras.cameras.items():
        _log_camera(sink, ep, side, cam)
    _log_metadata(sink, ep)
    if has_fusion_decisions(ep):
        log_fusion_decisions(sink, ep)
        if session is not None:
            sink.note("the episode records fusion's decisions; its session's logs are not needed")
    elif session is not None:
        log_raw_samples(sink, ep, session)
    if labels is not None:
        if labels.episode_id != ep.episode_id:
            sink.note(f"labels are for episode {labels.episode_id!r}, not {ep.episode_id!r}")
        log_labels(sink, labels, ep.t_ns)
    return ep
