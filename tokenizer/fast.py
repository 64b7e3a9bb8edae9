"""FAST (Pertsch et al. 2025) action tokenizer, as ``schemas/external_v1.md`` section 6 describes it.

Per chunk ``(T, D)``: normalise every dim so the training q01 / q99 map to -1 / +1; DCT-II along
time per dim (``scipy.fft.dct(axis=0, norm="ortho")``); multiply by ``scale`` and round; flatten
row-major (all DC terms first); shift by the training minimum and map each integer to a character;
byte-pair encode with an HF ``tokenizers`` BPE trained through the ``ByteLevelBPETokenizer`` path
(``BpeTrainer(vocab_size, min_frequency=2, initial_alphabet=[chr(i) ...])``,
``train_from_iterator``). Decoding reverses it; a token sequence whose text is not ``T * D``
characters does not decode and counts as a failure (FAST's reference returns zeros there).

As in the reference, ``fit`` refuses a scale whose integer range does not fit the vocabulary;
``vocab_size=None`` sizes the vocabulary to fit (range + 1 + 1024 merges) for the scale sweeps of
the benchmark, which then report the bits per token that vocabulary costs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.fft import dct, idct
from tokenizers import ByteLevelBPETokenizer
from tokenizers.trainers import BpeTrainer

from tokenizer.quantile import QuantileNormalizer

__all__ = ["FastTokenizer"]


@dataclass
class FastTokenizer:
    scale: float
    min_token: int
    vocab_size: int
    normalizer: QuantileNormalizer
    bpe: ByteLevelBPETokenizer
    time_horizon: int
    action_dim: int
    # Distinct DCT integers of the training chunks (the BPE alphabet): chunks beyond them, at
    # either end, are clipped into it (chr() of a larger value is no trained symbol, and past
    # U+D7FF not even a string BPE can take).
    alphabet_size: int = 0

    @classmethod
    def fit(
        cls, chunks: np.ndarray, scale: float = 10.0, vocab_size: int | None = 1024
    ) -> FastTokenizer:
        chunks = np.asarray(chunks, dtype=np.float64)
        n, t, d = chunks.shape
        norm = QuantileNormalizer.fit(chunks)
        coeff = np.around(dct(norm(chunks), axis=1, norm="ortho") * scale).reshape(n, -1)
        lo, hi = int(coeff.min()), int(coeff.max())
        needed = hi - lo + 1
        if vocab_size is None:
            vocab_size = needed + 1024
        if needed > vocab_size:
            raise ValueError(
                f"FAST scale {scale}: {needed} distinct DCT integers do not fit vocab_size "
                f"{vocab_size}; lower the scale or raise the vocabulary"
            )
        strings = ["".join(map(chr, (row - lo).astype(int))) for row in coeff]
        trainer = BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=2,
            show_progress=False,
            special_tokens=[],
            initial_alphabet=[chr(i) for i in range(needed)],
            max_token_length=10000,
        )
        bpe = ByteLevelBPETokenizer()
        bpe._tokenizer.train_from_iterator(strings, trainer=trainer)
        return cls(scale, lo, vocab_size, norm, bpe, t, d, needed)

    def _strings(self, chunks: np.ndarray) -> list[str]:
        coeff = np.around(dct(self.normalizer(chunks), axis=1, norm="ortho") * self.scale)
        coeff = coeff.reshape(len(chunks), -1) - self.min_token
        top = self.alphabet_size - 1 if self.alphabet_size else None
        coeff = np.clip(coeff, 0, top).astype(int)
        return ["".join(map(chr, row)) for row in coeff]

    def encode(self, chunks: np.ndarray) -> list[list[int]]:
        """Raw chunks ``(N, T, D)`` -> one variable-length token list per chunk."""
        chunks = np.asarray(chunks, dtype=np.float64)
        return [e.ids for e in self.bpe.encode_batch(self._strings(chunks))]

    def decode(self, tokens: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
        """Token lists -> ``(chunks (N, T, D) float32, failed (N,) bool)``; failures are zeros."""
        t, d = self.time_horizon, self.action_dim
        texts = self.bpe.decode_batch([list(map(int, x)) for x in tokens])
        coeff = np.zeros((len(texts), t * d))
        failed = np.zeros(len(texts), dtype=bool)
        for i, text in enumerate(texts):
            if len(text) != t * d:
                failed[i] = True
                continue
            coeff[i] = np.fromiter(map(ord, text), dtype=np.float64, count=t * d) + self.min_token
        x = idct(coeff.reshape(-1, t, d) / self.scale, axis=1, norm="ortho")
        out = self.normalizer.inverse(x).astype(np.float32)
        out[failed] = 0.0
        return out, failed
