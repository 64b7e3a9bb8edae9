"""Gripper width per camera frame: from the two ArUco finger tags, or from an encoder log.

Conventions, stated once:

- Images are 8-bit grayscale ``(H, W)`` arrays in the camera's full resolution, pixel ``(u, v)``
  centred at integer ``(u, v)`` (OpenCV). Intrinsics are a ``session.json`` ``intrinsics`` object.
- A tag's position is the centre of its black marker square in the camera's optical frame, metres,
  from its own pose (``cv2.solvePnP`` with ``SOLVEPNP_IPPE_SQUARE``); the *tag distance* is the 3D
  distance between the two tag centres. It is turned into a width by a linear map, the gripper's
  ``width_calibration`` (``tag_distance_at_min_m -> width_min_m``, ``..._max_m -> width_max_m``)
  or, without one, the robust min/max of the distances seen mapped onto the mechanical range
  (UMI's calibration: this assumes the clip fully closes and fully opens the gripper).
- Times are int64 ns on one clock (the frames' exposure times on the host clock). A frame is
  *measured* when both tags were found; unmeasured frames are bridged by linear interpolation
  between the measurements around them when those are at most ``max_bridge_s`` apart (0.2 s,
  CONTRACTS section 2), and are invalid otherwise. Nothing is extrapolated past the first or last
  measurement. ``gap_ms`` is the time from the frame to the farther of the two measurements used
  (0 when measured at the frame); for an invalid frame it is the same quantity over whichever
  neighbouring measurements exist (NaN when there are none). Widths are NaN where not valid.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from schemas.mcap_format import GripperState

__all__ = [
    "SOURCE_FINGER_TAGS",
    "SOURCE_ENCODER",
    "DEFAULT_ROI",
    "DEFAULT_MAX_DETECT_WIDTH_PX",
    "MIN_DETECTION_RATE",
    "TagWidthMeter",
    "GripperWidths",
    "LinearCalibration",
    "widths_from_distances",
    "widths_from_encoder",
]

SOURCE_FINGER_TAGS = int(GripperState.SOURCE_FINGER_TAGS)
SOURCE_ENCODER = int(GripperState.SOURCE_ENCODER)

# (x0, y0, x1, y1) as fractions of the image: the fingers sit in the lower part of a wrist
# camera's view. Half the image leaves room for other mounts and lenses; a miss falls back to
# the full frame.
DEFAULT_ROI = (0.0, 0.5, 1.0, 1.0)
# Detection runs on the ROI downscaled to at most this width; corners are then refined on the
# full-resolution image, which keeps sub-millimetre widths (tests/test_width.py measures it).
DEFAULT_MAX_DETECT_WIDTH_PX = 720
MIN_DETECTION_RATE = 0.9  # UMI warns below this
# A tag distance this far outside the calibrated range is a misdetection, not a width.
DEFAULT_GATE_M = 0.01


class TagWidthMeter:
    """Measures the distance between a gripper's two finger tags in one grayscale frame.

    ``intrinsics``: the camera's ``session.json`` intrinsics (``fx fy cx cy``, ``distortion_model``
    ``none`` / ``plumb_bob`` / ``fisheye``, ``distortion``). ``tag_ids``: the two finger tag ids.
    ``width_calibration``: the gripper's, when known; it only gates implausible distances here
    (more than ``gate_m`` outside its range), the width itself comes from
    :func:`widths_from_distances`. ``dictionary``: a ``cv2.aruco.DICT_*`` id or a
    ``cv2.aruco.Dictionary``. ``roi``: fractions ``(x0, y0, x1, y1)`` of the image searched first, or
    None for the full frame; ``full_frame_fallback`` searches the whole image when the ROI does not
    hold both tags. ``max_detect_width_px``: the ROI is downscaled to at most this width for
    detection (None: never); corners are refined on the full-resolution image either way.
    """

    def __init__(
        self,
        intrinsics: Mapping,
        tag_ids: Sequence[int],
        tag_size_m: float,
        width_calibration: Mapping | None = None,
        *,
        dictionary: int | cv2.aruco.Dictionary = cv2.aruco.DICT_4X4_50,
        roi: tuple[float, float, float, float] | None = DEFAULT_ROI,
        full_frame_fallback: bool = True,
        max_detect_width_px: int | None = DEFAULT_MAX_DETECT_WIDTH_PX,
        gate_m: float = DEFAULT_GATE_M,
        detector_parameters: cv2.aruco.DetectorParameters | None = None,
    ):
        if len(tag_ids) != 2 or tag_ids[0] == tag_ids[1]:
            raise ValueError(f"tag_ids must be two different ids, got {list(tag_ids)}")
        self.tag_ids = (int(tag_ids[0]), int(tag_ids[1]))
        self.tag_size_m = float(tag_size_m)
        self.width = int(intrinsics["width"])
        self.height = int(intrinsics["height"])
        self.K = np.array(
            [
                [intrinsics["fx"], 0.0, intrinsics["cx"]],
                [0.0, intrinsics["fy"], intrinsics["cy"]],
                [0.0, 0.0, 1.0],
            ]
        )
        self.distortion_model = intrinsics.get("distortion_model", "none")
        d = np.asarray(intrinsics.get("distortion") or [], dtype=np.float64)
        if self.distortion_model == "none":
            self.D = np.zeros(5)
        elif self.distortion_model == "plumb_bob":
            self.D = np.pad(d, (0, max(0, 5 - len(d))))
        elif self.distortion_model == "fisheye":
            if len(d) != 4:
                raise ValueError(f"fisheye distortion takes 4 coefficients, got {len(d)}")
            self.D = d
        else:
            raise ValueError(f"unknown distortion_model {self.distortion_model!r}")
        self.roi = roi
        self.full_frame_fallback = full_frame_fallback
        self.max_detect_width_px = max_detect_width_px
        self.gate = None
        if width_calibration is not None:
            lo, hi = sorted(
                (width_calibration["tag_distance_at_min_m"], width_calibration["tag_distance_at_max_m"])
            )
            self.gate = (lo - gate_m, hi + gate_m)
        if isinstance(dictionary, int):
            dictionary = cv2.aruco.getPredefinedDictionary(dictionary)
        params = detector_parameters or cv2.aruco.DetectorParameters()
        if detector_parameters is None:
            # Sub-pixel corners on the detection image; full-resolution refinement follows.
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        h = 0.5 * self.tag_size_m
        # IPPE_SQUARE's required order, which is ArUco's corner order (TL, TR, BR, BL).
        self._object_points = np.array(
            [[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64
        )

    # --- detection ------------------------------------------------------------------------

    def detect(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        """All markers found, as ``{id: (4, 2) float corners}`` in full-image pixels.

        Searches the ROI first and, when it lacks one of this gripper's tags, the full frame.
        """
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"expected an 8-bit grayscale (H, W) image, got {gray.dtype} {gray.shape}")
        found = self._detect_in(gray, self._roi_box(gray.shape))
        if self.full_frame_fallback and self.roi is not None:
            if not all(t in found for t in self.tag_ids):
                full = self._detect_in(gray, (0, 0, gray.shape[1], gray.shape[0]))
                found = {**found, **full}
        return found

    def _roi_box(self, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        h, w = shape
        if self.roi is None:
            return 0, 0, w, h
        x0, y0, x1, y1 = self.roi
        return int(x0 * w), int(y0 * h), int(np.ceil(x1 * w)), int(np.ceil(y1 * h))

    def _detect_in(self, gray: np.ndarray, box: tuple[int, int, int, int]) -> dict[int, np.ndarray]:
        x0, y0, x1, y1 = box
        crop = gray[y0:y1, x0:x1]
        scale = 1.0
        if self.max_detect_width_px and crop.shape[1] > self.max_detect_width_px:
            scale = self.max_detect_width_px / crop.shape[1]
            small = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        else:
            small = crop
        corners, ids, _ = self._detector.detectMarkers(small)
        if ids is None:
            return {}
        out = {}
        for c, i in zip(corners, ids.ravel(), strict=True):
            c = c.reshape(4, 2).astype(np.float64)
            if scale != 1.0:
                # INTER_AREA maps full-res u to (u + 0.5) * scale - 0.5.
                c = (c + 0.5) / scale - 0.5
            out[int(i)] = c + (x0, y0)
        if scale != 1.0:
            out = self._refine_full_res(gray, out, scale)
        return out

    def _refine_full_res(
        self, gray: np.ndarray, corners: dict[int, np.ndarray], scale: float
    ) -> dict[int, np.ndarray]:
        """Corners found at low resolution, refined on the full image (only our tags: cheap)."""
        ours = [i for i in self.tag_ids if i in corners]
        if not ours:
            return corners
        pts = np.concatenate([corners[i] for i in ours]).astype(np.float32).reshape(-1, 1, 2)
        side = min(float(np.linalg.norm(np.diff(corners[i], axis=0, append=corners[i][:1]), axis=1).min()) for i in ours)
        # A window well inside one marker cell (a 4x4 marker is 6 cells across) and bigger than
        # the low-resolution error.
        win = int(np.clip(side / 12.0, 2.0 / scale, 12))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
        cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), criteria)
        refined = pts.reshape(-1, 4, 2).astype(np.float64)
        return {**corners, **{i: refined[k] for k, i in enumerate(ours)}}

    # --- geometry -------------------------------------------------------------------------

    def tag_centre(self, corners: np.ndarray) -> np.ndarray | None:
        """(3,) centre of a tag in the camera frame (metres) from its (4, 2) pixel corners."""
        img = np.asarray(corners, dtype=np.float64).reshape(4, 1, 2)
        K, D = self.K, self.D
        if self.distortion_model == "fisheye":
            img = cv2.fisheye.undistortPoints(img, K, D, P=K)
            D = np.zeros(5)
        ok, _, tvec = cv2.solvePnP(self._object_points, img, K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok or not np.isfinite(tvec).all() or tvec[2, 0] <= 0:
            return None
        return tvec.ravel()

    def measure(self, gray: np.ndarray) -> tuple[float, tuple[int, ...]]:
        """``(tag distance in metres or NaN, ids of all markers detected)`` for one frame.

        NaN when either tag is missing, its pose fails, or the distance is implausible for the
        calibration (see the class docstring).
        """
        found = self.detect(gray)
        ids = tuple(sorted(found))
        if not all(t in found for t in self.tag_ids):
            return float("nan"), ids
        a, b = (self.tag_centre(found[t]) for t in self.tag_ids)
        if a is None or b is None:
            return float("nan"), ids
        distance = float(np.linalg.norm(b - a))
        if self.gate is not None and not self.gate[0] <= distance <= self.gate[1]:
            return float("nan"), ids
        return distance, ids


# --- widths over time ---------------------------------------------------------------------------


@dataclass(frozen=True)
class LinearCalibration:
    """``width = width_min_m + (d - distance_at_min_m) * slope``; ``origin`` says where it came from:
    ``"session"`` (session.json's ``width_calibration``) or ``"observed"`` (the distances seen)."""

    distance_at_min_m: float
    distance_at_max_m: float
    width_min_m: float
    width_max_m: float
    origin: str

    def __call__(self, distance_m: np.ndarray) -> np.ndarray:
        d0, d1 = self.distance_at_min_m, self.distance_at_max_m
        slope = (self.width_max_m - self.width_min_m) / (d1 - d0)
        return self.width_min_m + (np.asarray(distance_m, dtype=np.float64) - d0) * slope


@dataclass(frozen=True)
class GripperWidths:
    """Per-frame widths; unpacks as ``(width_m, valid, gap_ms, source)``.

    ``source`` is ``umi.GripperState.Source`` (finger tags 1, encoder 2), one value for all
    frames. ``detection_rate``: the fraction of frames measured (tags) or with an encoder sample
    within a frame period (encoder). ``warnings``: human-readable notes for the ingest log.
    """

    width_m: np.ndarray  # float64 (N,), NaN where not valid
    valid: np.ndarray  # bool (N,)
    gap_ms: np.ndarray  # float64 (N,)
    source: int
    detection_rate: float
    calibration: LinearCalibration | None = None
    warnings: list[str] = field(default_factory=list)

    def __iter__(self):
        return iter((self.width_m, self.valid, self.gap_ms, self.source))

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean()) if len(self.valid) else 0.0


def widths_from_distances(
    t_ns: np.ndarray,
    distance_m: np.ndarray,
    calibration: Mapping | None,
    width_range_m: Sequence[float],
    max_bridge_s: float = 0.2,
    *,
    percentiles: tuple[float, float] = (1.0, 99.0),
    min_measured: int = 10,
) -> GripperWidths:
    """Widths from per-frame tag distances (NaN where not measured), see the module docstring.

    ``calibration``: session.json's ``width_calibration``, or None to calibrate from the
    ``percentiles`` of the distances measured here (robust to a few misreads) mapped onto
    ``width_range_m``. Widths are clipped to ``width_range_m``.
    """
    t = _times(t_ns)
    d = np.asarray(distance_m, dtype=np.float64)
    if d.shape != t.shape:
        raise ValueError(f"distance_m has shape {d.shape}, expected {t.shape}")
    lo, hi = float(width_range_m[0]), float(width_range_m[1])
    measured = np.isfinite(d)
    n = len(t)
    rate = float(measured.mean()) if n else 0.0
    warnings = []
    if n and rate < MIN_DETECTION_RATE:
        warnings.append(
            f"finger tags measured in {100 * rate:.1f} % of {n} frames "
            f"(below {100 * MIN_DETECTION_RATE:.0f} %)"
        )
    if calibration is not None:
        cal = LinearCalibration(
            float(calibration["tag_distance_at_min_m"]),
            float(calibration["tag_distance_at_max_m"]),
            float(calibration["width_min_m"]),
            float(calibration["width_max_m"]),
            "session",
        )
    elif measured.sum() >= min_measured:
        d0, d1 = np.percentile(d[measured], percentiles)
        cal = LinearCalibration(float(d0), float(d1), lo, hi, "observed")
        if d1 - d0 < 0.5 * (hi - lo):
            warnings.append(
                f"no width_calibration and the tag distance only spans {1000 * (d1 - d0):.1f} mm "
                f"(mechanical range {1000 * (hi - lo):.1f} mm): the gripper was probably never "
                "fully closed and opened, so widths are unreliable"
            )
    else:
        cal = None
        warnings.append(
            f"no width_calibration and only {int(measured.sum())} measured frames: "
            "cannot calibrate, every width is invalid"
        )
    if cal is None or cal.distance_at_max_m == cal.distance_at_min_m:
        nan = np.full(n, np.nan)
        return GripperWidths(nan, np.zeros(n, bool), nan.copy(), SOURCE_FINGER_TAGS, rate, cal, warnings)
    width = np.clip(cal(d[measured]), lo, hi)
    w, valid, gap = _bridge(t[measured], width, t, _ns(max_bridge_s))
    return GripperWidths(w, valid, gap, SOURCE_FINGER_TAGS, rate, cal, warnings)


