"""Log a shard folder (format v1, ``schemas/shard_format_v1.md``) sample by sample.

On the ``sample`` timeline (the running index over ``shard-*.tar`` in name order, samples in file
order):

- ``sample/image``: the 384 x 768 JPEG as stored (left camera | right camera).
- ``action/{arm}/chunk``: the 24 future TCP positions of the action chunk (dims 0-2 right, 10-12
  left) as a line strip in the *current* TCP frame (``action/{arm}`` is that frame: the origin,
  with axes), and ``action/{arm}/steps`` the same points coloured by gripper width (red closed,
  green open). With ``decode_tokens``, ``action/{arm}/decoded``: the chunk decoded back from the
  sample's ``action_token.npy`` (orange), and ``plots/token_error/{arm}/*`` the largest position
  error (mm) and gripper error (mm) over the 24 steps.
- ``plots/chunk/{arm}/*``: the chunk's end-point distance (m) and first-step gripper width (m).
- ``sample/info``: key, episode, frame, step, instruction text and its augmented variants.

Members are read raw from the tar (``schemas.shard_tar.iter_samples``) and decoded explicitly
(``np.load(allow_pickle=False)``); samples that fail ``schemas.shard_format.validate_sample`` are
not shown and are counted with the first problem as the reason. A shard that is not a whole tar
(cut short, a damaged header) is not shown at all, never its readable part: it is listed as failed
(the shard, the member and the byte offset; ``umi view`` exits 1), and the other shards are shown.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from schemas.actions import ARM_SLICES, ARMS, GRIPPER_MAX_M, decode_action_chunk
from schemas.shard_format import (
    ACTION_EXT,
    ACTION_TOKEN_EXT,
    IMAGE_EXT,
    INSTRUCTIONS_AUGMENTED_FILE,
    INSTRUCTIONS_FILE,
    META_EXT,
    SHARD_GLOB,
    validate_sample,
)
from schemas.shard_tar import ShardTarError, iter_samples
from viewer.sink import BLUE, ORANGE, SAMPLE, Sink

__all__ = ["log_shards", "ShardSamples", "read_shards"]

DecodeTokens = Callable[[np.ndarray], np.ndarray]


class ShardSamples:
    """The valid samples of a shard folder, as arrays."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.images: list[bytes] = []
        self.actions: list[np.ndarray] = []
        self.tokens: list[np.ndarray | None] = []
        self.meta: list[dict] = []

    def __len__(self) -> int:
        return len(self.keys)


def _npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def read_shards(folder: Path, sink: Sink) -> ShardSamples:
    out = ShardSamples()
    for shard in sorted(folder.glob(SHARD_GLOB)):
        try:
            for sample in iter_samples(shard):
                problems = validate_sample(sample, str(shard))
                if problems:
                    p = problems[0]
                    sink.drop(f"sample ({shard.name})", f"{p.field}: {p.message}")
                    continue
                out.keys.append(sample["__key__"])
                out.images.append(bytes(sample[IMAGE_EXT]))
                out.actions.append(_npy(sample[ACTION_EXT]))
                tok = sample.get(ACTION_TOKEN_EXT)
                out.tokens.append(None if tok is None else _npy(tok))
                out.meta.append(json.loads(bytes(sample[META_EXT]).decode("utf-8")))
        except ShardTarError as exc:  # checked whole before the first sample: none shown
            sink.fail(str(exc))
            sink.drop(f"shard {shard.name}", "not a whole tar (none of its samples)")
    return out


def _json(path: Path, sink: Sink) -> dict:
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        sink.note(f"{path}: not readable JSON ({exc}); instructions not shown")
        return {}
    return doc if isinstance(doc, dict) else {}


def _info(key: str, meta: dict, instr: dict, augmented: dict) -> str:
    ikey = meta.get("sub_task_instruction_key", "")
    lines = [
        f"## {instr.get(ikey, '(instruction not in instructions.json)')}",
        "",
        f"sample `{key}`: episode `{meta.get('episode')}` frame {meta.get('frame')}, "
        f"step `{meta.get('step_id')}`, arms {', '.join(meta.get('arms', ARMS))}",
        "",
        f"instruction key `{ikey}`",
    ]
    variants = augmented.get(ikey) or []
    if variants:
        lines += ["", f"**variants** ({len(variants)}):", *[f"- {v}" for v in variants]]
    return "\n".join(lines) + "\n"


