"""Bimanual task scripts: a task brief becomes clips of primitive steps and smooth motion for both arms.

Frames: motion is in the ``table`` frame (z up, the table top is the plane z = 0, see
:mod:`umi_sim.rig`); the operator stands at -y and looks along +y, the right hand
works at +x. TCP axes follow the camera's (OpenCV): z is the approach direction, x points to the
operator's right, y down in the image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from umi_sim.motion import Trajectory

WIDTH_OPEN_M = 0.080
WIDTH_RANGE_M = (0.0, 0.088)


@dataclass(frozen=True)
class Brief:
    task_id: str
    family: str
    brief: str
    objects: tuple[str, ...]
    # Each clip: (instruction, [(primitive, hand, object or None), ...]).
    clips: tuple[tuple[str, tuple[tuple[str, str, str], ...]], ...]


BRIEFS: dict[str, Brief] = {
    b.task_id: b
    for b in (
        Brief(
            "A038",
            "surface_interaction",
            "A038 Wiping: clean diverse household surfaces with a damp cloth for 20 minutes; "
            "move objects out of the way first.",
            ("yellow sponge", "red cup"),
            (
                (
                    "Wipe the table with the sponge.",
                    (
                        ("reach", "right", "yellow sponge"),
                        ("grasp", "right", "yellow sponge"),
                        ("lift", "right", "yellow sponge"),
                        ("wipe", "right", "yellow sponge"),
                        ("place", "right", "yellow sponge"),
                        ("release", "right", "yellow sponge"),
                    ),
                ),
                (
                    "Move the cup aside and wipe under it.",
                    (
                        ("reach", "left", "red cup"),
                        ("grasp", "left", "red cup"),
                        ("lift", "left", "red cup"),
                        ("move", "left", "red cup"),
                        ("place", "left", "red cup"),
                        ("release", "left", "red cup"),
                        ("reach", "right", "yellow sponge"),
                        ("grasp", "right", "yellow sponge"),
                        ("wipe", "right", "yellow sponge"),
                        ("release", "right", "yellow sponge"),
                    ),
                ),
            ),
        ),
        Brief(
            "B012",
            "other",
            "B012 Tidying: put the objects on the table into the box, one hand at a time.",
            ("blue box", "green block", "red cup"),
            (
                (
                    "Put the green block into the blue box.",
                    (
                        ("reach", "right", "green block"),
                        ("grasp", "right", "green block"),
                        ("lift", "right", "green block"),
                        ("move", "right", "green block"),
                        ("place", "right", "green block"),
                        ("release", "right", "green block"),
                    ),
                ),
                (
                    "Hand the red cup from the left hand to the right hand.",
                    (
                        ("reach", "left", "red cup"),
                        ("grasp", "left", "red cup"),
                        ("lift", "left", "red cup"),
                        ("move", "left", "red cup"),
                        ("reach", "right", "red cup"),
                        ("grasp", "right", "red cup"),
                        ("release", "left", "red cup"),
                        ("place", "right", "red cup"),
                        ("release", "right", "red cup"),
                    ),
                ),
            ),
        ),
        Brief(
            "C021",
            "deformable",
            "C021 Folding: fold the towels on the table in half with both hands.",
            ("white towel",),
            (
                (
                    "Fold the white towel in half.",
                    (
                        ("reach", "both", "white towel"),
                        ("grasp", "both", "white towel"),
                        ("lift", "both", "white towel"),
                        ("fold", "both", "white towel"),
                        ("release", "both", "white towel"),
                    ),
                ),
            ),
        ),
        Brief(
            "D007",
            "dynamic_fluid",
            "D007 Pouring: pour water from the bottle into the cup and shake it before pouring.",
            ("green bottle", "red cup"),
            (
                (
                    "Shake the bottle and pour it into the cup.",
                    (
                        ("reach", "right", "green bottle"),
                        ("grasp", "right", "green bottle"),
                        ("lift", "right", "green bottle"),
                        ("shake", "right", "green bottle"),
                        ("reach", "left", "red cup"),
                        ("grasp", "left", "red cup"),
                        ("pour", "right", "green bottle"),
                        ("place", "right", "green bottle"),
                        ("release", "both", "green bottle"),
                    ),
                ),
            ),
        ),
        Brief(
            "F010",
            "contact_rich",
            "F010 Pressing: press the buttons and open the drawer.",
            ("black button", "brown drawer"),
            (
                (
                    "Press the black button twice.",
                    (
                        ("reach", "right", "black button"),
                        ("press", "right", "black button"),
                        ("press", "right", "black button"),
                    ),
                ),
                (
                    "Open the drawer, then close it.",
                    (
                        ("reach", "left", "brown drawer"),
                        ("grasp", "left", "brown drawer"),
                        ("open", "left", "brown drawer"),
                        ("close", "left", "brown drawer"),
                        ("release", "left", "brown drawer"),
                    ),
                ),
            ),
        ),
    )
}


@dataclass(frozen=True)
class Step:
    primitive: str
    hand: str
    object: str
    t_start_s: float
    t_end_s: float
    clip_index: int


@dataclass(frozen=True)
class Clip:
    task_id: str
    instruction: str
    t_start_s: float
    t_end_s: float


@dataclass(frozen=True)
class Effect:
    """One thing the ``human`` operator (umi_sim.human) did that the scripted one never does."""

    effect: str
    side: str
    t_s: float  # when it began, seconds since the session's host epoch
    step: int | None  # index into Script.steps; None while the hand is idle
    figures: dict[str, float]  # what was drawn, each name with its unit


@dataclass
class Episode:
    """One START..STOP of the ``human`` operator: its clips and how late the buttons were pressed."""

    start_delay_s: float
    stop_delay_s: float = 0.0
    clips: list[int] = field(default_factory=list)


@dataclass
class Script:
    right: Trajectory
    left: Trajectory
    clips: list[Clip] = field(default_factory=list)
    steps: list[Step] = field(default_factory=list)
    events: list[tuple[float, str]] = field(default_factory=list)
    duration_s: float = 0.0
    # What the ``human`` realism level drew (umi_sim.human); empty at ``clean``.
    effects: list[Effect] = field(default_factory=list)
    episodes: list[Episode] = field(default_factory=list)
    realism_params: dict[str, object] = field(default_factory=dict)


def approach_rotation(yaw_rad: float, pitch_rad: float) -> Rotation:
    """TCP orientation pointing along ``yaw`` (about world z, 0 = +y) and ``pitch`` below horizontal."""
    fwd = np.array([-np.sin(yaw_rad), np.cos(yaw_rad), 0.0])
    z = np.cos(pitch_rad) * fwd + np.array([0.0, 0.0, -np.sin(pitch_rad)])
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Rotation.from_matrix(np.stack([x, y, z], axis=1))


class _Arm:
    """One hand's waypoint builder with the small choices a person makes each time."""

    def __init__(self, side: str, traj: Trajectory, rng: np.random.Generator):
        self.side, self.traj, self.rng = side, traj, rng
        self.sign = 1.0 if side == "right" else -1.0

    def rest_pose(self) -> tuple[np.ndarray, Rotation]:
        p = np.array([self.sign * 0.22, -0.25, 0.30]) + self.rng.normal(0, 0.02, 3)
        return p, approach_rotation(-self.sign * 0.2, np.deg2rad(55))

    def _rot(self, pitch_deg: float = 65.0) -> Rotation:
        yaw = -self.sign * self.rng.uniform(0.05, 0.35)
        return approach_rotation(yaw, np.deg2rad(pitch_deg + self.rng.normal(0, 4)))

    def _d(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def act(self, primitive: str, target: np.ndarray, grasp_width_m: float) -> None:
        t, rng = self.traj, self.rng
        down = np.array([0.0, 0.0, 1.0])
        if primitive == "reach":
            # The TCP is between the fingertips, so "at the object" is a few cm above its top.
            above = target + down * self._d(0.10, 0.14)
            t.to(self._d(0.9, 1.4), above, self._rot(), WIDTH_OPEN_M)
            t.to(self._d(0.5, 0.8), target + down * 0.035)
        elif primitive == "grasp":
            t.to(self._d(0.4, 0.6), width_m=grasp_width_m).hold(self._d(0.1, 0.3))
        elif primitive == "release":
            t.to(self._d(0.4, 0.6), width_m=WIDTH_OPEN_M)
            t.to(self._d(0.5, 0.8), t.position + down * 0.08)
        elif primitive == "lift":
            t.to(self._d(0.6, 0.9), t.position + down * self._d(0.08, 0.14))
        elif primitive == "move":
            goal = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.25), t.position[2]])
            goal[0] = self.sign * abs(goal[0])
            t.to(self._d(1.0, 1.5), goal, self._rot())
        elif primitive == "place":
            t.to(self._d(0.6, 0.9), np.array([*t.position[:2], 0.035]))
        elif primitive == "wipe":
            base = np.array([*t.position[:2], 0.03])
            t.to(0.6, base)
            direction = np.array([np.cos(a := rng.uniform(0, np.pi)), np.sin(a), 0.0])
            for k in range(int(rng.integers(4, 7))):
                t.to(self._d(0.35, 0.5), base + (1 if k % 2 == 0 else -1) * 0.06 * direction)
            t.to(0.4, base)
        elif primitive == "shake":
            base, rot = t.position.copy(), t.orientation
            for k in range(int(rng.integers(5, 8))):
                sgn = 1 if k % 2 == 0 else -1
                tilt = Rotation.from_rotvec(rot.apply([sgn * 0.25, 0, 0]))
                t.to(0.22, base + sgn * np.array([0, 0, 0.03]), tilt * rot)
            t.to(0.3, base, rot)
        elif primitive == "press":
            # People press with the gripper closed, fingers together.
            start = t.position.copy()
            t.to(0.3, width_m=0.01)
            t.to(self._d(0.3, 0.45), start - down * 0.03).hold(0.15).to(self._d(0.3, 0.45), start)
        elif primitive == "pour":
            rot = t.orientation
            tilt = Rotation.from_rotvec(rot.apply([0, 0, self.sign * np.deg2rad(95)]))
            t.to(0.6, target + np.array([-self.sign * 0.08, -0.02, 0.16]))
            t.to(self._d(1.0, 1.3), rotation=tilt * rot).hold(self._d(0.8, 1.2))
            t.to(self._d(0.8, 1.0), rotation=rot)
        elif primitive in ("open", "close"):
            pull = np.array([0.0, -1.0 if primitive == "open" else 1.0, 0.0])
            t.to(self._d(1.0, 1.4), t.position + pull * self._d(0.12, 0.18))
        elif primitive == "fold":
            goal = t.position + np.array([0.0, -0.18, 0.0])
            t.to(self._d(0.8, 1.0), t.position + np.array([0.0, -0.09, 0.10]))
            t.to(self._d(0.8, 1.0), np.array([*goal[:2], 0.04]))
        else:
            raise ValueError(f"unknown primitive {primitive!r}")


