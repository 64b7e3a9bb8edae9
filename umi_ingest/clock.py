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

import itertools
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import av
import cv2
import numpy as np
from scipy import sparse
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp

from schemas.raw_logs import CameraTimestamps, read_timestamps_csv, read_tracker_log
from schemas.session import load_session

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
    "align_session",
]

SOURCE_ESTIMATED = "estimated"
SOURCE_SESSION_JSON = "session.json"
SOURCE_ARGUMENT = "--offset-ms"

MS = 1_000_000  # ns
SECOND = 1_000_000_000  # ns

# Default part of the image left out at the bottom: the fingers and their tags are rigid with the
# camera there, so their image motion says nothing about the camera's.
DEFAULT_EXCLUDE_BOTTOM = 0.4
DEFAULT_WORK_WIDTH = 320  # px: image motion is measured at about this width whatever the input
DEFAULT_SEARCH_MS = (-200.0, 200.0)


# --------------------------------------------------------------------------------------------
# Device clock -> host clock


@dataclass(frozen=True)
class ClockMap:
    """The affine map from a camera's device clock to the host clock, jitter removed.

    ``host = host_ref_ns + (device - device_ref_ns) / (1 + drift_ppm * 1e-6)``. The jitter figures
    are how late the fitted frames arrived above the envelope, in ns.
    """

    device_ref_ns: int
    host_ref_ns: int
    drift_ppm: float
    n_frames: int  # rows fitted
    n_outliers: int  # rows left out: impossibly early arrivals (a host clock step, a bad stamp)
    jitter_median_ns: float
    jitter_p99_ns: float

    def t_arrival_host_ns(self, device_time_ns) -> np.ndarray:
        """Jitter-free arrival times on the host clock of frames with these device times."""
        d = (np.asarray(device_time_ns, dtype=np.int64) - self.device_ref_ns).astype(np.float64)
        return self.host_ref_ns + np.round(d / (1.0 + self.drift_ppm * 1e-6)).astype(np.int64)

    def to_dict(self) -> dict:
        return {
            "drift_ppm": self.drift_ppm,
            "device_ref_ns": self.device_ref_ns,
            "host_ref_ns": self.host_ref_ns,
            "n_frames": self.n_frames,
            "n_outliers": self.n_outliers,
            "jitter_median_ms": self.jitter_median_ns / MS,
            "jitter_p99_ms": self.jitter_p99_ns / MS,
        }


def device_to_host(timestamps: CameraTimestamps) -> ClockMap:
    """Fit host arrival time against device time with a line under every arrival.

    Transfer jitter only delays arrivals, so the jitter-free arrival is the *lower envelope* of
    ``host(device)``, not a mean fit. Of the lines below all points, the one closest to them on
    average (the linear programme of clock synchronisation, Moon et al. 1999) is the lower convex
    hull's edge above the points' mean device time: precise to a fraction of the jitter's own
    floor, so drift to well under a ppm over a minute. Arrivals far below a robust preliminary
    envelope (earlier than any transfer allows) are left out first, so one bad stamp cannot tilt
    the line. Raises ``ValueError`` without rows.
    """
    device = np.asarray(timestamps.device_time_ns, dtype=np.int64)
    host = np.asarray(timestamps.host_time_ns, dtype=np.int64)
    if len(device) == 0:
        raise ValueError(f"{timestamps.file}: no timestamp rows to fit a device-to-host clock")
    d_ref, h_ref = int(device.min()), int(host[np.argmin(device)])
    # Seconds since the reference, minus the unit slope: y is what the jitter and drift add.
    x = (device - d_ref).astype(np.float64) * 1e-9
    y = (host - h_ref).astype(np.float64) * 1e-9 - x
    if len(x) < 2 or np.ptp(x) <= 0:
        a, b = float(np.min(y)), 0.0
        keep = np.ones(len(x), dtype=bool)
    else:
        keep = _not_impossibly_early(x, y)
        a, b = _lower_hull_line(x[keep], y[keep])
    late = y[keep] - (a + b * x[keep])
    return ClockMap(
        device_ref_ns=d_ref,
        host_ref_ns=h_ref + int(round(a * 1e9)),
        # host = h_ref + a + x (1 + b)  =>  d device / d host = 1 / (1 + b)
        drift_ppm=float((1.0 / (1.0 + b) - 1.0) * 1e6),
        n_frames=int(keep.sum()),
        n_outliers=int((~keep).sum()),
        jitter_median_ns=float(np.median(late) * 1e9),
        jitter_p99_ns=float(np.percentile(late, 99) * 1e9),
    )


def _not_impossibly_early(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Rows not far below a trimmed-regression envelope (refit on the lowest quarter)."""
    keep = np.ones(len(x), dtype=bool)
    for _ in range(5):
        b, a = np.polyfit(x[keep], y[keep], 1)
        r = y - (a + b * x)
        keep = r <= np.quantile(r, 0.25)
        if keep.sum() < 2:
            keep = np.ones(len(x), dtype=bool)
            break
    floor, quarter = np.quantile(r, [0.02, 0.25])
    return r >= floor - max(3.0 * (quarter - floor), 0.5e-3)


def _lower_hull_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) of the lower convex hull's edge above mean(x) (Andrew's monotone chain)."""
    order = np.lexsort((y, x))
    xs, ys = x[order], y[order]
    hull: list[int] = []
    for i in range(len(xs)):
        while len(hull) >= 2:
            j, k = hull[-2], hull[-1]
            # Pop k while it is not strictly below the chord j -> i.
            if (xs[k] - xs[j]) * (ys[i] - ys[j]) - (ys[k] - ys[j]) * (xs[i] - xs[j]) <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    hx, hy = xs[hull], ys[hull]
    if len(hull) < 2 or hx[-1] <= hx[0]:
        return float(np.min(y)), 0.0
    k = int(np.clip(np.searchsorted(hx, np.mean(x), side="right") - 1, 0, len(hull) - 2))
    b = (hy[k + 1] - hy[k]) / (hx[k + 1] - hx[k])
    return float(hy[k] - b * hx[k]), float(b)


# --------------------------------------------------------------------------------------------
# Camera motion from images


@dataclass(frozen=True, eq=False)
class RotationRate:
    """Angular velocity samples of the camera (rad/s, camera frame).

    Sample ``i`` is the mean rate over ``[t_ns[i] - dt_ns[i] / 2, t_ns[i] + dt_ns[i] / 2]``. For
    unpacking, ``t, omega = rate`` yields ``(t_ns, omega)``.
    """

    t_ns: np.ndarray  # int64 (N,)
    omega: np.ndarray  # float64 (N, 3), NaN where unknown
    dt_ns: np.ndarray  # int64 (N,), the interval each sample averages over
    quality: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per sample, method's own
    # Image motion only: the dominant plane's translation per second over its distance (1/s, in
    # the later frame of the pair) and its unit normal (earlier frame), from the homography.
    translation: np.ndarray | None = None
    normal: np.ndarray | None = None

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.t_ns, self.omega))

    def __len__(self) -> int:
        return len(self.t_ns)


