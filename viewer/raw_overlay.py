"""An episode's raw tracker samples beside its fused poses, drawn as ``world/{side}_raw_samples``.

Episodes of format 1.1 record what fusion decided about every raw sample (``/{side}_tracker/fusion``,
``schemas.fusion_decisions``), with the sample's pose in the world: :func:`log_fusion_decisions`
draws them as they are, grey when accepted, red when rejected (labelled with the reason: gates,
spin, short track, contradicting stamps), yellow when untrusted (OpenVR did not vouch for them).
Nothing is re-judged, and no session folder is needed.

Episodes of format 1.0 hold only the fused poses; the raw OpenVR samples stay in the session's
tracker logs (``raw_session_v1.md``). Given that folder, :func:`log_raw_samples` draws each gripper
tracker's samples over the episode (+-0.5 s), grey when trusted (Running_OK), yellow when not, red
when trusted but more than ``schemas.qc.JUMP_M`` or ``FLIP_DEG`` from the fused tracker pose at the
same time: a guess at the fusion's decisions, for old episodes only (judged only between the
episode's first and last valid frame). OpenVR's universe is mapped to the episode's world by the
transform that best carries the trusted samples nearest each valid frame onto the fused tracker
poses (median position, mean rotation): ``T_world_universe``. Times: tracker logs and episode
frames share the host clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from schemas import mcap_format as M
from schemas import qc as Q
from schemas.episode_read import Episode
from schemas.fusion_decisions import Decision, reason_names
from schemas.raw_logs import read_tracker_log
from schemas.session import load_session
from viewer.sink import Sink

OUTLIER_M = Q.JUMP_M  # a trusted sample this far from the fused pose is a jump
OUTLIER_RAD = np.deg2rad(Q.FLIP_DEG)  # ... or turned this far from it (a flip)
MARGIN_NS = 500_000_000
GREY, YELLOW, RED = (150, 150, 150), (230, 200, 40), (230, 40, 40)


def _nearest(sorted_t: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into ``sorted_t`` (non-empty) of the time nearest each of ``query``."""
    j = np.clip(np.searchsorted(sorted_t, query), 1, max(sorted_t.size - 1, 1))
    j = np.minimum(j, sorted_t.size - 1)
    left = np.maximum(j - 1, 0)
    return np.where(np.abs(sorted_t[left] - query) < np.abs(sorted_t[j] - query), left, j)


