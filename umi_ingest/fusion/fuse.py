"""Pose fusion: one VIVE tracker's irregular, glitchy pose log -> its pose at every camera frame.

Conventions (stated once for every module of :mod:`umi_ingest.fusion`):

- Poses are ``T_parent_child`` 4x4 (``schemas.poses``); the fusion works in whatever fixed frame its
  samples are in (OpenVR's universe as logged, or the world after
  :meth:`~umi_ingest.fusion.reference.WorldFrame.to_world`) and answers in that frame.
- Times are int64 nanoseconds on the host clock at the interface, float seconds inside.
- Lengths metres, angles radians; quaternions scalar-last (scipy). Rotation covariances are in the
  tangent space of the parent frame (left perturbation ``R = Exp(delta) R_hat``), rad^2.

The pipeline: :func:`clean_samples` sorts a log by time and settles duplicated stamps (rows that
share one are kept, weighed as readings of one instant here); :func:`fuse_tracker` rejects solver
spins (:mod:`umi_ingest.fusion.spin`), gates samples with a measurement noise adapted to the
stream (forward pass, :mod:`umi_ingest.fusion.gate`), smooths every track (backward pass,
:mod:`umi_ingest.fusion.smooth`) and evaluates it at the query times, where the accepted samples
support it (:mod:`umi_ingest.fusion.support`); the static
reference defines the world (:func:`world_from_reference`); extrinsics turn tracker poses into TCP
and camera poses (:func:`gripper_poses`). With a reference, fuse the samples in the world frame
(``fuse_tracker(t, world.to_world(t, T), ...)``): a universe shift is then undone before the
filter sees it, instead of being a jump the track must stop at.

Why not filterpy's ``KalmanFilter`` in the pipeline: its per-step Python makes one forward pass of
the two filters cost ~4 s per tracker-minute here (the ``kf_forward`` baseline of
``benchmarks/fusion.py``, which keeps filterpy); the same maths (checked against filterpy by the
tests) on floats for the forward pass and vectorised for the backward pass costs ~0.2 s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.poses import is_rotation, make_T
from umi_ingest.fusion.clean import SAME_STAMP_NS, CleanReport, clean_samples
from umi_ingest.fusion.config import FusionConfig, Reject
from umi_ingest.fusion.extrinsics import GripperPoses, apply_extrinsics, gripper_poses
from umi_ingest.fusion.gate import GateResult, gate_samples
from umi_ingest.fusion.reference import ReferenceReport, WorldFrame, world_from_reference
from umi_ingest.fusion.smooth import SmoothedTrack, smooth_track
from umi_ingest.fusion.spin import spin_samples
from umi_ingest.fusion.support import support

__all__ = [
    "FusionConfig",
    "Reject",
    "CleanReport",
    "FusionReport",
    "FusedTrack",
    "clean_samples",
    "fuse_tracker",
    "fuse_samples",
    "FusedSamples",
    "world_from_reference",
    "WorldFrame",
    "ReferenceReport",
    "apply_extrinsics",
    "gripper_poses",
    "GripperPoses",
]


@dataclass(frozen=True, eq=False)
class FusionReport:
    n_samples: int
    n_trusted: int
    n_accepted: int
    rejected: dict[str, int]  # per Reject flag name (a sample failing both gates counts twice)
    n_tracks: int
    n_switches: int  # the tracker jumped and stayed (solver re-acquisition, universe shift)
    n_dropped_tracks: int  # brief wrong solutions dropped whole
    tracks: list[dict] = field(default_factory=list)  # t_start_ns, t_end_ns, n_samples, start, end
    n_queries: int = 0
    n_valid: int = 0
    n_unsupported: int = 0  # queries inside a track that its samples do not support (invented)
    n_same_stamp_kept: int = 0  # samples that shared a stamp, kept with inflated noise

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class FusedTrack:
    """The fused pose of one tracker at the query times, and the verdict on every sample.

    Per query (``M``): ``T`` the tracker's pose (NaN where not valid), ``valid``, ``pos_cov`` /
    ``rot_cov`` ``(M, 3, 3)`` (m^2, rad^2; NaN where not valid), ``gap_ms`` (length of the interval
    between the accepted samples that bracket the query: 0 on a sample, inf with none on one side),
    ``track`` (index into ``report.tracks``, -1 where not valid), ``unsupported`` (inside a
    track, but in a span its samples do not support: :mod:`umi_ingest.fusion.support`).
    Per input sample (``N``): ``reason`` (:class:`Reject` flags, 0 = accepted).
    A query is valid iff it lies inside a track and is supported; tracks never span more than
    ``max_gap_s`` without an accepted sample, nor a jump of the tracker. The covariances include
    the gap to the accepted samples on both sides and the noise the gate adapted to.
    """

    query_t_ns: np.ndarray
    T: np.ndarray
    valid: np.ndarray
    pos_cov: np.ndarray
    rot_cov: np.ndarray
    gap_ms: np.ndarray
    track: np.ndarray
    reason: np.ndarray
    report: FusionReport
    unsupported: np.ndarray

    @property
    def accepted(self) -> np.ndarray:
        return self.reason == 0

    @property
    def rejected(self) -> np.ndarray:
        return self.reason != 0


def _gap_ms(accepted_ns: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    n = len(accepted_ns)
    gap = np.full(len(query_ns), np.inf)
    if n == 0:
        return gap
    nxt = np.searchsorted(accepted_ns, query_ns, side="left")
    on_sample = (nxt < n) & (accepted_ns[np.minimum(nxt, n - 1)] == query_ns)
    inside = (nxt > 0) & (nxt < n)
    j = nxt[inside]
    gap[inside] = (accepted_ns[j] - accepted_ns[j - 1]) * 1e-6
    gap[on_sample] = 0.0
    return gap


def fuse_tracker(
    t_ns: np.ndarray,
    T_universe_tracker: np.ndarray,
    trusted: np.ndarray,
    query_t_ns: np.ndarray,
    *,
    max_gap_s: float = 0.1,
    config: FusionConfig = FusionConfig(),
) -> FusedTrack:
    """Fuse one tracker's samples into its pose at ``query_t_ns`` (any order).

    ``t_ns`` must strictly increase (use :func:`clean_samples`); ``T_universe_tracker`` ``(N, 4,
    4)``; ``trusted`` ``(N,)``. Samples that are not finite rigid transforms count as untrusted.
    The same as ``fuse_samples(...).at(query_t_ns)``.
    """
    return fuse_samples(t_ns, T_universe_tracker, trusted, max_gap_s=max_gap_s, config=config).at(
        query_t_ns
    )


def fuse_samples(
    t_ns: np.ndarray,
    T_universe_tracker: np.ndarray,
    trusted: np.ndarray,
    *,
    max_gap_s: float = 0.1,
    config: FusionConfig = FusionConfig(),
) -> FusedSamples:
    """The part of :func:`fuse_tracker` that needs no query times: gating and smoothing.

    Ingest runs it while the cameras are still being decoded (the frame times wait on the clock
    estimate), and evaluates the result at the frames afterwards (:meth:`FusedSamples.at`).
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    T = np.asarray(T_universe_tracker, dtype=np.float64)
    n = len(t_ns)
    if T.shape != (n, 4, 4) or np.shape(trusted) != (n,):
        raise ValueError(f"expected T (N, 4, 4) and trusted (N,) for N={n} stamps")
    if n > 1 and not (np.diff(t_ns) > 0).all():
        raise ValueError("t_ns must strictly increase: pass the log through clean_samples first")
    trusted = np.asarray(trusted, dtype=bool).copy()
    finite = np.isfinite(T).all(axis=(1, 2))
    trusted &= finite
    trusted[trusted] = is_rotation(T[trusted, :3, :3], tol=1e-4)

    t0 = int(t_ns[0]) if n else 0
    t = (t_ns - t0) * 1e-9
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    if trusted.any():
        quat[trusted] = Rotation.from_matrix(T[trusted, :3, :3]).as_quat()
    pos = np.where(trusted[:, None], T[:, :3, 3], 0.0)
    scale, conflict = _same_stamp_noise(t_ns, pos, quat, trusted, config)
    spin = spin_samples(t, quat, trusted & ~conflict, config)
    gate = gate_samples(t, pos, quat, trusted & ~conflict & ~spin, max_gap_s, config, scale)
    gate.reason[conflict] = np.uint8(Reject.DUPLICATE_CONFLICT)
    gate.reason[spin] = np.uint8(Reject.SPIN)
    smoothed = [smooth_track(tr, config.q_pos, config.q_rot) for tr in gate.tracks]
    return FusedSamples(
        t_ns=t_ns,
        t0_ns=t0,
        trusted=trusted,
        gate=gate,
        smoothed=smoothed,
        config=config,
        n_same_stamp=int(((scale > 1.0) & ~conflict).sum()),
    )


