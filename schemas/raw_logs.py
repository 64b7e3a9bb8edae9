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

Writers are deterministic (same input, same bytes) and atomic (a temporary file in the target
directory, then ``os.replace``). Floats are written with ``%.9g``: exact for float32 (OpenVR's own
precision) and within 5e-10 relative for float64. Integers are exact.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from schemas.poses import T_from_openvr_3x4, T_from_pos_quat_xyzw, is_rotation
from schemas.problems import Problem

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


class TrackingResult(IntEnum):
    """OpenVR's ``ETrackingResult``; only ``Running_OK`` poses are trustworthy."""

    Uninitialized = 1
    Calibrating_InProgress = 100
    Calibrating_OutOfRange = 101
    Running_OK = 200
    Running_OutOfRange = 201
    Fallback_RotationOnly = 300


EVENT_NAMES = ("START", "STOP", "ABORT")
POSE_FORMATS = ("openvr_3x4", "pos_quat")
QUAT_ORDERS = ("wxyz", "xyzw")

TIMESTAMPS_COLUMNS = ("frame_counter", "device_time_ns", "host_time_ns")
_FLAG_COLUMNS = ("pose_valid", "connected", "tracking_result")
_M_COLUMNS = tuple(f"m{r}{c}" for r in range(3) for c in range(4))
OPENVR_3X4_COLUMNS = ("host_time_ns", *_M_COLUMNS, *_FLAG_COLUMNS)
_POS_COLUMNS = ("x_m", "y_m", "z_m")
POS_QUAT_XYZW_COLUMNS = ("host_time_ns", *_POS_COLUMNS, "qx", "qy", "qz", "qw", *_FLAG_COLUMNS)
POS_QUAT_WXYZ_COLUMNS = ("host_time_ns", *_POS_COLUMNS, "qw", "qx", "qy", "qz", *_FLAG_COLUMNS)
EVENTS_COLUMNS = ("host_time_ns", "event")
ENCODER_COLUMNS = ("host_time_ns", "width_m")

# Logged rotations are float32 at best (OpenVR) and may be printed with few digits, so the check
# only has to catch garbage (wrong columns, zeros, reflections), not rounding.
ROTATION_TOL = 1e-4
QUAT_NORM_TOL = 1e-3

_TRACKING_VALUES = np.array(sorted(int(v) for v in TrackingResult), dtype=np.int64)
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


# --------------------------------------------------------------------------------------------
# Results


def _empty(dtype: type, *shape: int) -> np.ndarray:
    return np.zeros((0, *shape), dtype=dtype)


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
    n_data_rows: int  # data rows in the file, dropped ones included (= frames in the video)
    problems: list[Problem] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.line)

    @property
    def n_lost_frames(self) -> int:
        """Frames lost before reaching the host: counter steps not matched by video frames."""
        # frame_index, not row order: a dropped (unparsable) row is still a frame of the video.
        d = np.diff(self.frame_counter) - np.diff(self.frame_index)
        return int(np.sum(d[d > 0]))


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
        return (
            self.pose_valid & self.connected & (self.tracking_result == TrackingResult.Running_OK)
        )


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
# Reading: shared machinery


class _Report:
    """Collects problems of one file; row problems come out sorted by line."""

    def __init__(self, file: str):
        self.file = file
        self._items: list[tuple[int, int, Problem]] = []

    def add(self, line: int | None, column: str, message: str) -> None:
        where = f"line {line}" if line else ""
        key = line or 0
        self._items.append((key, len(self._items), Problem(self.file, where, column, message)))

    def problems(self) -> list[Problem]:
        return [p for _, _, p in sorted(self._items, key=lambda item: item[:2])]


@dataclass
class _Raw:
    """A CSV file split into its header and data lines."""

    header: list[str] | None
    header_line: int
    lines: list[str]
    linenos: np.ndarray  # int64, aligned with lines


def _split_file(path: Path, report: _Report) -> _Raw:
    try:
        data = path.read_bytes()
    except OSError as exc:
        report.add(None, "", f"cannot read file: {exc.strerror or exc}")
        return _Raw(None, 0, [], _empty(np.int64))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        report.add(line, "", "not valid UTF-8 (undecodable bytes replaced)")
        text = data.decode("utf-8", errors="replace")
    text = text.removeprefix("\ufeff").replace("\r\n", "\n")
    header: list[str] | None = None
    header_line = 0
    lines: list[str] = []
    linenos: list[int] = []
    for i, ln in enumerate(text.split("\n"), 1):
        s = ln.strip()
        if not s or s[0] == "#":
            continue
        if header is None:
            header, header_line = [h.strip() for h in s.split(",")], i
        else:
            lines.append(ln)
            linenos.append(i)
    if header is None:
        report.add(None, "", "file has no header row (empty, or only comments)")
    return _Raw(header, header_line, lines, np.asarray(linenos, dtype=np.int64))


