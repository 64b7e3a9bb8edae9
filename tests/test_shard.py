# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""umi shard: real episodes in, real tars out, read back with GNU tar, webdataset and numpy."""

from __future__ import annotations

import functools
import hashlib
import io
import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import webdataset as wds
from scipy.spatial.transform import Rotation
from test_shard_support import (  # noqa: F401 (fixtures)
    labelled_episodes,
    shard_options,
    written_shards,
)

from schemas import shard_format as S
from schemas.actions import compute_action_stats, decode_action_chunk
from schemas.episode_read import iter_camera_frames, read_episode
from schemas.labels import load_labels, save_labels
from schemas.shard_manifest import read_manifest
from shard.episode import encode_image
from shard.inputs import InputError, parse_where
from shard.run import ShardOptions, run_shard
from shard.stats import HIST_BINS


def all_shards(out: Path) -> list[Path]:
    return sorted(out.glob(S.SHARD_GLOB)) + sorted((out / "val").glob(S.SHARD_GLOB))


@functools.cache
def _raw(out: str) -> tuple[dict, ...]:
    urls = all_shards(Path(out))
    return tuple(s for url in urls for s in wds.WebDataset(str(url), shardshuffle=False))


def raw_samples(out: Path) -> tuple[dict, ...]:
    """Every sample of a finished shard folder, raw, train then val (read once per folder)."""
    return _raw(str(out))


