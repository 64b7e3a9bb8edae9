"""Every number of the RVQ tokenizer, as dataclasses that round-trip through JSON.

The defaults are RDT2's layout (``schemas/external_v1.md`` section 5): three groups (position 6
dims, rotation 12, gripper 2), 24 steps -> 3 latents per group, residual depths 6 / 2 / 1, K = 1024
codes per level, so 3 x (6 + 2 + 1) = 27 tokens per chunk, ordered position, rotation, gripper and,
within a group, latent-major then depth.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from schemas.actions import ACTION_DIM, CHUNK_STEPS, GRIPPER_DIMS, POS_DIMS, ROT_DIMS
from schemas.errors import UserError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = [
    "GroupConfig",
    "QuantizerConfig",
    "ModelConfig",
    "TrainConfig",
    "ConfigMismatchError",
    "default_groups",
    "config_to_dict",
    "model_config_from_dict",
    "train_config_from_dict",
    "config_diff",
]


class ConfigMismatchError(UserError, ValueError):
    """A checkpoint or a config that does not match the one expected; the message lists fields."""


@dataclass(frozen=True)
class GroupConfig:
    """One VQ-VAE: which action dims it sees, its residual depth, loss and encoder width."""

    name: str
    dims: tuple[int, ...]
    depth: int
    loss: str  # "mse" (normalised space) or "geodesic" (rot6d pairs, angle / pi)
    hidden: int = 64
    # Encoder widths per time resolution, full (24 steps) first, latent resolution last
    # (num_downsamples + 1 entries); the decoder mirrors them. Empty: ``hidden`` everywhere.
    # Narrow at full resolution, wide near the latent: that is where the FLOPs are cheap.
    channels: tuple[int, ...] = ()
    # The linear path's components (ModelConfig.linear_path; vqvae.linear_basis): "chunk" (of
    # whole chunks, dealt out to the latents) or "block" (of each latent's own time block).
    linear: str = "chunk"

    def widths(self, num_downsamples: int) -> tuple[int, ...]:
        return self.channels or (self.hidden,) * (num_downsamples + 1)


def default_groups() -> tuple[GroupConfig, ...]:
    return (
        GroupConfig("position", POS_DIMS, depth=6, loss="mse", channels=(16, 32, 32, 64)),
        GroupConfig("rotation", ROT_DIMS, depth=2, loss="geodesic", channels=(16, 32, 32, 64)),
        GroupConfig(
            "gripper", GRIPPER_DIMS, depth=1, loss="mse", channels=(8, 16, 16, 32), linear="block"
        ),
    )


@dataclass(frozen=True)
class QuantizerConfig:
    """One residual level: factorised cosine codes with EMA updates and dead-code restarts."""

    codebook_size: int = 1024
    code_dim: int = 8  # low-dimensional factorised codes (projected in and out of the latent)
    decay: float = 0.99  # EMA decay of code statistics
    dead_after_steps: int = 64  # a code unused for this many training steps is restarted
    # ... and so is one whose EMA usage falls under this fraction of an even share (0: off)
    rare_fraction: float = 0.25
    commitment: float = 0.25
    kmeans_iters: int = 10  # spherical k-means iterations of the data initialisation
    # The constant coordinate appended before normalising (> 0), so that a code's direction
    # also tells the projected vector's length (VectorQuantizer.embed, gnomonic points).
    anchor: float = 1.0
    # Probability that a training chunk decodes from a random depth prefix (SoundStream). Off by
    # default: a decoder trained on prefixes serves the full depth worse (1.5k-step runs with the
    # linear path: position at depth 6 0.68 mm with 0.5, 0.60 mm with 0; depth 1 7.5 vs 7.6 mm).
    dropout: float = 0.0


@dataclass(frozen=True)
class ModelConfig:
    chunk_steps: int = CHUNK_STEPS
    action_dim: int = ACTION_DIM
    num_downsamples: int = 3  # stride-2 stages: 24 steps -> 3 latents
    latent_dim: int = 16
    groups: tuple[GroupConfig, ...] = field(default_factory=default_groups)
    quantizer: QuantizerConfig = field(default_factory=QuantizerConfig)
    rotation_loss_weight: float = 1.0
    position_loss_weight: float = 1.0
    gripper_loss_weight: float = 1.0
    # A fixed linear path through every group: the encoder adds the chunk's principal
    # components (set from data, dealt out in turn to the latents) to the CNN's output and the
    # decoder adds them back, so that the CNNs learn only corrections (GroupVQVAE).
    linear_path: bool = True
    # With a linear path, whether the encoder CNN and the levels' projections also learn by
    # gradient (False: they keep their data initialisation; codebooks learn by EMA and the
    # decoder by gradient). Straight-through gradients through six levels moved latents that
    # the codebooks quantise finely: 1.5k-step runs, position at depth 6 0.60 mm with False,
    # 1.34 mm with True (benchmark motion, lr 3e-3). Without a linear path everything learns.
    train_encoder: bool = False

    def __post_init__(self) -> None:
        down = 2**self.num_downsamples
        if self.chunk_steps % down:
            raise ConfigMismatchError(
                f"chunk_steps {self.chunk_steps} is not divisible by 2**num_downsamples = {down}"
            )
        seen: list[int] = []
        for g in self.groups:
            if g.loss not in ("mse", "geodesic"):
                raise ConfigMismatchError(f"group {g.name!r}: loss must be 'mse' or 'geodesic'")
            if g.loss == "geodesic" and len(g.dims) % 6:
                raise ConfigMismatchError(f"group {g.name!r}: geodesic loss needs rot6d (6k dims)")
            if g.channels and (len(g.channels) != self.num_downsamples + 1 or min(g.channels) < 1):
                raise ConfigMismatchError(
                    f"group {g.name!r}: channels needs {self.num_downsamples + 1} positive widths"
                )
            if g.linear not in ("chunk", "block"):
                raise ConfigMismatchError(f"group {g.name!r}: linear must be 'chunk' or 'block'")
            if g.depth < 1:
                raise ConfigMismatchError(f"group {g.name!r}: depth must be >= 1")
            seen.extend(g.dims)
        if any(d < 0 or d >= self.action_dim for d in seen) or len(set(seen)) != len(seen):
            raise ConfigMismatchError(
                f"group dims must be distinct and in 0..{self.action_dim - 1}"
            )
        if self.quantizer.codebook_size > 32768:
            raise ConfigMismatchError("codebook_size must fit int16 tokens (<= 32768)")

    @property
    def num_latents(self) -> int:
        return self.chunk_steps // 2**self.num_downsamples

    @property
    def num_tokens(self) -> int:
        return self.num_latents * sum(g.depth for g in self.groups)

    @property
    def max_depth(self) -> int:
        return max(g.depth for g in self.groups)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 512
    lr: float = 1e-2
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05  # cosine decays to lr * min_lr_ratio
    grad_clip: float = 1.0
    # Chunks whose encodings initialise the codebooks (k-means): 1,024 codes in up to 9 dims
    # need many points per code (on fixed principal-component latents, depth 6: 1.24 mm from
    # 80k latents, 1.44 mm from 8k).
    init_chunks: int = 32768
    val_fraction: float = 0.1  # episodes held out for the end-of-training evaluation
    checkpoint_every: int = 500
    seed: int = 0
    device: str = "auto"  # "auto": CUDA when present, else CPU
    threads: int = 0  # torch CPU threads; 0 keeps torch's default


def config_to_dict(cfg: DataclassInstance) -> dict:
    """JSON-ready dict of a config dataclass (tuples become lists)."""
    return dataclasses.asdict(cfg)


def model_config_from_dict(d: dict) -> ModelConfig:
    d = dict(d)
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    extra = set(d) - known
    if extra:
        raise ConfigMismatchError(f"unknown model config field(s): {sorted(extra)}")
    if "groups" in d:
        d["groups"] = tuple(
            GroupConfig(
                **{
                    **g,
                    "dims": tuple(int(x) for x in g["dims"]),
                    "channels": tuple(int(x) for x in g.get("channels", ())),
                }
            )
            for g in d["groups"]
        )
    if "quantizer" in d:
        d["quantizer"] = QuantizerConfig(**d["quantizer"])
    return ModelConfig(**d)


def train_config_from_dict(d: dict) -> TrainConfig:
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    extra = set(d) - known
    if extra:
        raise ConfigMismatchError(f"unknown train config field(s): {sorted(extra)}")
    return TrainConfig(**d)


def config_diff(a: object, b: object, prefix: str = "") -> list[str]:
    """``["field: a-value != b-value", ...]`` between two JSON-ready structures."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += config_diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple) and len(a) == len(b):
        out = []
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out += config_diff(x, y, f"{prefix}[{i}]")
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return [f"{prefix}: {list(a)} != {list(b)}"]
    return [] if a == b else [f"{prefix}: {a!r} != {b!r}"]
