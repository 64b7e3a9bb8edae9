"""One group's VQ-VAE: an encoder, residual quantisation, the mirror decoder.

The CNN encoder halves time ``num_downsamples`` times with stride-2 convolutions (24 steps -> 3
latents by default); the decoder mirrors it with stride-2 transposed (sub-pixel) convolutions.
Channels-last throughout: ``(batch, time, channels)`` (:mod:`tokenizer.layers`).

With the linear path (``ModelConfig.linear_path``, the default), the latents are first a fixed
orthonormal map of the chunk (:func:`linear_basis`, principal components set from data), and the
decoder adds its transpose back, so an error in latent space is the same error in the output: the
levels' k-means then minimise the reconstruction error itself. By default the components are of
whole chunks, not of each latent's time block: a smooth motion's steps are correlated across blocks
(on the benchmark's motion, depth 6 with fixed components and k-means levels: 0.57 mm for whole
chunks, 1.07 mm for 8-step blocks); the gripper, which steps, uses blocks. The CNNs add learned
corrections (zero at the start); by default (``train_encoder`` False) the encoder is the linear
path alone and only the decoder's CNN learns.
"""

from __future__ import annotations

import torch
from torch import nn

from tokenizer.config import GroupConfig, QuantizerConfig
from tokenizer.layers import DownConv, TimeConv, UpConv
from tokenizer.rvq import ResidualVQ

__all__ = ["Encoder", "Decoder", "GroupVQVAE", "linear_basis"]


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


def linear_basis(xc: torch.Tensor, n: int, latent: int, kind: str) -> torch.Tensor:
    """The linear path ``(T * dims, n, latent)`` of centred group inputs ``xc`` (B, T, dims).

    Orthonormal columns, so that an error in latent space is the same error in the output.
    ``"chunk"``: the top ``n * latent`` principal components of whole flattened chunks, dealt out
    in turn (component ``j`` to latent ``j mod n``), so that every latent holds a share of the
    large and of the small components and its codes cost the same. ``"block"``: latent ``b``
    holds the top components of its own ``T / n`` steps only, which suits a signal that steps
    rather than glides (the gripper: 0.14 against 0.31 mm at 1.5k steps).
    """
    xc = xc.reshape(len(xc), -1).double()
    if kind == "chunk":
        _, vecs = torch.linalg.eigh(xc.T @ xc / len(xc))
        top = vecs.flip(1)[:, : n * latent]
        flat = xc.new_zeros(len(top), latent * n)
        flat[:, : top.shape[1]] = top  # column j = latent j mod n, coordinate j // n
        return flat.view(len(top), latent, n).transpose(1, 2).float()
    blocks = xc.reshape(len(xc), n, -1)
    f = blocks.shape[-1]
    out = xc.new_zeros(xc.shape[1], n, latent)
    for b in range(n):
        _, vecs = torch.linalg.eigh(blocks[:, b].T @ blocks[:, b] / len(xc))
        k = min(latent, f)
        out[b * f : (b + 1) * f, b, :k] = vecs.flip(1)[:, :k]
    return out.float()


class GroupVQVAE(nn.Module):
    # Buffers (register_buffer; ``lin`` only on the linear path), typed for the checker.
    lin: torch.Tensor
    shift: torch.Tensor
    scale: torch.Tensor
    mse_scale: torch.Tensor

    def __init__(
        self,
        group: GroupConfig,
        latent_dim: int,
        num_downsamples: int,
        qcfg: QuantizerConfig,
        chunk_steps: int,
        linear: bool = False,
        encoder_fixed: bool = False,
    ):
        super().__init__()
        self.group = group
        dim = len(group.dims)
        widths = group.widths(num_downsamples)
        if encoder_fixed and not linear:
            raise ValueError("a fixed encoder needs the linear path (it is the whole encoder)")
        # Fixed: the linear path is the whole encoder and the levels keep their projections.
        self.encoder = None if encoder_fixed else Encoder(dim, widths, latent_dim)
        self.rvq = ResidualVQ(latent_dim, group.depth, qcfg)
        self.decoder = Decoder(dim, widths, latent_dim)
        self.linear = linear
        if linear:  # (chunk_steps * dims, num_latents, latent_dim): see init_from_data
            n = chunk_steps // 2**num_downsamples
            self.register_buffer("lin", torch.zeros(chunk_steps * dim, n, latent_dim))
        # Standardisation per step and dim inside the model, set from data by init_from_data:
        # rot6d values sit near 0 / 1 with small spread, and a relative pose grows along the
        # chunk (step 1 is near 0); the network learns much faster on unit scale everywhere.
        self.register_buffer("shift", torch.zeros(chunk_steps, dim))
        self.register_buffer("scale", torch.ones(chunk_steps, dim))
        for m in self.modules():
            if isinstance(m, nn.Linear):  # keeps activations at unit scale through the stack
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        # 1 / the group's mean variance: an MSE in these units is a fraction of the variance, so
        # that the commitment weight means the same next to every group's reconstruction loss.
        self.register_buffer("mse_scale", torch.ones(()))
        if linear:  # the networks start as the (fixed) linear path's corrections: zero
            heads = [self.decoder.net[-1].proj] + ([self.encoder.net[-1]] if self.encoder else [])
            for head in heads:
                assert isinstance(head, nn.Linear)  # TimeConv.proj, and the Encoder's last layer
                nn.init.zeros_(head.weight)
        if encoder_fixed:
            self.rvq.requires_grad_(False)

    @torch.no_grad()
    def init_from_data(self, x: torch.Tensor) -> None:
        """Standardisation from (normalised) group inputs ``x`` (B, T, dims)."""
        self.shift.copy_(x.mean(0))
        self.scale.copy_(x.std(0).clamp(min=1e-3))
        self.mse_scale.copy_(1.0 / x.var(0).mean().clamp(min=1e-12))
        if self.linear:
            n, latent = self.lin.shape[1:]
            self.lin.copy_(linear_basis(x - self.shift, n, latent, self.group.linear))

    def _in(self, x: torch.Tensor) -> torch.Tensor:
        z = 0.0 if self.encoder is None else self.encoder((x - self.shift) / self.scale)
        if self.linear:
            # In float64: float32 sums of 144 or 288 products round differently for one row
            # than for a batch, and the deepest levels' codes are fine enough to flip on that
            # (tokens must not depend on how chunks are batched).
            xc = (x - self.shift).flatten(1).double()
            z = z + torch.einsum("bf,fnl->bnl", xc, self.lin.double()).to(x.dtype)
        assert isinstance(z, torch.Tensor)  # no encoder only on the linear path (__init__)
        return z

    def _out(self, zq: torch.Tensor) -> torch.Tensor:
        y = self.decoder(zq) * self.scale + self.shift
        if self.linear:
            y = y + torch.einsum("bnl,fnl->bf", zq, self.lin).reshape(y.shape)
        return y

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
