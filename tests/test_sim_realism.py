"""``umi simulate --realism``: each effect of the ``human`` level is in the motion (and the truth
says so), none is at ``clean``, and the pipeline still ingests a ``human`` session whole.

Motion is checked on the task scripts themselves (no rendering: fast); one short rendered session
goes through the truth files and ingest.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from schemas.errors import UserError
from umi.cli import app
from umi_ingest.run import ingest_many
from umi_ingest.session import IngestOptions
from umi_sim.human import HumanParams, make_human_script
from umi_sim.motion import Trajectory
from umi_sim.scene import Scene
from umi_sim.session import SimConfig, session_rngs, simulate
from umi_sim.task import BRIEFS, Script, make_script

runner = CliRunner(env={"COLUMNS": "200", "NO_COLOR": "1"})
MOTION_EFFECTS = (
    "overlap",
    "pause",
    "correction",
    "failed_grasp",
    "regrasp",
    "drift",
    "fidget",
    "helper",
    "transition",
)
DT = 0.002


def scripts(realism: str, seed: int = 7, seconds: float = 90.0) -> dict[str, Script]:
    out = {}
    for task_id, brief in sorted(BRIEFS.items()):
        rng = session_rngs(seed)
        positions = Scene.generate(seed, list(brief.objects)).object_positions
        make = make_human_script if realism == "human" else make_script
        out[task_id] = make(brief, positions, seconds, rng["task"])
    return out


@pytest.fixture(scope="module")
def human() -> dict[str, Script]:
    return scripts("human")


@pytest.fixture(scope="module")
def clean() -> dict[str, Script]:
    return scripts("clean")


def smooth_speed(traj: Trajectory, t: np.ndarray) -> np.ndarray:
    """TCP speed (m/s) at ``t`` without the millimetre sway both levels share."""
    T, _ = traj.sample(t)
    p = T[:, :3, 3] - traj._sway(t)
    return np.r_[np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(t), 0.0]


def arm(script: Script, side: str) -> Trajectory:
    return script.right if side == "right" else script.left


def test_a_bad_level_is_a_user_error_naming_the_allowed_ones(tmp_path):
    with pytest.raises(UserError, match="clean, human"):
        SimConfig(realism="robot")
    r = runner.invoke(app, ["simulate", "-o", str(tmp_path / "s"), "--realism", "robot"])
    assert r.exit_code == 2 and "clean, human" in r.output
    assert not (tmp_path / "s").exists()


def test_every_motion_effect_is_drawn_at_human_and_none_at_clean(human, clean):
    counts = Counter(e.effect for s in human.values() for e in s.effects)
    assert all(counts[name] >= 1 for name in MOTION_EFFECTS), counts
    assert all(not s.effects and not s.right.begin_s and not s.left.begin_s for s in clean.values())
    p = HumanParams()
    for s in human.values():
        for e in s.effects:
            if e.effect == "overlap":
                assert 0.0 < e.figures["overlap_s"] <= p.overlap_s[1]  # clipped by short moves
            if e.effect == "pause":
                assert p.pause_s[0] <= e.figures["pause_s"] <= p.pause_s[1]
            if e.effect == "drift":
                assert p.drift_speed_m_s[0] <= e.figures["speed_m_s"] <= p.drift_speed_m_s[1]
            if e.step is not None:
                assert 0 <= e.step < len(s.steps)


def test_overlapped_step_boundaries_keep_moving_clean_ones_stop(human, clean):
    """Co-articulation: at clean, the hand is at rest at a boundary between its own steps; at
    human, where the next step began early, it is still moving at the labelled boundary."""

    def boundary_speeds(s: Script) -> list[float]:
        speeds = []
        for a, b in zip(s.steps, s.steps[1:], strict=False):
            if a.hand == b.hand != "both" and a.clip_index == b.clip_index:
                t = np.array([a.t_end_s - DT, a.t_end_s])
                speeds.append(float(smooth_speed(arm(s, a.hand), t)[0]))
        return speeds

    clean_speeds = [v for s in clean.values() for v in boundary_speeds(s)]
    human_speeds = [v for s in human.values() for v in boundary_speeds(s)]
    assert max(clean_speeds) < 1e-3
    assert np.mean(np.asarray(human_speeds) > 0.01) > 0.3


def test_pauses_hold_still_inside_their_step(human):
    n = 0
    for s in human.values():
        for e in s.effects:
            if e.effect != "pause":
                continue
            step = s.steps[e.step]
            mid = e.t_s + e.figures["pause_s"] / 2
            assert step.t_start_s < mid < step.t_end_s
            speed = smooth_speed(arm(s, e.side), np.array([mid, mid + DT]))[0]
            # Still (a co-articulated next move may begin a little inside the pause).
            assert speed < 0.02, (e, speed)
            n += 1
    assert n >= 3


def test_failed_grasps_close_twice_in_one_grasp_step(human, clean):
    def closings(s: Script, step) -> int:
        side = "right" if step.hand == "both" else step.hand
        t = np.arange(step.t_start_s, step.t_end_s, 0.01)
        w = arm(s, side).sample(t)[1]
        closing = np.diff(w) < -1e-4
        return int(np.sum(closing[1:] & ~closing[:-1]) + closing[0])

    for s in clean.values():
        assert all(closings(s, st) <= 1 for st in s.steps if st.primitive == "grasp")
    failed = [(s, e) for s in human.values() for e in s.effects if e.effect == "failed_grasp"]
    assert failed
    for s, e in failed:
        step = s.steps[e.step]
        assert step.primitive == "grasp"
        assert closings(s, step) == 2


def test_idle_hands_drift_at_human_and_hold_at_clean(human, clean):
    def idle_speeds(s: Script) -> np.ndarray:
        speeds = []
        for step in s.steps:
            if step.hand == "both" or step.t_end_s - step.t_start_s < 1.0:
                continue
            other = "left" if step.hand == "right" else "right"
            t = np.arange(step.t_start_s, step.t_end_s, 0.05)
            speeds.append(np.median(smooth_speed(arm(s, other), t)[:-1]))
        return np.asarray(speeds, dtype=np.float64)

    assert np.max(np.concatenate([idle_speeds(s) for s in clean.values()])) < 1e-4
    human_idle = np.concatenate([idle_speeds(s) for s in human.values()])
    moving = human_idle[human_idle > 1e-4]  # a helping hand holds still by the work
    assert len(moving) > 0.5 * len(human_idle)
    assert 0.003 < np.median(moving) < 0.04


def test_operator_timing_and_clips_per_episode(human, clean):
    def episodes(s: Script) -> list[tuple[float, float, list]]:
        out, start = [], None
        for t, name in s.events:
            if name == "START":
                start = t
            else:
                inside = [c for c in s.clips if start < c.t_start_s < t]
                out.append((start, t, inside))
        return out

    for s in clean.values():
        for start, _stop, clips in episodes(s):
            assert len(clips) == 1
            assert clips[0].t_start_s - start == pytest.approx(0.3)
    per_episode, p = [], HumanParams()
    for s in human.values():
        for start, stop, clips in episodes(s):
            per_episode.append(len(clips))
            assert p.start_delay_s[0] <= clips[0].t_start_s - start <= p.start_delay_s[1]
            assert p.stop_delay_s[0] <= stop - clips[-1].t_end_s <= p.stop_delay_s[1]
            for a, b in zip(clips, clips[1:], strict=False):
                assert b.t_start_s - a.t_end_s >= p.transition_s[0] - 1e-9
    assert set(per_episode) <= {1, 2, 3, 4} and max(per_episode) >= 2 and min(per_episode) == 1


def test_steps_tile_each_clip_in_order(human):
    for s in human.values():
        for i, clip in enumerate(s.clips):
            steps = [st for st in s.steps if st.clip_index == i]
            assert steps[0].t_start_s == pytest.approx(clip.t_start_s)
            assert steps[-1].t_end_s == pytest.approx(clip.t_end_s)
            for a, b in zip(steps, steps[1:], strict=False):
                assert a.t_start_s < a.t_end_s == pytest.approx(b.t_start_s)


@pytest.fixture(scope="module")
def human_session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("human")
    config = SimConfig(seed=3, minutes=0.5, resolution=(160, 120), realism="human", task_id="B012")
    return simulate(root / "s", config).session_dir


def test_human_truth_records_the_level_and_each_effect(human_session):
    truth = json.loads((human_session / "ground_truth" / "truth.json").read_text())
    assert truth["config"]["realism"] == "human"
    block = truth["realism"]
    assert block["level"] == "human" and block["episodes"] and block["params"]["overlap_s"]
    assert {"overlap", "drift"} <= {e["effect"] for e in block["effects"]}
    for e in block["effects"]:
        assert e["t_ns"] == truth["host_epoch_ns"] + round(e["t_s"] * 1e9)
    assert "Realism `human`" in (human_session / "ground_truth" / "README.md").read_text()
    # The scorers' format is unchanged.
    for step in truth["steps"]:
        assert {"primitive", "hand", "object", "t_start_ns", "t_end_ns", "frames"} <= set(step)


def test_ingest_takes_a_human_session_whole(human_session, tmp_path):
    (outcome,) = ingest_many([human_session], tmp_path / "episodes", IngestOptions())
    assert outcome.status == "ingested" and outcome.episodes
    assert outcome.frames_in == outcome.frames_written + sum(outcome.drops.values())
