"""``umi simulate --realism``: each effect of the ``human`` level is in the motion (and the truth
says so), none is at ``clean``, and the pipeline still ingests a ``human`` session whole.

Motion is checked on the task scripts themselves (no rendering: fast); one short rendered session
goes through the truth files and ingest.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from schemas.errors import UserError
from schemas.intrinsics import Intrinsics
from schemas.raw_logs import read_tracker_log
from schemas.session import load_session
from umi.cli import app
from umi.wiring import simulate_session
from umi_ingest.run import ingest_many
from umi_ingest.session import IngestOptions
from umi_sim.human import HumanParams, make_human_script
from umi_sim.motion import Trajectory
from umi_sim.render import default_intrinsics, lens_intrinsics, render_frame
from umi_sim.scene import Scene
from umi_sim.session import SimConfig, session_rig, session_rngs, simulate
from umi_sim.task import BRIEFS, Script, make_script
from umi_sim.trackers import NORMAL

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
    """One short session through ``umi simulate``'s own path: calibration included."""
    root = tmp_path_factory.mktemp("human")
    config = SimConfig(seed=3, minutes=0.4, resolution=(320, 240), realism="human", task_id="B012")
    return simulate_session(root / "s", config).session_dir


@pytest.fixture(scope="module")
def clean_session(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("clean")
    config = SimConfig(seed=3, minutes=0.2, resolution=(160, 120), task_id="B012")
    return simulate(root / "s", config).session_dir


def tracker_error(session: Path, role: str) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and logged-minus-true position (m) of a tracker's normal rows, in time order."""
    doc = load_session(session)
    serial = next(t["serial"] for t in doc["trackers"] if t["role"] == role)
    log = read_tracker_log(session / "trackers" / f"{serial}.csv")
    with np.load(session / "ground_truth" / "trackers" / f"{serial}.npz") as z:
        true_T, kind, t_ns = z["T_universe_tracker_true"], z["kind"], z["true_time_ns"]
    ok = (kind == NORMAL) & log.pose_valid
    order = np.argsort(t_ns[ok], kind="stable")
    error = (log.T[ok, :3, 3] - true_T[ok, :3, 3])[order]
    return t_ns[ok][order] / 1e9, error


@pytest.mark.parametrize("role", ["static_reference", "right_gripper"])
def test_tracker_error_wanders_at_human_and_is_white_at_clean(human_session, clean_session, role):
    """Still VIVE devices (fixtures/vive_libsurvive) err in a correlated way: the jitter stays
    correlated for ~0.13 s and a bias wanders over seconds, so neighbouring rows err alike."""

    def lag1(e: np.ndarray) -> float:
        e = e - e.mean(axis=0)
        return float(np.mean(np.sum(e[1:] * e[:-1], 0) / np.sum(e * e, 0)))

    _, clean_error = tracker_error(clean_session, role)
    _, human_error = tracker_error(human_session, role)
    assert abs(lag1(clean_error)) < 0.1
    assert lag1(human_error) > 0.9
    # The bias: a 1 s mean that is not zero, at the scale the truth says was drawn.
    truth = json.loads((human_session / "ground_truth" / "truth.json").read_text())
    drawn = next(v for v in truth["realism"]["trackers"].values() if v["role"] == role)
    assert 0.1e-3 <= drawn["bias_std_m"] <= 1e-3 and 0.1 <= drawn["jitter_tau_s"] <= 0.15
    assert np.max(np.abs(np.median(human_error, axis=0))) < 5 * drawn["bias_std_m"]


def test_cameras_have_a_lens_in_the_video_and_in_session_json(human_session, clean_session):
    truth = json.loads((human_session / "ground_truth" / "truth.json").read_text())
    for session, distorted in ((human_session, True), (clean_session, False)):
        for camera in load_session(session)["cameras"]:
            intrinsics = Intrinsics.from_json(camera["intrinsics"])
            assert intrinsics.distorted == distorted
            if distorted:
                side = camera["side"]
                assert (
                    list(intrinsics.distortion) == truth["realism"]["cameras"][side]["coefficients"]
                )
                assert -0.12 <= intrinsics.distortion[0] <= -0.05


def test_rendered_lens_is_the_one_session_json_states():
    """A point of the table seen through the lens lands where OpenCV's plumb-bob model of the
    written intrinsics projects it, not where the pinhole does."""
    rng = np.random.default_rng(0)
    lens = lens_intrinsics(320, 240, rng)
    pinhole = default_intrinsics(320, 240)
    scene = Scene.generate(0, [])
    T_world_camera = np.eye(4)
    T_world_camera[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
    T_world_camera[2, 3] = 0.3
    a = render_frame(scene, pinhole, T_world_camera, 0.08, (None, None), noise_std=0, rng=None)
    b = render_frame(scene, lens, T_world_camera, 0.08, (None, None), noise_std=0, rng=None)
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (a, b)]
    # Match features of the pinhole image in the lens image: the lens moves them as stated.
    pts = cv2.goodFeaturesToTrack(gray[0], 200, 0.01, 8).reshape(-1, 2)
    pts = pts[np.linalg.norm(pts - [160, 120], axis=1) > 70]  # away from the centre: it moves
    found, status, _ = cv2.calcOpticalFlowPyrLK(gray[0], gray[1], pts.astype(np.float32), None)
    found, pts = found[status.ravel() == 1], pts[status.ravel() == 1]
    normalised = (pts - [pinhole.cx, pinhole.cy]) / pinhole.fx
    expected, _ = cv2.projectPoints(
        np.c_[normalised, np.ones(len(pts))], np.zeros(3), np.zeros(3), lens.K, lens.dist
    )
    expected = expected.reshape(-1, 2)
    assert len(pts) > 20
    assert np.median(np.linalg.norm(found - expected, axis=1)) < 0.5
    assert np.median(np.linalg.norm(found - pts, axis=1)) > 2.0


def test_extrinsics_are_calibrated_close_to_but_not_the_truth(human_session):
    truth = json.loads((human_session / "ground_truth" / "truth.json").read_text())
    record = truth["realism"]["extrinsics"]
    assert record["source"].startswith("umi calibrate"), record
    assert record["takes"][-1]["accepted"]
    rig = session_rig(3, "human")
    for tracker in load_session(human_session)["trackers"]:
        if "extrinsics" not in tracker:
            continue
        side = tracker["role"].removesuffix("_gripper")
        for name, true_T in (
            ("T_tracker_tcp", rig.T_tracker_tcp(side)),
            ("T_tracker_camera", rig.T_tracker_camera(side)),
        ):
            T = np.asarray(tracker["extrinsics"][name])
            error_mm = np.linalg.norm(T[:3, 3] - true_T[:3, 3]) * 1e3
            assert 0.0 < error_mm < 5.0, (side, name, error_mm)
            assert record[side][name]["error_mm"] == pytest.approx(error_mm, abs=1e-3)
        assert tracker["extrinsics"]["residual_mm"] <= 2.0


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
    # Through the lens, the calibrated extrinsics and the wandering tracker error, the poses and
    # widths still come out right: the intrinsics state the lens the video was made with.
    gt = dict(np.load(human_session / "ground_truth" / "right_camera.npz"))
    pos_err, width_err = [], []
    for episode in outcome.episodes:
        by_topic: dict[str, list] = {}
        with open(tmp_path / "episodes" / f"{episode}.mcap", "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, message, proto in reader.iter_decoded_messages():
                by_topic.setdefault(channel.topic, []).append((message.log_time, proto))
        poses = by_topic["/right_tcp/pose"]
        grips = [g for _, g in by_topic["/right_gripper/state"]]
        for (t, pose), grip in zip(poses, grips, strict=True):
            i = int(np.argmin(np.abs(gt["t_exposure_host_ns"] - t)))
            p = pose.pose.position
            pos_err.append(np.linalg.norm([p.x, p.y, p.z] - gt["T_world_tcp"][i][:3, 3]))
            if grip.valid:
                width_err.append(abs(grip.width_m - gt["width_m"][i]))
    assert np.median(pos_err) < 4e-3
    assert np.median(width_err) < 1.5e-3
