"""Reconstruction errors in physical units and codebook statistics, shared by eval and benchmarks.

Errors compare raw (denormalised) chunks ``(N, 24, 20)`` per arm and step: position as the
Euclidean distance (mm), rotation as the geodesic angle of the Gram-Schmidt rotations (rad),
gripper width as the absolute difference (mm). ``arms`` restricts them to the arms with real data.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from schemas.actions import ARM_SLICES, ARMS, GRIPPER, POS, ROT6D
from schemas.poses import matrix_from_rot6d

__all__ = ["chunk_errors", "summarize_errors", "code_usage"]


def chunk_errors(
    true: np.ndarray, pred: np.ndarray, arms: Sequence[str] = ARMS
) -> dict[str, np.ndarray]:
    """Per (chunk, step, arm) errors: ``pos_mm``, ``rot_rad``, ``grip_mm``, each (N, 24, arms)."""
    true = np.asarray(true, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if true.shape != pred.shape:
        raise ValueError(f"shapes differ: {true.shape} vs {pred.shape}")
    pos, rot, grip = [], [], []
    for arm in arms:
        t, p = true[..., ARM_SLICES[arm]], pred[..., ARM_SLICES[arm]]
        pos.append(np.linalg.norm(t[..., POS] - p[..., POS], axis=-1) * 1000)
        Rt, Rp = matrix_from_rot6d(t[..., ROT6D]), matrix_from_rot6d(p[..., ROT6D])
        cos = (np.einsum("...ij,...ij->...", Rt, Rp) - 1) / 2
        rot.append(np.arccos(np.clip(cos, -1.0, 1.0)))
        grip.append(np.abs(t[..., GRIPPER] - p[..., GRIPPER]) * 1000)
    return {
        "pos_mm": np.stack(pos, -1),
        "rot_rad": np.stack(rot, -1),
        "grip_mm": np.stack(grip, -1),
    }


def summarize_errors(errors: dict[str, np.ndarray]) -> dict[str, object]:
    """Mean and p95 of each error, and the mean position error per step of the chunk."""
    out: dict[str, object] = {}
    for name, e in errors.items():
        out[f"{name}_mean"] = float(e.mean())
        out[f"{name}_p95"] = float(np.percentile(e, 95))
    out["pos_mm_by_step"] = errors["pos_mm"].mean(axis=(0, 2)).round(4).tolist()
    return out


def code_usage(indices: np.ndarray, codebook_size: int) -> dict[str, float]:
    """Utilisation (fraction of codes used at least once) and perplexity of code indices."""
    counts = np.bincount(np.asarray(indices).reshape(-1), minlength=codebook_size)
    p = counts / max(counts.sum(), 1)
    nz = p[p > 0]
    return {
        "utilization": float((counts > 0).mean()),
        "perplexity": float(np.exp(-(nz * np.log(nz)).sum())),
    }