def _same_stamp_noise(t_ns, pos, quat, trusted, cfg: FusionConfig):
    """Rows that shared a stamp (:func:`clean_samples` spaces them ``SAME_STAMP_NS`` apart, in
    arrival order): ``(noise_scale (N,), conflict (N,))``.

    The rows of a group are measurements of one instant: each counts for ``1/k`` of a sample (its
    variance times ``k``) and, where they disagree by more than the nominal noise, their spread
    is the noise. A group whose rows contradict each other beyond the gate even at the largest
    noise VIVE produces holds a wrong solution, and which row is it nothing says: all rejected.
    """
    n = len(t_ns)
    scale = np.ones(n)
    conflict = np.zeros(n, dtype=bool)
    if n < 2:
        return scale, conflict
    close = np.diff(t_ns) <= SAME_STAMP_NS
    if not close.any():
        return scale, conflict
    starts = np.flatnonzero(np.r_[True, ~close])
    ends = np.r_[starts[1:], n]
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        members = np.arange(a, b)[trusted[a:b]]
        if len(members) < 2:
            continue
        k = len(members)
        dp = pos[members] - pos[members].mean(axis=0)
        R = Rotation.from_quat(quat[members])
        dr = (R * R.mean().inv()).as_rotvec()
        # Per-axis spread of k readings of one value; the widest pair for the contradiction.
        var_p = float((dp**2).sum()) / (3 * max(k - 1, 1))
        var_r = float((dr**2).sum()) / (3 * max(k - 1, 1))
        wide_p = float(np.ptp(pos[members], axis=0) @ np.ptp(pos[members], axis=0))
        wide_r = float(((R[1:] * R[0].inv()).magnitude() ** 2).max())
        if wide_p > 2 * cfg.r_pos_max * cfg.gate or wide_r > 2 * cfg.r_rot_max * cfg.gate:
            conflict[members] = True
            continue
        scale[members] = k * max(1.0, var_p / cfg.r_pos, var_r / cfg.r_rot)
    return scale, conflict


