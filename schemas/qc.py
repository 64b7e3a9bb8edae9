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

import warnings

import cv2
import numpy as np
import numpy.typing as npt
from scipy.signal import firwin

__all__ = [
    "FLAG_NAMES",
    "INGEST_FLAGS",
    "LEGACY_FLAG_NAMES",
    "canonical_flag",
    "canonical_flags",
    "TAG_DETECTION_MIN",
    "JITTER_MAX_MM",
    "JITTER_BAND_HZ",
    "JITTER_FILTER_S",
    "JITTER_WINDOW_S",
    "JITTER_MIN_S",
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
    "runs",
    "frame_rate_hz",
    "jitter_per_frame",
    "jitter_min_frames",
    "jitter_spans",
    "jitter_held_mm",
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
# Jitter (:func:`jitter_per_frame`): the TCP path's broadband noise, measured where no hand
# motion has power. Voluntary hand motion, shaking an object included, stays under ~7 Hz (the
# fastest deliberate oscillation a hand holds is 5-7 Hz; physiological tremor above it is tens of
# micrometres), while tracker noise the fusion let through is spread up to the frame rate's
# Nyquist. So the path is high-passed above JITTER_BAND_HZ (a 0.5 s FIR: under 0.5 % gain at or
# below 6 Hz, so a +-2 cm, 5 Hz shake leaves under 0.1 mm), and the power left is read as white noise
# of the same power spread over the whole band (divided by the filter's noise gain): a 3-D RMS of
# noise, robust over 1 s (the window's median ignores the frame or two where a motion starts or
# stops abruptly, which is broadband too), flagged when over 2 mm for 0.5 s: a VIVE's noise is
# sub-millimetre, so more is noise the fusion let through; 0.5 s held is no single burst. The
# real tracks of fixtures/vive_libsurvive, fused at 30 Hz (umi_ingest.fusion), hold
# (jitter_held_mm): 0.04 and 0.36 mm on the two still devices, 1.0 mm on the handheld VIVE
# Tracker (nan_crash_windows T20, 1.6 m/s at p95); only the Index controller swung at ~6 m/s
# (haagh KN1, far faster than a gripper moves) passes 2 mm (3.3 mm). A fit to the path (the
# 0.3 s quadratic of before) cannot tell a 5 Hz shake, which it cannot follow, from noise; a band
# above every hand motion can.
JITTER_MAX_MM = 2.0
JITTER_BAND_HZ = 10.0
JITTER_FILTER_S = 0.5
JITTER_WINDOW_S = 1.0
JITTER_MIN_S = 0.5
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
# Measured against the steps around it (curate.detect_pose._step_residuals), a step departs from
# the median step on either side by a * dt^2; a hand shaking an object (5 Hz, +-2 cm: 20 m/s^2)
# turns its step by the whole 2 cm within a frame, but follows a smooth (cubic) motion through
# the neighbouring steps to 3.5 mm, which a glitch does not: a step is a jump only when it departs
# from both.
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


def runs(mask: npt.ArrayLike, min_len: int = 1) -> list[tuple[int, int]]:
    """Half-open ``(start, end)`` runs of True in ``mask`` at least ``min_len`` long."""
    m = np.r_[False, np.asarray(mask, bool), False]
    d = np.diff(m.astype(np.int8))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(int(s), int(e)) for s, e in zip(starts, ends, strict=True) if e - s >= min_len]


def frame_rate_hz(t_ns: npt.NDArray[np.int64]) -> float:
    """Frame rate from the median frame interval (30 Hz, the UMI rig's, for a single frame)."""
    dt = np.diff(np.asarray(t_ns, np.int64)).astype(np.float64)
    return 1e9 / float(np.median(dt)) if dt.size else 30.0


