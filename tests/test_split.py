# ruff: noqa: F811 (pytest fixtures imported from test_shard_support)
"""One episode split for shards and tokenizer; manifest.json and stats.json as checked records.

The shards are real (``run_shard``, what ``umi shard`` runs, over the simulated session with
ground-truth labels); the tokenizer is trained on them by the installed ``umi`` in a subprocess.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from test_shard_support import SEED, VAL_FRACTION, labelled_episodes, written_shards  # noqa: F401
from test_tokenizer_helpers import tiny_config

from schemas.shard_manifest import Manifest, ManifestError, read_manifest
from schemas.split import assign_split
from schemas.stats import StatsDocument, StatsError, read_stats
from schemas.versioning import software_version
from tokenizer.config import config_to_dict
from tokenizer.sources import SourceError, load_episodes, load_shards


def _umi() -> str:
    return shutil.which("umi") or str(Path(sys.executable).parent / "umi")


def test_assign_split_rule():
    ids = [f"ep{i:02d}" for i in range(20)]
    split = assign_split(ids, 0.25, seed=3)
    assert len(split.val) == 5 and sorted(split.train + split.val) == ids
    assert not set(split.train) & set(split.val)
    # a function of the ids and the seed only: order and duplicates of the input do not matter
    assert assign_split(list(reversed(ids)) + ids[:3], 0.25, seed=3) == split
    assert assign_split(ids, 0.25, seed=4).val != split.val  # the seed decides
    # at least one held out from two episodes on, never all, none when the fraction is 0
    assert len(assign_split(ids[:2], 0.01, 0).val) == 1
    assert len(assign_split(ids[:2], 0.9, 0).train) == 1
    assert assign_split(ids[:1], 0.5, 0).val == ()
    assert assign_split(ids, 0, 0).val == ()
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        assign_split(ids, 1.0, 0)


def test_tokenizer_holds_out_the_shards_validation_split(
    written_shards, labelled_episodes, tmp_path
):
    """`umi tokenizer train SHARDS` records exactly the shards' validation episodes as held out."""
    out, account = written_shards
    manifest = read_manifest(out / "manifest.json")
    assert manifest == account.manifest
    val = sorted(manifest.splits["val"].episodes)
    assert val and manifest.episode_split == assign_split(
        [e.episode for e in manifest.episodes], VAL_FRACTION, SEED
    )
    model = tmp_path / "model.json"
    model.write_text(json.dumps(config_to_dict(tiny_config())))
    ck = tmp_path / "ck"
    # A seed and fraction unlike the shards': shards keep their own split, whatever is asked.
    done = subprocess.run(
        [
            _umi(), "tokenizer", "train", str(out), "--out", str(ck), "--steps", "2",
            "--batch-size", "16", "--warmup-steps", "1", "--threads", "1", "--device", "cpu",
            "--val-fraction", "0.5", "--seed", str(SEED + 1), "--model-config", str(model),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "COLUMNS": "300", "NO_COLOR": "1"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    doc = json.loads((ck / "config.json").read_text())
    assert doc["held_out_episodes"] == val
    assert f"held out (manifest.json): {len(val)} episode(s)" in done.stderr
    # the stats it normalises with are the shards' own, from the training split
    assert StatsDocument.from_json(doc["stats"]) == read_stats(out / "stats.json")
    assert set(doc["stats"]["episodes"]) <= set(manifest.splits["train"].episodes)
    assert doc["metrics"]["val"]["split"] == "val"

    # Trained from the episodes themselves with the shards' fraction and seed: the same split.
    _, episodes, _ = labelled_episodes
    data = load_episodes(episodes, VAL_FRACTION, SEED)
    assert data.val_episodes == val

    # Without a manifest the folders say it: val/ holds the held-out episodes.
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    (bare / "manifest.json").unlink()
    from_folders = load_shards(bare)
    assert from_folders.val_episodes == val and from_folders.split_from == "shard folders"
    assert len(from_folders.val) == manifest.splits["val"].samples


def test_manifest_and_stats_records_check_their_fields(written_shards, tmp_path):
    out, _ = written_shards
    doc = json.loads((out / "manifest.json").read_text())
    m = Manifest.from_json(doc, "m.json")
    assert m.to_json() == doc and m.software.version == software_version()
    bad = json.loads(json.dumps(doc))
    bad["shards"][1]["bytes"] = "many"
    with pytest.raises(
        ManifestError, match=r"m\.json: field 'shards\[1\]\.bytes': expected an int"
    ):
        Manifest.from_json(bad, "m.json")
    bad = json.loads(json.dumps(doc))
    del bad["splits"]["val"]["samples"]
    with pytest.raises(ManifestError, match=r"field 'splits\.val\.samples': missing"):
        Manifest.from_json(bad, "m.json")
    bad = json.loads(json.dumps(doc))
    bad["schema_version"] = "2.0"
    with pytest.raises(ManifestError, match="schema_version 2.0"):
        Manifest.from_json(bad, "m.json")
    # an episode the shards hold but no split lists: the tokenizer refuses to guess
    copy = tmp_path / "s"
    shutil.copytree(out, copy)
    victim = m.splits["val"].episodes[0]
    splits = {**m.splits, "val": replace(m.splits["val"], episodes=())}
    episodes = tuple(e for e in m.episodes if e.episode != victim)
    (copy / "manifest.json").write_text(replace(m, splits=splits, episodes=episodes).dumps())
    with pytest.raises(SourceError, match=f"episode '{victim}' has samples .* no split"):
        load_shards(copy)

    stats = json.loads((out / "stats.json").read_text())
    assert StatsDocument.from_json(stats).to_json() == stats
    stats["action"]["min"] = stats["action"]["min"][:19]
    (tmp_path / "stats.json").write_text(json.dumps(stats))
    with pytest.raises(
        StatsError, match=r"stats\.json: field 'action\.min': expected a list of 20"
    ):
        read_stats(tmp_path / "stats.json")
