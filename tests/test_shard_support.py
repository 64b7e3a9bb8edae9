"""Helpers for the shard and loader tests (no tests here): labels sidecars from ground truth.

The annotate stage is built elsewhere; these tests make small valid v1 sidecars themselves, with
steps taken from the simulator's ``truth.json`` and mapped onto episode frames by time.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from schemas.episode_read import read_episode
from schemas.labels import LabelsDocument, render_sentence, save_labels
from schemas.versioning import LABELS


def truth_labels(episode_path: Path, truth: dict) -> LabelsDocument:
    """A labels v1 document for one episode: truth steps overlapping it, clipped to its frames."""
    ep = read_episode(episode_path)
    n = ep.n_frames
    steps, clips = [], {}
    for i, s in enumerate(truth["steps"]):
        a = int(np.searchsorted(ep.t_ns, s["t_start_ns"]))
        b = int(np.searchsorted(ep.t_ns, s["t_end_ns"]))
        a, b = max(a, 0), min(b, n)
        if b <= a:
            continue
        cid = f"c{s['clip']}"
        lo, hi = clips.get(cid, (a, b))
        clips[cid] = (min(lo, a), max(hi, b))
        sentence = render_sentence(s["primitive"], s["object"], s["hand"])
        steps.append(
            {
                "step_id": f"s{i}",
                "clip_id": cid,
                "frame_start": a,
                "frame_end": b,
                "hand": s["hand"],
                "object": s["object"],
                "primitive": s["primitive"],
                "sentence": sentence,
                "variants": {
                    "rewrites": [f"With the {s['hand']} hand: {sentence.lower()}"],
                    "simplified": [f"{s['primitive'].capitalize()} the {s['object']}."],
                },
                "provenance": {"labeler": "human", "edited_fields": []},
            }
        )
    doc = {
        "schema_version": LABELS,
        "episode_id": ep.episode_id,
        "frame_count": n,
        "source": {"session_id": ep.session_id, "episode_file": episode_path.name},
        "clips": [
            {
                "clip_id": cid,
                "frame_start": lo,
                "frame_end": hi,
                "task_id": ep.task_id or "A038",
                "instruction": truth["clips"][int(cid[1:])]["instruction"],
            }
            for cid, (lo, hi) in sorted(clips.items())
        ],
        "steps": steps,
    }
    return LabelsDocument.from_json(doc, "truth labels")


def write_truth_labels(session_dir: Path, episodes_dir: Path, labels_dir: Path) -> list[Path]:
    """Write ``labels_dir/{episode_id}.labels.json`` for every episode; returns the paths."""
    truth = json.loads((session_dir / "ground_truth" / "truth.json").read_text())
    labels_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for ep in sorted(episodes_dir.glob("*.mcap")):
        doc = truth_labels(ep, truth)
        path = labels_dir / f"{doc.episode_id}.labels.json"
        save_labels(path, doc)
        out.append(path)
    return out


SHARD_SAMPLES = 100  # small shards, so the fixture data spans several
VAL_FRACTION = 0.2
SEED = 7


# Each test module that imports a fixture gets its own copy of it, even session-scoped; this cache
# makes them share one value per test run (the work is done once).
_CACHE: dict[str, object] = {}


@pytest.fixture(scope="session")
def labelled_episodes(sim_episodes, tmp_path_factory) -> tuple[Path, Path, Path]:
    """(session_dir, episodes_dir, labels_dir): the shared episodes with ground-truth labels."""
    if "labelled" not in _CACHE:
        session, episodes = sim_episodes
        labels = tmp_path_factory.mktemp("shard_labels")
        write_truth_labels(session, episodes, labels)
        _CACHE["labelled"] = (session, episodes, labels)
    return _CACHE["labelled"]


@pytest.fixture(scope="session")
def written_shards(labelled_episodes, tmp_path_factory):
    """(shards_dir, account) of one uninterrupted ``run_shard`` over the labelled episodes."""
    from shard.run import run_shard

    if "written" not in _CACHE:
        _, episodes, labels = labelled_episodes
        out = tmp_path_factory.mktemp("shards") / "shards"
        _CACHE["written"] = (out, run_shard([episodes], out, shard_options(labels)))
    return _CACHE["written"]


def shard_options(labels: Path, **kw):
    from shard.run import ShardOptions

    return ShardOptions(
        labels_dir=labels,
        shard_samples=SHARD_SAMPLES,
        val_fraction=VAL_FRACTION,
        seed=SEED,
        **kw,
    )
