"""Loading shards for training (a webdataset pipeline) and for evaluation (a map-style dataset).

Training, as RDT2's loader does it (``schemas/external_v1.md`` section 4), for one or several shard
sets mixed by weight::

    shard set A: resampled shards (this node's, this worker's) -> raw samples ┐
                 (members are views of the memory-mapped shard: MappedTarSamples)
    shard set B: ...                                                        ├ wds.RandomMix(weights)
                                                                            ┘
    -> shuffle (8192 raw samples) -> refuse pickle members -> explicit decoders
    -> instruction text joined by key -> batches   (samples decoded in threads: ThreadedDecode)

Decoded sample (and batch field, stacked):

- ``image``: ``torch.uint8`` (384, 768, 3), RGB, left | right (batch: (B, 384, 768, 3));
- ``action``: ``torch.float32`` (24, 20), not normalised (``stats.json``; ``schemas.actions``);
- ``action_token``: ``torch.int64`` (27,), only when the shards have tokens;
- ``instruction``: ``str``, ``instructions.json[meta["sub_task_instruction_key"]]``, or with
  ``augment_instructions`` a uniformly drawn entry of ``instructions_augmented.json[key]`` (the
  sentence, its rewrites and simplified variants);
- ``meta``: the ``meta.json`` dict; ``__key__``, ``__set__`` (the shard set's index).

Decoders are explicit: ``cv2.imdecode`` for ``.jpg``, ``np.load(allow_pickle=False)`` for ``.npy``,
``json.loads`` for ``.json``; any other member is skipped undecoded, and a sample carrying a
pickle-based member (``.pyd``, ``.pickle``, ``.pkl``, ``.pth``) raises :class:`UnsafeSampleError`.

Node and worker splitting: each (node, DataLoader worker) resamples from its own share of a set's
shards (``shards[i::n]``) when the set has at least as many shards as there are readers, else from
all of them with its own seed. ``seed`` makes the stream reproducible per (node, worker); it also
seeds Python's ``random`` in that worker, which ``wds.RandomMix`` draws from. The shuffle buffer holds
raw samples (views of about 80 kB each into the page cache), not 7 GB of decoded images.

A DataLoader a trainer can lift::

    import torch
    from shard.loader import make_train_dataset

    dataset = make_train_dataset(
        ["/data/shards_a", "/data/shards_b"], weights=[0.7, 0.3],
        batch_size=32, augment_instructions=True, seed=0,
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=None, num_workers=8, pin_memory=True, persistent_workers=True
    )
    for batch in loader:  # infinite: resampled
        images = batch["image"]          # (32, 384, 768, 3) uint8
        actions = batch["action"]        # (32, 24, 20) float32
        texts = batch["instruction"]     # 32 strings
        ...

``batch_size=None`` in the DataLoader because the pipeline batches itself (``wds`` convention).

Evaluation: :class:`ShardMapDataset` indexes every sample of a shard folder (member offsets only, no
image kept in memory) and decodes ``dataset[i]`` the same way, in file order.
"""

from __future__ import annotations

import hashlib
import io
import json
import mmap
import random
import tarfile
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from os import PathLike
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import Dataset, IterableDataset

from schemas import shard_format as S
from schemas.errors import UserError

__all__ = [
    "UnsafeSampleError",
    "shard_urls",
    "load_instructions",
    "SampleDecoder",
    "ThreadedDecode",
    "MappedTarSamples",
    "ResampledShardShare",
    "collate",
    "make_train_dataset",
    "ShardMapDataset",
    "reader_info",
]

SHUFFLE_BUFFER = 8192


class UnsafeSampleError(UserError, ValueError):
    """A sample carries a pickle-based member; the message names the shard, the key and member."""


def shard_urls(source: str | PathLike | Sequence[str | PathLike]) -> list[str]:
    """Shard paths of a set: a folder (its ``shard-*.tar``, sorted), a shard file or a list."""
    if not isinstance(source, str | PathLike):
        return [str(u) for u in source]
    p = Path(source)
    if p.is_dir():
        urls = sorted(str(u) for u in p.glob(S.SHARD_GLOB))
        if not urls:
            raise FileNotFoundError(f"{p}: no {S.SHARD_GLOB} files")
        return urls
    return [str(p)]