class _Lens:
    """Pixels of a (possibly downscaled) image -> normalised image coordinates, undistorted."""

    def __init__(self, intrinsics: Mapping, image_width: int):
        self.K = np.array(
            [
                [intrinsics["fx"], 0.0, intrinsics["cx"]],
                [0.0, intrinsics["fy"], intrinsics["cy"]],
                [0.0, 0.0, 1.0],
            ]
        )
        self.model = intrinsics.get("distortion_model", "none")
        self.dist = np.asarray(intrinsics.get("distortion", []), dtype=np.float64)
        self.scale = image_width / float(intrinsics["width"])
        # One pixel of the downscaled image, in normalised units (RANSAC's threshold).
        self.pixel = 1.0 / (intrinsics["fx"] * self.scale)

    def normalise(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) pixels of the downscaled image -> (N, 2) normalised coordinates."""
        full = (px.astype(np.float64) + 0.5) / self.scale - 0.5  # pixel centres are integers
        if self.model == "plumb_bob" and len(self.dist):
            out = cv2.undistortPoints(full.reshape(-1, 1, 2), self.K, self.dist)
            return out.reshape(-1, 2)
        if self.model == "fisheye" and len(self.dist):
            out = cv2.fisheye.undistortPoints(full.reshape(-1, 1, 2), self.K, self.dist[:4])
            return out.reshape(-1, 2)
        return (full - self.K[:2, 2]) / np.diag(self.K)[:2]


class _PairTracker:
    """Features of one frame tracked into the next, and the camera motion they imply.

    Why a homography: the camera translates in front of a table 0.15-0.6 m away, so most image
    motion comes from translation, and a rotation-only fit would read it as rotation. The table is
    the dominant plane; its homography ``H = R + t n^T / d`` separates rotation from translation.
    Its decomposition leaves two solutions with points in front; both are kept and resolved later
    over the whole sequence (:func:`_resolve_plane_ambiguity`).
    """

    def __init__(self, lens: _Lens, height: int, exclude_bottom: float, n_features: int):
        self.lens = lens
        self.ylim = max(8, int(height * (1.0 - exclude_bottom)))
        self.n_features = n_features
        self.min_points = 12
        # 11 px windows over 4 pyramid levels follow ~40 px of motion between frames at 320 px;
        # larger windows or more features cost more than they add (benchmarks/clock.py).
        self.lk = {"winSize": (11, 11), "maxLevel": 3}

    def features(self, image: np.ndarray) -> np.ndarray:
        """Up to ``n_features`` Shi-Tomasi corners above the excluded band.

        Found at half resolution (a sixth of the cost, and LK refines the positions anyway).
        """
        small = cv2.resize(image[: self.ylim], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        p = cv2.goodFeaturesToTrack(small, self.n_features, 0.01, 4, blockSize=3)
        if p is None:
            return np.zeros((0, 2), np.float32)
        return (p.reshape(-1, 2) * 2.0 + 0.5).astype(np.float32)

    def candidates(self, prev: np.ndarray, cur: np.ndarray, dt_s: float):
        """(solutions, RANSAC inlier ratio) for the camera's motion prev -> cur, or None.

        A solution is (omega rad/s, unit plane normal in prev, |t| / d over the pair, R mapping
        prev to cur, t / d per second); one or two of them.
        """
        p0 = self.features(prev)
        if len(p0) < self.min_points:
            return None
        p1, status, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0.reshape(-1, 1, 2), None, **self.lk)
        p1 = p1.reshape(-1, 2)
        ok = (status.ravel() == 1) & (p1[:, 1] < self.ylim) & (p1[:, 1] >= 0)
        ok &= (p1[:, 0] >= 0) & (p1[:, 0] < cur.shape[1])
        if ok.sum() < self.min_points:
            return None
        b0, b1 = self.lens.normalise(p0[ok]), self.lens.normalise(p1[ok])
        H, inliers = cv2.findHomography(
            b0, b1, cv2.RANSAC, 1.5 * self.lens.pixel, maxIters=500, confidence=0.995
        )
        if H is None or inliers is None or inliers.sum() < self.min_points:
            return None
        inl = inliers.ravel() == 1
        x0 = np.c_[b0[inl], np.ones(inl.sum())]
        n_sol, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
        out, seen = [], []
        for k in range(n_sol):
            if any(np.abs(Rs[k] - Rs[j]).max() < 1e-9 for j in seen):
                continue
            twins = [j for j in range(n_sol) if np.abs(Rs[k] - Rs[j]).max() < 1e-9]
            seen += twins
            # Of (t, n) and (-t, -n), the plane the points lie in front of.
            j = max(twins, key=lambda j: np.mean(x0 @ ns[j].ravel() > 0))
            omega = -cv2.Rodrigues(Rs[j])[0].ravel() / dt_s  # R maps prev to cur
            norm = float(np.linalg.norm(ns[j]))
            t_norm = float(np.linalg.norm(ts[j]))
            if not (norm > 0 and np.isfinite(t_norm)):  # no translation: no plane either
                norm, t_norm = 1.0, 0.0
            t_rate = ts[j].ravel() / dt_s if t_norm > 0 else np.zeros(3)
            out.append((omega, ns[j].ravel() / norm, t_norm, Rs[j], t_rate))
        return out, float(inl.mean())


def _resolve_plane_ambiguity(cands: list, new_chain: list[bool]) -> list[int]:
    """Pick one solution per pair so that the plane normal stays put (a 2-state Viterbi).

    The true plane (the table) keeps its normal from frame to frame, carried by the rotation; the
    wrong solution's normal follows the translation's direction instead. How far a normal turns
    counts in proportion to how well it is known (``|t| / d``: no translation, no normal). A
    pair that does not continue the previous one (``new_chain``) starts afresh.
    """
    n = len(cands)
    choice = [0] * n
    if n == 0:
        return choice
    states = [c if len(c) == 2 else [c[0], c[0]] for c in cands]
    # Ties (a lone pair, no translation) go to the smaller rotation.
    prior = np.array([[1e-9 * np.linalg.norm(s[0]) for s in st] for st in states])
    cost = prior[0].copy()
    back = np.zeros((n, 2), dtype=np.int64)
    for i in range(1, n):
        trans = np.zeros((2, 2))
        for a in range(2 * (not new_chain[i])):
            _, na, ta, Ra, _ = states[i - 1][a]
            predicted = Ra @ na  # the previous normal, seen from the current frame
            for b in range(2):
                _, nb, tb, _, _ = states[i][b]
                trans[a, b] = ta * tb * (1.0 - abs(float(predicted @ nb)))
        total = cost[:, None] + trans + prior[i][None, :]
        back[i] = np.argmin(total, axis=0)
        cost = total.min(axis=0)
    k = int(np.argmin(cost))
    for i in range(n - 1, -1, -1):
        choice[i] = k
        k = int(back[i, k])
    return choice


def decode_gray(
    video: str | os.PathLike, width: int = DEFAULT_WORK_WIDTH, select=None
) -> Iterator[np.ndarray | None]:
    """Grayscale frames of a video, in order, scaled to ``width`` px (aspect kept) by the decoder.

    Pass ``width=0`` for full resolution. With ``select`` (bool per frame), unselected frames are
    decoded (H.264 needs them) but not converted, and come as None. A damaged or truncated file
    ends the frames where decoding fails (the frames before it are good); one that cannot be
    opened raises ``av.FFmpegError``.
    """
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        frames = container.decode(stream)
        for i in itertools.count():
            try:
                frame = next(frames)
            except StopIteration:
                return
            except av.FFmpegError:
                return
            if select is not None and (i >= len(select) or not select[i]):
                yield None
            elif width and frame.width > width:
                h = int(round(frame.height * width / frame.width))
                yield frame.to_ndarray(format="gray", width=width, height=h, interpolation="AREA")
            else:
                yield frame.to_ndarray(format="gray")


def camera_rotation_rate(
    frames: str | os.PathLike | Iterable[np.ndarray],
    intrinsics: Mapping,
    t_ns,
    *,
    select=None,
    exclude_bottom: float = DEFAULT_EXCLUDE_BOTTOM,
    work_width: int = DEFAULT_WORK_WIDTH,
    max_pair_gap_ns: int = 100 * MS,
    n_features: int = 100,
) -> RotationRate:
    """The camera's rotation rate (and translation over plane distance) between frames.

    ``frames``: a video path, or 8-bit grayscale images in video order at any resolution with the
    intrinsics' aspect ratio (full size or already downscaled: pixels are mapped back through the
    scale). Images more than 1.2 times ``work_width`` wide are downscaled to it first. ``intrinsics`` is a
    ``session.json`` intrinsics object (full resolution). ``t_ns``: one time per frame (the
    jitter-free arrivals); ``select``: bool per frame, False frames are skipped unprocessed, which
    is how a caller measures a few high-motion windows only. A pair is two selected frames at most
    ``max_pair_gap_ns`` apart (a lost frame in between is fine). ``exclude_bottom``: the fraction
    of the image height, at the bottom, where the fingers are.

    Returns one sample per pair, at the pair's mid time, with ``translation`` and ``normal`` of
    the dominant plane filled in; ``quality`` is the RANSAC inlier ratio. Cost: about 1 ms of CPU
    per pair at 320 px (features at half resolution, pyramidal LK, homography RANSAC).
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    select = np.ones(len(t_ns), dtype=bool) if select is None else np.asarray(select, dtype=bool)
    if isinstance(frames, (str, os.PathLike)):
        frames = decode_gray(frames, work_width, select)
    tracker: _PairTracker | None = None
    prev, t_prev = None, 0
    mids, dts, cands, quality, new_chain = [], [], [], [], []
    chained = False  # whether the previous pair ended on the frame now in ``prev``
    for i, image in enumerate(frames):
        if i >= len(t_ns):
            break
        if not select[i] or image is None:
            prev = None
            continue
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if image.shape[1] > work_width * 1.2:
            h = int(round(image.shape[0] * work_width / image.shape[1]))
            image = cv2.resize(image, (work_width, h), interpolation=cv2.INTER_AREA)
        if tracker is None:
            lens = _Lens(intrinsics, image.shape[1])
            tracker = _PairTracker(lens, image.shape[0], exclude_bottom, n_features)
        t = int(t_ns[i])
        found = None
        if prev is not None and 0 < t - t_prev <= max_pair_gap_ns:
            found = tracker.candidates(prev, image, (t - t_prev) * 1e-9)
            if found is not None:
                cands.append(found[0])
                quality.append(found[1])
                mids.append(t_prev + (t - t_prev) // 2)
                dts.append(t - t_prev)
                new_chain.append(not chained)
        chained = found is not None
        prev, t_prev = image, t
    choice = _resolve_plane_ambiguity(cands, new_chain)
    chosen = [c[k] for c, k in zip(cands, choice, strict=True)]
    return RotationRate(
        t_ns=np.asarray(mids, dtype=np.int64),
        omega=np.array([c[0] for c in chosen]).reshape(-1, 3),
        dt_ns=np.asarray(dts, dtype=np.int64),
        quality=np.asarray(quality, dtype=np.float64),
        translation=np.array([c[4] for c in chosen]).reshape(-1, 3),
        normal=np.array([c[1] for c in chosen]).reshape(-1, 3),
    )


# --------------------------------------------------------------------------------------------
# Camera motion from the tracker


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """The camera's pose from its tracker, on a uniform grid of the host clock.

    ``quat_xyzw[k]`` is ``R_universe_camera`` and ``p[k]`` the camera centre in the tracking
    universe (m) at ``t_ns[k]``, interpolated (slerp, linear) between clean samples; ``valid[k]``
    is False inside gaps of the clean samples longer than the track's ``max_gap_ns``.
    """

    t_ns: np.ndarray  # int64 (M,), uniform
    quat_xyzw: np.ndarray  # float64 (M, 4)
    p: np.ndarray  # float64 (M, 3)
    valid: np.ndarray  # bool (M,)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def step_ns(self) -> int:
        return int(self.t_ns[1] - self.t_ns[0]) if len(self.t_ns) > 1 else MS

    def rotation_rate(self) -> RotationRate:
        """The rate over each grid step (``t_ns`` at the step's middle), NaN touching a gap."""
        if len(self) < 2:
            return RotationRate(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64))
        rot = Rotation.from_quat(self.quat_xyzw)
        omega = (rot[:-1].inv() * rot[1:]).as_rotvec() / (self.step_ns * 1e-9)
        omega[~(self.valid[:-1] & self.valid[1:])] = np.nan
        return RotationRate(
            t_ns=self.t_ns[:-1] + self.step_ns // 2,
            omega=omega,
            dt_ns=np.full(len(omega), self.step_ns, dtype=np.int64),
        )

    def position(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(camera centre (N, 3), valid (N,)) at any times, linearly interpolated."""
        u = (np.asarray(t_ns, dtype=np.float64) - self.t_ns[0]) / self.step_ns
        n = len(self)
        i = np.clip(np.floor(u).astype(np.int64), 0, max(n - 2, 0))
        j = np.minimum(i + 1, n - 1)
        frac = np.clip(u - i, 0.0, 1.0)[:, None]
        valid = (u >= 0) & (u <= n - 1) & self.valid[i] & self.valid[j]
        lo, hi = np.take(self.p, i, axis=0), np.take(self.p, j, axis=0)
        return lo + (hi - lo) * frac, valid

    def _nearest_quat(self, t_ns: np.ndarray) -> np.ndarray:
        u = (np.asarray(t_ns, dtype=np.float64) - self.t_ns[0]) / self.step_ns
        return np.take(self.quat_xyzw, np.clip(np.round(u).astype(np.int64), 0, len(self) - 1), 0)

    def to_camera(self, t_ns: np.ndarray, v_universe: np.ndarray) -> np.ndarray:
        """Universe vectors (N, 3) in the camera frame at the nearest grid node to each time."""
        q = self._nearest_quat(t_ns)
        # R^T v for unit q = (x, y, z, w): rotate by the conjugate, v + w t + r x t, t = 2 r x v.
        r, w = -q[:, :3], q[:, 3:4]
        t = 2.0 * np.cross(r, v_universe)
        return v_universe + w * t + np.cross(r, t)

    def to_universe(self, t_ns: np.ndarray, v_camera: np.ndarray) -> np.ndarray:
        """Camera-frame vectors (N, 3) in the universe at the nearest grid node to each time."""
        return Rotation.from_quat(self._nearest_quat(t_ns)).apply(v_camera)


def tracker_camera_poses(
    t_ns,
    T_universe_tracker,
    trusted,
    T_tracker_camera,
    *,
    grid_ns: int = 1 * MS,
    max_gap_ns: int = 50 * MS,
    glitch_rad: float = 0.3,
    glitch_m: float = 0.01,
    smooth_ns: int = 10 * MS,
) -> PoseTrack:
    """The camera's poses from its tracker's log: clean, on a uniform ``grid_ns`` grid.

    Uses the ``trusted`` rows with finite poses only, sorted by time, one per timestamp (the first
    of duplicated reads). Glitches (position jumps and orientation flips of a few samples that
    still claim Running_OK) are rejected against running medians over +-7 samples: a sample goes
    when its neighbours' median rotation relative to it exceeds ``glitch_rad`` or their median
    position is farther than ``glitch_m``; a burst shorter than half the window cannot move a
    median, and a smooth motion moves it by little. The resampled poses are then low-passed by a
    Gaussian of ``smooth_ns`` (zero phase, so no delay): pose noise is white at the read rate,
    and this averages the several reads of each camera frame interval instead of using two.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    T = np.asarray(T_universe_tracker, dtype=np.float64)
    ok = np.asarray(trusted, dtype=bool) & np.isfinite(T).all(axis=(1, 2))
    T_cam = T[ok] @ np.asarray(T_tracker_camera, dtype=np.float64)
    t = t[ok]
    order = np.argsort(t, kind="stable")
    t, T_cam = t[order], T_cam[order]
    t, first = np.unique(t, return_index=True)
    T_cam = T_cam[first]
    if len(t) >= 4:
        keep = ~_glitches(T_cam, glitch_rad, glitch_m)
        t, T_cam = t[keep], T_cam[keep]
    if len(t) < 4:
        return PoseTrack(
            np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0, bool)
        )
    grid = np.arange(t[0], t[-1] + 1, grid_ns, dtype=np.int64)
    x = (t - t[0]).astype(np.float64)
    xg = (grid - t[0]).astype(np.float64)
    quat = Slerp(x, Rotation.from_matrix(T_cam[:, :3, :3]))(xg).as_quat()
    p = np.stack([np.interp(xg, x, T_cam[:, k, 3]) for k in range(3)], axis=1)
    i = np.searchsorted(t, grid, side="right")
    gap = t[np.minimum(i, len(t) - 1)] - t[np.maximum(i - 1, 0)]
    valid = gap <= max_gap_ns
    if smooth_ns > 0:
        sigma = smooth_ns / grid_ns
        p = _smooth_valid(p, valid, sigma)
        # Quaternions on one hemisphere first (q and -q are one rotation), renormalised after.
        flip = np.cumprod(np.r_[1.0, np.sign(np.sum(quat[1:] * quat[:-1], axis=1) + 1e-12)])
        quat = _smooth_valid(quat * flip[:, None], valid, sigma)
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return PoseTrack(grid, quat, p, valid)


