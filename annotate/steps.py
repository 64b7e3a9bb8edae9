"""Stage 2, rule-based: fine-grained steps of a clip from gripper events and speed minima.

Keyframes are where a gripper starts or stops closing or opening, and where an arm starts or stops
a stroke (a movement from rest, or from a pronounced speed minimum, to the next). Each arm's strokes
and gripper actions (*atoms*) are labelled on their own, with the arm's holding state:

- closing -> ``grasp`` (now holding), opening -> ``release``; the retreat stroke right after an
  opening, upwards, is part of the release;
- a stroke while not holding -> ``reach``;
- a stroke while holding: turned by ``pour_rot_rad`` or more -> ``pour`` (with the stroke that
  brought it over the target); within ~30 deg of the vertical -> ``lift`` (up) or ``place`` (down);
  otherwise ``move``, or ``open`` / ``close`` for an articulated object (drawer, door, lid ...),
  pulled towards the operator (against the TCP's horizontal approach direction) or pushed away; in
  a deformable-object task, every bimanual transport after the first lift is ``fold``;
- ``osc_min_strokes`` or more short strokes that reverse direction -> ``wipe`` when horizontal,
  ``shake`` otherwise (with the stroke that brought the tool down onto the surface);
- a short vertical stroke down and back up (<= ``press_max_m``) -> one ``press``, with the closing
  of the fingers and the pause before it;
- holding still for ``place_settle_s`` before an opening is ``place`` (setting the object down).

A still period otherwise belongs to the step before it (a grasp ends when the lift begins). Arms'
labels are then laid on one timeline: a frame takes the label of the arm acting in it; neighbouring
runs with the same primitive merge, and the hand is ``both`` when each arm acts in at least
``BOTH_SHARE`` of the run (known limit: "reach left, then reach right" reads as one "reach both").
The steps tile the clip without gaps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from annotate.motion import gripper_actions, strokes
from annotate.signals import ArmSignals, Params, Signals
from schemas.labels import UNKNOWN_OBJECT

__all__ = ["StepSpan", "find_steps", "ARTICULATED", "DEFORMABLE"]

ARTICULATED = ("drawer", "door", "lid", "cabinet", "fridge", "microwave", "oven", "cupboard")
DEFORMABLE = ("towel", "cloth", "shirt", "napkin", "rag", "blanket", "sheet", "garment", "sock")
CONTAINERS = ("box", "bin", "basket", "tray", "crate")
# Objects that go with a primitive, for picking the object of a grasp cycle.
AFFINITY = {
    "wipe": ("sponge", "cloth", "rag", "towel", "brush", "wipe"),
    "pour": ("bottle", "jug", "kettle", "pitcher", "carafe", "can"),
    "shake": ("bottle", "jar", "shaker", "can"),
    "press": ("button", "switch", "key", "lever"),
    "open": ARTICULATED,
    "close": ARTICULATED,
    "fold": DEFORMABLE,
}
BOTH_SHARE = 0.3


@dataclass(frozen=True)
class StepSpan:
    start: int
    end: int
    primitive: str
    hand: str
    object: str


@dataclass
class _Atom:
    start: int
    end: int
    kind: str  # "stroke", "close", "open"
    disp: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rot_rad: float = 0.0
    held: bool = False
    label: str = ""
    group: int = -1  # atoms of one press / oscillation share a group
    prep_start: int | None = None  # a step that also claims the pause before it ...
    prep_label: str = ""  # ... under this label ("" = its own)


def _disp(arm: ArmSignals, s: int, e: int) -> np.ndarray:
    return arm.pos_m[min(e, len(arm.pos_m) - 1)] - arm.pos_m[s]


def _rot(arm: ArmSignals, s: int, e: int) -> float:
    R = arm.R[s].T @ arm.R[min(e, len(arm.R) - 1)]
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def _atoms(sig: Signals, arm: ArmSignals, lo: int, hi: int, params: Params) -> list[_Atom]:
    grips = gripper_actions(sig, arm, lo, hi, params)
    atoms = [_Atom(g.start, g.end, "close" if g.closing else "open") for g in grips]
    for s, e in strokes(sig, arm, lo, hi, params):
        # A stroke inside a gripper action is the hand's tremor while squeezing: skip it.
        inside = [g for g in grips if min(e, g.end) - max(s, g.start) > 0.5 * (e - s)]
        if inside:
            continue
        d = _disp(arm, s, e)
        if np.linalg.norm(d) < params.act_path_m and _rot(arm, s, e) < params.act_rot_rad:
            continue
        atoms.append(_Atom(s, e, "stroke", d, _rot(arm, s, e)))
    atoms.sort(key=lambda a: a.start)
    return atoms


def _vertical(d: np.ndarray, up: np.ndarray, params: Params) -> int:
    """+1 mostly up, -1 mostly down, 0 otherwise."""
    n = np.linalg.norm(d)
    if n < 1e-9:
        return 0
    c = float(d @ up) / n
    return 1 if c >= params.vertical_cos else -1 if c <= -params.vertical_cos else 0


def _label_arm(
    sig: Signals, arm: ArmSignals, atoms: list[_Atom], params: Params, ctx: dict
) -> list[_Atom]:
    up = sig.up
    w_open = max(float(np.max(arm.width_m)) if arm.width_m.size else 0.0, params.open_width_m)
    held = bool(arm.width_m[atoms[0].start] < w_open - 2 * params.grip_change_m) if atoms else False
    just_released = False
    for a in atoms:
        if a.kind == "close":
            a.label, held, just_released = "grasp", True, False
        elif a.kind == "open":
            a.label, held, just_released = "release", False, True
        else:
            a.held = held
            v = _vertical(a.disp, up, params)
            if not held:
                a.label = "release" if just_released and v > 0 else "reach"
            elif a.rot_rad >= params.pour_rot_rad:
                a.label = "pour"
            elif v > 0:
                a.label = "lift"
            elif v < 0:
                a.label = "place"
            elif ctx["articulated"]:
                a.label = _open_or_close(arm, a, up)
            else:
                a.label = "move"
            just_released = False
    _oscillations(sig, atoms, params, ctx)
    _presses(sig, atoms, params, ctx)
    _pours(atoms)
    if ctx["deformable"] and ctx["bimanual"]:
        _folds(atoms)
    _settles(sig, atoms, params)
    return atoms


def _open_or_close(arm: ArmSignals, a: _Atom, up: np.ndarray) -> str:
    # The TCP's z axis is the approach direction, away from the operator: pulling against it opens.
    fwd = arm.R[a.start][:, 2]
    fwd = fwd - (fwd @ up) * up
    return "open" if float(a.disp @ fwd) < 0 else "close"


def _oscillations(sig: Signals, atoms: list[_Atom], params: Params, ctx: dict) -> None:
    i = 0
    max_len, max_gap = sig.frames(params.osc_max_stroke_s), sig.frames(0.15)
    while i < len(atoms):
        j = i
        while (
            j + 1 < len(atoms)
            and all(x.kind == "stroke" and x.held for x in (atoms[j], atoms[j + 1]))
            and atoms[j + 1].end - atoms[j + 1].start <= max_len
            and atoms[j].end - atoms[j].start <= max_len
            and atoms[j + 1].start - atoms[j].end <= max_gap
            and _cos(atoms[j].disp, atoms[j + 1].disp) <= params.osc_reverse_cos
        ):
            j += 1
        if j - i + 1 >= params.osc_min_strokes:
            group = atoms[i : j + 1]
            horiz = np.mean([np.linalg.norm(x.disp - (x.disp @ sig.up) * sig.up) for x in group])
            vert = np.mean([abs(x.disp @ sig.up) for x in group])
            label = "wipe" if horiz >= vert else "shake"
            gid = ctx["next_group"] = ctx["next_group"] + 1
            for x in group:
                x.label, x.group = label, gid
            prev = atoms[i - 1] if i > 0 else None
            if prev and prev.kind == "stroke" and prev.held and prev.label in ("place", "move"):
                prev.label, prev.group = label, gid  # bringing the tool onto the surface
            i = j + 1
        else:
            i += 1


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 1e-9 and nb > 1e-9 else 0.0


def _presses(sig: Signals, atoms: list[_Atom], params: Params, ctx: dict) -> None:
    pause = sig.frames(params.press_max_pause_s)
    i = 0
    while i + 1 < len(atoms):
        a, b = atoms[i], atoms[i + 1]
        da, db = np.linalg.norm(a.disp), np.linalg.norm(b.disp)
        if (
            a.kind == b.kind == "stroke"
            and a.group < 0
            and b.group < 0
            and _vertical(a.disp, sig.up, params) < 0
            and _vertical(b.disp, sig.up, params) > 0
            and da <= params.press_max_m
            and 0.5 * da <= db <= 1.5 * da
            and b.start - a.end <= pause
        ):
            gid = ctx["next_group"] = ctx["next_group"] + 1
            a.label = b.label = "press"
            a.group = b.group = gid
            prev = atoms[i - 1] if i > 0 else None
            if prev is not None and prev.kind == "close" and a.start - prev.end <= pause:
                prev.label, prev.group = "press", gid  # closing the fingers to press
            elif prev is not None and a.start - prev.end <= pause:
                a.prep_start = prev.end  # the pause before pressing again
            i += 2
        else:
            i += 1


def _pours(atoms: list[_Atom]) -> None:
    for i, a in enumerate(atoms):
        if a.label == "pour" and i > 0:
            prev = atoms[i - 1]
            if prev.kind == "stroke" and prev.held and prev.label in ("move", "lift", "place"):
                prev.label = "pour"  # bringing the container over the target


def _folds(atoms: list[_Atom]) -> None:
    lifted = False
    for a in atoms:
        if a.kind != "stroke" or not a.held:
            lifted = False if a.kind == "open" else lifted
            continue
        if a.label == "lift" and not lifted:
            lifted = True
        elif lifted and a.label in ("move", "place", "lift"):
            a.label = "fold"


def _settles(sig: Signals, atoms: list[_Atom], params: Params) -> None:
    settle = sig.frames(params.place_settle_s)
    for i, a in enumerate(atoms):
        if a.kind == "open" and i > 0:
            prev = atoms[i - 1]
            if prev.label != "place" and (
                prev.kind == "stroke" and prev.held or prev.kind == "close"
            ):
                if a.start - prev.end >= settle:
                    a.prep_start, a.prep_label = prev.end, "place"


def find_steps(
    sig: Signals,
    lo: int,
    hi: int,
    objects: list[str],
    family: str = "",
    params: Params = Params(),
) -> list[StepSpan]:
    """Steps tiling the clip ``[lo, hi)``; ``objects``: the session's object list (may be empty)."""
    sides = [s for s, a in sig.arms.items() if a.valid[lo:hi].mean() >= 0.5] or list(sig.arms)
    ctx = {
        "articulated": any(w in o for o in objects for w in ARTICULATED),
        "deformable": family == "deformable" or any(w in o for o in objects for w in DEFORMABLE),
        "bimanual": len(sides) == 2,
        "next_group": 0,
    }
    n = hi - lo
    # Per frame and arm: the label of the arm's atom covering the frame ("core"), and of the
    # pause it claims ("tail": the step before it; "prep": the step after it).
    core = {s: np.full(n, "", dtype=object) for s in sides}
    grp = {s: np.full(n, -1) for s in sides}
    soft = {s: np.full(n, "", dtype=object) for s in sides}
    soft_prio = {s: np.zeros(n) for s in sides}
    for s in sides:
        arm = sig.arms[s]
        atoms = _label_arm(sig, arm, _atoms(sig, arm, lo, hi, params), params, ctx)
        for k, a in enumerate(atoms):
            core[s][a.start - lo : a.end - lo] = a.label
            grp[s][a.start - lo : a.end - lo] = a.group
            nxt = atoms[k + 1].start if k + 1 < len(atoms) else hi
            cut = min(nxt, a.end + sig.frames(params.tail_max_s)) if k + 1 < len(atoms) else hi
            # The most recent step claims a pause (its end is the priority), for tail_max_s; the
            # rest of it is the preparation of the arm's next step.
            soft[s][a.end - lo : cut - lo] = a.label
            soft[s][cut - lo : nxt - lo] = atoms[k + 1].label if k + 1 < len(atoms) else ""
            soft_prio[s][a.end - lo : nxt - lo] = a.end
            if a.prep_start is not None:
                prep = slice(a.prep_start - lo, a.start - lo)
                soft[s][prep] = a.prep_label or a.label
                soft_prio[s][prep] = a.prep_start  # as recent as the pause it claims
                if a.group >= 0:
                    grp[s][prep] = a.group
    labels = np.full(n, "", dtype=object)
    hands = np.zeros((n, 2), bool)  # acting: right, left
    groups = np.full(n, -1)
    order = {"right": 0, "left": 1}
    for t in range(n):
        acting = [s for s in sides if core[s][t]]
        if acting:
            if len(acting) == 2 and core[acting[0]][t] != core[acting[1]][t]:
                acts = {s: sig.arms[s].activity_mps[lo + t] for s in acting}
                acting = [max(acting, key=lambda s: acts[s])]
            labels[t] = core[acting[0]][t]
            groups[t] = max(grp[s][t] for s in acting)
            for s in acting:
                hands[t, order[s]] = True
        else:
            cands = [s for s in sides if soft[s][t]]
            if cands:
                s = max(cands, key=lambda x: soft_prio[x][t])
                labels[t], groups[t] = soft[s][t], grp[s][t]
                hands[t, order[s]] = True
    return _runs_to_steps(sig, lo, labels, hands, groups, objects, params)


