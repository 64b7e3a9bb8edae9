"""Train the RVQ tokenizer: AdamW, linear warmup then cosine decay, checkpoints that resume.

Chunks are normalised once with the source's stats (``schemas/external_v1.md`` section 3) and
minibatches drawn with replacement from the training episodes; the batch of step ``s`` on rank ``r``
comes from ``default_rng([seed, r, s])``, so a resumed run draws what the uninterrupted one would
have.

CPU by default, CUDA when present (``device="auto"``). Under ``torchrun`` with ``WORLD_SIZE > 1``
the process group is set up from the environment, gradients are averaged by DDP and the quantiser
statistics are summed over ranks before every EMA update (:mod:`tokenizer.distributed`), so all
ranks keep identical codebooks; rank 0 writes checkpoints.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from schemas.actions import normalize
from schemas.stats import StatsDocument
from tokenizer import distributed as D
from tokenizer.api import Tokenizer
from tokenizer.checkpoint import (
    has_checkpoint,
    load_model,
    load_optimizer,
    read_config,
    save_checkpoint,
)
from tokenizer.config import (
    ConfigMismatchError,
    ModelConfig,
    TrainConfig,
    config_diff,
    config_to_dict,
    model_config_from_dict,
)
from tokenizer.evaluate import evaluate_rvq
from tokenizer.model import ActionRVQ
from tokenizer.sources import ChunkSet, SourceError, load_source

__all__ = ["TrainResult", "train", "lr_at", "resolve_device"]

ProgressFn = Callable[[int, int, dict], None]


@dataclass
class TrainResult:
    ckpt_dir: Path
    steps: int
    resumed_from: int
    metrics: dict = field(default_factory=dict)  # the last logged training metrics
    val: dict | None = None  # evaluate_rvq on the held-out episodes (or the training data)
    account: dict = field(default_factory=dict)
    # Kept out of training (config.json "held_out_episodes"); a shard folder's validation split.
    held_out_episodes: list[str] = field(default_factory=list)
    split_from: str = ""  # where that split came from (the manifest, folders or assign_split)
    warnings: list[str] = field(default_factory=list)  # for the user: figures that say little


# Held-out figures from fewer chunks or episodes than this say little about unseen motion.
MIN_EVAL_CHUNKS = 100
MIN_EVAL_EPISODES = 2


def eval_warnings(data: ChunkSet) -> list[str]:
    """Why the round-trip figures of a run on ``data`` say little (empty when they are fine)."""
    if not len(data.val):
        return [
            "no held-out chunks: the round-trip figures are on the training chunks, which says "
            "nothing about unseen motion; train on more episodes"
        ]
    held = [e for e in data.val_episodes if len(data.select([e]))]
    if len(data.val) < MIN_EVAL_CHUNKS or len(held) < MIN_EVAL_EPISODES:
        return [
            f"the held-out figures come from {len(data.val)} chunk(s) of {len(held)} episode(s) "
            f"(under {MIN_EVAL_CHUNKS} chunks or {MIN_EVAL_EPISODES} episodes): they say little; "
            "hold out more episodes (--val-fraction, or umi shard --split)"
        ]
    return []


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigMismatchError(f"--device {name}: CUDA is not available here")
    return name


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to ``cfg.lr``, then cosine decay to ``cfg.lr * min_lr_ratio``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    span = max(cfg.steps - cfg.warmup_steps, 1)
    t = min((step - cfg.warmup_steps) / span, 1.0)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def _window_metrics(model: ActionRVQ, counts: torch.Tensor, restarts: list[int]) -> dict:
    c = counts.double()
    p = c / c.sum(dim=1, keepdim=True).clamp(min=1)
    ent = -(p * torch.log(p.clamp(min=1e-12))).sum(dim=1)
    util = (c > 0).double().mean(dim=1)
    return {
        "utilization": util.tolist(),
        "perplexity": torch.exp(ent).tolist(),
        "min_utilization": float(util.min()),
        "dead_restarted": int(sum(restarts)),
    }


def _start(
    out_dir: Path, model_cfg: ModelConfig | None, stats: StatsDocument, resume: bool, device: str
):
    """``(model, doc or None)``: the checkpoint's model when resuming, else a fresh one."""
    if resume and has_checkpoint(out_dir):
        doc = read_config(out_dir)
        if model_cfg is not None:
            diff = config_diff(config_to_dict(model_cfg), doc["model"])
            if diff:
                raise ConfigMismatchError(
                    f"{out_dir}: cannot resume, the checkpoint has another model config "
                    f"(asked != checkpoint): {'; '.join(diff)}; pick another --out or restart"
                )
        if config_diff(stats.to_json(), doc["stats"]):
            raise ConfigMismatchError(
                f"{out_dir}: cannot resume, the checkpoint was trained with other stats.json "
                "(different data); pick another --out or restart"
            )
        model, doc = load_model(out_dir, expected=model_config_from_dict(doc["model"]))
        return model.to(device), doc
    return ActionRVQ(model_cfg or ModelConfig()).to(device), None


