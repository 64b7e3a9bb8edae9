"""Detectors on the fused TCP poses: tracking loss, pose jumps, jitter, yaw mistakes.

Thresholds are physical, not fitted to the simulator:
- tracking loss: FastUMI interpolates poses over at most 0.1 s; an invalid run of 0.4 s or more is
  half an action chunk (24 steps, 0.8 s) without a trustworthy pose.
- pose jump: in episodes that record fusion's decisions (format 1.1), the frames fusion found
  unsupported by its raw samples, as fusion decided them (no threshold here); and in every episode,
  a step of the fused poses from one frame to the next that departs from the steps around it
  (from the median step on either side, and from a smooth motion through them) by more than
  ``schemas.qc.JUMP_M`` or ``FLIP_DEG`` (2 cm, 10 deg: more than twice what a real hand does
  within one frame, less than every real VIVE glitch): a jump that survived fusion, its message
  saying what fusion rejected there.
- jitter: ``schemas.qc.jitter_per_frame`` over ``JITTER_MAX_MM`` (2 mm) for ``JITTER_MIN_S``
  (0.5 s): the definition ``umi ingest``'s ``jitter_mm`` is measured with, so ingest flags an
  episode exactly when this detector flags some span of it.
- yaw: UMI flags |yaw| > 40 deg: here the heading of the gripper's approach axis about the world
  vertical, away from the arm's usual heading (the circular median over the episode), held for 0.2 s
  or more. A heading, not the twist of the whole rotation: rolling the gripper about its approach
  axis (pouring, pitched down) has a large twist about the vertical and is no yaw mistake.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial.transform import Rotation

from curate.episode_view import EpisodeView
from curate.flags import ERROR, WARNING, Flag, episode_detector, merge_close, runs
from schemas import qc as Q
from schemas.fusion_decisions import Decision, reason_names

LOSS_MIN_S = 0.4
YAW_DEG = 40.0
YAW_MIN_S = 0.2
STEEP_DEG = 15.0


@episode_detector(Q.TRACKING_LOSS)
def tracking_loss(view: EpisodeView) -> list[Flag]:
    flags = []
    min_len = max(1, int(round(LOSS_MIN_S * view.fps)))
    for side, arm in view.episode.arms.items():
        for s, e in runs(~arm.pose_valid, min_len):
            dur = (e - s) / view.fps
            flags.append(
                Flag("tracking_loss", f"{side} tracker lost for {dur:.2f} s", s, e, ERROR, dur)
            )
    return flags


def _step_residuals(T: np.ndarray, valid: np.ndarray, half: int = 3, t_ns=None):
    """Per step k (frame k -> k+1): how far its translation (m) and rotation (deg) depart from the
    steps around it, as the smallest of the departures from the median step before, the median
    step after, and a smooth (cubic) motion through the two steps either side. A hand that starts
    or stops moving abruptly continues one side's motion (a kink in position, residual ~0); a hand
    that shakes follows the cubic; a glitch (a step in position, or a spike that comes back)
    matches none.

    With ``t_ns``, each step is scaled to one median frame interval first: a frame the camera
    dropped doubles the step of a hand moving steadily, and is no jump."""
    p = T[:, :3, 3]
    ok = valid[:-1] & valid[1:]
    v = np.diff(p, axis=0)
    scale = np.ones(len(v))
    if t_ns is not None and len(t_ns) > 2:
        dt = np.diff(np.asarray(t_ns, np.int64)).astype(float)
        scale = np.median(dt) / np.maximum(dt, 1.0)
    v = v * scale[:, None]
    R = T[:, :3, :3]
    w = np.zeros_like(v)
    idx = np.flatnonzero(ok)
    if idx.size:
        rel = np.einsum("nji,njk->nik", R[idx], R[idx + 1])  # R_k^T R_k+1, in the TCP frame
        w[idx] = Rotation.from_matrix(rel).as_rotvec() * scale[idx, None]
    n = v.shape[0]
    if n == 0:
        return np.zeros(0), np.zeros(0)

    def departure(x: np.ndarray) -> np.ndarray:
        # The ``half`` steps before and after each step (valid ones only: NaN elsewhere, which
        # the median skips), as windows over a NaN-padded copy.
        pad = np.full((half, 3), np.nan)
        xs = np.concatenate([pad, np.where(ok[:, None], x, np.nan), pad])
        win = np.lib.stride_tricks.sliding_window_view(xs, half, axis=0)  # (n + half + 1, 3, half)
        before, after = win[:n], win[half + 1 : half + 1 + n]
        counts = [np.isfinite(b[:, 0, :]).sum(axis=1) for b in (before, after)]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # windows without a valid step
            dev = [np.linalg.norm(x - np.nanmedian(b, axis=2), axis=1) for b in (before, after)]
        enough = ok & (counts[0] >= 2) & (counts[1] >= 2)
        # A smooth motion through the two steps either side (cubic interpolation, weights
        # -1/6, 2/3, 2/3, -1/6): what an oscillating hand does. A median step cannot follow a
        # 5 Hz shake (its step turns by its full amplitude within a frame), but the cubic misses
        # a sinusoid of phase step th by only 1 - (4 cos th - cos 2th) / 3 of its step: 17 % at
        # 5 Hz and 30 Hz, so a +-2 cm shake departs 3.5 mm. A glitch departs by its own size
        # from this as from the medians (a step: once; a spike that comes back: 5/3 of it).
        xs = np.where(ok[:, None], x, np.nan)
        pad2 = np.full((2, 3), np.nan)
        xp = np.concatenate([pad2, xs, pad2])
        smooth = (-xp[:-4] + 4 * xp[1:-3] + 4 * xp[3:-1] - xp[4:]) / 6
        dev_smooth = np.linalg.norm(x - smooth, axis=1)
        both = np.fmin(np.minimum(dev[0], dev[1]), dev_smooth)  # NaN smooth: the medians alone
        return np.where(enough, both, 0.0)

    return departure(v), np.rad2deg(departure(w))


def _fusion_note(arm, s: int, e: int) -> str:
    """What the recorded fusion decided about the raw samples of frames ``s..e`` (format 1.1)."""
    rec = arm.fusion
    if rec is None:
        return ""
    inside = (rec.sample_frame >= s) & (rec.sample_frame <= e)
    rejected = inside & (rec.decision == Decision.REJECTED)
    reasons = sorted({reason_names(r) for r in rec.reason[rejected].tolist()})
    return f"; fusion rejected {int(rejected.sum())} of {int(inside.sum())} raw samples there" + (
        f" ({', '.join(reasons)})" if reasons else ""
    )


@episode_detector(Q.POSE_JUMP)
def pose_jump(view: EpisodeView) -> list[Flag]:
    flags = []
    for side, arm in view.episode.arms.items():
        rec = arm.fusion
        if rec is not None:
            # Fusion's own verdict (format 1.1): frames inside a track whose samples do not
            # support the pose (an invented rotation, a speed no hand reaches).
            for s, e in merge_close(runs(rec.unsupported), gap=3):
                flags.append(
                    Flag(
                        "pose_jump",
                        f"{side} tracker pose unsupported by its samples for {e - s} frame(s)"
                        + _fusion_note(arm, s, e),
                        s,
                        e,
                        ERROR,
                        float(e - s),
                    )
                )
        if arm.pose_valid.sum() < 8:
            continue
        # What survived fusion: a step of the fused poses unlike the steps around it.
        dp, dr = _step_residuals(arm.T_world_tcp, arm.pose_valid, t_ns=view.t_ns)
        bad = (dp > Q.JUMP_M) | (dr > Q.FLIP_DEG)
        for s, e in merge_close(runs(bad), gap=3):
            worst_m, worst_deg = dp[s:e].max(), dr[s:e].max()
            flags.append(
                Flag(
                    "pose_jump",
                    f"{side} TCP jumps {worst_m * 100:.1f} cm / {worst_deg:.0f} deg in one frame"
                    + _fusion_note(arm, s, e + 1),
                    s,
                    e + 1,  # step k joins frames k and k+1
                    ERROR,
                    float(worst_m),
                )
            )
    return flags


@episode_detector(Q.JITTER)
def jitter(view: EpisodeView) -> list[Flag]:
    flags = []
    for side, arm in view.episode.arms.items():
        j = Q.jitter_per_frame(arm.T_world_tcp, arm.pose_valid, view.fps)
        for s, e in merge_close(Q.jitter_spans(j, view.fps), gap=int(view.fps)):
            worst = float(np.nanmax(j[s:e]))
            flags.append(
                Flag("jitter", f"{side} pose jitter {worst:.1f} mm RMS", s, e, WARNING, worst)
            )
    return flags


def heading_deg(T: np.ndarray, valid: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Per frame, the heading (deg) of the TCP's approach axis (its z, UMI's convention) in the
    plane normal to ``up``; NaN where a pose is invalid or the axis is within ``STEEP_DEG`` of the
    vertical (pointing straight down, where a heading means nothing). A roll about the approach
    axis (pouring) leaves it unchanged."""
    up = up / np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    z = T[:, :3, 2]
    h = np.rad2deg(np.arctan2(z @ e2, z @ e1))
    steep = np.abs(z @ up) > np.cos(np.deg2rad(STEEP_DEG))
    return np.where(valid & ~steep & np.isfinite(h), h, np.nan)


