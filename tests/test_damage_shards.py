"""Damaged shards, manifests, stats and tokenizer checkpoints through every command that reads them.

Each artifact is damaged four ways (truncated, zero bytes, bit-flipped, the wrong type of file) and
run through the loader, ``umi tokenizer encode/eval/train``, ``umi view``, ``umi bounds``,
``umi verify`` and a re-run of ``umi shard``: each gives a clear error (exit 2) or a failure record
(exit 1) naming the file, never a traceback, never rewrites what it could not read whole, and the
rest of the batch goes on. One small shard set (3 real tar shards written by
``schemas.shard_tar.ShardTarWriter``, 90 samples) and one tiny checkpoint per module.
"""

# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
from __future__ import annotations

import itertools
import json
import shutil
import tarfile
from dataclasses import replace

import pytest
import torch
import webdataset as wds
from test_shard_support import labelled_episodes, shard_options, written_shards  # noqa: F401
from test_tokenizer_helpers import synthetic_chunks, tiny_config, write_shards
from typer.testing import CliRunner

from schemas import catalog
from schemas.hashing import sha256_file
from schemas.shard_manifest import read_manifest, write_manifest
from schemas.shard_tar import ShardTarError, ShardTarWriter, iter_stream_samples, read_index
from schemas.verify import VerifyError, verify_episodes, verify_shards
from schemas.versioning import SHARD_MANIFEST
from shard.loader import SampleDecodeError, ShardMapDataset, make_train_dataset
from tokenizer.config import TrainConfig
from tokenizer.train import train
from umi.cli import app

torch.set_num_threads(1)
runner = CliRunner(env={"COLUMNS": "250", "NO_COLOR": "1", "TERM": "dumb"})
SHARD = "shard-000001.tar"  # the middle shard of three: one before it and one after go on
DAMAGE = ("truncated", "zero_byte", "bit_flipped", "wrong_type")


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """(shard folder, checkpoint, train result): 3 shards of 40/40/10 samples, ep-a and ep-b."""
    root = tmp_path_factory.mktemp("damage")
    chunks = synthetic_chunks(150, seed=5)
    shards = write_shards(root / "shards", {"ep-a": chunks[:60], "ep-b": chunks[60:90]})
    (shards / "instructions.json").write_text(json.dumps({"ep-a/s0": "a", "ep-b/s0": "b"}))
    cfg = TrainConfig(steps=4, batch_size=16, warmup_steps=1, checkpoint_every=0, threads=1)
    result = train(shards, root / "ckpt", tiny_config(), cfg, resume=False)
    return shards, root / "ckpt", result


