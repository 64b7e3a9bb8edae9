"""Solver spins: orientations that turn by a constant angle per update, whatever the interval.

libsurvive sometimes settles on a solution whose orientation rotates by ~9 or ~18 deg *per update*
about one axis for 0.5-1 s, while its position stays plausible. Sample by sample the gate cannot
tell that from a fast turn (and once its noise has adapted to it, lets it in); the pattern over
several updates can. Two tests over consecutive steps about one axis (their rotation vectors add
up to at least 0.9 of their lengths; glitches jump about scattered axes), config ``spin_*``:

- **The step does not scale with the interval.** A real rotation over ``dt`` turns ``w dt`` (``w``
  nearly constant over a few updates); a spin turns ``c``. Over a window of steps that all exceed
  ``spin_min_step_rad``, the constant fits the step angles ``spin_fit_ratio`` times better (sum of
  squared residuals) than the proportional law. Intervals that do not vary (a regular clock)
  make both laws fit alike, and the test stays silent.
- **More turn than a wrist has.** Over a window of ``4 * spin_window`` steps that all exceed the
  minimum step, the rotation about one axis adds up to more than ``spin_max_turn_rad``.

Times in seconds, quaternions scalar-last; steps are left perturbations ``R[k+1] R[k]^-1``.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.spatial.transform import Rotation

from umi_ingest.fusion.config import FusionConfig

__all__ = ["spin_samples"]

# A spin's steps share an axis to within a few degrees: cos 25 deg, with room for noise.
_COHERENCE = 0.9


def _cover(flag: np.ndarray, member: np.ndarray, n_steps: int) -> np.ndarray:
    """Steps that are ``member`` of any window flagged in ``flag`` (window ``i`` starts at step
    ``i``; ``member`` ``(n_windows, width)``)."""
    out = np.zeros(n_steps, dtype=bool)
    for i in np.flatnonzero(flag).tolist():
        out[i : i + member.shape[1]] |= member[i]
    return out


def _one_axis(rv: np.ndarray, theta: np.ndarray, width: int) -> np.ndarray:
    """Windows whose steps turn about one axis: their rotation vectors add up to nearly the sum
    of their lengths (random glitches, steps about scattered axes, add up to far less)."""
    total = np.linalg.norm(sliding_window_view(rv, width, axis=0).sum(axis=2), axis=1)
    return total >= _COHERENCE * sliding_window_view(theta, width).sum(axis=1)


def spin_samples(
    t: np.ndarray, quat: np.ndarray, usable: np.ndarray, cfg: FusionConfig
) -> np.ndarray:
    """``(N,)`` bool: the usable samples that are part of a solver spin."""
    idx = np.flatnonzero(usable)
    out = np.zeros(len(t), dtype=bool)
    w = cfg.spin_window
    if len(idx) < w + 1:
        return out
    R = Rotation.from_quat(quat[idx])
    rv = (R[1:] * R[:-1].inv()).as_rotvec()
    theta = np.linalg.norm(rv, axis=1)
    dt = np.diff(t[idx])
    big = theta >= cfg.spin_min_step_rad

    th, h = sliding_window_view(theta, w), sliding_window_view(dt, w)
    all_big = sliding_window_view(big, w).all(axis=1) & _one_axis(rv, theta, w)
    rc = ((th - th.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    rate = (th * h).sum(axis=1) / (h * h).sum(axis=1)
    rp = ((th - rate[:, None] * h) ** 2).sum(axis=1)
    # The steps of a flagged window that are the spin's: near its constant step (the step back
    # to the true orientation, where the spin ends, is not).
    near = np.abs(th - th.mean(axis=1, keepdims=True)) <= 0.5 * th.mean(axis=1, keepdims=True)
    spin_steps = _cover(all_big & (rc * cfg.spin_fit_ratio < rp), near, len(theta))

    w2 = 4 * w
    if len(theta) >= w2:
        turn = np.linalg.norm(sliding_window_view(rv, w2, axis=0).sum(axis=2), axis=1)
        all_big2 = sliding_window_view(big, w2).all(axis=1) & _one_axis(rv, theta, w2)
        th2 = sliding_window_view(theta, w2)
        near2 = np.abs(th2 - np.median(th2, axis=1, keepdims=True)) <= 0.5 * np.median(
            th2, axis=1, keepdims=True
        )
        spin_steps |= _cover(all_big2 & (turn > cfg.spin_max_turn_rad), near2, len(theta))
    # A step belongs to the sample it ends at: the one whose orientation is the spin's.
    out[idx[1:][spin_steps]] = True
    return out
