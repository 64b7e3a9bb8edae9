"""The RVQ action tokenizer: one :class:`GroupVQVAE` per action group, and the token layout.

Input and output chunks are *normalised* ``(B, 24, 20)`` (``schemas/external_v1.md`` section 3;
:mod:`tokenizer.api` does the (de)normalisation). Tokens are ``(B, num_tokens)``: groups in config
order (position, rotation, gripper), within a group latent-major then depth, so RDT2's 27 are
``pos[l0 d0..d5, l1 d0..d5, l2 d0..d5], rot[l0 d0 d1, l1 .., l2 ..], grip[l0, l1, l2]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from tokenizer.config import ModelConfig
from tokenizer.geometry import geodesic_angle, matrix_from_rot6d
from tokenizer.quantizer import VectorQuantizer
from tokenizer.vqvae import GroupVQVAE

__all__ = ["ActionRVQ", "ModelOutput", "token_layout"]


@dataclass
class ModelOutput:
    recon: torch.Tensor  # (B, T, D) normalised
    tokens: torch.Tensor  # (B, num_tokens) int64
    loss: torch.Tensor
    # Per group reconstruction loss; "commit": the levels' own losses and the commitment.
    losses: dict[str, torch.Tensor]
    counts: list[torch.Tensor | None]  # per level (token-layout level order), code counts


def token_layout(cfg: ModelConfig) -> list[dict]:
    """One entry per token position: ``{"index", "group", "latent", "depth"}``."""
    out: list[dict[str, Any]] = []
    for g in cfg.groups:
        for latent in range(cfg.num_latents):
            for depth in range(g.depth):
                out.append({"index": len(out), "group": g.name, "latent": latent, "depth": depth})
    return out


class ActionRVQ(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.groups = nn.ModuleList(
            GroupVQVAE(
                g,
                cfg.latent_dim,
                cfg.num_downsamples,
                cfg.quantizer,
                cfg.chunk_steps,
                linear=cfg.linear_path,
                encoder_fixed=cfg.linear_path and not cfg.train_encoder,
            )
            for g in cfg.groups
        )
        for g in cfg.groups:
            self.register_buffer(f"dims_{g.name}", torch.tensor(g.dims), persistent=False)

    def group_models(self) -> list[GroupVQVAE]:
        """The groups' models, typed (an ``nn.ModuleList`` is typed as holding any module)."""
        return cast(list[GroupVQVAE], list(self.groups))

    def levels(self) -> list[tuple[str, int, VectorQuantizer]]:
        """``(group name, depth, quantiser)`` for every level, in group then depth order."""
        return [
            (gm.group.name, d, q)
            for gm in self.group_models()
            for d, q in enumerate(gm.rvq.quantizers())
        ]

    def _dims(self, gm: GroupVQVAE) -> torch.Tensor:
        return getattr(self, f"dims_{gm.group.name}")

    def _recon_loss(self, gm: GroupVQVAE, recon: torch.Tensor, target: torch.Tensor):
        if gm.group.loss == "geodesic":
            Rp = matrix_from_rot6d(recon.reshape(*recon.shape[:-1], -1, 6))
            Rt = matrix_from_rot6d(target.reshape(*target.shape[:-1], -1, 6))
            return geodesic_angle(Rp, Rt).mean() / torch.pi, self.cfg.rotation_loss_weight
        weight = {
            "position": self.cfg.position_loss_weight,
            "gripper": self.cfg.gripper_loss_weight,
        }.get(gm.group.name, 1.0)
        return F.mse_loss(recon, target) * gm.mse_scale, weight

    def forward(self, x: torch.Tensor, update: bool | None = None) -> ModelOutput:
        recon = torch.zeros_like(x)
        tokens, counts = [], []
        losses: dict[str, torch.Tensor] = {}
        loss = x.new_zeros(())
        commit = x.new_zeros(())
        for gm in self.group_models():
            dims = self._dims(gm)
            target = x[..., dims]
            r, idx, c, n = gm(target, update=update)
            recon[..., dims] = r
            tokens.append(idx.reshape(idx.shape[0], -1))
            counts.extend(n)
            lg, w = self._recon_loss(gm, r, target)
            losses[gm.group.name] = lg.detach()
            loss = loss + w * lg
            commit = commit + c
        losses["commit"] = commit.detach()
        return ModelOutput(recon, torch.cat(tokens, dim=1), loss + commit, losses, counts)

    @torch.no_grad()
    def init_codebooks(self, x: torch.Tensor) -> None:
        """Input standardisation and every level's codebook from normalised chunks ``x``."""
        for gm in self.group_models():
            g = x[..., self._dims(gm)]
            gm.init_from_data(g)
            gm.rvq.init_from(gm._in(g))

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised chunks ``(B, T, D)`` -> tokens ``(B, num_tokens)`` int64."""
        return torch.cat(
            [
                gm.encode(x[..., self._dims(gm)]).reshape(x.shape[0], -1)
                for gm in self.group_models()
            ],
            1,
        )

    def decode(self, tokens: torch.Tensor, depth: int | None = None) -> torch.Tensor:
        """Tokens ``(B, num_tokens)`` -> normalised chunks ``(B, T, D)``.

        ``depth`` decodes with only the first ``min(depth, group depth)`` levels of every group
        (the rate-distortion prefixes); the other tokens are ignored.
        """
        cfg = self.cfg
        n = cfg.num_latents
        out = tokens.new_zeros(
            (tokens.shape[0], cfg.chunk_steps, cfg.action_dim), dtype=torch.float32
        )
        start = 0
        for gm in self.group_models():
            k = n * gm.group.depth
            idx = tokens[:, start : start + k].reshape(-1, n, gm.group.depth)
            out[..., self._dims(gm)] = gm.decode(idx, depth)
            start += k
        return out
