"""RDT2's action representation (``schemas/external_v1.md`` section 3): one (24, 20) float32 chunk per frame.

Conventions, stated once:

- A chunk for frame ``t`` holds steps ``t+1 .. t+24`` (0.8 s at 30 Hz). Step ``k`` of an arm is its
  TCP pose relative to the *current* pose, ``T_rel(k) = inv(T_world_tcp(t)) @ T_world_tcp(t+k)``
  (not a step-to-step delta), plus the gripper width at ``t+k`` (absolute, metres, 0..0.088).
- 20 values per step: the right arm (dims 0-9), then the left (10-19). Within an arm: position
  (0:3, metres, in the current TCP frame), rot6d (3:9, the first two columns of ``R_rel``, see
  :mod:`schemas.poses`), gripper width (9).
- Normalisation: position and gripper dims are mapped linearly from per-dimension limits
  (default ``min``/``max``) to [-1, 1]; rot6d dims are left as they are (identity). Statistics are
  pooled over every step of every chunk.

Single-arm sessions: the absent arm is written as the identity relative pose (position 0, rot6d
``[1, 0, 0, 0, 1, 0]``) with width 0 at every step, which is exactly what a present but motionless,
closed gripper would give, so the array stays well formed and decodes to valid poses. Which arms are
real is carried next to the action (meta.json ``arms``, shard manifest); :func:`arm_mask` turns
that list into a per-dim mask so losses and metrics can skip the filler.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from schemas.poses import make_T, matrix_from_rot6d, relative_poses, rot6d_from_matrix

__all__ = [
    "CHUNK_STEPS",
    "ACTION_DIM",
    "ARM_DIM",
    "ARMS",
    "ARM_SLICES",
    "RIGHT",
    "LEFT",
    "POS",
    "ROT6D",
    "GRIPPER",
    "POS_DIMS",
    "ROT_DIMS",
    "GRIPPER_DIMS",
    "NORMALIZED_DIMS",
    "GRIPPER_MAX_M",
    "IDENTITY_ROT6D",
    "ABSENT_ARM_STEP",
    "arm_mask",
    "action_chunk",
    "action_chunks",
    "valid_chunk_starts",
    "decode_action_chunk",
    "ActionStatsAccumulator",
    "compute_action_stats",
    "normalizer_scale_offset",
    "normalize",
    "denormalize",
]

CHUNK_STEPS = 24
ACTION_DIM = 20
ARM_DIM = 10
GRIPPER_MAX_M = 0.088

ARMS = ("right", "left")  # action order; note the image is left|right (RDT2's choice)
RIGHT = slice(0, 10)
LEFT = slice(10, 20)
ARM_SLICES = {"right": RIGHT, "left": LEFT}

# Within one arm's 10 values.
POS = slice(0, 3)
ROT6D = slice(3, 9)
GRIPPER = 9

# Absolute indices into the 20 dims.
POS_DIMS = (0, 1, 2, 10, 11, 12)
ROT_DIMS = (3, 4, 5, 6, 7, 8, 13, 14, 15, 16, 17, 18)
GRIPPER_DIMS = (9, 19)
NORMALIZED_DIMS = tuple(sorted(POS_DIMS + GRIPPER_DIMS))

IDENTITY_ROT6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=np.float32)
ABSENT_ARM_STEP = np.concatenate([np.zeros(3), IDENTITY_ROT6D, [0.0]]).astype(np.float32)


def arm_mask(arms: Iterable[str]) -> np.ndarray:
    """Boolean ``(20,)`` mask, True on the dims of the arms listed (``"right"``/``"left"``)."""
    mask = np.zeros(ACTION_DIM, dtype=bool)
    for arm in arms:
        if arm not in ARM_SLICES:
            raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")
        mask[ARM_SLICES[arm]] = True
    return mask


def _check_arm(name: str, T: np.ndarray | None, width: np.ndarray | None) -> int | None:
    if T is None and width is None:
        return None
    if T is None or width is None:
        raise ValueError(f"{name} arm: give both poses and widths, or neither")
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} arm: poses must be (N, 4, 4), got {T.shape}")
    if width.shape != (T.shape[0],):
        raise ValueError(f"{name} arm: widths must be ({T.shape[0]},), got {width.shape}")
    # Invalid spans must be cut out before chunking; a NaN here would poison normaliser stats.
    if not (np.isfinite(T).all() and np.isfinite(width).all()):
        raise ValueError(f"{name} arm: poses and widths must be finite")
    return int(T.shape[0])


def valid_chunk_starts(n_frames: int) -> np.ndarray:
    """Frames ``t`` that have a full chunk ``t+1 .. t+24`` inside ``n_frames`` frames."""
    return np.arange(max(n_frames - CHUNK_STEPS, 0))


def action_chunks(
    T_world_tcp_right: np.ndarray | None,
    width_right: np.ndarray | None,
    T_world_tcp_left: np.ndarray | None,
    width_left: np.ndarray | None,
    ts: Sequence[int] | np.ndarray,
) -> np.ndarray:
    """Chunks for many frames at once: ``(len(ts), 24, 20)`` float32.

    Poses are ``(N, 4, 4)`` ``T_world_tcp`` on the episode's frame timeline, widths ``(N,)`` in
    metres. Pass ``None`` for both pose and width of an absent arm (see the module docstring). Every
    ``t`` needs ``0 <= t`` and ``t + 24 < N``.
    """
    arms = {
        "right": (T_world_tcp_right, width_right),
        "left": (T_world_tcp_left, width_left),
    }
    arrays = {}
    lengths = set()
    for name, (T, w) in arms.items():
        T = None if T is None else np.asarray(T, dtype=np.float64)
        w = None if w is None else np.asarray(w, dtype=np.float64)
        n = _check_arm(name, T, w)
        if n is not None:
            lengths.add(n)
        arrays[name] = (T, w)
    if not lengths:
        raise ValueError("at least one arm must be present")
    if len(lengths) > 1:
        raise ValueError(f"both arms must be on the same frame timeline, got lengths {lengths}")
    n = lengths.pop()

    ts = np.asarray(ts, dtype=np.int64).reshape(-1)
    bad = ts[(ts < 0) | (ts + CHUNK_STEPS >= n)]
    if bad.size:
        raise ValueError(
            f"frame(s) {bad[:5].tolist()} have no full {CHUNK_STEPS}-step chunk in {n} frames "
            f"(valid: 0..{n - CHUNK_STEPS - 1})"
        )

    out = np.empty((ts.size, CHUNK_STEPS, ACTION_DIM), dtype=np.float32)
    future = ts[:, None] + np.arange(1, CHUNK_STEPS + 1)  # (M, 24)
    for name, (T, w) in arrays.items():
        arm = out[..., ARM_SLICES[name]]  # a view: writes land in `out`
        if T is None or w is None:  # _check_arm: both or neither
            arm[...] = ABSENT_ARM_STEP
            continue
        T_rel = relative_poses(T[ts], T[future])  # (M, 24, 4, 4), float64 until the end
        arm[..., POS] = T_rel[..., :3, 3]
        arm[..., ROT6D] = rot6d_from_matrix(T_rel[..., :3, :3])
        arm[..., GRIPPER] = w[future]
    return out


def action_chunk(
    T_world_tcp_right: np.ndarray | None,
    width_right: np.ndarray | None,
    T_world_tcp_left: np.ndarray | None,
    width_left: np.ndarray | None,
    t: int,
) -> np.ndarray:
    """The ``(24, 20)`` float32 chunk of frame ``t``; see :func:`action_chunks`."""
    chunks = action_chunks(T_world_tcp_right, width_right, T_world_tcp_left, width_left, [t])
    chunk: np.ndarray = chunks[0]
    return chunk


def decode_action_chunk(
    chunk: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Chunk(s) ``(..., 20)`` -> ``(T_rel_right, width_right, T_rel_left, width_left)``.

    Poses come back as ``(..., 4, 4)`` float64, orthonormalised by Gram-Schmidt (so decoded model
    outputs give valid rotations); widths as ``(...)``. An absent arm decodes to identity, width 0.
    """
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.shape[-1] != ACTION_DIM:
        raise ValueError(f"last axis must have {ACTION_DIM} values, got shape {chunk.shape}")
    result = []
    for name in ARMS:
        arm = chunk[..., ARM_SLICES[name]]
        result.append(make_T(matrix_from_rot6d(arm[..., ROT6D]), arm[..., POS]))
        result.append(arm[..., GRIPPER].copy())
    return result[0], result[1], result[2], result[3]


