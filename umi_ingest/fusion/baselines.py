"""The two baselines the fusion is measured against (``benchmarks/fusion.py``), in the fusion's
conventions (:mod:`umi_ingest.fusion.fuse`).

- :func:`interpolate_poses`: what a naive pipeline does. Linear position and SLERP between the
  trusted samples that bracket each query, no outlier rejection; invalid beyond ``max_gap_s``.
- :func:`kf_forward`: a causal filter, written with filterpy's ``KalmanFilter`` as a textbook would:
  the same constant-acceleration models, noise and Mahalanobis gate as the fusion, but forward only
  (a query gets the prediction from the past samples) and without the track rules (a gap longer
  than ``max_gap_s`` restarts it). It doubles as a reference for the fusion's own filter maths.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

from schemas.poses import make_T
from umi_ingest.fusion.config import FusionConfig

__all__ = ["interpolate_poses", "kf_forward", "filterpy_chain"]


def interpolate_poses(t_ns, T, trusted, query_t_ns, max_gap_s: float = 0.1):
    """``(T_query (M, 4, 4), valid (M,))``; ``t_ns`` sorted; NaN where not valid."""
    idx = np.flatnonzero(trusted)
    ts, Ts = np.asarray(t_ns)[idx], np.asarray(T)[idx]
    q = np.asarray(query_t_ns, dtype=np.int64)
    out = np.full((len(q), 4, 4), np.nan)
    if len(ts) < 2:
        return out, np.zeros(len(q), dtype=bool)
    k = np.clip(np.searchsorted(ts, q, side="right") - 1, 0, len(ts) - 2)
    span = (ts[k + 1] - ts[k]) * 1e-9
    valid = (q >= ts[0]) & (q <= ts[-1]) & (span <= max_gap_s)
    k = k[valid]
    u = ((q[valid] - ts[k]) * 1e-9 / span[valid])[:, None]
    p = (1 - u) * Ts[k, :3, 3] + u * Ts[k + 1, :3, 3]
    R0, R1 = Rotation.from_matrix(Ts[k, :3, :3]), Rotation.from_matrix(Ts[k + 1, :3, :3])
    R = R0 * Rotation.from_rotvec(u * (R0.inv() * R1).as_rotvec())
    out[valid] = make_T(R.as_matrix(), p)
    return out, valid


def filterpy_chain(r: float, rate_std: float, rate2_std: float) -> KalmanFilter:
    """A filterpy filter of three axes of the constant-acceleration chain, state ordered
    ``[value xyz, rate xyz, rate2 xyz]``, measuring the value."""
    kf = KalmanFilter(dim_x=9, dim_z=3)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 6))])
    kf.R = r * np.eye(3)
    kf.P = np.diag(np.repeat([r, rate_std**2, rate2_std**2], 3))
    return kf


def _F(h: float) -> np.ndarray:
    F1 = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    return np.kron(F1, np.eye(3))


def _Q(h: float, q: float) -> np.ndarray:
    return Q_continuous_white_noise(3, dt=h, spectral_density=q, block_size=3, order_by_dim=False)


def _mahalanobis2(kf: KalmanFilter, y: np.ndarray) -> float:
    S = kf.H @ kf.P @ kf.H.T + kf.R
    return float(y @ np.linalg.solve(S, y))


def kf_forward(
    t_ns, T, trusted, query_t_ns, max_gap_s: float = 0.1, config: FusionConfig = FusionConfig()
):
    """``(T_query (M, 4, 4), valid (M,))``: the causal filter's pose at each query time.

    A query is valid when the last accepted sample before it is at most ``max_gap_s`` old.
    """
    cfg = config
    t_ns = np.asarray(t_ns, dtype=np.int64)
    q_ns = np.asarray(query_t_ns, dtype=np.int64)
    trusted_idx = np.flatnonzero(trusted)
    # One timeline: samples, then queries at the same stamp (so a query sees that sample).
    ev_t = np.concatenate([t_ns[trusted_idx], q_ns])
    ev_i = np.concatenate([trusted_idx, -1 - np.arange(len(q_ns))])
    order = np.lexsort((ev_i < 0, ev_t))
    out = np.full((len(q_ns), 4, 4), np.nan)
    valid = np.zeros(len(q_ns), dtype=bool)
    # None until the first trusted sample (filterpy's filters are untyped); times set with them.
    pos: Any = None
    rot: Any = None
    nominal: Any = None
    t_last = t_prev = 0
    for e in order.tolist():
        te, i = int(ev_t[e]), int(ev_i[e])
        if pos is not None and (te - t_last) * 1e-9 > max_gap_s and i >= 0:
            pos = None  # a gap: restart on this sample
        if pos is None:
            if i < 0:
                continue
            pos = filterpy_chain(cfg.r_pos, cfg.init_speed_mps, cfg.init_accel_mps2)
            rot = filterpy_chain(cfg.r_rot, cfg.init_ang_speed_radps, cfg.init_ang_accel_radps2)
            pos.x = np.r_[T[i, :3, 3], np.zeros(6)]
            rot.x = np.zeros(9)
            nominal = Rotation.from_matrix(T[i, :3, :3])
            t_last = t_prev = te
            continue
        h = (te - t_prev) * 1e-9
        t_prev = te
        pos.predict(F=_F(h), Q=_Q(h, cfg.q_pos))
        rot.predict(F=_F(h), Q=_Q(h, cfg.q_rot))
        # Error state: move the predicted rotation into the nominal and reset the error.
        nominal = Rotation.from_rotvec(rot.x[:3]) * nominal
        rot.x[:3] = 0.0
        if i < 0:
            k = -1 - i
            if (te - t_last) * 1e-9 <= max_gap_s:
                out[k] = make_T(nominal.as_matrix(), pos.x[:3])
                valid[k] = True
            continue
        y = T[i, :3, 3] - pos.x[:3]
        e_rot = (Rotation.from_matrix(T[i, :3, :3]) * nominal.inv()).as_rotvec()
        if _mahalanobis2(pos, y) > cfg.gate or _mahalanobis2(rot, e_rot) > cfg.gate:
            continue
        pos.update(T[i, :3, 3])
        rot.update(e_rot)
        nominal = Rotation.from_rotvec(rot.x[:3]) * nominal
        rot.x[:3] = 0.0
        t_last = te
    return out, valid
