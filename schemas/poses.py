"""Pose conventions shared by every stage.

Stated once, here:

- A pose is a 4x4 homogeneous matrix ``T_parent_child``: the child's pose in the parent frame, so
  ``p_parent = T_parent_child @ p_child``. Batches are ``(..., 4, 4)``.
- Lengths in metres, angles in radians.
- Quaternions: scipy.spatial.transform uses scalar-last ``(x, y, z, w)``; every function here that
  takes or returns a quaternion says its order in its name (``_xyzw`` / ``_wxyz``).
- OpenVR's ``mDeviceToAbsoluteTracking`` is a row-major 3x4 ``[R | t]`` (``schemas/external_v1.md``
  section 1).
- rot6d is RDT2's: the first two *columns* of the rotation matrix, ``[R[:, 0], R[:, 1]]``; decode by
  Gram-Schmidt with the third column their cross product (``schemas/external_v1.md`` section 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

__all__ = [
    "make_T",
    "invert_T",
    "T_from_openvr_3x4",
    "openvr_3x4_from_T",
    "T_from_pos_quat_xyzw",
    "pos_quat_xyzw_from_T",
    "quat_xyzw_to_wxyz",
    "quat_wxyz_to_xyzw",
    "rot6d_from_matrix",
    "matrix_from_rot6d",
    "relative_poses",
    "is_rotation",
]


def make_T(R: ArrayLike, t: ArrayLike) -> np.ndarray:
    """Build ``(..., 4, 4)`` poses from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``(..., 4, 4)``: ``T_b_a`` from ``T_a_b``."""
    T = np.asarray(T, dtype=np.float64)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(R_inv, -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3]))


def T_from_openvr_3x4(m: np.ndarray) -> np.ndarray:
    """OpenVR row-major 3x4 ``[R | t]`` (``(..., 3, 4)`` or flat ``(..., 12)``) to ``(..., 4, 4)``."""
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-1] == 12:
        m = m.reshape(*m.shape[:-1], 3, 4)
    return make_T(m[..., :3, :3], m[..., :3, 3])


def openvr_3x4_from_T(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` to OpenVR's row-major ``(..., 3, 4)``."""
    return np.asarray(T, dtype=np.float64)[..., :3, :4].copy()


def T_from_pos_quat_xyzw(p: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Position ``(..., 3)`` and scalar-last quaternion ``(..., 4)`` to ``(..., 4, 4)``."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    R = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*q.shape[:-1], 3, 3)
    return make_T(R, p)


def pos_quat_xyzw_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(..., 4, 4)`` to position ``(..., 3)`` and scalar-last quaternion ``(..., 4)``."""
    T = np.asarray(T, dtype=np.float64)
    q = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat()
    return T[..., :3, 3].copy(), q.reshape(*T.shape[:-2], 4)


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Scalar-last (scipy) to scalar-first (libsurvive, Eigen's constructor, many loggers)."""
    return np.roll(np.asarray(q, dtype=np.float64), 1, axis=-1)


def quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Scalar-first to scalar-last (scipy)."""
    return np.roll(np.asarray(q, dtype=np.float64), -1, axis=-1)


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """RDT2's rot6d: ``(..., 3, 3)`` -> ``(..., 6)`` = first column then second column."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rot6d_from_matrix` by Gram-Schmidt; works on noisy (decoded) inputs."""
    r6 = np.asarray(r6, dtype=np.float64)
    a, b = r6[..., :3], r6[..., 3:6]
    c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def relative_poses(T_world_now: np.ndarray, T_world_future: np.ndarray) -> np.ndarray:
    """RDT2's relative action poses: ``inv(T_world_tcp(t)) @ T_world_tcp(t + k)``.

    ``T_world_now`` is ``(..., 4, 4)``; ``T_world_future`` is ``(..., K, 4, 4)`` (or any shape that
    broadcasts against it after adding a step axis).
    """
    rel: np.ndarray = invert_T(T_world_now)[..., None, :, :] @ np.asarray(
        T_world_future, dtype=np.float64
    )
    return rel


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """True where ``R`` is orthonormal with determinant +1 (within ``tol``)."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(axis=(-1, -2)) <= tol
    ok: np.ndarray = ortho & (np.abs(np.linalg.det(R) - 1.0) <= tol)
    return ok
