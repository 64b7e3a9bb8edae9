"""Helpers of the tokenizer tests (no tests here): smooth synthetic chunks, a tiny config, tiny shards."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from schemas.actions import GRIPPER_DIMS, POS_DIMS, ROT_DIMS, action_chunks
from schemas.poses import make_T
from schemas.shard_manifest import (
    ActionInfo,
    EpisodeEntry,
    ImageInfo,
    Manifest,
    ShardEntry,
    Software,
    SplitInfo,
    write_manifest,
)
from schemas.shard_tar import ShardTarWriter
from schemas.stats import StatsDocument
from tokenizer.config import GroupConfig, ModelConfig, QuantizerConfig


def smooth_track(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random TCP trajectory (n, 4, 4) and gripper widths (n,), 30 Hz."""
    t = np.arange(n) / 30.0
    pos = np.zeros((n, 3))
    rotvec = np.zeros((n, 3))
    for k in range(3):
        for f, a in zip(rng.uniform(0.1, 0.8, 3), rng.uniform(0.02, 0.12, 3), strict=True):
            pos[:, k] += a * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3))
            rotvec[:, k] += 3 * a * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3))
    width = 0.044 + 0.04 * np.sin(2 * np.pi * rng.uniform(0.1, 0.5) * t)
    return make_T(Rotation.from_rotvec(rotvec).as_matrix(), pos), width


def synthetic_chunks(n_frames: int = 400, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    Tr, wr = smooth_track(n_frames, rng)
    Tl, wl = smooth_track(n_frames, rng)
    return action_chunks(Tr, wr, Tl, wl, np.arange(n_frames - 25))


def tiny_config(codebook_size: int = 64) -> ModelConfig:
    """RDT2's layout (27 tokens) with small widths and codebooks, for fast tests."""
    return ModelConfig(
        latent_dim=16,
        groups=(
            GroupConfig("position", POS_DIMS, depth=6, loss="mse", hidden=24),
            GroupConfig("rotation", ROT_DIMS, depth=2, loss="geodesic", hidden=16),
            GroupConfig("gripper", GRIPPER_DIMS, depth=1, loss="mse", hidden=8),
        ),
        quantizer=QuantizerConfig(codebook_size=codebook_size, code_dim=4, dead_after_steps=16),
    )


def _jpeg() -> bytes:
    ok, buf = cv2.imencode(".jpg", np.zeros((384, 768, 3), np.uint8))
    assert ok
    return buf.tobytes()


def _npy(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


def write_shards(root: Path, episodes: dict[str, np.ndarray], per_shard: int = 40) -> Path:
    """A tiny shard folder (format v1 members, stats.json, manifest.json) of raw chunks."""
    root.mkdir(parents=True, exist_ok=True)
    samples = [(ep, i, c) for ep, chunks in episodes.items() for i, c in enumerate(chunks)]
    jpeg = _jpeg()
    shards = []
    for s in range(0, len(samples), per_shard):
        name = f"shard-{s // per_shard:06d}.tar"
        with open(root / name, "wb") as f:
            w = ShardTarWriter(f)  # what the shard stage writes: fixed headers and member order
            for ep, i, c in samples[s : s + per_shard]:
                meta = {
                    "sub_task_instruction_key": f"{ep}/s0",
                    "episode": ep,
                    "frame": i,
                    "session": "sess-1",
                    "step_id": "s0",
                    "t_ns": 1000 + i,
                    "schema_version": "1.0",
                }
                w.write(
                    {
                        "__key__": f"{ep}_{i:06d}",
                        "image.jpg": jpeg,
                        "action.npy": _npy(c.astype(np.float32)),
                        "meta.json": json.dumps(meta).encode(),
                    }
                )
            w.close()
        data = (root / name).read_bytes()
        shards.append(
            ShardEntry(
                name=name,
                samples=len(samples[s : s + per_shard]),
                bytes=len(data),
                sha256="sha256:" + hashlib.sha256(data).hexdigest(),
                split="train",
            )
        )
    eps = sorted(episodes)
    train_eps = eps[:-1] if len(eps) > 1 else eps
    val_eps = [e for e in eps if e not in train_eps]
    stats = StatsDocument.of_chunks(np.concatenate([episodes[e] for e in train_eps]), train_eps)
    (root / "stats.json").write_text(json.dumps(stats.to_json()))
    # All shards sit at the top (unlike `umi shard`'s val/): the manifest's split is what counts.
    n = {e: len(episodes[e]) for e in eps}
    manifest = Manifest(
        software=Software(version="test"),
        created_at_utc="2025-01-01T00:00:00Z",
        num_samples=len(samples),
        shards=tuple(shards),
        splits={
            "train": SplitInfo(".", tuple(train_eps), len(shards), sum(n[e] for e in train_eps)),
            "val": SplitInfo("val", tuple(val_eps), 0, sum(n[e] for e in val_eps)),
        },
        episodes=tuple(
            EpisodeEntry(
                episode=e,
                session="sess-1",
                file=f"{e}.mcap",
                sha256="sha256:" + "0" * 64,
                labels_sha256=None,
                frames=n[e] + 24,
                samples=n[e],
                arms=("right", "left"),
                split="train" if e in train_eps else "val",
                dropped={"chunk_past_end": 24},
            )
            for e in eps
        ),
        dropped={"chunk_past_end": 24 * len(eps)},
        image=ImageInfo(shape=(384, 768, 3), side_order=("left", "right"), jpeg_quality=90),
        action=ActionInfo(shape=(24, 20), fps=30, relative=True),
    )
    write_manifest(root / "manifest.json", manifest)
    return root
