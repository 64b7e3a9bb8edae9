"""One group's VQ-VAE: a 1D temporal CNN encoder, residual quantisation, the mirror decoder.

The encoder halves time ``num_downsamples`` times with stride-2 convolutions (24 steps -> 3
latents by default); the decoder mirrors it with stride-2 transposed (sub-pixel) convolutions.
Channels-last throughout: ``(batch, time, channels)`` (:mod:`tokenizer.layers`).
"""

from __future__ import annotations

import torch
from torch import nn

from tokenizer.config import GroupConfig, QuantizerConfig
from tokenizer.layers import DownConv, TimeConv, UpConv
from tokenizer.rvq import ResidualVQ

__all__ = ["Encoder", "Decoder", "GroupVQVAE"]


class Encoder(nn.Module):
    def __init__(self, in_dim: int, widths: tuple[int, ...], latent_dim: int):
        """``widths``: channels at each time resolution, full resolution first."""
        super().__init__()
        layers: list[nn.Module] = [TimeConv(in_dim, widths[0])]
        for c_in, c_out in zip(widths, widths[1:], strict=False):
            layers += [nn.GELU(), DownConv(c_in, c_out)]
        layers += [nn.GELU(), nn.Linear(widths[-1], latent_dim)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, in_dim)`` -> ``(B, T / 2**n, latent_dim)``."""
        return self.net(x)


class Decoder(nn.Module):
    def __init__(self, out_dim: int, widths: tuple[int, ...], latent_dim: int):
        """The mirror of :class:`Encoder` with the same ``widths`` (full resolution first)."""
        super().__init__()
        rev = widths[::-1]
        layers: list[nn.Module] = [nn.Linear(latent_dim, rev[0])]
        for c_in, c_out in zip(rev, rev[1:], strict=False):
            layers += [nn.GELU(), UpConv(c_in, c_out)]
        layers += [nn.GELU(), TimeConv(rev[-1], out_dim)]
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``(B, n, latent_dim)`` -> ``(B, n * 2**k, out_dim)``."""
        return self.net(z)


class GroupVQVAE(nn.Module):
    def __init__(
        self,
        group: GroupConfig,
        latent_dim: int,
        num_downsamples: int,
        qcfg: QuantizerConfig,
        chunk_steps: int,
    ):
        super().__init__()
        self.group = group
        dim = len(group.dims)
        widths = group.widths(num_downsamples)
        self.encoder = Encoder(dim, widths, latent_dim)
        self.rvq = ResidualVQ(latent_dim, group.depth, qcfg)
        self.decoder = Decoder(dim, widths, latent_dim)
        # Standardisation per step and dim inside the model, set from data by init_from_data:
        # rot6d values sit near 0 / 1 with small spread, and a relative pose grows along the
        # chunk (step 1 is near 0); the network learns much faster on unit scale everywhere.
        self.register_buffer("shift", torch.zeros(chunk_steps, dim))
        self.register_buffer("scale", torch.ones(chunk_steps, dim))
        for m in self.modules():
            if isinstance(m, nn.Linear):  # keeps activations at unit scale through the stack
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)

    @torch.no_grad()
    def init_from_data(self, x: torch.Tensor) -> None:
        """Standardisation from (normalised) group inputs ``x`` (B, T, dims)."""
        self.shift.copy_(x.mean(0))
        self.scale.copy_(x.std(0).clamp(min=1e-3))

    def _in(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoder((x - self.shift) / self.scale)

    def _out(self, zq: torch.Tensor) -> torch.Tensor:
        return self.decoder(zq) * self.scale + self.shift

    def forward(self, x: torch.Tensor, update: bool | None = None):
        """``x`` (B, T, dims) -> ``(recon, idx (B, n, depth), commit, counts per level)``."""
        zq, idx, commit, counts = self.rvq(self._in(x), update=update)
        return self._out(zq), idx, commit, counts

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            _, idx, _, _ = self.rvq(self._in(x), update=False)
            return idx
        return self.rvq.encode(self._in(x))

    def decode(self, idx: torch.Tensor, depth: int | None = None) -> torch.Tensor:
        return self._out(self.rvq.decode(idx, depth))
