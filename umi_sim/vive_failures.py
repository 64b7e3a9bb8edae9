"""Synthetic pose logs that reproduce the failure modes of real libsurvive VIVE recordings (issue 17).

Each case is smooth ground-truth hand motion, sampled the way the failing recordings were (rate,
irregular intervals, equal stamps), plus the corruption described for that failure; nothing is
copied from a recording. The truth is analytic, so errors can be measured at any time.

- :func:`sparse_support`: a burst of wrong solutions in which only every ~0.1 s a sample is right.
- :func:`solver_spin`: the orientation turns by a constant ~9 or ~18 deg *per update*, whatever
  the 2-14 ms interval, for 0.5-1 s, while the position stays right.
- :func:`correction_sawtooth`: ~970 Hz, the position drifts at up to 0.6 m/s and snaps back by
  5-11 mm every 8-20 ms, also while the hand is still.
- :func:`equal_stamps`: ~1 kHz readings on a clock that gives 5 % of consecutive rows one stamp.
- :func:`mocap_jitter`: mocap-like ~1 deg / 2-4 mm jitter at 3 ms intervals, with dropouts.

Units: seconds and nanoseconds (``t_ns`` int64), metres, radians; quaternions scalar-last.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from schemas.raw_logs import TrackerLog, TrackingResult

__all__ = [
    "SmoothMotion",
    "FailureCase",
    "sparse_support",
    "solver_spin",
    "correction_sawtooth",
    "equal_stamps",
    "mocap_jitter",
    "CASES",
]


@dataclass(frozen=True)
class SmoothMotion:
    """Hand-like motion: sums of sinusoids (0.2-1.2 Hz) in position (a few cm, up to ~0.5 m/s)
    and rotation vector (tens of degrees, up to ~250 deg/s), with optional still spans."""

    seed: int = 0
    pos_amp_m: float = 0.06
    rot_amp_rad: float = 0.5
    still: tuple[tuple[float, float], ...] = ()  # (start_s, end_s) spans without motion

    def _warp(self, t: np.ndarray) -> np.ndarray:
        """Time the motion sees: frozen inside the still spans."""
        tw = np.asarray(t, dtype=np.float64).copy()
        for a, b in sorted(self.still, reverse=True):
            tw = np.where(tw > b, tw - (b - a), np.minimum(tw, a))
        return tw

    def at(self, t_s) -> tuple[np.ndarray, Rotation]:
        rng = np.random.default_rng(self.seed)
        f = rng.uniform(0.2, 1.2, size=(2, 3, 3))
        ph = rng.uniform(0, 2 * np.pi, size=(2, 3, 3))
        tw = self._warp(t_s)[:, None, None]
        pos = self.pos_amp_m / 3 * np.sin(2 * np.pi * f[0] * tw + ph[0]).sum(axis=2)
        rv = self.rot_amp_rad / 3 * np.sin(2 * np.pi * f[1] * tw + ph[1]).sum(axis=2)
        return pos + np.array([0.3, -0.2, 1.0]), Rotation.from_rotvec(rv)

    def T(self, t_s) -> np.ndarray:
        p, R = self.at(t_s)
        return make_T(R.as_matrix(), p)


@dataclass(frozen=True, eq=False)
class FailureCase:
    """A pose log (``t_ns`` strictly increasing unless ``equal stamps`` is the point), what is
    wrong in it, and the truth at camera frames."""

    name: str
    t_ns: np.ndarray  # (N,) int64, in arrival order
    T: np.ndarray  # (N, 4, 4) the logged poses
    trusted: np.ndarray  # (N,)
    corrupt: np.ndarray  # (N,) the samples the corruption touched
    frame_t_ns: np.ndarray  # (M,) 30 fps camera frames over the log
    truth_frames: np.ndarray  # (M, 4, 4) truth at the frames
    dropouts_s: list[tuple[float, float]] = field(default_factory=list)

    def log(self) -> TrackerLog:
        """The case as a tracker log (every row Running_OK, valid and connected), as ingest
        reads one: the fusion's input goes through ``clean_samples`` like any log."""
        n = len(self.t_ns)
        d = np.diff(self.t_ns)
        return TrackerLog(
            file=self.name,
            pose_format="pos_quat",
            quat_order="xyzw",
            host_time_ns=self.t_ns,
            T=self.T,
            pose_valid=self.trusted.copy(),
            connected=np.ones(n, dtype=bool),
            tracking_result=np.full(n, int(TrackingResult.Running_OK), dtype=np.int16),
            line=np.arange(1, n + 1),
            n_duplicate_ts=int((d == 0).sum()),
            n_out_of_order=int((d < 0).sum()),
        )


