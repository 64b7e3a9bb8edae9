"""annotate's motion rules on real handheld VIVE tracks (../shared/fixtures/vive_libsurvive).

The simulator's motion is what its own rules made; these recordings are people moving (and leaving
still) real trackers. Each is fused to 30 Hz frames with the project's fusion (as ingest would) and
given to annotate as a one-arm episode whose gripper holds something (libsurvive records no
gripper), so every purposeful movement should become a step and nothing else should.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from annotate.clips import find_clips
from annotate.motion import strokes
from annotate.signals import Params, compute_signals
from annotate.steps import find_steps
from schemas.episode_read import ArmTrack, Episode
from umi_ingest.fusion.fuse import clean_samples, fuse_tracker
from umi_ingest.libsurvive import read_libsurvive

FIXTURES = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "vive_libsurvive"
NAN_CRASH = FIXTURES / "nan_crash_windows.rec.gz"
HAAGH = FIXTURES / "haagh-tracking.rec.gz"
FRAME_NS = 33_333_333
HELD_WIDTH_M = 0.03


@functools.cache
def _fused(path: Path, device: str):
    t, T, trusted, _ = clean_samples(read_libsurvive(path)[device])
    frames = np.arange(t[0] + 50_000_000, t[-1] - 50_000_000, FRAME_NS)
    return t[0], frames, fuse_tracker(t, T, trusted, frames)


def _episode(path: Path, device: str, slow: float = 1.0, drift_mps: float = 0.0) -> Episode:
    """``device`` of a recording as a one-arm episode at 30 Hz; ``slow`` stretches its time
    (the same path, ``slow`` times slower); ``drift_mps`` adds a steady creep along x."""
    if not path.exists():
        pytest.skip(
            f"real VIVE fixture {path.name} not found at {path.parent} (../shared/fixtures)"
        )
    t0, frames, f = _fused(path, device)
    pose = f.T.copy()
    n = len(frames)
    t_ns = t0 + np.round((frames - t0) * slow).astype(np.int64)
    pose[:, 0, 3] += drift_mps * (t_ns - t_ns[0]) * 1e-9
    arm = ArmTrack(
        T_world_tcp=pose,
        pose_valid=f.valid,
        width_m=np.full(n, HELD_WIDTH_M),
        width_valid=np.ones(n, bool),
    )
    return Episode(
        path=path, episode_id=device, session_id="libsurvive", t_ns=t_ns, arms={"right": arm},
        metadata={},
    )  # fmt: skip


def _steps(ep: Episode):
    sig = compute_signals(ep)
    return sig, [s for c in find_clips(sig) for s in find_steps(sig, c.start, c.end, [], "")]


@pytest.mark.parametrize("device", ["replay_T20", "replay_KN0"])
def test_still_real_devices_make_no_clip_even_drifting(device):
    # The noise floor of a real tracker at rest, as it is and with the whole device creeping at
    # 3 cm/s (the fastest drift of a hand held still): no movement, no clip, no step.
    for drift in (0.0, 0.03):
        sig = compute_signals(_episode(HAAGH, device, drift_mps=drift))
        assert strokes(sig, sig.arms["right"], 0, sig.n, Params()) == []
        assert find_clips(sig) == []


@pytest.mark.parametrize(("path", "device"), [(NAN_CRASH, "T20"), (HAAGH, "replay_KN1")])
def test_real_hand_motion_is_split_into_sensible_steps(path, device):
    ep = _episode(path, device)
    sig, steps = _steps(ep)
    seconds = sig.n / sig.fps
    moves = strokes(sig, sig.arms["right"], 0, sig.n, Params())
    durations = np.array([e - s for s, e in moves]) / sig.fps
    # Sub-movements of real hand motion last from 0.2 s (a short corrective one) to seconds, not
    # frames, at most about one a second here; turning the direction of motion into a cue must not
    # shred a curved path.
    assert len(moves) >= 5
    assert np.median(durations) >= 0.2 and len(moves) / seconds <= 1.0
    no_turns = strokes(sig, sig.arms["right"], 0, sig.n, Params(turn_rad=np.pi + 1))
    assert len(no_turns) <= len(moves) <= 1.5 * len(no_turns)
    # Steps: fewer than sub-movements (neighbours with one label merge), none a blip.
    lengths = np.array([s.end - s.start for s in steps]) / sig.fps
    assert 1 <= len(steps) <= len(moves)
    assert lengths.min() >= 0.3 and np.median(lengths) >= 1.0


def test_real_motion_near_the_purposeful_threshold():
    # The real controller's moves slowed down until their peaks straddle Params.purposeful_mps:
    # the movements that stay above it are still found, the ones below are not, and nothing is
    # found at a pace where every peak is under it.
    base = compute_signals(_episode(HAAGH, "replay_KN1"))
    peaks = [
        float(base.arms["right"].activity_mps[s:e].max())
        for s, e in strokes(base, base.arms["right"], 0, base.n, Params())
    ]
    thr = Params().purposeful_mps
    for slow in (2.0, 4.0, 8.0):
        sig = compute_signals(_episode(HAAGH, "replay_KN1", slow=slow))
        found = strokes(sig, sig.arms["right"], 0, sig.n, Params())
        above = sum(p / slow >= 1.2 * thr for p in peaks)
        below_all = all(p / slow < 0.8 * thr for p in peaks)
        assert len(found) >= above * 0.8, (slow, len(found), above)
        if below_all:
            assert found == []
