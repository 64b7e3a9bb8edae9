"""Log a raw session folder (format v1, ``schemas/raw_session_v1.md``) as recorded, before ingest.

Nothing is fused, aligned or decoded: the point is to see what the rig wrote, so that a bad
recording is easy to spot. All times are ``host_time_ns`` (camera frames: *arrival* at the host,
not exposure; the offset is only known after ``umi ingest``) on the ``time`` timeline, from the
earliest sample of the session.

- ``cameras/{name}/video``: the MP4 as VideoStream samples (Annex B packets, no re-encode), one per
  video frame at its timestamps row; a frame with no row (a missing or unparsable line) sits 1 ns
  after the one before it, so the stream still decodes. ``plots/cameras/{name}/*``: host and device
  frame intervals (ms) and ``lost_frames`` (frame-counter gap minus one); ``log/cameras``: one
  warning per gap.
- ``openvr/{tracker}``: each tracker's pose per log row whose pose is finite (OpenVR's tracking
  universe, +y up), ``openvr/samples/{tracker}``: every sample position, coloured by what OpenVR
  said: green trustworthy (valid, connected, Running_OK), orange valid but not Running_OK,
  red not valid or disconnected, magenta a suspected outlier (a trustworthy sample more than
  :data:`OUTLIER_M` from the median of its neighbours, or flipped more than :data:`FLIP_DEG` from
  both neighbours: the view's own check, not the fusion's). ``plots/trackers/{tracker}/*``: the
  tracking result, trustworthy (0/1), poll interval (ms); ``log/trackers``: state changes.
- ``plots/gripper/{side}``: encoder widths (m); ``log/events``: START / STOP / ABORT.
- ``session``: a text document: session.json's essentials and every file's account (rows, lost
  frames, problems found by the readers).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from schemas.qc import FLIP_DEG, JUMP_M
from schemas.raw_logs import (
    CameraTimestamps,
    TrackingResult,
    read_encoder_csv,
    read_events_csv,
    read_timestamps_csv,
    read_tracker_log,
)
from schemas.session import load_session
from viewer.mp4 import read_video_samples
from viewer.sink import GREEN, ORANGE, RED, Sink

__all__ = ["log_session", "suspected_outliers", "OUTLIER_M", "FLIP_DEG"]

OUTLIER_M = JUMP_M  # what counts as a jump and a flip: schemas.qc, as for curate's detectors
_MEDIAN_WINDOW = 11
MAGENTA = (230, 0, 230, 255)


def suspected_outliers(T: np.ndarray, trust: np.ndarray) -> np.ndarray:
    """bool (N,): trustworthy samples far from the (robust) median of their neighbours.

    Position: more than :data:`OUTLIER_M` from the per-axis running median of
    :data:`_MEDIAN_WINDOW` trustworthy samples. Orientation: the median angle to the 10 nearest
    trustworthy samples exceeds :data:`FLIP_DEG` (a burst of up to 5 flipped samples cannot move
    that median; a real hand turns at most ~5 deg in the ~25 ms those samples span).
    """
    out = np.zeros(len(T), bool)
    idx = np.flatnonzero(trust & np.isfinite(T).all(axis=(1, 2)))
    m = idx.size
    if m < _MEDIAN_WINDOW:
        return out
    p = T[idx, :3, 3]
    med = median_filter(p, size=(_MEDIAN_WINDOW, 1), mode="nearest")
    far = np.linalg.norm(p - med, axis=1) > OUTLIER_M
    R = T[idx, :3, :3]
    half = _MEDIAN_WINDOW // 2
    angles = np.empty((m, 2 * half))
    i = np.arange(m)
    for c, d in enumerate([*range(-half, 0), *range(1, half + 1)]):
        j = np.clip(i + d, 0, m - 1)
        j = np.where(j == i, np.clip(i - d, 0, m - 1), j)  # at the ends look the other way
        tr = np.einsum("nij,nij->n", R, R[j])  # trace(R_i^T R_j) = 1 + 2 cos(angle)
        angles[:, c] = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1, 1)))
    flip = np.median(angles, axis=1) > FLIP_DEG
    out[idx[far | flip]] = True
    return out


def _reason(p) -> str:
    """A problem's grouping key: its column, so that a thousand bad rows make one line."""
    return f"rows with a bad '{p.field}'" if p.field else p.message[:80]


def _tracker_label(tr: dict) -> str:
    return tr["role"] if tr["role"] != "spare" else f"spare_{tr['serial']}"


