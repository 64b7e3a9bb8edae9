"""The world frame from the static reference tracker: ``T_universe_world``, piecewise in time.

When a session has a ``static_reference`` tracker, its frame *is* the world (raw_session_v1). Its
pose in OpenVR's universe is constant while the universe is; after a lighthouse re-calibration the
universe shifts, every tracker's pose jumps by one rigid transform, and the reference's jump is that
transform. So ``T_universe_world`` is piecewise constant: one piece per stay of the reference.

Method: a running median over ``window_s`` of the reference's position and rotation (as rotation
vectors around a robust mean) ignores glitch bursts shorter than half the window; a step of that
median above ``shift_pos_m`` / ``shift_rot_rad`` starts a new piece; pieces shorter than
``min_stay_s`` are glitches and dropped; neighbouring pieces that agree are merged. Each piece's
pose is the mean of its inliers (samples within ``inlier_pos_m`` / ``inlier_rot_rad`` of its
median), so flips and jumps never bias it. A reference that was bumped also "jumps and stays": the
report cannot tell that from a universe shift, and says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import median_filter
from scipy.spatial.transform import Rotation

from schemas.poses import invert_T, make_T
from schemas.raw_logs import TrackerLog
from umi_ingest.fusion.clean import clean_samples

__all__ = ["WorldFrame", "ReferenceReport", "world_from_reference", "robust_rotation_mean"]


@dataclass(frozen=True, eq=False)
class WorldFrame:
    """``T_universe_world`` over time: piece ``i`` applies from ``change_ns[i - 1]`` (inclusive)."""

    change_ns: np.ndarray  # (K-1,) int64
    pieces: np.ndarray  # (K, 4, 4) T_universe_world of each piece
    main: int  # the piece that lasted longest

    @property
    def T_universe_world(self) -> np.ndarray:
        """The longest piece's transform (the only one when the universe never shifted)."""
        return self.pieces[self.main]

    @property
    def shifted(self) -> bool:
        return len(self.pieces) > 1

    def at(self, t_ns) -> np.ndarray:
        """``T_universe_world`` at each time, ``(N, 4, 4)``."""
        i = np.searchsorted(self.change_ns, np.asarray(t_ns, dtype=np.int64), side="right")
        return self.pieces[i]

    def to_world(self, t_ns, T_universe_x) -> np.ndarray:
        """``T_world_x = T_universe_world(t)^-1 @ T_universe_x`` for poses stamped ``t_ns``."""
        return invert_T(self.at(t_ns)) @ np.asarray(T_universe_x, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class ReferenceReport:
    n_samples: int
    n_trusted: int
    n_outliers: int  # trusted samples off their piece's pose (glitches), or in dropped pieces
    pieces: list[dict] = field(default_factory=list)
    shifts: list[dict] = field(default_factory=list)  # t_ns, jump_mm, jump_deg
    problem: str | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def robust_rotation_mean(R: Rotation, inlier_rad: float, start: Rotation | None = None):
    """Mean of the rotations within ``inlier_rad`` of the estimate, iterated from ``start`` (the
    chordal mean by default). Returns ``(mean, inlier mask)``."""
    mean = R.mean() if start is None else start
    inliers = np.ones(len(R), dtype=bool)
    for _ in range(4):
        inliers = (R * mean.inv()).magnitude() <= inlier_rad
        if not inliers.any():
            break
        mean = R[inliers].mean()
    return mean, inliers


def _samples(reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(reference, TrackerLog):
        t_ns, T, trusted, _ = clean_samples(reference)
        return t_ns, T, trusted
    t_ns, T, trusted = reference
    return np.asarray(t_ns, dtype=np.int64), np.asarray(T, dtype=np.float64), np.asarray(trusted)


def world_from_reference(
    reference,
    *,
    window_s: float = 0.2,
    shift_pos_m: float = 0.002,
    shift_rot_rad: float = math.radians(0.2),
    min_stay_s: float = 1.0,
    inlier_pos_m: float = 0.005,
    inlier_rot_rad: float = math.radians(1.0),
) -> tuple[WorldFrame | None, ReferenceReport]:
    """The world frame from the static reference's log (a ``TrackerLog``, or ``(t_ns, T,
    trusted)`` sorted as :func:`~umi_ingest.fusion.clean.clean_samples` returns them).

    Thresholds: a still VIVE tracker jitters by tenths of a mm and hundredths of a degree, and its
    0.2 s median by far less, so a 2 mm / 0.2 deg step of the median is a move, never noise;
    glitches are cm and tens of degrees, so 5 mm / 1 deg separates them from jitter.
    Returns ``(None, report)`` when the reference has no trusted sample.
    """
    t_ns, T, trusted = _samples(reference)
    idx = np.flatnonzero(trusted)
    if len(idx) == 0:
        report = ReferenceReport(len(t_ns), 0, 0, problem="the reference has no trusted pose")
        return None, report
    t, p = t_ns[idx], T[idx, :3, 3]
    R = Rotation.from_matrix(T[idx, :3, :3])
    anchor, _ = robust_rotation_mean(R, math.radians(5.0))
    rv = (R * anchor.inv()).as_rotvec()

    duration_s = max((t[-1] - t[0]) * 1e-9, 1e-9)
    w = int(round(window_s * len(t) / duration_s)) | 1
    w = max(3, min(w, len(t) | 1))
    mp = median_filter(p, size=(w, 1), mode="nearest")
    mr = median_filter(rv, size=(w, 1), mode="nearest")
    step = (np.linalg.norm(np.diff(mp, axis=0), axis=1) > shift_pos_m) | (
        np.linalg.norm(np.diff(mr, axis=0), axis=1) > shift_rot_rad
    )
    cuts = [0]
    for c in (np.flatnonzero(step) + 1).tolist():
        if c - cuts[-1] >= w:  # one move can step the median over a few samples
            cuts.append(c)
    bounds = list(zip(cuts, [*cuts[1:], len(t)], strict=True))
    stays = [(a, b) for a, b in bounds if (t[b - 1] - t[a]) * 1e-9 >= min_stay_s]
    if not stays:
        stays = [max(bounds, key=lambda ab: ab[1] - ab[0])]

    def pose(a: int, b: int):
        med = np.median(p[a:b], axis=0)
        ok_p = np.linalg.norm(p[a:b] - med, axis=1) <= inlier_pos_m
        start = Rotation.from_rotvec(np.median(rv[a:b], axis=0)) * anchor
        mean, ok_r = robust_rotation_mean(R[a:b], inlier_rot_rad, start)
        ok = ok_p & ok_r
        if ok.any():
            mean = R[a:b][ok].mean()
            med = p[a:b][ok].mean(axis=0)
        return make_T(mean.as_matrix(), med), ok

    def differ(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
        d = invert_T(Ta) @ Tb
        angle = Rotation.from_matrix(d[:3, :3]).magnitude()
        return float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])), float(angle)

    merged: list[list[int]] = []
    for a, b in stays:
        if merged:
            dp, dr = differ(pose(*merged[-1])[0], pose(a, b)[0])
            if dp <= shift_pos_m and dr <= shift_rot_rad:
                merged[-1][1] = b
                continue
        merged.append([a, b])

    pieces, rows, n_inliers = [], [], 0
    for a, b in merged:
        Tp, ok = pose(a, b)
        pieces.append(Tp)
        n_inliers += int(ok.sum())
        dev_p = np.linalg.norm(p[a:b][ok] - Tp[:3, 3], axis=1)
        dev_r = (R[a:b][ok] * Rotation.from_matrix(Tp[:3, :3]).inv()).magnitude()
        rows.append(
            {
                "t_start_ns": int(t[a]),
                "t_end_ns": int(t[b - 1]),
                "n_samples": b - a,
                "n_inliers": int(ok.sum()),
                "position_m": Tp[:3, 3].round(6).tolist(),
                "position_rms_mm": float(np.sqrt(np.mean(dev_p**2)) * 1e3) if ok.any() else None,
                "rotation_rms_deg": float(np.degrees(np.sqrt(np.mean(dev_r**2))))
                if ok.any()
                else None,
            }
        )
    change_ns = np.array(
        [
            (int(t[merged[i][1] - 1]) + int(t[merged[i + 1][0]])) // 2
            for i in range(len(merged) - 1)
        ],
        dtype=np.int64,
    )
    shifts = []
    for i, c in enumerate(change_ns.tolist()):
        dp, dr = differ(pieces[i], pieces[i + 1])
        shifts.append(
            {
                "t_ns": c,
                "jump_mm": round(dp * 1e3, 3),
                "jump_deg": round(math.degrees(dr), 4),
                "note": "universe shift (or the reference was moved)",
            }
        )
    main = int(np.argmax([b - a for a, b in merged]))
    report = ReferenceReport(
        n_samples=len(t_ns),
        n_trusted=len(idx),
        n_outliers=len(idx) - n_inliers,
        pieces=rows,
        shifts=shifts,
    )
    return WorldFrame(change_ns, np.stack(pieces), main), report
