"""Per-dim quantile normalisation of the baselines: training q01 / q99 -> -1 / +1, every dim.

FAST and uniform binning (RT-2 / OpenVLA) normalise all dims this way, rotation included; the RVQ
tokenizer uses the min/max position and gripper normaliser of ``schemas/external_v1.md`` section 3 instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["QuantileNormalizer"]


@dataclass(frozen=True)
class QuantileNormalizer:
    q01: np.ndarray  # (D,)
    q99: np.ndarray  # (D,)

    @classmethod
    def fit(cls, chunks: np.ndarray, eps: float = 1e-6) -> QuantileNormalizer:
        x = np.asarray(chunks, dtype=np.float64).reshape(-1, np.shape(chunks)[-1])
        lo, hi = np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0)
        flat = hi - lo < eps  # a constant dim (absent arm) maps to 0 +- its deviation
        return cls(np.where(flat, lo - 1.0, lo), np.where(flat, lo + 1.0, hi))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return 2 * (np.asarray(x, dtype=np.float64) - self.q01) / (self.q99 - self.q01) - 1

    def inverse(self, y: np.ndarray) -> np.ndarray:
        return (np.asarray(y, dtype=np.float64) + 1) / 2 * (self.q99 - self.q01) + self.q01
