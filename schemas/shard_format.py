"""Training shard contract v1: RDT2's WebDataset layout plus our bookkeeping.

The format is documented in ``schemas/shard_format_v1.md``.

One sample is one frame ``t`` of one episode: the left|right wrist image at ``t``, the action chunk
of ``t`` (``schemas.actions``), optionally its RVQ tokens, and ``meta.json``. Samples are read raw
(``bytes`` per extension, as ``webdataset.WebDataset(url)`` yields them with no ``.decode()``) and
decoded here with explicit decoders only: ``np.load(allow_pickle=False)``, ``cv2.imdecode``,
``json.loads``; pickle-based extensions are refused, never opened.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Mapping

import cv2
import numpy as np

from schemas.actions import (
    ACTION_DIM,
    ARM_SLICES,
    ARMS,
    CHUNK_STEPS,
    GRIPPER,
    GRIPPER_MAX_M,
    ROT6D,
)
from schemas.problems import Problem
from schemas.shard_manifest import MANIFEST_FILE
from schemas.stats import STATS_FILE
from schemas.versioning import SHARD, SchemaVersionError, check_version

__all__ = [
    "IMAGE_EXT",
    "ACTION_EXT",
    "ACTION_TOKEN_EXT",
    "META_EXT",
    "read_action",
    "REQUIRED_EXTS",
    "IMAGE_SHAPE",
    "CAMERA_SIZE_PX",
    "IMAGE_SIDE_ORDER",
    "ACTION_SHAPE",
    "ACTION_DTYPE",
    "TOKEN_SHAPE",
    "TOKEN_DTYPE",
    "TOKEN_MIN",
    "TOKEN_MAX",
    "META_REQUIRED_KEYS",
    "FORBIDDEN_EXTENSIONS",
    "is_pickle_member",
    "KEY_PATTERN",
    "SHARD_PATTERN",
    "SHARD_GLOB",
    "SHARD_TMP_SUFFIX",
    "INSTRUCTIONS_FILE",
    "INSTRUCTIONS_AUGMENTED_FILE",
    "MANIFEST_FILE",
    "STATS_FILE",
    "MANIFEST_REQUIRED_KEYS",
    "STATS_REQUIRED_KEYS",
    "GRIPPER_TOL_M",
    "ROT6D_TOL",
    "shard_name",
    "sample_key",
    "instruction_key",
    "validate_sample",
    "validate_instructions",
]

IMAGE_EXT = "image.jpg"
ACTION_EXT = "action.npy"
ACTION_TOKEN_EXT = "action_token.npy"
META_EXT = "meta.json"
REQUIRED_EXTS = (IMAGE_EXT, ACTION_EXT, META_EXT)

CAMERA_SIZE_PX = 384
IMAGE_SHAPE = (384, 768, 3)  # (height, width, RGB): left camera | right camera
IMAGE_SIDE_ORDER = ("left", "right")  # left half first; the action is right-then-left (RDT2)

ACTION_SHAPE = (CHUNK_STEPS, ACTION_DIM)
ACTION_DTYPE = np.dtype("<f4")
TOKEN_SHAPE = (27,)  # 3 latents x (6 + 2 + 1) RVQ levels, ``schemas/external_v1.md`` section 5
TOKEN_DTYPE = np.dtype("<i2")
TOKEN_MIN, TOKEN_MAX = 0, 1023

META_REQUIRED_KEYS = {
    "sub_task_instruction_key": str,  # RDT2's: key into instructions.json
    "episode": str,  # RDT2's: episode id
    "frame": int,  # RDT2's: episode frame index t
    "session": str,
    "step_id": str,
    "t_ns": int,  # exposure time of frame t, host clock (the MCAP log_time)
    "schema_version": str,
}

# webdataset's and Ray Data's default decoders unpickle these: never write or open them.
FORBIDDEN_EXTENSIONS = (".pyd", ".pickle", ".pkl", ".pth")

# A dot would split the key (webdataset splits at the first dot); a slash would make a directory.
KEY_PATTERN = re.compile(r"^[A-Za-z0-9_-]+$")

SHARD_PATTERN = "shard-%06d.tar"
SHARD_GLOB = "shard-*.tar"
SHARD_TMP_SUFFIX = ".tmp"  # shards are written as NAME.tar.tmp and renamed when complete

INSTRUCTIONS_FILE = "instructions.json"
INSTRUCTIONS_AUGMENTED_FILE = "instructions_augmented.json"

MANIFEST_REQUIRED_KEYS = (
    "schema_version",
    "software",
    "created_at_utc",
    "num_samples",
    "shards",
    "episodes",
    "dropped",
    "image",
    "action",
    "tokenizer",
)
STATS_REQUIRED_KEYS = ("schema_version", "action", "normalization")

GRIPPER_TOL_M = 0.002  # slack on [0, 0.088] for width calibration error
ROT6D_TOL = 1e-3  # float32 storage keeps columns unit and orthogonal to ~1e-7


def shard_name(index: int) -> str:
    """``shard-000000.tar`` for index 0."""
    return SHARD_PATTERN % index


def sample_key(episode_id: str, frame: int) -> str:
    """The sample key of frame ``frame`` of ``episode_id``: ``{episode_id}_{frame:06d}``."""
    key = f"{episode_id}_{frame:06d}"
    if not KEY_PATTERN.match(key):
        raise ValueError(f"episode id {episode_id!r} gives an invalid sample key {key!r}")
    return key


def instruction_key(episode_id: str, step_id: str) -> str:
    """The ``instructions.json`` key of a labelled step (a JSON key, so a slash is fine)."""
    return f"{episode_id}/{step_id}"


def is_pickle_member(ext: str) -> bool:
    """A member extension that default decoders unpickle (:data:`FORBIDDEN_EXTENSIONS`)."""
    return any(ext.lower() == e[1:] or ext.lower().endswith(e) for e in FORBIDDEN_EXTENSIONS)


def _load_npy(data: bytes) -> np.ndarray:
    array: np.ndarray = np.load(io.BytesIO(data), allow_pickle=False)
    return array


def read_action(
    sample: Mapping[str, object], where: str, error: type[Exception] = ValueError
) -> np.ndarray:
    """A raw sample's ``action.npy`` member as float32 ``(24, 20)``; ``error`` naming ``where``
    (the shard file), the member and what is wrong otherwise (missing, not a plain .npy, wrong
    dtype or shape)."""
    key = sample.get("__key__")
    data = sample.get(ACTION_EXT)
    if not isinstance(data, bytes):
        raise error(f"{where}: sample {key} has no {ACTION_EXT}")
    try:
        a = _load_npy(data)
    except (ValueError, EOFError, OSError) as exc:  # a cut or damaged .npy raises any of them
        raise error(f"{where}: member {key}.{ACTION_EXT}: not a plain .npy: {exc}") from None
    if a.dtype != ACTION_DTYPE or a.shape != ACTION_SHAPE:
        raise error(
            f"{where}: member {key}.{ACTION_EXT}: action is {a.dtype} {a.shape}, expected "
            f"float32 {ACTION_SHAPE}"
        )
    return a


def _check_image(data: bytes) -> list[str]:
    if not data.startswith(b"\xff\xd8\xff"):
        return ["not a JPEG (missing the FF D8 FF signature)"]
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return ["JPEG does not decode"]
    shape = img.shape if img.ndim == 3 else (*img.shape, 1)
    if shape != IMAGE_SHAPE:
        return [f"image is {shape} (height, width, channels), expected {IMAGE_SHAPE}"]
    return []


def _check_action(data: bytes) -> list[str]:
    a = _load_npy(data)
    if a.dtype != ACTION_DTYPE or a.shape != ACTION_SHAPE:
        return [f"action is {a.dtype} {a.shape}, expected float32 {ACTION_SHAPE}"]
    if not np.isfinite(a).all():
        return ["action has non-finite values"]
    msgs = []
    for arm in ARMS:
        v = a[:, ARM_SLICES[arm]].astype(np.float64)
        w = v[:, GRIPPER]
        if (w < -GRIPPER_TOL_M).any() or (w > GRIPPER_MAX_M + GRIPPER_TOL_M).any():
            msgs.append(
                f"{arm} gripper width {w.min():.4f}..{w.max():.4f} m is outside "
                f"[0, {GRIPPER_MAX_M}] m"
            )
        c0, c1 = v[:, ROT6D][:, :3], v[:, ROT6D][:, 3:]
        err = max(
            np.abs(np.linalg.norm(c0, axis=1) - 1).max(),
            np.abs(np.linalg.norm(c1, axis=1) - 1).max(),
            np.abs(np.sum(c0 * c1, axis=1)).max(),
        )
        if err > ROT6D_TOL:
            msgs.append(f"{arm} rot6d columns are not orthonormal (error {err:.2g})")
    return msgs


def _check_tokens(data: bytes) -> list[str]:
    t = _load_npy(data)
    if t.dtype != TOKEN_DTYPE or t.shape != TOKEN_SHAPE:
        return [f"action_token is {t.dtype} {t.shape}, expected int16 {TOKEN_SHAPE}"]
    if t.size and (t.min() < TOKEN_MIN or t.max() > TOKEN_MAX):
        return [f"action_token values {t.min()}..{t.max()} are outside {TOKEN_MIN}..{TOKEN_MAX}"]
    return []


def _check_meta(data: bytes, where: str) -> list[str]:
    meta = json.loads(data.decode("utf-8"))
    if not isinstance(meta, dict):
        return [f"meta.json is a {type(meta).__name__}, expected an object"]
    msgs = []
    for key, typ in META_REQUIRED_KEYS.items():
        if key not in meta:
            msgs.append(f"meta.json has no '{key}'")
        elif not isinstance(meta[key], typ) or isinstance(meta[key], bool):
            msgs.append(f"meta.json '{key}' is {meta[key]!r}, expected {typ.__name__}")
        elif typ is str and not meta[key]:
            msgs.append(f"meta.json '{key}' is empty")
    if isinstance(meta.get("frame"), int) and meta["frame"] < 0:
        msgs.append(f"meta.json 'frame' is {meta['frame']}, expected >= 0")
    if isinstance(meta.get("schema_version"), str):
        try:
            check_version(meta["schema_version"], SHARD, where, "meta.json")
        except SchemaVersionError as exc:
            msgs.append(str(exc).removeprefix(f"{where}: "))
    arms = meta.get("arms")
    if arms is not None and (
        not isinstance(arms, list) or not arms or any(a not in ARMS for a in arms)
    ):
        msgs.append(f"meta.json 'arms' is {arms!r}, expected a non-empty list of {ARMS}")
    return msgs


_CHECKS = {IMAGE_EXT: _check_image, ACTION_EXT: _check_action, ACTION_TOKEN_EXT: _check_tokens}


def validate_sample(
    sample: Mapping[str, object], where: str, require_tokens: bool = False
) -> list[Problem]:
    """Every problem with one raw webdataset sample (``{"__key__": ..., ext: bytes, ...}``).

    ``where`` names the shard (it becomes ``Problem.file``); problems are located as
    ``sample KEY`` with the extension as the field. Extra extensions are allowed (RDT2 ignores them)
    unless they are pickle-based or look like the tail of a dotted key.
    """
    key = sample.get("__key__")
    loc = f"sample {key}"
    problems: list[Problem] = []

    def add(field: str, message: str) -> None:
        problems.append(Problem(where, loc, field, message))

    if not isinstance(key, str) or not KEY_PATTERN.match(key):
        add("__key__", f"invalid sample key {key!r}: use letters, digits, '_' and '-' (no dots)")
    exts = [k for k in sample if not k.startswith("__")]
    for ext in exts:
        if is_pickle_member(ext):
            add(ext, f"pickle-based extension {ext!r} is forbidden (default decoders unpickle it)")
        elif ext not in _CHECKS and ext != META_EXT:
            tail = next(
                (r for r in (*REQUIRED_EXTS, ACTION_TOKEN_EXT) if ext.endswith("." + r)), None
            )
            if tail:
                # webdataset split "a.b.image.jpg" as key "a", extension "b.image.jpg".
                add(ext, f"extension {ext!r} ends in {tail!r}: the sample key contains a dot")
    required = (*REQUIRED_EXTS, ACTION_TOKEN_EXT) if require_tokens else REQUIRED_EXTS
    for ext in required:
        if ext not in sample:
            add(ext, f"missing {ext}")

    for ext in (*_CHECKS, META_EXT):
        if ext not in sample:
            continue
        data = sample[ext]
        if not isinstance(data, bytes | bytearray | memoryview):
            add(ext, f"expected raw bytes, got {type(data).__name__} (read without .decode())")
            continue
        data = bytes(data)
        try:
            msgs = _check_meta(data, where) if ext == META_EXT else _CHECKS[ext](data)
        except (ValueError, UnicodeDecodeError, OSError) as exc:  # bad npy / json / pickled npy
            msgs = [f"does not decode: {exc}"]
        for m in msgs:
            add(ext, m)
    return problems


def validate_instructions(doc: object, file: str, augmented: bool = False) -> list[Problem]:
    """Check ``instructions.json`` (key -> text) or, with ``augmented``, its variants file."""
    if not isinstance(doc, dict):
        return [Problem(file, "$", "", "expected a JSON object of instruction key -> text")]
    problems = []
    for key, value in doc.items():
        where = f"$[{json.dumps(key)}]"
        texts = value if augmented else [value]
        if augmented and (not isinstance(value, list) or not value):
            problems.append(Problem(file, where, key, "expected a non-empty list of variants"))
            continue
        for text in texts:
            if not isinstance(text, str) or not text.strip():
                problems.append(
                    Problem(file, where, key, f"empty or non-text instruction {text!r}")
                )
    return problems
