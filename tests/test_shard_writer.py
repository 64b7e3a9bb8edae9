"""Writing shards: ``schemas.shard_tar.ShardTarWriter`` writes tarfile's bytes, and
``shard.writer.RollingShards`` closes shards in a background thread, in order; a failed close stops
the run and leaves no shard after it in place."""

from __future__ import annotations

import hashlib
import io
import tarfile

import numpy as np
import pytest
import webdataset as wds

from schemas import shard_format as S
from schemas.shard_tar import TAR_FORMAT, ShardTarWriter, member_info, ordered_exts
from shard.writer import RollingShards


def _sample(i: int) -> dict:
    return {"__key__": f"ep_{i:06d}", "image.jpg": bytes([i % 256]) * 700, "meta.json": b"{}"}


def test_shards_close_in_order_and_read_back(tmp_path):
    closed: list[dict] = []
    sink = RollingShards(tmp_path, max_samples=3, max_bytes=1 << 30, on_close=closed.append)
    for i in range(10):
        sink.write(_sample(i))
    sink.close_shard()
    sink.shutdown()
    assert [c["name"] for c in closed] == [S.shard_name(i) for i in range(4)]
    assert [c["samples"] for c in closed] == [3, 3, 3, 1]
    assert not list(tmp_path.glob("*.tmp"))
    for c in closed:
        data = (tmp_path / c["name"]).read_bytes()
        assert (
            c["bytes"] == len(data) and c["sha256"] == "sha256:" + hashlib.sha256(data).hexdigest()
        )
    urls = [str(tmp_path / c["name"]) for c in closed]
    keys = [s["__key__"] for s in wds.WebDataset(urls, shardshuffle=False)]
    assert keys == [f"ep_{i:06d}" for i in range(10)]


class Refused(Exception):
    pass


def test_a_failed_close_is_raised_and_no_later_shard_goes_in_place(tmp_path):
    closed: list[str] = []

    def on_close(entry: dict) -> None:
        if entry["name"] == S.shard_name(1):
            raise Refused(entry["name"])
        closed.append(entry["name"])

    sink = RollingShards(tmp_path, max_samples=2, max_bytes=1 << 30, on_close=on_close)
    with pytest.raises(Refused):
        for i in range(40):
            sink.write(_sample(i))
        sink.close_shard()
        sink.flush()
    sink.abandon()
    # Shard 1 was renamed before its on_close refused it; nothing after it is in place.
    assert closed == [S.shard_name(0)]
    assert sorted(p.name for p in tmp_path.iterdir()) == [S.shard_name(0), S.shard_name(1)]


def test_the_tar_bytes_are_tarfiles(tmp_path):
    """ShardTarWriter writes what ``tarfile`` writes for the same members (the format's rule)."""
    rng = np.random.default_rng(0)
    samples = [
        {"__key__": f"sim-000001_ep0000_{i:06d}", **members}
        for i, members in enumerate(
            [
                {"image.jpg": b"", "meta.json": b"{}"},
                {"image.jpg": rng.bytes(511), "action.npy": rng.bytes(512)},
                {"image.jpg": rng.bytes(513), "meta.json": rng.bytes(10_240), "x.txt": b"a"},
                {"action_token.npy": rng.bytes(77_777), "image.jpg": rng.bytes(1)},
            ]
        )
    ]
    ours = io.BytesIO()
    writer = ShardTarWriter(ours)
    for sample in samples:
        writer.write(sample)
        assert writer.bytes_written == len(ours.getvalue())
    writer.close()
    reference = io.BytesIO()
    with tarfile.open(fileobj=reference, mode="w", format=TAR_FORMAT) as tar:
        for sample in samples:
            for ext in ordered_exts(k for k in sample if k != "__key__"):
                data = sample[ext]
                tar.addfile(member_info(f"{sample['__key__']}.{ext}", len(data)), io.BytesIO(data))
    assert ours.getvalue() == reference.getvalue()