def _frames(motion: SmoothMotion, t_end_s: float):
    frame_t = np.arange(0.02, t_end_s - 0.02, 1 / 30.0)
    return np.round(frame_t * 1e9).astype(np.int64), motion.T(frame_t)


def _noisy(motion, t_s, rng, pos_sigma_m=0.0002, rot_sigma_rad=np.radians(0.03)):
    p, R = motion.at(t_s)
    p = p + rng.normal(0, pos_sigma_m, p.shape)
    R = Rotation.from_rotvec(rng.normal(0, rot_sigma_rad, (len(t_s), 3))) * R
    return p, R


def _irregular(rng, t_end_s: float, dt_lo: float, dt_hi: float) -> np.ndarray:
    dt = rng.uniform(dt_lo, dt_hi, int(t_end_s / dt_lo) + 2)
    t = np.cumsum(dt)
    return t[t < t_end_s]


def _case(name, motion, t_s, p, R, corrupt, t_end_s, t_ns=None, **kw) -> FailureCase:
    frame_t_ns, truth = _frames(motion, t_end_s)
    return FailureCase(
        name=name,
        t_ns=np.round(np.asarray(t_s) * 1e9).astype(np.int64) if t_ns is None else t_ns,
        T=make_T(R.as_matrix(), p),
        trusted=np.ones(len(t_s), dtype=bool),
        corrupt=corrupt,
        frame_t_ns=frame_t_ns,
        truth_frames=truth,
        **kw,
    )


def sparse_support(seed: int = 0, duration_s: float = 6.0) -> FailureCase:
    """~200 Hz; for ~1.4 s from 2 s on, every sample but one per ~0.1 s is a wrong solution (tens
    of cm and degrees off, a different one each time), so ~14 right samples keep the track alive."""
    rng = np.random.default_rng(seed)
    motion = SmoothMotion(seed)
    t = _irregular(rng, duration_s, 0.004, 0.006)
    p, R = _noisy(motion, t, rng)
    burst = (t > 2.0) & (t < 3.45)
    keep_every = np.zeros(len(t), dtype=bool)
    idx = np.flatnonzero(burst)
    next_keep = t[idx[0]] + 0.06
    for i in idx:
        if t[i] >= next_keep:
            keep_every[i] = True
            next_keep = t[i] + rng.uniform(0.085, 0.098)
    corrupt = burst & ~keep_every
    k = int(corrupt.sum())
    p[corrupt] += rng.normal(0, 0.15, (k, 3))
    R[corrupt] = Rotation.from_rotvec(rng.normal(0, 1.2, (k, 3))) * R[corrupt]
    return _case("sparse_support", motion, t, p, R, corrupt, duration_s)


def solver_spin(seed: int = 0, duration_s: float = 5.0, step_deg: float = 9.0) -> FailureCase:
    """Updates every 2-14 ms; for 0.5-1 s the orientation turns ``step_deg`` per update about a
    fixed axis (not per second: the step ignores the interval), the position stays right."""
    rng = np.random.default_rng(seed)
    motion = SmoothMotion(seed)
    t = _irregular(rng, duration_s, 0.002, 0.014)
    p, R = _noisy(motion, t, rng)
    start = rng.uniform(1.5, 2.0)
    corrupt = (t >= start) & (t < start + rng.uniform(0.5, 1.0))
    idx = np.flatnonzero(corrupt)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    steps = np.arange(1, len(idx) + 1)[:, None] * np.radians(step_deg) * axis
    noise = rng.normal(0, np.radians(0.03), (len(idx), 3))
    R[idx] = Rotation.from_rotvec(steps + noise) * R[idx[0] - 1]
    return _case(f"solver_spin_{step_deg:g}deg", motion, t, p, R, corrupt, duration_s)


