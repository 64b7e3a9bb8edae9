"""Stage 2, one arm at a time: its strokes and gripper actions (*atoms*), each labelled.

An atom is a gripper action or a sub-movement (``annotate.motion.strokes``: split at pronounced
speed minima and at turns of the direction of motion). Each arm's atoms are labelled on their own,
over the whole episode (what a hand holds carries into the clip), with the arm's holding state:

- closing -> ``grasp`` (now holding), opening -> ``release``; the retreat stroke right after an
  opening, upwards, is part of the release; an opening followed on the spot by a closing (a failed
  grasp and its re-grasp, or a hand shifting its hold) is part of the step it interrupts;
- a stroke while not holding -> ``reach``, but only a chain of strokes that heads for the hand's
  next contact (grasp or press); any other free movement is idle (fidget, drift, steadying the
  work, going back to rest) and makes no step;
- a stroke while holding: turned by ``pour_rot_rad`` or more -> ``pour`` (with the stroke that
  brought it over the target); within ~30 deg of the vertical -> ``lift`` (up) or ``place`` (down);
  otherwise ``move``, or ``open`` / ``close`` for an articulated object (drawer, door, lid ...),
  pulled towards the operator (against the TCP's horizontal approach direction) or pushed away; in
  a deformable-object task, every bimanual transport but the first lift is ``fold``; a small
  stroke right after a held transport corrects it and takes its label;
- ``osc_min_strokes`` or more short strokes of a steady size that reverse direction -> ``wipe``
  when horizontal, ``shake`` otherwise (with the stroke that brought the tool onto the surface);
- a short vertical stroke down and back up (<= ``press_max_m``) -> one ``press``, with the closing
  of the fingers and the pause before it (fingers closed to press hold nothing);
- holding still for ``place_settle_s`` before an opening is ``place`` (setting the object down).

:func:`arm_activity` reads the same labels for finding task clips (``annotate.clips``):
where an arm acts, holds something, or withdraws.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from annotate.motion import gripper_actions, strokes
from annotate.signals import ArmSignals, Params, Signals

__all__ = [
    "ARTICULATED",
    "DEFORMABLE",
    "ArmActivity",
    "Atom",
    "arm_activity",
    "arm_atoms",
    "context",
    "label_arm",
]

ARTICULATED = ("drawer", "door", "lid", "cabinet", "fridge", "microwave", "oven", "cupboard")
DEFORMABLE = ("towel", "cloth", "shirt", "napkin", "rag", "blanket", "sheet", "garment", "sock")
OSC_MAX_SIZE_RATIO = 4.0
_REGRASP = "(regrasp)"  # a placeholder label until the step around it is known


@dataclass
class Atom:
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


def arm_atoms(sig: Signals, arm: ArmSignals, lo: int, hi: int, params: Params) -> list[Atom]:
    grips = gripper_actions(sig, arm, lo, hi, params)
    atoms = [Atom(g.start, g.end, "close" if g.closing else "open") for g in grips]
    for s, e in strokes(sig, arm, lo, hi, params):
        # A small stroke inside a gripper action is the hand's tremor while squeezing: skip it
        # (a larger one is a movement the hand begins while its fingers still close).
        inside = [g for g in grips if min(e, g.end) - max(s, g.start) > 0.5 * (e - s)]
        if inside and np.linalg.norm(_disp(arm, s, e)) < params.correction_m:
            continue
        d, rot = _disp(arm, s, e), _rot(arm, s, e)
        if np.linalg.norm(d) >= params.act_path_m or rot >= params.act_rot_rad:
            atoms.append(Atom(s, e, "stroke", d, rot))
    atoms.sort(key=lambda a: a.start)
    return atoms


def _vertical(d: np.ndarray, up: np.ndarray, params: Params) -> int:
    """+1 mostly up, -1 mostly down, 0 otherwise."""
    n = np.linalg.norm(d)
    if n < 1e-9:
        return 0
    c = float(d @ up) / n
    return 1 if c >= params.vertical_cos else -1 if c <= -params.vertical_cos else 0


def label_arm(
    sig: Signals, arm: ArmSignals, atoms: list[Atom], params: Params, ctx: dict
) -> list[Atom]:
    """Every atom of one arm labelled; those left with label ``""`` are idle motion."""
    up = sig.up
    w_open = max(float(np.max(arm.width_m)) if arm.width_m.size else 0.0, params.open_width_m)
    held = bool(arm.width_m[atoms[0].start] < w_open - 2 * params.grip_change_m) if atoms else False
    just_released = False
    retry = _regrasps(sig, arm, atoms, params)
    adjusting = False  # from a re-grasp's opening to its closing
    for i, a in enumerate(atoms):
        if adjusting or (a.kind == "open" and i in retry):
            a.label, a.held = _REGRASP, True
            adjusting = a.kind != "close"
            continue
        if a.kind == "close":
            a.label, held, just_released = "grasp", True, False
        elif a.kind == "open" and float(arm.width_m[a.start]) <= params.press_width_m:
            # Fingers opening from closed together let go of nothing (after pressing): idle.
            a.label, held, just_released = "", False, False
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
    _presses(sig, arm, atoms, params, ctx)
    _pours(atoms)
    if ctx["deformable"] and ctx["bimanual"]:
        _folds(atoms)
    _settles(sig, atoms, params)
    _reaches(sig, arm, atoms, params, ctx["hi"])
    _corrections(sig, atoms, params)
    # A re-grasp, from its opening to its closing, is one atom of the step it interrupts (a failed
    # grasp: the grasp), so the hand's short shift between goes with it.
    out: list[Atom] = []
    for a in atoms:
        if a.label == _REGRASP and out and out[-1].label == _REGRASP and out[-1].kind != "close":
            out[-1].end, out[-1].kind = max(out[-1].end, a.end), a.kind
            continue
        out.append(a)
    for i, a in enumerate(out):
        if a.label == _REGRASP:
            a.label = (
                next((b.label for b in out[i - 1 :: -1] if b.label), "grasp") if i else "grasp"
            )
    return out


def _regrasps(sig: Signals, arm: ArmSignals, atoms: list[Atom], params: Params) -> set[int]:
    """Openings that are not a release: the same hand closes again within ``regrasp_s`` having
    moved (net) less than ``correction_m`` meanwhile. Letting go of an object means opening and
    withdrawing; a hand that opens and closes again on the spot is re-trying a grasp that did
    not take, or shifting its hold on the object it keeps."""
    out = set()
    for i, a in enumerate(atoms):
        if a.kind != "open":
            continue
        nxt = next((j for j in range(i + 1, len(atoms)) if atoms[j].kind != "stroke"), None)
        if nxt is None or atoms[nxt].kind != "close":
            continue
        if atoms[nxt].start - a.end > sig.frames(params.regrasp_s):
            continue
        # Net travel, not path length: a hand drifts a few cm/s meanwhile and still stays put.
        moved = np.linalg.norm(arm.pos_m[atoms[nxt].start] - arm.pos_m[a.start])
        if float(moved) < params.correction_m:
            out.add(i)
    return out


def _reaches(sig: Signals, arm: ArmSignals, atoms: list[Atom], params: Params, hi: int) -> None:
    """A free hand's stroke is a reach only when it leads into where the hand next makes contact
    (its next grasp, or the start of its next press): a chain of strokes back from the contact,
    each heading towards it, none separated by more than a hesitation (``hesitation_s``). A hand
    that moves without aiming at anything is idle (fidgeting, drifting, steadying the work
    without taking hold, going back to rest after the task): it acts in no step."""
    pause = sig.frames(params.hesitation_s)
    reach = [i for i, a in enumerate(atoms) if a.label == "reach"]
    keep: set[int] = set()
    for j, c in enumerate(atoms):
        if not (
            c.kind == "close" or (c.label == "press" and (j == 0 or atoms[j - 1].label != "press"))
        ):
            continue
        target = arm.pos_m[c.start]
        nxt_start = c.start
        for i in range(j - 1, -1, -1):
            a = atoms[i]
            if a.label != "reach" or nxt_start - a.end > pause:
                break
            d0 = np.linalg.norm(arm.pos_m[a.start] - target)
            d1 = np.linalg.norm(arm.pos_m[min(a.end, sig.n - 1)] - target)
            # A stroke still going as the fingers close is the approach into the contact, and a
            # small one (a correction of where the hand was going) may point any way.
            small = np.linalg.norm(a.disp) <= params.correction_m
            if a.end <= c.start and not small and d0 - d1 < 0.5 * np.linalg.norm(a.disp):
                break
            keep.add(i)
            nxt_start = a.start
    # The hand's last movements, the last ending too close to the end of the recording (under a
    # tracking gap's length) to see their contact, still are a reach if one of them was seen to
    # slow down (past its peak, below half of it: a goal was in sight), unless the hand already
    # let go of something here (then it is going back to rest). A movement seen only speeding up
    # says nothing of where it goes (a hand leaving as STOP is pressed).
    last = atoms[-1] if atoms else None
    cut_off = (
        reach
        and last is not None
        and reach[-1] == len(atoms) - 1
        and hi - last.end < sig.frames(params.gap_s)
        and not any(b.kind == "open" for b in atoms)
    )
    if cut_off:
        chain, nxt_start = [], hi
        for i in range(len(atoms) - 1, -1, -1):
            if atoms[i].label != "reach" or nxt_start - atoms[i].end > pause:
                break
            chain.append(i)
            nxt_start = atoms[i].start
        if any(_slowed(arm, atoms[i]) for i in chain):
            keep.update(chain)
    for i in reach:
        if i not in keep:
            atoms[i].label = ""


def _slowed(arm: ArmSignals, a: Atom) -> bool:
    act = arm.activity_mps[a.start : a.end]
    return act.size > 2 and float(act[-1]) < 0.5 * float(act.max())


def _corrections(sig: Signals, atoms: list[Atom], params: Params) -> None:
    """A small stroke right after a larger one of the same hand holding the same object is a
    corrective sub-movement of the same aim (the primary movement overshoots or falls short of
    where the object should go and a short correction follows; Meyer et al. 1988): it takes that
    step's label. (A free hand's corrections on its way to a contact are part of its reach.)"""
    for i in range(1, len(atoms)):
        a, prev = atoms[i], atoms[i - 1]
        if (
            a.kind == prev.kind == "stroke"
            and a.held
            and prev.held
            and prev.label
            and a.group < 0
            and prev.group < 0
            and np.linalg.norm(a.disp) <= params.correction_m
            and np.linalg.norm(a.disp) < 0.5 * np.linalg.norm(prev.disp)
            and a.start - prev.end <= sig.frames(params.hesitation_s)
            and a.rot_rad < params.pour_rot_rad
        ):
            a.label = prev.label


def _open_or_close(arm: ArmSignals, a: Atom, up: np.ndarray) -> str:
    # The TCP's z axis is the approach direction, away from the operator: pulling against it opens.
    fwd = arm.R[a.start][:, 2]
    fwd = fwd - (fwd @ up) * up
    return "open" if float(a.disp @ fwd) < 0 else "close"


def _oscillations(sig: Signals, atoms: list[Atom], params: Params, ctx: dict) -> None:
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
        sizes = [float(np.linalg.norm(x.disp)) for x in atoms[i : j + 1]]
        # Rhythmic movements repeat with a steady amplitude; a reversal between strokes of very
        # different sizes (a lift, a small correction back, a long transport) is no rhythm.
        steady = bool(sizes) and max(sizes) <= OSC_MAX_SIZE_RATIO * max(min(sizes), 1e-3)
        if j - i + 1 >= params.osc_min_strokes and steady:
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


def _presses(sig: Signals, arm: ArmSignals, atoms: list[Atom], params: Params, ctx: dict) -> None:
    # People press with the fingers together; fingers held apart by an object are holding it,
    # and a hand holding something moves it down and up (a shake, a place and lift), no press.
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
            and float(arm.width_m[a.start : b.end].min()) <= params.press_width_m
        ):
            gid = ctx["next_group"] = ctx["next_group"] + 1
            a.label = b.label = "press"
            a.group = b.group = gid
            prev = atoms[i - 1] if i > 0 else None
            if prev is not None and prev.kind == "close" and a.start - prev.end <= pause:
                prev.label, prev.group = "press", gid  # closing the fingers to press
            elif prev is not None and a.start - prev.end <= pause:
                a.prep_start = prev.end  # the pause before pressing again
            # Fingers closed to press hold nothing: the hand's next strokes are a free hand's.
            for c in atoms[i + 2 :]:
                if c.kind != "stroke" or c.group >= 0:
                    break
                c.held, c.label = False, "reach"
            i += 2
        else:
            i += 1


def _pours(atoms: list[Atom]) -> None:
    for i, a in enumerate(atoms):
        if a.label == "pour" and i > 0:
            prev = atoms[i - 1]
            if prev.kind == "stroke" and prev.held and prev.label in ("move", "lift", "place"):
                prev.label = "pour"  # bringing the container over the target


def _folds(atoms: list[Atom]) -> None:
    """In a deformable-object task, both hands holding the cloth: the first upward stroke after
    taking hold lifts it, every other transport folds it (there is nothing else to do with a
    cloth held in both hands; an episode may also begin with the cloth already up)."""
    lifted = False
    for a in atoms:
        if a.kind == "open" and a.label == "release":
            lifted = False
        if a.kind != "stroke" or not a.held:
            continue
        if a.label == "lift" and not lifted:
            lifted = True
        elif a.label in ("move", "place", "lift"):
            a.label, lifted = "fold", True


def _settles(sig: Signals, atoms: list[Atom], params: Params) -> None:
    settle = sig.frames(params.place_settle_s)
    for i, a in enumerate(atoms):
        if a.kind == "open" and a.label == "release" and i > 0:
            prev = atoms[i - 1]
            if prev.label != "place" and (
                prev.kind == "stroke" and prev.held or prev.kind == "close"
            ):
                if a.start - prev.end >= settle:
                    a.prep_start, a.prep_label = prev.end, "place"


def context(sig: Signals, sides: list[str], objects: list[str], family: str, hi: int) -> dict:
    return {
        "hi": hi,
        "articulated": any(w in o for o in objects for w in ARTICULATED),
        "deformable": family == "deformable" or any(w in o for o in objects for w in DEFORMABLE),
        "bimanual": len(sides) == 2,
        "next_group": 0,
    }


@dataclass(frozen=True)
class ArmActivity:
    """What one arm does in a range: where it acts, where it holds something (from a grasp to
    its release), and its idle movements that travel at least ``Params.withdraw_m``."""

    acting: list[tuple[int, int]]
    holding: list[tuple[int, int]]
    withdrawals: list[tuple[int, int]]


def arm_activity(sig: Signals, side: str, lo: int, hi: int, params: Params) -> ArmActivity:
    """For finding task clips: one arm's acting, holding and withdrawals inside ``[lo, hi)``."""
    arm = sig.arms[side]
    ctx = context(sig, list(sig.arms), [], "", hi)
    atoms = label_arm(sig, arm, arm_atoms(sig, arm, lo, hi, params), params, ctx)
    holding, since = [], (lo if atoms and atoms[0].held else None)
    for a in atoms:
        if a.kind == "close" and a.label == "grasp" and since is None:
            since = a.start
        elif a.kind == "open" and a.label == "release" and since is not None:
            holding.append((since, a.end))
            since = None
    if since is not None:
        holding.append((since, hi))
    return ArmActivity(
        [(a.start, a.end) for a in atoms if a.label],
        holding,
        [
            (a.start, a.end)
            for a in atoms
            if not a.label and a.kind == "stroke" and np.linalg.norm(a.disp) >= params.withdraw_m
        ],
    )
