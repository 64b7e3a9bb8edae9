"""VIVE tracker pose logs as a host PC polls them through OpenVR, with the ways real ones go wrong.

What is simulated, each at rates seen in real logs (``schemas/external_v1.md`` section 1):
irregular polling at 100-250 Hz; sub-millimetre position jitter and small angular noise; outlier
bursts of a few samples that still claim Running_OK (cm jumps, orientation flips up to 180 deg);
occlusion dropouts reported through the tracking result (out of range, rotation only, invalid);
duplicated and out-of-order timestamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from schemas.raw_logs import TrackingResult

# Row kinds in the ground truth, so a benchmark can score what the fusion rejected.
NORMAL, OUTLIER, DROPOUT, DUPLICATE, OUT_OF_ORDER, FAULT = 0, 1, 2, 3, 4, 5


@dataclass
class TrackerNoise:
    rate_hz: tuple[float, float] = (100.0, 250.0)
    position_std_m: float = 0.0003
    angle_std_rad: float = np.deg2rad(0.05)
    stamp_jitter_ns: float = 150_000.0
    outlier_bursts_per_min: float = 6.0
    dropouts_per_min: float = 3.0
    duplicate_fraction: float = 0.004
    out_of_order_fraction: float = 0.002


# The ``human`` level's white part: the sample-to-sample steps of the still devices in
# fixtures/vive_libsurvive (0.014-0.07 mm, 0.01 deg), not the 0.3 mm of ``clean``; the rest of the
# error is the correlated jitter and wandering bias of :class:`WanderingError`.
HUMAN_TRACKER_NOISE = TrackerNoise(position_std_m=0.00004, angle_std_rad=np.deg2rad(0.01))


@dataclass(frozen=True)
class WanderingError:
    """Non-white tracker error (``human`` level): two first-order Gauss-Markov processes per axis,
    a correlated jitter (about 0.13 s) and a slowly wandering bias (about 10 s), as measured on the
    still devices in fixtures/vive_libsurvive (``docs/sim_realism.md``, "Tracker noise")."""

    jitter_std_m: float
    jitter_tau_s: float
    bias_std_m: float
    bias_tau_s: float
    jitter_std_rad: float
    bias_std_rad: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> WanderingError:
        return cls(
            jitter_std_m=float(rng.uniform(0.07e-3, 0.3e-3)),
            jitter_tau_s=float(rng.uniform(0.1, 0.15)),
            bias_std_m=float(rng.uniform(0.1e-3, 1.0e-3)),
            bias_tau_s=float(rng.uniform(5.0, 20.0)),
            jitter_std_rad=float(np.deg2rad(rng.uniform(0.02, 0.06))),
            bias_std_rad=float(np.deg2rad(rng.uniform(0.03, 0.15))),
        )

    def sample(self, t_s: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) position error (m) and (N, 3) rotation-vector error (rad) at times ``t_s``."""
        dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.01
        position = _markov(len(t_s), dt, self.jitter_tau_s, self.jitter_std_m, rng) + _markov(
            len(t_s), dt, self.bias_tau_s, self.bias_std_m, rng
        )
        angle = _markov(len(t_s), dt, self.jitter_tau_s, self.jitter_std_rad, rng) + _markov(
            len(t_s), dt, self.bias_tau_s, self.bias_std_rad, rng
        )
        return position, angle


def _markov(n: int, dt: float, tau_s: float, std: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) stationary first-order Gauss-Markov samples, ``dt`` apart: AR(1) by one filter."""
    a = float(np.exp(-dt / tau_s))
    drive = rng.normal(0.0, std * np.sqrt(1.0 - a * a), (n, 3))
    start = rng.normal(0.0, std, 3)
    return lfilter([1.0], [1.0, -a], drive, axis=0, zi=a * start[None, :])[0]


@dataclass
class TrackerLog:
    """One tracker's rows as written, with the truth behind each row."""

    host_time_ns: np.ndarray
    T_universe_tracker: np.ndarray  # as logged (noisy, glitched)
    pose_valid: np.ndarray
    connected: np.ndarray
    tracking_result: np.ndarray
    true_T_universe_tracker: np.ndarray
    true_time_s: np.ndarray
    kind: np.ndarray


