"""encode_shards and the shard source: real tar files written by webdataset, read back by it."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile

import numpy as np
import pytest
import torch
import webdataset as wds
from test_tokenizer_helpers import synthetic_chunks, tiny_config, write_shards

from schemas.shard_format import validate_sample
from tokenizer import Tokenizer
from tokenizer.config import TrainConfig
from tokenizer.encode_shards import encode_shards
from tokenizer.metrics import chunk_errors
from tokenizer.sources import SourceError, find_shards, load_shards, load_source
from tokenizer.train import train

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    # ep-b (validation) steps past ep-a's bounds: these tests are about tokens and manifests, so
    # out-of-range chunks are allowed (tests/test_tokenizer_range.py covers the refusal).
    root = tmp_path_factory.mktemp("shards")
    chunks = synthetic_chunks(150, seed=5)
    shards = write_shards(root / "src", {"ep-a": chunks[:60], "ep-b": chunks[60:90]}, per_shard=40)
    cfg = TrainConfig(steps=4, batch_size=16, warmup_steps=1, checkpoint_every=0, threads=1)
    train(shards, root / "ck1", tiny_config(), cfg, resume=False)
    train(
        shards,
        root / "ck2",
        tiny_config(),
        TrainConfig(**{**cfg.__dict__, "seed": 1}),
        resume=False,
    )
    return root, shards


def _copy(src, dst):
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _members(path):
    with tarfile.open(path) as tar:
        return [(m.name, m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in tar]


def test_load_shards_reads_actions_and_split(setup):
    _, shards = setup
    data = load_source(shards)
    assert data.chunks.shape == (90, 24, 20)
    assert data.train_episodes == ["ep-a"] and data.val_episodes == ["ep-b"]
    assert len(data.val) == 30
    assert data.stats.episodes == ("ep-a",)


def test_encode_shards_adds_tokens_and_updates_manifest(setup, tmp_path):
    root, src = setup
    shards = _copy(src, tmp_path / "s")
    before = {p.name: _members(p) for p in shards.glob("shard-*.tar")}
    rep = encode_shards(shards, root / "ck1", allow_out_of_range=True)
    assert len(rep.written) == 3 and rep.samples == 90
    tok = Tokenizer.load(root / "ck1")
    manifest = json.loads((shards / "manifest.json").read_text())
    assert manifest["tokenizer"] == {
        "name": "ck1",
        "checkpoint_sha256": tok.checkpoint_id,
        "num_tokens": 27,
        "codebook_size": 64,
    }
    n = 0
    for entry in manifest["shards"]:
        path = shards / entry["name"]
        data = path.read_bytes()
        assert entry["bytes"] == len(data)
        assert entry["sha256"] == "sha256:" + hashlib.sha256(data).hexdigest()
        members = _members(path)
        # The old members keep their order and headers; each sample's tokens follow it, with the
        # header fields of its action member.
        old = before[entry["name"]]
        assert [m for m in members if not m[0].endswith("action_token.npy")] == old
        for i in range(0, len(members), 4):
            key = members[i][0].split(".")[0]
            assert [m[0] for m in members[i : i + 4]] == [
                f"{key}.image.jpg", f"{key}.action.npy", f"{key}.meta.json",
                f"{key}.action_token.npy",
            ]  # fmt: skip
            assert members[i + 3][1:] == members[i + 1][1:] == (0, 0, 0, "", "", 0o644)
        for sample in wds.WebDataset(str(path), shardshuffle=False):
            assert validate_sample(sample, entry["name"], require_tokens=True) == []
            tokens = np.load(io.BytesIO(sample["action_token.npy"]), allow_pickle=False)
            action = np.load(io.BytesIO(sample["action.npy"]), allow_pickle=False)
            assert tokens.dtype == np.int16 and tokens.shape == (27,)
            assert np.array_equal(tokens, tok.encode(action))
            n += 1
        # The round trip recorded per shard: each sample's mean position error, its worse arm.
        actions = np.stack(
            [
                np.load(io.BytesIO(s["action.npy"]))
                for s in wds.WebDataset(str(path), shardshuffle=False)
            ]
        )
        err = chunk_errors(actions, tok.decode(tok.encode(actions)))["pos_mm"].mean(1).max(1)
        rt = entry["round_trip_pos_mm"]
        assert rt["mean"] == pytest.approx(err.mean()) and rt["max"] == pytest.approx(err.max())
        assert rt["mean"] <= rt["p95"] <= rt["max"]
    assert n == 90
    assert rep.heldout_pos_mm_p95 is not None and rep.worst_pos_mm_p95 is not None
    assert rep.unlike_training == []  # the data the checkpoint was trained and validated on


def test_encode_shards_reports_motion_unlike_the_training_data(setup, tmp_path):
    root, _ = setup
    chunks = synthetic_chunks(40, seed=9)
    chunks[..., [0, 1, 2, 10, 11, 12]] *= 30  # 30x the motion: inside no trained distribution
    shards = write_shards(tmp_path / "far", {"ep-far": chunks})
    rep = encode_shards(shards, root / "ck1", allow_out_of_range=True)
    assert rep.unlike_training == [p.relative_to(shards).as_posix() for p in find_shards(shards)]
    assert rep.worst_pos_mm_p95 > 3 * rep.heldout_pos_mm_p95
    # skipped shards keep their figures
    again = encode_shards(shards, root / "ck1", allow_out_of_range=True)
    assert again.written == [] and again.unlike_training == rep.unlike_training


def test_encode_shards_is_idempotent_deterministic_and_replaces(setup, tmp_path):
    root, src = setup
    shards = _copy(src, tmp_path / "s")
    encode_shards(shards, root / "ck1", allow_out_of_range=True)
    first = {p.name: p.read_bytes() for p in shards.glob("shard-*.tar")}
    again = encode_shards(shards, root / "ck1", allow_out_of_range=True)
    assert again.written == [] and len(again.skipped) == 3
    # A forced rewrite (the manifest forgot the checkpoint) gives byte-identical shards.
    manifest = json.loads((shards / "manifest.json").read_text())
    for e in manifest["shards"]:
        del e["tokenizer_checkpoint_sha256"]
    (shards / "manifest.json").write_text(json.dumps(manifest))
    assert len(encode_shards(shards, root / "ck1", allow_out_of_range=True).written) == 3
    assert {p.name: p.read_bytes() for p in shards.glob("shard-*.tar")} == first
    # Another checkpoint replaces the tokens: still one token member per sample.
    rep = encode_shards(shards, root / "ck2", allow_out_of_range=True)
    assert len(rep.written) == 3
    tok2 = Tokenizer.load(root / "ck2")
    for path in shards.glob("shard-*.tar"):
        names = [m[0] for m in _members(path)]
        assert sum(n.endswith("action_token.npy") for n in names) == len(names) // 4
        for sample in wds.WebDataset(str(path), shardshuffle=False):
            action = np.load(io.BytesIO(sample["action.npy"]), allow_pickle=False)
            tokens = np.load(io.BytesIO(sample["action_token.npy"]), allow_pickle=False)
            assert np.array_equal(tokens, tok2.encode(action))
    assert not list(shards.glob("*.tmp"))


def test_bad_shard_folders_get_clear_errors(setup, tmp_path):
    root, src = setup
    shards = _copy(src, tmp_path / "s")
    (shards / "stats.json").unlink()
    with pytest.raises(SourceError, match="stats.json.*no stats.json"):
        load_shards(shards)
    (shards / "manifest.json").unlink()
    with pytest.raises(SourceError, match="no manifest.json"):
        encode_shards(shards, root / "ck1")
    bad = _copy(src, tmp_path / "b")
    with open(bad / "shard-000000.tar", "wb") as f:
        w = wds.TarWriter(f, mtime=0)
        w.write({"__key__": "x_000001", "action.npy": b"not an npy", "meta.json": b"{}"})
        w.close()
    with pytest.raises(SourceError, match="shard-000000.tar: member x_000001.action.npy"):
        load_shards(bad)
