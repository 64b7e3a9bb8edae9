"""Temporal convolutions on channels-last ``(batch, time, channels)`` tensors, as matmuls.

A chunk has only 24 steps, so gathering each output's input window and doing one GEMM is much
faster on CPU than ``nn.Conv1d`` / ``nn.ConvTranspose1d`` (no layout transposes, large matrices).

- :class:`TimeConv`: kernel 3, stride 1, padding 1 (same length).
- :class:`DownConv`: kernel 4, stride 2, padding 1 (halves the length), like ``Conv1d(k=4, s=2,
  p=1)``.
- :class:`UpConv`: the mirror, a stride-2 transposed convolution written as a sub-pixel
  convolution: each input step and its two neighbours produce two output steps. It contains
  ``ConvTranspose1d(k=4, s=2, p=1)`` as a special case (output ``2m`` from ``x[m-1], x[m]``,
  ``2m+1`` from ``x[m], x[m+1]``) and learns the full 3-tap window for both phases.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TimeConv", "DownConv", "UpConv"]


def _pad_time(x: torch.Tensor, before: int, after: int) -> torch.Tensor:
    return F.pad(x, (0, 0, before, after))


class TimeConv(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.proj = nn.Linear(3 * c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = x.shape[1]
        xp = _pad_time(x, 1, 1)
        return self.proj(torch.cat([xp[:, 0:t], xp[:, 1 : t + 1], xp[:, 2 : t + 2]], dim=-1))


class DownConv(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.proj = nn.Linear(4 * c_in, c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        if t % 2:
            raise ValueError(f"DownConv needs an even length, got {t}")
        xp = _pad_time(x, 1, 1)
        # Output m sees padded steps 2m .. 2m+3: pairs (2m, 2m+1) and (2m+2, 2m+3).
        lo = xp[:, :t].reshape(b, t // 2, 2 * c)
        hi = xp[:, 2 : t + 2].reshape(b, t // 2, 2 * c)
        return self.proj(torch.cat([lo, hi], dim=-1))


class UpConv(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.c_out = c_out
        self.proj = nn.Linear(3 * c_in, 2 * c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        xp = _pad_time(x, 1, 1)
        y = self.proj(torch.cat([xp[:, 0:t], xp[:, 1 : t + 1], xp[:, 2 : t + 2]], dim=-1))
        return y.reshape(b, 2 * t, self.c_out)  # (m, phase) -> step 2m + phase
