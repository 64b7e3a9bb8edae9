"""Rotation helpers in torch for rot6d (RDT2: the first two columns of R, concatenated)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["matrix_from_rot6d", "geodesic_angle", "orthonormalize_rot6d"]


def matrix_from_rot6d(r6: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` -> ``(..., 3, 3)`` by Gram-Schmidt; the third column is the cross product."""
    a, b = r6[..., :3], r6[..., 3:]
    c0 = F.normalize(a, dim=-1, eps=1e-8)
    c1 = F.normalize(b - (c0 * b).sum(-1, keepdim=True) * c0, dim=-1, eps=1e-8)
    c2 = torch.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)


def orthonormalize_rot6d(r6: torch.Tensor) -> torch.Tensor:
    """The rot6d of the Gram-Schmidt rotation: unit, orthogonal columns."""
    R = matrix_from_rot6d(r6)
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def geodesic_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Angle (rad, 0..pi) of ``R_a^T R_b``.

    Computed as ``2 asin(|R_a - R_b|_F / sqrt(8))``, which keeps a finite gradient near zero
    angle where ``acos((tr - 1) / 2)`` does not.
    """
    d = (R_a - R_b).square().sum(dim=(-1, -2))
    half = torch.sqrt(d + 1e-12) / (2 * 2**0.5)
    return 2 * torch.asin(half.clamp(max=1.0 - 1e-6))  # asin' is infinite at 1
