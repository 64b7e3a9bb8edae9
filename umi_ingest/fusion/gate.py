"""Forward pass of the pose fusion: decide which samples to believe, and keep the filtered states.

One tracker's trusted samples are run through a constant-acceleration Kalman filter for position
and an error-state one for orientation (:mod:`umi_ingest.fusion.chain`,
:mod:`umi_ingest.fusion.orientation`), gated on the Mahalanobis distance of each innovation. The
filtered states of accepted samples are kept for the backward (smoothing) pass.

Samples form *tracks*: runs the filter followed without a break. The rules, in order:

1. A track ends when no sample was accepted for more than ``max_gap_s`` (a dropout, or rejected
   samples only): a gap the output must not bridge. The next trusted sample starts a new track.
2. A sample that fails either gate of a *confirmed* track (one with ``confirm_samples`` samples)
   is rejected, and starts (or joins) a *burst*: a second filter fed with the rejected samples
   that agree with each other. While a burst is open, a sample that passes the track's gate but
   is more likely under the burst's filter (a later sample of the same wrong solution, let in by a
   gate that widened while no sample was accepted) is rejected too. So a burst of outliers,
   whatever its length under the bound, never pulls the track: the gate compares against the
   prediction, and the burst is recognised as one thing.
3. At each rejection the fusion looks ahead: if some later sample within ``max_gap_s`` of the
   track's last one is the track's again (passes its gates, and is likelier under it than under
   the burst), the track *resumes*. If not, the tracker jumped and stayed (a re-acquisition after a
   solver jump, a universe shift): the track ends in a *switch* and the burst becomes the next
   track, its samples accepted after all. Motion within the hand model never does this: the gate
   grows with the time since the last accepted sample as fast as the model lets a hand move.
4. An unconfirmed track that fails a gate is dropped at once (its samples: ``SHORT_TRACK``) and a
   new one starts at the failing sample: a lone outlier can start a track, but not keep it.
5. Afterwards, a confirmed track shorter than ``min_track_s`` that began or ended in a switch is
   dropped (``SHORT_TRACK``): a wrong solution that outlived the gate, contradicted by a longer
   neighbour.

The measurement noise R is not fixed: it follows the innovations of the accepted samples
(:class:`_Noise`), between the nominal VIVE jitter and a cap (config), and a sample that fails the
gate under the current R but passes it under the cap is accepted with its noise raised to the cap
(:func:`_within_noise_cap`). A few millimetres of correction sawtooth or a degree
of jitter is then noise with an honest covariance, not a jump that ends the track; centimetres and
tens of degrees stay outside even the widest gate.

Times are float seconds from the first sample; positions metres; quaternions scalar-last.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from umi_ingest.fusion.chain import initial_cov, predict_cov, update_cov
from umi_ingest.fusion.config import FusionConfig, Reject
from umi_ingest.fusion.orientation import Quat, qconj, qexp, qlog, qmul, qnormalize

__all__ = ["Track", "GateResult", "gate_samples"]

GAP, SWITCH, END = "gap", "switch", "end"
# numpy does not take IntFlag members as plain Python ints in in-place ufuncs.
_SHORT = np.uint8(Reject.SHORT_TRACK)
_POS_GATE = np.uint8(Reject.POSITION_GATE)
_ROT_GATE = np.uint8(Reject.ORIENTATION_GATE)


@dataclass(eq=False)
class Track:
    """A run of accepted samples and the filter's state after each of them.

    Stored flat, one row per sample appended (cheap to grow, cheap to turn into arrays):
    ``pos`` ``(x, y, z, vx, vy, vz, ax, ay, az)``; ``quat`` scalar-last; ``rates``
    ``(wx, wy, wz, alpha_x, alpha_y, alpha_z)`` in the parent frame; ``pos_cov`` / ``rot_cov`` the
    chain covariances (upper triangles, shared by the three axes). :meth:`array` reshapes.
    """

    start: str  # GAP (after a gap or at the start) or SWITCH (after a jump of a confirmed track)
    end: str = END
    index: list[int] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    pos: list[float] = field(default_factory=list)
    pos_cov: list[float] = field(default_factory=list)
    quat: list[float] = field(default_factory=list)
    rates: list[float] = field(default_factory=list)
    rot_cov: list[float] = field(default_factory=list)
    r_pos: list[float] = field(default_factory=list)  # measurement variance used, per axis
    r_rot: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.index)

    def array(self, name: str) -> np.ndarray:
        """A stored quantity as ``(n, width)`` float64."""
        return np.array(getattr(self, name), dtype=np.float64).reshape(len(self.index), -1)

    @property
    def duration_s(self) -> float:
        return self.t[-1] - self.t[0]


@dataclass(eq=False)
class GateResult:
    reason: np.ndarray  # uint8 (N,), Reject flags; 0 = accepted
    tracks: list[Track]  # the tracks kept, in time order
    n_switches: int  # jumps the tracker made and stayed at (rule 3)
    n_dropped_tracks: int  # confirmed tracks dropped by rule 5


# Innovations needed before R follows them: enough that one glitch is an eighth of the mean.
_MIN_NOISE_SAMPLES = 8


class _Noise:
    """The measurement noise of one tracker's stream, from its recent innovations (adaptive R).

    Each accepted sample's innovation ``y`` against the track's prediction says
    ``E|y|^2 = 3 (P_pred + R)``; R is the mean of ``|y|^2 / 3 - P_pred`` over the last
    ``noise_window`` samples, each ``|y|^2`` capped at ``(3 sigma_max)^2`` per axis, and R kept
    between the nominal noise and its cap (config). A mean, not a median: a correction sawtooth
    is mostly smooth drift that the filter follows, its error shows in the one snap in ten.
    Only accepted samples count (snaps and jitter within the caps are accepted,
    down-weighted: :func:`_within_noise_cap`), so glitches never widen the gate. The estimate
    belongs to the stream, not to a track: a new track keeps it.
    """

    __slots__ = ("cfg", "yp", "yr", "sp", "sr", "cap_p", "cap_r", "r_pos", "r_rot")

    def __init__(self, cfg: FusionConfig):
        self.cfg = cfg
        self.yp: deque[float] = deque()
        self.yr: deque[float] = deque()
        self.sp = self.sr = 0.0
        self.cap_p, self.cap_r = 27.0 * cfg.r_pos_max, 27.0 * cfg.r_rot_max
        self.r_pos, self.r_rot = cfg.r_pos, cfg.r_rot

    def add(self, prediction) -> None:
        _, _, _, P, y, _, Pr, e, _, _ = prediction
        cfg = self.cfg
        vp = min(y[0] * y[0] + y[1] * y[1] + y[2] * y[2], self.cap_p) / 3.0 - P[0]
        vr = min(e[0] * e[0] + e[1] * e[1] + e[2] * e[2], self.cap_r) / 3.0 - Pr[0]
        self.yp.append(vp)
        self.yr.append(vr)
        self.sp += vp
        self.sr += vr
        if len(self.yp) > cfg.noise_window:
            self.sp -= self.yp.popleft()
            self.sr -= self.yr.popleft()
        if len(self.yp) >= _MIN_NOISE_SAMPLES:
            k = len(self.yp)
            self.r_pos = min(max(self.sp / k, cfg.r_pos), cfg.r_pos_max)
            self.r_rot = min(max(self.sr / k, cfg.r_rot), cfg.r_rot_max)


class _Filter:
    """The pose filter of one track, on Python floats (see :mod:`umi_ingest.fusion.chain` for why)."""

    __slots__ = ("cfg", "noise", "track", "t", "x", "P", "q", "w", "Pr", "rp", "rr")

    def __init__(
        self, cfg: FusionConfig, noise: _Noise, track: Track, i: int, t: float, p, q: Quat, s=1.0
    ):
        self.cfg = cfg
        self.noise = noise
        self.rp, self.rr = noise.r_pos * s, noise.r_rot * s
        self.track = track
        self.t = t
        self.x = (p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.P = initial_cov(self.rp, cfg.init_speed_mps, cfg.init_accel_mps2)
        self.q = q
        self.w = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.Pr = initial_cov(self.rr, cfg.init_ang_speed_radps, cfg.init_ang_accel_radps2)
        self._record(i)

    def copy(self) -> _Filter:
        """The same state, recording into a throwaway track (for looking ahead)."""
        other = object.__new__(_Filter)
        for name in _Filter.__slots__:
            setattr(other, name, getattr(self, name))
        other.track = Track(SWITCH)
        return other

    def _record(self, i: int) -> None:
        tr = self.track
        tr.index.append(i)
        tr.t.append(self.t)
        tr.pos.extend(self.x)
        tr.pos_cov.extend(self.P)
        tr.quat.extend(self.q)
        tr.rates.extend(self.w)
        tr.rot_cov.extend(self.Pr)
        tr.r_pos.append(self.rp)
        tr.r_rot.append(self.rr)

    def innovation(self, t: float, p, q: Quat, s: float = 1.0):
        """Prediction to ``t`` and the innovations of a measurement there (its noise scaled by
        ``s``), with their squared Mahalanobis distances ``(d2_pos, d2_rot, prediction)``."""
        cfg = self.cfg
        rp, rr = self.noise.r_pos * s, self.noise.r_rot * s
        h = t - self.t
        hh = 0.5 * h * h
        x0, x1, x2, v0, v1, v2, a0, a1, a2 = self.x
        px = (x0 + h * v0 + hh * a0, x1 + h * v1 + hh * a1, x2 + h * v2 + hh * a2)
        P = predict_cov(self.P, h, cfg.q_pos)
        y = (p[0] - px[0], p[1] - px[1], p[2] - px[2])
        d2p = (y[0] * y[0] + y[1] * y[1] + y[2] * y[2]) / (P[0] + rp)
        w0, w1, w2, b0, b1, b2 = self.w
        q_pred = qmul(qexp(w0 * h + b0 * hh, w1 * h + b1 * hh, w2 * h + b2 * hh), self.q)
        Pr = predict_cov(self.Pr, h, cfg.q_rot)
        e = qlog(qmul(q, qconj(q_pred)))
        d2r = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) / (Pr[0] + rr)
        return d2p, d2r, (t, h, px, P, y, q_pred, Pr, e, rp, rr)

    def update(self, i: int, prediction) -> None:
        t, h, px, P, y, q_pred, Pr, e, rp, rr = prediction
        self.rp, self.rr = rp, rr
        x0, x1, x2, v0, v1, v2, a0, a1, a2 = self.x
        self.P, k0, k1, k2 = update_cov(P, rp)
        self.x = (
            px[0] + k0 * y[0],
            px[1] + k0 * y[1],
            px[2] + k0 * y[2],
            v0 + h * a0 + k1 * y[0],
            v1 + h * a1 + k1 * y[1],
            v2 + h * a2 + k1 * y[2],
            a0 + k2 * y[0],
            a1 + k2 * y[1],
            a2 + k2 * y[2],
        )
        w0, w1, w2, b0, b1, b2 = self.w
        self.Pr, k0, k1, k2 = update_cov(Pr, rr)
        self.q = qnormalize(qmul(qexp(k0 * e[0], k0 * e[1], k0 * e[2]), q_pred))
        self.w = (
            w0 + h * b0 + k1 * e[0],
            w1 + h * b1 + k1 * e[1],
            w2 + h * b2 + k1 * e[2],
            b0 + k2 * e[0],
            b1 + k2 * e[1],
            b2 + k2 * e[2],
        )
        self.t = t
        self._record(i)


def _score(d2p: float, d2r: float, prediction) -> float:
    """Negative log-likelihood of a sample under a filter's prediction (up to a constant)."""
    P, Pr, rp, rr = prediction[3], prediction[6], prediction[8], prediction[9]
    return d2p + d2r + 3.0 * (math.log(P[0] + rp) + math.log(Pr[0] + rr))


