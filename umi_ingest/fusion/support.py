"""What the accepted samples support: the covariance a gap implies, and spans the fusion invented.

The smoother's covariance between two accepted samples follows its white-jerk model, which trusts
the rates it estimated; between sparse samples (a track kept alive by one sample in ~20 after a
burst of rejections) those rates can be the filter's own extrapolation, and the smoothed path
turns full circles while the samples on both sides agree. So, per interval between the accepted
samples ``k`` and ``k+1`` of a track (``tau`` after ``k``, ``rest`` before ``k+1``):

- **Support variance.** A motion whose acceleration stays under ``A`` leaves the interpolation
  between its two ends by at most ``A tau rest / 2`` (the bound of a function with bounded second
  derivative by its chord); taken as three standard deviations, it is added to the covariance
  per axis, ``A`` the hand's
  (config ``max_accel_mps2``, ``max_ang_accel_radps2``). Negligible at VIVE rates (0.01 deg and
  0.03 mm sigma 2.5 ms from a sample), ~2 deg and ~5 mm in the middle of a 0.1 s gap.
- **Noise floor.** Measurement noise the gate found beyond the nominal (adaptive R) is taken as
  correlated (VIVE's correction sawtooth is): averaging samples does not shrink it, so the
  variance is at least that excess.
- **Lone samples.** A sample ``sparse_gap_s`` or more from both neighbours must lie on their
  chord within the support bound, or both its intervals are unsupported; one at a track's end
  after a switch, with nobody to agree, supports nothing (:func:`_lone_samples`).
- **Unsupported spans.** An interval is invalid when the fused path leaves the chord between its
  smoothed ends (linear in position, geodesic in rotation) by more than the support bound plus
  four standard deviations of its own, or when a fused speed there (at the samples, the queries,
  or the chord's own mean rate) exceeds what a hand can do (config ``max_speed_mps``,
  ``max_ang_speed_radps``): the span is dropped, not smoothed through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ingest.fusion.config import FusionConfig
from umi_ingest.fusion.gate import Track
from umi_ingest.fusion.smooth import SmoothedTrack

__all__ = ["Support", "support"]


@dataclass(frozen=True, eq=False)
class Support:
    """Per query of one track: variances to add (per axis) and whether the span is invented."""

    extra_pos_var: np.ndarray  # (M,) m^2
    extra_rot_var: np.ndarray  # (M,) rad^2
    unsupported: np.ndarray  # (M,) bool


def _too_fast(rates: np.ndarray, cfg: FusionConfig) -> np.ndarray:
    v = np.linalg.norm(rates[:, 0], axis=1)
    w = np.linalg.norm(rates[:, 1], axis=1)
    return (v > cfg.max_speed_mps) | (w > cfg.max_ang_speed_radps)


def _lone_samples(track: Track, sm: SmoothedTrack, cfg: FusionConfig) -> np.ndarray:
    """Intervals next to a lone accepted sample (``sparse_gap_s`` or more from both neighbours)
    that its neighbours contradict: ``(n-1,)`` bool.

    After a long prediction the gate is wide (tens of degrees after 70 ms), and a wrong solution
    can pass it; when it is the only sample for a while, nothing else says so. It must lie on the
    chord of its neighbours within the support bound; at a track's end after a switch (the
    tracker jumped: maybe at this very sample) it has no neighbour to agree, and is not support.
    """
    t, ps, Rs = sm.t, sm.position, sm.rotation
    n = len(t)
    bad = np.zeros(n - 1, dtype=bool)
    if n < 2:
        return bad
    h = np.diff(t)
    long_ = h >= cfg.sparse_gap_s
    lone = np.flatnonzero(long_[:-1] & long_[1:]) + 1  # interior samples, long on both sides
    if len(lone):
        a, b = h[lone - 1], h[lone]
        u = a / (a + b)
        p_chord = ps[lone - 1] + u[:, None] * (ps[lone + 1] - ps[lone - 1])
        d_R = (Rs[lone + 1] * Rs[lone - 1].inv()).as_rotvec()
        R_chord = Rotation.from_rotvec(u[:, None] * d_R) * Rs[lone - 1]
        chord = 0.5 * a * b
        off_p = np.linalg.norm(ps[lone] - p_chord, axis=1)
        off_r = (Rs[lone] * R_chord.inv()).magnitude()
        noise_p = 4.0 * np.sqrt(3.0 * cfg.r_pos_max)
        noise_r = 4.0 * np.sqrt(3.0 * cfg.r_rot_max)
        wrong = (off_p > cfg.max_accel_mps2 * chord + noise_p) | (
            off_r > cfg.max_ang_accel_radps2 * chord + noise_r
        )
        bad[lone[wrong] - 1] = True
        bad[lone[wrong]] = True
    if track.end == "switch" and long_[-1]:
        bad[-1] = True
    if track.start == "switch" and long_[0]:
        bad[0] = True
    return bad


def support(
    track: Track,
    sm: SmoothedTrack,
    tq: np.ndarray,
    p: np.ndarray,
    R: Rotation,
    var_p: np.ndarray,
    var_r: np.ndarray,
    rates: np.ndarray,
    cfg: FusionConfig,
) -> Support:
    """Support of the fused poses ``p``, ``R`` (variances, rates) at ``tq`` inside a track."""
    t = sm.t
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
    h = t[k + 1] - t[k]
    tau = np.clip(tq - t[k], 0.0, None)
    rest = np.clip(t[k + 1] - tq, 0.0, None)
    chord = 0.5 * tau * rest
    bound_sup_p = cfg.max_accel_mps2 * chord
    bound_sup_r = cfg.max_ang_accel_radps2 * chord
    # The bound as three standard deviations of each axis.
    sup_p = (bound_sup_p / 3.0) ** 2
    sup_r = (bound_sup_r / 3.0) ** 2

    r_pos, r_rot = np.asarray(track.r_pos), np.asarray(track.r_rot)
    floor_p = np.maximum(0.5 * (r_pos[k] + r_pos[k + 1]) - cfg.r_pos, 0.0)
    floor_r = np.maximum(0.5 * (r_rot[k] + r_rot[k + 1]) - cfg.r_rot, 0.0)
    extra_p = sup_p + np.maximum(floor_p - var_p, 0.0)
    extra_r = sup_r + np.maximum(floor_r - var_r, 0.0)

    # The chord between the interval's smoothed ends.
    ps, Rs = sm.position, sm.rotation
    u = np.where(h > 0, tau / np.where(h > 0, h, 1.0), 0.0)
    p_chord = ps[k] + u[:, None] * (ps[k + 1] - ps[k])
    d_R = (Rs[k + 1] * Rs[k].inv()).as_rotvec()
    R_chord = Rotation.from_rotvec(u[:, None] * d_R) * Rs[k]
    dev_p = np.linalg.norm(p - p_chord, axis=1)
    dev_r = (R * R_chord.inv()).magnitude()
    # Per-axis variances, the deviation a norm over three axes: sqrt(3) on both.
    bound_p = bound_sup_p + 4.0 * np.sqrt(3.0 * (var_p + cfg.r_pos))
    bound_r = bound_sup_r + 4.0 * np.sqrt(3.0 * (var_r + cfg.r_rot))
    bad = (dev_p > bound_p) | (dev_r > bound_r) | _too_fast(rates, cfg)

    # Whole intervals: a query that fails takes its interval with it, and so do fast samples or a
    # chord faster than a hand.
    n_int = len(t) - 1
    bad_int = np.zeros(n_int, dtype=bool)
    bad_int[k[bad]] = True
    fast = _too_fast(sm.velocity, cfg)
    bad_int |= fast[:-1] | fast[1:]
    hh = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        chord_v = np.linalg.norm(np.diff(ps, axis=0), axis=1) / hh
        chord_w = np.linalg.norm((Rs[1:] * Rs[:-1].inv()).as_rotvec(), axis=1) / hh
    bad_int |= (hh > 0) & ((chord_v > cfg.max_speed_mps) | (chord_w > cfg.max_ang_speed_radps))
    bad_int |= _lone_samples(track, sm, cfg)
    # A query on a sample belongs to both intervals around it: valid if either is.
    on_left = (tau == 0) & (k > 0)
    unsupported = bad_int[k] & ~(on_left & ~bad_int[np.maximum(k - 1, 0)])
    return Support(extra_p, extra_r, unsupported)
