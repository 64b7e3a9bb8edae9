"""Readers and writers for the four CSV kinds of a raw session (format v1).

Spec: ``schemas/raw_session_v1.md``. Conventions:

- Times are int64 nanoseconds (``*_ns``); lengths metres.
- A header row names the columns; readers find columns by name, so their order is free. ``#``
  comment lines and blank lines are skipped. Line numbers count from 1, include the header and the
  skipped lines, and are what every :class:`~schemas.problems.Problem` and ``line`` array holds.
- Tracker poses are returned as ``T`` ``(N, 4, 4)`` float64, the tracker in OpenVR's tracking
  universe (``openvr_3x4`` rows are OpenVR's row-major ``[R | t]``). ``pos_quat`` files name their
  quaternion columns, so the quaternion order (``qx,qy,qz,qw`` or ``qw,qx,qy,qz``) never changes
  what is read; the reader reports the header's order in ``quat_order``.

Readers never raise on bad content. They return a frozen dataclass of numpy arrays holding the rows
that parsed, plus ``problems``: one :class:`Problem` (file, ``"line N"``, column, message) for each
row dropped and for each file-level defect. A missing or wrong header is a Problem and yields no
rows. Duplicated and out-of-order timestamps are kept (the fusion decides) and counted.

Writers (in :mod:`schemas.raw_logs_write`), and the column names, enums and tolerances (in
:mod:`schemas.raw_logs_format`) are re-exported here: import everything from this module.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas._csv import (
    _FLOAT,
    _INT,
    _STR,
    _check_flags,
    _check_header,
    _empty,
    _parse_rows,
    _Report,
    _split_file,
    _time_order_counts,
)
from schemas.poses import T_from_openvr_3x4, T_from_pos_quat_xyzw, is_rotation
from schemas.problems import Problem
from schemas.raw_logs_format import (
    _FLAG_COLUMNS,
    _M_COLUMNS,
    _POS_COLUMNS,
    _TRACKING_VALUES,
    ENCODER_COLUMNS,
    EVENT_NAMES,
    EVENTS_COLUMNS,
    OPENVR_3X4_COLUMNS,
    POS_QUAT_WXYZ_COLUMNS,
    POS_QUAT_XYZW_COLUMNS,
    POSE_FORMATS,
    QUAT_NORM_TOL,
    ROTATION_TOL,
    TIMESTAMPS_COLUMNS,
    TrackingResult,
)
from schemas.raw_logs_format import QUAT_ORDERS as QUAT_ORDERS
from schemas.raw_logs_write import (
    write_encoder_csv,
    write_events_csv,
    write_timestamps_csv,
    write_tracker_log,
)
from schemas.timestamp_rows import check_rows

__all__ = [
    "TrackingResult",
    "EVENT_NAMES",
    "POSE_FORMATS",
    "TIMESTAMPS_COLUMNS",
    "OPENVR_3X4_COLUMNS",
    "POS_QUAT_XYZW_COLUMNS",
    "POS_QUAT_WXYZ_COLUMNS",
    "EVENTS_COLUMNS",
    "ENCODER_COLUMNS",
    "ROTATION_TOL",
    "QUAT_NORM_TOL",
    "CameraTimestamps",
    "TrackerLog",
    "EventLog",
    "EncoderLog",
    "read_timestamps_csv",
    "read_tracker_log",
    "read_events_csv",
    "read_encoder_csv",
    "write_timestamps_csv",
    "write_tracker_log",
    "write_events_csv",
    "write_encoder_csv",
]

# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True, eq=False)
class CameraTimestamps:
    """A camera timestamps CSV: one row per video frame, in video order.

    Rows that do not parse are dropped, so ``frame_index`` (the row's 0-based position among the
    file's data rows, dropped ones included) is what maps a row to its video frame. Rows whose
    ``frame_counter`` or ``device_time_ns`` does not strictly increase over the previous kept row
    are kept (each is still a frame of the video), flagged in ``not_increasing`` and reported.
    """

    file: str
    frame_counter: np.ndarray  # int64 (N,)
    device_time_ns: np.ndarray  # int64 (N,), the camera's clock
    host_time_ns: np.ndarray  # int64 (N,), arrival at the host
    frame_index: np.ndarray  # int64 (N,), video frame of each row
    line: np.ndarray  # int64 (N,), 1-based file line of each row
    not_increasing: np.ndarray  # bool (N,)
    n_data_rows: int  # data rows that are frames, unparsable ones included (= frames in the video)
    problems: list[Problem] = field(default_factory=list)
    # bool (N,): a frame whose counter its neighbours and its device time contradict
    # (schemas.timestamp_rows); None: none known (an instance built by hand).
    bad_counter: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.line)

    @property
    def n_lost_frames(self) -> int:
        """Frames lost before reaching the host: counter steps not matched by video frames."""
        # frame_index, not row order: a dropped (unparsable) row is still a frame of the video.
        # A bad counter is no evidence of anything: its neighbours' steps span it.
        ok = slice(None) if self.bad_counter is None else ~self.bad_counter
        d = np.diff(self.frame_counter[ok]) - np.diff(self.frame_index[ok])
        return int(np.sum(d[d > 0]))

    def bad_counter_frames(self, n_frames: int) -> np.ndarray:
        """bool (n_frames,): video frames whose row has a bad counter."""
        bad = np.zeros(n_frames, dtype=bool)
        if self.bad_counter is not None:
            flagged = self.frame_index[self.bad_counter]
            bad[flagged[flagged < n_frames]] = True
        return bad

    def out_of_order_frames(self, n_frames: int) -> np.ndarray:
        """bool (n_frames,): video frames whose time cannot be trusted because of row order.

        Two swapped lines: the reader flags the second (``not_increasing``); the first carries
        the other's time too, so the frame before each flagged one is suspect as well.
        """
        bad = np.zeros(n_frames, dtype=bool)
        flagged = self.frame_index[self.not_increasing]
        flagged = flagged[flagged < n_frames]
        bad[flagged] = True
        bad[np.maximum(flagged - 1, 0)] = True
        return bad


@dataclass(frozen=True, eq=False)
class TrackerLog:
    """A tracker pose log. ``T[i]`` is the tracker's pose in OpenVR's tracking universe.

    Rows with ``pose_valid=0`` are kept whatever their pose columns hold (OpenVR leaves zeros or
    stale values there); their ``T`` is NaN unless those columns form a rigid transform.
    """

    file: str
    pose_format: str | None  # "openvr_3x4", "pos_quat", or None when the header is unusable
    quat_order: str | None  # "xyzw" / "wxyz" as the header orders them; None for openvr_3x4
    host_time_ns: np.ndarray  # int64 (N,)
    T: np.ndarray  # float64 (N, 4, 4)
    pose_valid: np.ndarray  # bool (N,)
    connected: np.ndarray  # bool (N,)
    tracking_result: np.ndarray  # int16 (N,), TrackingResult values
    line: np.ndarray  # int64 (N,)
    n_duplicate_ts: int  # rows whose host_time_ns equals the previous row's
    n_out_of_order: int  # rows whose host_time_ns is below the previous row's
    problems: list[Problem] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.line)

    @property
    def trustworthy(self) -> np.ndarray:
        """bool (N,): ``pose_valid and connected and tracking_result == Running_OK``."""
        ok: np.ndarray = (
            self.pose_valid & self.connected & (self.tracking_result == TrackingResult.Running_OK)
        )
        return ok


@dataclass(frozen=True, eq=False)
class EventLog:
    """Operator events: ``event[i]`` is ``"START"``, ``"STOP"`` or ``"ABORT"``."""

    file: str
    host_time_ns: np.ndarray  # int64 (N,)
    event: np.ndarray  # str (N,)
    line: np.ndarray  # int64 (N,)
    n_duplicate_ts: int
    n_out_of_order: int
    problems: list[Problem] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.line)


@dataclass(frozen=True, eq=False)
class EncoderLog:
    """Gripper width from an encoder, metres."""

    file: str
    host_time_ns: np.ndarray  # int64 (N,)
    width_m: np.ndarray  # float64 (N,), finite
    line: np.ndarray  # int64 (N,)
    n_duplicate_ts: int
    n_out_of_order: int
    problems: list[Problem] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.line)


# --------------------------------------------------------------------------------------------
# Readers


def read_timestamps_csv(path: str | os.PathLike[str]) -> CameraTimestamps:
    """Read a camera timestamps CSV (``frame_counter,device_time_ns,host_time_ns``).

    ``frame_counter`` and ``device_time_ns`` must strictly increase: a row that breaks that is
    kept, flagged in ``not_increasing`` and reported with the previous row's line.
    """
    path = Path(path)
    report = _Report(str(path))
    raw = _split_file(path, report)
    index = _check_header(raw, TIMESTAMPS_COLUMNS, report)
    if index is None:
        e = _empty(np.int64)  # zero-length, so sharing it between fields is harmless
        return CameraTimestamps(
            file=str(path),
            frame_counter=e,
            device_time_ns=e,
            host_time_ns=e,
            frame_index=e,
            line=e,
            not_increasing=_empty(bool),
            n_data_rows=len(raw.lines),
            problems=report.problems(),
        )
    values, kept = _parse_rows(raw, index, dict.fromkeys(TIMESTAMPS_COLUMNS, _INT), report)
    rows = check_rows(values["frame_counter"], values["device_time_ns"], kept, len(raw.lines))
    for p in rows.inserted:
        report.add(
            int(raw.linenos[p]),
            "frame_counter",
            "not a frame: the rows before and after it are consecutive frames (counter and "
            "device clock), so this row was inserted; ignored",
        )
    frame = ~np.isin(kept, rows.inserted)
    values = {c: v[frame] for c, v in values.items()}
    bad_counter = rows.bad_counter[frame]
    # Inserted rows are no frame: the rows after one map to the frame before their position.
    frame_index = (kept[frame] - np.searchsorted(rows.inserted, kept[frame])).astype(np.int64)
    line = raw.linenos[kept[frame]]
    for i in np.flatnonzero(bad_counter):
        report.add(
            int(line[i]),
            "frame_counter",
            f"frame_counter {values['frame_counter'][i]} disagrees with the rows around it and "
            "with its device time: a bad counter, not lost frames; the frame is dropped",
        )
    not_increasing = np.zeros(len(line), dtype=bool)
    for c in ("frame_counter", "device_time_ns"):
        # A bad counter is reported once, above; its neighbours are compared past it.
        idx = np.flatnonzero(~bad_counter) if c == "frame_counter" else np.arange(len(line))
        v = values[c][idx]
        for j in np.flatnonzero(np.diff(v) <= 0) + 1:
            i, h = idx[j], idx[j - 1]
            report.add(
                int(line[i]),
                c,
                f"{c} must strictly increase: {v[j]} follows {v[j - 1]} (line {line[h]})",
            )
            not_increasing[i] = True
    return CameraTimestamps(
        file=str(path),
        frame_counter=values["frame_counter"],
        device_time_ns=values["device_time_ns"],
        host_time_ns=values["host_time_ns"],
        frame_index=frame_index,
        line=line,
        not_increasing=not_increasing,
        n_data_rows=len(raw.lines) - len(rows.inserted),
        problems=report.problems(),
        bad_counter=bad_counter,
    )


def _detect_pose_format(header: Sequence[str]) -> str | None:
    names = set(header)
    if "m00" in names:
        return "openvr_3x4"
    if names & {"x_m", "qw", "qx"}:
        return "pos_quat"
    return None


def read_tracker_log(path: str | os.PathLike[str], pose_format: str | None = None) -> TrackerLog:
    """Read a tracker pose log.

    ``pose_format`` is session.json's ``trackers[].pose_format``; a header of the other format is
    a Problem (and no rows). ``None`` takes the format from the header.

    Dropped and reported: unparsable values, flags other than 0/1, unknown ``tracking_result``,
    and rows with ``pose_valid=1`` whose pose has NaN/inf, a rotation that is not orthonormal with
    determinant +1 (``openvr_3x4``, tolerance :data:`ROTATION_TOL`) or a quaternion whose norm is
    not 1 (``pos_quat``, :data:`QUAT_NORM_TOL`; kept quaternions are normalised).
    """
    if pose_format not in (None, *POSE_FORMATS):
        raise ValueError(f"pose_format must be one of {POSE_FORMATS} or None, got {pose_format!r}")
    path = Path(path)
    report = _Report(str(path))
    raw = _split_file(path, report)

    def empty(fmt: str | None, quat_order: str | None = None) -> TrackerLog:
        return TrackerLog(
            file=str(path),
            pose_format=fmt,
            quat_order=quat_order,
            host_time_ns=_empty(np.int64),
            T=_empty(np.float64, 4, 4),
            pose_valid=_empty(bool),
            connected=_empty(bool),
            tracking_result=_empty(np.int16),
            line=_empty(np.int64),
            n_duplicate_ts=0,
            n_out_of_order=0,
            problems=report.problems(),
        )

    if raw.header is None:
        return empty(pose_format)
    detected = _detect_pose_format(raw.header)
    if pose_format is not None and detected is not None and detected != pose_format:
        report.add(
            raw.header_line,
            "",
            f"header has {detected} columns but session.json says pose_format '{pose_format}' "
            f"(got {','.join(raw.header)})",
        )
        return empty(pose_format)
    fmt = pose_format or detected
    if fmt is None:
        report.add(
            raw.header_line,
            "",
            "header names neither openvr_3x4 (m00..m23) nor pos_quat (x_m,y_m,z_m,qx,qy,qz,qw) "
            f"columns: got {','.join(raw.header)}",
        )
        return empty(None)
    pose_columns = _M_COLUMNS if fmt == "openvr_3x4" else (*_POS_COLUMNS, "qx", "qy", "qz", "qw")
    required = OPENVR_3X4_COLUMNS if fmt == "openvr_3x4" else POS_QUAT_XYZW_COLUMNS
    index = _check_header(raw, required, report)
    if index is None:
        return empty(fmt)
    quat_order = None if fmt == "openvr_3x4" else ("wxyz" if index["qw"] < index["qx"] else "xyzw")

    kinds = {"host_time_ns": _INT, **dict.fromkeys(pose_columns, _FLOAT)}
    kinds.update(dict.fromkeys(_FLAG_COLUMNS, _INT))
    expected = {"pose_valid": "0 or 1", "connected": "0 or 1", "tracking_result": "an integer"}
    values, kept = _parse_rows(raw, index, kinds, report, expected)
    line = raw.linenos[kept]
    ok = _check_flags(values, line, ("pose_valid", "connected"), report)
    tr = values["tracking_result"]
    known = np.isin(tr, _TRACKING_VALUES)
    for i in np.flatnonzero(~known):
        report.add(
            int(line[i]),
            "tracking_result",
            f"unknown tracking_result {tr[i]} (ETrackingResult values: "
            f"{', '.join(f'{int(v)} {v.name}' for v in TrackingResult)})",
        )
    ok &= known

    pose = np.stack([values[c] for c in pose_columns], axis=-1).reshape(
        len(kept), len(pose_columns)
    )
    finite = np.isfinite(pose).all(axis=1)
    valid = values["pose_valid"] == 1
    if fmt == "openvr_3x4":
        R = pose.reshape(-1, 3, 4)[:, :, :3]
        rigid = finite.copy()
        rigid[finite] = is_rotation(R[finite], tol=ROTATION_TOL)
        rotation_field = "m00..m22"
    else:
        q = pose[:, 3:7]
        norm = np.linalg.norm(q, axis=1)
        rigid = finite & (np.abs(norm - 1.0) <= QUAT_NORM_TOL)
        rotation_field = ",".join(c for c in raw.header if c in ("qx", "qy", "qz", "qw"))
    for i in np.flatnonzero(valid & ~finite):
        j = int(np.flatnonzero(~np.isfinite(pose[i]))[0])
        msg = f"NaN/inf in the pose of a row with pose_valid=1: {pose[i, j]}"
        report.add(int(line[i]), pose_columns[j], msg)
    for i in np.flatnonzero(valid & finite & ~rigid):
        if fmt == "openvr_3x4":
            Ri = R[i]
            err = float(np.abs(Ri.T @ Ri - np.eye(3)).max())
            msg = (
                "rotation is not orthonormal with determinant +1 "
                f"(max |R^T R - I| = {err:.3g}, det = {np.linalg.det(Ri):.6g})"
            )
        else:
            msg = f"quaternion norm is {norm[i]:.6g}, not 1 (tolerance {QUAT_NORM_TOL})"
        report.add(int(line[i]), rotation_field, msg)
    ok &= ~valid | rigid

    pose, rigid, line = pose[ok], rigid[ok], line[ok]
    T = np.full((len(pose), 4, 4), np.nan)
    if fmt == "openvr_3x4":
        T[rigid] = T_from_openvr_3x4(pose[rigid])
    else:
        q = pose[rigid, 3:7]
        T[rigid] = T_from_pos_quat_xyzw(pose[rigid, :3], q / np.linalg.norm(q, axis=1)[:, None])
    host = values["host_time_ns"][ok]
    n_dup, n_ooo = _time_order_counts(host)
    return TrackerLog(
        file=str(path),
        pose_format=fmt,
        quat_order=quat_order,
        host_time_ns=host,
        T=T,
        pose_valid=values["pose_valid"][ok] == 1,
        connected=values["connected"][ok] == 1,
        tracking_result=tr[ok].astype(np.int16),
        line=line,
        n_duplicate_ts=n_dup,
        n_out_of_order=n_ooo,
        problems=report.problems(),
    )


def read_events_csv(path: str | os.PathLike[str]) -> EventLog:
    """Read an events CSV (``host_time_ns,event``); unknown event names are dropped and reported."""
    path = Path(path)
    report = _Report(str(path))
    raw = _split_file(path, report)
    index = _check_header(raw, EVENTS_COLUMNS, report)
    if index is None:
        e = _empty(np.int64)
        return EventLog(str(path), e, np.zeros(0, dtype=str), e.copy(), 0, 0, report.problems())
    values, kept = _parse_rows(raw, index, {"host_time_ns": _INT, "event": _STR}, report)
    line = raw.linenos[kept]
    ev = values["event"]
    known = np.isin(ev, EVENT_NAMES)
    for i in np.flatnonzero(~known):
        report.add(
            int(line[i]), "event", f"unknown event {str(ev[i])!r} (expected START, STOP or ABORT)"
        )
    host = values["host_time_ns"][known]
    n_dup, n_ooo = _time_order_counts(host)
    return EventLog(
        str(path), host, ev[known].astype("<U5"), line[known], n_dup, n_ooo, report.problems()
    )


def read_encoder_csv(path: str | os.PathLike[str]) -> EncoderLog:
    """Read an encoder CSV (``host_time_ns,width_m``); NaN/inf widths are dropped and reported."""
    path = Path(path)
    report = _Report(str(path))
    raw = _split_file(path, report)
    index = _check_header(raw, ENCODER_COLUMNS, report)
    if index is None:
        e = _empty(np.int64)
        return EncoderLog(str(path), e, _empty(np.float64), e.copy(), 0, 0, report.problems())
    values, kept = _parse_rows(raw, index, {"host_time_ns": _INT, "width_m": _FLOAT}, report)
    line = raw.linenos[kept]
    w = values["width_m"]
    finite = np.isfinite(w)
    for i in np.flatnonzero(~finite):
        report.add(int(line[i]), "width_m", f"width_m must be a finite number, got {w[i]}")
    host = values["host_time_ns"][finite]
    n_dup, n_ooo = _time_order_counts(host)
    return EncoderLog(str(path), host, w[finite], line[finite], n_dup, n_ooo, report.problems())