def _runs_to_steps(sig, lo, labels, hands, groups, objects, params) -> list[StepSpan]:
    n = len(labels)
    # Frames before the first label (the clip starts at the first activity) take the first label.
    filled = labels.copy()
    last = ""
    for t in range(n):
        last = filled[t] = filled[t] or last
    first = next((x for x in filled if x), "other")
    filled[filled == ""] = first
    spans: list[list] = []  # [start, end, label, group]
    for t in range(n):
        lab, g = filled[t], int(groups[t])
        if spans and spans[-1][2] == lab and (g < 0 or spans[-1][3] < 0 or spans[-1][3] == g):
            spans[-1][1] = t + 1
            spans[-1][3] = max(spans[-1][3], g)
        else:
            spans.append([t, t + 1, lab, g])
    # Runs shorter than 3 frames are noise at a boundary: give them to the longer neighbour.
    min_len = 3
    changed = True
    while changed and len(spans) > 1:
        changed = False
        for i, sp in enumerate(spans):
            if sp[1] - sp[0] < min_len:
                j = (
                    i - 1
                    if i == len(spans) - 1 or (i > 0 and _len(spans[i - 1]) >= _len(spans[i + 1]))
                    else i + 1
                )
                a, b = spans[min(i, j)], spans[max(i, j)]
                keep = spans[j]
                merged = [a[0], b[1], keep[2], keep[3]]
                spans[min(i, j) : max(i, j) + 1] = [merged]
                changed = True
                break
    # Merge neighbours left with the same label and no distinct groups.
    out: list[list] = []
    for sp in spans:
        if out and out[-1][2] == sp[2] and (sp[3] < 0 or out[-1][3] < 0 or sp[3] == out[-1][3]):
            out[-1][1] = sp[1]
            out[-1][3] = max(out[-1][3], sp[3])
        else:
            out.append(list(sp))
    steps = []
    for s, e, label, _ in out:
        share = hands[s:e].sum(axis=0) / max(1, hands[s:e].any(axis=1).sum())
        if share.min() >= BOTH_SHARE:
            hand = "both"
        else:
            hand = "right" if share[0] >= share[1] else "left"
        steps.append([lo + s, lo + e, label, hand])
    return _with_objects(steps, objects)