def widths_from_encoder(
    encoder_log,
    query_t_ns: np.ndarray,
    max_bridge_s: float = 0.2,
    width_range_m: Sequence[float] | None = None,
) -> GripperWidths:
    """Widths at ``query_t_ns`` from an encoder log (``schemas.raw_logs.EncoderLog`` or any object
    with ``host_time_ns`` and ``width_m``), interpolated between samples at most ``max_bridge_s``
    apart. Duplicated timestamps are averaged and out-of-order rows sorted. Widths are clipped to
    ``width_range_m`` when given."""
    ts = np.asarray(encoder_log.host_time_ns, dtype=np.int64)
    ws = np.asarray(encoder_log.width_m, dtype=np.float64)
    keep = np.isfinite(ws)
    ts, ws = ts[keep], ws[keep]
    ts, inverse = np.unique(ts, return_inverse=True)
    ws = np.bincount(inverse, weights=ws, minlength=len(ts)) / np.bincount(inverse, minlength=len(ts))
    if width_range_m is not None:
        ws = np.clip(ws, float(width_range_m[0]), float(width_range_m[1]))
    t = _times(query_t_ns)
    w, valid, gap = _bridge(ts, ws, t, _ns(max_bridge_s))
    n = len(t)
    period = np.median(np.diff(t)) if n > 1 else 0
    near = np.isfinite(gap) & (gap <= max(period, 1) / 1e6)
    rate = float(near.mean()) if n else 0.0
    warnings = []
    if n and valid.mean() < MIN_DETECTION_RATE:
        warnings.append(f"encoder widths valid on {100 * valid.mean():.1f} % of {n} frames")
    return GripperWidths(w, valid, gap, SOURCE_ENCODER, rate, None, warnings)


