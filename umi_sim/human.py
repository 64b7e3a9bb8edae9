"""The ``human`` realism level of the task scripts: an operator who moves like a person.

At ``clean`` (:func:`umi_sim.task.make_script`) every primitive is rest-to-rest minimum-jerk motion,
the idle arm holds still and each START..STOP holds one task clip. Here, on top of the same
primitives (the same :meth:`umi_sim.task._Arm.act`):

- **co-articulation**: a sub-movement begins 0.05-0.3 s before the previous one of that hand ends,
  the two superposed (:mod:`umi_sim.motion`);
- **hesitations**: a targeted move stops part-way for 0.15-0.6 s, then goes on;
- **corrective sub-moves**: a targeted move misses by 1-3 cm and a short second movement fixes it;
- **failed grasps and re-grasps**: the fingers close, open again, the hand shifts and closes again;
  or, holding an object, the fingers loosen and close again (a within-hand adjustment);
- **idle hands**: the hand not acting drifts at 0.5-3 cm/s and now and then fidgets;
- **a helping hand**: sometimes the idle hand comes over to steady the work, without grasping;
- **operator timing**: START is pressed 0.2-2 s before the task begins and STOP 0.2-2 s after it
  ends, and one START..STOP holds one to four task clips with transitions between them.

Each figure and the real-world measurement it is modelled on are in ``docs/sim_realism.md``.

Ground truth is labelled the way a human annotator labels a video (``docs/sim_realism.md``,
"Labelling convention"): a failed grasp and its re-grasp are one ``grasp`` step; a correction
belongs to the step whose target it corrects; a pause belongs to the step it interrupts; a
helping hand leaves the step's ``hand`` as it is; between two steps that overlap, the boundary is
the middle of the overlap, where the speed of the hand is lowest.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from umi_sim.motion import Trajectory
from umi_sim.task import (
    WIDTH_OPEN_M,
    Brief,
    Clip,
    Effect,
    Episode,
    Script,
    Step,
    _Arm,
    _grasp_width,
)


@dataclass(frozen=True)
class HumanParams:
    """The operator's habits; ``docs/sim_realism.md`` gives the source of each range."""

    overlap_s: tuple[float, float] = (0.05, 0.3)
    overlap_probability: float = 0.7
    pause_s: tuple[float, float] = (0.15, 0.6)
    pause_probability: float = 0.15
    miss_m: tuple[float, float] = (0.01, 0.03)
    correction_s: tuple[float, float] = (0.15, 0.35)
    correction_probability: float = 0.3
    failed_grasp_probability: float = 0.15
    regrasp_probability: float = 0.1
    drift_speed_m_s: tuple[float, float] = (0.005, 0.03)
    drift_radius_m: float = 0.08
    fidget_probability: float = 0.15  # per drift segment of 0.8-2 s
    fidget_m: tuple[float, float] = (0.01, 0.03)
    help_probability: float = 0.25
    start_delay_s: tuple[float, float] = (0.2, 2.0)
    stop_delay_s: tuple[float, float] = (0.2, 2.0)
    clips_per_episode: tuple[int, int] = (1, 4)
    transition_s: tuple[float, float] = (0.5, 2.5)


# Moves aimed at a place (where missing it and correcting is possible) versus rhythmic ones.
_TARGETED = ("reach", "place", "move", "lift", "open", "close", "fold")
_HOLDING = ("lift", "move", "place", "shake", "pour")
_HELPABLE = ("wipe", "pour", "open", "close", "move", "fold", "shake")


@dataclass
class HumanTrajectory(Trajectory):
    """A trajectory whose moves pass through the operator's habits (:class:`_Habits`)."""

    habits: _Habits | None = field(default=None, repr=False, compare=False)

    def to(self, duration_s, position_m=None, rotation=None, width_m=None, lead_s=0.0):
        if self.habits is None:
            return super().to(duration_s, position_m, rotation, width_m, lead_s)
        self.habits.move(self, duration_s, position_m, rotation, width_m)
        return self


