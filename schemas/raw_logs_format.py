"""Names, enums and tolerances of the raw-session CSV logs (format v1).

Spec: ``schemas/raw_session_v1.md``. Shared by the readers (:mod:`schemas.raw_logs`) and the
writers (:mod:`schemas.raw_logs_write`); :mod:`schemas.raw_logs` re-exports the public names.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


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