@dataclass(frozen=True, eq=False)
class FusedSamples:
    """One tracker's gated and smoothed tracks (:func:`fuse_samples`), to evaluate at any times."""

    t_ns: np.ndarray
    t0_ns: int
    trusted: np.ndarray
    gate: GateResult
    smoothed: list[SmoothedTrack]
    config: FusionConfig = FusionConfig()
    n_same_stamp: int = 0

    def at(self, query_t_ns: np.ndarray) -> FusedTrack:
        """The fused pose at ``query_t_ns`` (any order); see :class:`FusedTrack`."""
        t_ns, gate = self.t_ns, self.gate
        query_t_ns = np.asarray(query_t_ns, dtype=np.int64)
        n, m = len(t_ns), len(query_t_ns)
        out_T = np.full((m, 4, 4), np.nan)
        pos_cov = np.full((m, 3, 3), np.nan)
        rot_cov = np.full((m, 3, 3), np.nan)
        track_of = np.full(m, -1, dtype=np.int64)
        unsupported = np.zeros(m, dtype=bool)
        tq = (query_t_ns - self.t0_ns) * 1e-9
        tracks = []
        for k, (tr, smoothed) in enumerate(zip(gate.tracks, self.smoothed, strict=True)):
            t_start, t_end = t_ns[tr.index[0]], t_ns[tr.index[-1]]
            inside = np.flatnonzero((query_t_ns >= t_start) & (query_t_ns <= t_end))
            if len(inside):
                p, R, var_p, var_r, rates = smoothed.at(tq[inside], with_rates=True)
                sup = support(tr, smoothed, tq[inside], p, R, var_p, var_r, rates, self.config)
                var_p = var_p + sup.extra_pos_var
                var_r = var_r + sup.extra_rot_var
                ok = inside[~sup.unsupported]
                unsupported[inside[sup.unsupported]] = True
                keep = ~sup.unsupported
                out_T[ok] = make_T(R[keep].as_matrix(), p[keep])
                pos_cov[ok] = var_p[keep, None, None] * np.eye(3)
                rot_cov[ok] = var_r[keep, None, None] * np.eye(3)
                track_of[ok] = k
            tracks.append(
                {
                    "t_start_ns": int(t_start),
                    "t_end_ns": int(t_end),
                    "n_samples": len(tr),
                    "start": tr.start,
                    "end": tr.end,
                }
            )
        accepted = gate.reason == 0
        valid = track_of >= 0
        report = FusionReport(
            n_samples=n,
            n_trusted=int(self.trusted.sum()),
            n_accepted=int(accepted.sum()),
            rejected={str(f.name): int((gate.reason & f).astype(bool).sum()) for f in Reject},
            n_tracks=len(tracks),
            n_switches=gate.n_switches,
            n_dropped_tracks=gate.n_dropped_tracks,
            tracks=tracks,
            n_queries=m,
            n_valid=int(valid.sum()),
            n_unsupported=int(unsupported.sum()),
            n_same_stamp_kept=self.n_same_stamp,
        )
        return FusedTrack(
            query_t_ns=query_t_ns,
            T=out_T,
            valid=valid,
            pos_cov=pos_cov,
            rot_cov=rot_cov,
            gap_ms=_gap_ms(t_ns[accepted], query_t_ns),
            track=track_of,
            reason=gate.reason,
            report=report,
            unsupported=unsupported,
        )
