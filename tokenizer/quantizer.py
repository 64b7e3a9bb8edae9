"""One vector-quantiser level: factorised cosine codes, EMA updates, data init, dead-code restart.

The level's input ``z`` (its residual) is projected to ``code_dim`` dims, ``v = gain *
project_in(z)``, and given a constant last coordinate ``anchor``; its code is the unit vector of
highest cosine similarity to ``(v, anchor)``. A code ``u`` stands for the point ``anchor *
u[:-1] / u[-1]`` (the inverse of that gnomonic projection), and the level's output is
``project_out(point / gain)``. So the search is cosine on unit vectors, as RDT2's recipe asks,
while a code keeps a length as well as a direction: a small residual is quantised as small, and
near the pole (``RADIUS``) angles are close to Euclidean distances, so that the EMA's spherical
k-means is close to k-means of the residuals themselves.

``init_from`` sets ``project_in`` to the top principal directions of the level's input (and
``project_out`` to its inverse), then the codebook by spherical k-means. Codes move only by EMA of
the normalised vectors assigned to them, never by gradient. The projections learn (when they are
not fixed: ``ModelConfig.train_encoder``) from the level's own loss ``|out - sg(z)|^2``, through a
straight-through estimator in the projected space: each level estimates its input, so the residual
shrinks level by level (an earlier design trained ``project_out`` only through the decoder, and its
levels' outputs did not approximate their inputs: residual norms stayed flat across levels).

Restarts: a code unused for ``dead_after_steps`` steps moves onto an encoding of the batch, and so
(with ``rare_fraction``) does one whose EMA usage falls under that fraction of an even share, so
that usage, measured on held-out data, stays near even.

Inference (``eval()``) uses :class:`CodeSearch` (a blocked exact search: a whole ``(N, 1024)``
similarity matrix is memory-bound) and a cached table of every code's output, so that decoding is
a gather; both are rebuilt whenever the codebook, the gain or the projection changes.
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


def pole_table(codes: torch.Tensor) -> torch.Tensor:
    """``(c + 1, K)`` table of unit ``codes`` (K, c + 1) that ranks them as cosine does.

    ``pole_query(e) @ pole_table(u) = e . u - e[-1]`` (for unit ``u``: ``1 - u[-1] =
    |u[:-1]|^2 / (1 + u[-1])``), and ``e[-1]`` is the same for every code, so the argmax is the
    cosine nearest neighbour. The common term is removed in closed form, before any rounding:
    near the pole, where anchored codes live, the cosines of distinct codes differ by less than
    float32 resolves around 1 (1 - cos < 1e-7 for codes that small residuals need apart), the tie
    goes to the lowest index every time, and the other code is never used (in a 1.5k-step run,
    148 of the gripper's 1,024 codes, every one within 1e-7 of another).
    """
    head, last = codes[:, :-1], codes[:, -1:]
    beta = head.square().sum(dim=1, keepdim=True) / (1 + last).clamp(min=1e-12)
    return torch.cat([head, beta], dim=1).t().contiguous()


def pole_query(e: torch.Tensor) -> torch.Tensor:
    """Queries ``(..., c + 1)`` for :func:`pole_table` (any length, any last coordinate)."""
    return torch.cat([e[..., :-1], -e[..., -1:]], dim=-1)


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
        assign = CodeSearch(centroids)(x)
        sums = torch.zeros_like(centroids).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k)
        # An empty cluster keeps its centroid (it is a data point or a jittered copy of one).
        centroids = torch.where(counts[:, None] > 0, l2norm(sums), centroids)
    return centroids


class CodeSearch:
    """Exact cosine nearest neighbour among unit ``codes`` (K, c), in row blocks.

    ``argmax(e @ codes.T)`` (computed as :func:`pole_table` does) for blocks of queries, so
    that the ``(block, K)`` similarity matrix stays in cache instead of a fresh ``(N, K)`` one
    being written to (and page-faulted into) memory. The argmax is taken in two stages, the
    best of every group of ``GROUP`` codes and then the best group, because torch's CPU argmax
    over a row is several times slower than its max (0.74 against 1.71 ms for 3072 x 1024
    similarities); ties still go to the lowest index.
    """

    BLOCK = 2048
    GROUP = 32

    def __init__(self, codes: torch.Tensor):
        self.table = pole_table(codes.detach().float())  # (c + 1, K)

    def _argmax(self, sim: torch.Tensor) -> torch.Tensor:
        n, k = sim.shape
        if k % self.GROUP:
            return sim.argmax(dim=1)
        groups = sim.view(n, k // self.GROUP, self.GROUP)
        best = groups.amax(dim=2).argmax(dim=1)
        inner = groups[torch.arange(n, device=sim.device), best].argmax(dim=1)
        return best * self.GROUP + inner

    def __call__(self, e: torch.Tensor) -> torch.Tensor:
        """Indices ``(N,)`` of the nearest codes to vectors ``e`` (N, c) (norms do not matter)."""
        n = e.shape[0]
        out = torch.empty(n, dtype=torch.int64, device=e.device)
        for s in range(0, n, self.BLOCK):
            out[s : s + self.BLOCK] = self._argmax(pole_query(e[s : s + self.BLOCK]) @ self.table)
        return out


class VectorQuantizer(nn.Module):
    """One level: ``project_in`` to ``code_dim`` dims, anchored cosine search, gnomonic output.

    A code ``u`` is a unit vector in ``code_dim + 1`` dims whose last coordinate is positive; it
    stands for the point ``anchor * u[:-1] / u[-1]`` of the projected space (the inverse of the
    gnomonic projection that :meth:`embed` and normalising make). The level's output is
    ``project_out`` of that point, trained to equal the level's input, so a level removes what
    it can of its residual and the next one quantises what is left.
    """

    MIN_POLE = 1e-3  # a code's last coordinate is clamped here: points stay finite
    # RMS length of projected vectors at initialisation, in units of ``anchor``: small enough
    # that codes sit near the pole, where angles are close to Euclidean distances (0.3 vs 1.0:
    # 1.43 vs 1.61 mm at depth 6 on fixed principal-component latents)
    RADIUS = 0.3

    # Buffers (register_buffer): typed here, as nn.Module's attribute lookup cannot know them.
    codebook: torch.Tensor
    embed_avg: torch.Tensor
    cluster_size: torch.Tensor
    steps_unused: torch.Tensor
    initted: torch.Tensor
    gain: torch.Tensor

    def __init__(self, dim: int, cfg: QuantizerConfig):
        super().__init__()
        if cfg.anchor <= 0:
            raise ValueError("QuantizerConfig.anchor must be > 0 (codes are gnomonic points)")
        self.cfg = cfg
        k, c = cfg.codebook_size, cfg.code_dim
        self.project_in = nn.Linear(dim, c)
        self.project_out = nn.Linear(c, dim)
        self.register_buffer("codebook", l2norm(torch.randn(k, c + 1).abs()))
        self.register_buffer("embed_avg", self.codebook.clone())
        self.register_buffer("cluster_size", torch.ones(k))
        self.register_buffer("steps_unused", torch.zeros(k, dtype=torch.int64))
        self.register_buffer("initted", torch.tensor(False))
        # Projected space = gain * project_in(z): the gain, set at initialisation, gives codes
        # their scale, so that the projections' weights stay near unit scale (AdamW steps are
        # absolute: weights of 0.01 would be changed by a third at every step).
        self.register_buffer("gain", torch.ones(()))
        self.restarts = 0  # codes restarted since construction (for progress reports)

    @property
    def codebook_size(self) -> int:
        return self.cfg.codebook_size

    def _project_in(self, z: torch.Tensor) -> torch.Tensor:
        return self.gain * self.project_in(z)

    def _project_out(self, point: torch.Tensor) -> torch.Tensor:
        return self.project_out(point / self.gain)

    def _cache_key(self) -> tuple:
        return tuple(
            (t.data_ptr(), t._version)
            for t in (self.codebook, self.gain, self.project_out.weight, self.project_out.bias)
        )

    def inference_tables(self) -> tuple[CodeSearch, torch.Tensor]:
        """``(search, outputs)``: the exact fast search and every code's output ``(K, dim)``."""
        key = self._cache_key()
        cache = getattr(self, "_tables", None)
        if cache is None or cache[0] != key:
            with torch.no_grad():
                out = self._project_out(self.points(self.codebook)).detach()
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
        """``(project_in(z), anchor)`` (..., code_dim + 1): its direction is what is searched.

        The constant coordinate makes the direction tell ``project_in(z)``'s length as well as
        its direction, so that cosine search can quantise a small residual as small.
        """
        return self._anchored(self._project_in(z))

    def _anchored(self, v: torch.Tensor) -> torch.Tensor:
        return torch.cat([v, v.new_full((*v.shape[:-1], 1), self.cfg.anchor)], dim=-1)

    def points(self, codes: torch.Tensor) -> torch.Tensor:
        """The projected-space points ``(..., code_dim)`` of unit codes (inverse gnomonic)."""
        return self.cfg.anchor * codes[..., :-1] / codes[..., -1:].clamp(min=self.MIN_POLE)

    def indices(self, e: torch.Tensor) -> torch.Tensor:
        return CodeSearch(self.codebook)(e.reshape(-1, e.shape[-1])).reshape(e.shape[:-1])

    def decode_indices(self, idx: torch.Tensor) -> torch.Tensor:
        """Latent-space output ``(..., dim)`` of code indices."""
        if not self.training and not torch.is_grad_enabled():
            return F.embedding(idx, self.inference_tables()[1])
        return self._project_out(self.points(F.embedding(idx, self.codebook)))

    @torch.no_grad()
    def init_from(self, z: torch.Tensor, generator=None) -> None:
        """Projections and codebook from latents ``z`` (..., dim) that this level will quantise.

        ``project_in`` starts as the top ``code_dim`` principal directions of ``z`` (with a
        ``gain`` that gives projected vectors an RMS length of ``RADIUS * anchor``) and
        ``project_out`` as its inverse; the codebook is a spherical k-means of the normalised
        embeddings.
        """
        z = z.reshape(-1, z.shape[-1]).double()
        mean = z.mean(0)
        _, vecs = torch.linalg.eigh((z - mean).T @ (z - mean) / len(z))
        c = self.cfg.code_dim
        top = vecs.flip(1)[:, :c]
        if top.shape[1] < c:  # more code dims than latent dims: the rest start unused
            top = torch.cat([top, top.new_zeros(top.shape[0], c - top.shape[1])], dim=1)
        rms = ((z - mean) @ top).square().sum(1).mean().sqrt().clamp(min=1e-12)
        self.gain.copy_(self.RADIUS * self.cfg.anchor / rms)
        self.project_in.weight.copy_(top.T.float())
        self.project_in.bias.copy_((-top.T @ mean).float())
        self.project_out.weight.copy_(top.float())
        self.project_out.bias.copy_(mean.float())
        e = l2norm(self.embed(z.float()))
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
        """Quantise latents ``z`` (..., dim), this level's input (its residual).

        Returns ``(out, idx, loss, counts)``: ``out`` (..., dim) estimates ``z``; ``loss`` is
        ``|out - sg(z)|^2``, which trains both projections (``project_in`` through a
        straight-through estimator in the projected space) and nothing upstream; ``idx`` (...,)
        int64; ``counts`` per code (None without update). ``update`` defaults to
        ``self.training``: EMA and restarts run only when training.
        """
        update = self.training if update is None else update
        z = z.detach()
        if update and not bool(self.initted):
            self.init_from(z)
        v = self._project_in(z)
        e = l2norm(self._anchored(v))
        idx = self.indices(e.detach())
        point = self.points(F.embedding(idx, self.codebook))
        out = self._project_out(v + (point - v).detach())
        loss = F.mse_loss(out, z)
        counts = self.ema_update(e.detach(), idx) if update else None
        return out, idx, loss, counts