def _log_camera(
    sink: Sink, session: Path, cam: dict, ts: CameraTimestamps, account: list[str]
) -> int:
    name = cam["name"]
    for p in ts.problems:
        sink.drop(f"{name} timestamps", _reason(p))
    video_path = session / cam["video_file"]
    try:
        video = read_video_samples(video_path)
    except (ValueError, OSError) as exc:  # a missing or unreadable MP4: still show the CSV
        video = None
        account.append(f"- **{name}**: video unreadable: {exc}")
        sink.drop(f"{name} video", "file unreadable")
        sink.note(f"{video_path}: video unreadable ({exc}); timestamps shown without it")
    # host time of every row, by video frame; frames without a row are placed after the previous
    n_video = len(video.data) if video else 0
    n = max(n_video, ts.n_data_rows)
    t = np.full(n, -1, dtype=np.int64)
    t[ts.frame_index] = ts.host_time_ns
    missing = int((t[:n_video] < 0).sum())
    for i in range(n):
        if t[i] < 0 or (i and t[i] <= t[i - 1]):
            t[i] = t[i - 1] + 1 if i else (ts.host_time_ns.min() if len(ts) else 0)
    if video is not None and n_video:
        entity = f"cameras/{name}/video"
        tv = t[:n_video]
        if video.kind == "h264":
            sink.static(entity, rr.VideoStream(codec=rr.VideoCodec.H264))
            sink.columns(
                entity, [sink.time(tv)], rr.VideoStream.columns(sample=video.data), n_video
            )
        else:
            sink.columns(
                entity,
                [sink.time(tv)],
                rr.EncodedImage.columns(blob=video.data, media_type=["image/jpeg"] * n_video),
                n_video,
            )
        if video.truncated:
            sink.note(f"{video_path}: {video.truncated}")
    if missing:
        sink.note(f"{name}: {missing} video frames have no timestamps row (placed 1 ns apart)")
    extra_rows = ts.n_data_rows - n_video
    if video is not None and extra_rows > 0:
        sink.drop(f"{name} timestamps row", "no video frame for it", extra_rows)

    # Frame health, per timestamps row.
    plots = f"plots/cameras/{name}"
    if len(ts) > 1:
        th = ts.host_time_ns
        idx = [sink.time(th[1:])]
        sink.columns(
            f"{plots}/host_interval_ms",
            idx,
            rr.Scalars.columns(scalars=np.diff(th) / 1e6),
            len(ts) - 1,
        )
        sink.columns(
            f"{plots}/device_interval_ms",
            idx,
            rr.Scalars.columns(scalars=np.diff(ts.device_time_ns) / 1e6),
            len(ts) - 1,
        )
        lost = np.diff(ts.frame_counter) - np.diff(ts.frame_index)
        sink.columns(f"{plots}/lost_frames", idx, rr.Scalars.columns(scalars=lost), len(ts) - 1)
        gaps = np.flatnonzero(lost > 0)
        if gaps.size:
            sink.columns(
                "log/cameras",
                [sink.time(th[gaps + 1])],
                rr.TextLog.columns(
                    text=[
                        f"{name}: {lost[g]} frame(s) lost before video frame "
                        f"{ts.frame_index[g + 1]} (counter {ts.frame_counter[g]} -> "
                        f"{ts.frame_counter[g + 1]}, line {ts.line[g + 1]})"
                        for g in gaps
                    ],
                    level=["WARN"] * gaps.size,
                ),
                gaps.size,
            )
    account.append(
        f"- **{name}**: {n_video} video frames ({video.kind if video else 'no video'}), "
        f"{len(ts)} timestamp rows of {ts.n_data_rows}, {ts.n_lost_frames} frames lost "
        f"(counter gaps), {int(ts.not_increasing.sum())} rows not increasing, "
        f"{len(ts.problems)} problems"
    )
    account += [f"  - {p}" for p in ts.problems[:20]]
    return n_video


