"""schemas.actions: RDT2 action chunks, decoding, single-arm filler, normalisation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas import actions as A
from schemas.poses import invert_T, is_rotation, make_T


def trajectory(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth TCP path (N, 4, 4) and a gripper width (N,) in range."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    rotvec = np.stack([0.3 * np.sin(t), 0.2 * np.cos(0.7 * t), 0.5 * t], axis=1) + rng.normal(
        0, 0.01, 3
    )
    pos = np.stack([0.2 * np.sin(t), 0.1 * t, 0.05 * np.cos(2 * t)], axis=1) + rng.normal(0, 1, 3)
    width = 0.044 + 0.04 * np.sin(1.3 * t + seed)
    return make_T(Rotation.from_rotvec(rotvec).as_matrix(), pos), width


def test_constants_and_layout():
    assert (A.CHUNK_STEPS, A.ACTION_DIM, A.GRIPPER_MAX_M) == (24, 20, 0.088)
    assert A.RIGHT == slice(0, 10) and A.LEFT == slice(10, 20)
    dims = np.arange(20)
    assert tuple(dims[A.RIGHT][A.POS]) + tuple(dims[A.LEFT][A.POS]) == A.POS_DIMS
    assert tuple(dims[A.RIGHT][A.ROT6D]) + tuple(dims[A.LEFT][A.ROT6D]) == A.ROT_DIMS
    assert (dims[A.RIGHT][A.GRIPPER], dims[A.LEFT][A.GRIPPER]) == A.GRIPPER_DIMS
    assert sorted(A.POS_DIMS + A.ROT_DIMS + A.GRIPPER_DIMS) == list(range(20))


def test_chunk_is_relative_to_current_pose_not_stepwise():
    Tr, wr = trajectory(60, seed=1)
    Tl, wl = trajectory(60, seed=2)
    t = 10
    chunk = A.action_chunk(Tr, wr, Tl, wl, t)
    assert chunk.shape == (24, 20) and chunk.dtype == np.float32
    for k in range(1, 25):
        for T, w, sl in ((Tr, wr, A.RIGHT), (Tl, wl, A.LEFT)):
            rel = invert_T(T[t]) @ T[t + k]
            arm = chunk[k - 1, sl]
            np.testing.assert_allclose(arm[A.POS], rel[:3, 3], atol=1e-6)
            np.testing.assert_allclose(arm[3:6], rel[:3, 0], atol=1e-6)  # column 0 first
            np.testing.assert_allclose(arm[6:9], rel[:3, 1], atol=1e-6)
            assert arm[A.GRIPPER] == np.float32(w[t + k])


def test_position_is_expressed_in_the_current_tcp_frame():
    # The TCP faces world +y (yaw 90 deg) and moves 1 cm along world +y: that is its own +x.
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    pos = np.zeros((30, 3))
    pos[:, 1] = 0.01 * np.arange(30)
    T = make_T(np.broadcast_to(R, (30, 3, 3)), pos)
    chunk = A.action_chunk(T, np.full(30, 0.05), None, None, 0)
    np.testing.assert_allclose(chunk[0, A.POS], [0.01, 0, 0], atol=1e-7)
    np.testing.assert_allclose(chunk[23, A.POS], [0.24, 0, 0], atol=1e-6)
    np.testing.assert_allclose(chunk[:, A.ROT6D], np.tile(A.IDENTITY_ROT6D, (24, 1)), atol=1e-7)


def test_vectorised_chunks_match_single():
    Tr, wr = trajectory(100, seed=3)
    Tl, wl = trajectory(100, seed=4)
    ts = A.valid_chunk_starts(100)
    assert ts[0] == 0 and ts[-1] == 100 - 25
    many = A.action_chunks(Tr, wr, Tl, wl, ts)
    assert many.shape == (76, 24, 20) and many.dtype == np.float32
    for t in (0, 37, 75):
        np.testing.assert_array_equal(many[t], A.action_chunk(Tr, wr, Tl, wl, t))


def test_decode_round_trip():
    Tr, wr = trajectory(50, seed=5)
    Tl, wl = trajectory(50, seed=6)
    chunk = A.action_chunk(Tr, wr, Tl, wl, 7)
    T_rel_r, w_r, T_rel_l, w_l = A.decode_action_chunk(chunk)
    assert T_rel_r.shape == (24, 4, 4) and w_r.shape == (24,)
    assert is_rotation(T_rel_r[:, :3, :3]).all() and is_rotation(T_rel_l[:, :3, :3]).all()
    np.testing.assert_allclose(Tr[7] @ T_rel_r, Tr[8:32], atol=1e-5)
    np.testing.assert_allclose(Tl[7] @ T_rel_l, Tl[8:32], atol=1e-5)
    np.testing.assert_allclose(w_r, wr[8:32], atol=1e-7)
    np.testing.assert_allclose(w_l, wl[8:32], atol=1e-7)
    # Batched decode, and decoding noisy model output still gives rotations.
    noisy = chunk[None] + np.random.default_rng(0).normal(0, 0.02, (3, 24, 20))
    T_noisy = A.decode_action_chunk(noisy)[0]
    assert T_noisy.shape == (3, 24, 4, 4) and is_rotation(T_noisy[..., :3, :3]).all()


def test_single_arm_fills_left_with_identity_and_zero_width():
    Tr, wr = trajectory(40)
    chunk = A.action_chunk(Tr, wr, None, None, 3)
    np.testing.assert_array_equal(chunk[:, A.LEFT], np.tile(A.ABSENT_ARM_STEP, (24, 1)))
    _, _, T_rel_l, w_l = A.decode_action_chunk(chunk)
    np.testing.assert_allclose(T_rel_l, np.broadcast_to(np.eye(4), (24, 4, 4)))
    np.testing.assert_array_equal(w_l, 0)
    mask = A.arm_mask(["right"])
    assert mask[:10].all() and not mask[10:].any()
    assert A.arm_mask(A.ARMS).all()
    with pytest.raises(ValueError, match="unknown arm"):
        A.arm_mask(["middle"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"t": 26}, "no full 24-step chunk in 50 frames"),
        ({"t": -1}, "no full 24-step chunk"),
        ({"right": None}, "give both poses and widths"),
        ({"left_len": 49}, "same frame timeline"),
        ({"nan": True}, "must be finite"),
        ({"right": None, "left": None}, "at least one arm"),
    ],
)
def test_chunk_errors(kwargs, match):
    Tr, wr = trajectory(50)
    Tl, wl = trajectory(kwargs.get("left_len", 50))
    if kwargs.get("nan"):
        wr = wr.copy()
        wr[30] = np.nan
    if "right" in kwargs:
        Tr = None
        wr = None if "left" in kwargs else wr
    if "left" in kwargs:
        Tl = wl = None
    with pytest.raises(ValueError, match=match):
        A.action_chunk(Tr, wr, Tl, wl, kwargs.get("t", 0))


def test_normalize_maps_limits_to_unit_range_and_leaves_rotation():
    Tr, wr = trajectory(200, seed=7)
    chunks = A.action_chunks(Tr, wr, None, None, A.valid_chunk_starts(200))
    stats = A.compute_action_stats(chunks)
    assert stats["count"] == chunks.shape[0] * 24
    assert set(stats) == {"count", "min", "max", "mean", "std", "q01", "q99"}
    norm = A.normalize(chunks, stats)
    assert norm.dtype == np.float32 and norm.shape == chunks.shape
    right = [d for d in A.NORMALIZED_DIMS if d < 10]
    flat = norm.reshape(-1, 20)
    np.testing.assert_allclose(flat[:, right].min(axis=0), -1, atol=1e-5)
    np.testing.assert_allclose(flat[:, right].max(axis=0), 1, atol=1e-5)
    np.testing.assert_array_equal(norm[..., list(A.ROT_DIMS)], chunks[..., list(A.ROT_DIMS)])
    # The absent left arm has no range: it normalises to 0 and still inverts.
    np.testing.assert_allclose(norm[..., [10, 11, 12, 19]], 0, atol=1e-7)
    np.testing.assert_allclose(A.denormalize(norm, stats), chunks, atol=1e-6)
    # Percentile limits are a keyword away; values beyond them are not clipped.
    clipped = A.normalize(chunks, stats, low="q01", high="q99")
    assert clipped[..., right].max() > 1


def test_stats_accumulator_matches_in_memory_stats():
    Tr, wr = trajectory(120, seed=8)
    Tl, wl = trajectory(120, seed=9)
    chunks = A.action_chunks(Tr, wr, Tl, wl, A.valid_chunk_starts(120))
    acc = A.ActionStatsAccumulator()
    for part in np.array_split(chunks, 5):
        acc.update(part)
    streamed, exact = acc.result(), A.compute_action_stats(chunks)
    for key in ("count", "min", "max"):
        assert streamed[key] == exact[key]
    np.testing.assert_allclose(streamed["mean"], exact["mean"], atol=1e-12)
    np.testing.assert_allclose(streamed["std"], exact["std"], atol=1e-9)
    with pytest.raises(ValueError, match="no actions"):
        A.ActionStatsAccumulator().result()
    with pytest.raises(ValueError, match="20 values"):
        A.normalize(chunks, {"min": [0.0] * 19, "max": [1.0] * 19})
