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
  ``schemas/external_v1.md`` section 2), and are invalid otherwise. Nothing is extrapolated past the
  first or last measurement. ``gap_ms`` is the time from the frame to the farther of the two
  measurements used (0 when measured at the frame); for an invalid frame it is the same quantity
  over whichever neighbouring measurements exist (NaN when there are none). Widths are NaN where not
  valid.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from schemas.intrinsics import Intrinsics
from schemas.mcap_format import GripperState
from umi_ingest.camera.pyramid import halve
from umi_ingest.width.corners import (
    min_side,
    refine_corners_by_edges,
    refine_many_by_edges,
    refine_with_status,
)
from umi_ingest.width.pattern import MarkerPattern, all_match

__all__ = [
    "SOURCE_FINGER_TAGS",
    "SOURCE_ENCODER",
    "DEFAULT_ROI",
    "DEFAULT_MAX_DETECT_WIDTH_PX",
    "DEFAULT_MIN_TAG_PX",
    "REFINE_METHODS",
    "refine_corners_by_edges",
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
# Until the tags have been seen, detection runs on the ROI halved down to about this width.
DEFAULT_MAX_DETECT_WIDTH_PX = 720
# Once seen, detection runs as small as keeps the tags at least this wide: well above what ArUco
# needs to read a 4x4 code; tests/test_width.py checks the widths against full resolution.
DEFAULT_MIN_TAG_PX = 32
# Crop margin around where a tag was in the previous frame, in tag sides: fingers closing at
# ~0.3 m/s move a tag ~10 mm between 30 Hz frames, under 0.75 of a 15 mm tag; tighter crops also
# starve ArUco's adaptive threshold of background. A miss costs only a search of the ROI.
DEFAULT_TRACK_MARGIN = 0.75
MIN_DETECTION_RATE = 0.9  # UMI warns below this
REFINE_METHODS = ("edges", "subpix", "none")
# Below this many pixels per marker cell the edge search window (0.4 cells) is too narrow to be
# trusted, and corners are refined by cornerSubPix instead.
MIN_EDGE_CELL_PX = 4.0
# A tag distance this far outside the calibrated range is a misdetection, not a width.
DEFAULT_GATE_M = 0.01
_NO_DISTORTION = np.zeros(5)  # corners are undistorted before the pose is solved


class TagWidthMeter:
    """Measures the distance between a gripper's two finger tags in one grayscale frame.

    ``intrinsics``: the camera's ``session.json`` intrinsics (``fx fy cx cy``, ``distortion_model``
    ``none`` / ``plumb_bob`` / ``fisheye``, ``distortion``). ``tag_ids``: the two finger tag ids.
    ``width_calibration``: the gripper's, when known; here it only gates implausible distances
    (more than ``gate_m`` outside its range), the width itself comes from
    :func:`widths_from_distances`. ``dictionary``: a ``cv2.aruco.DICT_*`` id or a
    ``cv2.aruco.Dictionary``.

    Speed: detection runs on ``roi`` (fractions ``(x0, y0, x1, y1)`` of the image, None for the
    whole frame), and on the whole frame only when the ROI lacks one of the tags
    (``full_frame_fallback``). It also runs on the image halved ``k`` times: until both tags have
    been seen, to at most about ``max_detect_width_px`` wide; then as often as keeps the smaller
    tag at least ``min_tag_px`` pixels wide (finger tags are rigid in the camera, so their size
    hardly changes; at 1440x1080 the simulator's 154 px tags are found at a quarter of the
    resolution). With ``track``, a frame first looks for both tags in crops around where they were
    in the previous frame (``track_margin`` tag sides around each), and searches the ROI only when
    that misses one; so ``measure`` reports only this gripper's tags while it tracks. With
    ``follow`` (and ``refine="edges"``), a frame first skips the detector altogether: both tags'
    edges are re-fitted from where they were and kept when the fit converges and each marker's
    cells read as its id (``tag_pattern``); see :meth:`_follow`. Accuracy
    does not depend on that scale: corners are always refined on the full-resolution image
    (``refine``: ``"edges"``, see :func:`refine_corners_by_edges`; ``"subpix"``,
    ``cv2.cornerSubPix``; ``"none"``). The detector is stateful only through that scale
    (``tag_side_px``) and the tracked corners.
    """

    def __init__(
        self,
        intrinsics: Mapping | Intrinsics,
        tag_ids: Sequence[int],
        tag_size_m: float,
        width_calibration: Mapping | None = None,
        *,
        dictionary: int | cv2.aruco.Dictionary = cv2.aruco.DICT_4X4_50,
        roi: tuple[float, float, float, float] | None = DEFAULT_ROI,
        full_frame_fallback: bool = True,
        max_detect_width_px: int | None = DEFAULT_MAX_DETECT_WIDTH_PX,
        min_tag_px: float | None = DEFAULT_MIN_TAG_PX,
        gate_m: float = DEFAULT_GATE_M,
        refine: str = "edges",
        detector_parameters: cv2.aruco.DetectorParameters | None = None,
        track: bool = True,
        track_margin: float = DEFAULT_TRACK_MARGIN,
        follow: bool = True,
    ):
        if refine not in REFINE_METHODS:
            raise ValueError(f"refine must be one of {REFINE_METHODS}, got {refine!r}")
        self.refine = refine
        if len(tag_ids) != 2 or tag_ids[0] == tag_ids[1]:
            raise ValueError(f"tag_ids must be two different ids, got {list(tag_ids)}")
        self.tag_ids = (int(tag_ids[0]), int(tag_ids[1]))
        self.tag_size_m = float(tag_size_m)
        self.intrinsics = (
            intrinsics if isinstance(intrinsics, Intrinsics) else Intrinsics.from_json(intrinsics)
        )
        self.width, self.height = self.intrinsics.width, self.intrinsics.height
        self.K = self.intrinsics.K
        self.roi = roi
        self.full_frame_fallback = full_frame_fallback
        self.max_detect_width_px = max_detect_width_px
        self.min_tag_px = min_tag_px
        self.tag_side_px: float | None = None  # smaller tag's side, full resolution, last seen
        self.track = track
        self.track_margin = track_margin
        self.follow = follow and track
        self._last: dict[int, np.ndarray] = {}  # both tags' corners in the previous frame
        self._before: dict[int, np.ndarray] = {}  # ... and in the frame before, when tracked
        self.frames_followed = 0  # frames whose tags were re-fitted without the detector
        self.gate = None
        if width_calibration is not None:
            lo, hi = sorted(
                (
                    width_calibration["tag_distance_at_min_m"],
                    width_calibration["tag_distance_at_max_m"],
                )
            )
            self.gate = (lo - gate_m, hi + gate_m)
        if isinstance(dictionary, int):
            dictionary = cv2.aruco.getPredefinedDictionary(dictionary)
        params = detector_parameters or cv2.aruco.DetectorParameters()
        if detector_parameters is None:
            # Sub-pixel corners on the detection image; full-resolution refinement follows.
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        self._track_detector = self._detector
        if detector_parameters is None:
            # The tracking mosaic holds tags min_tag_px..2*min_tag_px wide (see _halvings), a
            # cell or two per threshold window of 3 and 13 px; ArUco's third default window (23
            # px) costs half the call there and merges candidates on so small a canvas (on the
            # benchmark's frames it found 860 of 926 tags against 922 without it).
            track_params = cv2.aruco.DetectorParameters()
            track_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            track_params.adaptiveThreshWinSizeMax = 13
            self._track_detector = cv2.aruco.ArucoDetector(dictionary, track_params)
        self._cells = int(dictionary.markerSize) + 2 * int(params.markerBorderBits)
        self._patterns = {
            t: MarkerPattern(dictionary, t, int(params.markerBorderBits)) for t in self.tag_ids
        }
        h = 0.5 * self.tag_size_m
        # IPPE_SQUARE's required order, which is ArUco's corner order (TL, TR, BR, BL).
        self._object_points = np.array(
            [[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64
        )

    # --- detection ------------------------------------------------------------------------

    def detect(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        """All markers found, as ``{id: (4, 2) float corners}`` in full-image pixels, refined.

        While tracking: the two tags followed without the detector (:meth:`_follow`), else found
        in crops around their last corners. Otherwise, or when that misses: the ROI, then, when
        it lacks one of this gripper's tags, the full frame.
        """
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(
                f"expected an 8-bit grayscale (H, W) image, got {gray.dtype} {gray.shape}"
            )
        if gray.shape != (self.height, self.width):
            # Intrinsics only hold at the resolution they were calibrated at.
            raise ValueError(
                f"image is {gray.shape[1]}x{gray.shape[0]}, the intrinsics are for "
                f"{self.width}x{self.height}"
            )
        followed = self._follow(gray)
        if followed:
            self._before, self._last = self._last, followed
            self.frames_followed += 1
            return dict(followed)
        found = self._detect_around_last(gray)
        if not found:
            found = self._detect_in(gray, self._roi_box(gray.shape))
        if self.full_frame_fallback and self.roi is not None:
            if not all(t in found for t in self.tag_ids):
                found = {**found, **self._detect_in(gray, (0, 0, gray.shape[1], gray.shape[0]))}
        refined = self._refine_all(gray, found)
        both = all(t in refined for t in self.tag_ids)
        last = {t: refined[t] for t in self.tag_ids} if both and self.track else {}
        self._before, self._last = (self._last if last else {}), last
        return refined

    def _follow(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        """Both tags re-fitted from where they were, without the detector, else ``{}``.

        Each tag's edges are fitted from its previous corners moved on by their last motion
        (fingers move smoothly), and kept only when the fit converged and the marker's cells
        read as its id (``tag_pattern``); otherwise the frame goes to the detector. Converged
        means the last of up to three passes moved the corners by under 5 % of its window: with
        the detector's looser stop (a quarter), where the start lies still shows in the result
        (up to 0.14 mm of tag distance at 480x360 against the detector's start; 0.12 mm, within
        the two searches' own scatter, at 5 %). Skipping the detector halves the cost of a frame
        (0.6 against 1.1 ms at 1440x1080, benchmark frames).
        """
        if not (self.follow and self._last):
            return {}
        starts = []
        for t in self.tag_ids:
            c, before = self._last[t], self._before.get(t)
            starts.append(c if before is None else 2.0 * c - before)
        if not all(self._by_edges(c) for c in starts):
            return {}
        refined, converged = refine_with_status(gray, starts, self._cells, passes=3, settle=0.05)
        if not converged.all():
            return {}
        out = dict(zip(self.tag_ids, refined, strict=True))
        if not all_match(gray, [self._patterns[t] for t in out], list(out.values())):
            return {}
        return out

    def _detect_around_last(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        """Both tags from crops around where they were in the previous frame, else ``{}``.

        Finger tags move only as the fingers open and close, a fraction of their size per frame,
        so a crop of about three tag widths finds them at a tenth of the ROI's cost.
        """
        if not self._last:
            return {}
        k = self._halvings(0)
        step = 1 << k
        tiles, origins = [], []
        for t in self.tag_ids:
            corners = self._last[t]
            margin = max(self.track_margin * min_side(corners), 8.0)
            (u0, v0), (u1, v1) = corners.min(axis=0) - margin, corners.max(axis=0) + margin
            x0, y0 = max(0, int(u0)), max(0, int(v0))
            x1, y1 = min(gray.shape[1], int(np.ceil(u1)) + 1), min(gray.shape[0], int(v1) + 2)
            x1, y1 = x0 + (x1 - x0) // step * step, y0 + (y1 - y0) // step * step
            if x1 <= x0 or y1 <= y0:
                return {}
            tiles.append(halve(gray[y0:y1, x0:x1], k))
            origins.append((x0, y0))
        # Both crops side by side in one image: one detector call costs about as much as one
        # small crop, whatever its size (fixed costs dominate at this size).
        gap = 4
        h = max(t.shape[0] for t in tiles)
        canvas = np.full((h, sum(t.shape[1] for t in tiles) + gap), 255, dtype=np.uint8)
        offsets, x = [], 0
        for tile in tiles:
            canvas[: tile.shape[0], x : x + tile.shape[1]] = tile
            offsets.append(x)
            x += tile.shape[1] + gap
        corners_found, ids, _ = self._track_detector.detectMarkers(canvas)
        if ids is None:
            return {}
        found: dict[int, np.ndarray] = {}
        for c, i in zip(corners_found, ids.ravel(), strict=True):
            c = c.reshape(4, 2).astype(np.float64)
            j = int(np.searchsorted(offsets, c[:, 0].mean(), side="right")) - 1
            c[:, 0] -= offsets[j]
            # Downscaled pixel u covers full-resolution pixels step * u .. step * u + step - 1.
            found[int(i)] = (c + 0.5) * step - 0.5 + origins[j]
        return found if all(t in found for t in self.tag_ids) else {}

    def _roi_box(self, shape: tuple[int, ...]) -> tuple[int, int, int, int]:
        h, w = shape[:2]
        if self.roi is None:
            return 0, 0, w, h
        x0, y0, x1, y1 = self.roi
        return int(x0 * w), int(y0 * h), int(np.ceil(x1 * w)), int(np.ceil(y1 * h))

    def detection_scale(self, width_px: int) -> float:
        """The scale detection runs at on an image (or ROI) ``width_px`` wide, now."""
        return 0.5 ** self._halvings(width_px)

    def _halvings(self, crop_width: int) -> int:
        """How many times to halve the crop for detection (see the class docstring)."""
        if self.min_tag_px and self.tag_side_px:
            if self.tag_side_px < 2 * self.min_tag_px:
                return 0
            return int(np.floor(np.log2(self.tag_side_px / self.min_tag_px)))
        if self.max_detect_width_px and crop_width > self.max_detect_width_px:
            return int(np.ceil(np.log2(crop_width / self.max_detect_width_px)))
        return 0

    def _detect_in(self, gray: np.ndarray, box: tuple[int, int, int, int]) -> dict[int, np.ndarray]:
        """Unrefined corners (full-image pixels) from a possibly downscaled crop."""
        x0, y0, x1, y1 = box
        k = self._halvings(x1 - x0)
        # Powers of two only: 2x2 box averaging is exact, cheap, and keeps pixel centres aligned.
        step = 1 << k
        x1, y1 = x0 + (x1 - x0) // step * step, y0 + (y1 - y0) // step * step
        corners, ids, _ = self._detector.detectMarkers(halve(gray[y0:y1, x0:x1], k))
        if ids is None:
            return {}
        out = {}
        for c, i in zip(corners, ids.ravel(), strict=True):
            # Downscaled pixel u covers full-resolution pixels step * u .. step * u + step - 1.
            c = (c.reshape(4, 2).astype(np.float64) + 0.5) * step - 0.5
            out[int(i)] = c + (x0, y0)
        return out

    def _refine_all(self, gray: np.ndarray, found: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Every marker refined; those large enough for edges in one batch."""
        by_edges = [i for i, c in found.items() if self._by_edges(c)]
        out = {i: self._refine_corners(gray, c) for i, c in found.items() if i not in by_edges}
        if by_edges:
            batch = refine_many_by_edges(gray, [found[i] for i in by_edges], self._cells)
            out.update(zip(by_edges, batch, strict=True))
        return {i: out[i] for i in found}

    def _by_edges(self, corners: np.ndarray) -> bool:
        """Whether a marker this size is refined by its edges (see ``MIN_EDGE_CELL_PX``)."""
        return self.refine == "edges" and min_side(corners) / self._cells >= MIN_EDGE_CELL_PX

    def _refine_corners(self, gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """A marker not refined by its edges: ``cornerSubPix``, or as detected (``"none"``)."""
        if self.refine in ("edges", "subpix"):
            pts = corners.astype(np.float32).reshape(-1, 1, 2)
            # Well inside the marker's border cell, so the window sees one corner only.
            win = int(np.clip(min_side(corners) / (2.0 * self._cells), 2, 12))
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
            cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), criteria)
            return pts.reshape(4, 2).astype(np.float64)
        return corners

    # --- geometry -------------------------------------------------------------------------

    def tag_centre(self, corners: np.ndarray) -> np.ndarray | None:
        """(3,) centre of a tag in the camera frame (metres) from its (4, 2) pixel corners."""
        # Undistort first (to ideal pinhole pixels) and solve without distortion: the same path
        # for both models, and tighter than solvePnP's own few undistortion iterations.
        return self._tag_centres([corners])[0]

    def _tag_centres(self, corners: Sequence[np.ndarray]) -> list[np.ndarray | None]:
        """:meth:`tag_centre` of several tags, their corners undistorted in one call."""
        img = self.intrinsics.undistort_points(np.concatenate(corners)).reshape(-1, 4, 1, 2)
        out: list[np.ndarray | None] = []
        for pts in img:
            ok, _, tvec = cv2.solvePnP(
                self._object_points, pts, self.K, _NO_DISTORTION, flags=cv2.SOLVEPNP_IPPE_SQUARE
            )
            good = ok and np.isfinite(tvec).all() and tvec[2, 0] > 0
            out.append(tvec.ravel() if good else None)
        return out

    def measure(self, gray: np.ndarray) -> tuple[float, tuple[int, ...]]:
        """``(tag distance in metres or NaN, ids of all markers detected)`` for one frame.

        NaN when either tag is missing, its pose fails, or the distance is implausible for the
        calibration (see the class docstring).
        """
        found = self.detect(gray)
        ids = tuple(sorted(found))
        if not all(t in found for t in self.tag_ids):
            return float("nan"), ids
        self.tag_side_px = min(min_side(found[t]) for t in self.tag_ids)
        a, b = self._tag_centres([found[t] for t in self.tag_ids])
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
    frames. ``detection_rate``: the fraction of frames measured (tags), or whose encoder samples
    on both sides are within a frame period (encoder). ``warnings``: notes for the ingest log.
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
        return GripperWidths(
            nan, np.zeros(n, bool), nan.copy(), SOURCE_FINGER_TAGS, rate, cal, warnings
        )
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
    ws = np.bincount(inverse, weights=ws, minlength=len(ts)) / np.bincount(
        inverse, minlength=len(ts)
    )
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