def _times(t_ns) -> np.ndarray:
    t = np.asarray(t_ns)
    if t.ndim != 1:
        raise ValueError(f"times must be 1-D, got shape {t.shape}")
    t = t.astype(np.int64)
    if len(t) > 1 and (np.diff(t) < 0).any():
        raise ValueError("times must be non-decreasing")
    return t


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _bridge(
    ts: np.ndarray, vs: np.ndarray, tq: np.ndarray, max_gap_ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values at ``tq`` from samples ``(ts, vs)`` (``ts`` sorted, unique): exact where sampled,
    linear between samples at most ``max_gap_ns`` apart, else NaN and invalid."""
    n = len(ts)
    value = np.full(len(tq), np.nan)
    gap = np.full(len(tq), np.nan)
    if n == 0:
        return value, np.zeros(len(tq), bool), gap
    j = np.searchsorted(ts, tq, side="right")  # ts[j - 1] <= tq < ts[j]
    prev, nxt = j - 1, np.minimum(j, n - 1)
    has_prev, has_next = j > 0, j < n
    # Differences in int64 first: times near 1.7e18 ns lose precision as float64.
    dt_prev = np.where(has_prev, tq - ts[np.maximum(prev, 0)], 0).astype(np.float64)
    dt_next = np.where(has_next, ts[nxt] - tq, 0).astype(np.float64)
    exact = has_prev & (dt_prev == 0)
    span = dt_prev + dt_next
    bridged = ~exact & has_prev & has_next & (span <= max_gap_ns)
    value[exact] = vs[prev[exact]]
    a = dt_prev[bridged] / span[bridged]
    value[bridged] = (1 - a) * vs[prev[bridged]] + a * vs[nxt[bridged]]
    any_side = has_prev | has_next
    gap[any_side] = np.maximum(dt_prev, dt_next)[any_side] / 1e6
    gap[exact] = 0.0
    return value, exact | bridged, gap
