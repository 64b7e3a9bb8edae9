"""Camera motion from the tracker: clean camera poses on a uniform grid, and their rate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp

from umi_ingest.clock._units import MS
from umi_ingest.clock.rate import RotationRate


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
