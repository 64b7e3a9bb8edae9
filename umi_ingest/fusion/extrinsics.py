"""Tracker poses to TCP and camera poses: ``T_world_x = T_world_universe @ T_universe_tracker @
T_tracker_x``, with the covariances carried along.

Covariances follow :mod:`umi_ingest.fusion.fuse`: position in m^2, rotation in rad^2 in the parent
frame's tangent space (``R = Exp(delta) R_hat``). A point rigidly attached at ``o`` (tracker frame)
sits at ``p + R o``, so an orientation error ``delta`` moves it by ``delta x (R o)``: its position
covariance is ``cov_p + [R o]x cov_R [R o]x^T``, the lever arm's share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.poses import invert_T

__all__ = ["apply_extrinsics", "point_covariance", "GripperPoses", "gripper_poses"]


def apply_extrinsics(T_world_universe, T_universe_tracker, T_tracker_x) -> np.ndarray:
    """``T_world_universe @ T_universe_tracker @ T_tracker_x``, broadcasting over leading axes."""
    return (
        np.asarray(T_world_universe, dtype=np.float64)
        @ np.asarray(T_universe_tracker, dtype=np.float64)
        @ np.asarray(T_tracker_x, dtype=np.float64)
    )


def _skew(v: np.ndarray) -> np.ndarray:
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    return S - np.swapaxes(S, -1, -2)


def point_covariance(pos_cov, rot_cov, R_parent_tracker, offset_tracker) -> np.ndarray:
    """Position covariance ``(N, 3, 3)`` of the point ``offset_tracker`` (tracker frame)."""
    lever = np.einsum("...ij,j->...i", np.asarray(R_parent_tracker), np.asarray(offset_tracker))
    S = _skew(lever)
    return np.asarray(pos_cov) + S @ np.asarray(rot_cov) @ np.swapaxes(S, -1, -2)


@dataclass(frozen=True, eq=False)
class GripperPoses:
    """TCP and camera poses of one gripper at the fused track's query times (NaN where invalid)."""

    t_ns: np.ndarray  # (M,)
    T_world_tcp: np.ndarray  # (M, 4, 4)
    T_world_camera: np.ndarray  # (M, 4, 4)
    valid: np.ndarray  # (M,)
    gap_ms: np.ndarray  # (M,)
    tcp_pos_cov: np.ndarray  # (M, 3, 3) m^2, world frame
    rot_cov: np.ndarray  # (M, 3, 3) rad^2, world frame (the same for every frame on the gripper)


def gripper_poses(track, T_tracker_tcp, T_tracker_camera, world=None) -> GripperPoses:
    """Apply a gripper's extrinsics to a :class:`~umi_ingest.fusion.fuse.FusedTrack`.

    ``world`` (a :class:`~umi_ingest.fusion.reference.WorldFrame`) maps the track from the universe
    to the world, piecewise in time; leave it out when the track already is in the world frame
    (fused from ``world.to_world`` samples) or when there is no reference.
    """
    t = track.query_t_ns
    T_wu = np.broadcast_to(np.eye(4), (len(t), 4, 4))
    if world is not None:
        T_wu = invert_T(world.at(t))
    T_world_tracker = T_wu @ track.T
    R_wu = T_wu[:, :3, :3]
    pos_cov = R_wu @ track.pos_cov @ np.swapaxes(R_wu, -1, -2)
    rot_cov = R_wu @ track.rot_cov @ np.swapaxes(R_wu, -1, -2)
    T_tcp = np.asarray(T_tracker_tcp, dtype=np.float64)
    return GripperPoses(
        t_ns=t,
        T_world_tcp=T_world_tracker @ T_tcp,
        T_world_camera=T_world_tracker @ np.asarray(T_tracker_camera, dtype=np.float64),
        valid=track.valid,
        gap_ms=track.gap_ms,
        tcp_pos_cov=point_covariance(pos_cov, rot_cov, T_world_tracker[:, :3, :3], T_tcp[:3, 3]),
        rot_cov=rot_cov,
    )
