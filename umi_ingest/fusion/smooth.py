"""Backward pass of the pose fusion: Rauch-Tung-Striebel smoothing of a track, then its pose at any
time inside it.

Position is the linear chain of :mod:`umi_ingest.fusion.chain`. Orientation is smoothed on its error
state: at each sample the chain's value is the rotation error around that sample's filtered nominal
rotation (zero for the filtered estimate itself), its rates are the angular velocity and
acceleration; the forward prediction of sample ``k+1`` seen from that nominal is ``-rho``, where
``rho = Log(R_filtered(k+1) R_predicted(k+1)^-1)`` is the correction the filter applied there. Errors
compose to first order (``Log(Exp(a) Exp(b)) ~ a + b``; both are smoothing corrections of a fraction
of a degree), so the orientation smoother is the position smoother on another chain.

The RTS recursion ``x[k] = x_f[k] + C[k] (x_s[k+1] - x_pred[k+1])`` is affine in ``x_s[k+1]``, and so
is the covariance's; both are solved for all samples at once by a suffix scan that composes the
affine maps pairwise (log2 N vectorised steps instead of N Python steps).

A query at time ``t`` between samples ``k`` and ``k+1`` is a predict-only step inserted there: its
smoothed state is ``x_p(t) + C_t (x_s[k+1] - x_pred[k+1])`` with ``C_t = P_p(t) F^T P_pred^-1``,
exactly what running it through the same filter and smoother would give, since predictions over
``a`` then ``b`` seconds compose to one over ``a + b``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ingest.fusion.chain import cov_matrix, process_noise, transition
from umi_ingest.fusion.gate import Track

__all__ = ["SmoothedTrack", "smooth_track", "suffix_affine_scan"]


def _T(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def suffix_affine_scan(C, b, A, x_last, P_last) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``x[k] = b[k] + C[k] x[k+1]`` and ``P[k] = A[k] + C[k] P[k+1] C[k]^T`` backwards.

    ``C``, ``b``, ``A``: ``(n-1, d, d)``; ``x_last``, ``P_last``: ``(d, d)``, the values at
    ``n-1``. Returns ``x``, ``P`` of shape ``(n, d, d)``.
    """
    C, b, A = C.copy(), b.copy(), A.copy()
    m = len(C)
    s = 1
    while s < m:
        # Map k covers k -> k+s; compose it with map k+s (right-hand sides use the old values).
        head, tail = slice(0, m - s), slice(s, m)
        b[head] = b[head] + C[head] @ b[tail]
        A[head] = A[head] + C[head] @ A[tail] @ _T(C[head])
        C[head] = C[head] @ C[tail]
        s *= 2
    x = np.concatenate([b + C @ x_last, x_last[None]])
    P = np.concatenate([A + C @ P_last @ _T(C), P_last[None]])
    return x, P


