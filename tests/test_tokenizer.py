"""RVQ tokenizer: model, quantiser, training, checkpoints, API, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_tokenizer_helpers import synthetic_chunks, tiny_config, write_shards
from typer.testing import CliRunner

from schemas.stats import StatsDocument
from tokenizer import ConfigMismatchError, TokenError, Tokenizer, from_vlm_ids, to_vlm_ids
from tokenizer.checkpoint import CheckpointError, checkpoint_sha256, load_model
from tokenizer.config import ModelConfig, QuantizerConfig, TrainConfig
from tokenizer.metrics import chunk_errors
from tokenizer.model import ActionRVQ, token_layout
from tokenizer.quantizer import VectorQuantizer, l2norm
from tokenizer.sources import ChunkSet, load_episodes
from tokenizer.train import train

torch.set_num_threads(1)  # the CI machine is small and shared; one thread avoids thrashing


def _chunkset(chunks: np.ndarray) -> ChunkSet:
    return ChunkSet(
        chunks, np.zeros(len(chunks), int), ["ep"], StatsDocument.of_chunks(chunks, ["ep"]), ["ep"]
    )


@pytest.fixture(scope="module")
def chunks() -> np.ndarray:
    return np.concatenate([synthetic_chunks(300, seed) for seed in range(3)])


@pytest.fixture(scope="module")
def trained(tmp_path_factory, chunks):
    out = tmp_path_factory.mktemp("tok") / "ckpt"
    cfg = TrainConfig(
        steps=300,
        batch_size=64,
        warmup_steps=20,
        lr=5e-3,
        grad_clip=0.0,
        checkpoint_every=0,
        threads=1,
        init_chunks=512,
    )
    result = train(_chunkset(chunks), out, tiny_config(), cfg, resume=False)
    return out, result


def test_default_config_is_rdt2_layout():
    cfg = ModelConfig()
    assert cfg.num_tokens == 27 and cfg.num_latents == 3
    assert cfg.quantizer.codebook_size == 1024
    assert [g.depth for g in cfg.groups] == [6, 2, 1]
    layout = token_layout(cfg)
    assert [t["group"] for t in layout] == ["position"] * 18 + ["rotation"] * 6 + ["gripper"] * 3
    # latent-major, then depth
    assert [(t["latent"], t["depth"]) for t in layout[:7]] == [
        (0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (0, 5), (1, 0)
    ]  # fmt: skip
    assert [(t["latent"], t["depth"]) for t in layout[18:21]] == [(0, 0), (0, 1), (1, 0)]


def test_bad_config_is_refused():
    with pytest.raises(ConfigMismatchError, match="divisible"):
        ModelConfig(chunk_steps=20)


def test_tokens_shape_dtype_range(trained, chunks):
    tok = Tokenizer.load(trained[0])
    tokens = tok.encode(chunks)
    assert tokens.shape == (len(chunks), 27) and tokens.dtype == np.int16
    assert tokens.min() >= 0 and tokens.max() < 64
    one = tok.encode(chunks[0])
    assert one.shape == (27,) and np.array_equal(one, tokens[0])
    out = tok.decode(tokens)
    assert out.shape == chunks.shape and out.dtype == np.float32


def test_round_trip_error_bounded_on_training_data(trained, chunks):
    tok = Tokenizer.load(trained[0])
    recon = tok.decode(tok.encode(chunks))
    err = chunk_errors(chunks, recon)
    mean_chunk = np.broadcast_to(chunks.mean(axis=0), chunks.shape).copy()
    base = chunk_errors(chunks, mean_chunk)
    # The tiny 300-step model must beat "always predict the mean chunk" by far (measured:
    # position 0.014x, rotation 0.16x, gripper 0.075x of the mean predictor's error).
    assert err["pos_mm"].mean() < 0.05 * base["pos_mm"].mean()
    assert err["grip_mm"].mean() < 0.2 * base["grip_mm"].mean()
    assert err["rot_rad"].mean() < 0.35 * base["rot_rad"].mean()
    # Deeper prefixes refine position: 1 level is far worse than all 6 (measured 19x).
    shallow = chunk_errors(chunks, tok.decode(tok.encode(chunks), depth=1))
    assert shallow["pos_mm"].mean() > 5 * err["pos_mm"].mean()
    # Decoded rot6d columns are orthonormal (valid actions).
    r6 = recon[..., 3:9].astype(np.float64)
    assert np.allclose(np.linalg.norm(r6[..., :3], axis=-1), 1, atol=1e-4)
    assert np.allclose((r6[..., :3] * r6[..., 3:]).sum(-1), 0, atol=1e-4)


def test_training_reports_and_val(trained):
    _, result = trained
    assert result.val is not None and result.val["decode_failures"] == 0
    assert result.val["random_decode_failures"] == 0
    m = result.metrics
    assert len(m["utilization"]) == 9 and len(m["perplexity"]) == 9
    assert np.isfinite(m["loss"])
    assert result.val["min_utilization"] > 0.5  # 64 codes, ~2.5k latents per level


def test_ema_and_dead_code_restart_revive_a_collapsed_codebook():
    torch.manual_seed(0)
    q = VectorQuantizer(8, QuantizerConfig(codebook_size=32, code_dim=4, dead_after_steps=3))
    with torch.no_grad():
        q.codebook.copy_(l2norm(torch.ones_like(q.codebook)))  # every code the same: collapsed
        q.embed_avg.copy_(q.codebook)
        q.initted.fill_(True)
    q.train()
    data = torch.randn(4096, 8)
    _, idx, _, _ = q(data[:512], update=False)
    assert idx.unique().numel() == 1  # collapsed: one code takes everything
    for _ in range(40):
        q(data[torch.randint(0, 4096, (256,))])
    _, idx, _, _ = q(data, update=False)
    assert idx.unique().numel() >= 28
    assert q.restarts >= 25  # most revived codes came back through restarts


def test_ema_moves_codes_to_their_cluster():
    q = VectorQuantizer(4, QuantizerConfig(codebook_size=2, code_dim=4, decay=0.9))
    centres = torch.tensor([[0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -0.2]])
    with torch.no_grad():
        q.project_in.weight.copy_(torch.eye(4))
        q.project_in.bias.zero_()
        start = torch.tensor([[0.2, 0.1, 0, 0, 1.0], [0, 0, 0.1, -0.1, 1.0]])  # (point, anchor)
        q.codebook.copy_(l2norm(start))
        q.embed_avg.copy_(q.codebook)
        q.initted.fill_(True)
    x = torch.cat([centres[0] + 0.01 * torch.randn(64, 4), centres[1] + 0.01 * torch.randn(32, 4)])
    q.train()
    for _ in range(60):
        q(x)
    # A code's point (inverse gnomonic) is where the level decodes it: on its cluster's centre.
    assert torch.allclose(q.points(q.codebook), centres, atol=0.01)


def test_save_reload_gives_identical_tokens(trained, chunks, tmp_path):
    ckpt, _ = trained
    a = Tokenizer.load(ckpt).encode(chunks)
    b = Tokenizer.load(ckpt).encode(chunks)
    assert np.array_equal(a, b)
    model, doc = load_model(ckpt)
    assert doc["stats"]["action"]["count"] == chunks.shape[0] * 24
    assert doc["num_tokens"] == 27 and doc["progress"]["done"]


def test_checkpoint_from_another_config_is_refused(trained):
    ckpt, _ = trained
    with pytest.raises(ConfigMismatchError, match="codebook_size"):
        Tokenizer.load(ckpt, expected=tiny_config(codebook_size=128))
    with pytest.raises(ConfigMismatchError, match="cannot resume.*latent_dim"):
        train(
            _chunkset(synthetic_chunks(60)),
            ckpt,
            ModelConfig(latent_dim=8),
            TrainConfig(steps=1, threads=1),
        )


def test_tampered_checkpoint_is_refused(trained, tmp_path):
    ckpt, _ = trained
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in ckpt.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    data = bytearray((bad / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (bad / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        Tokenizer.load(bad)
    with pytest.raises(CheckpointError, match="no config.json"):
        Tokenizer.load(tmp_path)


def test_resume_continues_from_the_checkpoint(tmp_path, chunks):
    cfg = TrainConfig(steps=6, batch_size=16, warmup_steps=2, checkpoint_every=3, threads=1)
    data = _chunkset(chunks[:100])
    first = train(data, tmp_path / "c", tiny_config(), cfg, resume=False)
    assert first.resumed_from == 0
    again = train(data, tmp_path / "c", tiny_config(), TrainConfig(**{**cfg.__dict__, "steps": 9}))
    assert again.resumed_from == 6 and again.steps == 9
    doc = json.loads((tmp_path / "c" / "config.json").read_text())
    assert doc["progress"] == {"step": 9, "total_steps": 9, "done": True}
    with pytest.raises(ConfigMismatchError, match="other stats"):
        train(_chunkset(chunks[100:200]), tmp_path / "c", tiny_config(), cfg)


def test_vlm_id_mapping_inverts():
    tokens = np.array([[0, 1, 1023], [512, 7, 1000]], dtype=np.int16)
    ids = to_vlm_ids(tokens, vocab_size=151936)
    assert ids[0, 0] == 151935 and ids[0, 2] == 151936 - 1024
    back = from_vlm_ids(ids, vocab_size=151936)
    assert back.dtype == np.int16 and np.array_equal(back, tokens)
    with pytest.raises(TokenError, match="outside the action range"):
        from_vlm_ids(np.array([5]), vocab_size=151936)
    with pytest.raises(TokenError, match="outside 0..1023"):
        to_vlm_ids(np.array([1024]), vocab_size=151936)


def test_bad_inputs_get_clear_errors(trained, chunks):
    tok = Tokenizer.load(trained[0])
    with pytest.raises(TokenError, match=r"\(24, 20\).*got shape \(3, 24, 19\)"):
        tok.encode(np.zeros((3, 24, 19), np.float32))
    nan = chunks[:4].copy()
    nan[2, 5, 7] = np.nan
    with pytest.raises(TokenError, match=r"non-finite.*\[2, 5, 7\]"):
        tok.encode(nan)
    with pytest.raises(TokenError, match="outside 0..63"):
        tok.decode(np.full((2, 27), 64))
    with pytest.raises(TokenError, match=r"\(N, 27\)"):
        tok.decode(np.zeros((2, 26), np.int16))
    with pytest.raises(TokenError, match="integers"):
        tok.decode(np.zeros((2, 27), np.float32))


def test_gradients_reach_what_learns():
    """Default: the encoder is the fixed linear path and only the decoders learn by gradient;
    with ``train_encoder`` or without the linear path, gradients reach the encoder CNN."""
    import dataclasses

    x = torch.randn(8, 24, 20)
    for linear, train_encoder in ((True, False), (True, True), (False, True)):
        cfg = dataclasses.replace(tiny_config(), linear_path=linear, train_encoder=train_encoder)
        model = ActionRVQ(cfg)
        model.init_codebooks(x)
        model.train()
        model(x).loss.backward()
        gm = model.groups[0]
        dec = gm.decoder.net[-1].proj.weight.grad
        assert dec is not None and float(dec.abs().sum()) > 0
        if not train_encoder:
            assert gm.encoder is None
            assert all(p.grad is None for p in gm.rvq.parameters())
            continue
        # The CNN's output layer (zero at the start with the linear path) gets a gradient.
        enc = gm.encoder.net[-1 if linear else 0]
        enc = enc.weight.grad if linear else enc.proj.weight.grad
        assert enc is not None and float(enc.abs().sum()) > 0


def test_episodes_source(sim_episodes):
    _, episodes_dir = sim_episodes
    data = load_episodes(episodes_dir, val_fraction=0.34)
    assert data.chunks.shape[1:] == (24, 20) and data.chunks.dtype == np.float32
    assert len(data.episode_ids) >= 2 and len(data.val_episodes) >= 1
    assert set(data.stats.episodes) == set(data.train_episodes)
    acc = data.account
    assert acc["chunks"] == len(data.chunks)
    dropped = acc.get("chunk_past_end", 0) + acc.get("invalid_pose_or_width", 0)
    assert dropped >= 24 * len(data.episode_ids)  # at least the last 24 frames of each episode
    assert np.isfinite(data.chunks).all()


def test_cli_train_eval_encode_export(tmp_path, chunks):
    from tokenizer.cli import app

    shards = write_shards(tmp_path / "shards", {"ep-a": chunks[:50], "ep-b": chunks[300:330]})
    # Wide and plain: rich wraps long paths in error messages at the terminal width.
    runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
    ck = tmp_path / "ck"
    r = runner.invoke(
        app,
        [
            "train", str(shards), "--out", str(ck), "--steps", "3", "--batch-size", "16",
            "--warmup-steps", "1", "--threads", "1",
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert (ck / "model.safetensors").exists() and "checkpoint" in r.output
    r = runner.invoke(app, ["eval", str(ck), str(shards), "-o", str(tmp_path / "e.json")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "e.json").read_text())["num_chunks"] == 30  # val episode
    r = runner.invoke(app, ["eval", str(ck), str(shards), "--json"])  # JSON alone on stdout
    assert r.exit_code == 0 and json.loads(r.stdout)["num_chunks"] == 30, r.output
    # ep-b (validation, frames 300-330) leaves ep-a's bounds: allowed, clamped and counted
    r = runner.invoke(app, ["encode", str(shards), "--tokenizer", str(ck), "--allow-out-of-range"])
    assert r.exit_code == 0, r.output
    assert "2 written" in r.output and "round trip: position p95" in r.output
    r = runner.invoke(app, ["export", str(ck), "-o", str(tmp_path / "exp")])
    assert r.exit_code == 0, r.output
    assert checkpoint_sha256(tmp_path / "exp") == checkpoint_sha256(ck)
    assert "| 0..17 | position |" in (tmp_path / "exp" / "README.md").read_text()
    assert not (tmp_path / "exp" / "optimizer.safetensors").exists()
    mc = tmp_path / "model.json"
    mc.write_text(json.dumps({"train_encoder": True, "quantizer": {"codebook_size": 64}}))
    base = ["train", str(shards), "--steps", "2", "--batch-size", "16", "--threads", "1"]
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "ck2"), "--model-config", str(mc)])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "ck2" / "config.json").read_text())
    assert doc["model"]["train_encoder"] and doc["model"]["quantizer"]["codebook_size"] == 64
    mc.write_text(json.dumps({"latent_dims": 8}))
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "ck3"), "--model-config", str(mc)])
    assert r.exit_code == 2 and "not a model config" in r.output and "latent_dims" in r.output
    r = runner.invoke(app, ["train", str(tmp_path / "nope"), "--out", str(ck)])
    assert r.exit_code == 2 and "no such file" in " ".join(r.output.split())
    r = runner.invoke(app, ["encode", str(shards), "--checkpoint", str(tmp_path)])  # old name
    assert r.exit_code == 2 and "not a tokenizer checkpoint" in " ".join(r.output.split())


def test_eval_on_episodes_holds_out_the_checkpoints_held_out_episodes(sim_episodes, tmp_path):
    from schemas.split import assign_split
    from tokenizer.cli import app
    from tokenizer.evaluate import eval_source
    from tokenizer.sources import episode_chunks

    _, episodes_dir = sim_episodes
    data = load_episodes(episodes_dir, val_fraction=0.34, seed=3)
    ck = tmp_path / "ck"
    cfg = TrainConfig(
        steps=2, batch_size=16, warmup_steps=1, checkpoint_every=0, threads=1, init_chunks=64,
        val_fraction=0.34, seed=3,
    )  # fmt: skip
    train(data, ck, tiny_config(), cfg, resume=False)
    doc = json.loads((ck / "config.json").read_text())
    assert doc["held_out_episodes"] == data.val_episodes
    counts = {e: len(c) for c, e, _ in map(episode_chunks, sorted(episodes_dir.glob("*.mcap")))}
    ids = sorted(e for e, n in counts.items() if n)
    # Say the checkpoint held out another episode than any default split would: eval holds out
    # exactly that one, read from config.json, not a split computed again.
    other = next(e for e in ids if e not in data.val_episodes)
    doc["held_out_episodes"] = [other]
    (ck / "config.json").write_text(json.dumps(doc))
    got, note = eval_source(ck, episodes_dir)
    assert got.val_episodes == [other] and len(got.val) == counts[other] and note == ""
    assert other not in got.train_episodes
    runner = CliRunner(env={"COLUMNS": "300", "NO_COLOR": "1", "TERM": "dumb"})
    r = runner.invoke(app, ["eval", str(ck), str(episodes_dir)])
    assert r.exit_code == 0, r.output
    assert f"{counts[other]} chunks (val)" in r.output and "held_out_episodes" not in r.output
    # A checkpoint from before held_out_episodes were recorded: the shared split rule with the
    # fraction and seed it was trained with, and a note on stderr saying so.
    del doc["held_out_episodes"]
    (ck / "config.json").write_text(json.dumps(doc))
    got, note = eval_source(ck, episodes_dir)
    assert got.val_episodes == sorted(assign_split(ids, 0.34, 3).val)
    assert "no held_out_episodes" in note and "seed=3" in note
    r = runner.invoke(app, ["eval", str(ck), str(episodes_dir)])
    assert r.exit_code == 0, r.output
    assert "records no held_out_episodes" in " ".join(r.output.split())


def test_anchored_codes_quantise_a_small_residual_as_small():
    """The direction of (v, anchor) tells v's length: three lengths along one direction get
    three codes, decoded to three lengths in the same order (a pure cosine code could not)."""
    torch.manual_seed(0)
    q = VectorQuantizer(2, QuantizerConfig(codebook_size=64, code_dim=2))
    data = l2norm(torch.randn(4096, 2)) * torch.rand(4096, 1) * 4  # every length from 0 to 4
    q.init_from(data)
    q.eval()
    direction = l2norm(torch.tensor([[1.0, 0.5]]))
    lengths = torch.tensor([[0.3], [1.5], [3.5]])
    idx, out = q.quantize(direction * lengths)
    assert idx.unique().numel() == 3
    back = out.norm(dim=-1)
    assert bool((back[1:] > back[:-1]).all())
    assert float(back[-1] / back[0]) > 5  # asked 11.7x; coarse with 64 codes


def test_residual_levels_shrink_what_they_quantise():
    """Each level estimates its own input, so the residual falls level by level."""
    from tokenizer.rvq import ResidualVQ

    torch.manual_seed(0)
    z = torch.randn(2048, 3, 8) * torch.linspace(2.0, 0.2, 8)  # unequal variances, like PCs
    rvq = ResidualVQ(8, 4, QuantizerConfig(codebook_size=64, code_dim=8))
    rvq.init_from(z)
    rvq.eval()
    idx = rvq.encode(z)
    with torch.no_grad():
        err = [float((z - rvq.decode(idx, depth=d)).square().sum(-1).mean()) for d in range(1, 5)]
    total = float(z.square().sum(-1).mean())
    assert err[0] < 0.4 * total
    assert all(b < 0.6 * a for a, b in zip(err, err[1:], strict=False)), err


def test_linear_path_is_an_isometry_and_exact_at_full_rank():
    """At initialisation (CNN corrections zero) the gripper group's 48 inputs fill its 3 x 16
    latents: the round trip is exact, and a latent-space change is the same change of output;
    with "block" components a latent sees only its own 8 steps."""
    import dataclasses

    from tokenizer.vqvae import GroupVQVAE

    torch.manual_seed(0)
    cfg = tiny_config()
    x = torch.randn(512, 24, 2).cumsum(1) * 0.1 + torch.rand(512, 1, 2)
    for kind in ("chunk", "block"):
        group = dataclasses.replace(cfg.groups[2], linear=kind)
        gm = GroupVQVAE(group, 16, 3, cfg.quantizer, 24, linear=True, encoder_fixed=True)
        gm.init_from_data(x)
        z = gm._in(x)
        assert z.shape == (512, 3, 16)
        assert torch.allclose(gm._out(z), x, atol=1e-4)
        dz = torch.randn_like(z) * 0.01
        moved = (gm._out(z + dz) - gm._out(z)).flatten(1).norm(dim=1)
        assert torch.allclose(moved, dz.flatten(1).norm(dim=1), rtol=1e-3)
        assert gm.encoder is None and not any(p.requires_grad for p in gm.rvq.parameters())
        bumped = x.clone()
        bumped[:, :8] += 0.05
        changed = (gm._in(bumped) - z).abs().amax(dim=(0, 2)) > 1e-4  # per latent
        assert changed.tolist() == ([True, True, True] if kind == "chunk" else [True, False, False])


def test_quantizer_dropout_decodes_chunks_from_depth_prefixes():
    from tokenizer.rvq import ResidualVQ

    torch.manual_seed(0)
    rvq = ResidualVQ(8, 4, QuantizerConfig(codebook_size=16, code_dim=4, dropout=1.0))
    z = torch.randn(256, 3, 8)
    rvq.init_from(z)
    rvq.train()
    out, idx, _, _ = rvq(z, update=False)
    prefixes = torch.stack([rvq.decode(idx, depth=d) for d in range(1, 5)])  # (4, B, 3, 8)
    match = (prefixes - out[None]).abs().amax(dim=(2, 3)) < 1e-5  # (4, B)
    assert bool(match.any(dim=0).all())  # every chunk is one prefix, the same for its latents
    used = match.float().argmax(dim=0)
    assert used.unique().numel() == 4  # and all four prefix lengths occur
    rvq.eval()
    out_eval, _, _, _ = rvq(z, update=False)
    assert torch.allclose(out_eval, prefixes[-1], atol=1e-5)  # no dropout outside training


def test_rarely_used_codes_are_restarted():
    torch.manual_seed(0)
    for rare, expect_restarts in ((0.0, False), (0.2, True)):
        q = VectorQuantizer(4, QuantizerConfig(codebook_size=8, code_dim=4, rare_fraction=rare))
        data = torch.randn(512, 4)
        q.init_from(data)
        with torch.no_grad():
            q.cluster_size.fill_(10.0)
            q.cluster_size[3] = 0.5  # used, but far under an even share (10)
        q.train()
        q(data[:64])
        assert (q.restarts > 0) == expect_restarts


def test_checkpoint_of_an_older_format_is_refused(trained, tmp_path):
    import shutil

    ckpt = tmp_path / "old"
    shutil.copytree(trained[0], ckpt)
    doc = json.loads((ckpt / "config.json").read_text())
    doc["format_version"] = "1.0"
    (ckpt / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="format_version '1.0'"):
        Tokenizer.load(ckpt)


def test_code_search_is_exact_argmax_with_lowest_index_ties():
    from tokenizer.quantizer import CodeSearch

    torch.manual_seed(0)
    for k in (1024, 100):  # 100: not a multiple of the two-stage argmax's group
        codes = l2norm(torch.randn(k, 9))
        e = torch.randn(5000, 9)  # more rows than a block
        sim = e.double() @ codes.double().t()
        got = sim.gather(1, CodeSearch(codes)(e)[:, None])[:, 0]
        assert torch.allclose(got, sim.amax(dim=1), rtol=0, atol=1e-6)
    dup = codes.clone()
    dup[70] = dup[5]  # codes 5 and 70 tie for every query; 40 and 41 share a group
    dup[41] = dup[40]
    assert CodeSearch(dup)(torch.stack([dup[5], dup[40]])).tolist() == [5, 40]


def test_code_search_tells_apart_codes_near_the_pole():
    """Anchored codes of small residuals sit near (0, ..., 0, 1), where their cosines differ by
    less than float32 resolves around 1; the search still finds the nearest."""
    from tokenizer.quantizer import CodeSearch

    points = torch.tensor([[1e-4, 0.0], [1.2e-4, 0.0], [0.0, 1e-4]])  # gnomonic points
    codes = l2norm(torch.cat([points, torch.ones(3, 1)], dim=1))
    queries = torch.tensor([[1.15e-4, 0.0, 1.0], [0.9e-4, 0.0, 1.0], [0.0, 1.1e-4, 1.0]])
    naive = (l2norm(queries) @ codes.t()).argmax(dim=1)
    assert naive[0] != 1  # float32 cosines cannot tell 1 from 0 (the test's premise)
    assert CodeSearch(codes)(queries).tolist() == [1, 0, 2]


def test_torchrun_ddp_reduces_codebook_statistics_across_ranks(tmp_path, chunks):
    """Two CPU ranks (gloo) under torchrun: code counts are summed over ranks before the EMA, so
    the saved EMA cluster sizes total twice one rank's assignments per step."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from safetensors.torch import load_file

    umi = Path(sys.executable).parent / "umi"
    if not umi.exists():
        pytest.skip(f"{umi}: the umi entry point is not installed in this environment")
    shards = write_shards(tmp_path / "shards", {"ep-a": chunks[:300], "ep-b": chunks[300:360]})
    mc = tmp_path / "model.json"
    # decay 0.5: the EMA forgets its start within the run; no restarts, which reset sizes.
    q = {"codebook_size": 64, "decay": 0.5, "rare_fraction": 0.0, "dead_after_steps": 10**6}
    mc.write_text(json.dumps({"quantizer": q}))
    ck = tmp_path / "ck"
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "--no-python", str(umi), "tokenizer", "train", str(shards), "--out", str(ck),
        "--steps", "12", "--batch-size", "16", "--threads", "1", "--checkpoint-every", "0",
        "--model-config", str(mc),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    state = load_file(str(ck / "model.safetensors"))
    per_step = 2 * 16 * 3  # ranks x batch x latents
    for name, sizes in state.items():
        if name.endswith("cluster_size"):
            assert abs(float(sizes.sum()) - per_step) < 1.0, (name, float(sizes.sum()))
    assert Tokenizer.load(ck).encode(chunks[:4]).shape == (4, 27)


def test_fast_takes_chunks_far_outside_its_training_range():
    """Real motion beyond the fitted DCT range (the D007 fold of the benchmark crashed FAST's
    encoder): its integers are clipped into the BPE alphabet, so it encodes and decodes to finite
    motion (with the large error the benchmark counts); chunks inside the range round-trip."""
    from tokenizer.fast import FastTokenizer

    train = synthetic_chunks(300, seed=1)
    fast = FastTokenizer.fit(train, scale=10.0, vocab_size=1024)
    inside = fast.decode(fast.encode(train[:20]))[0]
    far = train[:20].copy()
    far[..., :9] *= 1e5  # positions and rotations far beyond anything trained
    tokens = fast.encode(far)
    decoded, failed = fast.decode(tokens)
    assert len(tokens) == 20 and decoded.shape == far.shape
    assert np.isfinite(decoded).all() and not failed.all()  # in the alphabet: BPE decodes it
    assert np.abs(inside - train[:20]).max() < np.abs(decoded - far).max()
