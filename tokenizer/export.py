"""Export a trained checkpoint as a standalone inference folder.

```
OUT/
  model.safetensors   the weights and codebooks (no optimizer state)
  config.json         model config, stats, token layout, metrics (progress "done")
  README.md           how to load it and the token layout, generated from the config
```

The folder is itself a checkpoint that :meth:`tokenizer.Tokenizer.load` reads; its checkpoint id
equals the source's (same weights, model config and stats).
"""

from __future__ import annotations

import json
from pathlib import Path

from schemas.atomic import write_text_atomic
from tokenizer.checkpoint import checkpoint_sha256, config_stats, load_model, save_checkpoint

__all__ = ["export_checkpoint"]


def _readme(doc: dict, ck: str) -> str:
    m = doc["model"]
    n = m["chunk_steps"] // 2 ** m["num_downsamples"]
    lines = [
        "# RVQ action tokenizer (umi-pipeline)",
        "",
        f"Checkpoint id: `{ck}`",
        "",
        "```python",
        "from tokenizer import Tokenizer, to_vlm_ids",
        'tok = Tokenizer.load("THIS_FOLDER")',
        "tokens = tok.encode(chunks)   # raw (N, 24, 20) RDT2 actions -> (N, "
        f"{doc['num_tokens']}) int16",
        "chunks = tok.decode(tokens)   # -> (N, 24, 20) float32",
        "ids = to_vlm_ids(tokens, vocab_size)  # vocab_size - 1 - token",
        "```",
        "",
        f"Chunks: {m['chunk_steps']} steps x {m['action_dim']} dims (right arm 0-9, left 10-19; "
        "position 3 m, rot6d 6, gripper width 1 m), normalised inside with `stats` of config.json "
        "(position and gripper min/max -> [-1, 1], rotation identity).",
        "",
        f"{doc['num_tokens']} tokens per chunk, values 0..{doc['codebook_size'] - 1}, {n} latents "
        "per group; groups in order, within a group latent-major then residual depth:",
        "",
        "| tokens | group | dims | depth |",
        "|---|---|---|---|",
    ]
    start = 0
    for g in m["groups"]:
        k = n * g["depth"]
        lines.append(
            f"| {start}..{start + k - 1} | {g['name']} | {', '.join(map(str, g['dims']))} | "
            f"{g['depth']} |"
        )
        start += k
    lines += ["", "Per-token layout: `token_layout` in config.json.", ""]
    return "\n".join(lines)


def export_checkpoint(ckpt_dir: str | Path, out_dir: str | Path) -> Path:
    ckpt_dir, out_dir = Path(ckpt_dir), Path(out_dir)
    model, doc = load_model(ckpt_dir)
    progress = dict(doc.get("progress") or {})
    save_checkpoint(
        out_dir,
        model,
        config_stats(ckpt_dir, doc),
        progress,
        metrics=doc.get("metrics"),
        held_out_episodes=doc.get("held_out_episodes"),
    )
    ck = checkpoint_sha256(out_dir)
    if ck != checkpoint_sha256(ckpt_dir):
        raise RuntimeError(f"{out_dir}: exported checkpoint id differs from {ckpt_dir}")
    write_text_atomic(
        out_dir / "README.md", _readme(json.loads((out_dir / "config.json").read_text()), ck)
    )
    return out_dir
