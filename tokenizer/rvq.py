"""Residual quantisation: a stack of independent :class:`VectorQuantizer` levels.

Level ``l`` quantises what levels ``< l`` left over, ``r_{l+1} = r_l - q_l``; each level has its own
codebook and projections. The residual passed down is detached (each level's straight-through
gradient reaches the encoder on its own), as in SoundStream / EnCodec.
"""

from __future__ import annotations

import torch
from torch import nn

from tokenizer.config import QuantizerConfig
from tokenizer.quantizer import VectorQuantizer

__all__ = ["ResidualVQ"]


class ResidualVQ(nn.Module):
    def __init__(self, dim: int, depth: int, cfg: QuantizerConfig):
        super().__init__()
        self.dropout = cfg.dropout
        self.levels = nn.ModuleList(VectorQuantizer(dim, cfg) for _ in range(depth))

    @property
    def depth(self) -> int:
        return len(self.levels)

    def forward(self, z: torch.Tensor, update: bool | None = None):
        """``z`` (..., dim) -> ``(quantized, idx (..., depth), commit_loss, [counts per level])``."""
        residual = z
        out = torch.zeros_like(z)
        idx, counts = [], []
        commit = z.new_zeros(())
        keep = None
        if self.training and self.dropout > 0 and self.depth > 1:
            # Quantizer dropout (SoundStream): some chunks decode from a random prefix of levels,
            # so that every prefix is a reconstruction and each level refines the one before.
            b = z.shape[0]
            prefix = torch.randint(1, self.depth + 1, (b,), device=z.device)
            full = torch.rand(b, device=z.device) >= self.dropout
            keep = torch.where(full, self.depth, prefix).view(b, *([1] * (z.ndim - 1)))
        for li, level in enumerate(self.levels):
            q, i, c, n = level(residual, update=update)
            out = out + (q if keep is None else q * (keep > li))
            residual = residual - q.detach()
            idx.append(i)
            commit = commit + c
            counts.append(n)
        return out, torch.stack(idx, dim=-1), commit, counts

    @torch.no_grad()
    def init_from(self, z: torch.Tensor) -> None:
        """Initialise every level from data, level by level on the residual left so far."""
        residual = z
        for level in self.levels:
            level.init_from(level.embed(residual))
            q, _, _, _ = level(residual, update=False)
            residual = residual - q

    @torch.no_grad()
    def encode(self, z: torch.Tensor) -> torch.Tensor:
        """Inference: indices ``(..., depth)`` of latents ``z`` (..., dim) (exact fast search)."""
        residual = z
        idx = []
        for level in self.levels:
            i, q = level.quantize(residual)
            residual = residual - q
            idx.append(i)
        return torch.stack(idx, dim=-1)

    def decode(self, idx: torch.Tensor, depth: int | None = None) -> torch.Tensor:
        """Latents from indices ``(..., depth)``; ``depth`` uses only the first levels (a prefix)."""
        depth = self.depth if depth is None else min(depth, self.depth)
        out = self.levels[0].decode_indices(idx[..., 0])
        for level_i in range(1, depth):
            out = out + self.levels[level_i].decode_indices(idx[..., level_i])
        return out