def digest(out: Path) -> dict[str, str]:
    files = [*all_shards(out), *(out / n for n in (S.INSTRUCTIONS_FILE, S.STATS_FILE))]
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def test_shards_list_with_gnu_tar_and_read_with_plain_webdataset(written_shards):
    out, account = written_shards
    shards = all_shards(out)
    assert len(shards) >= 3 and (out / "val" / "shard-000000.tar").exists()
    assert [p.name for p in sorted(out.glob(S.SHARD_GLOB))] == [
        S.shard_name(i) for i in range(account.shards["train"])
    ]
    assert not list(out.rglob("*.tmp")) and not (out / ".work").exists()
    for url in shards:
        names = subprocess.run(
            ["tar", "-tf", str(url)], check=True, capture_output=True, text=True
        ).stdout.split()
        assert names and all(n.count(".") == 2 for n in names), names[:4]
        exts = [n.split(".", 1)[1] for n in names]
        assert exts[:3] == ["image.jpg", "action.npy", "meta.json"]  # documented member order
    samples = raw_samples(out)
    assert len(samples) == account.manifest.num_samples == sum(account.samples.values())
    expected = {"__key__", "__url__", "__local_path__", S.IMAGE_EXT, S.ACTION_EXT, S.META_EXT}
    for s in samples:
        assert set(s) - {"__local_path__"} == expected - {"__local_path__"}
        assert S.validate_sample(s, s["__url__"]) == []
        action = np.load(io.BytesIO(s[S.ACTION_EXT]), allow_pickle=False)
        assert action.dtype == np.float32 and action.shape == (24, 20)
        img = cv2.imdecode(np.frombuffer(s[S.IMAGE_EXT], np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (384, 768, 3) and img.dtype == np.uint8
        meta = json.loads(s[S.META_EXT])
        assert s["__key__"] == S.sample_key(meta["episode"], meta["frame"])
        assert set(S.META_REQUIRED_KEYS) <= set(meta)


def test_account_manifest_instructions_and_splits(written_shards, labelled_episodes):
    out, account = written_shards
    m = json.loads((out / S.MANIFEST_FILE).read_text())
    assert all(k in m for k in S.MANIFEST_REQUIRED_KEYS) and m["tokenizer"] is None
    # the typed record reads back every key it was written from, and writes the same bytes
    assert read_manifest(out / S.MANIFEST_FILE) == account.manifest
    assert account.manifest.dumps() == (out / S.MANIFEST_FILE).read_text()
    # frames in = samples + dropped, by reason; the fixture has unlabelled gaps and episode ends
    assert account.frames_in == sum(e["frames"] for e in m["episodes"]) > 0
    assert account.frames_in == m["num_samples"] + sum(m["dropped"].values())
    assert m["dropped"]["chunk_past_end"] == 24 * len(m["episodes"])
    assert m["dropped"]["unlabelled"] > 0
    for entry in m["shards"]:
        data = (out / entry["name"]).read_bytes()
        assert len(data) == entry["bytes"]
        assert entry["sha256"] == "sha256:" + hashlib.sha256(data).hexdigest()
    # split by episode, never by frame; val shards hold exactly the val episodes
    train, val = set(m["splits"]["train"]["episodes"]), set(m["splits"]["val"]["episodes"])
    assert val and train and not train & val
    seen = {"train": set(), "val": set()}
    samples = raw_samples(out)
    for s in samples:
        split = "val" if "/val/" in s["__url__"] else "train"
        seen[split].add(json.loads(s[S.META_EXT])["episode"])
    assert seen["train"] <= train and seen["val"] <= val
    # instructions by key: every sample's key is there, with the step's sentence first
    plain = json.loads((out / S.INSTRUCTIONS_FILE).read_text())
    aug = json.loads((out / S.INSTRUCTIONS_AUGMENTED_FILE).read_text())
    assert S.validate_instructions(plain, "i") == []
    assert S.validate_instructions(aug, "a", augmented=True) == []
    _, episodes, labels = labelled_episodes
    for s in samples[::25]:
        meta = json.loads(s[S.META_EXT])
        doc = load_labels(labels / f"{meta['episode']}.labels.json")
        step = next(x for x in doc.steps if x.step_id == meta["step_id"])
        assert step.frame_start <= meta["frame"] < step.frame_end
        key = meta["sub_task_instruction_key"]
        assert plain[key] == step.sentence == aug[key][0]
        assert step.variants.rewrites[0] in aug[key]


def _nearest(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    j = np.clip(np.searchsorted(times, t), 1, times.size - 1)
    return np.where(np.abs(times[j - 1] - t) < np.abs(times[j] - t), j - 1, j)


def test_action_chunks_match_ground_truth_future_poses(written_shards, labelled_episodes):
    """inv(T(t)) @ T(t+k) from the simulator's true TCP poses vs what the shards hold."""
    out, _ = written_shards
    session, episodes, _ = labelled_episodes
    gt = {}
    for side in ("right", "left"):
        with np.load(session / "ground_truth" / f"{side}_camera.npz") as z:
            gt[side] = {k: z[k] for k in ("t_exposure_host_ns", "T_world_tcp", "width_m")}
    cache: dict = {}
    pos_err, rot_err, width_err, moved = [], [], [], []
    for s in raw_samples(out)[::5]:
        meta = json.loads(s[S.META_EXT])
        ep = cache.setdefault(meta["episode"], read_episode(episodes / f"{meta['episode']}.mcap"))
        t = meta["frame"]
        assert meta["t_ns"] == ep.t_ns[t]
        times = ep.t_ns[t : t + 25]
        chunk = np.load(io.BytesIO(s[S.ACTION_EXT]), allow_pickle=False)
        T_r, w_r, T_l, w_l = decode_action_chunk(chunk)
        for side, T_rel, w in (("right", T_r, w_r), ("left", T_l, w_l)):
            g = gt[side]
            j = _nearest(g["t_exposure_host_ns"], times)
            assert np.abs(g["t_exposure_host_ns"][j] - times).max() < 10e6
            G = g["T_world_tcp"][j]
            G_rel = np.linalg.inv(G[0]) @ G[1:]
            pos_err.append(np.linalg.norm(G_rel[:, :3, 3] - T_rel[:, :3, 3], axis=1).max())
            R = np.swapaxes(G_rel[:, :3, :3], 1, 2) @ T_rel[:, :3, :3]
            rot_err.append(Rotation.from_matrix(R).magnitude().max())
            width_err.append(np.abs(g["width_m"][j[1:]] - w).max())
            moved.append(np.linalg.norm(G_rel[-1, :3, 3]))
    assert max(moved) > 0.02  # the arms move over a chunk, so the comparison has teeth
    assert max(pos_err) < 0.005, max(pos_err)  # metres
    assert np.degrees(max(rot_err)) < 0.5
    assert max(width_err) < 0.001


def test_stats_json_of_the_training_split(written_shards):
    out, _ = written_shards
    stats = json.loads((out / S.STATS_FILE).read_text())
    assert all(k in stats for k in S.STATS_REQUIRED_KEYS)
    assert stats["normalization"]["rotation"] == "identity"
    train = [s for s in raw_samples(out) if "/val/" not in s["__url__"]]
    actions = np.stack([np.load(io.BytesIO(s[S.ACTION_EXT])) for s in train])
    exact = compute_action_stats(actions)
    a = stats["action"]
    assert a["count"] == len(train) * 24
    np.testing.assert_allclose(a["min"], exact["min"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["max"], exact["max"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["mean"], exact["mean"], atol=1e-9)
    np.testing.assert_allclose(a["std"], exact["std"], atol=1e-9)
    bin_width = (np.array(a["max"]) - np.array(a["min"])) / HIST_BINS
    for q in ("q01", "q99"):
        assert np.all(np.abs(np.array(a[q]) - exact[q]) <= bin_width + 1e-12), q
    assert stats["val_action"]["count"] > 0
    assert set(stats["episodes"]) <= set(
        json.loads((out / S.MANIFEST_FILE).read_text())["splits"]["train"]["episodes"]
    )


def test_jobs_and_resumed_runs_give_identical_shards(written_shards, labelled_episodes, tmp_path):
    out, account = written_shards
    _, episodes, labels = labelled_episodes
    reference = digest(out)

    parallel = tmp_path / "parallel"
    run_shard([episodes], parallel, shard_options(labels, jobs=2))
    assert digest(parallel) == reference

    class Interrupt(Exception):
        pass

    def stop_after_three(split, entry):
        if split == "train" and entry["name"] == S.shard_name(2):
            raise Interrupt

    resumed = tmp_path / "resumed"
    with pytest.raises(Interrupt):
        run_shard([episodes], resumed, shard_options(labels), on_shard=stop_after_three)
    assert [p.name for p in sorted(resumed.glob(S.SHARD_GLOB))] == [
        S.shard_name(i) for i in range(3)
    ]
    assert not list(resumed.glob("*.tmp")) and not (resumed / S.MANIFEST_FILE).exists()
    journal = json.loads((resumed / ".work" / "journal.json").read_text())
    assert journal["committed"]["train"] == 3 * 100
    closed = []
    run_shard(
        [episodes], resumed, shard_options(labels), on_shard=lambda split, e: closed.append(e)
    )
    assert digest(resumed) == reference
    # the resumed run wrote only the shards that were missing
    assert len(closed) == sum(account.shards.values()) - 3

    # and a re-run of a finished folder is up to date: nothing rewritten
    before = {p: p.stat().st_mtime_ns for p in all_shards(resumed)}
    again = run_shard([episodes], resumed, shard_options(labels))
    assert again.up_to_date and {p: p.stat().st_mtime_ns for p in all_shards(resumed)} == before


def one_thread_jpegs(mcap: Path, frames: list[int], quality: int = 90, transform=None) -> list:
    """The images of those frames decoded, resized and encoded in one thread, one after another
    (what the writer's overlapped stages must reproduce byte for byte)."""
    t_ns = read_episode(mcap).t_ns
    decoded = {s: dict(iter_camera_frames(mcap, s, t_ns, frames)) for s in S.IMAGE_SIDE_ORDER}
    return [
        encode_image({s: decoded[s][k] for s in S.IMAGE_SIDE_ORDER}, quality, transform)
        for k in frames
    ]


def shard_images(out: Path, episode: str) -> tuple[list[int], list[bytes]]:
    """(frames, image bytes) of one episode's samples in a shard folder, in shard order."""
    mine = [s for s in raw_samples(out) if s["__key__"].rsplit("_", 1)[0] == episode]
    return [int(s["__key__"].rsplit("_", 1)[1]) for s in mine], [s[S.IMAGE_EXT] for s in mine]


def test_overlapped_image_stages_give_the_one_thread_bytes(written_shards, labelled_episodes):
    out, account = written_shards
    _, episodes, _ = labelled_episodes
    entry = next(e for e in account.manifest.episodes if e.samples)
    frames, images = shard_images(out, entry.episode)
    assert len(frames) == entry.samples > 10
    pick = [0, 1, len(frames) // 2, len(frames) - 1]  # a few, decoding stays cheap
    expected = one_thread_jpegs(episodes / entry.file, [frames[i] for i in pick])
    assert [images[i] for i in pick] == expected


def blacken_left(side: str, rgb: np.ndarray) -> np.ndarray:
    return np.zeros_like(rgb) if side == "left" else rgb


def test_where_filter_image_transform_and_bad_labels(labelled_episodes, tmp_path):
    _, episodes, labels = labelled_episodes
    # the smallest episodes only, so this stays cheap
    where = "frames<=130,task_family=surface_interaction|deformable"
    out = tmp_path / "small"
    acc = run_shard(
        [episodes / "episodes.parquet"],
        out,
        ShardOptions(labels_dir=labels, where=where, val_fraction=0, image_transform=blacken_left),
    )
    kept = {e.episode for e in acc.manifest.episodes}
    assert kept and acc.filtered and all("frames<=130" in f.reason for f in acc.filtered)
    assert acc.frames_in == sum(acc.samples.values()) + sum(acc.dropped.values())
    assert acc.dropped["filtered_out"] == sum(f.frames for f in acc.filtered) > 0
    s = raw_samples(out)[0]
    img = cv2.imdecode(np.frombuffer(s[S.IMAGE_EXT], np.uint8), cv2.IMREAD_COLOR)
    assert img[:, :384].mean() < 3 and img[:, 384:].mean() > 20  # left half went through the hook
    first = acc.manifest.episodes[0]
    frames, images = shard_images(out, first.episode)
    expected = one_thread_jpegs(episodes / first.file, frames[:2], transform=blacken_left)
    assert images[:2] == expected  # the hook and resize in the JPEG's thread: the same bytes

    # a broken sidecar fails its episode (named, counted), the others are still written
    bad_labels = tmp_path / "labels"
    shutil.copytree(labels, bad_labels)
    victim = sorted(kept)[0]
    doc = load_labels(bad_labels / f"{victim}.labels.json")
    doc = replace(doc, frame_count=doc.frame_count + 5)
    save_labels(bad_labels / f"{victim}.labels.json", doc, validate=False)
    acc = run_shard([episodes], tmp_path / "bad", ShardOptions(labels_dir=bad_labels, where=where))
    assert [f.episode for f in acc.failed] == [victim] and not acc.ok
    assert "frame_count" in acc.failed[0].error and victim in acc.failed[0].error
    assert acc.dropped["episode_failed"] > 0 and sum(acc.samples.values()) > 0

    with pytest.raises(InputError, match="unknown column 'pose_ok'"):
        parse_where("pose_ok>=1")
    with pytest.raises(InputError, match="needs a number"):
        parse_where("frames>=many")
    with pytest.raises(InputError, match="no such file"):
        run_shard([tmp_path / "nope"], tmp_path / "x", ShardOptions())