def _smooth_valid(x: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 that ignores the invalid rows (normalised convolution)."""
    w = valid.astype(np.float64)
    num = gaussian_filter1d(x * w[:, None], sigma, axis=0, mode="nearest")
    den = gaussian_filter1d(w, sigma, mode="nearest")
    return np.where(den[:, None] > 1e-6, num / np.maximum(den, 1e-6)[:, None], x)


def tracker_rotation_rate(
    t_ns, T_universe_tracker, trusted, T_tracker_camera, **options
) -> RotationRate:
    """The camera's angular velocity from its tracker's log, on a uniform grid.

    :func:`tracker_camera_poses` (``options`` go to it), then the rate over each grid step; NaN
    where the step touches a gap in the clean samples.
    """
    return tracker_camera_poses(
        t_ns, T_universe_tracker, trusted, T_tracker_camera, **options
    ).rotation_rate()


def _glitches(T: np.ndarray, limit_rad: float, limit_m: float, half_window: int = 7) -> np.ndarray:
    """bool (N,): samples far from the running medians of the poses around them."""
    n = len(T)
    rots = Rotation.from_matrix(T[:, :3, :3])
    inv = rots.inv()
    rel = np.zeros((2 * half_window + 1, n, 3))
    pos = np.zeros((2 * half_window + 1, n, 3))
    for k, s in enumerate(range(-half_window, half_window + 1)):
        j = np.clip(np.arange(n) + s, 0, n - 1)
        rel[k] = (inv * rots[j]).as_rotvec()
        pos[k] = T[j, :3, 3]
    turned = np.linalg.norm(np.median(rel, axis=0), axis=1) > limit_rad
    jumped = np.linalg.norm(np.median(pos, axis=0) - T[:, :3, 3], axis=1) > limit_m
    return turned | jumped


# --------------------------------------------------------------------------------------------
# Offset between the two


@dataclass(frozen=True, eq=False)
class OffsetEstimate:
    """The camera-to-tracker offset found by correlating camera motion, and how sure it is.

    ``confidence`` in [0, 1] is the product of three factors, each 1 when good: the peak
    correlation (``peak_correlation``, of the unsmoothed series, noise included: 0 at <= 0.3, 1 at
    >= 0.9), the peak's uniqueness (``second_peak_ratio``, the best smoothed correlation outside
    the main lobe over the peak's: 1 at <= 0.5, 0 at 1), and the precision (``stderr_ns`` from a
    block jackknife: 1 at 0, 0.5 at 2 ms). Without enough motion or samples it is 0 and
    ``method`` says why; a peak at the edge of ``search_ms`` also gets 0. ``gain`` is the camera's
    rotation rate over the tracker's, ``translation_gain`` the same for translation over plane
    distance (NaN when not used), both on the smoothed series: about 1 when intrinsics,
    extrinsics and the plane are right.
    """

    offset_ns: int
    confidence: float
    method: str  # "xcorr_rotation", "xcorr_rotation_translation", or why there is no estimate
    n_samples: int
    peak_correlation: float
    second_peak_ratio: float
    stderr_ns: float
    gain: float
    motion_rms: float  # of the smoothed tracker signal, 1/s (rad/s for rotation)
    search_ms: tuple[float, float]
    translation_gain: float = float("nan")
    lags_ms: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    correlation: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    @property
    def offset_ms(self) -> float:
        return self.offset_ns / MS

    def to_dict(self) -> dict:
        return {
            "offset_ns": self.offset_ns,
            "offset_ms": self.offset_ms,
            "confidence": self.confidence,
            "method": self.method,
            "n_samples": self.n_samples,
            "peak_correlation": self.peak_correlation,
            "second_peak_ratio": self.second_peak_ratio,
            "stderr_ms": self.stderr_ns / MS,
            "gain": self.gain,
            "translation_gain": self.translation_gain,
            "motion_rms": self.motion_rms,
            "search_ms": list(self.search_ms),
        }


class _Integral:
    """The tracker rate's running integral on its grid, to average it over any interval fast."""

    def __init__(self, t_ns: np.ndarray, omega: np.ndarray):
        t_ns = np.asarray(t_ns, dtype=np.int64)
        step = int(np.median(np.diff(t_ns))) if len(t_ns) > 1 else MS
        if len(t_ns) > 1 and np.abs(np.diff(t_ns) - step).max() > step // 100:
            grid = np.arange(t_ns[0], t_ns[-1] + 1, step, dtype=np.int64)
            omega = np.stack([np.interp(grid, t_ns, omega[:, k]) for k in range(3)], axis=1)
            t_ns = grid
        bad = ~np.isfinite(omega).all(axis=1)
        w = np.where(bad[:, None], 0.0, omega) * (step * 1e-9)
        self.t0 = int(t_ns[0]) - step // 2  # node k is at t0 + k * step
        self.step = step
        self.W = np.vstack([np.zeros((1, 3)), np.cumsum(w, axis=0)])
        self.bad = np.r_[0, np.cumsum(bad)]
        self.n = len(t_ns)

    def _at(self, x: np.ndarray) -> np.ndarray:
        """W at fractional node positions ``x`` in [0, n], linearly interpolated."""
        i = np.minimum(x.astype(np.int64), self.n - 1)
        lo, hi = np.take(self.W, i, axis=0), np.take(self.W, i + 1, axis=0)  # take: fast gather
        return lo + (hi - lo) * (x - i)[:, None]

    def mean_rate(self, a_ns: np.ndarray, b_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mean rate over each [a, b] (M, 3), valid (M,)): inside the grid, no gap touched."""
        u = (a_ns - self.t0) / self.step
        v = (b_ns - self.t0) / self.step
        valid = (u >= 0) & (v <= self.n)
        iu = np.clip(np.floor(u).astype(np.int64), 0, self.n)
        iv = np.clip(np.ceil(v).astype(np.int64), 0, self.n)
        valid &= self.bad[iv] == self.bad[iu]
        out = self._at(np.clip(v, 0, self.n)) - self._at(np.clip(u, 0, self.n))
        span = np.maximum(b_ns - a_ns, 1) * 1e-9
        return out / span[:, None], valid


@dataclass(frozen=True)
class _Plane:
    """The dominant plane (the table) in the tracking universe: ``normal . x = c``, metres."""

    normal: np.ndarray
    c: float


def _fit_plane(a, b, translation, normal, poses: PoseTrack, lag_ns: float) -> _Plane | None:
    """The plane the image homographies saw, in the universe, with the tracker poses at a lag.

    The normal is the image normals carried into the universe by the tracker's orientation
    (robust mean); its offset ``c`` makes the tracker's translation over the plane distance match
    the image's (median ratio). Only pairs with clear translation count: without it the
    homography says nothing about the plane. None when the normals disagree (no dominant static
    plane), and then the estimate uses rotation alone.
    """
    pa, va = poses.position(a - lag_ns)
    pb, vb = poses.position(b - lag_ns)
    speed = np.linalg.norm(translation, axis=1)
    moving = va & vb & np.isfinite(normal).all(axis=1) & np.isfinite(speed)
    if moving.sum() < 20:
        return None
    moving &= speed > max(0.1, float(np.median(speed[moving])))
    if moving.sum() < 20:
        return None
    n_u = poses.to_universe(a[moving] - lag_ns, normal[moving])
    mean = np.median(n_u, axis=0)
    inlier = np.ones(len(n_u), dtype=bool)
    for _ in range(3):
        mean = mean / max(np.linalg.norm(mean), 1e-12)
        inlier = n_u @ mean > np.cos(np.deg2rad(15.0))
        if inlier.sum() < 10:
            return None
        mean = n_u[inlier].mean(axis=0)
    if inlier.mean() < 0.5:
        return None
    mean = mean / np.linalg.norm(mean)
    dt = (b - a)[moving][inlier] * 1e-9
    moved = np.linalg.norm((pb - pa)[moving][inlier], axis=1)
    distance = moved / (speed[moving][inlier] * dt)  # how far the plane must be for that flow
    c = float(np.median(distance + pa[moving][inlier] @ mean))
    return _Plane(mean, c)


class _Scorer:
    """Weighted correlation of camera samples with the tracker over the same intervals.

    Features: the rotation rate (3, rad/s) and optionally the translation over plane distance
    (3, 1/s), all in the camera frame. Both series are smoothed by the same Gaussian over the
    camera samples' times before they are correlated: hand motion lives below a few hertz while
    both series carry noise up to the frame rate, and that noise, not the motion, would otherwise
    decide where a broad peak tops out. One linear operator applied to both cannot shift the peak.
    """

    def __init__(self, cam_t, cam_dt, features, tracker_at, lags_ns, smooth_ns: float):
        self.a, self.b = cam_t - cam_dt / 2.0, cam_t + cam_dt / 2.0
        self.tracker_at = tracker_at  # (a, b) -> (features (N, k), valid (N,))
        # Only samples usable at every candidate lag, so that each lag sees the same data.
        valid = np.isfinite(features).all(axis=1)
        for lag in (lags_ns.min(), lags_ns.max(), np.median(lags_ns)):
            valid &= tracker_at(self.a - lag, self.b - lag)[1]
        self.keep = valid
        self.c = np.where(valid[:, None], np.nan_to_num(features), 0.0)
        self.w = valid.astype(np.float64)
        n = len(cam_t)
        if smooth_ns > 0 and n:
            lo = np.searchsorted(cam_t, cam_t - 3 * smooth_ns, side="left")
            hi = np.searchsorted(cam_t, cam_t + 3 * smooth_ns, side="right")
        else:
            lo, hi = np.arange(n), np.arange(n) + 1
        rows = np.repeat(np.arange(n), hi - lo)
        cols = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)] or [[]])
        cols = cols.astype(np.int64)
        d = (cam_t[cols] - cam_t[rows]) / smooth_ns if smooth_ns > 0 else np.zeros(len(rows))
        self.kernel = sparse.csr_matrix((np.exp(-0.5 * d * d), (rows, cols)), shape=(n, n))
        self._cached: tuple[np.ndarray, sparse.csr_matrix, np.ndarray] | None = None

    def tracker(self, lag_ns: float) -> np.ndarray:
        f, valid = self.tracker_at(self.a - lag_ns, self.b - lag_ns)
        return np.where(valid[:, None], np.nan_to_num(f), 0.0)

    def _operator(self, w: np.ndarray) -> tuple[sparse.csr_matrix, np.ndarray]:
        """The smoothing for weights ``w`` (row-normalised kernel times w), cached per ``w``."""
        if self._cached is None or self._cached[0] is not w:
            S = self.kernel @ sparse.diags(w)
            norm = np.asarray(S.sum(axis=1)).ravel()
            S = sparse.diags(1.0 / np.maximum(norm, 1e-12)) @ S
            self._cached = (w, S.tocsr(), S @ self.c)
        return self._cached[1], self._cached[2]

    def smoothed(self, lag_ns: float, w: np.ndarray | None = None):
        """(camera, tracker) smoothed series at a lag, (N, k) each."""
        S, camera = self._operator(self.w if w is None else w)
        return camera, S @ self.tracker(lag_ns)

    def score(self, lag_ns: float, w: np.ndarray | None = None, raw: bool = False) -> float:
        """The correlation at a lag; ``raw``: of the unsmoothed series (noise included)."""
        w = self.w if w is None else w
        sw = w.sum()
        if sw <= 0:
            return 0.0
        c, B = (self.c, self.tracker(lag_ns)) if raw else self.smoothed(lag_ns, w)
        c = c - (w @ c) / sw
        B = B - (w @ B) / sw
        num = float(np.sum(w[:, None] * c * B))
        den = float(np.sqrt(np.sum(w[:, None] * c * c) * np.sum(w[:, None] * B * B)))
        return num / den if den > 0 else 0.0

    def curve(self, lags_ns: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
        return np.array([self.score(lag, w) for lag in lags_ns])

    def motion_rms(self, lag_ns: float) -> float:
        """RMS of the smoothed tracker features over the usable samples."""
        if not self.keep.any():
            return 0.0
        B = self.smoothed(lag_ns)[1][self.keep]
        return float(np.sqrt(np.mean(np.sum(B * B, axis=1))))

    def gains(self, lag_ns: float, smoothed: bool = False) -> np.ndarray:
        """Camera over tracker, least squares, per group of three features.

        Raw series give the fit residuals; smoothed ones a gain less shrunk by tracker noise.
        """
        if smoothed:
            c, B = (x[self.keep] for x in self.smoothed(lag_ns))
        else:
            B = self.tracker(lag_ns)[self.keep]
            c = self.c[self.keep]
        k = c.shape[1] // 3
        return np.array(
            [
                np.sum(c[:, 3 * g : 3 * g + 3] * B[:, 3 * g : 3 * g + 3])
                / max(np.sum(B[:, 3 * g : 3 * g + 3] ** 2), 1e-12)
                for g in range(k)
            ]
        )

    def robust_weights(self, lag_ns: float) -> np.ndarray:
        """Tukey weights of the residuals of ``camera ~ gain * tracker`` at a lag.

        Raw (unsmoothed) residuals: a wrong image measurement is one sample, not a trend.
        """
        keep = self.keep
        B = self.tracker(lag_ns)[keep]
        c = self.c[keep]
        r = np.linalg.norm(c - np.repeat(self.gains(lag_ns), 3) * B, axis=1)
        # Idle stretches fit exactly; a scale from them alone would reject all motion.
        scale = max(1.4826 * float(np.median(r)), 0.1 * float(np.sqrt(np.mean(c * c))), 1e-9)
        u = r / (4.685 * scale)
        w = np.zeros(len(self.c))
        w[keep] = np.where(u < 1, (1 - u**2) ** 2, 0.0)
        return w


def _peak(lags: np.ndarray, curve: np.ndarray) -> tuple[int, float]:
    """(index of the maximum, sub-step position by a parabola through it and its neighbours)."""
    i = int(np.argmax(curve))
    if 0 < i < len(curve) - 1:
        y0, y1, y2 = curve[i - 1], curve[i], curve[i + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den < 0 else 0.0
        return i, float(lags[i] + np.clip(frac, -0.5, 0.5) * (lags[1] - lags[0]))
    return i, float(lags[i])


def _second_peak_ratio(curve: np.ndarray, i: int) -> float:
    """Best correlation outside the main lobe (down to half the peak) over the peak's."""
    peak = curve[i]
    if peak <= 0:
        return 1.0
    lo, hi = i, i
    while lo > 0 and curve[lo - 1] > 0.5 * peak:
        lo -= 1
    while hi < len(curve) - 1 and curve[hi + 1] > 0.5 * peak:
        hi += 1
    outside = np.r_[curve[:lo], curve[hi + 1 :]]
    return float(max(outside.max(), 0.0) / peak) if len(outside) else 0.0


