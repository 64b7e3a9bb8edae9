"""Pivot calibration: the tool tip in the tracker frame, from poses rotated about a fixed tip.

With the fingertips in a divot, every still pose ``T_base_tracker = [R_i | t_i]`` maps the same
tip point ``p_tracker`` to the same point ``p_base``: ``R_i p_tracker + t_i = p_base``. Stacked,
``[R_i  -I] [p_tracker; p_base] = -t_i`` is linear: least squares. Metres; poses ``(N, 4, 4)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["solve_pivot", "pivot_residuals", "pivot_inliers"]


def solve_pivot(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_tracker, p_base) by linear least squares over ``T`` (at least 3 orientations)."""
    n = len(T)
    M = np.zeros((3 * n, 6))
    M[:, :3] = T[:, :3, :3].reshape(3 * n, 3)
    M[:, 3:] = np.tile(-np.eye(3), (n, 1))
    x, *_ = np.linalg.lstsq(M, -T[:, :3, 3].reshape(3 * n), rcond=None)
    return x[:3], x[3:]


def pivot_residuals(T: np.ndarray, p_tracker: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    """(N,) metres: how far each pose puts the tip from the pivot point."""
    return np.linalg.norm(T[:, :3, :3] @ p_tracker + T[:, :3, 3] - p_base, axis=1)


def pivot_inliers(
    T: np.ndarray,
    gate_m: float,
    rng: np.random.Generator,
    *,
    max_tip_m: float = 0.5,
    min_angle_rad: float = np.deg2rad(5.0),
    iterations: int = 400,
) -> np.ndarray:
    """bool (N,): the largest set of poses that pivot about one tip point within ``gate_m``.

    Which still windows were pivots is not recorded, so RANSAC finds them: any three poses at
    least ``min_angle_rad`` apart define a tip, the other poses vote. A tip farther than
    ``max_tip_m`` from the tracker cannot be on a handheld gripper and does not count.
    """
    n = len(T)
    best = np.zeros(n, dtype=bool)
    if n < 3:
        return best
    R = T[:, :3, :3]
    for _ in range(iterations):
        pick = rng.choice(n, 3, replace=False)
        rel = np.einsum("kji,ljm->klim", R[pick], R[pick])  # R_k^T R_l
        angles = np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
        if angles[np.triu_indices(3, 1)].min() < min_angle_rad:
            continue
        p_tracker, p_base = solve_pivot(T[pick])
        if np.linalg.norm(p_tracker) > max_tip_m:
            continue
        inliers = pivot_residuals(T, p_tracker, p_base) <= gate_m
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() >= 3:  # refit on the consensus, and let it recruit or drop borderline poses
        p_tracker, p_base = solve_pivot(T[best])
        if np.linalg.norm(p_tracker) <= max_tip_m:
            best = pivot_residuals(T, p_tracker, p_base) <= gate_m
    return best