def correction_sawtooth(seed: int = 0, duration_s: float = 6.7) -> FailureCase:
    """~970 Hz; from 1 s on the position drifts from the truth at up to 0.6 m/s and snaps back
    by 5-11 mm every 8-20 ms; the hand is still from 3 to 4.5 s and the sawtooth goes on."""
    rng = np.random.default_rng(seed)
    motion = SmoothMotion(seed, still=((3.0, 4.5),))
    t = _irregular(rng, duration_s, 0.00095, 0.0011)
    p, R = _noisy(motion, t, rng)
    err = np.zeros_like(p)
    c = 1.0
    while c < duration_s:
        period = rng.uniform(0.008, 0.020)
        snap = rng.uniform(0.005, 0.011)
        speed = min(snap / period, 0.6)
        d = rng.normal(size=3)
        d *= speed / np.linalg.norm(d)
        sel = (t >= c) & (t < c + period)
        err[sel] = (t[sel] - c)[:, None] * d
        c += period
    corrupt = np.linalg.norm(err, axis=1) > 0.0005
    return _case("correction_sawtooth", motion, t, p + err, R, corrupt, duration_s)


def equal_stamps(seed: int = 0, duration_s: float = 4.0) -> FailureCase:
    """~1 kHz readings; 5 % of them get the previous reading's stamp (a coarse clock), in arrival
    order, so the pair disagrees by ~1 ms of motion; two pairs are wrong solutions (a 20 cm jump)."""
    rng = np.random.default_rng(seed)
    motion = SmoothMotion(seed)
    t = _irregular(rng, duration_s, 0.0009, 0.0011)
    p, R = _noisy(motion, t, rng)
    t_ns = np.round(t * 1e9).astype(np.int64)
    same = np.flatnonzero(rng.random(len(t)) < 0.05)
    same = same[(same > 0) & (np.diff(np.r_[-2, same]) > 1)]
    t_ns[same] = t_ns[same - 1]
    corrupt = np.zeros(len(t), dtype=bool)
    corrupt[same] = True
    for j in same[[len(same) // 3, 2 * len(same) // 3]]:
        p[j] += [0.2, 0.0, 0.0]
    return _case("equal_stamps", motion, t, p, R, corrupt, duration_s, t_ns=t_ns)


def mocap_jitter(seed: int = 0, duration_s: float = 30.0) -> FailureCase:
    """Mocap-like log at 3 ms: ~1 deg and 2-4 mm of white jitter, two 0.5 s dropouts."""
    rng = np.random.default_rng(seed)
    motion = SmoothMotion(seed)
    t = np.arange(0.0, duration_s, 0.003) + rng.uniform(
        -2e-4, 2e-4, int(np.ceil(duration_s / 0.003))
    )
    t = np.sort(t[(t >= 0) & (t < duration_s)])
    sigma_m = rng.uniform(0.002, 0.004) / np.sqrt(3)  # 2-4 mm jitter: its norm, per axis
    p, R = _noisy(motion, t, rng, sigma_m, np.radians(1.0) / np.sqrt(3))
    dropouts = [
        (duration_s * 0.3, duration_s * 0.3 + 0.5),
        (duration_s * 0.7, duration_s * 0.7 + 0.5),
    ]
    keep = np.ones(len(t), dtype=bool)
    for a, b in dropouts:
        keep &= ~((t >= a) & (t < b))
    return _case(
        "mocap_jitter",
        motion,
        t[keep],
        p[keep],
        R[keep],
        np.ones(int(keep.sum()), dtype=bool),
        duration_s,
        dropouts_s=dropouts,
    )


CASES = {
    "sparse_support": sparse_support,
    "solver_spin_9deg": lambda seed=0: solver_spin(seed, step_deg=9.0),
    "solver_spin_18deg": lambda seed=0: solver_spin(seed, step_deg=18.0),
    "correction_sawtooth": correction_sawtooth,
    "equal_stamps": equal_stamps,
    "mocap_jitter": mocap_jitter,
}