def _confidence(peak: float, ratio: float, stderr_ns: float) -> float:
    f_peak = np.clip((peak - 0.3) / 0.6, 0.0, 1.0)
    f_unique = np.clip((1.0 - ratio) / 0.5, 0.0, 1.0)
    f_precise = 1.0 / (1.0 + (stderr_ns / (2 * MS)) ** 2)
    return float(f_peak * f_unique * f_precise)


@dataclass
class _Search:
    index: int  # on the coarse grid
    lag_ns: float
    weights: np.ndarray
    coarse: np.ndarray


def _search(scorer: _Scorer, lags: np.ndarray, start_ns: float | None = None) -> _Search:
    """The peak: coarse, robust reweighting there (at ``start_ns`` if given, skipping the first
    coarse pass), coarse again, then a 0.25 ms grid around the top with a parabola through it."""
    if start_ns is None:
        _, start_ns = _peak(lags, scorer.curve(lags))
    w = scorer.robust_weights(start_ns)
    coarse = scorer.curve(lags, w)
    i, _ = _peak(lags, coarse)
    step = lags[1] - lags[0] if len(lags) > 1 else MS
    fine = lags[i] + np.arange(-step, step + 1, 0.25 * MS)
    _, lag = _peak(fine, scorer.curve(fine, w))
    return _Search(i, lag, scorer.robust_weights(lag), coarse)


