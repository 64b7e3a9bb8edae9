"""The few collectives the tokenizer needs, no-ops outside ``torch.distributed``.

Quantiser statistics (code counts, EMA sums) are summed over ranks before every EMA update, so all
ranks hold the same codebooks without DDP broadcasting buffers; dead-code restarts draw their
replacements on rank 0 and broadcast them.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

__all__ = [
    "is_distributed",
    "rank",
    "world_size",
    "all_reduce_sum",
    "broadcast",
    "setup",
    "cleanup",
]


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over ranks in place (returns it); identity on one process."""
    if is_distributed():
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def broadcast(t: torch.Tensor, src: int = 0) -> torch.Tensor:
    if is_distributed():
        dist.broadcast(t, src=src)
    return t


def setup(device: str) -> tuple[bool, str]:
    """Join the process group when launched by ``torchrun`` (``WORLD_SIZE > 1``).

    Returns ``(distributed, device)``: NCCL and ``cuda:LOCAL_RANK`` on GPUs, gloo on CPU.
    """
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or is_distributed():
        return is_distributed(), device
    use_cuda = device.startswith("cuda") and torch.cuda.is_available()
    dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    return True, device


def cleanup() -> None:
    if is_distributed():
        dist.destroy_process_group()
