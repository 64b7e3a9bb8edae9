"""The Python API: raw action chunks <-> RVQ tokens <-> VLM token ids.

```python
from tokenizer import Tokenizer, to_vlm_ids, from_vlm_ids
tok = Tokenizer.load("runs/tokenizer")          # a checkpoint folder (train or export output)
tokens = tok.encode(chunks)                     # (N, 24, 20) float -> (N, 27) int16, 0..1023
chunks_hat = tok.decode(tokens)                 # (N, 27) ints -> (N, 24, 20) float32
ids = to_vlm_ids(tokens, vocab_size=151936)     # vocab_size - 1 - token: the last 1024 ids
```

Chunks are raw RDT2 actions (``schemas.actions``); the tokenizer normalises them with the stats it
was trained with (``schemas/external_v1.md`` section 3). Decoded rot6d values are re-orthonormalised
(Gram-Schmidt), so decoded chunks are valid actions. Batched, under ``torch.inference_mode``.

Out-of-range chunks are never encoded silently. A chunk that leaves the trained position / gripper
bounds (``schemas.action_bounds.chunk_range``: the stats' min/max widened by
``RANGE_MARGIN_FRACTION`` of each dim's range) is clamped into them before encoding and flagged:
:meth:`Tokenizer.encode_checked` returns the per-chunk flags with the tokens; :meth:`Tokenizer.encode`
warns (:class:`OutOfRangeWarning`) with the count and fraction. ``out_of_range="error"`` refuses
such chunks instead, ``"keep"`` encodes them unclamped (flagged all the same).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from schemas.action_bounds import RANGE_MARGIN_FRACTION, RangeCheck, chunk_range, dim_name
from schemas.actions import normalizer_scale_offset
from schemas.errors import UserError
from schemas.stats import StatsDocument
from tokenizer.checkpoint import checkpoint_sha256, config_stats, load_model
from tokenizer.config import ModelConfig
from tokenizer.geometry import orthonormalize_rot6d
from tokenizer.model import ActionRVQ

__all__ = [
    "Tokenizer",
    "TokenError",
    "Encoded",
    "OutOfRange",
    "OutOfRangeWarning",
    "to_vlm_ids",
    "from_vlm_ids",
]

# What encoding does with a chunk outside the trained bounds (module docstring).
OutOfRange = Literal["clamp", "error", "keep"]


class TokenError(UserError, ValueError):
    """Chunks or tokens that the tokenizer cannot take; the message says which and where."""


class OutOfRangeWarning(UserWarning):
    """Some chunks left the tokenizer's trained bounds (clamped or kept, as asked)."""


@dataclass(frozen=True)
class Encoded:
    """Tokens of chunks and, per chunk, whether it lay inside the trained bounds."""

    tokens: np.ndarray  # (N, 27) int16
    range: RangeCheck  # per chunk and dim; range.in_range (N,) bool
    action: OutOfRange  # what was done with the chunks outside

    @property
    def in_range(self) -> np.ndarray:
        return self.range.in_range

    @property
    def out_of_range(self) -> int:
        return self.range.out_of_range

    @property
    def fraction_out(self) -> float:
        return self.range.fraction_out


_DONE = {"clamp": "clamped into them", "keep": "encoded unclamped", "error": "refused"}


def out_of_range_message(check: RangeCheck, what: str = "chunk(s)") -> str:
    """``"3 of 40 chunk(s) (7.5 %) ... e.g. chunk 4 in right.pos.x"``: for warnings and errors."""
    n = len(check.outside)
    first = int(np.flatnonzero(~check.in_range)[0])
    dim = dim_name(int(np.flatnonzero(check.outside[first])[0]))
    return (
        f"{check.out_of_range} of {n} {what} ({100 * check.fraction_out:.1f} %) lie outside the "
        f"tokenizer's training bounds (margin {100 * check.margin_fraction:g} % of each dim's "
        f"range), e.g. chunk {first} in {dim}"
    )


def _first_bad(mask: np.ndarray) -> str:
    idx = np.argwhere(mask)[0]
    return "[" + ", ".join(str(int(i)) for i in idx) + "]"


