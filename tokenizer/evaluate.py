"""Evaluate a trained RVQ tokenizer on raw chunks: errors per depth prefix, codebook usage."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.actions import ARMS
from tokenizer.api import Tokenizer
from tokenizer.checkpoint import CONFIG_FILE, read_config
from tokenizer.metrics import chunk_errors, code_usage, summarize_errors
from tokenizer.model import token_layout
from tokenizer.sources import ChunkSet, load_source

__all__ = ["evaluate_rvq", "level_usage", "decode_failures", "eval_source"]


def eval_source(ckpt_dir: str | Path, source: str | Path) -> tuple[ChunkSet, str]:
    """``source``'s chunks split for evaluating checkpoint ``ckpt_dir``, and a note for the user
    ("" when there is nothing to say).

    A shard folder keeps its own split. Episodes are split by the checkpoint's
    ``held_out_episodes`` (config.json), so its validation chunks are ones it never trained on;
    a checkpoint from before those were recorded falls back to ``schemas.split.assign_split``
    with the ``val_fraction`` and ``seed`` it was trained with, and the note says so.
    """
    doc = read_config(ckpt_dir)
    held_out = doc.get("held_out_episodes")
    if held_out is not None:
        return load_source(source, held_out=[str(e) for e in held_out]), ""
    train = doc.get("train") or {}
    val_fraction, seed = float(train.get("val_fraction", 0.1)), int(train.get("seed", 0))
    data = load_source(source, val_fraction, seed)
    note = (
        f"{Path(ckpt_dir) / CONFIG_FILE} records no held_out_episodes (an older checkpoint): "
        f"episodes split by assign_split(val_fraction={val_fraction}, seed={seed}), which may "
        "not be the split it was trained with"
        if data.account.get("source") == "episodes"
        else ""
    )
    return data, note


def level_usage(tok: Tokenizer, tokens: np.ndarray) -> list[dict]:
    """Utilisation and perplexity of every (group, depth) level over ``tokens`` (N, 27)."""
    layout = token_layout(tok.cfg)
    out = []
    for g in tok.cfg.groups:
        for d in range(g.depth):
            cols = [t["index"] for t in layout if t["group"] == g.name and t["depth"] == d]
            out.append(
                {"group": g.name, "depth": d, **code_usage(tokens[:, cols], tok.codebook_size)}
            )
    return out


def decode_failures(tok: Tokenizer, chunks: np.ndarray) -> int:
    """Decoded chunks that are not valid actions (non-finite values)."""
    return int((~np.isfinite(chunks).all(axis=tuple(range(1, chunks.ndim)))).sum())


def evaluate_rvq(
    tok: Tokenizer,
    chunks: np.ndarray,
    depths: list[int] | None = None,
    arms=ARMS,
    random_strings: int = 1000,
    seed: int = 0,
) -> dict:
    """Round-trip ``chunks`` at every depth prefix (default 1..max depth) and report.

    Chunks outside the training bounds are clamped before encoding (``Tokenizer.encode_checked``)
    and scored against their unclamped selves. Returns ``{"num_chunks", "out_of_range",
    "out_of_range_fraction", "prefixes": [{"depth", "tokens", "bits", errors...}], "levels":
    [usage per level], "min_utilization", "decode_failures", "random_decode_failures"}``.
    """
    enc = tok.encode_checked(chunks)  # out-of-range chunks clamped, as shards get them
    tokens = enc.tokens
    depths = depths or list(range(1, tok.cfg.max_depth + 1))
    bits_per_token = float(np.log2(tok.codebook_size))
    prefixes = []
    failures = 0
    for d in depths:
        recon = tok.decode(tokens, depth=d)
        n_tok = tok.cfg.num_latents * sum(min(d, g.depth) for g in tok.cfg.groups)
        failures += decode_failures(tok, recon)
        prefixes.append(
            {
                "depth": d,
                "tokens": n_tok,
                "bits": n_tok * bits_per_token,
                **summarize_errors(chunk_errors(chunks, recon, arms)),
            }
        )
    levels = level_usage(tok, tokens)
    rng = np.random.default_rng(seed)
    rand = rng.integers(0, tok.codebook_size, (random_strings, tok.num_tokens))
    return {
        "num_chunks": int(len(chunks)),
        "out_of_range": enc.out_of_range,
        "out_of_range_fraction": enc.fraction_out,
        "prefixes": prefixes,
        "levels": levels,
        "min_utilization": min(lv["utilization"] for lv in levels),
        "decode_failures": failures,
        "random_decode_failures": decode_failures(tok, tok.decode(rand)),
    }
