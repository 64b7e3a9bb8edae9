"""Loading shards for training (a webdataset pipeline) and for evaluation (a map-style dataset).

Training, as RDT2's loader does it (``schemas/external_v1.md`` section 4), for one or several shard
sets mixed by weight::

    shard set A: resampled shards (this node's, this worker's) -> raw samples ┐
                 (local shards: members are views of the memory-mapped file;
                  any other URL: read as a stream; MappedTarSamples)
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

Shards may be local paths or any URL webdataset 1.x opens (:mod:`shard.urls`): ``pipe:CMD``
(CMD's stdout), ``http://`` / ``https://`` (read with ``curl``), ``gs://``, ``hf://``, ``ais://`` ...;
URLs of any other scheme (``s3://``, ``gcs://``, ``memory://``) are opened with fsspec, whose
``s3://`` needs ``s3fs`` (the extra ``umi-pipeline[remote]``). Only a local file (a path or
``file:``) is memory-mapped; a remote shard is streamed once per visit and its members are bytes.
A remote set's ``instructions.json`` is read beside its first shard (or its parent folder, as for
``val/``), or from the folder or URL given in ``instructions=``; a ``pipe:`` set needs that.

Each reader keeps the member index (and map) of its ``INDEX_CACHE_SHARDS`` most recently used local
shards (an LRU); an evicted shard's map is closed, or, while samples in the shuffle buffer still hold
views of it, unmapped when the last of them is dropped.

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
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from os import PathLike
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import Dataset, IterableDataset

from schemas import shard_format as S
from schemas.errors import UserError
from shard.urls import (
    ShardNotFound,
    ShardReadError,
    check_url,
    load_instructions,
    local_path,
    open_remote,
    shard_urls,
)

__all__ = [
    "UnsafeSampleError",
    "ShardReadError",
    "local_path",
    "check_url",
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
INDEX_CACHE_SHARDS = 16  # local shards whose index and map a reader keeps (MappedTarSamples)


class UnsafeSampleError(UserError, ValueError):
    """A sample carries a pickle-based member; the message names the shard, the key and member."""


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
    """Pipeline stage: ``{"url": shard}`` items -> raw samples (webdataset's key rule: the name up
    to its first dot). A local shard's members are memoryviews of the mapped file; any other URL is
    streamed (:func:`open_remote`) and its members are bytes.

    What ``wds.tarfile_to_samples`` does, without copying each member into a new bytes object: the
    8192-sample shuffle buffer then holds views into the page cache instead of ~650 MB of private
    copies, whose allocation and churn cost a fifth of the loader's speed. The member index of a
    local shard is read once per process while it stays among the ``cache_size`` most recently used
    (an LRU); an evicted shard's map is closed, or, while views of it are still held, unmapped when
    the last of them is dropped.
    """

    def __init__(self, cache_size: int = INDEX_CACHE_SHARDS):
        if cache_size < 1:
            raise ValueError(f"cache_size {cache_size}: at least 1")
        self.cache_size = cache_size
        self._index: OrderedDict[str, tuple[mmap.mmap, memoryview, list]] = OrderedDict()

    def _shard(self, url: str, path: str) -> tuple[memoryview, list]:
        if url in self._index:
            self._index.move_to_end(url)
        else:
            try:
                with open(path, "rb") as f:
                    mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except FileNotFoundError as exn:
                raise ShardNotFound(f"{url}: no such shard") from exn
            samples: list[tuple[str, list[tuple[str, int, int]]]] = []
            with tarfile.open(path, mode="r:") as tar:
                for info in tar:
                    if not info.isfile():
                        continue
                    key, _, ext = info.name.partition(".")
                    if not samples or samples[-1][0] != key:
                        samples.append((key, []))
                    samples[-1][1].append((ext, info.offset_data, info.size))
            self._index[url] = (mapped, memoryview(mapped), samples)
            while len(self._index) > self.cache_size:
                self._evict(*self._index.popitem(last=False)[1][:2])
        _, view, samples = self._index[url]
        return view, samples

    @staticmethod
    def _evict(mapped: mmap.mmap, view: memoryview) -> None:
        view.release()
        try:
            mapped.close()
        except BufferError:  # samples still hold views: unmapped when the last one is dropped
            pass

    def close(self) -> None:
        """Drop every cached index, closing the maps no sample holds a view of."""
        while self._index:
            self._evict(*self._index.popitem(last=False)[1][:2])

    def _streamed(self, url: str) -> Iterator[dict]:
        stream = open_remote(url)
        done = False
        try:
            sample: dict | None = None
            with tarfile.open(fileobj=stream, mode="r|") as tar:
                for info in tar:
                    if not info.isfile():
                        continue
                    key, _, ext = info.name.partition(".")
                    member = tar.extractfile(info)
                    data = member.read() if member is not None else b""
                    if sample is None or sample["__key__"] != key:
                        if sample is not None:
                            yield sample
                        sample = {"__key__": key, "__url__": url}
                    sample[ext] = data
            if sample is not None:
                yield sample
            done = True
        except UserError:
            raise
        except Exception as exn:
            raise ShardReadError(f"{url}: cannot read the shard: {exn}") from exn
        finally:
            try:
                stream.close()  # a pipe's close checks its command's exit status
            except Exception as exn:
                if done:
                    raise ShardReadError(f"{url}: cannot read the shard: {exn}") from exn

    def __call__(self, src):
        for item in src:
            url = item["url"]
            path = local_path(url)
            if path is None:
                yield from self._streamed(url)
                continue
            view, samples = self._shard(url, path)
            for key, members in samples:
                sample = {"__key__": key, "__url__": url}
                for ext, offset, size in members:
                    sample[ext] = view[offset : offset + size]
                yield sample

    def __getstate__(self):  # DataLoader workers map the shards themselves
        return {"cache_size": self.cache_size, "_index": OrderedDict()}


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
    instructions: Sequence[str | PathLike | None] | None = None,
    index_cache_shards: int = INDEX_CACHE_SHARDS,
) -> IterableDataset:
    """The training pipeline (module docstring) over one or several shard sets.

    ``sources``: shard folders, shard URLs (local paths or any URL webdataset opens, braces
    expanded) or lists of them; ``weights``: mixing weights, equal when None. ``batch_size=None``
    yields single samples. ``resampled=False`` reads each (node, worker) share of every set once,
    in order (for checks), then stops when a set runs out. ``decode_threads``: samples decoded at
    once per reader (:class:`ThreadedDecode`). ``instructions``: per set, the folder (or URL) of its
    ``instructions.json``, None for the default (the set's folder, else beside its first shard).
    ``index_cache_shards``: local shards whose index and map each reader keeps (an LRU).

    A URL whose scheme nothing reads, or an ``s3://`` one without s3fs, raises here (a
    :class:`UserError` naming it); a shard that cannot be read raises :class:`ShardReadError`.
    """
    if isinstance(sources, (str, PathLike)):
        sources = [sources]
    sources = list(sources)
    if weights is not None and len(weights) != len(sources):
        raise ValueError(f"{len(weights)} weights for {len(sources)} shard sets")
    if instructions is not None and len(instructions) != len(sources):
        raise ValueError(f"{len(instructions)} instruction folders for {len(sources)} shard sets")
    sets, texts = [], []
    for i, src in enumerate(sources):
        urls = shard_urls(src)
        for scheme_url in {urlparse(u).scheme: u for u in urls}.values():
            check_url(scheme_url)
        given = instructions[i] if instructions is not None else None
        if given is not None:
            texts.append(load_instructions(given))
        elif all(local_path(u) is not None for u in urls):
            local = local_path(src) if isinstance(src, str | PathLike) else None
            folder = Path(local) if local is not None and Path(local).is_dir() else None
            texts.append(load_instructions(folder or Path(local_path(urls[0]) or urls[0]).parent))
        else:
            first = urls[0]
            if first.startswith("pipe:"):
                raise UserError(
                    f"{first}: a pipe: shard set has no folder to read {S.INSTRUCTIONS_FILE} from; "
                    "pass its folder (or URL) with instructions=[...]"
                )
            found = load_instructions(first.rsplit("/", 1)[0])
            if not found[0]:
                raise ShardReadError(
                    f"{first}: no {S.INSTRUCTIONS_FILE} beside it or in its parent folder; "
                    "pass its folder (or URL) with instructions=[...]"
                )
            texts.append(found)
        if resampled:
            shards = ResampledShardShare(urls, seed=seed, set_index=i)
        else:
            shards = wds.DataPipeline(
                wds.SimpleShardList(urls), wds.split_by_node, wds.split_by_worker
            )
        raw = wds.DataPipeline(shards, MappedTarSamples(index_cache_shards))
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
