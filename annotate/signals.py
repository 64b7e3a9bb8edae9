"""Per-frame motion signals of an episode, the input of both labelling stages.

Conventions: frames are episode frame indices; positions in metres in the episode's world frame;
speeds in m/s; widths in metres. ``up`` is the world's vertical: ``+z`` when the world is the static
reference tracker (it lies flat on the table, z up, as rigs mount it), ``+y`` for OpenVR's universe
(``schemas/mcap_episode_v1.md``); :class:`Params` can override it.

*Activity* is the speed of a point 10 cm ahead of the TCP (``|v| + r |w|``, ``r`` = 0.1 m): one
number in m/s that rises for translations and for rotations in place (pouring, tilting), so the same
thresholds serve both. ``twist`` is the same motion as a 6-vector ``(v, r w)`` (world frame), whose
direction says *where* the hand goes: a turn of that direction is where one sub-movement hands over
to the next even when the speed never dips (co-articulated human movements).

The thresholds are physical, not fitted to any simulator: a hand-held tool moved on purpose peaks
at 0.15-1.5 m/s (reaching and transport, Flash & Hogan 1985; the real handheld VIVE tracks in
``shared/fixtures`` move at 0.6-1.4 m/s at their 90th percentile), while a hand held "still" drifts
at a few cm/s (the still devices of those recordings stay under 3 cm/s at their 99th percentile,
and postural sway of an unsupported arm is of the same order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from schemas.episode_read import Episode

__all__ = ["Params", "ArmSignals", "Signals", "compute_signals"]


@dataclass(frozen=True)
class Params:
    """Every threshold of the rule-based labeller, in physical units."""

    smooth_s: float = 0.05  # Gaussian sigma on positions, widths and rotations
    lever_m: float = 0.1  # activity = |v| + lever * |omega|
    moving_mps: float = 0.03  # activity above this: the arm moves
    purposeful_mps: float = 0.1  # a sub-movement peaking below this is drift or fidget, no step
    onset_frac: float = 0.05  # a movement starts / ends where it crosses this share of its peak
    onset_steep_frac: float = 0.2  # ... or, below purposeful speed, where its flank flattens
    turn_rad: float = 1.0  # the twist's direction turning this much (~57 deg) starts a sub-move
    turn_window_s: float = 0.15  # ... compared over this long before and after
    dip_ratio: float = 0.4  # a speed minimum below this fraction of both neighbouring peaks splits
    min_stroke_s: float = 0.1  # shorter active runs are noise
    grip_rate_mps: float = 0.01  # |d width / dt| above this: the gripper moves
    grip_change_m: float = 0.005  # a gripper action changes the width by at least this
    act_path_m: float = 0.01  # an arm acts in a segment when it travels this far ...
    act_rot_rad: float = 0.17  # ... or turns this much
    vertical_cos: float = 0.85  # lift/place: the motion is within ~30 deg of the vertical
    pour_rot_rad: float = 0.8  # a held object turned this much in one stroke is being poured
    osc_max_stroke_s: float = 0.8  # oscillation strokes are short ...
    osc_min_strokes: int = 3  # ... reverse direction (cos below osc_reverse_cos) and repeat
    osc_reverse_cos: float = -0.5
    press_max_m: float = 0.08  # a press: a short vertical stroke down and back up
    press_max_pause_s: float = 0.6
    press_width_m: float = 0.015  # fingers this close together hold nothing: they may press
    place_settle_s: float = 0.3  # holding still this long before opening is setting down
    tail_max_s: float = 0.2  # a step keeps at most this much of the pause after it (settling) ...
    # ... the rest of the pause prepares the arm's next step
    correction_m: float = 0.03  # a sub-move this small right after a larger one corrects it
    hesitation_s: float = 0.8  # a stop mid-move up to this long is a hesitation, not a new step
    regrasp_s: float = 1.0  # opening and closing again this soon, on the spot: a re-grasp
    withdraw_m: float = 0.05  # an idle hand moving this far goes back to rest (a fidget is less)
    open_width_m: float = 0.07  # a gripper at least this wide (or its widest seen) is open
    idle_s: float = 2.0  # both hands still this long: a pause between task clips
    gap_s: float = 0.5  # invalid poses this long: a tracking gap, which ends a clip
    up: tuple[float, float, float] | None = None  # world vertical; None: from the world frame


@dataclass
class ArmSignals:
    pos_m: np.ndarray  # (n, 3) smoothed, interpolated over invalid frames
    rotvec: np.ndarray  # (n, 3) orientation relative to frame 0, rotation vectors (unwrapped)
    R: np.ndarray  # (n, 3, 3) smoothed orientation
    activity_mps: np.ndarray  # (n,)
    twist: np.ndarray  # (n, 6) (v m/s, lever * omega m/s), world frame
    width_m: np.ndarray  # (n,) smoothed, interpolated
    width_rate_mps: np.ndarray  # (n,)
    valid: np.ndarray  # (n,) pose valid


@dataclass
class Signals:
    fps: float
    n: int
    up: np.ndarray  # (3,) unit vector
    arms: dict[str, ArmSignals]

    def frames(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.fps)))


def _interp(values: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Fill not-``ok`` rows by linear interpolation (held at the ends); all-bad gives zeros."""
    values = np.array(values, dtype=np.float64)
    if ok.all():
        return values
    if not ok.any():
        return np.zeros_like(values)
    idx = np.arange(len(values))
    flat = values.reshape(len(values), -1)
    for j in range(flat.shape[1]):
        flat[~ok, j] = np.interp(idx[~ok], idx[ok], flat[ok, j])
    return flat.reshape(values.shape)