def train(
    source: ChunkSet | str | Path,
    out_dir: str | Path,
    model_cfg: ModelConfig | None = None,
    train_cfg: TrainConfig | None = None,
    progress: ProgressFn | None = None,
    resume: bool = True,
    log_every: int = 25,
) -> TrainResult:
    """Train (or resume) a tokenizer on ``source`` into the checkpoint folder ``out_dir``."""
    tcfg = train_cfg or TrainConfig()
    out_dir = Path(out_dir)
    data = (
        source
        if isinstance(source, ChunkSet)
        else load_source(source, tcfg.val_fraction, tcfg.seed)
    )
    distributed, device = D.setup(resolve_device(tcfg.device))
    rank = D.rank()
    if tcfg.threads > 0:
        torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed)
    model, doc = _start(out_dir, model_cfg, data.stats, resume, device)
    cfg = model.cfg
    train_np = normalize(data.train, data.stats.action.to_json())
    if len(train_np) == 0:
        raise SourceError("no training chunks (every episode is in the validation split)")
    x_all = torch.from_numpy(train_np).to(device)

    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for name, p in model.named_parameters():
        if not p.requires_grad:  # fixed at their data initialisation (ModelConfig.train_encoder)
            continue
        (no_decay if p.ndim < 2 or name.endswith("bias") else decay).append(p)
    opt = torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": tcfg.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=tcfg.lr,
        betas=(0.9, 0.99),
    )
    start = 0
    metrics: dict = {}
    if doc is not None:
        load_optimizer(out_dir, opt, doc)
        start = int(doc["progress"]["step"])
        metrics = doc.get("metrics", {}).get("train", {})
    else:
        g = torch.Generator().manual_seed(tcfg.seed)
        pick = torch.randperm(len(x_all), generator=g)[: tcfg.init_chunks].to(device)
        model.init_codebooks(x_all[pick])
    net = model
    if distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            model,
            broadcast_buffers=False,
            device_ids=[device] if device.startswith("cuda") else None,
        )

    levels = model.levels()
    window = torch.zeros(len(levels), cfg.quantizer.codebook_size, device=device)
    restarts = [0] * len(levels)
    model.train()

    def save(step: int, done: bool, val: dict | None = None) -> None:
        if rank != 0:
            return
        save_checkpoint(
            out_dir,
            model,
            data.stats,
            {"step": step, "total_steps": tcfg.steps, "done": done},
            tcfg,
            opt,
            metrics={"train": metrics, **({"val": val} if val else {})},
            held_out_episodes=data.val_episodes,
        )

    t0 = time.perf_counter()
    for step in range(start, tcfg.steps):
        lr = lr_at(step, tcfg)
        for group in opt.param_groups:
            group["lr"] = lr
        rng = np.random.default_rng([tcfg.seed, rank, step])
        idx = torch.from_numpy(rng.integers(0, len(x_all), tcfg.batch_size)).to(device)
        before = [q.restarts for _, _, q in levels]
        out = net(x_all[idx])
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        if tcfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
        opt.step()
        for i, (_, _, q) in enumerate(levels):
            restarts[i] += q.restarts - before[i]
            if out.counts[i] is not None:
                window[i] += out.counts[i]
        last = step + 1 == tcfg.steps
        if (step + 1) % log_every == 0 or last:
            metrics = {
                "step": step + 1,
                "lr": lr,
                "loss": float(out.loss.detach()),
                **{f"loss_{k}": float(v) for k, v in out.losses.items()},
                **_window_metrics(model, window, restarts),
                "chunks_per_s": (step + 1 - start) * tcfg.batch_size / (time.perf_counter() - t0),
            }
            window.zero_()
            restarts = [0] * len(levels)
            if progress and rank == 0:
                progress(step + 1, tcfg.steps, metrics)
        if not last and tcfg.checkpoint_every and (step + 1) % tcfg.checkpoint_every == 0:
            save(step + 1, False)
    model.eval()
    val = None
    if rank == 0:
        held_out = data.val if len(data.val) else data.train
        tok = Tokenizer(model, data.stats, device=device)
        val = evaluate_rvq(tok, held_out, random_strings=100)
        val["split"] = "val" if len(data.val) else "train"
    steps_done = max(start, tcfg.steps)
    save(steps_done, True, val)
    D.cleanup()
    return TrainResult(
        out_dir,
        steps_done,
        start,
        metrics,
        val,
        data.account,
        held_out_episodes=sorted(data.val_episodes),
        split_from=data.split_from,
        warnings=eval_warnings(data),
    )
