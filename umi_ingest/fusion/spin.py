"""Solver spins: orientations that turn by a constant angle per update, whatever the interval.

libsurvive sometimes settles on a solution whose orientation rotates by ~9 or ~18 deg *per update*
about one axis for 0.5-1 s, while its position stays plausible. Sample by sample the gate cannot
tell that from a fast turn (and once its noise has adapted to it, lets it in); the pattern over
several updates can. Two tests over consecutive steps (config ``spin_*``):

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


def _windows_to_samples(flag: np.ndarray, width: int, n_steps: int) -> np.ndarray:
    """Steps covered by any flagged window of ``width`` steps starting at ``flag``'s indices."""
    cover = np.zeros(n_steps + 1, dtype=np.int64)
    starts = np.flatnonzero(flag)
    np.add.at(cover, starts, 1)
    np.add.at(cover, starts + width, -1)
    return np.cumsum(cover)[:n_steps] > 0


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
    all_big = sliding_window_view(big, w).all(axis=1)
    rc = ((th - th.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    rate = (th * h).sum(axis=1) / (h * h).sum(axis=1)
    rp = ((th - rate[:, None] * h) ** 2).sum(axis=1)
    spin_steps = _windows_to_samples(all_big & (rc * cfg.spin_fit_ratio < rp), w, len(theta))

    w2 = 4 * w
    if len(theta) >= w2:
        turn = np.linalg.norm(sliding_window_view(rv, w2, axis=0).sum(axis=2), axis=1)
        all_big2 = sliding_window_view(big, w2).all(axis=1)
        spin_steps |= _windows_to_samples(all_big2 & (turn > cfg.spin_max_turn_rad), w2, len(theta))
    # A step belongs to the sample it ends at: the one whose orientation is the spin's.
    out[idx[1:][spin_steps]] = True
    return out
