"""Adapter for libsurvive recordings (``.rec.gz``): real VIVE poses as tracker logs.

Format (fixtures/README.md): gzip text, one event per line, ``<t_sec> <device> <EVENT> fields``.
Poses are ``<t> <dev> POSE x y z qw qx qy qz`` (libsurvive's own solution) or ``<t> replay_<dev>
EXTERNAL_POSE x y z qw qx qy qz`` (the original recording's poses, replayed): metres, quaternion
*scalar-first*, libsurvive's world frame (lighthouse-solved, z up). Every other event is skipped.

Each device becomes a :class:`schemas.raw_logs.TrackerLog` (``pose_format="pos_quat"``,
``quat_order="wxyz"``), so the fusion takes it like any OpenVR log: ``host_time_ns`` is the
recording's time (ns since its start), ``T`` the pose in libsurvive's world, and every pose is
trusted (valid, connected, Running_OK): libsurvive reports no tracking state, so its glitches are
the fusion's to find. The device key is the name as written (``T20``, ``replay_KN1``).
"""

from __future__ import annotations

import gzip
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from schemas.poses import T_from_pos_quat_xyzw, quat_wxyz_to_xyzw
from schemas.problems import Problem
from schemas.raw_logs import QUAT_NORM_TOL, TrackerLog, TrackingResult

__all__ = ["POSE_EVENTS", "read_libsurvive"]

POSE_EVENTS = ("POSE", "EXTERNAL_POSE")


def read_libsurvive(path: str | os.PathLike, events=POSE_EVENTS) -> dict[str, TrackerLog]:
    """Pose logs per device of a libsurvive recording (gzip or plain text).

    Lines that do not parse, and quaternions whose norm is off 1 by more than
    :data:`~schemas.raw_logs.QUAT_NORM_TOL`, are dropped and reported as problems.
    """
    path = Path(path)
    rows: dict[str, list[tuple[float, ...]]] = defaultdict(list)
    lines: dict[str, list[int]] = defaultdict(list)
    problems: dict[str, list[Problem]] = defaultdict(list)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            parts = line.split()
            if len(parts) < 3 or parts[2] not in events:
                continue
            device = parts[1]
            try:
                values = tuple(float(v) for v in parts[3:10])
                t_s = float(parts[0])
            except ValueError:
                values, t_s = (), float("nan")
            if len(values) != 7 or not np.isfinite([t_s, *values]).all():
                problems[device].append(
                    Problem(str(path), f"line {lineno}", parts[2], "pose does not parse")
                )
                continue
            norm = float(np.linalg.norm(values[3:]))
            if abs(norm - 1.0) > QUAT_NORM_TOL:
                problems[device].append(
                    Problem(str(path), f"line {lineno}", parts[2], f"quaternion norm {norm:.6g}")
                )
                continue
            rows[device].append((t_s, *values))
            lines[device].append(lineno)
    logs = {}
    for device, r in rows.items():
        a = np.asarray(r, dtype=np.float64)
        t_ns = np.round(a[:, 0] * 1e9).astype(np.int64)
        q = quat_wxyz_to_xyzw(a[:, 4:8])
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        n = len(a)
        d = np.diff(t_ns)
        logs[device] = TrackerLog(
            file=str(path),
            pose_format="pos_quat",
            quat_order="wxyz",
            host_time_ns=t_ns,
            T=T_from_pos_quat_xyzw(a[:, 1:4], q),
            pose_valid=np.ones(n, dtype=bool),
            connected=np.ones(n, dtype=bool),
            tracking_result=np.full(n, int(TrackingResult.Running_OK), dtype=np.int16),
            line=np.asarray(lines[device], dtype=np.int64),
            n_duplicate_ts=int(np.sum(d == 0)),
            n_out_of_order=int(np.sum(d < 0)),
            problems=problems.get(device, []),
        )
    return logs
