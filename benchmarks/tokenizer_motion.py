"""Cheap varied training data for the tokenizer benchmark: the simulator's motion, no video.

The simulator's task scripts (:func:`umi_sim.task.make_script`) and motion model
(:class:`umi_sim.motion.Trajectory`) give the true TCP poses and gripper widths that a session
records; rendering and ingesting the video is what makes a simulated minute cost ~40 s. Here the
script of each (seed, task) session is sampled at 30 Hz without rendering, every clip (START..STOP,
what ingest turns into an episode) becomes an episode, and every frame whose 24 future steps stay
inside the clip becomes an RDT2 chunk (``schemas.actions.action_chunks``). Poses are in the table
frame; chunks are relative to the current pose, so the world frame does not matter.

The script's poses are exact: more than half of its chunks turn by exactly 0 deg, which no recording
does. What shards hold are ingest's fused poses, so white noise is added to every pose
(``TRACKING_NOISE_M`` per axis on positions, ``TRACKING_NOISE_RAD`` per axis on orientations) and
every gripper width (``WIDTH_NOISE_M``; the finger tags' width is measured per frame), set to match
chunks of rendered and ingested sessions (seeds 201-203, 1916 chunks): the turn at step 24 has a
median of 0.07-0.09 deg there (0.084-0.087 here), the median step-to-step second difference of
position 0.75-0.87 mm (0.74-0.89 here) and the median width step 25-28 um (27 here; none of the
ingested chunks holds a constant width; three quarters of the exact ones do).
"""

from __future__ import annotations

import numpy as np

from schemas.actions import CHUNK_STEPS, action_chunks
from schemas.split import assign_split
from schemas.stats import StatsDocument
from tokenizer.sources import ChunkSet

FPS = 30.0
TRACKING_NOISE_M = 0.18e-3
TRACKING_NOISE_RAD = 6e-4
WIDTH_NOISE_M = 25e-6


def tracked(T_world_tcp: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Exact poses ``(N, 4, 4)`` with the fused poses' white noise (see the module docstring)."""
    from scipy.spatial.transform import Rotation

    out = np.array(T_world_tcp, dtype=np.float64)
    n = len(out)
    out[:, :3, 3] += rng.normal(0.0, TRACKING_NOISE_M, (n, 3))
    turn = Rotation.from_rotvec(rng.normal(0.0, TRACKING_NOISE_RAD, (n, 3))).as_matrix()
    out[:, :3, :3] = out[:, :3, :3] @ turn
    return out


def session_clips(
    seed: int,
    task_id: str,
    minutes: float,
    speeds: tuple[float, ...] = (1.0,),
    turns: int = 0,
) -> list[tuple[str, np.ndarray]]:
    """``[(episode id, chunks (n, 24, 20))]`` for every clip of one simulated session.

    Training-time augmentation: ``speeds`` other than 1 add the same clip replayed that many
    times faster (sampled every ``speed / FPS`` s of script time; episode id ``...@x1.6``);
    ``turns`` adds that many copies with the tool frame turned by a random rotation (``...@r2``):
    chunks are relative to the current TCP pose, so the same motion seen from a gripper mounted
    otherwise (a handheld tracker held any way) moves along other local axes.
    """
    from scipy.spatial.transform import Rotation

    from umi_sim.scene import _place_objects
    from umi_sim.session import session_rngs
    from umi_sim.task import BRIEFS, make_script

    brief = BRIEFS[task_id]
    rngs = session_rngs(seed)
    placed = _place_objects(np.random.default_rng(seed), list(brief.objects), (1.2, 0.8))
    positions = {o.name: o.centre.copy() for o in placed}
    script = make_script(brief, positions, minutes * 60.0, rngs["task"])
    noise = np.random.default_rng([seed, 7])
    out = []
    for i, clip in enumerate(script.clips):
        for speed in speeds:
            t = np.arange(clip.t_start_s, clip.t_end_s, speed / FPS)
            if len(t) <= CHUNK_STEPS:
                continue
            T_r, w_r = script.right.sample(t)
            T_l, w_l = script.left.sample(t)
            T_r, T_l = tracked(T_r, noise), tracked(T_l, noise)
            w_r = w_r + noise.normal(0.0, WIDTH_NOISE_M, len(w_r))
            w_l = w_l + noise.normal(0.0, WIDTH_NOISE_M, len(w_l))
            starts = np.arange(len(t) - CHUNK_STEPS)
            eid = f"sim{seed}-{task_id}-clip{i:03d}" + ("" if speed == 1.0 else f"@x{speed:g}")
            out.append((eid, action_chunks(T_r, w_r, T_l, w_l, starts)))
            for k in range(turns if speed == 1.0 else 0):
                turn = np.eye(4)
                turn[:3, :3] = Rotation.random(random_state=noise).as_matrix()
                chunks = action_chunks(T_r @ turn, w_r, T_l @ turn, w_l, starts)
                out.append((f"{eid}@r{k}", chunks))
    return out


def motion_clips(
    sessions: list[tuple[int, str]],
    minutes: float,
    speeds: tuple[float, ...] = (1.0,),
    turns: int = 0,
) -> list[tuple[str, np.ndarray]]:
    """Every clip of many sessions (``session_clips``), in session order."""
    return [c for seed, task in sessions for c in session_clips(seed, task, minutes, speeds, turns)]


def base_episode(eid: str) -> str:
    """The clip an (augmented) episode id comes from: ``...clip003@x1.6`` -> ``...clip003``."""
    return eid.split("@", 1)[0]


def task_of(eid: str) -> str:
    """``sim400-A038-clip003`` -> ``A038``."""
    return eid.split("-")[1]


def motion_chunkset(
    sessions: list[tuple[int, str]],
    minutes: float,
    val_fraction: float = 0.15,
    clips: list[tuple[str, np.ndarray]] | None = None,
    held_out_task: str | None = None,
) -> ChunkSet:
    """A :class:`ChunkSet` of many sessions' clips, split by episode (clip), stats from training.

    ``held_out_task``: every clip of that task is held out and every other one trains (a task
    fold) instead of the split by clip. Augmented copies (``@x`` ids) only ever train: a held-out
    clip's copies are dropped.
    """
    clips = clips if clips is not None else motion_clips(sessions, minutes)
    base_ids = sorted({base_episode(e) for e, _ in clips})
    if held_out_task is None:
        split = assign_split(base_ids, val_fraction, seed=0)
        held = set(split.val)
    else:
        held = {e for e in base_ids if task_of(e) == held_out_task}
    clips = [(e, c) for e, c in clips if e == base_episode(e) or base_episode(e) not in held]
    chunks, episodes = [], []
    for eid, c in clips:
        chunks.append(c)
        episodes += [eid] * len(c)
    all_chunks = np.concatenate(chunks).astype(np.float32)
    ids = sorted(set(episodes))
    index = {e: i for i, e in enumerate(ids)}
    episode = np.array([index[e] for e in episodes], dtype=np.int64)
    train = [e for e in ids if e not in held]
    val = sorted(held & set(ids))
    keep = np.isin(episode, [index[e] for e in train])
    return ChunkSet(
        chunks=all_chunks,
        episode=episode,
        episode_ids=ids,
        stats=StatsDocument.of_chunks(all_chunks[keep], train),
        train_episodes=train,
        val_episodes=val,
        account={
            "source": "simulated motion",
            "sessions": len(sessions),
            "chunks": len(all_chunks),
            "held_out": held_out_task or f"clips (val_fraction {val_fraction})",
        },
    )