class Tokenizer:
    def __init__(
        self,
        model: ActionRVQ,
        stats: StatsDocument,
        checkpoint_id: str | None = None,
        device: str = "cpu",
        batch_size: int = 8192,
    ):
        self.model = model.to(device).eval()
        self.cfg: ModelConfig = model.cfg
        self.stats = stats
        self.checkpoint_id = checkpoint_id
        self.device = device
        self.batch_size = batch_size
        scale, offset = normalizer_scale_offset(stats.action.to_json())
        self._scale = torch.tensor(scale, dtype=torch.float32, device=device)
        self._offset = torch.tensor(offset, dtype=torch.float32, device=device)
        self._rot_pairs = [
            list(g.dims[i : i + 6])
            for g in self.cfg.groups
            if g.loss == "geodesic"
            for i in range(0, len(g.dims), 6)
        ]

    @classmethod
    def load(
        cls, ckpt_dir: str | Path, device: str = "cpu", expected: ModelConfig | None = None
    ) -> Tokenizer:
        model, doc = load_model(ckpt_dir, expected=expected, device=device)
        stats = config_stats(ckpt_dir, doc)
        return cls(model, stats, checkpoint_sha256(ckpt_dir), device=device)

    @property
    def num_tokens(self) -> int:
        return self.cfg.num_tokens

    @property
    def codebook_size(self) -> int:
        return self.cfg.quantizer.codebook_size

    def _check_chunks(self, chunks: np.ndarray) -> tuple[np.ndarray, bool]:
        a = np.asarray(chunks)
        shape = (self.cfg.chunk_steps, self.cfg.action_dim)
        single = a.ndim == 2
        if single:
            a = a[None]
        if a.ndim != 3 or a.shape[1:] != shape:
            raise TokenError(f"chunks must be {shape} or (N, *{shape}), got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise TokenError(f"chunks must be floating point, got {a.dtype}")
        bad = ~np.isfinite(a)
        if bad.any():
            raise TokenError(
                f"chunks hold {int(bad.sum())} non-finite value(s), first at "
                f"[chunk, step, dim] = {_first_bad(bad)}"
            )
        return a.astype(np.float32, copy=False), single

    def _check_tokens(self, tokens: np.ndarray, depth: int | None) -> tuple[np.ndarray, bool]:
        t = np.asarray(tokens)
        single = t.ndim == 1
        if single:
            t = t[None]
        if t.ndim != 2 or t.shape[1] != self.num_tokens:
            raise TokenError(
                f"tokens must be ({self.num_tokens},) or (N, {self.num_tokens}), got {t.shape}"
            )
        if not np.issubdtype(t.dtype, np.integer):
            raise TokenError(f"tokens must be integers, got {t.dtype}")
        bad = (t < 0) | (t >= self.codebook_size)
        if bad.any():
            raise TokenError(
                f"{int(bad.sum())} token(s) outside 0..{self.codebook_size - 1}, first at "
                f"[chunk, token] = {_first_bad(bad)} (value {int(t[tuple(np.argwhere(bad)[0])])})"
            )
        if depth is not None and depth < 1:
            raise TokenError(f"depth must be >= 1, got {depth}")
        return t.astype(np.int64), single

    def range_check(
        self, chunks: np.ndarray, margin_fraction: float = RANGE_MARGIN_FRACTION
    ) -> RangeCheck:
        """Which raw chunks ``(N, 24, 20)`` lie outside this tokenizer's training bounds."""
        a, _ = self._check_chunks(chunks)
        return chunk_range(a, self.stats, margin_fraction)

    def encode_checked(
        self,
        chunks: np.ndarray,
        out_of_range: OutOfRange = "clamp",
        margin_fraction: float = RANGE_MARGIN_FRACTION,
    ) -> Encoded:
        """Raw chunks ``(N, 24, 20)`` -> :class:`Encoded`: tokens and per-chunk range flags.

        ``out_of_range``: ``"clamp"`` (into the allowed range, then encode), ``"error"``
        (:class:`TokenError` naming the first such chunk and dim) or ``"keep"`` (encode as is).
        """
        if out_of_range not in ("clamp", "error", "keep"):
            raise TokenError(f"out_of_range must be clamp, error or keep, got {out_of_range!r}")
        a, single = self._check_chunks(chunks)
        check = chunk_range(a, self.stats, margin_fraction)
        if check.out_of_range and out_of_range == "error":
            raise TokenError(out_of_range_message(check))
        if check.out_of_range and out_of_range == "clamp":
            a = check.clamp(a)
        tokens = self._encode(a)
        return Encoded(tokens[0] if single else tokens, check, out_of_range)

    def encode(self, chunks: np.ndarray, out_of_range: OutOfRange = "clamp") -> np.ndarray:
        """Raw chunks ``(N, 24, 20)`` (or one ``(24, 20)``) -> tokens ``(N, 27)`` int16.

        Chunks outside the training bounds are clamped (``out_of_range``, as
        :meth:`encode_checked`) and an :class:`OutOfRangeWarning` says how many.
        """
        enc = self.encode_checked(chunks, out_of_range)
        if enc.out_of_range:
            warnings.warn(
                f"{out_of_range_message(enc.range)}: {_DONE[out_of_range]}", OutOfRangeWarning, 2
            )
        return enc.tokens

    @torch.inference_mode()
    def _encode(self, a: np.ndarray) -> np.ndarray:
        out = np.empty((a.shape[0], self.num_tokens), dtype=np.int16)
        for s in range(0, a.shape[0], self.batch_size):
            x = torch.from_numpy(a[s : s + self.batch_size]).to(self.device)
            x = x * self._scale + self._offset
            out[s : s + self.batch_size] = self.model.encode(x).cpu().numpy()
        return out

    @torch.inference_mode()
    def decode(self, tokens: np.ndarray, depth: int | None = None) -> np.ndarray:
        """Tokens ``(N, 27)`` -> raw chunks ``(N, 24, 20)`` float32.

        ``depth`` decodes with the first ``depth`` residual levels of each group only.
        """
        t, single = self._check_tokens(tokens, depth)
        out = np.empty((t.shape[0], self.cfg.chunk_steps, self.cfg.action_dim), np.float32)
        for s in range(0, t.shape[0], self.batch_size):
            y = self.model.decode(
                torch.from_numpy(t[s : s + self.batch_size]).to(self.device), depth
            )
            y = (y - self._offset) / self._scale
            for dims in self._rot_pairs:
                y[..., dims] = orthonormalize_rot6d(y[..., dims])
            out[s : s + self.batch_size] = y.cpu().numpy()
        return out[0] if single else out


def _check_vocab(vocab_size: int, codebook_size: int) -> None:
    if vocab_size < codebook_size:
        raise TokenError(f"vocab_size {vocab_size} is smaller than the codebook ({codebook_size})")


def to_vlm_ids(tokens: np.ndarray, vocab_size: int, codebook_size: int = 1024) -> np.ndarray:
    """RVQ tokens -> VLM ids ``vocab_size - 1 - token`` (the vocabulary's last ids), int64."""
    _check_vocab(vocab_size, codebook_size)
    t = np.asarray(tokens)
    if not np.issubdtype(t.dtype, np.integer):
        raise TokenError(f"tokens must be integers, got {t.dtype}")
    bad = (t < 0) | (t >= codebook_size)
    if bad.any():
        raise TokenError(f"token(s) outside 0..{codebook_size - 1}, first at {_first_bad(bad)}")
    return vocab_size - 1 - t.astype(np.int64)


def from_vlm_ids(ids: np.ndarray, vocab_size: int, codebook_size: int = 1024) -> np.ndarray:
    """Inverse of :func:`to_vlm_ids`; ids outside the last ``codebook_size`` are refused. int16."""
    _check_vocab(vocab_size, codebook_size)
    i = np.asarray(ids)
    if not np.issubdtype(i.dtype, np.integer):
        raise TokenError(f"ids must be integers, got {i.dtype}")
    bad = (i < vocab_size - codebook_size) | (i >= vocab_size)
    if bad.any():
        raise TokenError(
            f"id(s) outside the action range {vocab_size - codebook_size}..{vocab_size - 1}, "
            f"first at {_first_bad(bad)}"
        )
    return (vocab_size - 1 - i.astype(np.int64)).astype(np.int16)