class _Habits:
    """Turns one intended move into what a person does; logs each effect drawn."""

    def __init__(self, rng: np.random.Generator, params: HumanParams):
        self.rng, self.p = rng, params
        self.effects: list[Effect] = []
        self.primitive: str | None = None  # the primitive being acted, None while idle
        self.step: int | None = None
        self.side = ""

    def log(self, effect: str, t_s: float, **figures: float) -> None:
        self.effects.append(Effect(effect, self.side, round(t_s, 4), self.step, figures))

    def _u(self, lo_hi: tuple[float, float]) -> float:
        return float(self.rng.uniform(*lo_hi))

    def move(self, traj: Trajectory, duration_s, position_m, rotation, width_m) -> None:
        plain = position_m is None and rotation is None and width_m is None
        if plain or self.primitive is None:
            Trajectory.to(traj, duration_s, position_m, rotation, width_m)
            return
        start = traj.position.copy()
        target = start if position_m is None else np.asarray(position_m, dtype=np.float64)
        distance = float(np.linalg.norm(target - start))
        targeted = self.primitive in _TARGETED and distance > 0.03
        if targeted and self.rng.random() < self.p.pause_probability:
            f = self._u((0.35, 0.7))
            mid = start + f * (target - start) + self.rng.normal(0, 0.004, 3)
            mid_rot = None
            if rotation is not None:
                delta = (traj.orientation.inv() * rotation).as_rotvec()
                mid_rot = traj.orientation * Rotation.from_rotvec(f * delta)
            mid_w = None if width_m is None else traj.width_m[-1] + f * (width_m - traj.width_m[-1])
            self._lead_to(traj, duration_s * max(f, 0.4), mid, mid_rot, mid_w)
            pause = self._u(self.p.pause_s)
            self.log("pause", traj.end_s, pause_s=round(pause, 4))
            Trajectory.to(traj, pause)
            duration_s *= max(1.0 - f, 0.4)
        if targeted and self.rng.random() < self.p.correction_probability:
            along = (target - start) / max(distance, 1e-9)
            side = np.cross(along, [0.0, 0.0, 1.0])
            miss = self._u(self.p.miss_m) * (
                (1 if self.rng.random() < 0.5 else -1) * 0.8 * along
                + self.rng.normal(0, 0.4) * side
            )
            self._lead_to(traj, duration_s, target + miss, rotation, width_m)
            fix = self._u(self.p.correction_s)
            self.log("correction", traj.end_s, miss_m=round(float(np.linalg.norm(miss)), 4))
            # The correction starts as the primary move slows (Meyer et al. 1988): co-articulated.
            Trajectory.to(traj, fix, target, lead_s=min(0.08, 0.3 * fix))
            return
        self._lead_to(traj, duration_s, position_m, rotation, width_m)

    def _lead_to(self, traj: Trajectory, duration_s, position_m, rotation, width_m) -> None:
        """One move, begun before the previous one of this hand ends (unless that was a hold)."""
        lead = 0.0
        previous_moved = len(traj.t_s) >= 2 and not _is_hold(traj)
        if previous_moved and self.rng.random() < self.p.overlap_probability:
            previous = traj.t_s[-1] - (traj.begin_s[-1] if traj.begin_s else traj.t_s[-2])
            lead = min(self._u(self.p.overlap_s), 0.5 * previous, 0.5 * float(duration_s))
        Trajectory.to(traj, duration_s, position_m, rotation, width_m, lead_s=lead)
        if lead > 0:
            self.log("overlap", traj.begin_s[-1], overlap_s=round(lead, 4))


def _is_hold(traj: Trajectory) -> bool:
    return (
        np.array_equal(traj.position_m[-1], traj.position_m[-2])
        and traj.width_m[-1] == traj.width_m[-2]
        and traj.rotation[-1] is traj.rotation[-2]
    )