def _width_colors(width: np.ndarray) -> np.ndarray:
    """(..., 4) uint8: red at 0 m, green at the gripper's maximum opening."""
    a = np.clip(width / GRIPPER_MAX_M, 0, 1)[..., None]
    red, green = np.array([230, 40, 40]), np.array([40, 200, 80])
    rgb = (1 - a) * red + a * green
    return np.concatenate([rgb, np.full(a.shape, 255)], axis=-1).astype(np.uint8)


def log_shards(sink: Sink, folder: Path, decode_tokens: DecodeTokens | None = None) -> int:
    """Every valid sample of the shard folder; returns the number of samples logged."""
    folder = Path(folder)
    s = read_shards(folder, sink)
    n = len(s)
    if n == 0:
        sink.note(f"{folder}: no valid samples")
        return 0
    instr = _json(folder / INSTRUCTIONS_FILE, sink)
    augmented = _json(folder / INSTRUCTIONS_AUGMENTED_FILE, sink)
    idx = [rr.TimeColumn(SAMPLE, sequence=np.arange(n))]
    sink.columns(
        "sample/image",
        idx,
        rr.EncodedImage.columns(blob=s.images, media_type=["image/jpeg"] * n),
        n,
    )
    sink.columns(
        "sample/info",
        idx,
        rr.TextDocument.columns(
            text=[_info(k, m, instr, augmented) for k, m in zip(s.keys, s.meta, strict=True)],
            media_type=[rr.MediaType.MARKDOWN] * n,
        ),
        n,
    )
    actions = np.stack(s.actions).astype(np.float64)  # (n, 24, 20)
    decoded = None
    tokens = [t for t in s.tokens if t is not None]
    has_tokens = len(tokens) == len(s.tokens)
    if decode_tokens is not None:
        if has_tokens:
            decoded = np.asarray(decode_tokens(np.stack(tokens).astype(np.int16)), np.float64)
            if decoded.shape != actions.shape:
                raise ValueError(
                    f"decode_tokens returned shape {decoded.shape}, expected {actions.shape}"
                )
        else:
            sink.note(f"{folder}: --tokenizer given but not every sample has {ACTION_TOKEN_EXT}")
    arms_of = [set(m.get("arms", ARMS)) for m in s.meta]
    for arm in ARMS:
        rows = np.array([arm in a for a in arms_of])
        if not rows.any():
            continue
        k = np.flatnonzero(rows)
        aidx = [rr.TimeColumn(SAMPLE, sequence=k)]
        chunk = actions[k][..., ARM_SLICES[arm]]
        pos, width = chunk[..., 0:3], chunk[..., 9]
        base = f"action/{arm}"
        sink.static(base, rr.TransformAxes3D(0.03))
        # Each chunk starts at the current TCP (the origin) so the path reads as "from here".
        strips = np.concatenate([np.zeros((k.size, 1, 3)), pos], axis=1).astype(np.float32)
        sink.columns(
            f"{base}/chunk",
            aidx,
            rr.LineStrips3D.columns(strips=strips, colors=[BLUE] * k.size),
            k.size,
        )
        sink.columns(
            f"{base}/steps",
            aidx,
            rr.Points3D.columns(
                positions=pos.reshape(-1, 3), colors=_width_colors(width).reshape(-1, 4)
            ).partition(np.full(k.size, pos.shape[1])),
            k.size,
        )
        sink.columns(
            f"plots/chunk/{arm}/end_distance_m",
            aidx,
            rr.Scalars.columns(scalars=np.linalg.norm(pos[:, -1], axis=1)),
            k.size,
        )
        sink.columns(
            f"plots/chunk/{arm}/gripper_next_m",
            aidx,
            rr.Scalars.columns(scalars=width[:, 0]),
            k.size,
        )
        if decoded is not None:
            T_r, w_r, T_l, w_l = decode_action_chunk(decoded[k])
            T_dec, w_dec = (T_r, w_r) if arm == "right" else (T_l, w_l)
            dpos = T_dec[..., :3, 3]
            sink.columns(
                f"{base}/decoded",
                aidx,
                rr.LineStrips3D.columns(
                    strips=np.concatenate([np.zeros((k.size, 1, 3)), dpos], axis=1),
                    colors=[ORANGE] * k.size,
                ),
                k.size,
            )
            sink.columns(
                f"plots/token_error/{arm}/position_mm",
                aidx,
                rr.Scalars.columns(scalars=1e3 * np.linalg.norm(dpos - pos, axis=-1).max(axis=1)),
                k.size,
            )
            sink.columns(
                f"plots/token_error/{arm}/gripper_mm",
                aidx,
                rr.Scalars.columns(scalars=1e3 * np.abs(w_dec - width).max(axis=1)),
                k.size,
            )
    return n
