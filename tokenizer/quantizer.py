"""One vector-quantiser level: factorised cosine codes, EMA updates, data init, dead-code restart.

The latent is projected to ``code_dim`` dims and l2-normalised; its nearest code is the one of
highest cosine similarity. Codes live on the unit sphere and move only by EMA of the (normalised)
vectors assigned to them, never by gradient (no codebook loss). The chosen code is projected back
to the latent with its own learned output projection, so the level's output has a learned scale
and a residual stack of such levels can shrink the residual (vector-quantize-pytorch's cosine
ResidualVQ returns unit-norm codes at every level and cannot).

A learned scale per level is not enough: a residual's length varies from chunk to chunk, and a
pure direction code gives every chunk the same length. With ``anchor`` > 0 the projected vector
``v`` gets a constant coordinate before normalising, and the direction of ``(v, anchor)`` tells
``|v|`` too (a gnomonic projection): the search stays cosine on unit vectors, but a level can
quantise a small residual as small (1.5k-step benchmark runs: position 5.1 -> 4.7 mm, rotation
0.0046 -> 0.0032 rad).

Restarts: a code unused for ``dead_after_steps`` steps moves onto an encoding of the batch, and so
(with ``rare_fraction``) does one whose EMA usage falls under that fraction of an even share, so
that usage, measured on held-out data, stays near even.

Gradients: straight-through from the decoder to the encoder; the commitment loss
``beta * |z - sg(c)|^2`` pulls normalised encodings towards their codes.

Inference (``eval()``) uses :class:`CodeSearch` (a blocked exact search: a whole ``(N, 1024)``
similarity matrix is memory-bound) and a cached table of every code's output projection, so that
decoding is a gather; both are rebuilt whenever the codebook or the projection changes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tokenizer import distributed as D
from tokenizer.config import QuantizerConfig

__all__ = ["VectorQuantizer", "CodeSearch", "l2norm", "spherical_kmeans"]


def l2norm(x: torch.Tensor) -> torch.Tensor:
    return F.normalize(x, dim=-1, eps=1e-8)


def spherical_kmeans(x: torch.Tensor, k: int, iters: int, generator=None) -> torch.Tensor:
    """``k`` unit centroids of unit vectors ``x`` (n, d); fewer points than ``k`` are resampled."""
    n = x.shape[0]
    idx = torch.randperm(n, generator=generator, device="cpu")[:k].to(x.device)
    if n < k:  # sample the rest with replacement, jittered so that they can separate
        extra = torch.randint(0, n, (k - n,), generator=generator, device="cpu").to(x.device)
        idx = torch.cat([idx, extra])
    centroids = x[idx].clone()
    if n < k:
        centroids[n:] += 0.01 * torch.randn(
            k - n, x.shape[1], generator=generator, device="cpu"
        ).to(x.device)
        centroids = l2norm(centroids)
    for _ in range(iters):
        assign = (x @ centroids.t()).argmax(dim=-1)
        sums = torch.zeros_like(centroids).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k)
        # An empty cluster keeps its centroid (it is a data point or a jittered copy of one).
        centroids = torch.where(counts[:, None] > 0, l2norm(sums), centroids)
    return centroids


class CodeSearch:
    """Exact cosine nearest neighbour among unit ``codes`` (K, c), in row blocks.

    ``argmax(e @ codes.T)`` for blocks of queries, so that the ``(block, K)`` similarity matrix
    stays in cache instead of a fresh ``(N, K)`` one being written to (and page-faulted into)
    memory; ties go to the lowest index, as ``argmax`` does.
    """

    BLOCK = 512  # 2 MB of similarities at K = 1024: 1.3x the chunks/s of 2048 rows (8 MB)

    def __init__(self, codes: torch.Tensor):
        self.codes_t = codes.detach().float().t().contiguous()  # (c, K)

    def __call__(self, e: torch.Tensor) -> torch.Tensor:
        """Indices ``(N,)`` of the nearest codes to vectors ``e`` (N, c) (norms do not matter)."""
        n = e.shape[0]
        out = torch.empty(n, dtype=torch.int64, device=e.device)
        for s in range(0, n, self.BLOCK):
            torch.argmax(e[s : s + self.BLOCK] @ self.codes_t, dim=1, out=out[s : s + self.BLOCK])
        return out


class VectorQuantizer(nn.Module):
    def __init__(self, dim: int, cfg: QuantizerConfig):
        super().__init__()
        self.cfg = cfg
        k, c = cfg.codebook_size, cfg.code_dim
        self.project_in = nn.Linear(dim, c)
        if cfg.anchor > 0:
            c += 1  # the constant coordinate
        self.project_out = nn.Linear(c, dim)
        self.register_buffer("codebook", l2norm(torch.randn(k, c)))
        self.register_buffer("embed_avg", self.codebook.clone())
        self.register_buffer("cluster_size", torch.ones(k))
        self.register_buffer("steps_unused", torch.zeros(k, dtype=torch.int64))
        self.register_buffer("initted", torch.tensor(False))
        self.restarts = 0  # codes restarted since construction (for progress reports)

    @property
    def codebook_size(self) -> int:
        return self.cfg.codebook_size

    def _cache_key(self) -> tuple:
        return tuple(
            (t.data_ptr(), t._version)
            for t in (self.codebook, self.project_out.weight, self.project_out.bias)
        )

    def inference_tables(self) -> tuple[CodeSearch, torch.Tensor]:
        """``(search, outputs)``: the exact fast search and every code's output ``(K, dim)``."""
        key = self._cache_key()
        cache = getattr(self, "_tables", None)
        if cache is None or cache[0] != key:
            with torch.no_grad():
                out = self.project_out(self.codebook).detach()
            cache = (key, CodeSearch(self.codebook), out)
            self._tables = cache
        return cache[1], cache[2]

    @torch.no_grad()
    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Inference: ``(idx (...,), output (..., dim))`` of latents ``z`` (..., dim)."""
        search, out = self.inference_tables()
        e = self.embed(z)  # the argmax of cosine needs no normalised query
        idx = search(e.reshape(-1, e.shape[-1])).reshape(e.shape[:-1])
        return idx, F.embedding(idx, out)

    def embed(self, z: torch.Tensor) -> torch.Tensor:
        """Factorised encodings of latents ``z`` (..., dim), before normalisation.

        With ``anchor`` a constant coordinate is appended: the direction of ``(v, anchor)`` tells
        ``v``'s length as well as its direction, so that a level can quantise a small residual
        as small; without it every code of a level has the same length in code space.
        """
        e = self.project_in(z)
        if self.cfg.anchor > 0:
            e = torch.cat([e, e.new_full((*e.shape[:-1], 1), self.cfg.anchor)], dim=-1)
        return e

    def indices(self, e: torch.Tensor) -> torch.Tensor:
        return (e @ self.codebook.t()).argmax(dim=-1)

    def decode_indices(self, idx: torch.Tensor) -> torch.Tensor:
        """Latent-space output ``(..., dim)`` of code indices."""
        if not self.training and not torch.is_grad_enabled():
            return F.embedding(idx, self.inference_tables()[1])
        return self.project_out(F.embedding(idx, self.codebook))

    @torch.no_grad()
    def init_from(self, e: torch.Tensor, generator=None) -> None:
        """Codebook from data: spherical k-means of normalised encodings ``e`` (n, c)."""
        e = l2norm(e.reshape(-1, e.shape[-1]).float())
        if D.rank() == 0:
            centroids = spherical_kmeans(e, self.codebook_size, self.cfg.kmeans_iters, generator)
        else:
            centroids = torch.empty_like(self.codebook)
        D.broadcast(centroids)
        self.codebook.copy_(centroids)
        self.embed_avg.copy_(centroids)
        self.cluster_size.fill_(1.0)
        self.steps_unused.zero_()
        self.initted.fill_(True)

    @torch.no_grad()
    def ema_update(self, e: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """EMA of code counts and sums (reduced over ranks), then dead-code restarts.

        Returns this step's per-code counts (summed over ranks).
        """
        cfg = self.cfg
        e = e.reshape(-1, e.shape[-1]).float()
        idx = idx.reshape(-1)
        counts = torch.bincount(idx, minlength=self.codebook_size).float()
        sums = torch.zeros_like(self.codebook).index_add_(0, idx, e)
        D.all_reduce_sum(counts)
        D.all_reduce_sum(sums)
        self.cluster_size.lerp_(counts, 1 - cfg.decay)
        self.embed_avg.lerp_(sums, 1 - cfg.decay)
        # Codes are unit vectors, so only the direction of the EMA sum matters; cluster sizes are
        # kept for reporting (and to make the EMA state complete for resumes).
        self.codebook.copy_(l2norm(self.embed_avg))
        self.steps_unused.add_(1)
        self.steps_unused[counts > 0] = 0
        self.restart_dead(e)
        return counts

    @torch.no_grad()
    def restart_dead(self, e: torch.Tensor) -> int:
        """Move dead codes (unused for ``dead_after_steps`` steps, or rarer than ``rare_fraction``
        of an even share) onto encodings of the current batch."""
        dead = self.steps_unused >= self.cfg.dead_after_steps
        if self.cfg.rare_fraction > 0:
            share = self.cluster_size.sum() / self.codebook_size
            dead |= self.cluster_size < self.cfg.rare_fraction * share
        n_dead = int(dead.sum())  # the same on every rank: it comes from reduced counts
        if n_dead == 0:
            return 0
        pick = torch.randint(0, e.shape[0], (n_dead,), device=e.device)
        new = e[pick]
        if D.is_distributed():
            D.broadcast(new)
        self.codebook[dead] = new
        self.embed_avg[dead] = new
        self.cluster_size[dead] = 1.0
        self.steps_unused[dead] = 0
        self.restarts += n_dead
        return n_dead

    def forward(self, z: torch.Tensor, update: bool | None = None):
        """Quantise latents ``z`` (..., dim).

        Returns ``(out, idx, commit_loss, counts)``: ``out`` in latent space with a
        straight-through gradient, ``idx`` (...,) int64, ``counts`` per code (None without update).
        ``update`` defaults to ``self.training``: EMA and restarts run only when training.
        """
        update = self.training if update is None else update
        e = l2norm(self.embed(z))
        if update and not bool(self.initted):
            self.init_from(e.detach())
        idx = self.indices(e.detach())
        codes = F.embedding(idx, self.codebook)
        commit = self.cfg.commitment * F.mse_loss(e, codes, reduction="mean")
        counts = self.ema_update(e.detach(), idx) if update else None
        e_st = e + (codes - e).detach()
        return self.project_out(e_st), idx, commit, counts
