"""Out-of-range chunks are never silent: flagged and clamped by the encoder, counted per shard in
manifest.json, warned about and refused by ``umi tokenizer encode`` / ``umi shard --tokenizer``,
and reported per dim as a fraction of chunks by ``umi bounds``. Real tar shards, read back by
webdataset; a real (tiny) trained checkpoint."""

from __future__ import annotations

import io
import json
import warnings

import numpy as np
import pytest
import torch
import webdataset as wds
from test_tokenizer_helpers import synthetic_chunks, tiny_config, write_shards
from typer.testing import CliRunner

from schemas.action_bounds import RANGE_MARGIN_FRACTION, chunk_range
from schemas.actions import NORMALIZED_DIMS
from schemas.shard_manifest import read_manifest
from schemas.versioning import SHARD_MANIFEST
from shard import cli as shard_cli
from tokenizer import Tokenizer
from tokenizer.api import OutOfRangeWarning, TokenError
from tokenizer.cli import app as tokenizer_app
from tokenizer.config import TrainConfig
from tokenizer.encode_shards import OutOfRangeError, encode_shards
from tokenizer.train import train
from umi.wiring import _tokenize

torch.set_num_threads(1)
runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
X = 0  # right.pos.x


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("range")
    chunks = synthetic_chunks(150, seed=5)
    shards = write_shards(root / "src", {"ep-a": chunks[:90], "ep-b": chunks[90:]}, per_shard=40)
    cfg = TrainConfig(steps=4, batch_size=16, warmup_steps=1, checkpoint_every=0, threads=1)
    train(shards, root / "ck", tiny_config(), cfg, resume=False)
    return root, chunks, Tokenizer.load(root / "ck")


def _pushed(tok: Tokenizer, chunks: np.ndarray, fraction: float) -> np.ndarray:
    """Chunks whose right x position reaches ``fraction`` of the trained range past the max."""
    lo, hi = tok.stats.action.min[X], tok.stats.action.max[X]
    out = chunks.copy()
    out[:, :, X] += hi + fraction * (hi - lo) - out[:, :, X].max(axis=1, keepdims=True)
    return out


def test_margin_decides_per_chunk_and_dim(setup):
    _, chunks, tok = setup
    base = chunks[:10]
    inside = _pushed(tok, base, 0.8 * RANGE_MARGIN_FRACTION)
    outside = _pushed(tok, base, 1.2 * RANGE_MARGIN_FRACTION)
    assert tok.range_check(inside).in_range.all()
    check = tok.range_check(outside)
    assert not check.in_range.any() and check.out_of_range == 10 and check.fraction_out == 1.0
    assert check.by_dim()["right.pos.x"] == 10
    assert sum(check.by_dim().values()) == 10  # no other dim is blamed
    assert check.coverage()["right.pos.x"] == 0.0 and check.coverage()["left.pos.x"] == 1.0
    assert np.allclose(check.excess, 1.2 * RANGE_MARGIN_FRACTION, rtol=1e-3)
    # a wider margin takes them in; rotation dims are never bounded
    assert chunk_range(outside, tok.stats, 2 * RANGE_MARGIN_FRACTION).in_range.all()
    assert not chunk_range(outside, tok.stats).outside[:, [3, 4, 5, 6, 7, 8]].any()


def test_encode_clamps_flags_warns_or_refuses(setup):
    _, chunks, tok = setup
    mixed = chunks[:20].copy()
    mixed[5:8, :, NORMALIZED_DIMS[0]] *= 30  # 30x the x motion: far outside
    enc = tok.encode_checked(mixed)
    assert enc.out_of_range == 3 and list(np.flatnonzero(~enc.in_range)) == [5, 6, 7]
    # in-range chunks get the tokens they always had; the others those of their clamped self
    ok = np.flatnonzero(enc.in_range)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about for in-range chunks
        assert np.array_equal(enc.tokens[ok], tok.encode(mixed[ok]))
        assert np.array_equal(enc.tokens[5:8], tok.encode(enc.range.clamp(mixed[5:8])))
    clamped = enc.range.clamp(mixed[5:8])
    assert (clamped[..., X] <= enc.range.hi[X] + 1e-6).all() and clamped[..., X].max() < 1
    with pytest.warns(OutOfRangeWarning, match=r"3 of 20 chunk\(s\) \(15.0 %\).*right.pos.x"):
        tokens = tok.encode(mixed)
    assert np.array_equal(tokens, enc.tokens)
    kept = tok.encode_checked(mixed, "keep")
    assert kept.out_of_range == 3 and not np.array_equal(kept.tokens[5:8], enc.tokens[5:8])
    with pytest.raises(TokenError, match="chunk 5 in right.pos.x"):
        tok.encode_checked(mixed, "error")


def _far_shards(setup, tmp_path, n_far: int):
    root, chunks, _ = setup
    far = chunks[:40].copy()
    far[:n_far, :, X] *= 30
    return write_shards(tmp_path / "s", {"ep-a": chunks[:40], "ep-far": far}, per_shard=40)