class ActionStatsAccumulator:
    """Streaming per-dim ``count/min/max/mean/std``, for more chunks than fit in memory.

    Feed any ``(..., 20)`` arrays with :meth:`update`; every step of every chunk counts once.
    """

    def __init__(self) -> None:
        self.count = 0
        self._min = np.full(ACTION_DIM, np.inf)
        self._max = np.full(ACTION_DIM, -np.inf)
        self._sum = np.zeros(ACTION_DIM)
        self._sumsq = np.zeros(ACTION_DIM)

    def update(self, actions: np.ndarray) -> None:
        x = np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM)
        if not np.isfinite(x).all():
            raise ValueError("actions must be finite")
        self.count += x.shape[0]
        self._min = np.minimum(self._min, x.min(axis=0, initial=np.inf))
        self._max = np.maximum(self._max, x.max(axis=0, initial=-np.inf))
        self._sum += x.sum(axis=0)
        self._sumsq += np.square(x).sum(axis=0)

    def result(self) -> dict[str, object]:
        """The stats as JSON-ready lists (the ``action`` object of ``stats.json``)."""
        if self.count == 0:
            raise ValueError("no actions were given")
        mean = self._sum / self.count
        var = np.maximum(self._sumsq / self.count - np.square(mean), 0.0)  # guard rounding
        return {
            "count": int(self.count),
            "min": self._min.tolist(),
            "max": self._max.tolist(),
            "mean": mean.tolist(),
            "std": np.sqrt(var).tolist(),
        }


