"""Left and right grippers swapped: each camera's image motion is explained by the other arm's
tracker, not by its own.

A wrist camera moves with its own gripper. Each arm's poses predict, per frame, how the camera
moved from frame k-1 to k: its rotation ``w`` (rad, rotation vector) and translation ``c`` (m),
both in the camera's optical frame at k-1 (``T_world_camera = T_world_tcp T_tcp_camera``, the
episode's extrinsics). A static point at normalised image position ``x`` then moves by
(Longuet-Higgins and Prazdny)

    u = B(x) w + rho A(x) c,   A = [[-1, 0, x], [0, -1, y]],
    B = [[x y, -(1 + x^2), y], [1 + y^2, -x y, -x]],

with ``rho`` = 1 / depth unknown per point (fitted in [0, 1/5 cm]). For each camera and each arm we
sum, over the frames where the image moved (median flow >= 0.5 px on the 160 px copy), the squared
residual of the tracked corners (:mod:`curate.image_pass`) under that arm's motion, each point's
capped at (2 px)^2 so that the fingers (which move with the camera) and tracking failures weigh no
more than a point the motion fails to explain; ``explained = 1 - residual / (residual under no
motion)``. A camera on its own tracker scores about 0.9, under the other arm's about 0 (one hand
idle) to 0.5 (both hands moving alike).

Per camera with at least ``MIN_MOVING_FRAMES`` moving frames: ``consistent`` when its own arm
explains at least ``MIN_EXPLAINED`` and the other arm leaves at least ``RATIO`` times as much
motion unexplained; ``swapped`` when the other arm does so; else no vote. (A ratio, not a
difference of shares: two hands moving alike both explain most of the flow, 0.97 against 0.90,
yet the wrong one leaves three times the residual.) The episode's verdict (feature ``swap``):
``swapped`` when some camera votes so and none votes consistent, ``consistent`` in the mirror
case, ``undecided`` otherwise (no camera moved enough, or the cameras disagree). Only ``swapped``
raises a flag. A camera that
moved but that no arm explains (best under ``MISMATCH_EXPLAINED``) gets ``camera_tracker_mismatch``
(warning): wrong extrinsics or a loose mount.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from curate.episode_view import EpisodeView
from curate.flags import ERROR, WARNING, Flag, episode_detector, feature

MIN_FLOW_PX = 0.5
CAP_PX = 2.0
MAX_INV_DEPTH = 20.0  # 1/m: nothing the camera sees is nearer than 5 cm (the fingers excepted)
MIN_MOVING_FRAMES = 15
MIN_EXPLAINED = 0.6
RATIO = 2.0
MISMATCH_EXPLAINED = 0.3


def camera_motion(view: EpisodeView, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Per frame k: arm ``side``'s camera rotation vector and translation (m) from k-1 to k, in
    the camera's optical frame at k-1; NaN where a pose is invalid."""
    arm = view.episode.arms[side]
    T_tcp_cam = view.T_tcp_camera(side)
    T = arm.T_world_tcp @ (np.eye(4) if T_tcp_cam is None else T_tcp_cam)
    w = np.full((view.n, 3), np.nan)
    c = np.full((view.n, 3), np.nan)
    ok = np.flatnonzero(arm.pose_valid[1:] & arm.pose_valid[:-1])
    if ok.size:
        rel = np.linalg.inv(T[ok]) @ T[ok + 1]
        w[ok + 1] = Rotation.from_matrix(rel[:, :3, :3]).as_rotvec()
        c[ok + 1] = rel[:, :3, 3]
    return w, c


