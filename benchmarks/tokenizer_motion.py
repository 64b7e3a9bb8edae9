"""Cheap varied training data for the tokenizer benchmark: the simulator's motion, no video.

The simulator's task scripts (:func:`umi_sim.task.make_script`) and motion model
(:class:`umi_sim.motion.Trajectory`) give the true TCP poses and gripper widths that a session
records; rendering and ingesting the video is what makes a simulated minute cost ~40 s. Here the
script of each (seed, task) session is sampled at 30 Hz without rendering, every clip (START..STOP,
what ingest turns into an episode) becomes an episode, and every frame whose 24 future steps stay
inside the clip becomes an RDT2 chunk (``schemas.actions.action_chunks``). Poses are in the table
frame; chunks are relative to the current pose, so the world frame does not matter.

``tracking_noise_m`` adds white noise to positions (the ingested poses carry a little; the script's
own ~1 mm sway is always there).
"""

from __future__ import annotations

import numpy as np

from schemas.actions import CHUNK_STEPS, action_chunks
from tokenizer.sources import ChunkSet, split_episodes, stats_document

FPS = 30.0


def session_clips(seed: int, task_id: str, minutes: float) -> list[tuple[str, np.ndarray]]:
    """``[(episode id, chunks (n, 24, 20))]`` for every clip of one simulated session."""
    from umi_sim.scene import _place_objects
    from umi_sim.session import session_rngs
    from umi_sim.task import BRIEFS, make_script

    brief = BRIEFS[task_id]
    rngs = session_rngs(seed)
    placed = _place_objects(np.random.default_rng(seed), list(brief.objects), (1.2, 0.8))
    positions = {o.name: o.centre.copy() for o in placed}
    script = make_script(brief, positions, minutes * 60.0, rngs["task"])
    out = []
    for i, clip in enumerate(script.clips):
        t = np.arange(clip.t_start_s, clip.t_end_s, 1.0 / FPS)
        if len(t) <= CHUNK_STEPS:
            continue
        T_r, w_r = script.right.sample(t)
        T_l, w_l = script.left.sample(t)
        starts = np.arange(len(t) - CHUNK_STEPS)
        out.append((f"sim{seed}-{task_id}-clip{i:03d}", action_chunks(T_r, w_r, T_l, w_l, starts)))
    return out


def motion_chunkset(
    sessions: list[tuple[int, str]], minutes: float, val_fraction: float = 0.15
) -> ChunkSet:
    """A :class:`ChunkSet` of many sessions' clips, split by episode (clip), stats from training."""
    chunks, episodes = [], []
    for seed, task in sessions:
        for eid, c in session_clips(seed, task, minutes):
            chunks.append(c)
            episodes += [eid] * len(c)
    all_chunks = np.concatenate(chunks).astype(np.float32)
    ids = sorted(set(episodes))
    index = {e: i for i, e in enumerate(ids)}
    episode = np.array([index[e] for e in episodes], dtype=np.int64)
    train, val = split_episodes(ids, val_fraction)
    keep = np.isin(episode, [index[e] for e in train])
    return ChunkSet(
        chunks=all_chunks,
        episode=episode,
        episode_ids=ids,
        stats=stats_document(all_chunks[keep], train),
        train_episodes=train,
        val_episodes=val,
        account={
            "source": "simulated motion",
            "sessions": len(sessions),
            "chunks": len(all_chunks),
        },
    )