def _within_noise_cap(prediction, s: float, cfg: FusionConfig):
    """A sample off the prediction by more than the noise now allows, but by no more than the
    largest noise VIVE's corrections produce (the caps of config): the prediction with the noise
    of that sample raised to the caps, else ``None``. A correction sawtooth's snaps and mocap
    jitter are such samples: noise to weigh less, not a jump to stop at. To the caps, not just to
    the gate: weighed as precise, a degree of jitter 3 ms apart reads as hundreds of deg/s."""
    t, h, px, P, y, q_pred, Pr, e, rp, rr = prediction
    yy = y[0] * y[0] + y[1] * y[1] + y[2] * y[2]
    ee = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    gate = cfg.gate
    if yy > gate * (P[0] + cfg.r_pos_max * s) or ee > gate * (Pr[0] + cfg.r_rot_max * s):
        return None
    return (t, h, px, P, y, q_pred, Pr, e, max(rp, cfg.r_pos_max * s), max(rr, cfg.r_rot_max * s))


def gate_samples(
    t: np.ndarray,
    pos: np.ndarray,
    quat: np.ndarray,
    trusted: np.ndarray,
    max_gap_s: float,
    cfg: FusionConfig,
    noise_scale: np.ndarray | None = None,
) -> GateResult:
    """Run the forward pass over samples sorted by time (``t`` strictly increasing, seconds).

    ``pos`` ``(N, 3)`` metres, ``quat`` ``(N, 4)`` scalar-last, ``trusted`` ``(N,)``: untrusted
    samples are skipped (``Reject.UNTRUSTED``). ``noise_scale`` ``(N,)`` multiplies a sample's
    measurement variance (rows that shared a stamp: :mod:`umi_ingest.fusion.clean`).
    """
    n = len(t)
    reason = np.zeros(n, dtype=np.uint8)
    reason[~trusted] = np.uint8(Reject.UNTRUSTED)
    order = np.flatnonzero(trusted).tolist()
    ts, ps, qs = t.tolist(), pos.tolist(), quat.tolist()
    ss = [1.0] * n if noise_scale is None else np.asarray(noise_scale, dtype=np.float64).tolist()
    noise = _Noise(cfg)
    gate, k_confirm = cfg.gate, cfg.confirm_samples
    kept: list[Track] = []
    n_switches = 0

    def finish(f: _Filter, end: str) -> None:
        f.track.end = end
        if len(f.track) < k_confirm:
            reason[f.track.index] |= _SHORT
        else:
            kept.append(f.track)

    def assign(f: _Filter, b: _Filter | None, j: int):
        """Which filter sample ``j`` belongs to: ``(to_track, to_burst, d2p, d2r, pf, pb)``."""
        d2p, d2r, pf = f.innovation(ts[j], ps[j], qs[j], ss[j])
        ok_f = d2p <= gate and d2r <= gate
        ok_b, e2p, e2r, pb = False, 0.0, 0.0, None
        if b is not None:
            e2p, e2r, pb = b.innovation(ts[j], ps[j], qs[j], ss[j])
            ok_b = e2p <= gate and e2r <= gate
        if ok_f and ok_b and _score(e2p, e2r, pb) < _score(d2p, d2r, pf):
            ok_f = False
        elif not ok_f and not ok_b:
            widened = _within_noise_cap(pf, ss[j], cfg)
            if widened is not None:
                ok_f, pf = True, widened
        return ok_f, ok_b and not ok_f, d2p, d2r, pf, pb

    def resumes(f: _Filter, b: _Filter, m: int) -> bool:
        """Is a sample after ``order[m]``, within the gap bound, the track's again?"""
        b = b.copy()
        for j in order[m + 1 :]:
            if ts[j] - f.t > max_gap_s:
                return False
            to_track, to_burst, _, _, _, pb = assign(f, b, j)
            if to_track:
                return True
            if to_burst:
                b.update(j, pb)
        return False

    f: _Filter | None = None  # the track's filter
    b: _Filter | None = None  # the burst's filter, while one is open
    burst_flags = np.uint8(0)
    for m, i in enumerate(order):
        ti = ts[i]
        if f is not None and ti - f.t > max_gap_s:
            finish(f, GAP)
            f = b = None
        if f is None:
            f = _Filter(cfg, noise, Track(GAP), i, ti, ps[i], qs[i], ss[i])
            continue
        to_track, to_burst, d2p, d2r, pf, pb = assign(f, b, i)
        if to_track:
            noise.add(pf)
            f.update(i, pf)
            b = None
            continue
        if len(f.track) < k_confirm:
            # Rule 4. A track that follows a switch passes that mark on until one confirms.
            start = SWITCH if f.track.start == SWITCH else GAP
            finish(f, SWITCH)
            f, b = _Filter(cfg, noise, Track(start), i, ti, ps[i], qs[i], ss[i]), None
            continue
        if to_burst:
            assert b is not None  # assign() sends a pose to the burst only when there is one
            b.update(i, pb)
        else:
            b = _Filter(cfg, noise, Track(SWITCH), i, ti, ps[i], qs[i], ss[i])
            # It failed the track's gates (else it would be the track's or the burst's).
            burst_flags = np.uint8(
                (_POS_GATE if d2p > gate else 0) | (_ROT_GATE if d2r > gate else 0)
            )
        reason[i] |= burst_flags
        if resumes(f, b, m):
            continue
        n_switches += 1
        finish(f, SWITCH)
        reason[b.track.index] = 0
        f, b = b, None
    if f is not None:
        finish(f, END)

    tracks, n_dropped = [], 0
    for tr in kept:
        if tr.duration_s < cfg.min_track_s and SWITCH in (tr.start, tr.end):
            reason[tr.index] |= _SHORT
            n_dropped += 1
        else:
            tracks.append(tr)
    return GateResult(reason, tracks, n_switches, n_dropped)