def _up_vector(episode: Episode, params: Params) -> np.ndarray:
    if params.up is not None:
        up = np.asarray(params.up, dtype=np.float64)
        return up / np.linalg.norm(up)
    world = episode.metadata.get("umi.calibration", {}).get("world_frame", "")
    return np.array([0.0, 1.0, 0.0]) if world == "openvr_universe" else np.array([0.0, 0.0, 1.0])


def compute_signals(episode: Episode, params: Params = Params()) -> Signals:
    n = episode.n_frames
    dt = np.diff(episode.t_ns) / 1e9
    fps = float(1.0 / np.median(dt)) if dt.size else 30.0
    sigma = max(params.smooth_s * fps, 0.5)
    arms = {}
    for side, arm in episode.arms.items():
        ok = arm.pose_valid & np.isfinite(arm.T_world_tcp).all(axis=(1, 2))
        pos = gaussian_filter1d(_interp(arm.T_world_tcp[:, :3, 3], ok), sigma, axis=0)
        Rm = _interp(arm.T_world_tcp[:, :3, :3], ok)
        if ok.any():
            first = int(np.flatnonzero(ok)[0])
            rel = Rotation.from_matrix(Rm[first]).inv() * Rotation.from_matrix(_orthonormal(Rm))
            rv = np.unwrap(rel.as_rotvec(), axis=0)
        else:
            rv = np.zeros((n, 3))
        rv = gaussian_filter1d(rv, sigma, axis=0)
        R0 = Rotation.from_matrix(_orthonormal(Rm[int(np.flatnonzero(ok)[0]) if ok.any() else 0]))
        R = (R0 * Rotation.from_rotvec(rv)).as_matrix()
        if n >= 2:
            v = np.gradient(pos, axis=0) * fps
            w_vec = _angular_velocity(R) * fps
        else:
            v, w_vec = np.zeros((n, 3)), np.zeros((n, 3))
        activity = np.linalg.norm(v, axis=1) + params.lever_m * np.linalg.norm(w_vec, axis=1)
        twist = np.concatenate([v, params.lever_m * w_vec], axis=1)
        wok = arm.width_valid & np.isfinite(arm.width_m)
        width = gaussian_filter1d(_interp(np.nan_to_num(arm.width_m), wok), sigma)
        wrate = np.gradient(width) * fps if n >= 2 else np.zeros(n)
        arms[side] = ArmSignals(pos, rv, R, activity, twist, width, wrate, ok)
    return Signals(fps=fps, n=n, up=_up_vector(episode, params), arms=arms)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """Nearest rotations to interpolated matrices (interpolation leaves them slightly off)."""
    u, _, vt = np.linalg.svd(R)
    out = u @ vt
    flip = np.linalg.det(out) < 0
    if np.any(flip):
        u[flip, :, -1] *= -1
        out = u @ vt
    return out


def _angular_velocity(R: np.ndarray) -> np.ndarray:
    """Per-frame rotation between neighbours as a world-frame rotation vector (rad per frame),
    central where possible."""
    rots = Rotation.from_matrix(R)
    step = (rots[1:] * rots[:-1].inv()).as_rotvec()  # world frame: R_{k+1} = exp(step) R_k
    out = np.empty((len(R), 3))
    out[0], out[-1] = step[0], step[-1]
    out[1:-1] = 0.5 * (step[:-1] + step[1:])
    return out