def estimate_offset(
    cam_t_ns,
    cam_omega,
    trk_t_ns,
    trk_omega,
    search_ms: tuple[float, float] = DEFAULT_SEARCH_MS,
    *,
    cam_dt_ns=None,
    cam_translation=None,
    cam_normal=None,
    trk_poses: PoseTrack | None = None,
    step_ms: float = 2.0,
    smooth_ms: float = 50.0,
    min_samples: int = 60,
    min_motion: float = 0.02,
) -> OffsetEstimate:
    """The offset (``camera time - tracker time`` of the same motion) within ``search_ms``.

    ``cam_*``: camera samples, each the mean over ``cam_dt_ns`` around its time (default: the
    median spacing); ``trk_*``: the tracker's rotation rate on a uniform grid (resampled if not),
    NaN in gaps; all in the camera frame, rad/s. For each candidate lag the tracker rate is
    averaged over each camera interval shifted by the lag, and the two are correlated (all
    components, means removed, smoothed alike). The best lag on a ``step_ms`` grid is refined on
    a 0.25 ms grid around it with a parabola through the top; before that, camera samples that
    disagree with the tracker at a first peak are down-weighted (Tukey), so that a few wrong image
    measurements cannot move it.

    With ``cam_translation`` and ``cam_normal`` (from :func:`camera_rotation_rate`) and the
    tracker's ``trk_poses``, the translation channel joins in: the image's translation over the
    plane distance against the tracker's translation over the distance to the same plane, which
    is fitted in the tracking universe (:func:`_fit_plane`), then refitted once at the estimate.
    Translation moves the image far more than a hand's rotation does, so this is where most of
    the timing information is when the scene is a table. Without a consistent plane the
    estimate falls back to rotation alone (``method`` says which).
    """
    cam_t = np.asarray(cam_t_ns, dtype=np.int64)
    cam_omega = np.asarray(cam_omega, dtype=np.float64).reshape(-1, 3)
    lo_ms, hi_ms = float(search_ms[0]), float(search_ms[1])
    lags = np.arange(lo_ms, hi_ms + 0.5 * step_ms, step_ms) * MS

    def none(method: str, n: int = 0, motion: float = 0.0) -> OffsetEstimate:
        return OffsetEstimate(
            0, 0.0, method, n, 0.0, 1.0, float("inf"), 0.0, motion, (lo_ms, hi_ms)
        )

    if len(cam_t) < 2 or len(trk_t_ns) < 2:
        return none("no_samples", len(cam_t))
    if cam_dt_ns is None:
        cam_dt = np.full(len(cam_t), float(np.median(np.diff(np.sort(cam_t)))))
    else:
        cam_dt = np.asarray(cam_dt_ns, dtype=np.float64)
    order = np.argsort(cam_t, kind="stable")
    t, dt, omega = cam_t[order].astype(np.float64), cam_dt[order], cam_omega[order]
    integral = _Integral(np.asarray(trk_t_ns), np.asarray(trk_omega, dtype=np.float64))
    smooth_ns = smooth_ms * MS
    scorer, found, method = None, None, "xcorr_rotation_translation"
    if cam_translation is not None and cam_normal is not None and trk_poses is not None:
        trans = np.asarray(cam_translation, dtype=np.float64).reshape(-1, 3)[order]
        normal = np.asarray(cam_normal, dtype=np.float64).reshape(-1, 3)[order]
        features = np.hstack([omega, trans])
        a, b = t - dt / 2.0, t + dt / 2.0
        # The plane hardly depends on the lag (it is static; the lag only blurs the distance
        # scale), so the first fit is at the middle of the range and the second at the estimate.
        lag0 = 0.5 * (lags[0] + lags[-1])
        for attempt in range(2):
            plane = _fit_plane(
                a, b, trans, normal, trk_poses, lag0 if found is None else found.lag_ns
            )
            if plane is None:
                break
            joint_at = _joint_features(integral, trk_poses, plane)
            joint = _Scorer(t, dt, features, joint_at, lags, smooth_ns)
            if joint.keep.sum() < min_samples:
                break
            scorer, found = joint, _search(joint, lags, None if attempt == 0 else found.lag_ns)
    if scorer is None:
        scorer, method = (
            _Scorer(t, dt, omega, integral.mean_rate, lags, smooth_ns),
            "xcorr_rotation",
        )
        if scorer.keep.sum() < min_samples:
            return none("too_few_samples", int(scorer.keep.sum()), scorer.motion_rms(0.0))
        found = _search(scorer, lags)

    n = int(scorer.keep.sum())
    motion = scorer.motion_rms(found.lag_ns)
    if motion < min_motion:
        return none("insufficient_motion", n, motion)
    lag, w = found.lag_ns, found.weights
    peak = float(scorer.score(lag, w, raw=True))
    ratio = _second_peak_ratio(found.coarse, found.index)
    stderr = _jackknife_stderr(scorer, w, lag)
    confidence = _confidence(peak, ratio, stderr)
    if found.index in (0, len(lags) - 1):
        method, confidence = "peak_at_search_limit", 0.0
    gains = scorer.gains(lag, smoothed=True)
    return OffsetEstimate(
        offset_ns=int(round(lag)),
        confidence=confidence,
        method=method,
        n_samples=n,
        peak_correlation=peak,
        second_peak_ratio=ratio,
        stderr_ns=stderr,
        gain=float(gains[0]),
        motion_rms=motion,
        search_ms=(lo_ms, hi_ms),
        translation_gain=float(gains[1]) if len(gains) > 1 else float("nan"),
        lags_ms=lags / MS,
        correlation=found.coarse,
    )


