"""The constant-acceleration kinematic chain that both pose filters share.

Per axis the state is ``(value, rate, rate of rate)``: position, velocity and acceleration for the
position filter; rotation error, angular velocity and angular acceleration for the orientation
filter. The process noise is white jerk with power spectral density ``q`` (units: value^2 / s^5);
the measurement is the value with variance ``r``.

Model, process noise and measurement noise are the same on all three axes (isotropic), so the three
axes share one 3x3 covariance: the full 9x9 covariance is ``P kron I3``. That is what makes the
filters cheap enough to run as tight loops over Python floats (a filterpy ``predict`` + ``update``
of the 9-state filter costs ~100 us here; a covariance step below ~1 us), and it is why a
covariance is a tuple of six floats ``(p00, p01, p02, p11, p12, p22)``, its upper triangle.

The numpy functions (:func:`transition`, :func:`process_noise`, ...) are the same maths on batches,
used where a step does not depend on the previous one (the backward pass's gains, queries).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "Cov",
    "jerk_psd",
    "initial_cov",
    "predict_cov",
    "update_cov",
    "cov_matrix",
    "transition",
    "process_noise",
]

Cov = tuple[float, float, float, float, float, float]


def jerk_psd(jerk_rms: float, timescale_s: float) -> float:
    """White-jerk PSD ``q`` whose average over ``timescale_s`` has RMS ``jerk_rms``; the
    acceleration then random-walks by ``jerk_rms * timescale_s`` in that time."""
    return jerk_rms * jerk_rms * timescale_s


def initial_cov(r: float, rate_std: float, rate2_std: float) -> Cov:
    """Covariance after the first measurement of a track: value known to ``r``, the rest a prior."""
    return (r, 0.0, 0.0, rate_std * rate_std, 0.0, rate2_std * rate2_std)


def predict_cov(P: Cov, h: float, q: float) -> Cov:
    """``F P F^T + Q`` over ``h`` seconds (F the chain's transition, Q white jerk)."""
    a, b, c, d, e, f = P
    h2 = h * h
    hh = 0.5 * h2
    # Rows of F P.
    r00, r01, r02 = a + h * b + hh * c, b + h * d + hh * e, c + h * e + hh * f
    r11, r12 = d + h * e, e + h * f
    h3 = h2 * h
    return (
        r00 + h * r01 + hh * r02 + q * h3 * h2 / 20.0,
        r01 + h * r02 + q * h2 * h2 / 8.0,
        r02 + q * h3 / 6.0,
        r11 + h * r12 + q * h3 / 3.0,
        r12 + q * hh,
        f + q * h,
    )


def update_cov(P: Cov, r: float) -> tuple[Cov, float, float, float]:
    """Measurement update of the value with variance ``r``: ``(P', k0, k1, k2)``, the gains."""
    a, b, c, d, e, f = P
    s = a + r
    k0, k1, k2 = a / s, b / s, c / s
    return (a - k0 * a, b - k0 * b, c - k0 * c, d - k1 * b, e - k1 * c, f - k2 * c), k0, k1, k2


def cov_matrix(P) -> np.ndarray:
    """``(..., 6)`` upper triangles to ``(..., 3, 3)`` symmetric matrices."""
    P = np.asarray(P, dtype=np.float64)
    i = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
    return P[..., i]


def transition(h) -> np.ndarray:
    """The chain's transition ``F(h)`` for an array of steps: ``(..., 3, 3)``."""
    h = np.asarray(h, dtype=np.float64)
    F = np.zeros((*h.shape, 3, 3))
    F[..., 0, 0] = F[..., 1, 1] = F[..., 2, 2] = 1.0
    F[..., 0, 1] = F[..., 1, 2] = h
    F[..., 0, 2] = 0.5 * h * h
    return F


def process_noise(h, q: float) -> np.ndarray:
    """White-jerk ``Q(h)`` for an array of steps: ``(..., 3, 3)``."""
    h = np.asarray(h, dtype=np.float64)[..., None, None]
    powers = np.array([[5, 4, 3], [4, 3, 2], [3, 2, 1]])
    denominators = np.array([[20.0, 8.0, 6.0], [8.0, 3.0, 2.0], [6.0, 2.0, 1.0]])
    return q * h**powers / denominators
