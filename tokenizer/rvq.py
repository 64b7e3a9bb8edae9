"""Residual quantisation: a stack of independent :class:`VectorQuantizer` levels.

Level ``l`` quantises what levels ``< l`` left over, ``r_{l+1} = r_l - q_l``, and its output is
trained to estimate its own input (``|q_l - sg(r_l)|^2``), so that the residual shrinks level by
level. The chain of residuals is detached: no level's loss reaches the encoder. The encoder gets
the straight-through gradient of the sum of the kept levels (``z + sg(sum - z)``) and the
commitment ``beta * |z - sg(sum)|^2``.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from tokenizer.config import QuantizerConfig
from tokenizer.quantizer import VectorQuantizer

__all__ = ["ResidualVQ"]


class ResidualVQ(nn.Module):
    def __init__(self, dim: int, depth: int, cfg: QuantizerConfig):
        super().__init__()
        self.dropout = cfg.dropout
        self.commitment = cfg.commitment
        self.levels = nn.ModuleList(VectorQuantizer(dim, cfg) for _ in range(depth))

    def quantizers(self) -> list[VectorQuantizer]:
        """The levels, typed (an ``nn.ModuleList`` is typed as holding any module)."""
        return cast(list[VectorQuantizer], list(self.levels))

    @property
    def depth(self) -> int:
        return len(self.levels)

    def forward(self, z: torch.Tensor, update: bool | None = None):
        """``z`` (..., dim) -> ``(quantized, idx (..., depth), aux_loss, [counts per level])``.

        ``quantized`` carries a straight-through gradient to ``z``; ``aux_loss`` is the levels'
        own losses plus the commitment ``beta * |z - sg(sum of all levels)|^2``.
        """
        residual = z.detach()
        total = torch.zeros_like(z)
        kept = torch.zeros_like(z)
        idx, counts = [], []
        aux = z.new_zeros(())
        keep = None
        if self.training and self.dropout > 0 and self.depth > 1:
            # Quantizer dropout (SoundStream): some chunks decode from a random prefix of levels,
            # so that every prefix is a reconstruction and each level refines the one before.
            b = z.shape[0]
            prefix = torch.randint(1, self.depth + 1, (b,), device=z.device)
            full = torch.rand(b, device=z.device) >= self.dropout
            keep = torch.where(full, self.depth, prefix).view(b, *([1] * (z.ndim - 1)))
        for li, level in enumerate(self.levels):
            q, i, loss, n = level(residual, update=update)
            q = q.detach()
            total = total + q
            kept = kept + (q if keep is None else q * (keep > li))
            residual = residual - q
            idx.append(i)
            aux = aux + loss
            counts.append(n)
        aux = aux + self.commitment * F.mse_loss(z, total)
        return z + (kept - z).detach(), torch.stack(idx, dim=-1), aux, counts

    @torch.no_grad()
    def init_from(self, z: torch.Tensor) -> None:
        """Initialise every level from data, level by level on the residual left so far."""
        residual = z
        for level in self.quantizers():
            level.init_from(residual)
            q, _, _, _ = level(residual, update=False)
            residual = residual - q

    @torch.no_grad()
    def encode(self, z: torch.Tensor) -> torch.Tensor:
        """Inference: indices ``(..., depth)`` of latents ``z`` (..., dim) (exact fast search)."""
        residual = z
        idx = []
        for level in self.quantizers():
            i, q = level.quantize(residual)
            residual = residual - q
            idx.append(i)
        return torch.stack(idx, dim=-1)

    def decode(self, idx: torch.Tensor, depth: int | None = None) -> torch.Tensor:
        """Latents from indices ``(..., depth)``; ``depth`` uses only the first levels (a prefix)."""
        depth = self.depth if depth is None else min(depth, self.depth)
        levels = self.quantizers()
        out = levels[0].decode_indices(idx[..., 0])
        for level_i in range(1, depth):
            out = out + levels[level_i].decode_indices(idx[..., level_i])
        return out