def _joint_features(integral: _Integral, poses: PoseTrack, plane: _Plane):
    """(a, b) -> ([rotation rate, translation over plane distance] (N, 6), valid (N,))."""

    def at(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rate, ok = integral.mean_rate(a, b)
        pa, va = poses.position(a)
        pb, vb = poses.position(b)
        distance = plane.c - pa @ plane.normal
        # As the homography's t: the earlier camera centre seen from the later camera.
        moved = poses.to_camera(b, pa - pb)
        trans = moved / (np.maximum(distance, 1e-3) * np.maximum(b - a, 1) * 1e-9)[:, None]
        return np.hstack([rate, trans]), ok & va & vb & (distance > 0.02)

    return at


def _jackknife_stderr(scorer: _Scorer, w: np.ndarray, lag: float, blocks: int = 8) -> float:
    """Standard error of the peak lag, leaving out one of ``blocks`` stretches of time at a time."""
    idx = np.flatnonzero(w > 0)
    if len(idx) < 2 * blocks:
        return float("inf")
    fine = np.arange(-3.0, 3.01, 0.25) * MS + lag
    estimates = []
    for part in np.array_split(idx, blocks):
        wk = w.copy()
        wk[part] = 0.0
        estimates.append(_peak(fine, scorer.curve(fine, wk))[1])
    est = np.asarray(estimates)
    return float(np.sqrt((blocks - 1) / blocks * np.sum((est - est.mean()) ** 2)))


@dataclass(frozen=True, eq=False)
class DriftEstimate:
    """How the offset changes over the session, from offsets estimated in windows.

    ``drift_ppm``: the fitted slope of offset against host time, ppm (ns per ms); ``significant``
    when at least three windows were confident and the slope exceeds three standard errors.
    """

    drift_ppm: float
    stderr_ppm: float
    significant: bool
    t_ref_ns: int  # the line passes through the session's offset here
    window_t_ns: np.ndarray
    window_offset_ns: np.ndarray
    window_confidence: np.ndarray

    def to_dict(self) -> dict:
        return {
            "drift_ppm": self.drift_ppm,
            "stderr_ppm": self.stderr_ppm,
            "significant": self.significant,
            "n_windows": int(len(self.window_t_ns)),
            "window_offset_ms": [float(v) / MS for v in self.window_offset_ns],
            "window_confidence": [float(v) for v in self.window_confidence],
        }


def estimate_drift(
    cam: RotationRate,
    trk: RotationRate,
    offset: OffsetEstimate,
    *,
    trk_poses: PoseTrack | None = None,
    window_s: float = 60.0,
    search_half_ms: float = 20.0,
    min_confidence: float = 0.3,
) -> DriftEstimate:
    """Offsets in windows of ``window_s`` (searched near the session's), and a line through them."""
    empty = np.zeros(0)
    t_ref = int(np.median(cam.t_ns)) if len(cam) else 0
    if len(cam) == 0:
        return DriftEstimate(0.0, float("inf"), False, t_ref, empty, empty, empty)
    center = offset.offset_ns / MS
    search = (center - search_half_ms, center + search_half_ms)
    t0, t1 = int(cam.t_ns.min()), int(cam.t_ns.max())
    n_windows = int(round((t1 - t0) / (window_s * SECOND)))
    if n_windows < 3:  # two points always fit a line
        return DriftEstimate(0.0, float("inf"), False, t_ref, empty, empty, empty)
    edges = np.linspace(t0, t1 + 1, n_windows + 1)
    ts, offs, confs = [], [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (cam.t_ns >= a) & (cam.t_ns < b)
        est = estimate_offset(
            cam.t_ns[m],
            cam.omega[m],
            trk.t_ns,
            trk.omega,
            search,
            cam_dt_ns=cam.dt_ns[m],
            cam_translation=None if cam.translation is None else cam.translation[m],
            cam_normal=None if cam.normal is None else cam.normal[m],
            trk_poses=trk_poses,
        )
        ts.append(int(np.median(cam.t_ns[m])) if m.any() else int((a + b) / 2))
        offs.append(est.offset_ns)
        confs.append(est.confidence)
    ts, offs, confs = np.array(ts), np.array(offs, dtype=np.float64), np.array(confs)
    good = confs >= min_confidence
    if good.sum() < 3:
        return DriftEstimate(0.0, float("inf"), False, t_ref, ts, offs, confs)
    x = (ts[good] - t_ref) * 1e-9
    y = offs[good] * 1e-9
    slope, intercept = np.polyfit(x, y, 1, w=confs[good])
    resid = y - (intercept + slope * x)
    dof = max(int(good.sum()) - 2, 1)
    se = np.sqrt(np.sum(resid**2) / dof / max(np.sum((x - x.mean()) ** 2), 1e-12))
    drift, se_ppm = float(slope * 1e6), float(se * 1e6)
    return DriftEstimate(drift, se_ppm, bool(abs(drift) > 3 * se_ppm), t_ref, ts, offs, confs)


# --------------------------------------------------------------------------------------------
# One camera of a session


def select_motion_frames(
    t_frame_ns: np.ndarray,
    poses: PoseTrack,
    *,
    valid=None,
    max_frames: int = 1800,
    window_s: float = 4.0,
    distance_m: float = 0.3,
    spread: int = 5,
) -> np.ndarray:
    """bool per frame: the ``valid`` ones (default all) when there are at most ``max_frames``,
    else whole windows of ``window_s`` with the most motion by the tracker, up to ``max_frames``:
    first the best window of each of ``spread`` equal parts of the session (so that a drift of
    the offset stays measurable), then the best of the rest. Motion is ``|omega|^2 + (|v| /
    distance_m)^2``: translation counts as the image motion it makes at a typical distance to
    the table."""
    t = np.asarray(t_frame_ns, dtype=np.int64)
    n = len(t)
    valid = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if valid.sum() <= max_frames or len(poses) < 2:
        return valid.copy()
    t = np.where(valid, t, t[valid].min())
    rate = poses.rotation_rate()
    speed = np.linalg.norm(np.diff(poses.p, axis=0), axis=1) / (poses.step_ns * 1e-9)
    motion = np.nan_to_num(np.sum(rate.omega**2, axis=1) + (speed / distance_m) ** 2)
    energy = np.r_[0.0, np.cumsum(motion)]
    edges = np.arange(t.min(), t.max() + window_s * SECOND, window_s * SECOND)
    lo = np.searchsorted(rate.t_ns, edges[:-1])
    hi = np.searchsorted(rate.t_ns, edges[1:])
    score = (energy[hi] - energy[lo]) / np.maximum(hi - lo, 1)
    parts = np.array_split(np.arange(len(score)), max(1, min(spread, len(score))))
    firsts = [int(p[np.argmax(score[p])]) for p in parts if len(p)]
    rest = [int(k) for k in np.argsort(-score, kind="stable") if k not in set(firsts)]
    select = np.zeros(n, dtype=bool)
    for k in firsts + rest:
        inside = valid & (t >= edges[k]) & (t < edges[k + 1])
        if select.sum() + inside.sum() > max_frames:
            continue
        select |= inside
    return select


@dataclass(frozen=True, eq=False)
class ClockAlignment:
    """The clock alignment of one camera: the offset used, where it came from, per-frame times.

    Per-frame arrays follow the timestamps file's rows; ``frame_index`` maps each to its video
    frame. ``t_exposure_host_ns = t_arrival_host_ns - offset_ns`` (minus ``offset drift`` times the
    time since ``drift.t_ref_ns`` when that drift is significant). ``estimate`` is None when an
    override made estimation unnecessary.
    """

    camera_name: str
    source: str  # SOURCE_ESTIMATED | SOURCE_SESSION_JSON | SOURCE_ARGUMENT
    offset_ns: int
    estimate: OffsetEstimate | None
    drift: DriftEstimate | None
    clock: ClockMap
    frame_index: np.ndarray  # int64 (N,)
    t_arrival_host_ns: np.ndarray  # int64 (N,)
    t_exposure_host_ns: np.ndarray  # int64 (N,)
    n_frames_used: int = 0  # frames whose image motion was measured
    calibrated: dict | None = None  # the session.json clock_offsets entry, if any

    @property
    def offset_ms(self) -> float:
        return self.offset_ns / MS

    @property
    def confidence(self) -> float:
        """1 for an override; the estimate's otherwise."""
        if self.source != SOURCE_ESTIMATED:
            return 1.0
        return self.estimate.confidence if self.estimate is not None else 0.0

    def to_dict(self) -> dict:
        """A JSON-ready summary (no per-frame arrays), for ingest reports and episode metadata."""
        return {
            "camera": self.camera_name,
            "offset_ns": self.offset_ns,
            "offset_ms": self.offset_ms,
            "source": self.source,
            "confidence": self.confidence,
            "estimate": self.estimate.to_dict() if self.estimate else None,
            "offset_drift": self.drift.to_dict() if self.drift else None,
            "device_clock": self.clock.to_dict(),
            "n_frames": int(len(self.frame_index)),
            "n_frames_used": self.n_frames_used,
            "calibrated": self.calibrated,
        }


def align_session(
    session_dir: str | os.PathLike,
    camera_name: str,
    *,
    override_offset_ms: float | None = None,
    frames: Iterable[np.ndarray] | None = None,
    search_ms: tuple[float, float] = DEFAULT_SEARCH_MS,
    max_frames: int = 1800,
    exclude_bottom: float = DEFAULT_EXCLUDE_BOTTOM,
    estimate_when_overridden: bool = False,
) -> ClockAlignment:
    """Align one camera of a session to its gripper's tracker.

    Reads ``session.json`` (validated), the camera's timestamps and the tracker whose role is the
    camera side's gripper. The offset is, in order of precedence: ``override_offset_ms``
    (``--offset-ms``), the camera's ``clock_offsets`` entry in session.json, or the estimate. With
    an override nothing is decoded unless ``estimate_when_overridden`` (to report the estimate
    next to it). ``frames``: the video's frames already decoded (grayscale, in video order, any
    size; e.g. what ingest decodes once for everything); otherwise the video is decoded here.
    A calibrated ``drift_ppm`` in session.json is reported in ``calibrated``, not applied: the
    device clock's drift is measured from the timestamps themselves.

    Raises what :func:`~schemas.session.load_session` raises for a bad session.json, ``KeyError``
    for an unknown camera or a side without a gripper tracker, and ``av.FFmpegError`` when the
    video (decoded here) cannot be opened; a truncated video is used as far as it decodes.
    """
    session_dir = Path(session_dir)
    doc = load_session(session_dir)
    cams = {c["name"]: c for c in doc["cameras"]}
    if camera_name not in cams:
        raise KeyError(f"{session_dir}: no camera named {camera_name!r} (have {sorted(cams)})")
    cam = cams[camera_name]
    ts = read_timestamps_csv(session_dir / cam["timestamps_file"])
    clock = device_to_host(ts)
    t_arrival = clock.t_arrival_host_ns(ts.device_time_ns)
    calibrated = (doc.get("clock_offsets") or {}).get(camera_name)

    if override_offset_ms is not None:
        source, offset_ns = SOURCE_ARGUMENT, int(round(override_offset_ms * MS))
    elif calibrated is not None:
        source, offset_ns = SOURCE_SESSION_JSON, int(calibrated["offset_ns"])
    else:
        source, offset_ns = SOURCE_ESTIMATED, 0

    estimate = drift = None
    n_used = 0
    if source == SOURCE_ESTIMATED or estimate_when_overridden:
        poses = _camera_poses(session_dir, doc, cam)
        trk = poses.rotation_rate()
        image, n_used = _image_motion(
            session_dir, cam, ts, t_arrival, poses, frames, max_frames, exclude_bottom
        )
        estimate = estimate_offset(
            image.t_ns,
            image.omega,
            trk.t_ns,
            trk.omega,
            search_ms,
            cam_dt_ns=image.dt_ns,
            cam_translation=image.translation,
            cam_normal=image.normal,
            trk_poses=poses,
        )
        if estimate.confidence > 0:
            drift = estimate_drift(image, trk, estimate, trk_poses=poses)
        if source == SOURCE_ESTIMATED:
            offset_ns = estimate.offset_ns

    t_exposure = t_arrival - offset_ns
    if source == SOURCE_ESTIMATED and drift is not None and drift.significant:
        t_exposure = t_exposure - np.round(
            (t_arrival - drift.t_ref_ns) * (drift.drift_ppm * 1e-6)
        ).astype(np.int64)
    return ClockAlignment(
        camera_name=camera_name,
        source=source,
        offset_ns=offset_ns,
        estimate=estimate,
        drift=drift,
        clock=clock,
        frame_index=ts.frame_index.copy(),
        t_arrival_host_ns=t_arrival,
        t_exposure_host_ns=t_exposure,
        n_frames_used=n_used,
        calibrated=dict(calibrated) if calibrated is not None else None,
    )


def _camera_poses(session_dir: Path, doc: dict, cam: dict) -> PoseTrack:
    role = f"{cam['side']}_gripper"
    tracker = next((t for t in doc["trackers"] if t["role"] == role), None)
    if tracker is None:
        raise KeyError(f"{session_dir}: no tracker with role {role!r}")
    log = read_tracker_log(session_dir / tracker["pose_log"], tracker["pose_format"])
    T_tracker_camera = np.asarray(tracker["extrinsics"]["T_tracker_camera"], dtype=np.float64)
    return tracker_camera_poses(log.host_time_ns, log.T, log.trustworthy, T_tracker_camera)


def _image_motion(session_dir, cam, ts, t_arrival, poses, frames, max_frames, exclude_bottom):
    """(camera motion over the selected frames, how many frames were selected)."""
    n_video = int(ts.n_data_rows)
    t_video = np.zeros(n_video, dtype=np.int64)
    has_row = np.zeros(n_video, dtype=bool)
    rows = ts.frame_index < n_video
    t_video[ts.frame_index[rows]] = t_arrival[rows]
    has_row[ts.frame_index[rows]] = True
    # A row out of order may belong to its neighbour's frame (swapped lines): use neither.
    bad = ts.frame_index[ts.not_increasing & rows]
    has_row[bad] = False
    has_row[np.maximum(bad - 1, 0)] = False
    select = select_motion_frames(t_video, poses, valid=has_row, max_frames=max_frames)
    source = frames if frames is not None else session_dir / cam["video_file"]
    rate = camera_rotation_rate(
        source, cam["intrinsics"], t_video, select=select, exclude_bottom=exclude_bottom
    )
    return rate, int(select.sum())
