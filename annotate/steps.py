"""Stage 2, rule-based: fine-grained steps of a clip from gripper events and sub-movements.

Keyframes are where a gripper starts or stops closing or opening, and where an arm starts or stops
a sub-movement. Each arm's strokes and gripper actions are labelled on their own, over the whole
episode (``annotate.atoms``: grasp, release, reach, lift, place, move, open / close, pour, fold,
wipe, shake, press, or idle); a still period belongs to the step before it (a grasp ends when the
lift begins). The arms' labels are then laid on one timeline: a small stroke of one hand beside the
other hand's work is incidental and dropped; a frame takes the label of the arm acting in it;
neighbouring runs with the same primitive merge, and the hand is ``both`` when both arms do that
primitive at the same time for a while, or each acts in at least ``BOTH_SHARE`` of the run (known
limit: "reach left, then reach right" reads as one "reach both"); each step's object comes from
the session's object list. The steps tile the clip without gaps.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from annotate.atoms import ARTICULATED, DEFORMABLE, Atom, arm_atoms, context, label_arm
from annotate.signals import Params, Signals
from schemas.labels import UNKNOWN_OBJECT

__all__ = ["StepSpan", "find_steps"]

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
TOGETHER_S = 0.15  # both arms sharing a step's label this long (or half of it) make it "both"


@dataclass(frozen=True)
class StepSpan:
    start: int
    end: int
    primitive: str
    hand: str
    object: str


def _incidental(a: Atom, others: list[Atom], params: Params) -> bool:
    """A small stroke of one hand (under ``withdraw_m``, in no press or rhythm) made while the
    other hand grasps, releases or moves at least twice as far: the coupled motion of a hand
    that waits, steadies or adjusts its hold, not a step of its own. Which hand acts is read from
    the hands' motion relative to each other, not from either speed alone."""
    if a.kind != "stroke" or a.group >= 0 or a.rot_rad >= params.pour_rot_rad:
        return False
    size = float(np.linalg.norm(a.disp))
    if size >= params.withdraw_m:
        return False
    for b in others:
        overlap = min(a.end, b.end) - max(a.start, b.start)
        if overlap < 0.5 * (a.end - a.start):
            continue
        if b.kind != "stroke" or float(np.linalg.norm(b.disp)) >= 2 * size:
            return True
    return False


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
    # Each arm's atoms are labelled over the whole episode, then cut to the clip: what a hand
    # holds, or has just pressed, carries over from before the clip.
    ctx = context(sig, sides, objects, family, sig.n)
    n = hi - lo
    # Per frame and arm: the label of the arm's atom covering the frame ("core"), and of the
    # pause it claims ("tail": the step before it; "prep": the step after it).
    core = {s: np.full(n, "", dtype=object) for s in sides}
    grp = {s: np.full(n, -1) for s in sides}
    soft = {s: np.full(n, "", dtype=object) for s in sides}
    soft_prio = {s: np.zeros(n) for s in sides}
    per_arm = {}
    for s in sides:
        arm = sig.arms[s]
        labelled = label_arm(sig, arm, arm_atoms(sig, arm, 0, sig.n, params), params, ctx)
        per_arm[s] = [
            replace(
                a,
                start=max(a.start, lo),
                end=min(a.end, hi),
                prep_start=None if a.prep_start is None else max(a.prep_start, lo),
            )
            for a in labelled
            if a.label and a.end > lo and a.start < hi
        ]
    for s in sides:
        others = [a for o in sides if o != s for a in per_arm[o]]
        atoms = [a for a in per_arm[s] if not _incidental(a, others, params)]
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
    together = _together(core, sides, n)
    return _runs_to_steps(sig, lo, labels, hands, groups, objects, params, together)


def _together(core: dict, sides: list[str], n: int) -> np.ndarray:
    """Per frame, the label both arms' atoms share there ("" where they do not)."""
    out = np.full(n, "", dtype=object)
    if len(sides) == 2:
        a, b = core[sides[0]], core[sides[1]]
        same = (a == b) & (a != "")
        out[same] = a[same]
    return out


def _runs_to_steps(sig, lo, labels, hands, groups, objects, params, together) -> list[StepSpan]:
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
        # Both hands doing the same thing at the same time, for a while: a bimanual step, even
        # when one of them starts late or fumbles (a failed grasp) and acts for less of it.
        together_n = min(sig.frames(TOGETHER_S), max(1, (e - s) // 2))
        jointly = int((together[s:e] == label).sum()) >= together_n
        if share.min() >= BOTH_SHARE or jointly:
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