def compute_action_stats(actions: np.ndarray) -> dict[str, object]:
    """Exact stats of in-memory actions ``(..., 20)``: the accumulator's, plus ``q01``/``q99``."""
    x = np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM)
    acc = ActionStatsAccumulator()
    acc.update(x)
    stats = acc.result()
    stats["q01"] = np.quantile(x, 0.01, axis=0).tolist()
    stats["q99"] = np.quantile(x, 0.99, axis=0).tolist()
    return stats


def normalizer_scale_offset(
    stats: Mapping[str, object], low: str = "min", high: str = "max", eps: float = 1e-7
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dim ``(scale, offset)`` with ``normalized = actions * scale + offset``.

    Position and gripper dims map ``[stats[low], stats[high]]`` to [-1, 1]; rot6d dims get scale 1,
    offset 0. A dim whose range is under ``eps`` (an absent arm, a gripper never moved) gets scale 1
    and offset ``-low``, as diffusion-policy's range normaliser does, so it stays invertible.
    """
    lo = np.asarray(stats[low], dtype=np.float64)
    hi = np.asarray(stats[high], dtype=np.float64)
    if lo.shape != (ACTION_DIM,) or hi.shape != (ACTION_DIM,):
        raise ValueError(f"stats {low!r}/{high!r} must have {ACTION_DIM} values each")
    scale = np.ones(ACTION_DIM)
    offset = np.zeros(ACTION_DIM)
    dims = np.array(NORMALIZED_DIMS)
    rng = hi[dims] - lo[dims]
    flat = rng < eps
    scale[dims] = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, rng))
    offset[dims] = np.where(flat, -lo[dims], -1.0 - scale[dims] * lo[dims])
    return scale, offset


def normalize(
    actions: np.ndarray,
    stats: Mapping[str, object],
    *,
    low: str = "min",
    high: str = "max",
    eps: float = 1e-7,
) -> np.ndarray:
    """Normalise ``(..., 20)`` actions (float32 out). Values outside the limits are not clipped."""
    scale, offset = normalizer_scale_offset(stats, low, high, eps)
    out: np.ndarray = (np.asarray(actions, dtype=np.float64) * scale + offset).astype(np.float32)
    return out


def denormalize(
    normalized: np.ndarray,
    stats: Mapping[str, object],
    *,
    low: str = "min",
    high: str = "max",
    eps: float = 1e-7,
) -> np.ndarray:
    """Inverse of :func:`normalize` (float32 out)."""
    scale, offset = normalizer_scale_offset(stats, low, high, eps)
    actions = (np.asarray(normalized, dtype=np.float64) - offset) / scale
    out: np.ndarray = actions.astype(np.float32)
    return out