@dataclass(frozen=True, eq=False)
class _Chain:
    """One smoothed chain (position, or orientation error): what a query needs per interval."""

    Xf: np.ndarray  # (n, 3, 3) filtered chain state (rows: value, rate, rate2; columns: axes)
    Pf: np.ndarray  # (n, 3, 3) filtered covariance
    Ppred: np.ndarray  # (n-1, 3, 3) covariance of the prediction of k+1 from k
    D: np.ndarray  # (n-1, 3, 3) smoothed minus predicted state at k+1
    Xs: np.ndarray  # (n, 3, 3) smoothed state
    Ps: np.ndarray  # (n, 3, 3) smoothed covariance
    q: float

    @classmethod
    def smooth(cls, h, Xf, Xpred, Pf, q) -> _Chain:
        F = transition(h)
        Ppred = F @ Pf[:-1] @ _T(F) + process_noise(h, q)
        C = _T(np.linalg.solve(Ppred, F @ Pf[:-1]))
        b = Xf[:-1] - C @ Xpred
        A = Pf[:-1] - C @ Ppred @ _T(C)
        Xs, Ps = suffix_affine_scan(C, b, A, Xf[-1], Pf[-1])
        return cls(Xf, Pf, Ppred, Xs[1:] - Xpred, Xs, Ps, q)

    def query(self, k, tau, rest, zero_value: bool) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed state and covariance ``tau`` seconds after sample ``k`` (``rest`` before k+1).

        With ``zero_value`` the predicted value is taken as zero: the caller moves the nominal.
        """
        F1 = transition(tau)
        Pp = F1 @ self.Pf[k] @ _T(F1) + process_noise(tau, self.q)
        Ct = _T(np.linalg.solve(self.Ppred[k], transition(rest) @ Pp))
        Xp = F1 @ self.Xf[k]
        if zero_value:
            Xp[:, 0] = 0.0
        X = Xp + Ct @ self.D[k]
        P = Pp + Ct @ (self.Ps[k + 1] - self.Ppred[k]) @ _T(Ct)
        return X, P


@dataclass(frozen=True, eq=False)
class SmoothedTrack:
    """A smoothed track; times are float seconds on the forward pass's time base."""

    t: np.ndarray  # (n,)
    index: np.ndarray  # (n,) sample indices
    pos: _Chain
    rot: _Chain
    quat_f: Rotation  # (n,) filtered nominal rotations

    @property
    def position(self) -> np.ndarray:
        """Smoothed positions at the track's samples, ``(n, 3)``."""
        return self.pos.Xs[:, 0, :].copy()

    @property
    def rotation(self) -> Rotation:
        """Smoothed rotations at the track's samples."""
        return Rotation.from_rotvec(self.rot.Xs[:, 0, :]) * self.quat_f

    @property
    def velocity(self) -> np.ndarray:
        """Smoothed velocities (m/s) and angular velocities (rad/s) at the samples, ``(n, 2, 3)``."""
        return np.stack([self.pos.Xs[:, 1, :], self.rot.Xs[:, 1, :]], axis=1)

    def at(self, tq: np.ndarray, with_rates: bool = False):
        """Smoothed ``(position (M, 3), Rotation (M,), pos_var (M,), rot_var (M,))`` at times
        ``tq`` inside ``[t[0], t[-1]]``; variances are per axis (the covariance is isotropic).
        With ``with_rates``, also the velocity and angular velocity, ``(M, 2, 3)``."""
        tq = np.asarray(tq, dtype=np.float64)
        k = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, len(self.t) - 2)
        tau = tq - self.t[k]
        rest = self.t[k + 1] - tq
        Xp, Pp = self.pos.query(k, tau, rest, zero_value=False)
        Xr, Pr = self.rot.query(k, tau, rest, zero_value=True)
        rates = self.rot.Xf[k]
        phi = rates[:, 1] * tau[:, None] + 0.5 * rates[:, 2] * (tau * tau)[:, None]
        R = Rotation.from_rotvec(Xr[:, 0, :]) * Rotation.from_rotvec(phi) * self.quat_f[k]
        if with_rates:
            return Xp[:, 0, :], R, Pp[:, 0, 0], Pr[:, 0, 0], np.stack([Xp[:, 1], Xr[:, 1]], axis=1)
        return Xp[:, 0, :], R, Pp[:, 0, 0], Pr[:, 0, 0]


def smooth_track(track: Track, q_pos: float, q_rot: float) -> SmoothedTrack:
    """RTS-smooth a track of the forward pass (at least two samples)."""
    t = np.asarray(track.t)
    h = np.diff(t)
    F = transition(h)

    Xf_pos = track.array("pos").reshape(-1, 3, 3)  # rows: position, velocity, acceleration
    pos = _Chain.smooth(h, Xf_pos, F @ Xf_pos[:-1], cov_matrix(track.array("pos_cov")), q_pos)

    rates = track.array("rates").reshape(-1, 2, 3)
    Xf_rot = np.concatenate([np.zeros((len(t), 1, 3)), rates], axis=1)
    Xpred_rot = F @ Xf_rot[:-1]
    quat_f = Rotation.from_quat(track.array("quat"))
    # The filter's correction at k+1: how far its estimate moved from the prediction made at k.
    predicted = Rotation.from_rotvec(Xpred_rot[:, 0, :]) * quat_f[:-1]
    Xpred_rot[:, 0, :] = -(quat_f[1:] * predicted.inv()).as_rotvec()
    rot = _Chain.smooth(h, Xf_rot, Xpred_rot, cov_matrix(track.array("rot_cov")), q_rot)
    return SmoothedTrack(t, np.asarray(track.index), pos, rot, quat_f)