def _check_header(raw: _Raw, required: Sequence[str], report: _Report) -> dict[str, int] | None:
    """Column name -> index, or None (and a Problem) when a required column is absent."""
    if raw.header is None:
        return None
    names = raw.header
    ok = True
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        report.add(raw.header_line, ",".join(dups), f"header names column(s) twice: {dups}")
        ok = False
    missing = [c for c in required if c not in names]
    if missing:
        hint = " (the file seems to have no header row)" if names[0].lstrip("+-").isdigit() else ""
        report.add(
            raw.header_line,
            ",".join(missing),
            f"header is missing column(s) {', '.join(missing)}: expected {','.join(required)}, "
            f"got {','.join(names)}{hint}",
        )
        ok = False
    return {n: names.index(n) for n in names} if ok else None


# Column kinds: how a field is parsed, and what the message says it should have been.
_INT, _FLOAT, _STR = "int", "float", "str"
_EXPECTED = {_INT: "an integer", _FLOAT: "a number", _STR: "a value"}


def _convert(strs: Sequence[str], kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse one column: (values, bad mask). A vectorised try first, per value only on failure."""
    n = len(strs)
    bad = np.zeros(n, dtype=bool)
    if kind == _STR:
        return np.array([s.strip() for s in strs], dtype=str).reshape(n), bad
    conv, dtype = (int, np.int64) if kind == _INT else (float, np.float64)
    try:
        return np.fromiter(map(conv, strs), dtype, count=n), bad
    except (ValueError, OverflowError):
        pass
    out = np.zeros(n, dtype=dtype)
    for i, s in enumerate(strs):
        try:
            v = conv(s)
        except ValueError:
            bad[i] = True
            continue
        if kind == _INT and not _INT64_MIN <= v <= _INT64_MAX:
            bad[i] = True
            continue
        out[i] = v
    return out, bad


def _parse_rows(
    raw: _Raw, index: dict[str, int], kinds: dict[str, str], report: _Report, expected=None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Parse the named columns of every data line: (column values, kept positions in raw.lines).

    Lines with the wrong number of fields or an unparsable value are dropped and reported.
    ``expected`` overrides the "should have been" wording per column (e.g. flags: "0 or 1").
    """
    expected = expected or {}
    names = list(kinds)
    n = len(raw.lines)
    ncols = len(raw.header or ())
    if n == 0:
        empty = {c: _convert([], kinds[c])[0] for c in names}
        return empty, _empty(np.int64)
    commas = np.fromiter((ln.count(",") for ln in raw.lines), np.int64, count=n)
    if (commas == ncols - 1).all() and _STR not in kinds.values():
        # Fast path for clean files: numpy's C parser. Any bad value sends us to the slow path,
        # which finds and reports every bad value.
        dtype = [(c, np.int64 if kinds[c] == _INT else np.float64) for c in names]
        try:
            arr = np.loadtxt(
                raw.lines,
                delimiter=",",
                comments=None,
                dtype=dtype,
                usecols=[index[c] for c in names],
                ndmin=1,
            )
        except (ValueError, OverflowError):
            pass
        else:
            return {c: np.ascontiguousarray(arr[c]) for c in names}, np.arange(n, dtype=np.int64)

    rows = [ln.split(",") for ln in raw.lines]
    good = np.flatnonzero(commas == ncols - 1)
    for i in np.flatnonzero(commas != ncols - 1):
        report.add(
            int(raw.linenos[i]),
            "",
            f"expected {ncols} comma-separated values (as the header at line {raw.header_line}), "
            f"got {commas[i] + 1}",
        )
    columns = list(zip(*(rows[i] for i in good), strict=True)) if len(good) else []
    values: dict[str, np.ndarray] = {}
    bad_any = np.zeros(len(good), dtype=bool)
    for c in names:
        strs = columns[index[c]] if columns else ()
        vals, bad = _convert(strs, kinds[c])
        for j in np.flatnonzero(bad):
            s = strs[j].strip()
            got = repr(s) if s else "an empty value"
            report.add(
                int(raw.linenos[good[j]]),
                c,
                f"expected {expected.get(c, _EXPECTED[kinds[c]])}, got {got}",
            )
        values[c] = vals
        bad_any |= bad
    keep = ~bad_any
    return {c: v[keep] for c, v in values.items()}, good[keep]


def _time_order_counts(t: np.ndarray) -> tuple[int, int]:
    d = np.diff(t)
    return int(np.count_nonzero(d == 0)), int(np.count_nonzero(d < 0))


def _check_flags(
    values: dict[str, np.ndarray], lines: np.ndarray, columns: Sequence[str], report: _Report
) -> np.ndarray:
    """bool mask of rows whose 0/1 columns hold 0 or 1; the others reported."""
    ok = np.ones(len(lines), dtype=bool)
    for c in columns:
        v = values[c]
        bad = (v != 0) & (v != 1)
        for i in np.flatnonzero(bad):
            report.add(int(lines[i]), c, f"expected 0 or 1, got {v[i]}")
        ok &= ~bad
    return ok


# --------------------------------------------------------------------------------------------
# Readers


def read_timestamps_csv(path: str | os.PathLike) -> CameraTimestamps:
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
    line = raw.linenos[kept]
    not_increasing = np.zeros(len(kept), dtype=bool)
    for c in ("frame_counter", "device_time_ns"):
        v = values[c]
        bad = np.flatnonzero(np.diff(v) <= 0) + 1
        for i in bad:
            report.add(
                int(line[i]),
                c,
                f"{c} must strictly increase: {v[i]} follows {v[i - 1]} (line {line[i - 1]})",
            )
        not_increasing[bad] = True
    return CameraTimestamps(
        file=str(path),
        frame_counter=values["frame_counter"],
        device_time_ns=values["device_time_ns"],
        host_time_ns=values["host_time_ns"],
        frame_index=kept.astype(np.int64),
        line=line,
        not_increasing=not_increasing,
        n_data_rows=len(raw.lines),
        problems=report.problems(),
    )


def _detect_pose_format(header: Sequence[str]) -> str | None:
    names = set(header)
    if "m00" in names:
        return "openvr_3x4"
    if names & {"x_m", "qw", "qx"}:
        return "pos_quat"
    return None


def read_tracker_log(path: str | os.PathLike, pose_format: str | None = None) -> TrackerLog:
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


def read_events_csv(path: str | os.PathLike) -> EventLog:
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


def read_encoder_csv(path: str | os.PathLike) -> EncoderLog:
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


# --------------------------------------------------------------------------------------------
# Writers


def _atomic_write(path: str | os.PathLike, header: Sequence[str], rows: list[str]) -> None:
    """Write header + rows to ``path`` through a temporary file in the same directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = "\n".join([",".join(header), *rows]) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        # "x" rather than tempfile: default permissions (umask), like any other file.
        with open(tmp, "xb") as f:
            f.write(body.encode("utf-8"))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _int_column(values, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if n is not None and len(a) != n:
        raise ValueError(f"{name} has {len(a)} values, expected {n}")
    integral = a.dtype.kind in "iub" or len(a) == 0
    # Integral floats are accepted (times computed in float64 and rounded); anything else is not.
    if a.dtype.kind == "f" and np.isfinite(a).all() and (a == np.round(a)).all():
        integral = True
    if not integral:
        raise ValueError(f"{name} must hold integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def _rows(fmt: str, columns: Sequence[list]) -> list[str]:
    # One %-format per row over Python scalars: the fastest exact formatting numpy offers us.
    return list(map(fmt.__mod__, zip(*columns, strict=True)))


def write_timestamps_csv(
    path: str | os.PathLike, frame_counter, device_time_ns, host_time_ns
) -> None:
    """Write a camera timestamps CSV: one row per video frame, in video order (ints, ns)."""
    fc = _int_column(frame_counter, "frame_counter")
    dt = _int_column(device_time_ns, "device_time_ns", len(fc))
    ht = _int_column(host_time_ns, "host_time_ns", len(fc))
    _atomic_write(
        path, TIMESTAMPS_COLUMNS, _rows("%d,%d,%d", [fc.tolist(), dt.tolist(), ht.tolist()])
    )


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Scalar-last quaternions with w >= 0; NaN where R is not a rotation (e.g. invalid zeros)."""
    from scipy.spatial.transform import Rotation

    q = np.full((len(R), 4), np.nan)
    finite = np.isfinite(R).all(axis=(1, 2))
    ok = finite.copy()
    ok[finite] = is_rotation(R[finite], tol=ROTATION_TOL)
    if ok.any():
        q[ok] = Rotation.from_matrix(R[ok]).as_quat(canonical=True)
    return q


def write_tracker_log(
    path: str | os.PathLike,
    host_time_ns,
    T,
    pose_valid,
    connected,
    tracking_result,
    pose_format: str = "openvr_3x4",
    quat_order: str = "wxyz",
) -> None:
    """Write a tracker pose log.

    ``T`` ``(N, 4, 4)`` is the tracker in the tracking universe; ``pose_valid``/``connected`` are
    written as 0/1, ``tracking_result`` as OpenVR's integers. ``openvr_3x4`` writes ``T[:3, :4]``
    row-major; ``pos_quat`` writes ``x_m,y_m,z_m`` then the quaternion (w >= 0) in ``quat_order``
    (``"wxyz"``: ``qw,qx,qy,qz``; ``"xyzw"``: ``qx,qy,qz,qw``), NaN where ``T``'s rotation block
    is not a rotation. ``quat_order`` is ignored for ``openvr_3x4``.
    """
    if pose_format not in POSE_FORMATS:
        raise ValueError(f"pose_format must be one of {POSE_FORMATS}, got {pose_format!r}")
    if quat_order not in QUAT_ORDERS:
        raise ValueError(f"quat_order must be one of {QUAT_ORDERS}, got {quat_order!r}")
    ht = _int_column(host_time_ns, "host_time_ns")
    n = len(ht)
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (n, 4, 4):
        raise ValueError(f"T must have shape ({n}, 4, 4), got {T.shape}")
    pv = _int_column(np.asarray(pose_valid).astype(bool), "pose_valid", n)
    cn = _int_column(np.asarray(connected).astype(bool), "connected", n)
    tr = _int_column(tracking_result, "tracking_result", n)
    unknown = ~np.isin(tr, _TRACKING_VALUES)
    if unknown.any():
        raise ValueError(f"unknown tracking_result value(s): {sorted(set(tr[unknown].tolist()))}")
    if pose_format == "openvr_3x4":
        header, pose = OPENVR_3X4_COLUMNS, T[:, :3, :4].reshape(n, 12)
    else:
        q = _quat_xyzw(T[:, :3, :3])
        if quat_order == "wxyz":
            header, q = POS_QUAT_WXYZ_COLUMNS, q[:, [3, 0, 1, 2]]
        else:
            header = POS_QUAT_XYZW_COLUMNS
        pose = np.concatenate([T[:, :3, 3], q], axis=1)
    k = pose.shape[1]
    fmt = "%d," + ",".join(["%.9g"] * k) + ",%d,%d,%d"
    columns = [ht.tolist(), *pose.T.tolist(), pv.tolist(), cn.tolist(), tr.tolist()]
    _atomic_write(path, header, _rows(fmt, columns))


def write_events_csv(path: str | os.PathLike, host_time_ns, events: Sequence[str]) -> None:
    """Write an events CSV; ``events`` are ``"START"``, ``"STOP"`` or ``"ABORT"``."""
    ht = _int_column(host_time_ns, "host_time_ns")
    events = [str(e) for e in events]
    if len(events) != len(ht):
        raise ValueError(f"events has {len(events)} values, expected {len(ht)}")
    unknown = sorted(set(events) - set(EVENT_NAMES))
    if unknown:
        raise ValueError(f"unknown event(s) {unknown}; expected {EVENT_NAMES}")
    _atomic_write(path, EVENTS_COLUMNS, _rows("%d,%s", [ht.tolist(), events]))


def write_encoder_csv(path: str | os.PathLike, host_time_ns, width_m) -> None:
    """Write an encoder CSV: gripper width in metres per host timestamp."""
    ht = _int_column(host_time_ns, "host_time_ns")
    w = np.asarray(width_m, dtype=np.float64)
    if w.shape != ht.shape:
        raise ValueError(f"width_m must have shape {ht.shape}, got {w.shape}")
    _atomic_write(path, ENCODER_COLUMNS, _rows("%d,%.9g", [ht.tolist(), w.tolist()]))
