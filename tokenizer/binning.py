"""Uniform binning (RT-2 / OpenVLA): q01/q99-normalise, clip to [-1, 1], ``bins`` bins per value.

``T x D`` tokens per chunk (480 for RDT2's chunks); decoding maps each bin to its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tokenizer.quantile import QuantileNormalizer

__all__ = ["UniformBinning"]


@dataclass
class UniformBinning:
    bins: int
    normalizer: QuantileNormalizer

    @classmethod
    def fit(cls, chunks: np.ndarray, bins: int = 256) -> UniformBinning:
        if bins < 2:
            raise ValueError(f"bins must be >= 2, got {bins}")
        return cls(bins, QuantileNormalizer.fit(chunks))

    def encode(self, chunks: np.ndarray) -> np.ndarray:
        """Raw chunks ``(N, T, D)`` -> ``(N, T * D)`` int bins, row-major."""
        y = np.clip(self.normalizer(chunks), -1.0, 1.0)
        b = np.minimum(((y + 1) / 2 * self.bins).astype(np.int64), self.bins - 1)
        return b.reshape(len(b), -1)

    def decode(self, tokens: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        t = np.asarray(tokens)
        if t.ndim != 2 or t.shape[1] != shape[0] * shape[1]:
            raise ValueError(f"tokens must be (N, {shape[0] * shape[1]}), got {t.shape}")
        if (t < 0).any() or (t >= self.bins).any():
            raise ValueError(f"bin indices must be in 0..{self.bins - 1}")
        y = (t.reshape(len(t), *shape) + 0.5) / self.bins * 2 - 1
        return self.normalizer.inverse(y).astype(np.float32)