def damage(path, how: str) -> None:
    """Damage a file in place: cut in its middle, emptied, bytes flipped in its middle, or
    replaced by another kind of file (JSON where a tar is expected, a tar where JSON is)."""
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2 + 100]
    elif how == "zero_byte":
        data = bytearray()
    elif how == "bit_flipped":
        mid = len(data) // 2
        if path.suffix == ".tar":  # a header in the middle (a flip in JPEG data can go unnoticed)
            with tarfile.open(path) as tar:
                mid = [m.offset for m in tar.getmembers()][len(tar.getmembers()) // 2]
        for i in range(mid, mid + 16):
            data[i] ^= 0xA5
    else:
        data = bytearray(b'{"not": "a tar"}' if path.suffix == ".tar" else (b"\0" * 1024))
    path.write_bytes(bytes(data))


def copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def cli(*args: str):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output and result.exit_code != 70, result.output
    return result


@pytest.mark.parametrize("how", DAMAGE)
def test_tar_readers_refuse_a_damaged_shard_naming_it(clean, tmp_path, how):
    shards, _, _ = clean
    folder = copy(shards, tmp_path / "s")
    damage(folder / SHARD, how)
    with pytest.raises(ShardTarError, match=SHARD):
        read_index(folder / SHARD)
    with open(folder / SHARD, "rb") as f, pytest.raises(ShardTarError, match=SHARD):
        list(iter_stream_samples(f, str(folder / SHARD)))
    assert sum(len(read_index(folder / f"shard-00000{i}.tar")) for i in (0, 2)) == 50


def test_cut_and_damaged_headers_say_where(clean, tmp_path):
    shards, _, _ = clean
    path = tmp_path / SHARD
    with tarfile.open(shards / SHARD) as tar:
        members = tar.getmembers()
    data = (shards / SHARD).read_bytes()
    # Cut exactly at a sample's first header: webdataset reads 3 of 40 samples and says nothing.
    path.write_bytes(data[: members[9].offset])
    assert sum(1 for _ in wds.WebDataset(str(path), shardshuffle=False)) == 3
    with pytest.raises(ShardTarError, match=f"ends early.*after member {members[8].name}"):
        read_index(path)
    bad = bytearray(data)
    bad[members[9].offset : members[9].offset + 8] = b"\xff" * 8
    path.write_bytes(bytes(bad))
    assert sum(1 for _ in wds.WebDataset(str(path), shardshuffle=False)) == 3
    with pytest.raises(ShardTarError, match=f"damaged tar header at byte {members[9].offset}"):
        read_index(path)


@pytest.mark.parametrize("how", DAMAGE)
def test_loader_raises_in_every_mode_and_never_loops(clean, tmp_path, how):
    shards, _, _ = clean
    folder = copy(shards, tmp_path / "s")
    damage(folder / SHARD, how)
    once = make_train_dataset(folder, batch_size=None, shuffle=0, resampled=False)
    with pytest.raises(ShardTarError, match=SHARD):
        list(once)
    endless = make_train_dataset(folder, batch_size=None, shuffle=0, resampled=True, seed=0)
    with pytest.raises(ShardTarError, match=SHARD):  # without the check: 50 samples forever
        list(itertools.islice(endless, 2000))
    with pytest.raises(ShardTarError, match=SHARD):
        ShardMapDataset(folder)


def _rewrite(path, change) -> None:
    """Rewrite a shard with ``change(sample)`` applied to each raw sample."""
    from schemas.shard_tar import iter_samples

    samples = [change(s) for s in iter_samples(path)]
    with open(path, "wb") as f:
        w = ShardTarWriter(f)
        for s in samples:
            w.write(s)
        w.close()


def test_a_member_that_does_not_decode_raises_naming_shard_key_member(clean, tmp_path):
    shards, _, _ = clean
    folder = copy(shards, tmp_path / "s")
    victim = "ep-a_000045"

    def cut_jpeg(s):
        if s["__key__"] == victim:
            s["image.jpg"] = s["image.jpg"][: len(s["image.jpg"]) // 2]
        return s

    _rewrite(folder / SHARD, cut_jpeg)
    loader = make_train_dataset(folder, batch_size=None, shuffle=0, resampled=False)
    with pytest.raises(SampleDecodeError, match=rf"{SHARD}: sample {victim}: member .*image\.jpg"):
        list(loader)
    skipping = make_train_dataset(
        folder, batch_size=None, shuffle=0, resampled=False, bad_samples="skip"
    )
    keys = [s["__key__"] for s in skipping]
    assert len(keys) == 89 and victim not in keys
    r = cli("verify", folder)
    assert r.exit_code == 1 and "damaged" in r.output and f"{victim}.image.jpg" in r.output


@pytest.mark.parametrize("how", DAMAGE)
def test_encode_never_rewrites_a_shard_it_could_not_read_whole(clean, tmp_path, how):
    shards, ckpt, _ = clean
    folder = copy(shards, tmp_path / "s")
    damage(folder / SHARD, how)
    before = (folder / SHARD).read_bytes()
    entry_before = read_manifest(folder / "manifest.json").shards[1]
    r = cli("tokenizer", "encode", folder, "--tokenizer", ckpt, "--allow-out-of-range")
    assert r.exit_code == 1 and f"failed {SHARD}" in r.output and "1 failed" in r.output
    assert (folder / SHARD).read_bytes() == before
    entries = read_manifest(folder / "manifest.json").shards
    assert entries[1] == entry_before
    assert all(e.tokenizer_checkpoint_sha256 for e in (entries[0], entries[2]))  # the rest went on
    assert read_manifest(folder / "manifest.json").tokenizer is None  # not every shard has tokens
    for other in ("shard-000000.tar", "shard-000002.tar"):
        assert all(
            "action_token.npy" in s for s in wds.WebDataset(str(folder / other), shardshuffle=False)
        )


def test_encode_refuses_a_pickle_member(clean, tmp_path):
    shards, ckpt, _ = clean
    folder = copy(shards, tmp_path / "s")
    path = folder / "shard-000002.tar"

    def add_pickle(s):
        return {**s, "extra.pkl": b"\x80\x04K\x01."}

    _rewrite(path, add_pickle)
    manifest = read_manifest(folder / "manifest.json")
    entries = list(manifest.shards)
    entries[2] = replace(entries[2], sha256=sha256_file(path), bytes=path.stat().st_size)
    write_manifest(
        folder / "manifest.json", type(manifest)(**{**manifest.__dict__, "shards": tuple(entries)})
    )
    before = path.read_bytes()
    r = cli("tokenizer", "encode", folder, "--tokenizer", ckpt, "--allow-out-of-range")
    assert r.exit_code == 1 and "extra.pkl is pickle-based" in r.output
    assert path.read_bytes() == before


@pytest.mark.parametrize("how", DAMAGE)
def test_every_reader_of_a_damaged_shard_says_which(clean, tmp_path, how):
    shards, ckpt, _ = clean
    folder = copy(shards, tmp_path / "s")
    damage(folder / SHARD, how)
    for args in (
        ("tokenizer", "eval", ckpt, folder, "--split", "all"),
        ("tokenizer", "train", folder, "-o", tmp_path / "ck", "--steps", "1", "--threads", "1"),
        ("bounds", ckpt, folder),
    ):
        r = cli(*args)
        assert r.exit_code == 2 and SHARD in r.output, (args, r.output)
    r = cli("view", folder, "-o", tmp_path / "v.rrd")  # the other shards are shown
    assert r.exit_code == 1 and f"{SHARD}: not a whole tar" in r.output and "50 samples" in r.output
    assert f"failed {folder / SHARD}" in r.output
    r = cli("verify", folder, "--json")
    assert r.exit_code == 1
    report = json.loads(r.stdout)[0]
    assert not report["ok"] and {f["file"] for f in report["failures"]} == {str(folder / SHARD)}


def test_verify_passes_clean_folders_and_lists_every_failure(clean, tmp_path):
    shards, _, _ = clean
    r = cli("verify", shards)
    assert r.exit_code == 0 and "ok" in r.output and "90 samples" in r.output
    folder = copy(shards, tmp_path / "s")
    damage(folder / "shard-000000.tar", "bit_flipped")
    (folder / "shard-000002.tar").unlink()
    shutil.copy(shards / "shard-000002.tar", folder / "shard-000003.tar")
    report = verify_shards(folder)
    reasons = {f.file.rsplit("/", 1)[-1]: f.reason for f in report.failures}
    assert "damaged" in reasons["shard-000000.tar"] and "missing" in reasons["shard-000002.tar"]
    assert "does not list" in reasons["shard-000003.tar"]
    r = cli("verify", shards, folder)  # a batch: the good folder is still checked and passes
    assert r.exit_code == 1 and f"ok {shards}" in r.output and f"FAILED {folder}" in r.output
    r = cli("verify", tmp_path / "nothing")
    assert r.exit_code == 2 and "no such folder" in r.output


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_manifest_stats_and_checkpoint(clean, tmp_path, how):
    shards, ckpt, _ = clean
    folder = copy(shards, tmp_path / "m")
    damage(folder / "manifest.json", how)
    before = {p.name: p.read_bytes() for p in folder.glob("shard-*.tar")}
    r = cli("tokenizer", "encode", folder, "--tokenizer", ckpt, "--allow-out-of-range")
    assert r.exit_code == 2 and "manifest.json" in r.output
    assert {p.name: p.read_bytes() for p in folder.glob("shard-*.tar")} == before
    r = cli("verify", folder)
    assert r.exit_code == 1 and "manifest.json" in r.output

    folder = copy(shards, tmp_path / "st")
    damage(folder / "stats.json", how)
    for args in (("bounds", ckpt, folder), ("tokenizer", "eval", ckpt, folder)):
        r = cli(*args)
        assert r.exit_code == 2 and "stats.json" in r.output, (args, r.output)
    assert cli("verify", folder).exit_code == 1

    bad_ckpt = copy(ckpt, tmp_path / "ck")
    damage(bad_ckpt / "config.json", how)
    folder = copy(shards, tmp_path / "c")
    for args in (
        ("tokenizer", "encode", folder, "--tokenizer", bad_ckpt),
        ("tokenizer", "eval", bad_ckpt, folder),
        ("bounds", bad_ckpt, folder),
    ):
        r = cli(*args)
        assert r.exit_code == 2 and "config.json" in r.output, (args, r.output)
    assert read_manifest(folder / "manifest.json") == read_manifest(shards / "manifest.json")

    weights = copy(ckpt, tmp_path / "w")
    weights_file = weights / "model.safetensors"
    damage(weights_file, how)
    r = cli("tokenizer", "encode", folder, "--tokenizer", weights)
    assert r.exit_code == 2 and weights_file.name in r.output, r.output


def test_train_warns_when_its_held_out_figures_say_little(clean):
    _, _, result = clean  # ep-b held out: 30 chunks of one episode
    assert result.warnings and "30 chunk(s) of 1 episode(s)" in result.warnings[0]


def test_shard_rerun_writes_damaged_shards_again(written_shards, labelled_episodes, tmp_path):
    from shard.run import run_shard

    src, _ = written_shards
    _, episodes, labels = labelled_episodes
    folder = copy(src, tmp_path / "s")
    victim = read_manifest(folder / "manifest.json").shards[0].name
    original = (folder / victim).read_bytes()
    damage(folder / victim, "bit_flipped")  # same size: a size check alone says "up to date"
    account = run_shard([episodes], folder, shard_options(labels))
    assert not account.up_to_date and [f.file for f in account.redone] == [str(folder / victim)]
    assert (folder / victim).read_bytes() == original
    assert verify_shards(folder, decode=False).ok
    assert run_shard([episodes], folder, shard_options(labels)).up_to_date


def _flag(episodes_dir, episode_id: str, frames: int) -> None:
    flag = catalog.QcFlagRow.from_dict(
        {
            "episode_id": episode_id,
            "detector": "swapped_grippers",
            "reason": "left and right trackers swapped",
            "frame_start": 0,
            "frame_end": frames,
            "severity": "error",
            "value": 1.0,
        }
    )
    catalog.write_table(
        episodes_dir / catalog.QC_FLAGS_FILE, catalog.to_table([flag], catalog.QC_FLAG_COLUMNS)
    )


def test_qc_error_flags_keep_episodes_out_of_training(written_shards, labelled_episodes, tmp_path):
    from shard.run import run_shard

    clean_dir, clean_account = written_shards
    _, episodes_src, labels = labelled_episodes
    episodes = copy(episodes_src, tmp_path / "episodes")
    first = clean_account.manifest.episodes[0]
    _flag(episodes, first.episode, first.frames)
    account = run_shard([episodes], tmp_path / "gated", shard_options(labels))
    m = account.manifest
    assert [e.episode for e in m.qc_excluded] == [first.episode]
    assert "swapped_grippers" in m.qc_excluded[0].reason and m.schema_version == SHARD_MANIFEST
    assert m.dropped["qc_flagged"] == first.frames
    assert first.episode not in {e.episode for e in m.episodes}
    assert account.frames_in == clean_account.frames_in  # frames in = written + dropped
    assert account.frames_in == m.num_samples + sum(m.dropped.values())
    others = {e.episode: e.samples for e in clean_account.manifest.episodes[1:]}
    assert {e.episode: e.samples for e in m.episodes} == others  # the rest as without the flag
    shown = [
        s["meta.json"]
        for s in wds.WebDataset(str(tmp_path / "gated" / "shard-000000.tar"), shardshuffle=False)
    ]
    assert all(json.loads(s)["episode"] != first.episode for s in shown)

    kept = run_shard(
        [episodes],
        tmp_path / "kept",
        shard_options(labels, include_flagged=True, where=f"episode_id={first.episode}"),
    )
    assert not kept.manifest.qc_excluded and kept.manifest.episodes[0].episode == first.episode
    assert kept.manifest.options["include_flagged"] is True


def test_verify_episode_folders(labelled_episodes, tmp_path):
    _, episodes_src, _ = labelled_episodes
    assert verify_episodes(episodes_src).ok
    episodes = copy(episodes_src, tmp_path / "episodes")
    mcaps = sorted(episodes.glob("*.mcap"))
    damage(mcaps[0], "truncated")
    r = cli("verify", episodes, "--json")
    assert r.exit_code == 1
    report = json.loads(r.stdout)[0]
    assert report["kind"] == "episodes" and report["checked"] == len(mcaps)
    assert [f["file"] for f in report["failures"]] == [str(mcaps[0])]


def test_loader_npy_and_json_members_that_do_not_decode(clean, tmp_path):
    shards, _, _ = clean
    folder = copy(shards, tmp_path / "s")

    def break_members(s):
        if s["__key__"] == "ep-a_000050":
            s["action.npy"] = b"\x93NUMPY garbage"
        if s["__key__"] == "ep-a_000051":
            s["meta.json"] = b"{not json"
        return s

    _rewrite(folder / SHARD, break_members)
    found = []
    for key, member in (("ep-a_000050", "action.npy"), ("ep-a_000051", "meta.json")):
        data = ShardMapDataset(folder)
        index = next(i for i, e in enumerate(data.index) if e[1] == key)
        with pytest.raises(SampleDecodeError, match=rf"sample {key}: member '{key}\.{member}'"):
            data[index]
        found.append(key)
    assert found == ["ep-a_000050", "ep-a_000051"]


def test_a_jpeg_damaged_inside_is_caught_by_its_shard_hash(clean, tmp_path):
    shards, _, _ = clean
    folder = copy(shards, tmp_path / "s")
    index = read_index(folder / SHARD)
    offset, size = index[5].members["image.jpg"]
    data = bytearray((folder / SHARD).read_bytes())
    data[offset + size // 2 : offset + size // 2 + 50] = bytes(50)  # libjpeg: "Corrupt JPEG data"
    (folder / SHARD).write_bytes(bytes(data))
    # A whole tar and a JPEG that still decodes: only the hash can tell.
    assert len(list(make_train_dataset(folder, batch_size=None, shuffle=0, resampled=False))) == 90
    checked = make_train_dataset(
        folder, batch_size=None, shuffle=0, resampled=False, verify_hashes=True
    )
    with pytest.raises(VerifyError, match=rf"{SHARD}: sha256 .* records"):
        list(checked)
    r = cli("verify", folder, "--quick")
    assert r.exit_code == 1 and f"{SHARD}: sha256" in r.output
