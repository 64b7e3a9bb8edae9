# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""shard.loader on real shards: batches, instruction join, mixing by weight, pickle refused."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from collections import Counter

import numpy as np
import pytest
import torch
import webdataset as wds
from test_shard_support import labelled_episodes, written_shards  # noqa: F401 (fixtures)

from schemas import shard_format as S
from schemas.shard_tar import ShardTarWriter, iter_samples
from shard.loader import (
    ResampledShardShare,
    ShardMapDataset,
    UnsafeSampleError,
    make_train_dataset,
)


def test_batches_have_the_documented_keys_shapes_and_dtypes(written_shards):
    out, _ = written_shards
    plain = json.loads((out / S.INSTRUCTIONS_FILE).read_text())
    aug = json.loads((out / S.INSTRUCTIONS_AUGMENTED_FILE).read_text())
    ds = make_train_dataset(out, batch_size=4, shuffle=64, seed=3)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=0)
    batch = next(iter(loader))
    assert batch["image"].shape == (4, 384, 768, 3) and batch["image"].dtype == torch.uint8
    assert batch["action"].shape == (4, 24, 20) and batch["action"].dtype == torch.float32
    assert "action_token" not in batch  # no tokenizer was given
    for text, meta in zip(batch["instruction"], batch["meta"], strict=True):
        assert text == plain[meta["sub_task_instruction_key"]]

    augmented = make_train_dataset(out, batch_size=None, shuffle=0, augment_instructions=True)
    texts = Counter()
    for sample, _ in zip(augmented, range(60), strict=False):
        key = sample["meta"]["sub_task_instruction_key"]
        assert sample["instruction"] in aug[key]
        texts[sample["instruction"] == plain[key]] += 1
    assert texts[False] > 0 and texts[True] > 0  # variants drawn, not only the sentence


def test_threaded_decode_keeps_the_order_and_the_seeded_texts(written_shards):
    out, _ = written_shards

    def first(threads: int) -> list:
        ds = make_train_dataset(
            out,
            batch_size=None,
            shuffle=0,
            resampled=False,
            augment_instructions=True,
            seed=11,
            decode_threads=threads,
        )
        return [
            (s["__key__"], s["instruction"], s["image"].numpy().tobytes())
            for s, _ in zip(ds, range(40), strict=False)
        ]

    one = first(1)
    assert len(one) == 40 and len({key for key, _, _ in one}) == 40
    assert first(3) == one


def test_two_shard_sets_mix_in_the_asked_proportion(written_shards):
    out, _ = written_shards
    n, p = 600, 0.25
    ds = make_train_dataset(
        [out, out / "val"], weights=[p, 1 - p], batch_size=None, shuffle=16, seed=11
    )
    sets = Counter(sample["__set__"] for sample, _ in zip(ds, range(n), strict=False))
    share = sets[0] / n
    sigma = np.sqrt(p * (1 - p) / n)
    assert abs(share - p) < 4 * sigma, (share, sets)
    # the val set's samples are the val episodes'
    m = json.loads((out / S.MANIFEST_FILE).read_text())
    assert sets[1] > 0 and m["splits"]["val"]["episodes"]


def test_resampled_shards_are_split_by_node_and_worker(monkeypatch):
    urls = [f"shard-{i:06d}.tar" for i in range(8)]
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("WORKER", "1")
    monkeypatch.setenv("NUM_WORKERS", "2")
    drawn = {d["url"] for d, _ in zip(ResampledShardShare(urls, seed=0), range(200), strict=False)}
    assert drawn == {urls[3], urls[7]}  # reader 1 * 2 + 1 = 3 of 4 readers
    a = [d["url"] for d, _ in zip(ResampledShardShare(urls, seed=5), range(20), strict=False)]
    b = [d["url"] for d, _ in zip(ResampledShardShare(urls, seed=5), range(20), strict=False)]
    assert a == b


def test_a_pickle_member_is_refused(written_shards, tmp_path):
    out, _ = written_shards
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(out / S.INSTRUCTIONS_FILE, bad)
    samples = list(iter_samples(out / "shard-000000.tar"))[:3]
    buf = io.BytesIO()
    np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    samples[1]["extra.pyd"] = buf.getvalue()
    with open(bad / "shard-000000.tar", "wb") as f:
        sink = ShardTarWriter(f)
        for s in samples:
            sink.write(s)
        sink.close()
    with tarfile.open(bad / "shard-000000.tar") as tar:
        assert f"{samples[1]['__key__']}.extra.pyd" in tar.getnames()
    ds = make_train_dataset(bad, batch_size=None, shuffle=0, resampled=False)
    with pytest.raises(UnsafeSampleError, match=r"extra\.pyd.*pickle"):
        for _ in ds:
            pass
    with pytest.raises(UnsafeSampleError, match=samples[1]["__key__"]):
        ShardMapDataset(bad)[1]
    assert ShardMapDataset(bad)[0]["action"].shape == (24, 20)


def test_map_style_view_matches_plain_webdataset(written_shards):
    out, account = written_shards
    view = ShardMapDataset(out)
    assert len(view) == account.samples["train"]
    raw = list(wds.WebDataset(str(out / "shard-000001.tar"), shardshuffle=False))
    first = account.manifest.shards[0].samples
    for j in (0, len(raw) - 1):
        item = view[first + j]
        assert item["__key__"] == raw[j]["__key__"]
        a = np.load(io.BytesIO(raw[j][S.ACTION_EXT]), allow_pickle=False)
        assert torch.equal(item["action"], torch.from_numpy(a))
        assert item["image"].shape == (384, 768, 3)
        assert isinstance(item["instruction"], str) and item["instruction"]
    with pytest.raises(IndexError):
        view[len(view)]
