"""Writers for the four CSV kinds of a raw session (format v1); see :mod:`schemas.raw_logs`.

Writers are deterministic (same input, same bytes) and atomic (:mod:`schemas.atomic`). Floats are
written with ``%.9g``: exact for float32 (OpenVR's own precision) and within 5e-10 relative for
float64. Integers are exact.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from schemas.atomic import write_text_atomic
from schemas.poses import is_rotation
from schemas.raw_logs_format import (
    _TRACKING_VALUES,
    ENCODER_COLUMNS,
    EVENT_NAMES,
    EVENTS_COLUMNS,
    OPENVR_3X4_COLUMNS,
    POS_QUAT_WXYZ_COLUMNS,
    POS_QUAT_XYZW_COLUMNS,
    POSE_FORMATS,
    QUAT_ORDERS,
    ROTATION_TOL,
    TIMESTAMPS_COLUMNS,
)


def _atomic_write(path: str | os.PathLike[str], header: Sequence[str], rows: list[str]) -> None:
    """Write header + rows to ``path`` through a temporary file in the same directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "\n".join([",".join(header), *rows]) + "\n")


def _int_column(values: ArrayLike, name: str, n: int | None = None) -> np.ndarray:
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


def _rows(fmt: str, columns: Sequence[list[Any]]) -> list[str]:
    # One %-format per row over Python scalars: the fastest exact formatting numpy offers us.
    return list(map(fmt.__mod__, zip(*columns, strict=True)))


def write_timestamps_csv(
    path: str | os.PathLike[str],
    frame_counter: ArrayLike,
    device_time_ns: ArrayLike,
    host_time_ns: ArrayLike,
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
    path: str | os.PathLike[str],
    host_time_ns: ArrayLike,
    T: ArrayLike,
    pose_valid: ArrayLike,
    connected: ArrayLike,
    tracking_result: ArrayLike,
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


def write_events_csv(
    path: str | os.PathLike[str], host_time_ns: ArrayLike, events: Sequence[str]
) -> None:
    """Write an events CSV; ``events`` are ``"START"``, ``"STOP"`` or ``"ABORT"``."""
    ht = _int_column(host_time_ns, "host_time_ns")
    events = [str(e) for e in events]
    if len(events) != len(ht):
        raise ValueError(f"events has {len(events)} values, expected {len(ht)}")
    unknown = sorted(set(events) - set(EVENT_NAMES))
    if unknown:
        raise ValueError(f"unknown event(s) {unknown}; expected {EVENT_NAMES}")
    _atomic_write(path, EVENTS_COLUMNS, _rows("%d,%s", [ht.tolist(), events]))


def write_encoder_csv(
    path: str | os.PathLike[str], host_time_ns: ArrayLike, width_m: ArrayLike
) -> None:
    """Write an encoder CSV: gripper width in metres per host timestamp."""
    ht = _int_column(host_time_ns, "host_time_ns")
    w = np.asarray(width_m, dtype=np.float64)
    if w.shape != ht.shape:
        raise ValueError(f"width_m must have shape {ht.shape}, got {w.shape}")
    _atomic_write(path, ENCODER_COLUMNS, _rows("%d,%.9g", [ht.tolist(), w.tolist()]))