def flow_residual(x: np.ndarray, u: np.ndarray, w: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Per point: squared residual of flow ``u`` at ``x`` (normalised, (m, 2)) under camera motion
    (``w``, ``c``), the inverse depth of each point fitted."""
    X, Y = x[:, 0], x[:, 1]
    one, zero = np.ones_like(X), np.zeros_like(X)
    B = np.stack([np.stack([X * Y, -(1 + X**2), Y], 1), np.stack([1 + Y**2, -X * Y, -X], 1)], 1)
    A = np.stack([np.stack([-one, zero, X], 1), np.stack([zero, -one, Y], 1)], 1)
    r = u - B @ w
    at = A @ c
    rho = np.clip(np.sum(at * r, 1) / np.maximum(np.sum(at * at, 1), 1e-18), 0, MAX_INV_DEPTH)
    return np.sum((r - rho[:, None] * at) ** 2, axis=1)


def explained(view: EpisodeView, cam: str, motion: tuple[np.ndarray, np.ndarray]) -> dict:
    """How much of camera ``cam``'s image motion arm ``motion`` explains: residual and baseline
    sums (normalised units^2) and the number of moving frames used."""
    im = view.images(cam)
    w, c = motion
    cap = (CAP_PX / im.focal_px) ** 2 if np.isfinite(im.focal_px) else np.inf
    res = base = 0.0
    frames = 0
    for k in np.flatnonzero(np.nan_to_num(im.flow_px) >= MIN_FLOW_PX):
        if not (np.isfinite(w[k]).all() and np.isfinite(c[k]).all()):
            continue
        ok = np.isfinite(im.flow_x[k]).all(axis=1)
        x, u = im.flow_x[k][ok], im.flow_u[k][ok]
        res += float(np.minimum(flow_residual(x, u, w[k], c[k]), cap).sum())
        base += float(np.minimum(np.sum(u**2, axis=1), cap).sum())
        frames += 1
    return {"residual": res, "baseline": base, "frames": frames}


def _score(e: dict) -> float:
    return 1.0 - e["residual"] / e["baseline"] if e["baseline"] > 0 else float("nan")


@feature("swap", images=True)
def swap_evidence(view: EpisodeView) -> dict:
    """Per camera: each arm's ``explained`` share, the moving frames, and the episode's verdict."""
    cams = [s for s in view.episode.cameras if s in view.episode.arms]
    motions = {a: camera_motion(view, a) for a in view.episode.arms}
    out: dict = {"cameras": {}}
    votes = []
    for cam in cams:
        ev = {a: explained(view, cam, m) for a, m in motions.items()}
        frames = max(e["frames"] for e in ev.values())
        scores = {a: _score(e) for a, e in ev.items()}
        out["cameras"][cam] = {"explained": scores, "moving_frames": frames}
        others = [a for a in scores if a != cam]
        if frames < MIN_MOVING_FRAMES or not others:
            continue
        own, other = scores[cam], max(scores[a] for a in others)
        r_own, r_other = 1 - own, 1 - other  # unexplained shares
        if own >= MIN_EXPLAINED and r_other >= RATIO * r_own:
            votes.append("consistent")
        elif other >= MIN_EXPLAINED and r_own >= RATIO * r_other:
            votes.append("swapped")
    if "swapped" in votes and "consistent" not in votes:
        out["verdict"] = "swapped"
    elif "consistent" in votes and "swapped" not in votes:
        out["verdict"] = "consistent"
    else:
        out["verdict"] = "undecided"
    return out


@episode_detector("swapped_grippers", images=True)
def swapped_grippers(view: EpisodeView) -> list[Flag]:
    ev = swap_evidence(view)
    flags = []
    detail = ", ".join(
        f"{c} camera explained {d['explained'].get(c, float('nan')):.2f} by its own arm, "
        + ", ".join(f"{v:.2f} by {a}" for a, v in d["explained"].items() if a != c)
        for c, d in ev["cameras"].items()
        if d["moving_frames"] >= MIN_MOVING_FRAMES
    )
    if ev["verdict"] == "swapped":
        margin = min(
            max(v for a, v in d["explained"].items() if a != c) - d["explained"][c]
            for c, d in ev["cameras"].items()
            if d["moving_frames"] >= MIN_MOVING_FRAMES
        )
        flags.append(
            Flag(
                "swapped_grippers",
                f"left and right swapped: cameras move with the other arm's tracker ({detail})",
                0,
                view.n,
                ERROR,
                float(margin),
            )
        )
    for c, d in ev["cameras"].items():
        best = max(d["explained"].values(), default=float("nan"))
        if (
            d["moving_frames"] >= MIN_MOVING_FRAMES
            and np.isfinite(best)
            and best < MISMATCH_EXPLAINED
        ):
            flags.append(
                Flag(
                    "camera_tracker_mismatch",
                    f"{c} camera's motion follows no tracker (best explained share {best:.2f})",
                    0,
                    view.n,
                    WARNING,
                    best,
                )
            )
    return flags