def poll_times(duration_s: float, noise: TrackerNoise, rng: np.random.Generator) -> np.ndarray:
    """Irregular polling instants in [0, duration_s): intervals drawn between the two rates."""
    lo, hi = 1.0 / noise.rate_hz[1], 1.0 / noise.rate_hz[0]
    n = int(duration_s / lo) + 16
    t = np.cumsum(rng.uniform(lo, hi, n)) + rng.uniform(0, hi)
    return t[t < duration_s]


def simulate_log(
    true_time_s: np.ndarray,
    true_T: np.ndarray,
    host_epoch_ns: int,
    noise: TrackerNoise,
    rng: np.random.Generator,
    glitches: bool = True,
    error: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrackerLog:
    """Noisy, glitchy rows for a tracker whose true universe poses at ``true_time_s`` are ``true_T``;
    ``error``: a (position m, rotation vector rad) error per row added before the glitches."""
    n = len(true_time_s)
    kind = np.full(n, NORMAL, dtype=np.int8)
    result = np.full(n, int(TrackingResult.Running_OK), dtype=np.int16)
    valid = np.ones(n, dtype=bool)
    connected = np.ones(n, dtype=bool)

    rot_noise = Rotation.from_rotvec(rng.normal(0, noise.angle_std_rad, (n, 3))).as_matrix()
    T = make_T(
        rot_noise @ true_T[:, :3, :3],
        true_T[:, :3, 3] + rng.normal(0, noise.position_std_m, (n, 3)),
    )
    if error is not None:
        T[:, :3, :3] = Rotation.from_rotvec(error[1]).as_matrix() @ T[:, :3, :3]
        T[:, :3, 3] += error[0]
    minutes = (true_time_s[-1] - true_time_s[0]) / 60.0 if n else 0.0

    if glitches and n > 100:
        for _ in range(max(1, rng.poisson(noise.outlier_bursts_per_min * minutes))):
            i = int(rng.integers(10, n - 10))
            burst = slice(i, i + int(rng.integers(1, 6)))
            kind[burst] = OUTLIER
            if rng.random() < 0.5:
                jump = rng.normal(0, 1, 3)
                T[burst, :3, 3] += jump / np.linalg.norm(jump) * rng.uniform(0.02, 0.10)
            else:
                flip = Rotation.from_rotvec(_unit(rng) * rng.uniform(np.pi / 2, np.pi)).as_matrix()
                T[burst, :3, :3] = flip @ T[burst, :3, :3]
        for _ in range(max(1, rng.poisson(noise.dropouts_per_min * minutes))):
            i = int(rng.integers(10, n - 10))
            span = slice(i, min(n, i + int(rng.uniform(0.05, 0.8) * 180)))
            kind[span] = DROPOUT
            choice = rng.integers(0, 3)
            if choice == 0:  # out of range: the pose drifts away and says so
                result[span] = TrackingResult.Running_OutOfRange
                k = np.arange(span.stop - span.start)[:, None]
                T[span, :3, 3] += _unit(rng) * 0.0004 * k
            elif choice == 1:  # IMU only: orientation keeps going, position freezes
                result[span] = TrackingResult.Fallback_RotationOnly
                T[span, :3, 3] = T[span.start, :3, 3]
            else:  # lost entirely
                result[span] = TrackingResult.Calibrating_OutOfRange
                valid[span] = False

    host = host_epoch_ns + np.round(true_time_s * 1e9 + rng.normal(0, noise.stamp_jitter_ns, n))
    host = host.astype(np.int64)
    order = np.arange(n)
    if glitches and n > 100:
        # Out of order: a poll that got its stamp late; duplicates: the same pose read twice.
        swaps = rng.choice(n - 1, int(noise.out_of_order_fraction * n), replace=False)
        for i in swaps:
            order[i], order[i + 1] = order[i + 1], order[i]
            kind[order[i]] = OUT_OF_ORDER if kind[order[i]] == NORMAL else kind[order[i]]
        dups = np.sort(rng.choice(n, int(noise.duplicate_fraction * n), replace=False))
        order = np.insert(order, dups, order[dups])
    log = TrackerLog(
        host_time_ns=host[order],
        T_universe_tracker=T[order],
        pose_valid=valid[order],
        connected=connected[order],
        tracking_result=result[order],
        true_T_universe_tracker=true_T[order],
        true_time_s=true_time_s[order],
        kind=kind[order].copy(),
    )
    if glitches and n > 100:
        dup_rows = np.flatnonzero(np.r_[False, np.diff(order) == 0])
        log.kind[dup_rows] = DUPLICATE
    return log


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(0, 1, 3)
    return v / np.linalg.norm(v)