def load_instructions(folder: str | PathLike) -> tuple[dict[str, str], dict[str, list[str]]]:
    """(``instructions.json``, ``instructions_augmented.json``) of a shard folder ({} if absent).

    A validation folder (``SHARDS/val``) shares its parent's files.
    """
    p = Path(folder)
    for base in (p, p.parent):
        if (base / S.INSTRUCTIONS_FILE).is_file():
            plain = json.loads((base / S.INSTRUCTIONS_FILE).read_text(encoding="utf-8"))
            aug_path = base / S.INSTRUCTIONS_AUGMENTED_FILE
            aug = json.loads(aug_path.read_text(encoding="utf-8")) if aug_path.is_file() else {}
            return plain, aug
    return {}, {}


def _seed(*parts: object) -> int:
    """A seed from parts, stable across processes (``hash`` of a str is salted per process)."""
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little")


def _forbidden(ext: str) -> bool:
    e = ext.lower()
    return any(e == f[1:] or e.endswith(f) for f in S.FORBIDDEN_EXTENSIONS)


class SampleDecoder:
    """Raw webdataset sample -> decoded sample (module docstring); picklable for workers."""

    def __init__(
        self,
        instructions: Sequence[tuple[dict, dict]] = (),
        augment_instructions: bool = False,
        seed: int | None = None,
    ):
        self.instructions = list(instructions)
        self.augment = augment_instructions
        self.seed = seed
        self._rng: random.Random | None = None

    def _text(self, set_index: int, key: str) -> str | None:
        if set_index >= len(self.instructions):
            return None
        plain, aug = self.instructions[set_index]
        if self.augment and aug.get(key):
            if self._rng is None:
                rank, world, worker, workers = reader_info()
                self._rng = random.Random(
                    None if self.seed is None else _seed(self.seed, rank, worker, "text")
                )
            return self._rng.choice(aug[key])
        return plain.get(key)

    def __call__(self, raw: dict) -> dict:
        return self.add_text(self.decode(raw))

    def decode(self, raw: dict) -> dict:
        """Everything but the instruction text: thread-safe, so :class:`ThreadedDecode` may run
        it on several samples at once (OpenCV and numpy release the GIL)."""
        key = raw.get("__key__")
        where = raw.get("__url__", "?")
        for ext in raw:
            if not ext.startswith("__") and _forbidden(ext):
                raise UnsafeSampleError(
                    f"{where}: sample {key}: member '{key}.{ext}' has a pickle-based extension; "
                    "refusing to load it (default decoders would unpickle it)"
                )
        out: dict = {"__key__": key, "__set__": raw.get("__set__", 0)}
        if S.IMAGE_EXT in raw:
            bgr = cv2.imdecode(np.frombuffer(raw[S.IMAGE_EXT], np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"{where}: sample {key}: {S.IMAGE_EXT} does not decode")
            out["image"] = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if S.ACTION_EXT in raw:
            a = np.load(io.BytesIO(raw[S.ACTION_EXT]), allow_pickle=False)
            out["action"] = torch.from_numpy(a.astype(np.float32, copy=False))
        if S.ACTION_TOKEN_EXT in raw:
            t = np.load(io.BytesIO(raw[S.ACTION_TOKEN_EXT]), allow_pickle=False)
            out["action_token"] = torch.from_numpy(t.astype(np.int64))
        out["meta"] = json.loads(bytes(raw[S.META_EXT])) if S.META_EXT in raw else {}
        out["__url__"] = where
        return out

    def add_text(self, out: dict) -> dict:
        """The instruction, drawn in stream order so that a seed gives the same texts."""
        key, where, meta = out["__key__"], out.pop("__url__", "?"), out["meta"]
        ikey = meta.get("sub_task_instruction_key")
        text = self._text(out["__set__"], ikey) if ikey else None
        if self.instructions and text is None:
            raise KeyError(f"{where}: sample {key}: instruction key {ikey!r} is not in the set's "
                           f"{S.INSTRUCTIONS_FILE}")  # fmt: skip
        out["instruction"] = text
        return out


class ThreadedDecode:
    """Pipeline stage: ``decoder`` over the stream, ``threads`` samples decoded at once, order kept.

    JPEG decoding dominates a sample's cost and releases the GIL, so a reader process (or each
    DataLoader worker) uses more than one core; texts are drawn afterwards, in order.
    """

    def __init__(self, decoder: SampleDecoder, threads: int = 2):
        self.decoder, self.threads = decoder, max(1, int(threads))

    def __call__(self, src):
        if self.threads == 1:
            yield from map(self.decoder, src)
            return
        with ThreadPoolExecutor(self.threads, thread_name_prefix="decode") as pool:
            window: list[dict] = []
            for raw in src:
                window.append(raw)
                if len(window) == 4 * self.threads:
                    yield from map(self.decoder.add_text, pool.map(self.decoder.decode, window))
                    window = []
            yield from map(self.decoder.add_text, pool.map(self.decoder.decode, window))


def reader_info() -> tuple[int, int, int, int]:
    """(rank, world_size, worker, num_workers) of this reader (webdataset's rules)."""
    return wds.utils.pytorch_worker_info()


class ResampledShardShare(IterableDataset):
    """An endless stream of ``{"url": ...}`` drawn with replacement from this reader's shards."""

    def __init__(self, urls: Sequence[str], seed: int | None = None, set_index: int = 0):
        self.urls = list(urls)
        self.seed = seed
        self.set_index = set_index
        self.epoch = -1

    def __iter__(self) -> Iterator[dict]:
        self.epoch += 1
        rank, world, worker, workers = reader_info()
        reader, readers = rank * workers + worker, world * workers
        share = self.urls[reader::readers] if len(self.urls) >= readers else self.urls
        seed = None if self.seed is None else _seed(self.seed, self.set_index, reader, self.epoch)
        rng = random.Random(seed)
        while True:
            yield {"url": rng.choice(share)}


class MappedTarSamples:
    """Pipeline stage: ``{"url": shard}`` items -> raw samples, members as memoryviews of the mapped
    shard file (webdataset's key rule: the name up to its first dot).

    What ``wds.tarfile_to_samples`` does, without copying each member into a new bytes object: the
    8192-sample shuffle buffer then holds views into the page cache instead of ~650 MB of private
    copies, whose allocation and churn cost a fifth of the loader's speed. The member index of a
    shard is read once per process.
    """

    def __init__(self):
        self._index: dict[str, tuple[memoryview, list]] = {}

    def _shard(self, url: str) -> tuple[memoryview, list]:
        if url not in self._index:
            with open(url, "rb") as f:
                view = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
            samples: list[tuple[str, list[tuple[str, int, int]]]] = []
            with tarfile.open(url, mode="r:") as tar:
                for info in tar:
                    if not info.isfile():
                        continue
                    key, _, ext = info.name.partition(".")
                    if not samples or samples[-1][0] != key:
                        samples.append((key, []))
                    samples[-1][1].append((ext, info.offset_data, info.size))
            self._index[url] = (view, samples)
        return self._index[url]

    def __call__(self, src):
        for item in src:
            url = item["url"]
            view, samples = self._shard(url)
            for key, members in samples:
                sample = {"__key__": key, "__url__": url}
                for ext, offset, size in members:
                    sample[ext] = view[offset : offset + size]
                yield sample

    def __getstate__(self):  # DataLoader workers map the shards themselves
        return {"_index": {}}


class _Tagged(IterableDataset):
    """Raw samples of one shard set, each tagged with the set's index."""

    def __init__(self, pipeline, set_index: int):
        self.pipeline, self.set_index = pipeline, set_index

    def __iter__(self):
        for sample in self.pipeline:
            sample["__set__"] = self.set_index
            yield sample


class _Mix(IterableDataset):
    """``wds.RandomMix`` with Python's ``random`` seeded per reader when a seed is given."""

    def __init__(self, sets, weights, seed):
        self.mix = wds.RandomMix(sets, weights)
        self.seed = seed

    def __iter__(self):
        if self.seed is not None:
            rank, _, worker, _ = reader_info()
            random.seed(_seed(self.seed, "mix", rank, worker))
        return iter(self.mix)


def collate(samples: list[dict]) -> dict:
    """Stack tensors; lists for instructions, meta and keys."""
    batch: dict = {}
    for name in ("image", "action", "action_token"):
        if all(name in s for s in samples):
            # np.stack: torch.stack of large uint8 images is many times slower on few cores
            batch[name] = torch.from_numpy(np.stack([s[name].numpy() for s in samples]))
    for name in ("instruction", "meta", "__key__", "__set__"):
        batch[name] = [s.get(name) for s in samples]
    return batch


def make_train_dataset(
    sources: Sequence[str | PathLike | Sequence[str]] | str | PathLike,
    weights: Sequence[float] | None = None,
    *,
    batch_size: int | None = 32,
    shuffle: int = SHUFFLE_BUFFER,
    resampled: bool = True,
    augment_instructions: bool = False,
    seed: int | None = None,
    decode_threads: int = 2,
) -> IterableDataset:
    """The training pipeline (module docstring) over one or several shard sets.

    ``sources``: shard folders (or lists of shard paths); ``weights``: mixing weights, equal when
    None. ``batch_size=None`` yields single samples. ``resampled=False`` reads each (node, worker)
    share of every set once, in order (for checks), then stops when a set runs out.
    ``decode_threads``: samples decoded at once per reader (:class:`ThreadedDecode`).
    """
    if isinstance(sources, (str, PathLike)):
        sources = [sources]
    sources = list(sources)
    if weights is not None and len(weights) != len(sources):
        raise ValueError(f"{len(weights)} weights for {len(sources)} shard sets")
    sets, texts = [], []
    for i, src in enumerate(sources):
        urls = shard_urls(src)
        folder = Path(src) if isinstance(src, str | PathLike) and Path(src).is_dir() else None
        texts.append(load_instructions(folder or Path(urls[0]).parent))
        if resampled:
            shards = ResampledShardShare(urls, seed=seed, set_index=i)
        else:
            shards = wds.DataPipeline(
                wds.SimpleShardList(urls), wds.split_by_node, wds.split_by_worker
            )
        raw = wds.DataPipeline(shards, MappedTarSamples())
        sets.append(_Tagged(raw, i))
    stream = sets[0] if len(sets) == 1 else _Mix(sets, weights, seed)
    stages: list[Any] = [stream]
    if shuffle > 1:
        stages.append(wds.shuffle(shuffle, initial=min(shuffle, 256), seed=seed))
    stages.append(ThreadedDecode(SampleDecoder(texts, augment_instructions, seed), decode_threads))
    if batch_size:
        stages.append(wds.batched(batch_size, collation_fn=collate, partial=False))
    return wds.DataPipeline(*stages)


class ShardMapDataset(Dataset):
    """Every sample of a shard folder (or list of shards), by index, decoded like training's.

    Only member offsets are kept; ``dataset[i]`` reads and decodes sample ``i`` (file order).
    """

    def __init__(
        self,
        source: str | PathLike | Sequence[str],
        augment_instructions: bool = False,
        seed: int | None = None,
    ):
        self.urls = shard_urls(source)
        folder = Path(self.urls[0]).parent
        self.decoder = SampleDecoder([load_instructions(folder)], augment_instructions, seed)
        self.index: list[tuple[int, str, dict[str, tuple[int, int]]]] = []
        for u, url in enumerate(self.urls):
            with tarfile.open(url, mode="r:") as tar:
                current: tuple[int, str, dict] | None = None
                for info in tar:
                    if not info.isfile():
                        continue
                    key, _, ext = info.name.partition(".")
                    if current is None or current[1] != key:
                        current = (u, key, {})
                        self.index.append(current)
                    current[2][ext] = (info.offset_data, info.size)

    def __len__(self) -> int:
        return len(self.index)

    def raw(self, i: int) -> dict:
        u, key, members = self.index[i]
        sample: dict = {"__key__": key, "__url__": self.urls[u]}
        with open(self.urls[u], "rb") as f:
            for ext, (offset, size) in members.items():
                f.seek(offset)
                sample[ext] = f.read(size)
        return sample

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return self.decoder(self.raw(i % len(self)))