def _len(sp) -> int:
    return sp[1] - sp[0]


def _with_objects(steps: list[list], objects: list[str]) -> list[StepSpan]:
    """The object of each step: per hand, one object per grasp cycle (reach .. release)."""
    objs = [" ".join(o.split()) for o in objects if o and o.strip()]
    held: dict[str, str] = {}
    result: list[str] = [""] * len(steps)

    def pick(i: int, hand: str) -> str:
        # Primitives of this hand's cycle, from step i to its release.
        prims = []
        for s in steps[i:]:
            if s[3] in (hand, "both") or hand == "both":
                prims.append(s[2])
                if s[2] == "release":
                    break
        for p in prims:
            for o in objs:
                if any(w in o.lower() for w in AFFINITY.get(p, ())):
                    return o
        others = {v for h, v in held.items() if h != hand}
        free = [o for o in objs if o not in others and not any(w in o.lower() for w in CONTAINERS)]
        if free:
            return free[0]
        if others and hand != "both":
            return sorted(others)[0]  # a handover: the object the other hand holds
        return objs[0] if objs else UNKNOWN_OBJECT

    for i, (_, _, prim, hand) in enumerate(steps):
        keys = ["right", "left"] if hand == "both" else [hand]
        current = next((held[k] for k in keys if k in held), None)
        if current is None:
            current = pick(i, hand)
            for k in keys:
                held[k] = current
        result[i] = current
        if prim == "release":
            for k in keys:
                held.pop(k, None)
    return [StepSpan(s, e, p, h, o) for (s, e, p, h), o in zip(steps, result, strict=False)]