def _log_tracker(sink: Sink, session: Path, tr: dict, account: list[str]) -> None:
    label = _tracker_label(tr)
    log = read_tracker_log(session / tr["pose_log"], tr.get("pose_format"))
    for p in log.problems:
        sink.drop(f"{label} tracker log", _reason(p))
    n = len(log)
    if n == 0:
        account.append(f"- **{label}** ({tr['serial']}): no rows; {len(log.problems)} problems")
        account += [f"  - {p}" for p in log.problems[:20]]
        return
    order = np.argsort(log.host_time_ns, kind="stable")  # logs may go back in time: show sorted
    t = log.host_time_ns[order]
    T = log.T[order]
    trust = log.trustworthy[order]
    valid = (log.pose_valid & log.connected)[order]
    result = log.tracking_result[order].astype(np.int64)
    finite = np.isfinite(T).all(axis=(1, 2))
    outlier = suspected_outliers(T, trust)
    f = np.flatnonzero(finite)
    entity = f"openvr/{label}"
    sink.static(entity, rr.TransformAxes3D(0.05))
    sink.columns(
        entity,
        [sink.time(t[f])],
        rr.Transform3D.columns(
            translation=T[f, :3, 3], quaternion=Rotation.from_matrix(T[f, :3, :3]).as_quat()
        ),
        f.size,
    )
    sink.drop(f"{label} tracker pose", "not finite (pose not valid)", int(n - f.size))
    colors = np.where(
        outlier[f, None],
        MAGENTA,
        np.where(trust[f, None], GREEN, np.where(valid[f, None], ORANGE, RED)),
    ).astype(np.uint8)
    sink.static(f"openvr/samples/{label}", rr.Points3D(T[f, :3, 3], colors=colors, radii=0.002))
    plots = f"plots/trackers/{label}"
    idx = [sink.time(t)]
    sink.columns(f"{plots}/trustworthy", idx, rr.Scalars.columns(scalars=trust.astype(float)), n)
    sink.columns(f"{plots}/suspected_outlier", idx, rr.Scalars.columns(scalars=outlier * 1.0), n)
    sink.columns(f"{plots}/tracking_result", idx, rr.Scalars.columns(scalars=result / 100.0), n)
    if n > 1:
        sink.columns(
            f"{plots}/poll_interval_ms",
            [sink.time(t[1:])],
            rr.Scalars.columns(scalars=np.diff(t) / 1e6),
            n - 1,
        )
    state = result * 4 + valid.astype(np.int64) * 2 + trust.astype(np.int64)
    changes = np.flatnonzero(np.diff(state, prepend=-1) != 0)
    if changes.size:
        texts, levels = [], []
        for i in changes:
            try:
                rname = TrackingResult(int(result[i])).name
            except ValueError:
                rname = str(result[i])
            texts.append(f"{label}: {rname}, pose_valid&connected={int(valid[i])}")
            levels.append("INFO" if trust[i] else "WARN")
        sink.columns(
            "log/trackers",
            [sink.time(t[changes])],
            rr.TextLog.columns(text=texts, level=levels),
            changes.size,
        )
    account.append(
        f"- **{label}** ({tr['serial']}, {log.pose_format}): {n} rows, "
        f"{int(trust.sum())} trustworthy, {int(outlier.sum())} suspected outliers, "
        f"{log.n_duplicate_ts} duplicate and {log.n_out_of_order} out-of-order timestamps, "
        f"{len(log.problems)} problems"
    )
    account += [f"  - {p}" for p in log.problems[:20]]


def log_session(sink: Sink, session: Path) -> int:
    """Everything of one raw session; returns the number of video frames logged."""
    session = Path(session)
    doc = load_session(session)
    stamps = [read_timestamps_csv(session / cam["timestamps_file"]) for cam in doc["cameras"]]
    firsts = [int(ts.host_time_ns.min()) for ts in stamps if len(ts)]
    sink.t0_ns = min(firsts) if firsts else 0
    account: list[str] = []
    frames = 0
    for cam, ts in zip(doc["cameras"], stamps, strict=True):
        frames += _log_camera(sink, session, cam, ts, account)
    sink.static("openvr", rr.ViewCoordinates.RIGHT_HAND_Y_UP)
    for tr in doc["trackers"]:
        _log_tracker(sink, session, tr, account)
    for g in doc.get("grippers", []):
        if "encoder_log" not in g:
            continue
        enc = read_encoder_csv(session / g["encoder_log"])
        sink.columns(
            f"plots/gripper/{g['side']}",
            [sink.time(enc.host_time_ns)],
            rr.Scalars.columns(scalars=enc.width_m),
            len(enc),
        )
        account.append(f"- **{g['side']} encoder**: {len(enc)} rows, {len(enc.problems)} problems")
    if doc.get("events_file"):
        ev = read_events_csv(session / doc["events_file"])
        if len(ev):
            sink.columns(
                "log/events",
                [sink.time(ev.host_time_ns)],
                rr.TextLog.columns(
                    text=[
                        f"event {e} (line {ln})" for e, ln in zip(ev.event, ev.line, strict=True)
                    ],
                    level=["WARN" if e == "ABORT" else "INFO" for e in ev.event],
                ),
                len(ev),
            )
        account.append(f"- **events**: {len(ev)} rows, {len(ev.problems)} problems")
    task = doc.get("task", {})
    text = (
        f"# raw session {doc['session_id']}\n\n"
        f"task `{task.get('task_id', '')}`: {task.get('brief', '')}\n\n"
        f"site `{doc.get('site', '')}`, collector `{doc.get('collector_id', '')}`, "
        f"recorded {doc.get('recorded_at_utc', '?')}\n\n"
        "times: host clock (camera frames at arrival), from the first camera frame\n\n"
        "## files\n\n" + "\n".join(account) + "\n"
    )
    sink.static("session", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
    return frames