def yaw_deg(T: np.ndarray, valid: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Per frame, the signed heading (deg) away from the arm's usual heading: the circular median
    of its headings over the episode, which a turn over less than half the episode cannot move."""
    h = heading_deg(T, valid, up)
    ok = np.isfinite(h)
    if ok.sum() < 2:
        return np.full(len(T), np.nan)
    # Circular median: centre on the circular mean, take the median of the wrapped offsets.
    rad = np.deg2rad(h[ok])
    mean = np.rad2deg(np.arctan2(np.sin(rad).mean(), np.cos(rad).mean()))
    ref = mean + np.median((h[ok] - mean + 180) % 360 - 180)
    return np.where(ok, (h - ref + 180) % 360 - 180, np.nan)


@episode_detector(Q.YAW)
def yaw(view: EpisodeView) -> list[Flag]:
    flags = []
    up = view.world_up()
    for side, arm in view.episode.arms.items():
        y = yaw_deg(arm.T_world_tcp, arm.pose_valid, up)
        min_len = max(1, int(round(YAW_MIN_S * view.fps)))
        for s, e in merge_close(runs(np.abs(np.nan_to_num(y)) > YAW_DEG, min_len), gap=3):
            worst = float(np.nanmax(np.abs(y[s:e])))
            flags.append(
                Flag(
                    "yaw",
                    f"{side} gripper heading {worst:.0f} deg off its usual heading (> 40)",
                    s,
                    e,
                    ERROR,
                    worst,
                )
            )
    return flags
