"""The simulated rig: where cameras and trackers sit on each gripper, and where the world is.

Frames:
- ``tcp``: between the fingertips; axes as the camera's (OpenCV: x right, y down, z forward).
- ``camera``: the wrist camera's optical frame (OpenCV), behind and above the TCP.
- ``tracker``: the VIVE tracker's own frame, mounted on top of the gripper, rotated (as real mounts
  are) so that no axis of it lines up with the TCP's.
- ``world``: the static reference tracker's frame, z up, lying on a corner of the table.
- ``table``: the scene's frame (table top is z = 0, table centred at the origin).
- ``universe``: OpenVR's tracking universe, +y up; every tracker pose is logged in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.poses import invert_T, make_T


def _T(rotvec_rad, t_m) -> np.ndarray:
    return make_T(Rotation.from_rotvec(rotvec_rad).as_matrix(), t_m)


@dataclass(frozen=True)
class Rig:
    T_tcp_camera: dict[str, np.ndarray]
    T_tcp_tracker: dict[str, np.ndarray]
    T_universe_world: np.ndarray
    T_world_table: np.ndarray
    tracker_serials: dict[str, str]  # role -> serial
    camera_serials: dict[str, str]  # side -> serial

    def T_tracker_tcp(self, side: str) -> np.ndarray:
        return invert_T(self.T_tcp_tracker[side])

    def T_tracker_camera(self, side: str) -> np.ndarray:
        return self.T_tracker_tcp(side) @ self.T_tcp_camera[side]


def make_rig(rng: np.random.Generator) -> Rig:
    """A rig with slightly different mounts per side, as hand-built grippers have."""
    T_tcp_camera, T_tcp_tracker = {}, {}
    for side in ("right", "left"):
        # Camera 13 cm behind the fingertips and 4 cm above, pitched down a little.
        T_tcp_camera[side] = _T(
            [np.deg2rad(-6) + rng.normal(0, 0.01), rng.normal(0, 0.01), rng.normal(0, 0.01)],
            np.array([0.0, -0.045, -0.13]) + rng.normal(0, 0.002, 3),
        )
        T_tcp_tracker[side] = _T(
            np.array([np.pi / 2, 0.0, 0.0]) + rng.normal(0, 0.05, 3),
            np.array([0.0, -0.09, -0.11]) + rng.normal(0, 0.003, 3),
        )
    # OpenVR universe: y up. The world's z maps onto the universe's y, with a random yaw and the
    # lighthouse-calibrated origin on the floor, so the table sits about 0.75 m above it.
    z_up_to_y_up = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    yaw = Rotation.from_rotvec([0, rng.uniform(-np.pi, np.pi), 0]).as_matrix()
    T_universe_world = make_T(
        yaw @ z_up_to_y_up, [rng.uniform(-1.5, 1.5), 0.75, rng.uniform(-1.5, 1.5)]
    )
    # The reference tracker lies on the table's far-left corner; the world is its frame.
    T_table_world = make_T(np.eye(3), [-0.55, 0.35, 0.0])

    def serial() -> str:
        return "LHR-" + "".join(rng.choice(list("0123456789ABCDEF"), 8))

    roles = ("right_gripper", "left_gripper", "static_reference")
    return Rig(
        T_tcp_camera=T_tcp_camera,
        T_tcp_tracker=T_tcp_tracker,
        T_universe_world=T_universe_world,
        T_world_table=invert_T(T_table_world),
        tracker_serials={role: serial() for role in roles},
        camera_serials={s: f"DA{rng.integers(1000000, 9999999)}" for s in ("right", "left")},
    )
