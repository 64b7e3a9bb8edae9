"""Checkpoints: a folder of safetensors plus ``config.json``; never pickle.

```
CKPT/
  model.safetensors      parameters and quantiser buffers (codebooks, EMA sums, cluster sizes,
                         steps-unused counters): everything needed to encode, decode and resume
  optimizer.safetensors  AdamW moments and step counts (``state.{param}.{name}``), for resume
  config.json            {"format", "format_version", "model": ModelConfig, "train": TrainConfig,
                          "progress": {"step", "total_steps", "done"}, "optimizer_param_groups",
                          "stats": the stats.json document the tokenizer was trained with,
                          "held_out_episodes": the episode ids kept out of training (for a
                          shard folder, its validation split; absent in older checkpoints),
                          "files": {name: "sha256:<hex>"}, "token_layout", "metrics"}
```

Every file is written atomically and ``config.json`` last, holding the hashes of the others: a
crash between writes is detected on load ("incomplete checkpoint") rather than mixing states.
The checkpoint id (:func:`checkpoint_sha256`) hashes the model weights together with the model
config and stats, the three things that decide the tokens.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from schemas.atomic import write_bytes_atomic, write_text_atomic
from schemas.errors import UserError
from schemas.stats import StatsDocument, StatsError
from tokenizer.config import (
    ConfigMismatchError,
    ModelConfig,
    TrainConfig,
    config_diff,
    config_to_dict,
    model_config_from_dict,
)
from tokenizer.model import ActionRVQ, token_layout

__all__ = [
    "CheckpointError",
    "CONFIG_FILE",
    "MODEL_FILE",
    "OPTIMIZER_FILE",
    "FORMAT",
    "save_checkpoint",
    "read_config",
    "config_stats",
    "load_model",
    "load_optimizer",
    "checkpoint_sha256",
    "has_checkpoint",
]

CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
OPTIMIZER_FILE = "optimizer.safetensors"
FORMAT = "umi-rvq-action-tokenizer"
# 2.0: standardisation per step and dim, anchored codes. 3.0: gnomonic code points with a gain
# per level, the linear path (older checkpoints do not load: retrain).
FORMAT_VERSION = "3.0"


class CheckpointError(UserError, ValueError):
    """A checkpoint folder that cannot be used; the message names the folder and file."""


def _sha(data: bytes) -> str:
    return "sha256:" + hashlib.sha256(data).hexdigest()


def _state_bytes(model: ActionRVQ) -> bytes:
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    return st_save(state)


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict, list]:
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for name, value in st.items():
            t = value if torch.is_tensor(value) else torch.tensor(value)
            tensors[f"state.{pid}.{name}"] = t.detach().cpu().contiguous()
    return tensors, sd["param_groups"]


def save_checkpoint(
    ckpt_dir: str | Path,
    model: ActionRVQ,
    stats: StatsDocument,
    progress: dict,
    train_cfg: TrainConfig | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    metrics: dict | None = None,
    held_out_episodes: Sequence[str] | None = None,
) -> Path:
    """Write the checkpoint (module docstring); ``held_out_episodes`` are recorded sorted."""
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    model_bytes = _state_bytes(model)
    write_bytes_atomic(ckpt_dir / MODEL_FILE, model_bytes)
    files[MODEL_FILE] = _sha(model_bytes)
    groups = None
    if optimizer is not None:
        tensors, groups = _optimizer_tensors(optimizer)
        opt_bytes = st_save(tensors)
        write_bytes_atomic(ckpt_dir / OPTIMIZER_FILE, opt_bytes)
        files[OPTIMIZER_FILE] = _sha(opt_bytes)
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": config_to_dict(model.cfg),
        "train": config_to_dict(train_cfg) if train_cfg is not None else None,
        "progress": progress,
        "optimizer_param_groups": groups,
        "stats": stats.to_json(),
        "files": files,
        "num_tokens": model.cfg.num_tokens,
        "codebook_size": model.cfg.quantizer.codebook_size,
        "token_layout": token_layout(model.cfg),
        "metrics": metrics or {},
    }
    if held_out_episodes is not None:
        doc["held_out_episodes"] = sorted(held_out_episodes)
    write_text_atomic(ckpt_dir / CONFIG_FILE, json.dumps(doc, indent=2) + "\n")
    return ckpt_dir


def has_checkpoint(ckpt_dir: str | Path) -> bool:
    return (Path(ckpt_dir) / CONFIG_FILE).exists()


def read_config(ckpt_dir: str | Path) -> dict:
    path = Path(ckpt_dir) / CONFIG_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(
            f"{ckpt_dir}: not a tokenizer checkpoint (no {CONFIG_FILE})"
        ) from None
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{path}: line {exc.lineno}: not valid JSON: {exc.msg}") from None
    except UnicodeDecodeError as exc:  # damaged, or not a text file at all
        raise CheckpointError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:  # a folder where the file should be, unreadable
        raise CheckpointError(f"{path}: cannot read: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} config (field 'format')")
    major = str(doc.get("format_version", "")).split(".")[0]
    if major != FORMAT_VERSION.split(".")[0]:
        raise CheckpointError(
            f"{path}: format_version {doc.get('format_version')!r}, this reader supports "
            f"{FORMAT_VERSION}"
        )
    for key in ("model", "stats", "files"):
        if key not in doc:
            raise CheckpointError(f"{path}: missing field '{key}'")
    return doc


def config_stats(ckpt_dir: str | Path, doc: dict) -> StatsDocument:
    """The stats a checkpoint was trained with (its config.json ``doc``), checked."""
    path = Path(ckpt_dir) / CONFIG_FILE
    try:
        return StatsDocument.from_json(doc["stats"], path)
    except StatsError as exc:
        raise CheckpointError(f"{exc} (in field 'stats')") from None


def _read_verified(ckpt_dir: Path, name: str, doc: dict) -> bytes:
    path = ckpt_dir / name
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing (incomplete checkpoint)") from None
    want = doc["files"].get(name)
    if want is not None and _sha(data) != want:
        raise CheckpointError(
            f"{path}: sha256 does not match {CONFIG_FILE} (incomplete or modified checkpoint)"
        )
    return data


def load_model(
    ckpt_dir: str | Path, expected: ModelConfig | None = None, device: str = "cpu"
) -> tuple[ActionRVQ, dict]:
    """The model of a checkpoint (in eval mode) and its config.json document.

    ``expected``: refuse a checkpoint whose model config differs, listing the fields.
    """
    ckpt_dir = Path(ckpt_dir)
    doc = read_config(ckpt_dir)
    try:
        cfg = model_config_from_dict(doc["model"])
    except (TypeError, ConfigMismatchError) as exc:
        raise CheckpointError(f"{ckpt_dir / CONFIG_FILE}: field 'model': {exc}") from None
    if expected is not None:
        diff = config_diff(config_to_dict(expected), config_to_dict(cfg))
        if diff:
            raise ConfigMismatchError(
                f"{ckpt_dir}: checkpoint was made with another model config "
                f"(expected != checkpoint): " + "; ".join(diff)
            )
    model = ActionRVQ(cfg)
    try:
        state = st_load(_read_verified(ckpt_dir, MODEL_FILE, doc))
    except SafetensorError as exc:
        raise CheckpointError(f"{ckpt_dir / MODEL_FILE}: not a safetensors file: {exc}") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        parts = []
        for label, keys in (("missing", missing), ("unexpected", unexpected), ("shape", wrong)):
            if keys:
                parts.append(f"{label}: {', '.join(keys[:5])}{' ...' if len(keys) > 5 else ''}")
        raise ConfigMismatchError(
            f"{ckpt_dir / MODEL_FILE}: tensors do not match its config.json model config "
            f"({'; '.join(parts)})"
        )
    model.load_state_dict(state)
    return model.to(device).eval(), doc


def load_optimizer(ckpt_dir: str | Path, optimizer: torch.optim.Optimizer, doc: dict) -> None:
    """Restore AdamW state saved by :func:`save_checkpoint` into ``optimizer``."""
    ckpt_dir = Path(ckpt_dir)
    if OPTIMIZER_FILE not in doc["files"] or doc.get("optimizer_param_groups") is None:
        raise CheckpointError(f"{ckpt_dir}: no optimizer state to resume from")
    tensors = st_load(_read_verified(ckpt_dir, OPTIMIZER_FILE, doc))
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    device = next(iter(optimizer.param_groups[0]["params"])).device
    for st in state.values():
        for name, value in st.items():
            if name != "step":
                st[name] = value.to(device)
    optimizer.load_state_dict({"state": state, "param_groups": doc["optimizer_param_groups"]})


def checkpoint_sha256(ckpt_dir: str | Path) -> str:
    """``sha256:<hex>`` over the model weights, the model config and the stats."""
    ckpt_dir = Path(ckpt_dir)
    doc = read_config(ckpt_dir)
    h = hashlib.sha256()
    h.update(_read_verified(ckpt_dir, MODEL_FILE, doc))
    h.update(json.dumps({"model": doc["model"], "stats": doc["stats"]}, sort_keys=True).encode())
    return "sha256:" + h.hexdigest()
