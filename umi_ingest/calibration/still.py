"""Still windows of a tracker: the spans where the operator held it still, and its pose over each.

Conventions: times are int64 host nanoseconds; poses ``(4, 4)`` ``T_parent_tracker`` in whatever
frame the log is in (OpenVR's universe); metres, radians (thresholds say their unit).

Only trusted rows (``pose_valid``, ``connected``, ``Running_OK``) are used. Trusted rows still
glitch (``schemas/external_v1.md`` section 1: jumps of centimetres and flips up to 180 degrees, a
few samples at a time), so every pose here is a median of many samples, never one sample: the
glitches of a burst are too few to move a median, and a gate then drops them before averaging.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.poses import make_T
from schemas.raw_logs import TrackerLog

__all__ = [
    "StillWindow",
    "trusted_poses",
    "robust_pose",
    "find_still_windows",
    "rotation_angle",
    "nearest_rotation",
]

# Glitch gate: a still hand never strays this far from its median, a glitch always does.
GATE_M = 0.010
GATE_RAD = np.deg2rad(5.0)


@dataclass(frozen=True)
class StillWindow:
    t_start_ns: int
    t_end_ns: int
    T: np.ndarray  # (4, 4) robust mean pose over the window
    n_samples: int  # trusted samples inside the gate
    spread_m: float  # largest distance of a bin median from the window pose
    spread_rad: float  # largest angle of a bin median from the window pose


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (rad) of rotation matrices ``(..., 3, 3)``."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation to ``M`` (Frobenius): the chordal mean when ``M`` is a mean of rotations."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def trusted_poses(log: TrackerLog) -> tuple[np.ndarray, np.ndarray]:
    """(host_time_ns, T) of the trusted rows with a rigid pose, in time order, one per stamp."""
    keep = log.trustworthy & np.isfinite(log.T).all(axis=(1, 2))
    t, T = log.host_time_ns[keep], log.T[keep]
    order = np.argsort(t, kind="stable")
    t, T = t[order], T[order]
    first = np.r_[True, np.diff(t) > 0]  # a duplicated stamp is the same poll read twice
    return t[first], T[first]


def robust_pose(T: np.ndarray) -> tuple[np.ndarray, int]:
    """(pose, samples used) of ``T`` ``(N, 4, 4)``, samples of one still pose with glitches.

    A component-wise median (rotation entries included, then projected onto SO(3)) is robust to
    any minority of glitches; samples beyond the gate of it are dropped and the rest averaged.
    """
    med = make_T(nearest_rotation(np.median(T[:, :3, :3], axis=0)), np.median(T[:, :3, 3], axis=0))
    d = np.linalg.norm(T[:, :3, 3] - med[:3, 3], axis=1)
    a = rotation_angle(np.swapaxes(T[:, :3, :3], -1, -2) @ med[:3, :3])
    ok = (d <= GATE_M) & (a <= GATE_RAD)
    if not ok.any():
        return med, 0
    R = nearest_rotation(T[ok, :3, :3].mean(axis=0))
    return make_T(R, T[ok, :3, 3].mean(axis=0)), int(ok.sum())


def _bins(t: np.ndarray, T: np.ndarray, bin_ns: int, min_samples: int):
    """Median pose of each ``bin_ns`` bin that holds at least ``min_samples``."""
    index = (t - t[0]) // bin_ns
    edges = np.flatnonzero(np.diff(index)) + 1
    starts, ends = np.r_[0, edges], np.r_[edges, len(t)]
    out_i, out_T = [], []
    for s, e in zip(starts, ends, strict=True):
        if e - s >= min_samples:
            out_i.append(int(index[s]))
            out_T.append(robust_pose(T[s:e])[0])
    return np.asarray(out_i, dtype=np.int64), np.asarray(out_T).reshape(-1, 4, 4)


def find_still_windows(
    t_ns: np.ndarray,
    T: np.ndarray,
    *,
    bin_s: float = 0.15,
    max_speed_m_s: float = 0.02,
    max_rate_rad_s: float = np.deg2rad(5.0),
    min_duration_s: float = 0.45,
    max_spread_m: float = 0.0015,
    max_spread_rad: float = np.deg2rad(0.3),
    min_samples_per_bin: int = 5,
) -> list[StillWindow]:
    """Windows where the pose held still, from time-sorted trusted samples ``(t_ns, T)``.

    Samples are binned (``bin_s``; a bin has a pose when it holds ``min_samples_per_bin``, so a
    dropout breaks a window). Consecutive bins whose poses differ by less than the speed limits
    form a run; a hand moving between poses is ten times faster than the limits, a hand holding
    still ten times slower. A run is then trimmed at its ends until every bin lies within the
    spread limits of the window pose, and kept if it still lasts ``min_duration_s``: within a
    window the pose any camera frame saw differs from the window pose by less than the spread,
    which is small against the 2 mm / 1 degree a calibration must reach.
    """
    t_ns, T = np.asarray(t_ns, dtype=np.int64), np.asarray(T, dtype=np.float64)
    if len(t_ns) == 0:
        return []
    bin_ns = int(round(bin_s * 1e9))
    index, Tb = _bins(t_ns, T, bin_ns, min_samples_per_bin)
    if len(index) < 2:
        return []
    step_m = np.linalg.norm(np.diff(Tb[:, :3, 3], axis=0), axis=1)
    step_rad = rotation_angle(np.swapaxes(Tb[:-1, :3, :3], -1, -2) @ Tb[1:, :3, :3])
    joined = (
        (np.diff(index) == 1)
        & (step_m <= max_speed_m_s * bin_s)
        & (step_rad <= max_rate_rad_s * bin_s)
    )
    min_bins = int(np.ceil(min_duration_s / bin_s - 1e-9))
    t0 = int(t_ns[0])
    windows = []
    breaks = np.flatnonzero(~joined) + 1
    for s, e in zip(np.r_[0, breaks], np.r_[breaks, len(index)], strict=True):
        window = _trim(Tb[s:e], max_spread_m, max_spread_rad, min_bins)
        if window is None:
            continue
        a, b = s + window[0], s + window[1]
        start_ns = t0 + int(index[a]) * bin_ns
        end_ns = t0 + (int(index[b - 1]) + 1) * bin_ns
        inside = (t_ns >= start_ns) & (t_ns < end_ns)
        pose, n = robust_pose(T[inside])
        windows.append(StillWindow(start_ns, end_ns, pose, n, window[2], window[3]))
    return windows


def _trim(Tb: np.ndarray, max_m: float, max_rad: float, min_bins: int):
    """(first, end, spread_m, spread_rad) of the bins kept from a run, or None."""
    a, b = 0, len(Tb)
    while b - a >= min_bins:
        pose, _ = robust_pose(Tb[a:b])
        d = np.linalg.norm(Tb[a:b, :3, 3] - pose[:3, 3], axis=1)
        r = rotation_angle(np.swapaxes(Tb[a:b, :3, :3], -1, -2) @ pose[:3, :3])
        if d.max() <= max_m and r.max() <= max_rad:
            return a, b, float(d.max()), float(r.max())
        # Drop the worse end: a hold's ends are where the hand settles or starts to leave.
        bad = np.maximum(d / max_m, r / max_rad)
        if bad[0] >= bad[-1]:
            a += 1
        else:
            b -= 1
    return None