def _grasp_width(obj: str) -> float:
    for word, width in (("sponge", 0.045), ("cup", 0.055), ("block", 0.03), ("bottle", 0.05)):
        if word in obj:
            return width
    return 0.02


def make_script(
    brief: Brief,
    object_positions: dict[str, np.ndarray],
    duration_s: float,
    rng: np.random.Generator,
) -> Script:
    """Clips from ``brief`` in turn until ``duration_s``, each inside a START..STOP (or ABORT)."""
    right, left = (
        Trajectory(sway_seed=int(rng.integers(1 << 31))),
        Trajectory(sway_seed=int(rng.integers(1 << 31))),
    )
    arms = {"right": _Arm("right", right, rng), "left": _Arm("left", left, rng)}
    for arm in arms.values():
        p, r = arm.rest_pose()
        arm.traj.start(0.0, p, r, WIDTH_OPEN_M)
    script = Script(right=right, left=left)

    def sync(t_s: float) -> None:
        for arm in arms.values():
            if arm.traj.end_s < t_s:
                arm.traj.hold(t_s - arm.traj.end_s)

    now = float(rng.uniform(1.0, 2.0))
    sync(now)
    clip_index = 0
    while True:
        instruction, steps = brief.clips[clip_index % len(brief.clips)]
        estimate = 2.2 * len(steps) + 3.0
        if now + estimate > duration_s - 1.0:
            break
        script.events.append((now - 0.3, "START"))
        clip_start = now
        for primitive, hand, obj in steps:
            target = object_positions[obj] + rng.normal(0, 0.01, 3) * [1, 1, 0]
            acting = ["right", "left"] if hand == "both" else [hand]
            for side in acting:
                offset = np.array([(0.08 if side == "right" else -0.08) * (hand == "both"), 0, 0])
                arms[side].act(primitive, target + offset, _grasp_width(obj))
            end = max(arms[s].traj.end_s for s in acting)
            sync(end)
            script.steps.append(Step(primitive, hand, obj, now, end, len(script.clips)))
            now = end
        script.clips.append(Clip(brief.task_id, instruction, clip_start, now))
        script.events.append((now + 0.3, "ABORT" if rng.random() < 0.1 else "STOP"))
        # Idle: both hands go back to rest and wait, which the annotator must not label as a task.
        for arm in arms.values():
            p, r = arm.rest_pose()
            arm.traj.to(rng.uniform(1.0, 1.5), p, r, WIDTH_OPEN_M)
        now = max(a.traj.end_s for a in arms.values()) + rng.uniform(1.0, 2.5)
        sync(now)
        clip_index += 1
    sync(duration_s)
    script.duration_s = duration_s
    return script