def test_encode_shards_refuses_then_counts_per_shard(setup, tmp_path):
    root, _, tok = setup
    shards = _far_shards(setup, tmp_path, n_far=6)  # 6 of 80 samples (7.5 %), all in shard 1
    before = {p.name: p.read_bytes() for p in shards.glob("shard-*.tar")}
    with pytest.raises(OutOfRangeError, match=r"6 of 80 samples \(7.5 %\).*shard-000001.tar"):
        encode_shards(shards, root / "ck")
    assert {p.name: p.read_bytes() for p in shards.glob("shard-*.tar")} == before  # untouched
    with pytest.raises(OutOfRangeError):
        encode_shards(shards, root / "ck", max_out_of_range=0.05)
    rep = encode_shards(shards, root / "ck", max_out_of_range=0.1)
    assert rep.out_of_range == 6 and rep.out_of_range_by_shard == {"shard-000001.tar": 6}
    assert rep.out_of_range_fraction == pytest.approx(6 / 80)
    manifest = read_manifest(shards / "manifest.json")
    assert manifest.schema_version == SHARD_MANIFEST == "1.2"
    counts = {e.name: e.tokenizer_out_of_range for e in manifest.shards}
    assert counts["shard-000000.tar"].samples == 0 and counts["shard-000000.tar"].by_dim == {}
    assert counts["shard-000001.tar"].samples == 6
    assert counts["shard-000001.tar"].by_dim == {"right.pos.x": 6}
    assert counts["shard-000001.tar"].margin_fraction == RANGE_MARGIN_FRACTION
    # the tokens written are those of the clamped chunks, read back by webdataset
    for sample in wds.WebDataset(str(shards / "shard-000001.tar"), shardshuffle=False):
        action = np.load(io.BytesIO(sample["action.npy"]), allow_pickle=False)
        tokens = np.load(io.BytesIO(sample["action_token.npy"]), allow_pickle=False)
        assert np.array_equal(tokens, tok.encode_checked(action).tokens)
    # a re-run skips the shards and keeps the counts
    again = encode_shards(shards, root / "ck")
    assert again.written == [] and again.out_of_range == 6


def test_cli_encode_warns_refuses_and_allows(setup, tmp_path):
    root, _, _ = setup
    shards = _far_shards(setup, tmp_path, n_far=6)
    args = ["encode", str(shards), "--tokenizer", str(root / "ck")]
    r = runner.invoke(tokenizer_app, args)
    assert r.exit_code == 2, r.output
    assert "error:" in r.output and "7.5 %" in r.output and "--allow-out-of-range" in r.output
    assert "tokenizer_out_of_range" not in (shards / "manifest.json").read_text()
    r = runner.invoke(tokenizer_app, [*args, "--allow-out-of-range"])
    assert r.exit_code == 0, r.output
    assert "warning:" in r.output and "6 of 80 samples (7.50 %)" in r.output
    # 1 of 80 is over the default 1 %: refused; under a threshold raised to 2 %: encoded, and
    # still warned about
    shards2 = _far_shards(setup, tmp_path / "b", n_far=1)
    r = runner.invoke(tokenizer_app, ["encode", str(shards2), "--tokenizer", str(root / "ck")])
    assert r.exit_code == 2 and "1.2 %" in r.output, r.output
    r = runner.invoke(
        tokenizer_app,
        ["encode", str(shards2), "--tokenizer", str(root / "ck"), "--max-out-of-range", "0.02"],
    )
    assert r.exit_code == 0 and "1 of 80 samples (1.25 %)" in r.output, r.output


def test_shard_tokenize_join_refuses_unless_allowed(setup, tmp_path):
    root, _, _ = setup
    shards = _far_shards(setup, tmp_path, n_far=6)
    with pytest.raises(OutOfRangeError):
        _tokenize(root / "ck", shards, False)
    _tokenize(root / "ck", shards, True)
    assert (
        sum(
            e.tokenizer_out_of_range.samples for e in read_manifest(shards / "manifest.json").shards
        )
        == 6
    )


def test_bounds_reports_fraction_of_chunks_per_dim(setup, tmp_path):
    root, _, tok = setup
    shards = _far_shards(setup, tmp_path, n_far=6)
    r = runner.invoke(shard_cli.app, ["bounds", str(root / "ck"), str(shards), "--json"])
    # the folder's stats.json (training episode only) is inside: the chunks say otherwise
    assert r.exit_code == 1, r.output
    doc = json.loads(r.output)
    assert doc["covered"] is False and doc["problems"] == []
    assert doc["chunks"] == 80 and doc["chunk_fraction_inside"] == pytest.approx(74 / 80)
    by_dim = doc["chunk_fraction_inside_by_dim"]
    assert by_dim["right.pos.x"] == pytest.approx(74 / 80)
    assert all(v == 1.0 for k, v in by_dim.items() if k != "right.pos.x")
    r = runner.invoke(shard_cli.app, ["bounds", str(root / "ck"), str(shards)])
    assert r.exit_code == 1 and "92.50 %" in r.output and "right.pos.x" in r.output, r.output
    # the training data itself: every chunk of the training episode inside
    inside = write_shards(tmp_path / "in", {"ep-a": setup[1][:40]})
    doc = json.loads(
        runner.invoke(shard_cli.app, ["bounds", str(root / "ck"), str(inside), "--json"]).output
    )
    assert doc["chunk_fraction_inside"] == 1.0