class _Operator:
    """Both hands, the habits they share, and the idle time between what they do."""

    def __init__(self, rng: np.random.Generator, params: HumanParams):
        self.rng, self.p = rng, params
        self.habits = _Habits(rng, params)
        self.arms: dict[str, _Arm] = {}
        for side in ("right", "left"):
            traj = HumanTrajectory(sway_seed=int(rng.integers(1 << 31)), habits=self.habits)
            self.arms[side] = _Arm(side, traj, rng)
        for arm in self.arms.values():
            p, r = arm.rest_pose()
            Trajectory.start(arm.traj, 0.0, p, r, WIDTH_OPEN_M)

    def traj(self, side: str) -> Trajectory:
        return self.arms[side].traj

    def idle(self, side: str, until_s: float) -> None:
        """Drift and fidget (never a hold) until ``until_s``, within a few cm of where it began."""
        traj, h = self.traj(side), self.habits
        h.primitive, h.step, h.side = None, None, side
        anchor = traj.position.copy()
        speed = self._u(self.p.drift_speed_m_s)
        if until_s - traj.end_s > 0.3:
            h.log("drift", traj.end_s, speed_m_s=round(speed, 4), until_s=round(until_s, 4))
        while until_s - traj.end_s > 0.3:
            seg = min(self._u((0.8, 2.0)), until_s - traj.end_s)
            if seg > 0.9 and self.rng.random() < self.p.fidget_probability:
                size = self._u(self.p.fidget_m)
                wobble = Rotation.from_rotvec(self.rng.normal(0, np.deg2rad(4), 3))
                out = traj.position + _unit(self.rng) * size
                t0 = traj.end_s
                Trajectory.to(traj, 0.4 * seg, out, wobble * traj.orientation)
                Trajectory.to(traj, 0.6 * seg, traj.position_m[-2], traj.rotation[-2])
                h.log("fidget", t0, size_m=round(size, 4))
                continue
            direction = _unit(self.rng) * [1.0, 1.0, 0.4]
            if np.linalg.norm(traj.position - anchor) > self.p.drift_radius_m:
                direction = anchor - traj.position
            direction /= np.linalg.norm(direction)
            turn = Rotation.from_rotvec(self.rng.normal(0, np.deg2rad(1.5), 3))
            Trajectory.to(
                traj, seg, traj.position + direction * speed * seg, turn * traj.orientation
            )
        if traj.end_s < until_s:
            Trajectory.to(traj, until_s - traj.end_s)

    def _u(self, lo_hi: tuple[float, float]) -> float:
        return float(self.rng.uniform(*lo_hi))

    def act(self, step_index: int, primitive: str, side: str, target, width: float) -> None:
        arm, h = self.arms[side], self.habits
        h.primitive, h.step, h.side = primitive, step_index, side
        traj = arm.traj
        if primitive == "grasp" and self.rng.random() < self.p.failed_grasp_probability:
            t0 = traj.end_s
            h._lead_to(traj, self._u((0.3, 0.5)), None, None, width)
            Trajectory.to(traj, self._u((0.1, 0.25)))
            Trajectory.to(traj, self._u((0.3, 0.4)), width_m=WIDTH_OPEN_M)
            shift = self.rng.normal(0, 0.008, 3) * [1, 1, 0.5]
            h._lead_to(traj, self._u((0.3, 0.5)), traj.position + shift, None, None)
            h.log("failed_grasp", t0, shift_m=round(float(np.linalg.norm(shift)), 4))
        arm.act(primitive, target, width)
        holding = traj.width_m[-1] < WIDTH_OPEN_M - 0.01
        if primitive in _HOLDING and holding and self.rng.random() < self.p.regrasp_probability:
            t0 = traj.end_s
            w = traj.width_m[-1]
            Trajectory.to(traj, self._u((0.2, 0.3)), width_m=min(w + self._u((0.01, 0.02)), 0.088))
            Trajectory.to(traj, self._u((0.08, 0.15)))
            Trajectory.to(traj, self._u((0.2, 0.3)), width_m=w)
            h.log("regrasp", t0)

    def help(self, step_index: int, side: str, target: np.ndarray, t0: float, t1: float) -> bool:
        """The idle hand steadies the work from ``t0`` to ``t1`` (near the target, not on it)."""
        traj, h = self.traj(side), self.habits
        t0 = max(t0, traj.end_s)
        holding = traj.width_m[-1] < WIDTH_OPEN_M - 0.01  # a hand holding something stays put
        if holding or t1 - t0 < 2.0 or self.rng.random() >= self.p.help_probability:
            return False
        if traj.end_s < t0:
            Trajectory.to(traj, t0 - traj.end_s)
        h.primitive, h.step, h.side = None, step_index, side
        back, back_rot = traj.position.copy(), traj.orientation
        sign = 1.0 if side == "right" else -1.0
        steady = np.array([target[0] + sign * self._u((0.1, 0.16)), target[1], 0.06])
        # As long as a reach of that distance takes (the scripted reach: about 0.4 m/s mean).
        d_in = float(np.clip(np.linalg.norm(steady - back) / 0.4, 0.5, (t1 - t0 - 0.4) / 2.2))
        d_out = d_in * self._u((0.9, 1.2))
        Trajectory.to(traj, d_in, steady, self.arms[side]._rot(75.0))
        Trajectory.to(traj, max(t1 - t0 - d_in - d_out, 0.2))
        Trajectory.to(traj, d_out, back, back_rot)
        h.log("helper", t0, t_end_s=round(traj.end_s, 4))
        return True


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(0, 1, 3)
    return v / np.linalg.norm(v)