def _jitter_filter(fps: float) -> npt.NDArray[np.float64] | None:
    """The high-pass FIR above :data:`JITTER_BAND_HZ` at ``fps`` (None where the frame rate's
    Nyquist leaves no band above it to measure in)."""
    if fps / 2 <= JITTER_BAND_HZ * 1.2:
        return None
    taps = max(5, int(round(JITTER_FILTER_S * fps)) | 1)
    # One minus a low-pass of unit DC gain: exactly blind to where the path is (metres from the
    # origin) and, being symmetric, to a steady velocity; firwin's own high-pass leaks ~0.3 %.
    h = -np.asarray(firwin(taps, JITTER_BAND_HZ, fs=fps), np.float64)
    h[taps // 2] += 1.0
    return h


def jitter_per_frame(
    T_world_tcp: npt.NDArray[np.float64], valid: npt.NDArray[np.bool_], fps: float
) -> npt.NDArray[np.float64]:
    """Per frame, the 3-D RMS (mm) of the white noise whose power above :data:`JITTER_BAND_HZ`
    the TCP path holds, robust over a window of :data:`JITTER_WINDOW_S` centred on the frame;
    NaN where the filter does not fit in a run of valid frames, and everywhere for a frame rate
    with no band above :data:`JITTER_BAND_HZ`.

    The window's median squared high-passed position, scaled to a mean for Gaussian noise in
    3-D (mean / median of chi-square(3) = 3 / 2.366) and by the filter's white-noise gain
    (sum of its squared taps): noise is in every frame, while an abrupt start or stop of a real
    motion leaves power at only a frame or two, which the median ignores."""
    n = len(T_world_tcp)
    out = np.full(n, np.nan)
    h = _jitter_filter(fps)
    if h is None:
        return out
    k = len(h)
    half = max(1, int(round(JITTER_WINDOW_S * fps / 2)))
    for s, e in runs(valid, k + 2):
        p = T_world_tcp[s:e, :3, 3]
        hp = np.stack([np.convolve(p[:, i], h, mode="valid") for i in range(3)], axis=1)
        sq = np.full(e - s, np.nan)
        sq[k // 2 : k // 2 + len(hp)] = np.sum(hp**2, axis=1)
        # Each frame's window, cut at the run's ends (NaN padding, which the median skips).
        padded = np.concatenate([np.full(half, np.nan), sq, np.full(half, np.nan)])
        windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # windows of NaN only: unmeasured
            med = np.nanmedian(windows, axis=1)
        out[s:e] = np.sqrt(med * 3 / 2.366 / float(np.sum(h**2))) * 1e3
    return out


def jitter_min_frames(fps: float) -> int:
    """Frames that :data:`JITTER_MIN_S` spans at ``fps`` (at least one)."""
    return max(1, int(round(JITTER_MIN_S * fps)))


def jitter_spans(jitter_mm: npt.NDArray[np.float64], fps: float) -> list[tuple[int, int]]:
    """Half-open frame spans where :func:`jitter_per_frame` is over :data:`JITTER_MAX_MM` for at
    least :data:`JITTER_MIN_S` (NaN, unmeasured, counts as not over)."""
    return runs(np.nan_to_num(jitter_mm) > JITTER_MAX_MM, jitter_min_frames(fps))


def jitter_held_mm(jitter_mm: npt.NDArray[np.float64], fps: float) -> float:
    """The largest jitter (mm) held for at least :data:`JITTER_MIN_S`: the maximum over every
    :func:`jitter_min_frames` consecutive frames of their smallest :func:`jitter_per_frame` (NaN
    counts as 0); 0 for an episode shorter than that. It is over :data:`JITTER_MAX_MM` exactly
    when :func:`jitter_spans` finds a span, so one number in the catalog says whether the
    detector flags the episode."""
    j = np.nan_to_num(np.asarray(jitter_mm, np.float64), nan=0.0)
    k = jitter_min_frames(fps)
    if len(j) < k:
        return 0.0
    held = np.lib.stride_tricks.sliding_window_view(j, k).min(axis=1)
    return float(held.max())