def world_from_universe(
    t_frames: np.ndarray,
    T_world_tracker: np.ndarray,
    valid: np.ndarray,
    t: np.ndarray,
    T: np.ndarray,
) -> np.ndarray | None:
    """``T_world_universe`` from fused tracker poses and trusted raw samples (module docstring)."""
    frames = np.flatnonzero(valid)
    if frames.size == 0 or t.size == 0:
        return None
    per = T_world_tracker[frames] @ np.linalg.inv(T[_nearest(t, t_frames[frames])])
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(per[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = np.median(per[:, :3, 3], axis=0)
    return out


@dataclass
class RawSamples:
    """One tracker's raw samples over an episode, in its world frame."""

    tracker: dict  # the session.json tracker entry
    rows: np.ndarray  # (n,) index of each sample's row in the tracker log (file order)
    t_ns: np.ndarray  # (n,) host time
    p_world: np.ndarray  # (n, 3) tracker position in the episode's world, metres
    trusted: np.ndarray  # (n,) Running_OK, valid and connected
    off: np.ndarray  # (n,) more than OUTLIER_M from the fused tracker position
    distance_m: np.ndarray  # (n,) from the fused tracker position (NaN outside the valid span)


def raw_samples(ep: Episode, session_dir: Path) -> tuple[dict[str, RawSamples], list[str]]:
    """Each arm's :class:`RawSamples` (module docstring), and notes on arms that have none."""
    session_dir = Path(session_dir)
    doc = load_session(session_dir)
    calib = ep.metadata.get(M.META_CALIBRATION, {})
    t0, t1 = int(ep.t_ns[0]) - MARGIN_NS, int(ep.t_ns[-1]) + MARGIN_NS
    out, notes = {}, []
    for side, arm in ep.arms.items():
        serial = calib.get(f"{side}.tracker_serial")
        tracker = next((x for x in doc.get("trackers", []) if x.get("serial") == serial), None)
        T_tracker_tcp = M.metadata_matrix(calib, f"{side}.T_tracker_tcp")
        if tracker is None or T_tracker_tcp is None:
            notes.append(f"{side}: tracker {serial!r} or its extrinsics not found; no raw samples")
            continue
        log = read_tracker_log(session_dir / tracker["pose_log"], tracker.get("pose_format"))
        order = np.argsort(log.host_time_ns, kind="stable")
        t, T = log.host_time_ns[order], log.T[order]
        keep = (t >= t0) & (t <= t1) & np.isfinite(T).all(axis=(1, 2))
        rows, t, T, trusted = order[keep], t[keep], T[keep], log.trustworthy[order][keep]
        T_world_tracker = arm.T_world_tcp @ np.linalg.inv(T_tracker_tcp)
        T_wu = world_from_universe(ep.t_ns, T_world_tracker, arm.pose_valid, t[trusted], T[trusted])
        if T_wu is None:
            notes.append(f"{side}: no trusted raw sample near a valid frame; no raw samples")
            continue
        p = (T_wu @ T)[:, :3, 3]
        ok = arm.pose_valid
        fused = np.stack(
            [np.interp(t, ep.t_ns[ok], T_world_tracker[ok, i, 3]) for i in range(3)], axis=1
        )
        # Judged only between valid frames: outside them the fused track is not known.
        inside = (t >= ep.t_ns[ok][0]) & (t <= ep.t_ns[ok][-1])
        distance = np.where(inside, np.linalg.norm(p - fused, axis=1), np.nan)
        # Flips keep the position and turn the tracker: compare with the nearest valid frame.
        valid_frames = np.flatnonzero(ok)
        near = valid_frames[_nearest(ep.t_ns[valid_frames], t)]
        R_rel = np.swapaxes(T_world_tracker[near, :3, :3], 1, 2) @ (T_wu @ T)[:, :3, :3]
        angle = np.where(inside, Rotation.from_matrix(R_rel).magnitude(), np.nan)
        off = (np.nan_to_num(distance) > OUTLIER_M) | (np.nan_to_num(angle) > OUTLIER_RAD)
        out[side] = RawSamples(tracker, rows, t, p, trusted, off, distance)
    return out, notes


def has_fusion_decisions(ep: Episode) -> bool:
    return any(arm.fusion is not None for arm in ep.arms.values())


def log_fusion_decisions(sink: Sink, ep: Episode) -> None:
    """The recorded decisions of a 1.1 episode (module docstring); nothing for a 1.0 one."""
    for side, arm in ep.arms.items():
        rec = arm.fusion
        if rec is None:
            continue
        d = rec.decision
        colors = np.select(
            [d[:, None] == Decision.ACCEPTED, d[:, None] == Decision.REJECTED],
            [np.array(GREY), np.array(RED)],
            np.array(YELLOW),
        ).astype(np.uint8)
        ok = np.isfinite(rec.position).all(axis=1)
        labels = [reason_names(int(r)) for r in rec.reason[ok]]
        sink.static(
            f"world/{side}_raw_samples",
            rr.Points3D(rec.position[ok], colors=colors[ok], radii=0.0015, labels=labels),
        )
        by_reason: dict[str, int] = {}
        for r in rec.reason[d == Decision.REJECTED].tolist():
            by_reason[reason_names(r)] = by_reason.get(reason_names(r), 0) + 1
        sink.note(
            f"{side}: {rec.sample_t_ns.size} raw samples as fusion decided: "
            f"{int((d == Decision.ACCEPTED).sum())} accepted (grey), "
            f"{int((d == Decision.REJECTED).sum())} rejected (red: "
            + (", ".join(f"{k} {v}" for k, v in sorted(by_reason.items())) or "none")
            + f"), {int((d == Decision.UNTRUSTED).sum())} untrusted (yellow); "
            f"{int(rec.unsupported.sum())} frames unsupported by them"
        )


def log_raw_samples(sink: Sink, ep: Episode, session_dir: Path) -> None:
    """A 1.0 episode's raw samples from its session folder, judged here (module docstring)."""
    found, notes = raw_samples(ep, session_dir)
    for note in notes:
        sink.note(note)
    for side, r in found.items():
        colors = np.where(r.trusted[:, None], np.where(r.off[:, None], RED, GREY), YELLOW)
        sink.static(
            f"world/{side}_raw_samples",
            rr.Points3D(r.p_world, colors=colors.astype(np.uint8), radii=0.0015),
        )
        sink.note(
            f"{side}: {r.t_ns.size} raw samples from {r.tracker['pose_log']}: "
            f"{int(r.trusted.sum())} trusted, {int((r.trusted & r.off).sum())} more than "
            f"{OUTLIER_M * 100:.0f} cm or {np.rad2deg(OUTLIER_RAD):.0f} deg off the fused pose "
            f"(red), {int((~r.trusted).sum())} not Running_OK (yellow)"
        )
