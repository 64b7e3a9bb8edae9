"""schemas.poses: conventions checked against scipy, the independent reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from schemas.poses import (
    T_from_openvr_3x4,
    T_from_pos_quat_xyzw,
    invert_T,
    is_rotation,
    make_T,
    matrix_from_rot6d,
    openvr_3x4_from_T,
    pos_quat_xyzw_from_T,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    relative_poses,
    rot6d_from_matrix,
)

RNG = np.random.default_rng(0)


def random_T(n: int, rng=RNG) -> np.ndarray:
    R = Rotation.random(n, random_state=rng).as_matrix()
    return make_T(R, rng.uniform(-2, 2, size=(n, 3)))


def angle_between(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(np.swapaxes(Ra, -1, -2) @ Rb).magnitude()


def test_rot6d_is_first_two_columns():
    R = Rotation.random(random_state=1).as_matrix()
    np.testing.assert_array_equal(rot6d_from_matrix(R), np.concatenate([R[:, 0], R[:, 1]]))


def test_rot6d_round_trip_batch():
    R = Rotation.random(500, random_state=2).as_matrix().reshape(50, 10, 3, 3)
    back = matrix_from_rot6d(rot6d_from_matrix(R))
    assert back.shape == R.shape
    np.testing.assert_allclose(back, R, atol=1e-12)


quats = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_rot6d_round_trip_property(q):
    R = Rotation.from_quat(q).as_matrix()
    back = matrix_from_rot6d(rot6d_from_matrix(R))
    assert is_rotation(back)
    np.testing.assert_allclose(back, R, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(quats, st.floats(0.0, 0.05), st.integers(0, 2**32 - 1))
def test_gram_schmidt_on_noisy_rot6d_is_a_nearby_rotation(q, sigma, seed):
    R = Rotation.from_quat(q).as_matrix()
    noisy = rot6d_from_matrix(R) + np.random.default_rng(seed).normal(0, sigma, 6)
    back = matrix_from_rot6d(noisy)
    assert is_rotation(back)
    # The nearest rotation (SVD of the noisy 3x2 completed by their cross product) is the reference:
    # Gram-Schmidt privileges column 0, so it is close to it, not equal.
    a, b = noisy[:3], noisy[3:]
    U, _, Vt = np.linalg.svd(np.stack([a, b, np.cross(a, b)], axis=-1))
    nearest = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    assert angle_between(back, nearest) < 4 * sigma + 1e-9
    assert angle_between(back, R) < 6 * sigma + 1e-9


def test_openvr_3x4_flat_and_matrix_agree_and_round_trip():
    T = random_T(7)
    m34 = openvr_3x4_from_T(T)
    assert m34.shape == (7, 3, 4)
    np.testing.assert_array_equal(T_from_openvr_3x4(m34), T)
    # The flat 12 is row-major: m00 m01 m02 m03 m10 ... (m03, m13, m23 the position).
    flat = m34.reshape(7, 12)
    np.testing.assert_array_equal(flat[:, [3, 7, 11]], T[:, :3, 3])
    np.testing.assert_array_equal(T_from_openvr_3x4(flat), T)


def test_openvr_3x4_matches_scipy_rotation():
    rot = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    m = np.hstack([rot.as_matrix(), [[0.1], [1.5], [-0.3]]])
    T = T_from_openvr_3x4(m)
    np.testing.assert_allclose(T[:3, :3], rot.as_matrix())
    np.testing.assert_allclose(T @ [1, 0, 0, 1], [*(rot.apply([1, 0, 0]) + [0.1, 1.5, -0.3]), 1])


def test_pos_quat_xyzw_matches_scipy_and_round_trips():
    q_xyzw = Rotation.random(20, random_state=3).as_quat()
    p = RNG.normal(size=(20, 3))
    T = T_from_pos_quat_xyzw(p, q_xyzw)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(q_xyzw).as_matrix(), atol=1e-12)
    p2, q2 = pos_quat_xyzw_from_T(T)
    np.testing.assert_allclose(p2, p)
    # q and -q are the same rotation.
    np.testing.assert_allclose(np.abs(np.sum(q2 * q_xyzw, axis=1)), 1.0, atol=1e-12)


def test_quaternion_order_helpers_match_scipy_scalar_first():
    rot = Rotation.random(5, random_state=4)
    xyzw, wxyz = rot.as_quat(), rot.as_quat(scalar_first=True)
    np.testing.assert_array_equal(quat_xyzw_to_wxyz(xyzw), wxyz)
    np.testing.assert_array_equal(quat_wxyz_to_xyzw(wxyz), xyzw)
    # The identity is w = 1: first in wxyz, last in xyzw.
    np.testing.assert_array_equal(quat_xyzw_to_wxyz([0, 0, 0, 1]), [1, 0, 0, 0])


def test_invert_T():
    T = random_T(30).reshape(5, 6, 4, 4)
    np.testing.assert_allclose(T @ invert_T(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(invert_T(T), np.linalg.inv(T), atol=1e-12)


def test_relative_poses():
    T = random_T(10)
    rel = relative_poses(T[0], T[1:])
    assert rel.shape == (9, 4, 4)
    np.testing.assert_allclose(rel, np.linalg.inv(T[0]) @ T[1:], atol=1e-12)
    np.testing.assert_allclose(T[0] @ rel, T[1:], atol=1e-12)
    # Batched: (M, 4, 4) now with (M, K, 4, 4) futures.
    batched = relative_poses(T[:3], np.stack([T[1:4], T[2:5], T[3:6]]))
    np.testing.assert_allclose(batched[1], relative_poses(T[1], T[2:5]), atol=1e-12)
    np.testing.assert_allclose(relative_poses(T[2], T[2][None]), np.eye(4)[None], atol=1e-12)


@pytest.mark.parametrize(
    ("R", "ok"),
    [(np.eye(3), True), (np.diag([1.0, 1.0, -1.0]), False), (np.eye(3) * 1.01, False)],
)
def test_is_rotation(R, ok):
    assert bool(is_rotation(R)) is ok