def make_human_script(
    brief: Brief,
    object_positions: dict[str, np.ndarray],
    duration_s: float,
    rng: np.random.Generator,
    params: HumanParams = HumanParams(),
) -> Script:
    """Episodes of one to four clips from ``brief`` in turn until ``duration_s``, done by a person."""
    op = _Operator(rng, params)
    script = Script(right=op.traj("right"), left=op.traj("left"))

    def sync(t_s: float, busy: tuple[str, ...] = ()) -> None:
        for side in ("right", "left"):
            if side not in busy and op.traj(side).end_s < t_s:
                op.idle(side, t_s)

    now = float(rng.uniform(1.0, 2.0))
    sync(now)
    clip_index = 0
    while True:
        n_clips = int(rng.integers(params.clips_per_episode[0], params.clips_per_episode[1] + 1))
        planned = [brief.clips[(clip_index + k) % len(brief.clips)] for k in range(n_clips)]
        while planned and now + _estimate_s(planned) > duration_s - 1.0:
            planned.pop()
        if not planned:
            break
        script.events.append((now, "START"))
        episode = Episode(start_delay_s=round(op._u(params.start_delay_s), 4))
        script.episodes.append(episode)
        now += episode.start_delay_s
        sync(now)
        for k, (instruction, steps) in enumerate(planned):
            if k:
                now = _transition(op, now, params)
                sync(now)
            clip_start = now
            for primitive, hand, obj in steps:
                now = _step(op, script, now, primitive, hand, obj, object_positions, rng)
            script.clips.append(Clip(brief.task_id, instruction, clip_start, now))
            episode.clips.append(len(script.clips) - 1)
            clip_index += 1
        stop_delay = op._u(params.stop_delay_s)
        episode.stop_delay_s = round(stop_delay, 4)
        sync(now + op._u((0.0, stop_delay)))
        script.events.append((now + stop_delay, "ABORT" if rng.random() < 0.1 else "STOP"))
        for arm in op.arms.values():
            p, r = arm.rest_pose()
            op.habits.primitive = None
            Trajectory.to(arm.traj, rng.uniform(1.0, 1.5), p, r, WIDTH_OPEN_M)
        now = max(max(a.traj.end_s for a in op.arms.values()), now + stop_delay) + rng.uniform(
            1.0, 2.5
        )
        sync(now)
    sync(duration_s)
    script.duration_s = duration_s
    script.realism_params = dataclasses.asdict(params)
    script.effects = op.habits.effects
    return script


def _estimate_s(planned) -> float:
    """A generous length of ``planned`` clips with their start, transitions and stop."""
    return sum(2.4 * len(steps) + 1.5 for _, steps in planned) + 3.5


def _transition(op: _Operator, now: float, params: HumanParams) -> float:
    """Between two clips of one episode: the hands come part-way back, and wait a moment."""
    length = op._u(params.transition_s)
    for side, arm in op.arms.items():
        if arm.traj.end_s <= now:
            rest, _ = arm.rest_pose()
            op.habits.primitive, op.habits.step, op.habits.side = None, None, side
            towards = arm.traj.position + op._u((0.3, 0.7)) * (rest - arm.traj.position)
            Trajectory.to(arm.traj, max(0.5, 0.6 * length), towards)
    op.habits.step, op.habits.side = None, "both"
    op.habits.log("transition", now, length_s=round(length, 4))
    return max(now + length, *(a.traj.end_s for a in op.arms.values()))


def _step(op, script, now, primitive, hand, obj, object_positions, rng) -> float:
    """Act one step; append it to ``script`` with its boundary at the middle of any overlap."""
    target = object_positions[obj] + rng.normal(0, 0.01, 3) * [1, 1, 0]
    acting = ["right", "left"] if hand == "both" else [hand]
    index = len(script.steps)
    first_segment = {s: len(op.traj(s).t_s) - 1 for s in acting}
    for side in acting:
        offset = np.array([(0.08 if side == "right" else -0.08) * (hand == "both"), 0, 0])
        op.act(index, primitive, side, target + offset, _grasp_width(obj))
    end = max(op.traj(s).end_s for s in acting)
    begins = [_segment_begin(op.traj(s), first_segment[s]) for s in acting]
    start = now
    same_clip = bool(script.steps) and script.steps[-1].clip_index == len(script.clips)
    if same_clip and min(begins) < now:
        # The boundary a person labels between overlapping moves: the middle of the overlap.
        start = 0.5 * (min(begins) + now)
        script.steps[-1] = dataclasses.replace(script.steps[-1], t_end_s=start)
    idle = [s for s in ("right", "left") if s not in acting]
    if idle and primitive in _HELPABLE:
        op.help(index, idle[0], target, now, end)
    for side in ("right", "left"):
        if op.traj(side).end_s < end:
            op.idle(side, end)
    script.steps.append(Step(primitive, hand, obj, start, end, len(script.clips)))
    return end


def _segment_begin(traj: Trajectory, k: int) -> float:
    if k >= len(traj.t_s) - 1:
        return traj.end_s
    return traj.begin_s[k] if traj.begin_s else traj.t_s[k]
