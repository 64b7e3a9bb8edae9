"""The demo step: train a small tokenizer for a few hundred steps, then tokenize the demo shards."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from schemas.atomic import write_text_atomic
from tokenizer.config import TrainConfig
from tokenizer.encode_shards import encode_shards
from tokenizer.sources import load_source
from tokenizer.train import train

__all__ = ["demo_tokenizer"]


def demo_tokenizer(
    source: str | Path,
    out_dir: str | Path,
    shards_dir: str | Path | None = None,
    steps: int = 300,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Train on ``source`` (shards or episodes) into ``out_dir`` and, given ``shards_dir``, encode it.

    Writes ``out_dir/summary.json`` (training and validation figures, encode account) and returns it.
    """
    out_dir = Path(out_dir)
    tcfg = TrainConfig(steps=steps, warmup_steps=min(50, steps // 5), checkpoint_every=0)
    data = load_source(source, tcfg.val_fraction, tcfg.seed)

    def on_step(step: int, total: int, metrics: dict) -> None:
        if progress:
            progress("train tokenizer", step, total)

    result = train(data, out_dir, train_cfg=tcfg, progress=on_step)
    summary = {
        "checkpoint": str(out_dir),
        "steps": result.steps,
        "account": result.account,
        "train": result.metrics,
        "val": result.val,
    }
    if shards_dir is not None:
        # The demo's tokenizer learns from the training split only; its validation episodes may
        # step outside those bounds: encoded clamped and counted, never refused.
        rep = encode_shards(shards_dir, out_dir, progress=progress, allow_out_of_range=True)
        summary["encode"] = {
            "shards": rep.shards,
            "written": rep.written,
            "skipped": rep.skipped,
            "samples": rep.samples,
            "checkpoint_sha256": rep.checkpoint_sha256,
            "failed": [{"shard": f.shard, "error": f.error} for f in rep.failed],
            "out_of_range_samples": rep.out_of_range,
        }
    write_text_atomic(out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary
