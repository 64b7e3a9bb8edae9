"""QC flag names and the thresholds behind them: the one home of what ingest's catalog metrics
(``umi_ingest.output.qc``), curate's detectors (``curate.detect_*``) and the viewer call a fault.

Every number is physics of a hand-held gripper, of VIVE tracking or of a camera sensor, checked on
the real recordings of ``../shared/fixtures`` (``schemas/catalog_v1.md``, "QC flags", says where
each comes from); none is fitted to the simulator's noise. Units are in the names.

Flag names are one vocabulary: ingest's ``qc_flags`` column and curate's ``detector`` column use
the same names for the same measure. Catalogs written before catalog 1.2 used other names for
ingest's flags; :func:`canonical_flag` maps them on read.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

__all__ = [
    "FLAG_NAMES",
    "INGEST_FLAGS",
    "LEGACY_FLAG_NAMES",
    "canonical_flag",
    "canonical_flags",
    "TAG_DETECTION_MIN",
    "JITTER_MAX_MM",
    "CLOCK_CONFIDENCE_MIN",
    "MEASURED_GAP_MS",
    "QC_IMAGE_WIDTH_PX",
    "FROZEN_CHANGE_GREY",
    "MOVED_M",
    "MOVED_DEG",
    "JUMP_M",
    "FLIP_DEG",
    "qc_image",
    "frame_change",
    "frozen",
    "moved",
]

# -- Flag names (ingest's qc_flags and curate's detectors) ----------------------------------------
TRACKING_LOSS = "tracking_loss"
POSE_JUMP = "pose_jump"
JITTER = "jitter"
YAW = "yaw"
TAG_DETECTION = "tag_detection"
GRIPPER_STUCK = "gripper_stuck"
MOTION_BLUR = "motion_blur"
EXPOSURE = "exposure"
FROZEN_FRAMES = "frozen_frames"
DUPLICATE = "duplicate"
SWAPPED_GRIPPERS = "swapped_grippers"
CAMERA_TRACKER_MISMATCH = "camera_tracker_mismatch"
CLOCK_OFFSET = "clock_offset"  # ingest only: the camera clock offset is a guess

FLAG_NAMES: tuple[str, ...] = (
    TRACKING_LOSS,
    POSE_JUMP,
    JITTER,
    YAW,
    TAG_DETECTION,
    GRIPPER_STUCK,
    MOTION_BLUR,
    EXPOSURE,
    FROZEN_FRAMES,
    DUPLICATE,
    SWAPPED_GRIPPERS,
    CAMERA_TRACKER_MISMATCH,
    CLOCK_OFFSET,
)
# The flags ``umi ingest`` writes into episodes.parquet's ``qc_flags`` column.
INGEST_FLAGS: tuple[str, ...] = (TAG_DETECTION, JITTER, FROZEN_FRAMES, CLOCK_OFFSET)

# Names ingest wrote before catalog 1.2 (and MCAP ``umi.qc`` ``flags`` of that time).
LEGACY_FLAG_NAMES: dict[str, str] = {
    "tag_detection_below_90pct": TAG_DETECTION,
    "pose_jitter": JITTER,
    "clock_offset_low_confidence": CLOCK_OFFSET,
    "yaw_over_40deg": YAW,
}


def canonical_flag(name: str) -> str:
    """Today's name of flag ``name`` (an old catalog's name is mapped; others pass unchanged)."""
    return LEGACY_FLAG_NAMES.get(name, name)


def canonical_flags(names: list[str] | tuple[str, ...] | None) -> list[str] | None:
    return None if names is None else [canonical_flag(n) for n in names]


# -- Thresholds -----------------------------------------------------------------------------------
# UMI warns under 90 % finger-tag detection over a video (share of frames, 0..1).
TAG_DETECTION_MIN = 0.9
# A VIVE tracker's noise is sub-millimetre (fixtures/vive_libsurvive: 0.15-0.27 mm in motion), so
# more than 2 mm RMS of high-frequency motion on a fused pose is noise the fusion let through.
JITTER_MAX_MM = 2.0
# Below this confidence (0..1) the camera clock offset is a guess, not a measurement.
CLOCK_CONFIDENCE_MIN = 0.5
# A frame this close to an accepted tracker sample has a measured pose, not a bridged one.
MEASURED_GAP_MS = 20.0

# Frozen frames. ``frame_change`` is measured on a grey copy area-averaged to QC_IMAGE_WIDTH_PX,
# by ingest and curate alike (the same unit: grey levels of that copy). A camera that repeats its
# image decodes to a change of ~0. The real photos of fixtures/aruco_photos (640 px webcam) give
# the floor a live image cannot go under: their sensor noise (robust Laplacian estimate) is
# 0.5-1.7 grey levels, 0.12-0.43 on the 160 px copy, so two live frames of a still scene differ
# by 0.14-0.49; shifting them by 0.1 px of the copy (a third of the smallest motion that counts
# as "moved", below) changes them by 0.49-1.7. 0.2 is under all of those moving values by over
# 2x and far above a repeated frame.
QC_IMAGE_WIDTH_PX = 160
FROZEN_CHANGE_GREY = 0.2
# A camera that moved more than this between two frames must show a different image: 0.3 deg is
# ~0.3 px of the 160 px copy of a wide-angle (~150 deg) camera, 2 mm at 0.4 m about the same.
MOVED_M = 0.002
MOVED_DEG = 0.3

# Tracker jumps and flips: what the viewer and curate call a pose that cannot be motion (the
# fusion's own gate, umi_ingest.fusion.config, decides what it rejects; these only judge). The
# real handheld tracker of fixtures/vive_libsurvive accelerates up to 12 m/s^2 and 70 rad/s^2,
# which moves a pose off its straight path by at most 8 mm and 4.5 deg within one 30 Hz frame
# (a * dt^2), less between 200 Hz samples; its real glitches are 5-37 cm and 10-68 deg. A jump is
# more than 2 cm, a flip more than 10 deg: over twice what a hand can do, under every real glitch.
JUMP_M = 0.02
FLIP_DEG = 10.0


def qc_image(gray: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """``gray`` area-averaged to :data:`QC_IMAGE_WIDTH_PX` wide (aspect kept): the image every
    image QC measure is taken on."""
    h, w = gray.shape[:2]
    size = (QC_IMAGE_WIDTH_PX, max(1, round(h * QC_IMAGE_WIDTH_PX / w)))
    return np.asarray(cv2.resize(gray, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def frame_change(prev: npt.NDArray[np.uint8], cur: npt.NDArray[np.uint8]) -> float:
    """Mean absolute grey-level difference of two :func:`qc_image` copies."""
    return float(cv2.norm(cur, prev, cv2.NORM_L1)) / cur.size


def frozen(change: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """bool per frame: its image is the previous one again (NaN, no previous frame: not frozen)."""
    return np.asarray(np.nan_to_num(change, nan=np.inf) < FROZEN_CHANGE_GREY)


def moved(T_world_x: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """bool per frame: pose ``T_world_x`` (N, 4, 4) moved more than :data:`MOVED_M` or
    :data:`MOVED_DEG` since the previous frame; the first frame, and NaN poses, count as not."""
    d = np.linalg.norm(np.diff(T_world_x[:, :3, 3], axis=0), axis=1)
    R = np.swapaxes(T_world_x[:-1, :3, :3], 1, 2) @ T_world_x[1:, :3, :3]
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    with np.errstate(invalid="ignore"):  # NaN compares False: a NaN pose did not move
        step = (d > MOVED_M) | (angle > np.deg2rad(MOVED_DEG))
    return np.concatenate([[False], np.asarray(step, dtype=bool)])
