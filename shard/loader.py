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
A member that does not decode (a JPEG cut short or that libjpeg gives up on, an image of another
size, a ``.npy`` that is no plain array of the format's dtype and shape, JSON that does not parse)
raises :class:`SampleDecodeError` naming the shard, the key and the member; with
``bad_samples="skip"`` such a sample is left out instead, logged, and counted in
``SampleDecoder.skipped``. (A bit flipped inside a JPEG's entropy data can decode to a wrong image
without any error; only the shard's sha256 finds that: ``umi verify``, or the loader with
``verify_hashes=True``.)

Shards are read strictly (``schemas.shard_tar``): a tar that ends early or has a damaged header
raises :class:`schemas.shard_tar.ShardTarError` naming the shard and member, in every mode (a
resampled stream never loops on what was readable of a damaged shard).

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
import logging
import mmap
import os
import random
from collections import OrderedDict, deque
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
from schemas.shard_tar import ShardTarError, iter_stream_samples, read_index
from schemas.verify import VerifyError, check_shard_hash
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
    "SampleDecodeError",
    "ShardTarError",
    "VerifyError",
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


class SampleDecodeError(UserError, ValueError):
    """A member that does not decode as the format says; the message names shard, key and member."""


BAD_SAMPLES = ("raise", "skip")
log = logging.getLogger(__name__)
JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"


def _seed(*parts: object) -> int:
    """A seed from parts, stable across processes (``hash`` of a str is salted per process)."""
    return int.from_bytes(hashlib.sha256(repr(parts).encode()).digest()[:8], "little")


class SampleDecoder:
    """Raw webdataset sample -> decoded sample (module docstring); picklable for workers."""

    def __init__(
        self,
        instructions: Sequence[tuple[dict, dict]] = (),
        augment_instructions: bool = False,
        seed: int | None = None,
        bad_samples: str = "raise",
    ):
        if bad_samples not in BAD_SAMPLES:
            raise ValueError(f"bad_samples {bad_samples!r}: one of {', '.join(BAD_SAMPLES)}")
        self.instructions = list(instructions)
        self.augment = augment_instructions
        self.seed = seed
        self.bad_samples = bad_samples
        self.skipped = 0  # samples left out with bad_samples="skip" (in this process)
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

    def __call__(self, raw: dict) -> dict | None:
        out = self.decode(raw)
        return None if out is None else self.add_text(out)

    def decode(self, raw: dict) -> dict | None:
        """Everything but the instruction text: thread-safe, so :class:`ThreadedDecode` may run
        it on several samples at once (OpenCV and numpy release the GIL). None: a bad sample
        left out (``bad_samples="skip"``)."""
        try:
            return self._decode(raw)
        except SampleDecodeError as exc:
            if self.bad_samples == "raise":
                raise
            self.skipped += 1
            log.warning("skipped a sample: %s", exc)
            return None

    def _decode(self, raw: dict) -> dict:
        key = raw.get("__key__")
        where = raw.get("__url__", "?")
        for ext in raw:
            if not ext.startswith("__") and S.is_pickle_member(ext):
                raise UnsafeSampleError(
                    f"{where}: sample {key}: member '{key}.{ext}' has a pickle-based extension; "
                    "refusing to load it (default decoders would unpickle it)"
                )

        def bad(ext: str, why: str) -> SampleDecodeError:
            return SampleDecodeError(f"{where}: sample {key}: member '{key}.{ext}' {why}")

        out: dict = {"__key__": key, "__set__": raw.get("__set__", 0)}
        if S.IMAGE_EXT in raw:
            data = raw[S.IMAGE_EXT]
            if bytes(data[:2]) != JPEG_SOI or bytes(data[-2:]) != JPEG_EOI:
                raise bad(S.IMAGE_EXT, "is not a whole JPEG (no start or end marker)")
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise bad(S.IMAGE_EXT, "does not decode as a JPEG")
            if bgr.shape != S.IMAGE_SHAPE:
                raise bad(S.IMAGE_EXT, f"decodes to {bgr.shape}, expected {S.IMAGE_SHAPE}")
            out["image"] = torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if S.ACTION_EXT in raw:
            a = _npy(raw[S.ACTION_EXT], bad, S.ACTION_EXT)
            if a.shape != S.ACTION_SHAPE or a.dtype.kind != "f":
                raise bad(
                    S.ACTION_EXT, f"is {a.dtype} {a.shape}, expected float32 {S.ACTION_SHAPE}"
                )
            out["action"] = torch.from_numpy(a.astype(np.float32, copy=False))
        if S.ACTION_TOKEN_EXT in raw:
            t = _npy(raw[S.ACTION_TOKEN_EXT], bad, S.ACTION_TOKEN_EXT)
            if t.ndim != 1 or t.dtype.kind not in "iu":
                raise bad(S.ACTION_TOKEN_EXT, f"is {t.dtype} {t.shape}, expected int16 (27,)")
            out["action_token"] = torch.from_numpy(t.astype(np.int64))
        if S.META_EXT in raw:
            try:
                meta = json.loads(bytes(raw[S.META_EXT]))
            except ValueError as exc:
                raise bad(S.META_EXT, f"is not JSON ({exc})") from None
            if not isinstance(meta, dict):
                raise bad(S.META_EXT, "is not a JSON object")
            out["meta"] = meta
        else:
            out["meta"] = {}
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
            yield from (s for s in map(self.decoder, src) if s is not None)
            return
        # A sliding window: a new sample goes in as soon as the oldest comes out, so the threads
        # never wait for a whole window to drain (and for the consumer) before the next starts.
        ahead = 4 * self.threads
        with ThreadPoolExecutor(self.threads, thread_name_prefix="decode") as pool:
            pending: deque = deque()
            for raw in src:
                pending.append(pool.submit(self.decoder.decode, raw))
                if len(pending) >= ahead:
                    yield from self._text(pending.popleft().result())
            while pending:
                yield from self._text(pending.popleft().result())

    def _text(self, decoded: dict | None) -> Iterator[dict]:
        if decoded is not None:
            yield self.decoder.add_text(decoded)


def _npy(data, bad, ext: str) -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise bad(ext, f"is not a plain .npy array ({exc})") from None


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

    def __init__(self, cache_size: int = INDEX_CACHE_SHARDS, verify_hashes: bool = False):
        if cache_size < 1:
            raise ValueError(f"cache_size {cache_size}: at least 1")
        self.cache_size = cache_size
        self.verify_hashes = verify_hashes
        self._hashed: set[tuple[str, int, int]] = set()  # (path, size, mtime) checked already
        self._index: OrderedDict[str, tuple[mmap.mmap, memoryview, list]] = OrderedDict()

    def _shard(self, url: str, path: str) -> tuple[memoryview, list]:
        if url in self._index:
            self._index.move_to_end(url)
        else:
            try:
                if self.verify_hashes:
                    self._check_hash(path)
                # Checked whole first: an empty or cut file never gets mapped or read short.
                samples = [
                    (s.key, [(ext, off, n) for ext, (off, n) in s.members.items()])
                    for s in read_index(path)
                ]
                with open(path, "rb") as f:
                    mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except FileNotFoundError as exn:
                raise ShardNotFound(f"{url}: no such shard") from exn
            self._index[url] = (mapped, memoryview(mapped), samples)
            while len(self._index) > self.cache_size:
                self._evict(*self._index.popitem(last=False)[1][:2])
        _, view, samples = self._index[url]
        return view, samples

    def _check_hash(self, path: str) -> None:
        """The shard's sha256 against its manifest, once per file version in this process."""
        st = os.stat(path)
        version = (path, st.st_size, st.st_mtime_ns)
        if version not in self._hashed:
            check_shard_hash(path)
            self._hashed.add(version)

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
        done = short = False
        try:
            for sample in iter_stream_samples(stream, url):
                sample["__url__"] = url
                yield sample
            done = True
        except ShardTarError:
            short = True  # maybe because the command or download failed: its close says so
            raise
        except UserError:
            raise
        except Exception as exn:
            raise ShardReadError(f"{url}: cannot read the shard: {exn}") from exn
        finally:
            try:
                stream.close()  # a pipe's close checks its command's exit status
            except Exception as exn:
                if done or short:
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
        return {
            "cache_size": self.cache_size,
            "verify_hashes": self.verify_hashes,
            "_hashed": set(),
            "_index": OrderedDict(),
        }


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
    bad_samples: str = "raise",
    verify_hashes: bool = False,
) -> IterableDataset:
    """The training pipeline (module docstring) over one or several shard sets.

    ``sources``: shard folders, shard URLs (local paths or any URL webdataset opens, braces
    expanded) or lists of them; ``weights``: mixing weights, equal when None. ``batch_size=None``
    yields single samples. ``resampled=False`` reads each (node, worker) share of every set once,
    in order (for checks), then stops when a set runs out. ``decode_threads``: samples decoded at
    once per reader (:class:`ThreadedDecode`). ``instructions``: per set, the folder (or URL) of its
    ``instructions.json``, None for the default (the set's folder, else beside its first shard).
    ``index_cache_shards``: local shards whose index and map each reader keeps (an LRU).
    ``bad_samples``: ``"raise"`` (:class:`SampleDecodeError`) or ``"skip"`` a sample with a member
    that does not decode (module docstring). ``verify_hashes``: check each local shard's sha256
    against its folder's ``manifest.json`` when a reader first opens it (one extra read of the
    file per process; raises ``schemas.verify.VerifyError`` naming the shard on a mismatch).

    A URL whose scheme nothing reads, or an ``s3://`` one without s3fs, raises here (a
    :class:`UserError` naming it); a shard that cannot be read raises :class:`ShardReadError`, one
    that is not a whole tar :class:`ShardTarError`.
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
        raw = wds.DataPipeline(shards, MappedTarSamples(index_cache_shards, verify_hashes))
        sets.append(_Tagged(raw, i))
    stream = sets[0] if len(sets) == 1 else _Mix(sets, weights, seed)
    stages: list[Any] = [stream]
    if shuffle > 1:
        stages.append(wds.shuffle(shuffle, initial=min(shuffle, 256), seed=seed))
    decoder = SampleDecoder(texts, augment_instructions, seed, bad_samples=bad_samples)
    stages.append(ThreadedDecode(decoder, decode_threads))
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
            self.index += [(u, s.key, s.members) for s in read_index(url)]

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
        sample = self.decoder(self.raw(i % len(self)))
        assert sample is not None  # the decoder raises (bad_samples="raise")
        return sample
