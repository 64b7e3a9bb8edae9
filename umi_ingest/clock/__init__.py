"""Camera-to-tracker clock alignment of one raw session, estimated from the data itself.

Clocks and conventions, stated once (all times int64 nanoseconds):

- *Host clock*: the recording PC's. Tracker poses are stamped on it when polled; a camera frame's
  ``host_time_ns`` is when it *arrived* there (exposure + a per-rig latency + transfer jitter).
- *Device clock*: the camera's own (``device_time_ns``): precise, but with its own epoch and a slow
  drift against the host clock. ``drift_ppm`` of a clock is how fast the camera clock runs against
  the host's: ``(d device / d host - 1) * 1e6``.
- ``t_arrival_host_ns``: a frame's arrival on the host clock *with the transfer jitter removed*: its
  device time mapped through the lower envelope of host against device time (:func:`device_to_host`).
  Jitter only ever delays an arrival, so the envelope is the jitter-free arrival.
- ``offset_ns``: the camera-to-tracker offset, ``t_exposure_host_ns = t_arrival_host_ns - offset_ns``
  (the schema's ``clock_offsets`` convention; positive for a real camera, which delivers a frame
  after exposing it). A calibrated offset in ``session.json`` or ``--offset-ms`` overrides the
  estimate.
- Angular velocities ``omega`` are rad/s, of the *camera*, in the camera's optical frame (OpenCV: x
  right, y down, z forward), body frame: ``R_u_cam(t + dt) = R_u_cam(t) @ expm([omega dt]_x)``.

- Camera motion features, all in the camera frame: ``omega`` (above) and ``translation``, the
  camera's translation per second over its distance to the dominant plane (1/s), as a
  homography's ``t / d``: the earlier camera centre seen from the later camera.

How the offset is found: the camera's motion between consecutive frames is measured from image
motion (features tracked on a downscaled image, away from the fingers, then the homography of the
dominant plane, the table, decomposed into rotation and translation over plane distance), and the
same quantities from the tracker's poses (through ``T_tracker_camera``, so both are the camera's;
the plane is fitted once in the tracking universe). Each camera sample is a motion over its
inter-frame interval, so it is compared with the tracker's over that same interval shifted by a
candidate offset; the offset is the shift of highest correlation (2 ms steps, then refined to a
fraction of a millisecond). Rotation alone works too (``method`` says which was used), but a hand
moves the image far more by translating than by turning, so translation carries most of the
timing information.
"""

from __future__ import annotations

from umi_ingest.clock._units import MS as MS
from umi_ingest.clock._units import SECOND as SECOND
from umi_ingest.clock.device import ClockMap, device_to_host
from umi_ingest.clock.image_motion import DEFAULT_EXCLUDE_BOTTOM as DEFAULT_EXCLUDE_BOTTOM
from umi_ingest.clock.image_motion import DEFAULT_WORK_WIDTH as DEFAULT_WORK_WIDTH
from umi_ingest.clock.image_motion import camera_rotation_rate, decode_gray
from umi_ingest.clock.offset import DEFAULT_SEARCH_MS as DEFAULT_SEARCH_MS
from umi_ingest.clock.offset import (
    DriftEstimate,
    OffsetEstimate,
    estimate_drift,
    estimate_offset,
)
from umi_ingest.clock.rate import RotationRate
from umi_ingest.clock.session import (
    SOURCE_ARGUMENT,
    SOURCE_ESTIMATED,
    SOURCE_SESSION_JSON,
    ClockAlignment,
    align_camera,
    align_session,
    select_motion_frames,
)
from umi_ingest.clock.tracker_motion import (
    PoseTrack,
    tracker_camera_poses,
    tracker_rotation_rate,
)

__all__ = [
    "SOURCE_ESTIMATED",
    "SOURCE_SESSION_JSON",
    "SOURCE_ARGUMENT",
    "ClockMap",
    "device_to_host",
    "RotationRate",
    "camera_rotation_rate",
    "decode_gray",
    "PoseTrack",
    "tracker_camera_poses",
    "tracker_rotation_rate",
    "OffsetEstimate",
    "estimate_offset",
    "DriftEstimate",
    "estimate_drift",
    "select_motion_frames",
    "ClockAlignment",
    "align_camera",
    "align_session",
]
